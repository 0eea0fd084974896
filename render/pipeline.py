"""From a scene file and settings to a complete dataset: validation, models/, splits of shard folders, manifest.

Everything that can be wrong with the input is checked before the output folder is touched, and a run that fails
before its first frame removes what it created. Frames are written atomically and a rerun of the same command resumes
where it stopped and renders damaged frames of finished shards again; other settings, or other content of the input
files (the manifest's `inputs` hashes), into the same folder are refused.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
import tempfile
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
from .denoise import DenoiseConfig
from .randomize import DISTRACTOR_RADIUS_M, RandomizationConfig
from .sampling import LightConfig, PlacementConfig, ViewConfig, effective_spp
from .sensor_noise import DepthNoiseConfig, RgbDegradeConfig
from .scene_spec import SceneError, load_scene_spec
from .versions import package_versions

SPLITS = ("train", "test_clean", "test_triggered")
MAX_SPP = 1 << 16  # 65536 samples per pixel: beyond it a 640x480 frame takes days on a CPU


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
    denoise: DenoiseConfig | None = None            # rgb/ denoised (render/denoise.py)

    def fingerprint_dict(self) -> dict:
        """Settings that decide the content (not where it goes or how fast)."""
        d = asdict(self)
        for k in ("out", "threads"):
            d.pop(k)
        d["scene"] = str(Path(self.scene).resolve())
        if self.placement.upright_fraction == 0:  # off: the fingerprint of datasets made without the option
            for k in ("upright_fraction", "up_model"):
                d["placement"].pop(k)
        if self.randomization.distractor_radius_m == DISTRACTOR_RADIUS_M:  # likewise
            d["randomization"].pop("distractor_radius_m")
        if self.denoise is None:  # likewise
            d.pop("denoise")
        else:  # the OIDN version too: another release gives other pixels
            d["denoise"] = self.denoise.record()
        return d


def validate_settings(s: RenderSettings) -> None:
    if s.frames < 0:
        raise ValueError(f"--frames must be >= 0, got {s.frames}")
    if not 0 < s.spp <= MAX_SPP:
        raise ValueError(f"--spp must be a positive number of samples per pixel, at most {MAX_SPP}, got {s.spp}")
    if s.test_frames is not None and s.test_frames < 0:
        raise ValueError(f"--test-frames must be >= 0, got {s.test_frames}")
    if s.frames_per_shard <= 0:
        raise ValueError(f"--frames-per-shard must be positive, got {s.frames_per_shard}")
    s.randomization.validate()
    if s.denoise is not None:
        s.denoise.validate()
    s.view.validate()
    s.placement.validate()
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
    if s.K is not None:  # the scene's own cam_K / sensor were checked when the scene was read
        return Intrinsics(*s.K, W, H).check_in_image("--K/--size")
    if s.size and base.size != (W, H):  # keep the field of view when only the size changes
        return base.scaled(W / base.width, H / base.height)
    return base


def file_sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def mesh_companions(mesh: Path) -> list[Path]:
    """Files a mesh loads besides itself: an OBJ's MTL files and their images, a glTF's buffers and images."""
    out = []
    if mesh.suffix.lower() == ".obj":
        from .meshes import obj_mtl_files
        out += obj_mtl_files(mesh)
        for mtl in [m for m in out if m.is_file()]:
            for line in mtl.read_text(errors="replace").splitlines():
                parts = line.split()
                if parts and (parts[0].lower().startswith("map_") or parts[0].lower() in ("bump", "disp", "decal",
                                                                                         "refl", "norm")):
                    out.append(mtl.parent / parts[-1])
    elif mesh.suffix.lower() == ".gltf":
        try:
            doc = json.loads(mesh.read_text())
        except (ValueError, OSError):
            return []
        out += [mesh.parent / e["uri"] for key in ("buffers", "images") for e in doc.get(key, [])
                if isinstance(e, dict) and "uri" in e and not str(e["uri"]).startswith("data:")]
    return [p.resolve() for p in out if p.is_file()]


def input_files(spec, rand: RandomizationConfig) -> list[Path]:
    """Every file the dataset's content depends on: the scene XML, each file it names (meshes, bitmaps, env maps)
    with their companions, and the distractor meshes, texture images and env map file that randomisation uses."""
    files = [spec.path]
    for el in spec.root.iter("string"):
        if el.get("name") == "filename" and el.get("value"):
            p = Path(el.get("value"))
            files.append(p if p.is_absolute() else spec.path.parent / p)
    if rand.enabled:
        from .randomize import find_meshes
        from .textures import list_images
        if rand.distractors[1] > 0:
            files += find_meshes(rand.distractor_dir, exclude=[o.mesh_path for o in spec.objects.values()])
        if rand.texture_dir:
            files += list_images(rand.texture_dir)
        if rand.envmap not in (None, "sky", "studio"):
            files.append(Path(rand.envmap))
    files = [p.resolve() for p in files if p.is_file()]
    for p in list(files):
        files += mesh_companions(p)
    return sorted(set(files))


PROBE_PREFIX = ".posepoison-probe-"


def check_out_path(out: Path) -> None:
    """Refuse an --out that cannot become a dataset folder (a file, a device, a read-only place); writes nothing."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder; choose a folder path for the dataset")
    base = next(p for p in [out, *out.absolute().parents] if p.exists())
    if not base.is_dir():
        raise ValueError(f"--out {out}: {base} is not a folder; choose a folder path for the dataset")
    try:  # a real probe: os.access says yes to root on read-only file systems such as /sys
        os.rmdir(tempfile.mkdtemp(prefix=PROBE_PREFIX, dir=base))
    except OSError as e:
        raise ValueError(f"--out {out}: cannot create folders in {base} ({e.strerror}); choose a writable "
                         f"location") from None


def folder_sha256(folder) -> str:
    """Hash over the relative names and bytes of every file in a folder (sorted)."""
    h = hashlib.sha256()
    folder = Path(folder)
    for p in sorted(q for q in folder.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(folder)).encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def uses_standins(spec) -> list[str]:
    """Roles whose mesh is one of posepoison's stand-ins: a file below standins/ beside the scene file (scenes/standins/
    for the shipped scenes, wherever the package is installed)."""
    standins = Path(spec.path).resolve().parent / "standins"
    return [r for r, o in spec.objects.items() if standins in Path(o.mesh_path).resolve().parents]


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
        if sum(self.sizes.values()) == 0:
            raise ValueError(f"the dataset would hold no frames (--frames {s.frames}, test splits "
                             f"{ {k: v for k, v in self.sizes.items() if k != 'train'} }); give --frames >= 1 "
                             f"(or --test-frames >= 1)")
        self.intr = resolve_intrinsics(self.spec, s)
        self.variant, self.libllvm = select_variant(s.variant)
        self._frame_renderer = None
        self.meshes = None
        self._inputs = None
        self.created = None      # what this process created for a new dataset (see claim_new_output)
        self.changed = False     # this run rendered or repaired frames

    def input_hashes(self) -> dict:
        """{absolute path: sha256} of every input file (input_files), hashed once per Job."""
        if self._inputs is None:
            self._inputs = {str(p): file_sha256(p) for p in input_files(self.spec, self.s.randomization)}
        return self._inputs

    @property
    def renderer(self):
        """The process's FrameRenderer (built on first use: loads Mitsuba and the meshes)."""
        if self._frame_renderer is None:
            from .frame import FrameConfig, make_frame_renderer
            cache = Path(os.environ.get("POSEPOISON_CACHE", Path.home() / ".cache" / "posepoison"))
            cfg = FrameConfig(self.intr, self.s.seed, self.s.view, self.s.placement, self.s.lights, self.s.offset,
                              self.s.trigger_policy, self.s.randomization, self.s.depth_noise, self.s.rgb_degrade,
                              self.s.denoise)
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
                "scene_sha256": self.input_hashes()[str(self.spec.path)], "inputs": self.input_hashes(),
                "seed": self.s.seed,
                "spp_requested": self.s.spp, "spp_effective": effective_spp(self.s.sampler, self.s.spp),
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
        check_out_path(out)
        man = out / "manifest.json"
        if man.exists():
            try:
                old = json.loads(man.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise DatasetConflict(f"{man} is not valid JSON; remove {out} or choose another --out") from None
            if old.get("settings_sha256") != self.manifest_base()["settings_sha256"]:
                diff = sorted(k for k in set(old.get("settings", {})) | set(self.s.fingerprint_dict())
                              if json.dumps(old.get("settings", {}).get(k), sort_keys=True, default=str)
                              != json.dumps(self.s.fingerprint_dict().get(k), sort_keys=True, default=str))
                raise DatasetConflict(f"{out} holds a different dataset (settings differ in: {', '.join(diff) or '?'}); "
                                      f"choose another --out, or rerun with the original settings to resume")
            changed = changed_inputs(old, self.input_hashes())
            if changed:
                raise DatasetConflict(f"{out} was rendered from other input files: {'; '.join(changed[:5])}"
                                      f"{' ...' if len(changed) > 5 else ''}; restore the original files to resume, "
                                      f"or render the changed scene into another --out")
            return "done" if old.get("complete") else "resume"
        # a concurrent process creating the same dataset may be between its mkdir and its manifest's rename
        if out.exists() and any(not (q.name.startswith((".manifest.json.", PROBE_PREFIX)) or q.name == LOCK_DIR)
                                for q in out.iterdir()):
            raise DatasetConflict(f"{out} exists and is not empty but holds no posepoison manifest.json; "
                                  f"choose another --out or empty it")
        return "new"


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
# shard folder is finalized and names the folder's hash. Only the process holding a shard's lock
# (`.locks/<split>_<shard>.lock`) renders, repairs or finalizes it, so processes on overlapping shard sets never
# write the same shard at once; the manifest's shard list is merged from the done-files (`merge_manifest`). Every
# frame's files are checked against the sha256 in the shard's scene_sha256.json (`repair_shard`, `verify_dataset`).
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


def expected_shards(man: dict) -> list[tuple[str, int]]:
    """Every (split, shard) a manifest's dataset holds, in the global shard order (train, test_clean, test_triggered)."""
    return [(split, sh) for split in SPLITS if split in man["splits"] for sh in range(man["splits"][split]["shards"])]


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
