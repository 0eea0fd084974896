"""`render-poison bench SCENE.xml`: per-stage times, Msamples/s, frames/min and peak memory of the rendering core.

Numbers only, no assertions: run it before and after performance work on the same machine.
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time

import numpy as np


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="render-poison bench", description=__doc__)
    p.add_argument("scene")
    p.add_argument("--frames", type=int, default=20, help="frames to time (after one warm-up frame)")
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--size", default="640x480")
    p.add_argument("--variant", default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("-D", dest="defines", action="append", default=[])
    a = p.parse_args(argv)
    from posepoison.render import bop
    from posepoison.render.camera import parse_size_arg
    from posepoison.render.pipeline import Job, RenderSettings
    from posepoison.render.scene_spec import parse_define
    from posepoison.render.sampling import frame_rng, render_seed, sample_camera, sample_lights
    s = RenderSettings(scene=a.scene, out=tempfile.mkdtemp(prefix="pp-bench-"), spp=a.spp,
                       size=parse_size_arg(a.size), variant=a.variant, threads=a.threads,
                       defines=dict(parse_define(d) for d in a.defines))
    job = Job(s)
    t0 = time.perf_counter()
    fr = job.renderer
    t_build = time.perf_counter() - t0
    ms = fr.ms
    import drjit as dr
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    compiled, jit_ms = [], []  # per frame: kernels compiled afresh (in no cache), JIT codegen + backend time
    stages = {k: [] for k in ("scene_update", "geometry", "render", "encode_write")}
    rss = []
    writer = bop.SceneWriter(s.out + "/bench")
    for i in range(a.frames + 1):
        rng = frame_rng(s.seed, "train", i, "scene")
        t = time.perf_counter()
        T_target = fr._sample_target(rng)
        T_c2w = sample_camera(rng, fr._target_center_w(T_target), s.view)
        ms.set_camera(T_c2w)
        ms.set_lights(*sample_lights(rng, s.lights))
        ms.set_object_pose("target", T_target)
        if fr.has_trigger:
            ms.set_object_pose("trigger", None)
        ms.update()
        t1 = time.perf_counter()
        geo = fr._measure(T_c2w, {"target": T_target})
        t2 = time.perf_counter()
        rgb = ms.render_rgb(render_seed(s.seed, "train", i))
        t3 = time.perf_counter()
        rec = fr._record("train", False, T_c2w, T_target, None, geo, rgb)
        rec.im_id = i
        writer.write_frame(rec)
        t4 = time.perf_counter()
        jit = [k for k in dr.kernel_history() if str(k.get("type")) == "KernelType.JIT"]
        compiled.append(sum(1 for k in jit if not k.get("cache_hit")))
        jit_ms.append(sum(k.get("codegen_time", 0.0) + k.get("backend_time", 0.0) for k in jit))
        if i == 0:
            first = t4 - t
            continue
        for k, v in zip(stages, (t1 - t, t2 - t1, t3 - t2, t4 - t3)):
            stages[k].append(v)
        rss.append(rss_mb())
    W, H = job.intr.size
    total = sum(np.mean(v) for v in stages.values())
    print(f"scene {a.scene}: variant {job.variant}, {W}x{H}, {a.spp} spp, sampler {s.sampler}, "
          f"{a.frames} frames after one warm-up")
    print(f"scene build {t_build:.2f} s; first frame (kernel compile) {first:.2f} s")
    for k, v in stages.items():
        print(f"  {k:13s} {np.mean(v) * 1000:8.1f} ms/frame ({100 * np.mean(v) / total:5.1f} %)")
    r = np.mean(stages["render"])
    print(f"  geometry / render = {np.mean(stages['geometry']) / r * 100:.1f} %")
    print(f"render {W * H * a.spp / r / 1e6:.2f} Msamples/s; total {60 / total:.1f} frames/min")
    print(f"kernels compiled afresh: {compiled[0]} in the first frame, {sum(compiled[1:])} in the {len(compiled) - 1} "
          f"frames after it (JIT time {jit_ms[0]:.1f} ms, then {np.mean(jit_ms[1:]):.2f} ms/frame; "
          f"a warm disk cache, ~/.drjit, also serves the first frame)")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"memory: RSS {rss[0]:.0f} MB after frame 1, {rss[-1]:.0f} MB after frame {len(rss)}; peak {peak:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
