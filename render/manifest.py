"""A dataset folder's record of itself: content hashes, per-shard done-files and locks, repair, manifest, verify.

A shard is complete once its done-file `.done/<split>_<shard>.json` exists: it is written (atomically) after the
shard folder is finalized and names the folder's hash. Only the process holding a shard's lock
(`.locks/<split>_<shard>.lock`) renders, repairs or finalizes it, so processes on overlapping shard sets never
write the same shard at once; the manifest's shard list is merged from the done-files (`merge_manifest`). Every
frame's files are checked against the sha256 in the shard's scene_sha256.json (`repair_shard`, `verify_dataset`).

Functions taking a `job` need only its output folder and shard numbering (render/dataset_job.py's Job).
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from posepoison.core import bop

if TYPE_CHECKING:
    from .dataset_job import Job

# split folders of a dataset, in the global shard order
SPLITS = ("train", "test_clean", "test_triggered")


def file_sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def folder_sha256(folder) -> str:
    """Hash over the relative names and bytes of every file in a folder (sorted)."""
    h = hashlib.sha256()
    folder = Path(folder)
    for p in sorted(q for q in folder.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(folder)).encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def changed_inputs(old_manifest: dict, inputs: dict) -> list[str]:
    """What differs between a manifest's input hashes and the current ones: ['PATH changed', 'PATH is new', ...]."""
    if "inputs" not in old_manifest:  # a manifest from before input hashing: only the scene file was hashed
        scene = old_manifest.get("settings", {}).get("scene")
        old = {scene: old_manifest["scene_sha256"]} if scene and "scene_sha256" in old_manifest else {}
        inputs = {k: v for k, v in inputs.items() if k in old}
    else:
        old = old_manifest["inputs"]
    out = [f"{p} changed (sha256 {old[p][:12]} -> {inputs[p][:12]})" for p in sorted(old) if p in inputs
           and old[p] != inputs[p]]
    out += [f"{p} is missing or no longer used" for p in sorted(set(old) - set(inputs))]
    out += [f"{p} is new" for p in sorted(set(inputs) - set(old))]
    return out


DONE_DIR = ".done"
LOCK_DIR = ".locks"  # <split>_<shard>.lock: held (flock) by the one process that renders or finalizes the shard
NON_CONTENT_KEYS = ("run", "wall_s_last_run")  # manifest fields that describe a run, not the dataset


def shard_name(split: str, shard: int) -> str:
    return f"{split}/{shard:06d}"


def done_path(out, split: str, shard: int) -> Path:
    return Path(out) / DONE_DIR / f"{split}_{shard:06d}.json"


def read_done(out, split: str, shard: int) -> dict | None:
    p = done_path(out, split, shard)
    try:
        return json.loads(p.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def manifest_content(man: dict) -> dict:
    """The manifest without its run fields (wall time, frame counts of the last run): equal for equal datasets."""
    return {k: v for k, v in man.items() if k not in NON_CONTENT_KEYS}


def expected_shards(man: dict) -> list[tuple[str, int]]:
    """Every (split, shard) a manifest's dataset holds, in the global shard order (train, test_clean, test_triggered)."""
    return [(split, sh) for split in SPLITS if split in man["splits"] for sh in range(man["splits"][split]["shards"])]


def pending_frames(job: Job, split: str, shard: int) -> list[int]:
    """Frame indices of a shard still to render (no record yet); [] for a finalized shard."""
    writer = bop.SceneWriter(job.shard_dir(split, shard))
    if writer.is_finalized():
        return []
    done = writer.completed_frames()
    return [i for i in job.shard_frames(split, shard) if job.shard_of(i)[1] not in done]


def _remove_stale_temps(folder: Path) -> None:
    """Temporary files a killed writer left behind (`.NAME.xxxx.tmp`): never part of a complete frame."""
    for p in folder.rglob(".*"):
        if p.is_file() and ".tmp" in p.name and p.parent.name != ".frames":
            p.unlink(missing_ok=True)


class ShardLock:
    """An exclusive OS lock (flock) on one shard: whoever holds it alone renders, repairs or finalizes the shard.

    The kernel drops it when the process ends, however it ends, so a killed run never leaves a shard locked.
    """

    def __init__(self, out, split: str, shard: int, path: Path | None = None):
        self.path = path or Path(out) / LOCK_DIR / f"{split}_{shard:06d}.lock"
        self.fd = None

    @classmethod
    def held_elsewhere(cls, path: Path) -> bool:
        """Whether another process holds the lock file `path` now."""
        lock = cls(None, "", 0, path)
        if lock.acquire(blocking=False):
            lock.release()
            return False
        return True

    def acquire(self, blocking: bool) -> bool:
        import fcntl
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            return False
        self.fd = fd
        return True

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing the descriptor releases the flock
            self.fd = None


def locked_shards(job: Job, shards, quiet: bool = False):
    """Yield the shards with their lock held (released when the caller moves on): first those no other process
    holds, then, waiting for each, those another process was rendering (finished by then, or resumed here)."""
    busy = []
    for key in shards:
        lock = ShardLock(job.s.out, *key)
        if not lock.acquire(blocking=False):
            busy.append(key)
            continue
        try:
            yield key
        finally:
            lock.release()
    for key in busy:
        lock = wait_for_shard(job, key, quiet)
        try:
            yield key
        finally:
            lock.release()


def wait_for_shard(job: Job, key: tuple[str, int], quiet: bool = False) -> ShardLock:
    """Block until this process holds the lock of shard `key` (split, shard), saying why it waits."""
    if not quiet:
        print(f"waiting for {shard_name(*key)}: another process is rendering it", file=sys.stderr, flush=True)
    lock = ShardLock(job.s.out, *key)
    lock.acquire(blocking=True)
    return lock


def shard_damage(out, split: str, shard: int, n_frames: int) -> list[tuple]:
    """SceneWriter.damage of a finalized shard; a shard written before per-frame hashes (no scene_sha256.json)
    counts as intact when its folder hash equals its done-file's."""
    d = Path(out) / split / f"{shard:06d}"
    problems = bop.SceneWriter(d).damage(n_frames)
    if problems and not (d / bop.SHA_FILE).exists() and len(problems) == 1:
        rec = read_done(out, split, shard)
        if rec is not None and folder_sha256(d) == rec["sha256"]:
            return []
    return problems


def describe_damage(name: str, problems: list[tuple]) -> list[str]:
    """One line per problem: 'train/000002 frame 0: rgb/000000.png differs from its recorded sha256'."""
    return [f"{name}{'' if im is None else f' frame {im}'}: {rel + ' ' if rel else ''}{why}"
            for im, rel, why in problems]


def repair_shard(job: Job, split: str, shard: int, quiet: bool = False) -> list[int]:
    """Check a finalized shard's files against their recorded hashes; reopen a damaged one so that exactly its
    damaged frames count as not rendered (all of them when a scene JSON or the hash file is damaged). Returns the
    frames to render again. Call with the shard's lock held."""
    writer = bop.SceneWriter(job.shard_dir(split, shard))
    if not writer.is_finalized():
        return []
    n = len(job.shard_frames(split, shard))
    problems = shard_damage(job.s.out, split, shard, n)
    if not problems:
        return []
    bad = set(range(n)) if any(im is None for im, _, _ in problems) else {im for im, _, _ in problems}
    if not quiet:
        for line in describe_damage(shard_name(split, shard), problems)[:20]:
            print(f"damaged: {line}", file=sys.stderr)
        print(f"{shard_name(split, shard)}: rendering {len(bad)} damaged frame(s) again", file=sys.stderr, flush=True)
    done_path(job.s.out, split, shard).unlink(missing_ok=True)  # not complete until finalized again
    writer.reopen(set(range(n)) - bad)
    job.changed = True
    first = job.shard_frames(split, shard).start
    return sorted(first + im for im in bad)


def finalize_shard(job: Job, split: str, shard: int) -> str:
    """Gather a shard whose frames are all written into its scene JSONs, write its done-file; returns its hash.

    Call only when no process is writing frames of this shard. A finalized shard with a done-file is not rehashed.
    """
    writer = bop.SceneWriter(job.shard_dir(split, shard), write_exr=job.s.write_exr)
    if writer.is_finalized():
        rec = read_done(job.s.out, split, shard)
        if rec is not None:
            return rec["sha256"]
    else:
        missing = pending_frames(job, split, shard)
        if missing:
            raise RuntimeError(f"{shard_name(split, shard)}: frames {missing[:5]} are missing; cannot finalize")
        _remove_stale_temps(writer.dir)
        writer.finalize()
    h = folder_sha256(writer.dir)
    bop.write_json_atomic(done_path(job.s.out, split, shard),
                          {"split": split, "shard": shard, "frames": len(job.shard_frames(split, shard)), "sha256": h})
    return h


def merge_manifest(out, base: dict | None = None, run_info: dict | None = None,
                   write: bool = True) -> tuple[dict, list[str]]:
    """Merge the done-files into manifest.json; returns (manifest, names of shards not done yet).

    The manifest is rewritten (atomically) only when every shard is done, so a process that sees a partial set never
    overwrites a complete manifest; concurrent complete merges write identical content.
    """
    out = Path(out)
    man = dict(base) if base is not None else manifest_content(bop.load_json(out / "manifest.json"))
    shards, missing = {}, []
    for split, sh in expected_shards(man):
        rec = read_done(out, split, sh)
        if rec is None:
            missing.append(shard_name(split, sh))
        else:
            shards[shard_name(split, sh)] = rec["sha256"]
    man.update(complete=not missing, shards=shards, frames_total=sum(v["frames"] for v in man["splits"].values()))
    if run_info is not None:
        man["run"] = run_info
        man["wall_s_last_run"] = run_info.get("wall_s")
    if not missing and write:
        for split in (sp for sp, v in man["splits"].items() if sp.startswith("test") and v["frames"] > 0):
            # bop_toolkit's targets, one file per test split
            bop.write_split_targets(out, split)
        bop.write_json_atomic(out / "manifest.json", man)
    return man, missing


def verify_dataset(out) -> tuple[list[str], list[str]]:
    """Check every shard of a dataset: finalized, every frame's files equal to their recorded hashes, folder hash
    equal to its done-file. Returns (missing shards, damage lines naming shard, frame and file)."""
    out = Path(out)
    man = bop.load_json(out / "manifest.json")
    fps = man["settings"]["frames_per_shard"]
    missing, bad = [], []
    for split, sh in expected_shards(man):
        name, d = shard_name(split, sh), out / split / f"{sh:06d}"
        rec = read_done(out, split, sh)
        n_expected = min(fps, man["splits"][split]["frames"] - sh * fps)
        if not bop.SceneWriter(d).is_finalized():
            missing.append(name)
            continue
        problems = shard_damage(out, split, sh, n_expected)
        bad += describe_damage(name, problems)
        if rec is None:
            missing.append(name)
        if problems or rec is None:
            continue
        extra = bop.SceneWriter(d).unrecorded_files()
        if extra:
            bad += [f"{name}: {rel} was not written by render-poison (not in {bop.SHA_FILE}); remove it"
                    for rel in extra]
            continue
        n = len(bop.load_json(d / "scene_gt.json"))
        h = folder_sha256(d)
        if n != n_expected:
            bad.append(f"{name}: {n} frames, expected {n_expected}")
        elif h != rec["sha256"]:
            bad.append(f"{name}: folder hash {h[:12]} differs from its done-file's {rec['sha256'][:12]} "
                       f"(a file was added or removed)")
        elif man.get("shards", {}).get(name, h) != h:
            bad.append(f"{name}: folder hash {h[:12]} differs from the manifest's {man['shards'][name][:12]}")
    return missing, bad
