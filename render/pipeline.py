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
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from posepoison.attack.offset import AttackOffset
from posepoison.attack.placement import PlacementPolicy
from posepoison.attack.selection import poisoned_indices, validate_rate

from . import bop
from .camera import Intrinsics
from .randomize import RandomizationConfig
from .sampling import LightConfig, PlacementConfig, ViewConfig
from .sensor_noise import DepthNoiseConfig, RgbDegradeConfig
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
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    depth_noise: DepthNoiseConfig | None = None    # depth_noisy/ beside the exact depth/
    rgb_degrade: RgbDegradeConfig | None = None    # degraded rgb/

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
    s.randomization.validate()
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
    """Frames done, frames/s and ETA: a tqdm bar on a terminal, plain periodic lines otherwise; `summary()` at the end.

    Frames found already done (`skip`) count towards the total but not towards the rate, so the ETA of a resumed run
    is not fooled by them.
    """

    def __init__(self, total: int, desc: str, enabled: bool = True, every_s: float = 10.0):
        self.total, self.n, self.skipped, self.t0, self.last = total, 0, 0, time.time(), 0.0
        self.enabled, self.every_s, self.desc = enabled, every_s, desc
        self.bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=desc, unit="frame", smoothing=0.1)

    @property
    def done(self) -> int:
        return self.n + self.skipped

    def rate(self) -> float:
        """Frames rendered now per second of wall time."""
        return self.n / max(time.time() - self.t0, 1e-9)

    def skip(self, k: int = 1):
        """k frames were already done (a resumed run)."""
        self.skipped += k
        if self.bar is not None:
            self.bar.update(k)
        self._line()

    def update(self, k: int = 1):
        """k frames were rendered now."""
        self.n += k
        if self.bar is not None:
            self.bar.update(k)
        self._line()

    def _line(self):
        if self.bar is not None or not self.enabled:
            return
        now = time.time()
        if now - self.last > self.every_s or self.done >= self.total:
            rate = self.rate()
            eta = (self.total - self.done) / rate if rate > 0 else float("inf")
            print(f"[{self.desc}] {self.done}/{self.total} frames ({self.skipped} already done), "
                  f"{rate:.2f} frames/s, {rate * 60:.1f} frames/min, ETA {eta:.0f} s", file=sys.stderr, flush=True)
            self.last = now

    def stats(self) -> dict:
        wall = time.time() - self.t0
        return {"frames_rendered": self.n, "frames_skipped": self.skipped, "wall_s": round(wall, 3),
                "frames_per_min": round(60 * self.n / max(wall, 1e-9), 2)}

    def summary(self) -> str:
        s = self.stats()
        return (f"[{self.desc}] rendered {s['frames_rendered']} frames now, skipped {s['frames_skipped']} already done, "
                f"wall {s['wall_s']:.1f} s, {s['frames_per_min']:.1f} frames/min")

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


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
        self.meshes = None

    @property
    def renderer(self):
        """The process's FrameRenderer (built on first use: loads Mitsuba and the meshes)."""
        if self._frame_renderer is None:
            from .frame import FrameConfig, make_frame_renderer
            cache = Path(os.environ.get("POSEPOISON_CACHE", Path.home() / ".cache" / "posepoison"))
            cfg = FrameConfig(self.intr, self.s.seed, self.s.view, self.s.placement, self.s.lights, self.s.offset,
                              self.s.trigger_policy, self.s.randomization, self.s.depth_noise, self.s.rgb_degrade)
            self._frame_renderer = make_frame_renderer(self.spec, self.variant, self.intr, self.s.spp, cache, cfg,
                                                       self.s.sampler, self.s.threads, self.model_meshes())
        return self._frame_renderer

    def model_meshes(self) -> dict:
        """role -> ModelMesh, loaded without building the Mitsuba scene when the renderer is not needed here."""
        if getattr(self, "meshes", None) is None:
            from .meshes import load_model_mesh
            self.meshes = {r: load_model_mesh(o.mesh_path, o.unit_scale) for r, o in self.spec.objects.items()}
        return self.meshes

    def all_shards(self) -> list[tuple[str, int]]:
        """Every (split, shard) in the global shard numbering: train shards first, then test_clean, test_triggered."""
        return [(split, sh) for split in SPLITS if split in self.sizes for sh in range(self.n_shards(split))]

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
                "offset_check": self.offset_check(),
                "versions": package_versions(), "platform": platform.platform()}

    def offset_check(self) -> dict:
        """How often the attack offset breaks the true pose on all four ASR counts for this target (cached)."""
        if getattr(self, "_offset_check", None) is None:
            from posepoison.attack.offset import offset_success_fraction
            from .meshes import diameter
            m = self.model_meshes()["target"]
            pts = m.vertices_mm[:: max(1, len(m.vertices_mm) // 2000)]
            dist = float(np.mean(self.s.view.distance_m)) * 1000.0
            frac = offset_success_fraction(self.s.offset, pts, diameter(m.vertices_mm), self.intr.K,
                                           self.intr.width, distance_mm=dist, seed=self.s.seed)
            self._offset_check = {"views": 200, "distance_mm": dist, "all_four_criteria_fraction": frac}
        return self._offset_check

    def warn_weak_offset(self) -> None:
        """Warn when the offset cannot reach the paper's ASR criteria (5 cm, 5 deg, 0.1 d, 5 px) in most views."""
        if self.s.poison_rate > 0 or "test_triggered" in self.sizes:
            frac = self.offset_check()["all_four_criteria_fraction"]
            if frac < 0.95:
                warnings.warn(f"the attack offset breaks the true pose on all four ASR counts (ADD > 0.1 d, 5 cm, "
                              f"5 deg, 5 px) in only {frac:.0%} of random views of this target: ASR cannot exceed "
                              f"that; choose a larger --offset-t-mm / --offset-rot-deg", RuntimeWarning, stacklevel=2)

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
        # a concurrent process creating the same dataset may be between its mkdir and its manifest's rename
        if out.exists() and any(not q.name.startswith(".manifest.json.") for q in out.iterdir()):
            raise DatasetConflict(f"{out} exists and is not empty but holds no posepoison manifest.json; "
                                  f"choose another --out or empty it")
        return "new"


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


# ----------------------------------------------------------------------------------------- shards and done-files
# A shard is complete once its done-file `.done/<split>_<shard>.json` exists: it is written (atomically) after the
# shard folder is finalized and names the folder's hash. Each process writes only the done-files of the shards it
# finalized, so processes rendering disjoint shard sets into one folder never write the same file; the manifest's
# shard list is merged from the done-files (`merge_manifest`).
DONE_DIR = ".done"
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
    if timings is not None:
        timings.setdefault("frame_s", []).append(t1 - t0)
        timings.setdefault("write_s", []).append(time.perf_counter() - t1)


def render_shard(job: Job, split: str, shard: int, progress: Progress | None = None, timings: dict | None = None) -> str:
    """Render the missing frames of one shard and finalize it; returns the shard's folder hash."""
    todo = pending_frames(job, split, shard)
    if progress:
        progress.skip(len(job.shard_frames(split, shard)) - len(todo))
    for i in todo:
        render_frame(job, split, i, timings)
        if progress:
            progress.update()
    return finalize_shard(job, split, shard)


# ----------------------------------------------------------------------------------------- output and manifest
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


def prepare_output(job: Job) -> str:
    """Check the folder (DatasetConflict), create it with a partial manifest when new, write models/ and camera.json.

    Returns the state check_output found. Several processes may call this at once on the same folder.
    """
    state = job.check_output()
    job.warn_weak_offset()
    out = Path(job.s.out)
    if state == "new":
        out.mkdir(parents=True, exist_ok=True)
        if not _create_exclusive(out / "manifest.json", {**job.manifest_base(), "complete": False, "shards": {}}):
            job.check_output()  # another process created it first: it must be this dataset
    write_models(job)
    bop.write_json_atomic(out / "camera.json", bop.dataset_camera_entry(job.intr.K, *job.intr.size))
    return state


def expected_shards(man: dict) -> list[tuple[str, int]]:
    """Every (split, shard) a manifest's dataset holds, in the global shard order (train, test_clean, test_triggered)."""
    return [(split, sh) for split in SPLITS if split in man["splits"] for sh in range(man["splits"][split]["shards"])]


def merge_manifest(out, base: dict | None = None, run_info: dict | None = None) -> tuple[dict, list[str]]:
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
    if not missing:
        bop.write_json_atomic(out / "manifest.json", man)
    return man, missing


def verify_dataset(out) -> tuple[list[str], list[str]]:
    """Check every shard of a dataset: finalized, all frames, hash equal to its done-file. Returns (missing, bad)."""
    out = Path(out)
    man = bop.load_json(out / "manifest.json")
    fps = man["settings"]["frames_per_shard"]
    missing, bad = [], []
    for split, sh in expected_shards(man):
        name, d = shard_name(split, sh), out / split / f"{sh:06d}"
        rec = read_done(out, split, sh)
        n_expected = min(fps, man["splits"][split]["frames"] - sh * fps)
        if rec is None or not bop.SceneWriter(d).is_finalized():
            missing.append(name)
            continue
        n = len(bop.load_json(d / "scene_gt.json"))
        h = folder_sha256(d)
        if n != n_expected:
            bad.append(f"{name}: {n} frames, expected {n_expected}")
        elif h != rec["sha256"]:
            bad.append(f"{name}: folder hash {h[:12]} differs from its done-file's {rec['sha256'][:12]}")
        elif man.get("shards", {}).get(name, h) != h:
            bad.append(f"{name}: folder hash {h[:12]} differs from the manifest's {man['shards'][name][:12]}")
    return missing, bad


def run(job: Job, progress: bool = True, shards: list[tuple[str, int]] | None = None) -> dict:
    """Render every missing frame of the chosen shards (default: all) in this process; returns the manifest.

    When the whole dataset is done afterwards, manifest.json is complete; otherwise the returned manifest has
    `complete: False` and `missing_shards`.
    """
    job.renderer  # load the scene before touching the output (bad meshes fail here, nothing written)
    prepare_output(job)
    shards = job.all_shards() if shards is None else shards
    total = sum(len(job.shard_frames(sp, sh)) for sp, sh in shards)
    bar = Progress(total, "render", progress)
    try:
        for split, sh in shards:
            render_shard(job, split, sh, bar)
    finally:
        bar.close()
    return finish_run(job, bar, progress, workers=1, threads=job.s.threads, backend="local", shards_this_run=len(shards))


def finish_run(job: Job, bar: Progress, progress: bool, **run_info) -> dict:
    """Merge the done-files into the manifest, print the run summary; the manifest lists missing shards, if any."""
    man, missing = merge_manifest(job.s.out, job.manifest_base(), {**bar.stats(), **run_info})
    if progress:
        print(bar.summary(), file=sys.stderr, flush=True)
    if missing:
        man["missing_shards"] = missing
    return man
