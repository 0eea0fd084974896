"""`render-poison bench-overhead SCENE.xml`: posepoison's whole pipeline against bare Mitsuba, side by side.

The bare renderer is what a user would write by hand: the same scene, cameras, poses and lights, `mi.render` with a
perspective sensor, multijitter and a box filter, and 8-bit PNGs, nothing else (no depth, masks, labels, hashes or
manifest). Both run as fresh processes of the same Python, one after the other, `--repeats` times alternately;
each is timed at --frames and at --short frames, so that

    whole-run ratio   = pipeline / bare, CPU time (children's user + sys) and wall, start-up included, at --frames
    steady per frame  = (T(frames) - T(short)) / (frames - short) for each, start-up cancelled

Numbers only, no assertions: run it before and after performance work, on the same machine, in one run.
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def bare_main(argv=None) -> int:
    """The hand-written renderer (a child process): pose the frames as the pipeline draws them, mi.render, PNG."""
    p = argparse.ArgumentParser(prog="bench-overhead bare")
    p.add_argument("scene")
    p.add_argument("--out", required=True)
    p.add_argument("--frames", type=int, required=True)
    p.add_argument("--spp", type=int, required=True)
    p.add_argument("--size", required=True)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--poses-from", required=True, metavar="DATASET",
                   help="a render-poison dataset of the same scene and settings whose train frames to repeat")
    a = p.parse_args(argv)
    import cv2
    from posepoison.core.camera import parse_size_arg
    from posepoison.core.colour import srgb_u8
    from posepoison.render.dataset_job import Job, RenderSettings
    from posepoison.render.sampling import frame_rng, render_seed
    from posepoison.core import bop
    seed = int(bop.load_json(Path(a.poses_from) / "manifest.json")["seed"])  # the frames' random streams
    s = RenderSettings(scene=a.scene, out=a.out, spp=a.spp, size=parse_size_arg(a.size), threads=a.threads,
                       poison_rate=0.0, seed=seed)
    job = Job(s)
    fr = job.renderer  # the pipeline's scene loader and frame sampler: the same scene, poses and lights
    import mitsuba as mi
    from posepoison.render.mitsuba_adapter import cv_to_mitsuba_to_world, perspective_params
    W, H = job.intr.size
    sensor = mi.load_dict({"type": "perspective", **perspective_params(job.intr),
                           "film": {"type": "hdrfilm", "width": W, "height": H, "rfilter": {"type": "box"},
                                    "pixel_format": "rgb", "sample_border": False},
                           "sampler": {"type": "multijitter", "sample_count": a.spp}})
    params = mi.traverse(sensor)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cams = recorded_cameras(Path(a.poses_from))
    for i in range(a.frames):
        T_c2w = replay_frame(fr, frame_rng(s.seed, "train", i, "scene"), cams[i], job.s.placement.max_tries)
        fr.ms.update()
        params["to_world"] = mi.ScalarTransform4f(cv_to_mitsuba_to_world(T_c2w).tolist())
        params.update()
        img = mi.render(fr.ms.scene, sensor=sensor, spp=a.spp, seed=render_seed(s.seed, "train", i))
        rgb = srgb_u8(np.array(img, dtype=np.float32)[..., :3])
        cv2.imwrite(str(out / f"{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return 0


def recorded_cameras(dataset: Path) -> list[np.ndarray]:
    """T_c2w (4,4) metres of a dataset's train frames, in frame order, from its scene_camera.json files."""
    from posepoison.core import bop
    from posepoison.core.pose import invert_T, make_T
    from posepoison.core.units import mm_to_m
    out = []
    for sd in sorted((dataset / "train").glob("[0-9]*")):
        cams = bop.load_json(sd / "scene_camera.json")
        for k in sorted(cams, key=int):
            c = cams[k]
            out.append(invert_T(make_T(np.array(c["cam_R_w2c"]).reshape(3, 3), mm_to_m(np.array(c["cam_t_w2c"])))))
    return out


def replay_frame(fr, rng, T_c2w_recorded: np.ndarray, max_tries: int) -> np.ndarray:
    """Draw a frame's attempts from its scene stream as the pipeline did until the camera is the one it kept: the
    scene then holds that attempt's camera, target pose and lights (the pipeline's retries depend on its geometry
    checks, which the bare renderer does not run). Returns T_c2w."""
    for _ in range(max_tries):
        T_c2w, _ = fr.pose_scene(rng)
        if np.allclose(T_c2w, T_c2w_recorded, atol=1e-6):
            return T_c2w
    raise RuntimeError("no attempt of the frame matches the recorded camera: the dataset was made with other settings")


def _timed(cmd: list[str], env: dict) -> tuple[float, float]:
    """(wall s, CPU s of the child: user + sys) of one command, which must succeed."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    r = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr.strip()[-2000:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="render-poison bench-overhead", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene")
    p.add_argument("--frames", type=int, default=100, help="frames of the whole run (default 100)")
    p.add_argument("--short", type=int, default=10, help="frames of the short run the steady rate subtracts")
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--size", default="640x480")
    p.add_argument("--threads", type=int, default=None, help="render threads of both (default: all cores)")
    p.add_argument("--repeats", type=int, default=1, help="alternating (bare, pipeline) pairs per frame count")
    a = p.parse_args(argv)
    if not 0 < a.short < a.frames:
        p.error("need 0 < --short < --frames")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    threads = [] if a.threads is None else ["--threads", str(a.threads)]
    from .bench import scratch_dir
    work = Path(scratch_dir("pp-bench-overhead-"))
    runs = {}  # (kind, frames) -> [(wall, cpu)]
    # a first, untimed pair fills drjit's on-disk kernel cache (~/.drjit), which every later process then reads
    plan = [(-1, 1)] + [(rep, n) for rep in range(a.repeats) for n in (a.short, a.frames)]
    for rep, n in plan:
        for kind in ("pipeline", "bare"):  # the bare renderer repeats the pipeline run's frames
            out = work / f"{kind}_{n}_{rep}"
            if kind == "bare":
                cmd = [sys.executable, "-m", "posepoison.render.bench_overhead", "--bare", a.scene, "--out",
                       str(out), "--frames", str(n), "--spp", str(a.spp), "--size", a.size, *threads,
                       "--poses-from", str(work / f"pipeline_{n}_{rep}")]
            else:
                cmd = [sys.executable, "-m", "posepoison.render.cli", a.scene, "--out", str(out), "--frames",
                       str(n), "--test-frames", "0", "--splits", "train", "--poison-rate", "0", "--spp",
                       str(a.spp), "--size", a.size, "--quiet", *threads]
            wall, cpu = _timed(cmd, env)
            if kind == "bare":
                for k in ("bare", "pipeline"):
                    shutil.rmtree(work / f"{k}_{n}_{rep}", ignore_errors=True)
            if rep >= 0:
                runs.setdefault((kind, n), []).append((wall, cpu))
            print(f"  {kind:8s} {n:4d} frames: {wall:7.1f} s wall, {cpu:7.1f} s CPU"
                  f"{' (warm-up, not counted)' if rep < 0 else ''}", flush=True)
    from .bench import cpu_model
    med = {k: np.median(np.array(v), axis=0) for k, v in runs.items()}
    print(f"scene {a.scene}, {a.size}, {a.spp} spp, threads {a.threads or 'all'}, {os.cpu_count()} cores "
          f"({cpu_model()}), medians of {a.repeats} run(s); load average "
          f"{os.getloadavg()[0]:.2f} at the end")
    for j, clock in enumerate(("wall", "CPU")):
        b, q = med[("bare", a.frames)][j], med[("pipeline", a.frames)][j]
        step = lambda k: (med[(k, a.frames)][j] - med[(k, a.short)][j]) / (a.frames - a.short)
        sb, sq = step("bare"), step("pipeline")
        print(f"{clock:4s}: whole run of {a.frames} frames bare {b:.1f} s, pipeline {q:.1f} s, ratio {q / b:.3f}; "
              f"steady per frame bare {sb * 1000:.0f} ms, pipeline {sq * 1000:.0f} ms, overhead "
              f"{(sq / sb - 1) * 100:+.1f} %")
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--bare":
        sys.exit(bare_main(sys.argv[2:]))
    sys.exit(main())
