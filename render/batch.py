"""Batch generation: worker processes, shard selection for batch schedulers, a Ray backend, `verify`, `bench-batch`.

Content never depends on how the work is spread: frame i of a split belongs to shard i // frames_per_shard and is a
function of the settings, the seed, the split and i only (`FrameRenderer.render`), so 1, 2 or N workers, Ray tasks or
SLURM array tasks all write the same bytes.

- Local workers (`--workers N`, N >= 2): N spawned processes (never forked: drjit/Mitsuba state must not be copied),
  each building its scene once and rendering one frame at a time as the coordinator hands them out over a pipe; the
  coordinator knows what each worker has in flight, finalizes a shard when all its frames are written, writes its
  done-file, and recycles a worker after --max-frames-per-worker frames. `--workers 1` renders in this process.
- Ray (`--backend ray`): whole shards as tasks, each calling `pipeline.render_shard` on the shared output folder.
- Shard selection (`--shard-range a:b`, `--shard i/N`) uses the global shard order of `Job.all_shards()`.
"""
from __future__ import annotations

import argparse
import os
import pickle
import signal
import sys
import time
import traceback
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path

from posepoison.core import bop
from posepoison.core.threads import cpu_cores
from .dataset_job import Job, RenderSettings
from .manifest import (ShardLock, finalize_shard, folder_sha256, merge_manifest, pending_frames, repair_shard,
                       verify_dataset, wait_for_shard)
from .pipeline import (claim_new_output, discard_failed_output, finish_run, prepare_output, render_frame, render_shard,
                       run)
from .progress import Progress

STAGES = ("scene_update", "geometry", "render", "encode_write", "other")


@dataclass
class BatchOptions:
    """How the work is spread; none of it changes the content, so none of it is in the settings fingerprint."""
    workers: int = 1
    threads: int | None = None            # per worker process or Ray task; None: max(1, cores // workers)
    backend: str = "local"                # local | ray
    ray_address: str | None = None        # None: $RAY_ADDRESS, else a local Ray instance
    max_frames_per_worker: int = 500      # a worker process is replaced after this many frames (flat memory)
    shard_range: str | None = None        # "a:b", global shard numbers, half-open
    shard_mod: str | None = None          # "i/N": every N-th shard starting at i
    processes: bool = False               # force worker processes even for --workers 1 (bench-batch)

    def threads_per_worker(self) -> int:
        return self.threads or max(1, cpu_cores() // max(self.workers, 1))

    def validate(self) -> None:
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {self.threads}")
        if self.max_frames_per_worker < 1:
            raise ValueError(f"--max-frames-per-worker must be >= 1, got {self.max_frames_per_worker}")
        if self.backend not in ("local", "ray"):
            raise ValueError(f"unknown backend {self.backend!r}; choose local or ray")


# ----------------------------------------------------------------------------------------- shard selection
def parse_shard_range(text: str, n: int) -> range:
    """'a:b' (half-open, either end may be left out) over global shard numbers 0..n-1."""
    try:
        a, b = text.split(":")
        lo = int(a) if a.strip() else 0
        hi = int(b) if b.strip() else n
    except ValueError:
        raise ValueError(f"--shard-range expects a:b (global shard numbers, b exclusive), got {text!r}") from None
    if lo < 0 or hi < lo:
        raise ValueError(f"--shard-range {text!r}: need 0 <= a <= b")
    return range(lo, min(hi, n))


def parse_shard_mod(text: str) -> tuple[int, int]:
    """'i/N': shards i, i + N, i + 2N, ... (SLURM: --shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT)."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard expects i/N (every N-th shard starting at i), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {text!r}: need N >= 1 and 0 <= i < N")
    return i, n


def select_shards(job: Job, opts: BatchOptions) -> list[tuple[str, int]]:
    """The (split, shard)s this process renders, in global order: train shards, then test_clean, test_triggered."""
    allsh = job.all_shards()
    keep = set(range(len(allsh)))
    if opts.shard_range:
        keep &= set(parse_shard_range(opts.shard_range, len(allsh)))
    if opts.shard_mod:
        i, n = parse_shard_mod(opts.shard_mod)
        keep &= {g for g in keep if g % n == i}
    return [allsh[g] for g in sorted(keep)]


# ----------------------------------------------------------------------------------------- per-stage timing
class StageTimer:
    """Wraps a MitsubaScene's methods to add up wall time per stage of the real pipeline (no reimplementation)."""

    _METHODS = {"set_camera": "scene_update", "set_lights": "scene_update", "set_object_pose": "scene_update",
                "update": "scene_update", "geometry": "geometry", "render_rgb": "render"}

    def __init__(self, mscene):
        self.acc = dict.fromkeys(STAGES, 0.0)
        for name, stage in self._METHODS.items():
            setattr(mscene, name, self._timed(getattr(mscene, name), stage))

    def _timed(self, fn, stage):
        def wrapper(*args, **kw):
            t = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                self.acc[stage] += time.perf_counter() - t
        return wrapper

    def take(self, frame_s: float, write_s: float) -> dict:
        """Stage seconds since the last call; `other` is sampling, placement checks and labels."""
        d = dict(self.acc)
        d["encode_write"] = write_s
        d["other"] = max(frame_s - sum(d[k] for k in ("scene_update", "geometry", "render")), 0.0)
        self.acc = dict.fromkeys(STAGES, 0.0)
        return d


# ----------------------------------------------------------------------------------------- local worker processes
def _picklable(e: BaseException) -> BaseException:
    try:
        pickle.dumps(e)
        return e
    except Exception:
        return RuntimeError(f"{type(e).__name__}: {e}")


def _die_with_parent(parent_pid: int) -> None:
    """Linux: have the kernel kill this worker when its coordinator dies (PR_SET_PDEATHSIG), so an orphan never
    writes into a shard whose lock a later run holds; elsewhere workers stop at their next message instead."""
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the coordinator died before prctl took effect
        os._exit(1)


def _worker_main(conn, settings: RenderSettings, threads: int, max_frames: int, parent_pid: int) -> None:
    """A worker process: build the scene once, then render the frames the coordinator sends until told to stop."""
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the coordinator decides when workers stop
    try:
        job = Job(replace(settings, threads=threads))
        timer = StageTimer(job.renderer.ms)
    except BaseException as e:
        conn.send(("error", None, _picklable(e), traceback.format_exc()))
        return
    conn.send(("ready", os.getpid()))
    try:
        for _ in range(max_frames):
            unit = conn.recv()
            if unit is None:
                break
            split, i = unit
            t0 = time.time()
            try:
                tm = {}
                render_frame(job, split, i, tm)
                stages = timer.take(tm["frame_s"][0], tm["write_s"][0])
            except BaseException as e:
                conn.send(("error", unit, _picklable(e), traceback.format_exc()))
                return
            conn.send(("frame", split, i, stages, t0, time.time()))
    except (EOFError, BrokenPipeError, OSError):
        pass  # the coordinator is gone (killed): stop; finished frames are complete on disk


class _Worker:
    def __init__(self, ctx, settings, threads, max_frames):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, settings, threads, max_frames, os.getpid()),
                                daemon=True)
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # inherited through spawn: Ctrl-C goes to the coordinator
        try:
            self.proc.start()
        finally:
            signal.signal(signal.SIGINT, old)
        child.close()
        self.unit, self.n, self.ready, self.retiring = None, 0, False, False

    def send(self, unit):
        self.unit = unit
        self.conn.send(unit)

    def stop(self, timeout: float = 3.0):
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout)
            if self.proc.is_alive():
                self.proc.kill()
        self.proc.join()
        self.conn.close()


class WorkerCrashed(RuntimeError):
    """A worker process died (killed, out of memory, a crash in native code) too often on the same frame."""


def run_local_pool(job: Job, shards, opts: BatchOptions, bar: Progress, on_frame=None) -> None:
    """Render the missing frames of `shards` with opts.workers spawned processes; finalize shards as they complete.

    The coordinator holds each shard's lock while it works on it: shards another process holds are done last,
    after waiting for their lock (usually finished by then). The output is prepared (manifest, models) only once
    the first worker has built its scene, so bad input fails with nothing written, as in the single-process path.
    """
    locks, busy = {}, []
    try:
        for key in shards:
            lock = ShardLock(job.s.out, *key)
            if lock.acquire(blocking=False):
                locks[key] = lock
            else:
                busy.append(key)
        _pool_round(job, [k for k in shards if k in locks], opts, bar, on_frame, locks)
        for key in busy:
            locks[key] = wait_for_shard(job, key, quiet=not bar.enabled)
        if busy:
            _pool_round(job, busy, opts, bar, on_frame, locks)
    finally:
        for lock in locks.values():
            lock.release()


def _pool_round(job: Job, shards, opts: BatchOptions, bar: Progress, on_frame, locks: dict) -> None:
    """run_local_pool's work on shards whose locks it holds; a shard's lock is released once it is finalized."""
    import multiprocessing as mp
    from multiprocessing.connection import wait
    ctx = mp.get_context("spawn")
    remaining, units = {}, deque()
    for split, sh in shards:  # shard by shard, so shards complete (and are finalized) in order
        repair_shard(job, split, sh, quiet=not bar.enabled)
        todo = pending_frames(job, split, sh)
        remaining[(split, sh)] = set(todo)
        bar.skip(len(job.shard_frames(split, sh)) - len(todo))
        units.extend((split, i) for i in todo)
    n_workers = min(opts.workers, len(units))
    threads, retries, workers, prepared = opts.threads_per_worker(), {}, [], False
    settings = job.s

    def finalize_ready():
        for key in [k for k, v in remaining.items() if not v]:
            finalize_shard(job, *key)
            del remaining[key]
            locks.pop(key).release()

    if n_workers == 0:
        prepare_output(job)
        finalize_ready()
        return
    try:
        workers = [_Worker(ctx, settings, threads, opts.max_frames_per_worker) for _ in range(n_workers)]
        while units or any(w.unit is not None for w in workers):
            by_conn = {w.conn: w for w in workers}
            by_sentinel = {w.proc.sentinel: w for w in workers}
            for obj in wait(list(by_conn) + list(by_sentinel)):
                w = by_conn.get(obj) or by_sentinel.get(obj)
                if w not in workers:
                    continue
                msg = None
                if w.conn.poll():
                    try:
                        msg = w.conn.recv()
                    except (EOFError, OSError):
                        msg = None
                if msg is None:
                    if w.proc.is_alive() and obj is not w.proc.sentinel:
                        continue
                    # the process ended: retired after its quota, or died with a frame in flight
                    w.proc.join()
                    workers.remove(w)
                    if not w.ready:
                        raise WorkerCrashed(f"a worker process died (exit code {w.proc.exitcode}) while building "
                                            f"the scene")
                    if w.unit is not None:  # requeue its frame (killed or out of memory), a bounded number of times
                        retries[w.unit] = retries.get(w.unit, 0) + 1
                        if retries[w.unit] > 2:
                            raise WorkerCrashed(f"worker processes died {retries[w.unit]} times (last exit code "
                                                f"{w.proc.exitcode}) while rendering {w.unit[0]} frame {w.unit[1]}")
                        units.appendleft(w.unit)
                    w.stop()
                    if units and len(workers) < n_workers:
                        workers.append(_Worker(ctx, settings, threads, opts.max_frames_per_worker))
                    break  # the worker lists changed: wait again
                kind = msg[0]
                if kind == "error":
                    _, unit, exc, tb = msg
                    from .frame import PlacementError
                    from .scene_spec import SceneError
                    if isinstance(exc, (ValueError, FileNotFoundError, PlacementError, SceneError)):
                        raise exc  # bad input: the CLI names it and exits 2
                    raise RuntimeError(f"a worker failed on {unit}: {exc!r}\n{tb}")
                if kind == "ready":
                    w.ready = True
                    if not prepared:
                        prepare_output(job)
                        finalize_ready()  # shards whose frames were all written before an interruption
                        prepared = True
                elif kind == "frame":
                    _, split, i, stages, t0, t1 = msg
                    w.unit, w.n = None, w.n + 1
                    key = (split, job.shard_of(i)[0])
                    remaining[key].discard(i)
                    bar.update()
                    if on_frame is not None:
                        on_frame(w.proc.pid, stages, t0, t1)
                    finalize_ready()
                    bop.fault_point("after_frames")
                if w.n >= opts.max_frames_per_worker:
                    continue  # it exits by itself; its sentinel brings the replacement
                if units:
                    w.send(units.popleft())
                elif w.unit is None and not w.retiring:
                    w.retiring = True
                    w.conn.send(None)
        finalize_ready()
    finally:
        for w in workers:
            w.stop()


# ----------------------------------------------------------------------------------------- Ray
_RAY_JOBS: dict = {}


def _ray_render_shard(settings: RenderSettings, split: str, shard: int, threads: int):
    """A Ray task: render one whole shard into the shared folder (the scene is built once per Ray worker process)."""
    import hashlib
    import json
    key = hashlib.sha256(json.dumps(settings.fingerprint_dict(), sort_keys=True, default=str).encode()).hexdigest()
    job = _RAY_JOBS.get(key)
    if job is None:
        _RAY_JOBS.clear()
        job = _RAY_JOBS[key] = Job(replace(settings, threads=threads))
    n = len(job.shard_frames(split, shard))
    lock = ShardLock(settings.out, split, shard)
    lock.acquire(blocking=True)
    try:  # the driver has repaired the shard already (repair_shard) under this lock
        todo = len(pending_frames(job, split, shard))
        h = render_shard(job, split, shard)
    finally:
        lock.release()
    return split, shard, h, todo, n - todo


def import_ray():
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray needs Ray, which is not installed: pip install 'posepoison[ray]'") from None
    return ray


def start_ray(ray, address: str | None) -> bool:
    """Join the Ray cluster at `address`, else $RAY_ADDRESS, else start a local instance with this machine's cores,
    unless Ray is up already; returns whether this call started it (and should shut it down)."""
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=cpu_cores(), include_dashboard=False, log_to_driver=False)
    return True


def run_ray(job: Job, shards, opts: BatchOptions, bar: Progress) -> None:
    """Render whole shards as Ray tasks (num_cpus = threads each) on $RAY_ADDRESS / --ray-address or a local Ray."""
    ray = import_ray()
    job.model_meshes()
    prepare_output(job)
    threads = opts.threads_per_worker()
    started = start_ray(ray, opts.ray_address)
    settings = replace(job.s, out=str(Path(job.s.out).resolve()))  # the folder every node sees (shared filesystem)
    task = ray.remote(_ray_render_shard).options(num_cpus=threads, max_retries=2)
    refs = {}
    try:
        for split, sh in shards:
            lock = ShardLock(job.s.out, split, sh)
            lock.acquire(blocking=True)
            try:
                repair_shard(job, split, sh, quiet=not bar.enabled)
                todo = pending_frames(job, split, sh)
                if not todo:  # nothing to render: finalize here, no task
                    bar.skip(len(job.shard_frames(split, sh)))
                    finalize_shard(job, split, sh)
                    continue
            finally:
                lock.release()
            refs[task.remote(settings, split, sh, threads)] = (split, sh)
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=5.0)
            for r in ready:
                refs.pop(r)
                _, _, _, rendered, skipped = ray.get(r)
                bar.skip(skipped)
                bar.update(rendered)
                job.changed = job.changed or rendered > 0
    finally:
        for r in refs:
            ray.cancel(r, force=True)
        if started:
            ray.shutdown()


# ----------------------------------------------------------------------------------------- entry
def run_batch(job: Job, opts: BatchOptions, progress: bool = True) -> dict:
    """Render the selected shards with the chosen backend; returns the manifest (complete, or with missing_shards)."""
    opts.validate()
    shards = select_shards(job, opts)
    job.check_output()  # a conflicting folder is refused before any worker starts
    if opts.backend == "local" and opts.workers == 1 and not opts.processes:
        job.s.threads = opts.threads_per_worker()
        return run(job, progress, shards)
    bar = Progress(sum(len(job.shard_frames(sp, sh)) for sp, sh in shards), "render", progress)
    old_term = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):  # scancel / kill: stop the workers as Ctrl-C does
        raise KeyboardInterrupt

    try:
        signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread
        old_term = None
    claim_new_output(job)
    try:
        if opts.backend == "ray":
            run_ray(job, shards, opts, bar)
        else:
            run_local_pool(job, shards, opts, bar)
    except BaseException:
        discard_failed_output(job)
        raise
    finally:
        bar.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    return finish_run(job, bar, progress, workers=opts.workers, threads=opts.threads_per_worker(),
                      backend=opts.backend, shards_this_run=len(shards))


def verify_main(argv=None) -> int:
    """`render-poison verify OUT`: check every shard, merge the done-files into a complete manifest.json."""
    p = argparse.ArgumentParser(prog="render-poison verify",
                                description="Check that every shard of a dataset is complete and that every frame's "
                                            "files match the sha256 recorded when they were written, then merge the "
                                            "per-shard done-files into manifest.json (complete: true). Exit 1 with "
                                            "the missing shards and the damaged frames (shard, frame, file) "
                                            "otherwise; exit 2 if the folder is not a render-poison dataset.")
    p.add_argument("out", help="dataset folder")
    a = p.parse_args(argv)
    out = Path(a.out)
    problem = _not_a_render_dataset(out)
    if problem:
        print(f"render-poison verify: error: {problem}", file=sys.stderr)
        return 2
    missing, bad = verify_dataset(out)
    for b in bad:
        print(f"damaged: {b}", file=sys.stderr)
    if missing:
        print(f"missing {len(missing)} shard(s): {' '.join(missing)}", file=sys.stderr)
    if missing or bad:
        print("rerun the render command (same settings, any --shard-range covering them; --repair says so "
              "explicitly) to render the missing shards and exactly the damaged frames again", file=sys.stderr)
        return 1
    old = bop.load_json(out / "manifest.json")
    man, _ = merge_manifest(out, None, old.get("run"))  # keeps the last run's (non-content) fields
    print(f"{out}: complete, {len(man['shards'])} shard(s), {man['frames_total']} frames; manifest.json merged")
    return 0


def _not_a_render_dataset(out: Path) -> str | None:
    """Why `out` is not a dataset that render-poison verify can check (with what to do instead), or None."""
    man_path = out / "manifest.json"
    if not man_path.is_file():
        return f"{out} holds no posepoison manifest.json; give the folder render-poison --out wrote"
    try:
        man = bop.load_json(man_path)
    except (ValueError, UnicodeDecodeError) as e:
        return f"{e}; the dataset's identity is lost: render it again into a new --out"
    fmt = man.get("format") if isinstance(man, dict) else None
    if fmt == "posepoison-poison-bop/1":
        return (f"{out} is a poison-bop output (manifest format {fmt}), not a render-poison dataset, and has no "
                f"shards or done-files to verify; verify the dataset it was made from ({man.get('input', '?')}), "
                f"or rerun poison-bop to make it again")
    if fmt != "posepoison-bop/1":
        return f"{man_path} is not a render-poison manifest (format {fmt!r}); give the folder render-poison --out wrote"
    return None


# ----------------------------------------------------------------------------------------- bench-batch
def bench_batch_main(argv=None) -> int:
    """`render-poison bench-batch SCENE.xml`: frames/min and per-stage times for several workers x threads layouts."""
    from posepoison.core.camera import parse_size_arg
    from .bench import scratch_dir
    from .cli import defines_from_args
    p = argparse.ArgumentParser(prog="render-poison bench-batch", description=bench_batch_main.__doc__)
    p.add_argument("scene", help="scene XML, as render-poison reads it")
    p.add_argument("--frames", type=int, default=10, help="frames per layout")
    p.add_argument("--spp", type=int, default=16, help="samples per pixel")
    p.add_argument("--size", default="320x240", metavar="WxH", help="image size")
    p.add_argument("--variant", default=None, help="Mitsuba variant (default: as render-poison chooses)")
    p.add_argument("--layouts", default="1x2,2x1,1x1",
                   help="comma-separated WORKERSxTHREADS: --workers processes x --threads each")
    p.add_argument("-D", dest="defines", action="append", default=[], metavar="name=value",
                   help="override a <default> parameter of the scene, as render-poison -D")
    a = p.parse_args(argv)
    import numpy as np
    layouts = [tuple(int(x) for x in t.split("x")) for t in a.layouts.split(",")]
    print(f"scene {a.scene}: {a.size}, {a.spp} spp, {a.frames} frames per layout, {cpu_cores()} cores; "
          f"each layout in fresh spawned worker processes (scene build and kernel compile included in wall)")
    hashes = {}
    for nw, nt in layouts:
        out = scratch_dir(f"pp-bench-batch-{nw}x{nt}-")
        s = RenderSettings(scene=a.scene, out=out, frames=a.frames, test_frames=0, spp=a.spp,
                           size=parse_size_arg(a.size), variant=a.variant,
                           defines=defines_from_args(a.defines, a.scene), frames_per_shard=a.frames)
        job = Job(s)
        frames = []
        bar = Progress(a.frames, f"{nw}x{nt}", enabled=False)
        t0 = time.time()
        run_local_pool(job, job.all_shards(), BatchOptions(workers=nw, threads=nt, processes=True), bar,
                       on_frame=lambda pid, st, s0, s1: frames.append((pid, st, s0, s1)))
        wall = time.time() - t0
        first = {}
        for f in sorted(frames, key=lambda f: f[3]):
            first.setdefault(f[0], f)
        steady = [f for f in frames if f is not first[f[0]]]  # every worker's first frame (kernel compile) left out
        span = max(f[3] for f in steady) - min(f[2] for f in steady) if steady else float("nan")
        st = {k: np.mean([f[1][k] for f in steady]) * 1000 for k in STAGES} if steady else {}
        hashes[(nw, nt)] = folder_sha256(Path(out) / "train" / "000000")
        print(f"{nw} worker(s) x {nt} thread(s): wall {wall:.1f} s -> {60 * a.frames / wall:.1f} frames/min overall; "
              f"steady {60 * len(steady) / span:.1f} frames/min over {len(steady)} frames")
        print("    ms/frame per worker: " + ", ".join(f"{k} {v:.0f}" for k, v in st.items()))
    same = len(set(hashes.values())) == 1
    print(f"outputs byte-identical across layouts: {'yes' if same else 'NO'}")
    return 0 if same else 1
