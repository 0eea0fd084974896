"""`render-poison bench SCENE.xml`: per-stage times, Msamples/s, frames/min and peak memory of the rendering core.
`render-poison bench-denoise SCENE.xml`: error against a high-spp reference and time per frame, for samples per
pixel x (no denoiser, each OIDN quality).

Numbers only, no assertions: run it before and after performance work on the same machine.
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def scratch_dir(prefix: str = "pp-bench-") -> str:
    """A temporary folder for a bench's frames, removed when the process exits (each bench run had left 5 MB in
    /tmp)."""
    import atexit
    import shutil
    d = tempfile.mkdtemp(prefix=prefix)
    atexit.register(shutil.rmtree, d, ignore_errors=True)
    return d


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else platform's processor or machine type."""
    import platform
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def pose_frame(fr, s, i: int):
    """Set the scene of FrameRenderer `fr` to train frame i's first-try target pose, camera and lights, and with
    randomisation on its scenery (distractors, textures, area lights), as FrameRenderer.render draws them (no
    visibility checks, no physics, trigger hidden); returns (T_c2w, T_target) (4,4), metres."""
    from posepoison.render.sampling import frame_rng
    T_c2w, T_target = fr.pose_scene(frame_rng(s.seed, "train", i, "scene"))
    fr._apply_scenery(frame_rng(s.seed, "train", i, "scenery"), T_target)
    fr.ms.update()
    return T_c2w, T_target


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="render-poison bench", description=__doc__)
    p.add_argument("scene")
    p.add_argument("--frames", type=int, default=20, help="frames to time (after one warm-up frame)")
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--size", default="640x480")
    p.add_argument("--variant", default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("-D", dest="defines", action="append", default=[])
    p.add_argument("--distractors", default="0:0", metavar="MIN:MAX",
                   help="distractors per frame, as render-poison draws them (with --distractor-dir)")
    p.add_argument("--distractor-dir", default=None, help="folder of distractor meshes, or 'builtin'")
    a = p.parse_args(argv)
    from posepoison.core import bop
    from posepoison.core.camera import parse_size_arg
    from posepoison.render.cli import defines_from_args
    from posepoison.render.cli_common import min_max
    from posepoison.render.dataset_job import Job, RenderSettings
    from posepoison.render.randomize import RandomizationConfig
    from posepoison.render.sampling import render_seed
    try:
        rand = RandomizationConfig(distractors=min_max(a.distractors, "--distractors"), distractor_dir=a.distractor_dir)
        rand.validate()
    except ValueError as e:
        p.error(str(e))
    s = RenderSettings(scene=a.scene, out=scratch_dir(), spp=a.spp,
                       size=parse_size_arg(a.size), variant=a.variant, threads=a.threads,
                       defines=defines_from_args(a.defines, a.scene), randomization=rand)
    job = Job(s)
    t0 = time.perf_counter()
    fr = job.renderer
    t_build = time.perf_counter() - t0
    ms = fr.ms
    import drjit as dr
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    compiled, jit_ms = [], []  # per frame: kernels compiled afresh (in no cache), JIT codegen + backend time
    stages = {k: [] for k in ("scene_update", "geometry", "render", "encode_write")}
    cpu = {k: [] for k in stages}  # this process's CPU time (all its threads) per stage: robust to other jobs
    rss = []
    writer = bop.SceneWriter(s.out + "/bench")
    for i in range(a.frames + 1):
        c = [time.process_time()]
        t = time.perf_counter()
        T_c2w, T_target = pose_frame(fr, s, i)
        t1 = time.perf_counter()
        c.append(time.process_time())
        geo = fr._measure(T_c2w, {"target": T_target})
        t2 = time.perf_counter()
        c.append(time.process_time())
        rgb = ms.render_rgb(render_seed(s.seed, "train", i))
        t3 = time.perf_counter()
        c.append(time.process_time())
        rec = fr._record("train", False, T_c2w, T_target, None, geo, rgb)
        rec.im_id = i
        writer.write_frame(rec)
        t4 = time.perf_counter()
        c.append(time.process_time())
        jit = [k for k in dr.kernel_history() if str(k.get("type")) == "KernelType.JIT"]
        compiled.append(sum(1 for k in jit if not k.get("cache_hit")))
        jit_ms.append(sum(k.get("codegen_time", 0.0) + k.get("backend_time", 0.0) for k in jit))
        if i == 0:
            first = t4 - t
            continue
        for k, v in zip(stages, (t1 - t, t2 - t1, t3 - t2, t4 - t3)):
            stages[k].append(v)
        for k, c0, c1 in zip(cpu, c[:-1], c[1:]):
            cpu[k].append(c1 - c0)
        rss.append(rss_mb())
    W, H = job.intr.size
    total = sum(np.mean(v) for v in stages.values())
    print(f"scene {a.scene}: variant {job.variant}, {W}x{H}, {a.spp} spp, sampler {s.sampler}, "
          f"{a.frames} frames after one warm-up" +
          (f", distractors {a.distractors} from {a.distractor_dir} (a pool of {len(fr.distractors)})"
           if fr.distractors else ""))
    print(f"scene build {t_build:.2f} s; first frame (kernel compile) {first:.2f} s")
    total_cpu = sum(np.mean(v) for v in cpu.values())
    print(f"  {'stage':13s} {'wall ms':>8s} {'share':>7s} {'CPU ms':>8s} {'share':>7s}  (stages run one after the "
          f"other, as render-poison runs them)")
    for k, v in stages.items():
        print(f"  {k:13s} {np.mean(v) * 1000:8.1f} {100 * np.mean(v) / total:6.1f}% {np.mean(cpu[k]) * 1000:8.1f} "
              f"{100 * np.mean(cpu[k]) / total_cpu:6.1f}%")
    r = np.mean(stages["render"])
    print(f"  geometry / render = {np.mean(stages['geometry']) / r * 100:.1f} %")
    print(f"render {W * H * a.spp / r / 1e6:.2f} Msamples/s; total {60 / total:.1f} frames/min")
    print(f"kernels compiled afresh: {compiled[0]} in the first frame, {sum(compiled[1:])} in the {len(compiled) - 1} "
          f"frames after it (JIT time {jit_ms[0]:.1f} ms, then {np.mean(jit_ms[1:]):.2f} ms/frame; "
          f"a warm disk cache, ~/.drjit, also serves the first frame)")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"memory: RSS {rss[0]:.0f} MB after frame 1, {rss[-1]:.0f} MB after frame {len(rss)}; peak {peak:.0f} MB")
    return 0



def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root mean square difference over every pixel and channel of two equal-shape images."""
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2)))


def efficiency(rmse_lin: float, seconds: float) -> float:
    """1 / (MSE x time): constant in spp for plain Monte Carlo (MSE ~ 1/spp), higher is better."""
    return 1.0 / (rmse_lin ** 2 * seconds)


def equal_error_spp(spp: np.ndarray, rmse_plain: np.ndarray, target_rmse: float) -> float:
    """Samples per pixel at which the plain renderer reaches target_rmse: interpolated in log-log between the plain
    rows (spp ascending), beyond them rmse ~ 1/sqrt(spp) from the last row (Monte Carlo's asymptotic rate)."""
    if target_rmse < rmse_plain[-1]:
        return float(spp[-1] * (rmse_plain[-1] / target_rmse) ** 2)
    if target_rmse > rmse_plain[0]:
        return float(spp[0] * (rmse_plain[0] / target_rmse) ** 2)
    return float(np.exp(np.interp(-np.log(target_rmse), -np.log(rmse_plain), np.log(spp))))


def plain_seconds(spp: np.ndarray, seconds: np.ndarray, n: float) -> float:
    """Plain render time at n spp from measured (spp, seconds) rows: interpolated, proportional to spp outside."""
    if n > spp[-1]:
        return float(seconds[-1] * n / spp[-1])
    if n < spp[0]:
        return float(seconds[0] * n / spp[0])
    return float(np.interp(n, spp, seconds))


def denoise_main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="render-poison bench-denoise", description=__doc__)
    p.add_argument("scene")
    p.add_argument("--frames", type=int, default=3, help="train frames (their views and lights) to average over")
    p.add_argument("--size", default="640x480")
    p.add_argument("--spp", default="1,2,4,8,16,32", help="comma-separated samples per pixel to time")
    p.add_argument("--ref-spp", type=int, default=2048, help="samples per pixel of the reference images")
    p.add_argument("--qualities", default="fast,balanced,high", help="OIDN qualities to time")
    p.add_argument("--ref-cache", default=None, metavar="FILE.npz",
                   help="reuse the reference images stored here by an earlier run of the same scene, size, frames "
                        "and --ref-spp (written when missing)")
    p.add_argument("--clock", default="wall", choices=("wall", "cpu"),
                   help="time that ranks the settings: wall, or this process's CPU time (on a shared machine, "
                        "with --threads 1)")
    p.add_argument("--variant", default=None)
    p.add_argument("--threads", type=int, default=None, help="render and denoiser threads (default: all cores)")
    p.add_argument("--sampler", default="multijitter",
                   help="Mitsuba sampler of the timed rows (the references' too; a converged reference does not "
                        "depend on it, so --ref-cache serves every sampler)")
    p.add_argument("-D", dest="defines", action="append", default=[])
    a = p.parse_args(argv)
    from posepoison.core.camera import parse_size_arg
    from posepoison.render.denoise import OidnDenoiser, oidn_version
    from posepoison.core.colour import srgb_u8
    from posepoison.render.dataset_job import Job, RenderSettings
    from posepoison.render.sampling import effective_spp, render_seed
    from posepoison.render.cli import defines_from_args
    spps = [int(x) for x in a.spp.split(",")]
    qualities = [q.strip() for q in a.qualities.split(",") if q.strip()]
    s = RenderSettings(scene=a.scene, out=scratch_dir(), spp=spps[0],
                       size=parse_size_arg(a.size), variant=a.variant, threads=a.threads,
                       defines=defines_from_args(a.defines, a.scene), sampler=a.sampler)
    try:
        job = Job(s)   # validates the settings first (render-poison's checks, --sampler among them)
    except ValueError as e:
        p.error(str(e))
    fr = job.renderer
    ms = fr.ms
    denoisers = {q: OidnDenoiser(q, a.threads) for q in qualities}
    W, H = job.intr.size
    now = lambda: np.array([time.perf_counter(), time.process_time()])  # (wall, CPU) seconds
    t0 = now()
    key = f"{Path(a.scene).resolve()}|{W}x{H}|{a.frames}|{a.ref_spp}|{sorted(s.defines.items())}|{job.variant}"
    cache = Path(a.ref_cache) if a.ref_cache else None
    refs_cached = cache is not None and cache.is_file() and str(np.load(cache)["key"]) == key
    if refs_cached:
        refs = list(np.load(cache)["refs"])
    else:
        refs = []
        ms.spp = a.ref_spp
        for i in range(a.frames):
            pose_frame(fr, s, i)
            refs.append(ms.render_rgb(render_seed(s.seed, "test_clean", i)))  # samples independent of the timed ones
        if cache is not None:
            np.savez(cache, key=key, refs=np.stack(refs))
    t_ref = now() - t0
    print(f"scene {a.scene}: variant {job.variant}, {W}x{H}, sampler {s.sampler}, {a.frames} frames, "
          f"threads {a.threads or 'all'}, OIDN {oidn_version()}; reference {a.ref_spp} spp "
          f"({'from ' + str(cache) if refs_cached else f'{t_ref[0]:.0f} s wall, {t_ref[1]:.0f} s CPU'}); "
          f"settings ranked by {a.clock} time")
    rows = []  # (spp, method, (wall, CPU) seconds per frame, rmse linear, rmse 8-bit sRGB levels)
    for spp in spps:
        ms.spp = spp
        pose_frame(fr, s, 0)
        ms.render_rgb(1)  # kernels for this sample count compiled outside the timings
        noisy, alb, nrm = ms.render_rgb_aux(1)
        for q in qualities:
            denoisers[q](noisy, alb, nrm)
        acc = {m: ([], [], []) for m in ["none"] + [f"oidn {q}" for q in qualities]}
        for i in range(a.frames):
            pose_frame(fr, s, i)
            seed = render_seed(s.seed, "train", i)
            t = now()
            plain = ms.render_rgb(seed)
            t_plain = now() - t
            t = now()
            noisy, alb, nrm = ms.render_rgb_aux(seed)
            t_aux = now() - t
            outs = [("none", plain, t_plain)]
            for q in qualities:
                t = now()
                den = denoisers[q](noisy, alb, nrm)
                outs.append((f"oidn {q}", den, t_aux + now() - t))
            ref_u8 = srgb_u8(refs[i])
            for m, img, sec in outs:
                acc[m][0].append(sec)
                acc[m][1].append(rmse(img, refs[i]))
                acc[m][2].append(rmse(srgb_u8(img), ref_u8))
        rows += [(spp, m, np.mean(v[0], axis=0), float(np.mean(v[1])), float(np.mean(v[2]))) for m, v in acc.items()]
    k = 0 if a.clock == "wall" else 1
    plain = [r for r in rows if r[1] == "none"]
    sp = np.array([effective_spp(a.sampler, r[0]) for r in plain], float)  # samples really taken
    rm = np.array([r[3] for r in plain])
    t_plain = np.array([r[2][k] for r in plain])
    print(f"{'spp':>5s} {'taken':>5s} {'denoiser':13s} {'wall ms':>8s} {'CPU ms':>8s} {'RMSE lin':>9s} "
          f"{'RMSE 8bit':>9s} {'1/(MSE s)':>10s} {'plain spp, same RMSE':>21s} {'speed-up':>8s}")
    for spp, m, t, e, e8 in rows:
        n_eq = equal_error_spp(sp, rm, e)
        print(f"{spp:5d} {effective_spp(a.sampler, spp):5d} {m:13s} {t[0] * 1000:8.1f} {t[1] * 1000:8.1f} {e:9.5f} "
              f"{e8:9.3f} {efficiency(e, t[k]):10.0f} {n_eq:21.1f} {plain_seconds(sp, t_plain, n_eq) / t[k]:7.2f}x")
    floor = rm[-1] * np.sqrt(sp[-1] / a.ref_spp)
    print(f"the reference's own RMSE is about {floor:.5f} (the {int(sp[-1])}-spp row's x sqrt({int(sp[-1])} / "
          f"{a.ref_spp})); 'plain spp, same RMSE' interpolates the plain rows, beyond {int(sp[-1])} spp as "
          f"1/sqrt(spp); 'speed-up' is the plain {a.clock} time there (interpolated, proportional to spp beyond the "
          f"rows) over this row's")
    best = {}
    for r in rows:
        if r[1] not in best or efficiency(r[3], r[2][k]) > efficiency(best[r[1]][3], best[r[1]][2][k]):
            best[r[1]] = r
    for m, r in best.items():
        print(f"best 1/(MSE s) for {m:13s}: {r[0]} spp ({r[2][k] * 1000:.0f} ms {a.clock}, RMSE {r[3]:.5f})")
    top = max(best.values(), key=lambda r: efficiency(r[3], r[2][k]))
    print(f"recommendation: {top[1]} at {top[0]} spp")
    return 0

if __name__ == "__main__":
    sys.exit(main())
