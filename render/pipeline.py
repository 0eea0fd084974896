"""From a scene file and settings to a complete dataset: validation, models/, splits of shard folders, manifest.

Everything that can be wrong with the input is checked before the output folder is touched. Frames are written
atomically and a rerun of the same command resumes where it stopped; other settings into the same folder are refused.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from posepoison.attack.offset import AttackOffset
from posepoison.attack.placement import PlacementPolicy
from posepoison.attack.selection import poisoned_indices, validate_rate

from . import bop
from .camera import Intrinsics
from .sampling import LightConfig, PlacementConfig, ViewConfig
from .scene_spec import SceneError, load_scene_spec

STANDIN_DIR = Path(__file__).resolve().parents[1] / "scenes" / "standins"
SPLITS = ("train", "test_clean", "test_triggered")


class DatasetConflict(RuntimeError):
    """The output folder holds something other than this dataset."""


@dataclass
class RenderSettings:
    scene: str
    out: str = "out"
    frames: int = 16
    test_frames: int | None = None      # None: a quarter of --frames
    spp: int = 64
    seed: int = 0
    K: tuple | None = None               # fx, fy, cx, cy
    size: tuple | None = None            # W, H
    variant: str | None = None
    defines: dict = field(default_factory=dict)
    poison_rate: float = 0.0
    offset: AttackOffset = field(default_factory=AttackOffset)
    trigger_policy: PlacementPolicy = field(default_factory=PlacementPolicy)
    view: ViewConfig = field(default_factory=ViewConfig)
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    lights: LightConfig = field(default_factory=LightConfig)
    frames_per_shard: int = 1000
    sampler: str = "multijitter"
    threads: int | None = None
    write_exr: bool = False
    splits: tuple | None = None           # None: train + test_clean (+ test_triggered when the scene has a trigger)

    def fingerprint_dict(self) -> dict:
        """Settings that decide the content (not where it goes or how fast)."""
        d = asdict(self)
        for k in ("out", "threads"):
            d.pop(k)
        d["scene"] = str(Path(self.scene).resolve())
        return d


def validate_settings(s: RenderSettings) -> None:
    if s.frames < 0:
        raise ValueError(f"--frames must be >= 0, got {s.frames}")
    if s.spp <= 0:
        raise ValueError(f"--spp must be a positive number of samples per pixel, got {s.spp}")
    if s.test_frames is not None and s.test_frames < 0:
        raise ValueError(f"--test-frames must be >= 0, got {s.test_frames}")
    if s.frames_per_shard <= 0:
        raise ValueError(f"--frames-per-shard must be positive, got {s.frames_per_shard}")
    validate_rate(s.poison_rate)
    if s.sampler not in ("multijitter", "stratified", "independent", "ldsampler", "orthogonal"):
        raise ValueError(f"unknown sampler {s.sampler!r}")


def split_sizes(s: RenderSettings, has_trigger: bool) -> dict:
    n_test = s.test_frames if s.test_frames is not None else s.frames // 4
    sizes = {"train": s.frames, "test_clean": n_test}
    if has_trigger:
        sizes["test_triggered"] = n_test
    if s.splits is not None:
        unknown = set(s.splits) - set(SPLITS)
        if unknown:
            raise ValueError(f"unknown split(s) {sorted(unknown)}; choose from {SPLITS}")
        sizes = {k: v for k, v in sizes.items() if k in s.splits}
    return sizes


def resolve_intrinsics(spec, s: RenderSettings) -> Intrinsics:
    base = spec.intrinsics or Intrinsics.from_fov_x(50.0, 640, 480)
    W, H = s.size if s.size else base.size
    if s.K is not None:
        return Intrinsics(*s.K, W, H)
    if s.size and base.size != (W, H):  # keep the field of view when only the size changes
        return base.scaled(W / base.width, H / base.height)
    return base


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


def package_versions() -> dict:
    import importlib.metadata as md
    out = {"python": platform.python_version()}
    for name in ("posepoison", "mitsuba", "drjit", "numpy", "trimesh", "opencv-python-headless", "OpenEXR", "scipy"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    return out


def uses_standins(spec) -> list[str]:
    return [r for r, o in spec.objects.items() if STANDIN_DIR in o.mesh_path.parents]


class Progress:
    """A tqdm bar on a terminal, plain periodic lines otherwise."""

    def __init__(self, total: int, desc: str, enabled: bool = True):
        self.total, self.n, self.t0, self.last = total, 0, time.time(), 0.0
        self.enabled = enabled
        self.bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=desc, unit="frame")
        self.desc = desc

    def update(self, k: int = 1):
        self.n += k
        if self.bar is not None:
            self.bar.update(k)
        elif self.enabled:
            now = time.time()
            if now - self.last > 10 or self.n == self.total:
                rate = self.n / max(now - self.t0, 1e-9)
                eta = (self.total - self.n) / rate if rate > 0 else float("inf")
                print(f"[{self.desc}] {self.n}/{self.total} frames, {rate * 60:.1f} frames/min, ETA {eta:.0f} s",
                      file=sys.stderr, flush=True)
                self.last = now

    def close(self):
        if self.bar is not None:
            self.bar.close()


class Job:
    """A validated rendering job: the scene loaded once, ready to render any frame of any split."""

    def __init__(self, s: RenderSettings):
        from .variant import select_variant
        validate_settings(s)
        self.s = s
        self.spec = load_scene_spec(s.scene, s.defines)
        if s.poison_rate > 0 and self.spec.trigger is None:
            raise SceneError(f"--poison-rate {s.poison_rate} needs a shape with id=\"trigger\" in {s.scene}")
        self.sizes = split_sizes(s, self.spec.trigger is not None)
        self.intr = resolve_intrinsics(self.spec, s)
        self.variant, self.libllvm = select_variant(s.variant)
        self._frame_renderer = None

    @property
    def renderer(self):
        """The process's FrameRenderer (built on first use: loads Mitsuba and the meshes)."""
        if self._frame_renderer is None:
            from .frame import FrameConfig, FrameRenderer
            from .meshes import load_model_mesh
            from .mitsuba_adapter import MitsubaScene
            cache = Path(os.environ.get("POSEPOISON_CACHE", Path.home() / ".cache" / "posepoison"))
            ms = MitsubaScene(self.spec, self.variant, self.intr, self.s.spp, cache, self.s.sampler, self.s.threads)
            meshes = {r: load_model_mesh(o.mesh_path, o.unit_scale) for r, o in self.spec.objects.items()}
            self.meshes = meshes
            cfg = FrameConfig(self.intr, self.s.seed, self.s.view, self.s.placement, self.s.lights, self.s.offset,
                              self.s.trigger_policy)
            self._frame_renderer = FrameRenderer(ms, meshes, {r: o.obj_id for r, o in self.spec.objects.items()},
                                                 self.spec, cfg)
        return self._frame_renderer

    def triggered_set(self, split: str) -> set:
        if split == "test_triggered":
            return set(range(self.sizes[split]))
        if split == "train":
            return set(int(i) for i in poisoned_indices(self.sizes[split], self.s.poison_rate, self.s.seed))
        return set()

    def shard_of(self, i: int) -> tuple[int, int]:
        """(shard index, im_id within the shard) of frame i."""
        return i // self.s.frames_per_shard, i % self.s.frames_per_shard

    def n_shards(self, split: str) -> int:
        n = self.sizes[split]
        return (n + self.s.frames_per_shard - 1) // self.s.frames_per_shard

    def shard_dir(self, split: str, shard: int) -> Path:
        return Path(self.s.out) / split / f"{shard:06d}"

    def shard_frames(self, split: str, shard: int) -> range:
        fps = self.s.frames_per_shard
        return range(shard * fps, min((shard + 1) * fps, self.sizes[split]))

    # ---- manifest
    def manifest_base(self) -> dict:
        fp = self.s.fingerprint_dict()
        return {"format": "posepoison-bop/1", "settings": fp,
                "settings_sha256": hashlib.sha256(json.dumps(fp, sort_keys=True, default=str).encode()).hexdigest(),
                "scene_sha256": file_sha256(self.spec.path), "seed": self.s.seed,
                "intrinsics": self.intr.to_dict(), "variant": self.variant, "libllvm": self.libllvm,
                "objects": {r: {"obj_id": o.obj_id, "mesh": str(o.mesh_path), "unit_scale_m": o.unit_scale,
                                "standin": r in uses_standins(self.spec)} for r, o in self.spec.objects.items()},
                "splits": {k: {"frames": v, "shards": self.n_shards(k),
                               "triggered": len(self.triggered_set(k))} for k, v in self.sizes.items()},
                "versions": package_versions(), "platform": platform.platform()}

    def check_output(self) -> str:
        """'new', 'resume' or 'done'; raises DatasetConflict if the folder holds a different dataset."""
        out = Path(self.s.out)
        man = out / "manifest.json"
        if man.exists():
            try:
                old = json.loads(man.read_text())
            except json.JSONDecodeError:
                raise DatasetConflict(f"{man} is not valid JSON; remove {out} or choose another --out") from None
            if old.get("settings_sha256") != self.manifest_base()["settings_sha256"]:
                diff = sorted(k for k in set(old.get("settings", {})) | set(self.s.fingerprint_dict())
                              if json.dumps(old.get("settings", {}).get(k), sort_keys=True, default=str)
                              != json.dumps(self.s.fingerprint_dict().get(k), sort_keys=True, default=str))
                raise DatasetConflict(f"{out} holds a different dataset (settings differ in: {', '.join(diff) or '?'}); "
                                      f"choose another --out, or rerun with the original settings to resume")
            return "done" if old.get("complete") else "resume"
        if out.exists() and any(out.iterdir()):
            raise DatasetConflict(f"{out} exists and is not empty but holds no posepoison manifest.json; "
                                  f"choose another --out or empty it")
        return "new"


def write_models(job: Job) -> None:
    """models/obj_NNNNNN.ply (mm, the frame the poses refer to) and models/models_info.json."""
    from .meshes import diameter
    out = Path(job.s.out) / "models"
    info = {}
    for r, o in job.spec.objects.items():
        m = job.meshes[r]
        bop.write_model_ply(out / bop.model_name(o.obj_id), m.vertices_mm, m.faces, m.colors_u8)
        info[str(o.obj_id)] = bop.models_info_entry(m.vertices_mm, diameter(m.vertices_mm), o.symmetric)
    bop.write_json_atomic(out / "models_info.json", info)


def render_shard(job: Job, split: str, shard: int, progress: Progress | None = None, timings: dict | None = None) -> str:
    """Render the missing frames of one shard and finalize it; returns the shard's folder hash."""
    writer = bop.SceneWriter(job.shard_dir(split, shard), write_exr=job.s.write_exr)
    if not writer.is_finalized():
        done = writer.completed_frames()
        trig = job.triggered_set(split)
        for i in job.shard_frames(split, shard):
            _, im_id = job.shard_of(i)
            if im_id in done:
                if progress:
                    progress.update()
                continue
            t0 = time.perf_counter()
            rec = job.renderer.render(split, i, i in trig)
            t1 = time.perf_counter()
            rec.im_id = im_id
            writer.write_frame(rec)
            if timings is not None:
                timings.setdefault("frame_s", []).append(t1 - t0)
                timings.setdefault("write_s", []).append(time.perf_counter() - t1)
            if progress:
                progress.update()
        writer.finalize()
    return folder_sha256(writer.dir)


def run(job: Job, progress: bool = True) -> dict:
    """Render every missing frame of every split; returns the final manifest."""
    state = job.check_output()
    out = Path(job.s.out)
    man = job.manifest_base()
    job.renderer  # load the scene before touching the output (bad meshes fail here, nothing written)
    if state == "new":
        out.mkdir(parents=True, exist_ok=True)
        bop.write_json_atomic(out / "manifest.json", {**man, "complete": False, "shards": {}})
    write_models(job)
    bop.write_json_atomic(out / "camera.json", bop.dataset_camera_entry(job.intr.K, *job.intr.size))
    total = sum(job.sizes.values())
    bar = Progress(total, "render", progress)
    shards = {}
    t0 = time.time()
    try:
        for split in job.sizes:
            for sh in range(job.n_shards(split)):
                shards[f"{split}/{sh:06d}"] = render_shard(job, split, sh, bar)
    finally:
        bar.close()
    man.update(complete=True, shards=shards, frames_total=total, wall_s_last_run=round(time.time() - t0, 3))
    bop.write_json_atomic(out / "manifest.json", man)
    return man
