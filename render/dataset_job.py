"""Dataset settings and the rendering job: validation, split sizes, intrinsics, the input files, the Job.

Everything that can be wrong with the input is checked here, before the output folder is touched: a Job is a
validated dataset ready to render any frame of any split, and knows the manifest its folder must hold.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import tempfile
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from posepoison.attack.offset import AttackOffset
from posepoison.attack.placement import PlacementPolicy
from posepoison.attack.selection import poisoned_indices, validate_rate

from posepoison.core.camera import Intrinsics
from .cache import cache_root
from .denoise import DenoiseConfig
from .manifest import LOCK_DIR, SPLITS, changed_inputs, file_sha256
from .randomize import DISTRACTOR_RADIUS_M, RandomizationConfig
from .sampling import SAMPLERS, LightConfig, PlacementConfig, ViewConfig, effective_spp
from .sensor_noise import DepthNoiseConfig, RgbDegradeConfig
from .scene_spec import SceneError, load_scene_spec
from posepoison.core.units import m_to_mm
from posepoison.core.versions import package_versions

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
    trigger_composite: str = "physical"             # or "paste", the paper's code's insertion (render/paste.py)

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
        if self.trigger_composite == "physical":  # likewise
            d.pop("trigger_composite")
        d["trigger_policy"] = self.trigger_policy.to_dict()  # likewise: trigger_brightness left out at its default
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
    from .paste import COMPOSITES, check_composite_fits
    if s.trigger_composite not in COMPOSITES:
        raise ValueError(f"--trigger-composite must be one of {', '.join(COMPOSITES)}, got {s.trigger_composite!r}")
    check_composite_fits(s.trigger_composite, s.trigger_policy)
    if s.denoise is not None:
        s.denoise.validate()
    s.view.validate()
    s.placement.validate()
    validate_rate(s.poison_rate)
    if s.sampler not in SAMPLERS:
        raise ValueError(f"unknown --sampler {s.sampler!r}; choose one of {', '.join(SAMPLERS)}")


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


def uses_standins(spec) -> list[str]:
    """Roles whose mesh is one of posepoison's stand-ins: a file below standins/ beside the scene file (scenes/standins/
    for the shipped scenes, wherever the package is installed)."""
    standins = Path(spec.path).resolve().parent / "standins"
    return [r for r, o in spec.objects.items() if standins in Path(o.mesh_path).resolve().parents]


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
            cache = cache_root()
            cfg = FrameConfig(self.intr, self.s.seed, self.s.view, self.s.placement, self.s.lights, self.s.offset,
                              self.s.trigger_policy, self.s.randomization, self.s.depth_noise, self.s.rgb_degrade,
                              self.s.denoise, self.s.trigger_composite)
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
            dist = float(m_to_mm(np.mean(self.s.view.distance_m)))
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
