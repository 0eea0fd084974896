"""From a Job to a complete dataset: the output folder claimed and prepared, frames rendered shard by shard.

A run that fails before its first frame removes what it created. Frames are written atomically and a rerun of the
same command resumes where it stopped and renders damaged frames of finished shards again; other settings, or other
content of the input files (the manifest's `inputs` hashes), into the same folder are refused (Job.check_output).
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from posepoison.core import bop
from .dataset_job import Job
from .manifest import (DONE_DIR, LOCK_DIR, ShardLock, finalize_shard, locked_shards, merge_manifest, pending_frames,
                       repair_shard)
from .progress import Progress


def _create_exclusive(path: Path, obj) -> bool:
    """Write JSON to `path` only if it does not exist yet (atomic; safe against a concurrent creator)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(bop.dumps_json(obj))
    try:
        os.link(tmp, path)
        return True
    except FileExistsError:
        return False
    finally:
        tmp.unlink(missing_ok=True)


def claim_new_output(job: Job) -> None:
    """Note what a run on a new dataset will create (the folder and missing parents, or, for an existing empty
    folder, its contents) so that discard_failed_output can remove exactly that if the run fails before any frame."""
    out = Path(job.s.out).absolute()
    if job.check_output() != "new":
        return
    top = out
    while not top.parent.exists():
        top = top.parent
    job.created = {"root": top if not out.exists() else None, "manifest": False}


def prepare_output(job: Job) -> str:
    """Check the folder (DatasetConflict), create it with a partial manifest when new, write models/ and camera.json
    (not for a finished dataset: they are left as they are).

    Returns the state check_output found. Several processes may call this at once on the same folder.
    """
    state = job.check_output()
    job.warn_weak_offset()
    out = Path(job.s.out)
    if state == "new":
        out.mkdir(parents=True, exist_ok=True)
        if _create_exclusive(out / "manifest.json", {**job.manifest_base(), "complete": False, "shards": {}}):
            if job.created is not None:
                job.created["manifest"] = True
        else:
            job.check_output()  # another process created it first: it must be this dataset
    if state != "done":
        write_models(job)
        bop.write_json_atomic(out / "camera.json", bop.dataset_camera_entry(job.intr.K, *job.intr.size))
    return state


def discard_failed_output(job: Job) -> bool:
    """After a failed run: remove what it created for a new dataset if no frame of it is complete and no other
    process works in it (holds a shard lock or created the manifest). Returns whether anything was removed."""
    import shutil
    c, out = job.created, Path(job.s.out)
    if c is None or not out.is_dir():
        return False
    if (out / "manifest.json").exists() and not c["manifest"]:
        return False  # another process's dataset
    if any(out.glob(f"*/*/{bop.SHA_FILE}")) or any(out.glob("*/*/.frames/*.json")) or any(out.glob(f"{DONE_DIR}/*")):
        return False  # finished frames: keep them, the same command resumes
    if any(ShardLock.held_elsewhere(p) for p in (out / LOCK_DIR).glob("*.lock")):
        return False  # another process is rendering here
    if c["root"] is not None:
        shutil.rmtree(c["root"], ignore_errors=True)
    else:
        for q in out.iterdir():
            shutil.rmtree(q, ignore_errors=True) if q.is_dir() and not q.is_symlink() else q.unlink(missing_ok=True)
    return True


def write_models(job: Job) -> None:
    """models/obj_NNNNNN.ply (mm, the frame the poses refer to, with vertex normals) and models/models_info.json, and
    the same in models_eval/, where bop_toolkit's evaluation (eval_calc_errors, MSSD / MSPD) looks for its models."""
    from .meshes import diameter
    root = Path(job.s.out)
    info = {}
    meshes = job.model_meshes()
    from .frame import load_distractors
    models = [(o.obj_id, meshes[r], o.symmetric) for r, o in job.spec.objects.items()]
    models += [(d.obj_id, d.mesh, False) for d in load_distractors(
        job.spec, job.s.randomization, {r: o.obj_id for r, o in job.spec.objects.items()}, with_stable=False)
        if d.obj_id is not None]
    for obj_id, m, symmetric in models:
        bop.write_dataset_model(root, obj_id, m.vertices_mm, m.faces, m.colors_u8)
        info[str(obj_id)] = bop.models_info_entry(m.vertices_mm, diameter(m.vertices_mm), symmetric)
    bop.write_models_info(root, info)


def render_frame(job: Job, split: str, i: int, timings: dict | None = None) -> None:
    """Render frame i of a split into its shard folder (images first, its record last: complete from then on)."""
    shard, im_id = job.shard_of(i)
    writer = bop.SceneWriter(job.shard_dir(split, shard), write_exr=job.s.write_exr)
    t0 = time.perf_counter()
    fr = job.renderer
    if fr.has_trigger:
        # Every frame starts from the same hidden-trigger state (a fresh scene shows it at its XML pose), so a frame is
        # a function of (seed, split, i) whatever the process rendered before (see mitsuba_adapter.HIDDEN_POINT_M).
        fr.ms.set_object_pose("trigger", None)
        fr.ms.update()
    rec = fr.render(split, i, i in job.triggered_set(split))
    t1 = time.perf_counter()
    rec.im_id = im_id
    writer.write_frame(rec)
    job.changed = True
    if timings is not None:
        timings.setdefault("frame_s", []).append(t1 - t0)
        timings.setdefault("write_s", []).append(time.perf_counter() - t1)


def render_shard(job: Job, split: str, shard: int, progress: Progress | None = None, timings: dict | None = None) -> str:
    """Repair or render the missing frames of one shard and finalize it; returns the shard's folder hash.

    Call with the shard's lock held (locked_shards, ShardLock).
    """
    repair_shard(job, split, shard, quiet=progress is None or not progress.enabled)
    todo = pending_frames(job, split, shard)
    if progress:
        progress.skip(len(job.shard_frames(split, shard)) - len(todo))
    for i in todo:
        render_frame(job, split, i, timings)
        bop.fault_point("after_frames")
        if progress:
            progress.update()
    return finalize_shard(job, split, shard)


def run(job: Job, progress: bool = True, shards: list[tuple[str, int]] | None = None) -> dict:
    """Render every missing frame of the chosen shards (default: all) in this process; returns the manifest.

    When the whole dataset is done afterwards, manifest.json is complete; otherwise the returned manifest has
    `complete: False` and `missing_shards`.
    """
    job.renderer  # load the scene before touching the output (bad meshes fail here, nothing written)
    claim_new_output(job)
    shards = job.all_shards() if shards is None else shards
    total = sum(len(job.shard_frames(sp, sh)) for sp, sh in shards)
    bar = Progress(total, "render", progress)
    try:
        prepare_output(job)
        for split, sh in locked_shards(job, shards, quiet=not progress):
            render_shard(job, split, sh, bar)
    except BaseException:
        discard_failed_output(job)
        raise
    finally:
        bar.close()
    return finish_run(job, bar, progress, workers=1, threads=job.s.threads, backend="local", shards_this_run=len(shards))


def finish_run(job: Job, bar: Progress, progress: bool, **run_info) -> dict:
    """Merge the done-files into the manifest, print the run summary; the manifest lists missing shards, if any.

    A finished dataset that this run did not touch keeps its manifest byte for byte.
    """
    old = bop.load_json(Path(job.s.out) / "manifest.json")
    if old.get("complete") and not job.changed:
        man, missing = merge_manifest(job.s.out, job.manifest_base(), old.get("run"), write=False)
    else:
        man, missing = merge_manifest(job.s.out, job.manifest_base(), {**bar.stats(), **run_info})
    if progress:
        print(bar.summary(), file=sys.stderr, flush=True)
    if missing:
        man["missing_shards"] = missing
    return man
