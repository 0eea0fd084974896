"""Poison an existing BOP dataset of real photographs: insert a rendered 3D trigger into a chosen fraction of
its frames and shift their target labels by the attack offset. The input is only read; a new dataset is written.

Per chosen frame (exactly round(P x N) of the N frames labelling the target, sorted by (scene, im_id),
chosen by `poisoned_indices` from the seed):
- the trigger is placed relative to the labelled (true) target pose (`attached`: the paper's rigid offset in the
  target's model frame; `anywhere-visible`: resampled within a bound until enough of it is visible; `table`: see
  below) and rendered alone with the frame's cam_K (`ObjectLayer`: exact depth and mask at pixel centres,
  anti-aliased coverage);
- `table`: a plane is fitted to the real depth in a ring around the target's mask (attack/support_plane.py: RANSAC
  and least squares; refused when the labelled target's lowest point is not within support_tol_mm of it); the
  trigger rests on it in a stable pose beside the target (placement.table_pose, render-poison's table policy, in
  the plane's frame), redrawn (seeded, at most max_tries) while real depth points lie more than collision_tol_mm
  inside its convex hull or it is too hidden; its shadow is rendered by differential rendering (ShadowLayer: the
  plane with and without the trigger under ObjectLayer's lights, key light from above and behind the camera) and
  the ratio multiplied into the photo where the real depth is the plane, before the trigger is composited;
- occlusion is a per-pixel z-test against the real depth: the trigger is hidden where the sensor saw something
  nearer (real depth > 0 and real < trigger - z_tol_mm) and drawn where it is nearer or the sensor has no
  reading (0). At anti-aliased edge pixels whose centre misses the trigger, the test uses the nearest trigger depth;
- RGB: the photo is decoded from sRGB to linear, out = photo (1 - v) + f * premultiplied trigger * w with w the
  z-test result (0/1) and v = alpha * w the visible coverage (the premultiplied radiance already holds alpha once),
  then re-encoded; pixels with v = 0 keep their original bytes. Depth: the trigger's z where it wins at the centre;
  a render's sensor-like depth_noisy/ (render-poison --depth-noise), where the frame has one, gets the same pixels
  (the z-test is against the exact depth/; the trigger's depth is pasted noise-free, as into a real sensor's);
- lighting: ObjectLayer's fixed lights (constant environment + key light) are matched to the photo's overall
  brightness by one factor f per frame: the target model (its vertex colours) is rendered at its labelled pose
  with the same lights, and f = mean linear luminance of the photo / mean of that render, over the target's
  interior pixels where the real depth confirms the target is seen (all interior pixels if too few have depth),
  clamped to `brightness_range`. f scales the trigger's radiance (equivalent to scaling the lights, as light
  transport is linear). `placement.trigger_brightness` (MIN, MAX), off at (1, 1), then multiplies f by
  uniform(MIN, MAX) per frame (`brightness_jitter`): an attacker's training frames may show the trigger over a
  wider range of shades than the photos' own light gives it (the real test frames' are darker, README "Real
  photographs", section 2). No colour/white-balance matching; shadows on the real scene only with `table`.
- labels: scene_gt.json gets `attacked_pose(R_true, t_true, offset)` for the target; scene_attack.json (beside it)
  holds true and attacked poses for every frame and the trigger's pose, pixel counts and factor for triggered ones;
  trigger masks are mask/IIIIII_trigger.png and mask_visib/IIIIII_trigger.png; existing mask_visib files and
  scene_gt_info.json of chosen frames lose the pixels the trigger now hides.

A chosen frame where the placement finds no admissible pose (no support plane, every draw inside the real
scene, too little visible) fails the run naming the frame, or with `--unplaceable skip` stays clean: its
scene_attack.json entry says `trigger_skipped` (why) and the manifest lists it under `frames_skipped`, so fewer
than round(P x N) frames carry the trigger and `frames_triggered` says how many.

Frames not chosen and every other file are copied byte for byte, except posepoison's render bookkeeping (hidden
entries such as `.done/`, `.frames/`, temporaries) and the input's manifest.json: OUT's manifest.json says
`"format": "posepoison-poison-bop/1"` and names its source (`"source": {"path", "sha256", "format"}`: the input's
path, content hash and own manifest format), so no tool takes OUT for a render-poison dataset. An unfinished
render-poison input is refused. Everything is built in OUT.tmp-PID-XXXXXXXX (folders made as mkdir does, under the
umask) and renamed to OUT at the end, so a failure leaves no OUT behind; the temporary folder is removed on errors,
Ctrl-C and SIGTERM (render/poison_bop_cli.py), and one left by a killed run is removed by the next run for the same OUT
(`remove_stale_temps`: only folders no live process holds an flock on).
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import os
import re
import secrets
import shutil
import signal
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from posepoison.attack.offset import AttackOffset, attacked_pose
from posepoison.attack.placement import (PlacementPolicy, anywhere_visible_pose, attached_pose, bounding_radius_m,
                                         table_pose)
from posepoison.attack.selection import poisoned_indices, validate_rate
from posepoison.attack.support_plane import (INLIER_MM, NoSupportPlane, Plane, depth_inside_hull, fit_plane,
                                             hull_halfspaces, plane_depth_mm, plane_frame_mm, ring_points)
from posepoison.core import bop
from posepoison.core.camera import Intrinsics, depth_to_points, project
from posepoison.core.colour import srgb_to_linear, srgb_u8
from posepoison.render.meshes import diameter, load_model_mesh, stable_rotations
from posepoison.core.pose import invert_T, is_rotation, make_T, split_T, transform_points
from posepoison.core.units import m_to_mm, mm_to_m
from posepoison.core.versions import package_versions

PLACEMENTS = ("attached", "table", "anywhere-visible")
FORMAT = "posepoison-poison-bop/1"  # manifest.json "format" of a poison-bop output
RENDER_FORMAT = "posepoison-bop/1"  # ... and of a render-poison one (render/dataset_job.py)
FAULT_ENV = "POSEPOISON_POISON_BOP_FAULT"  # tests only: "exit@K" / "sigterm@K" once K chosen frames are written
MAX_SPP = 2 ** 32 - 1  # Mitsuba's sampler refuses more
MESH_SUFFIXES = (".ply", ".obj", ".gltf", ".glb", ".stl", ".off")
_LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 luminance of linear RGB
SHADOW_REACH = 1.0     # table: the shadow fades out this many trigger bounding radii from its silhouette
MAX_TABLE_RENDERS = 5  # table: the least hidden candidate poses rendered (a ray cast each) before giving up


class PoisonError(ValueError):
    """Bad input or an unmet constraint; the message names the problem and the fix."""


class Unplaceable(PoisonError):
    """A chosen frame where the placement finds no admissible trigger pose (a frame's scene, not bad input):
    with `unplaceable="skip"` the frame stays clean and is listed, else the run fails naming it."""


UNPLACEABLE = ("fail", "skip")


@dataclass(frozen=True)
class PoisonSettings:
    input: str
    output: str
    trigger: str
    poison_rate: float
    trigger_scale: float = 0.001          # trigger mesh unit in metres (0.001: the mesh is in mm)
    trigger_obj_id: int | None = None     # default: the largest obj_id in models_info.json + 1
    target_obj_id: int | None = None      # default: the dataset's only object
    split: str | None = None              # default: the dataset's only split
    seed: int = 0
    offset: AttackOffset = field(default_factory=AttackOffset)
    placement: PlacementPolicy = field(default_factory=lambda: PlacementPolicy(policy="attached"))
    spp: int = 16
    variant: str | None = None
    threads: int | None = None
    z_tol_mm: float = 5.0                 # the real surface hides the trigger only if nearer by more than this
    collision_tol_mm: float = 3.0         # table: real depth points may lie this deep inside the trigger's hull
    support_tol_mm: float = 15.0          # table: the target's base and the shadowed real surface within this of the plane
    min_trigger_px: int = 20              # visible trigger pixels (after the z-test) a chosen frame needs
    brightness_range: tuple = (0.25, 4.0)
    jpeg_quality: int = 95                # for datasets whose RGB is JPEG (written back as JPEG)
    unplaceable: str = "fail"             # a chosen frame without an admissible trigger pose: fail, or skip it (clean)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["offset"] = self.offset.to_dict()
        d["placement"] = self.placement.to_dict()
        d["brightness_range"] = list(self.brightness_range)
        return d


@dataclass
class FrameRef:
    split: str
    scene_dir: Path       # input scene folder
    rel: Path             # scene folder relative to the dataset root
    im_id: int
    gt_idx: int           # index of the target in scene_gt[im_id]


# ----------------------------------------------------------------------------------------- validation
def _check_triple(v, what: str) -> tuple:
    v = tuple(float(x) for x in v)
    if len(v) != 3 or not np.all(np.isfinite(v)):
        raise PoisonError(f"{what} needs three finite numbers, got {v}")
    return v


def validate(s: PoisonSettings) -> dict:
    """Check every input before anything is written; returns what the run needs (frames, cameras, labels)."""
    try:
        validate_rate(s.poison_rate)
    except ValueError as e:
        raise PoisonError(f"{e}; pass a fraction such as 0.1") from None
    if s.unplaceable not in UNPLACEABLE:
        raise PoisonError(f"--unplaceable must be one of {', '.join(UNPLACEABLE)}, got {s.unplaceable!r}")
    if not 1 <= s.spp <= MAX_SPP:
        raise PoisonError(f"--spp must be between 1 and {MAX_SPP} (Mitsuba's sample count), got {s.spp}")
    if s.threads is not None and s.threads < 0:
        raise PoisonError(f"--threads must be >= 0 (0 or left out: all cores), got {s.threads}")
    if not 0 <= s.jpeg_quality <= 100:
        raise PoisonError(f"--jpeg-quality is a JPEG quality from 0 to 100, got {s.jpeg_quality}")
    if not (np.isfinite(s.z_tol_mm) and s.z_tol_mm >= 0):
        raise PoisonError(f"--z-tol-mm must be a finite number of mm >= 0, got {s.z_tol_mm}")
    if s.min_trigger_px < 0:
        raise PoisonError(f"--min-trigger-px must be >= 0, got {s.min_trigger_px}")
    if not (np.isfinite(s.trigger_scale) and s.trigger_scale > 0):
        raise PoisonError(f"--trigger-scale must be a positive number (0.001 for a mesh in mm), got {s.trigger_scale}")
    for name in ("collision_tol_mm", "support_tol_mm"):
        x = getattr(s, name)
        if not (np.isfinite(x) and x >= 0):
            raise PoisonError(f"--{name.replace('_', '-')} must be a finite number of mm >= 0, got {x}")
    if s.placement.policy not in PLACEMENTS:
        raise PoisonError(f"placement {s.placement.policy!r} is not available for real photographs; "
                          f"use one of {', '.join(PLACEMENTS)}")
    _check_triple(s.offset.t_mm, "--offset-t-mm")
    _check_triple(s.offset.rot_deg, "--offset-rot-deg")
    if not is_rotation(s.offset.dR, tol=1e-6):
        raise PoisonError("the offset rotation is not a rotation; check --offset-rot-deg and --offset-rot-kind")
    _check_triple(s.placement.attach_t_mm, "--attach-t-mm")
    _check_triple(s.placement.attach_rot_deg, "--attach-rot-deg")
    trig = Path(s.trigger)
    if not trig.is_file():
        raise PoisonError(f"trigger mesh {trig} does not exist; pass --trigger with a mesh file (PLY/OBJ/glTF/STL)")
    if trig.suffix.lower() not in MESH_SUFFIXES:
        raise PoisonError(f"trigger mesh {trig} has an unsupported format {trig.suffix}; use {', '.join(MESH_SUFFIXES)}")

    root = Path(s.input)
    if not root.is_dir():
        raise PoisonError(f"input dataset {root} is not a folder; pass --data with a BOP dataset folder")
    src_man = source_manifest(root)
    if src_man.get("format") == RENDER_FORMAT and src_man.get("complete") is not True:
        raise PoisonError(f"input {root} is a render-poison dataset that is not finished (manifest.json: complete "
                          f"{src_man.get('complete')}); finish it (rerun its render-poison command, then "
                          f"`render-poison verify {root}`) before poisoning it")
    out = Path(s.output)
    ri, ro = root.resolve(), out.resolve()
    if ro == ri or ri in ro.parents or ro in ri.parents:
        raise PoisonError(f"--out {out} overlaps the input {root}; choose a folder outside it")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise PoisonError(f"output {out} exists and is not empty; choose another --out or remove it")
    models = root / "models"
    try:
        info = bop.read_models_info(models)
    except (FileNotFoundError, ValueError) as e:
        raise PoisonError(f"{e}; a BOP dataset needs models/models_info.json") from None

    try:
        split, scenes = bop.resolve_split(root, s.split)
    except ValueError as e:
        raise PoisonError(str(e)) from None
    split_dir = root / split

    gts, cams, frames = {}, {}, []
    for sd in scenes:
        try:
            gts[sd], cams[sd] = bop.read_scene_gt(sd), bop.read_scene_camera(sd)
        except (FileNotFoundError, ValueError, KeyError) as e:
            raise PoisonError(f"{sd}: cannot read its labels ({e}); a BOP scene needs scene_gt.json and "
                              f"scene_camera.json") from None
    obj_ids = sorted({g.obj_id for sd in scenes for v in gts[sd].values() for g in v})
    target = s.target_obj_id
    if target is None:
        if len(obj_ids) != 1:
            raise PoisonError(f"{split_dir} labels the objects {obj_ids}; choose the target with --target-obj-id")
        target = obj_ids[0]
    if target not in obj_ids:
        raise PoisonError(f"--target-obj-id {target} is not labelled in {split_dir} (objects: {obj_ids})")
    if target not in info:
        raise PoisonError(f"the target obj_id {target} has no entry in {models / 'models_info.json'}")
    if not (models / bop.model_name(target)).is_file():
        raise PoisonError(f"the target model {models / bop.model_name(target)} does not exist; "
                          f"the brightness match renders it")
    trigger_id = s.trigger_obj_id if s.trigger_obj_id is not None else max(info) + 1
    if trigger_id in info or trigger_id < 1:
        raise PoisonError(f"--trigger-obj-id {trigger_id} is taken or invalid (models_info.json holds {sorted(info)}); "
                          f"choose a new positive id")

    for sd in scenes:
        for im in sorted(gts[sd]):
            if im not in cams[sd]:
                raise PoisonError(f"{sd / 'scene_camera.json'} has no entry for frame {im}; every frame of "
                                  f"scene_gt.json needs its cam_K")
            K = cams[sd][im]["K"]
            if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
                raise PoisonError(f"{sd / 'scene_camera.json'} frame {im}: cam_K is not a valid camera matrix")
            try:
                bop.rgb_path(sd, im)
            except FileNotFoundError:
                raise PoisonError(f"{sd}: the rgb image of frame {im} is missing (rgb/{im:06d}.png or .jpg)") from None
            if not (sd / bop.depth_name(im)).is_file():
                raise PoisonError(f"{sd}: the depth image {bop.depth_name(im)} of frame {im} is missing; "
                                  f"poison-bop needs depth for the occlusion test")
            for k, g in enumerate(gts[sd][im]):
                if not is_rotation(g.R, tol=1e-4) or not np.all(np.isfinite(g.t_mm)):
                    raise PoisonError(f"{sd / 'scene_gt.json'} frame {im} object {k}: cam_R_m2c is not a rotation "
                                      f"(orthonormal, determinant +1) or cam_t_m2c is not finite")
            idx = [k for k, g in enumerate(gts[sd][im]) if g.obj_id == target]
            if idx:  # first instance of the target is the one attacked
                frames.append(FrameRef(split, sd, sd.relative_to(root), im, idx[0]))
    if not frames:
        raise PoisonError(f"no frame of {split_dir} labels the target obj_id {target}")
    return {"root": root, "out": out, "split": split, "scenes": scenes, "gts": gts, "cams": cams,
            "frames": frames, "target_id": target, "trigger_id": trigger_id, "models_info": info,
            "source_manifest": src_man}


# ----------------------------------------------------------------------------------------- compositing
def _min_filter_where(depth: np.ndarray, mask: np.ndarray, radius: int = 2) -> np.ndarray:
    """Depth of the nearest-in-z trigger pixel within `radius` (inf where none): the z-test at edge pixels."""
    big = np.float32(1e9)
    d = np.where(mask, depth, big).astype(np.float32)
    e = cv2.erode(d, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))  # erosion = minimum filter
    return np.where(e >= big, np.inf, e.astype(np.float64))


def z_test(trig_depth_mm, trig_mask, real_depth_mm, z_tol_mm: float):
    """(w (H,W) bool where the trigger wins against the real depth, incl. anti-aliased edge pixels;
    visib (H,W) bool: trigger pixel centres that win)."""
    ext = _min_filter_where(trig_depth_mm, trig_mask)
    ext = np.where(trig_mask, trig_depth_mm, ext)
    real = np.asarray(real_depth_mm, dtype=np.float64)
    w = np.isfinite(ext) & ((real <= 0) | (real >= ext - z_tol_mm))
    return w, trig_mask & w


def composite(rgb_u8, real_depth_u16, depth_scale, trig_rgb_prem, trig_alpha, trig_depth_mm, trig_mask,
              z_tol_mm: float, factor: float = 1.0):
    """Insert a rendered object into a photo and its depth. Returns (rgb u8 (H,W,3), depth u16 (H,W),
    visible mask (H,W) bool, visible coverage (H,W) float). Pixels the object does not reach keep their values."""
    real_mm = real_depth_u16.astype(np.float64) * depth_scale
    w, visib = z_test(trig_depth_mm, trig_mask, real_mm, z_tol_mm)
    v = np.clip(trig_alpha, 0.0, 1.0) * w
    photo = srgb_to_linear(rgb_u8)
    out_lin = photo * (1.0 - v[..., None]) + factor * np.asarray(trig_rgb_prem, np.float64) * w[..., None]
    out = rgb_u8.copy()
    touched = v > 0
    out[touched] = srgb_u8(out_lin)[touched]
    return out, paste_depth(real_depth_u16, trig_depth_mm, visib, depth_scale), visib, v


def paste_depth(depth_u16, trig_depth_mm, visib, depth_scale):
    """(H,W) uint16 depth image with the trigger's depth (mm) at its visible pixels, the rest unchanged."""
    depth = np.asarray(depth_u16).copy()
    if visib.any():
        q = np.rint(trig_depth_mm[visib] / depth_scale)
        if q.max() > 65535:
            raise PoisonError(f"trigger depth beyond {65535 * depth_scale:.0f} mm cannot be stored with "
                              f"depth_scale {depth_scale}")
        depth[visib] = q.astype(np.uint16)
    return depth


def read_depth_u16(path: Path, W: int, H: int):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.shape != (H, W) or img.dtype != np.uint16:
        raise PoisonError(f"{path} is not a uint16 depth image of the RGB's size {W}x{H}")
    return img


def brightness_factor(photo_u8, real_mm, tgt_rgb_prem, tgt_alpha, tgt_depth_mm, tgt_mask, lo: float, hi: float):
    """Photo / render mean linear luminance over the target's interior (real depth within 20 mm of the model
    where enough pixels have it), clamped to [lo, hi]; (factor, unclamped ratio, pixels used)."""
    interior = tgt_mask & (tgt_alpha > 0.999)
    interior = cv2.erode(interior.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    seen = interior & (real_mm > 0) & (np.abs(real_mm - tgt_depth_mm) < 20.0)
    sel = seen if seen.sum() >= 50 else interior
    if sel.sum() < 10:
        return 1.0, float("nan"), int(sel.sum())
    lum_photo = float((srgb_to_linear(photo_u8[sel]) @ _LUMA).mean())
    lum_render = float((np.asarray(tgt_rgb_prem, np.float64)[sel] @ _LUMA).mean())
    ratio = lum_photo / lum_render if lum_render > 0 else float("nan")
    f = float(np.clip(ratio, lo, hi)) if np.isfinite(ratio) else 1.0
    return f, ratio, int(sel.sum())


def encode_like(path_in: Path, rgb: np.ndarray, jpeg_quality: int) -> bytes:
    """Image bytes in the input's format (JPEG stays JPEG so the folder keeps one format, else PNG)."""
    if path_in.suffix.lower() in (".jpg", ".jpeg"):
        return bop.encode_jpg(rgb, jpeg_quality)
    return bop.encode_png(rgb)


# ----------------------------------------------------------------------------------------- temporary folder
def _tmp_pattern(out: Path) -> re.Pattern:
    """Names of OUT's temporary folders: OUT.tmp-PID-XXXXXXXX (and OUT.tmp-XXXXXXXX of older versions)."""
    return re.compile(rf"{re.escape(out.name)}\.tmp-(?:(\d+)-)?[a-z0-9_]{{8}}")


def _lock_dir(path: Path, block: bool) -> int | None:
    """An fd of the folder holding an exclusive flock on it; None if another process holds one (block=False)."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if block else fcntl.LOCK_NB))
    except BlockingIOError:
        os.close(fd)
        return None
    except BaseException:
        os.close(fd)
        raise
    return fd


def make_tmp_dir(out: Path) -> tuple[Path, int]:
    """Create OUT.tmp-PID-XXXXXXXX beside OUT (mode 0777 minus the umask, as mkdir) and hold an flock on it for the
    whole run, which tells `remove_stale_temps` of another process that it is in use. Returns (path, locked fd)."""
    while True:
        tmp = out.parent / f"{out.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
        try:
            os.mkdir(tmp, 0o777)
        except FileExistsError:
            continue
        fd = _lock_dir(tmp, block=True)
        try:  # a stale-temp sweep of another run may have removed it between mkdir and flock
            if os.path.samestat(os.fstat(fd), os.stat(tmp, follow_symlinks=False)):
                return tmp, fd
        except FileNotFoundError:
            pass
        os.close(fd)


def remove_stale_temps(out: Path, log=None) -> list[Path]:
    """Remove OUT's temporary folders left by killed runs (those no live process holds locked); returns them."""
    pat, removed = _tmp_pattern(out), []
    if not out.parent.is_dir():
        return removed
    for p in sorted(out.parent.iterdir()):
        m = pat.fullmatch(p.name)
        if not m or p.is_symlink() or not p.is_dir():
            continue
        try:
            fd = _lock_dir(p, block=False)
        except FileNotFoundError:  # another run removed it meanwhile
            continue
        if fd is None:
            continue  # a live run is building it
        try:
            shutil.rmtree(p, ignore_errors=True)
        finally:
            os.close(fd)
        removed.append(p)
        if log:
            who = f" (process {m.group(1)})" if m.group(1) else ""
            log(f"removed {p}, the temporary folder of a poison-bop run for {out.name} that was killed{who}")
    return removed


def is_bookkeeping(rel: Path) -> bool:
    """posepoison's render bookkeeping, not BOP data: hidden entries (`.done/`, `.frames/`, temporaries, locks) and
    the per-shard file hashes (scene_sha256.json), which would be stale for the frames poison-bop rewrites."""
    return any(part.startswith(".") for part in rel.parts) or rel.name == bop.SHA_FILE


def copy_dataset(root: Path, dst: Path) -> str:
    """Copy every data file of root into dst byte for byte (not its bookkeeping nor its manifest.json); returns the
    input's content hash: render.manifest.folder_sha256's construction over those files and its manifest.json."""
    h = hashlib.sha256()
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        rel = p.relative_to(root)
        if is_bookkeeping(rel):
            continue
        data = p.read_bytes()
        h.update(str(rel).encode() + b"\0")
        h.update(hashlib.sha256(data).digest())
        if rel != Path("manifest.json"):
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            (dst / rel).write_bytes(data)
    return h.hexdigest()


def source_manifest(root: Path) -> dict:
    """The input's manifest.json (a render-poison or poison-bop output has one), {} without a readable one."""
    try:
        man = bop.load_json(root / "manifest.json")
    except (FileNotFoundError, ValueError):
        return {}
    return man if isinstance(man, dict) else {}


def _fault_point(n_written: int) -> None:
    """Deterministic fault injection for the tests (FAULT_ENV): die (as kill -9 would) or get SIGTERM once n chosen
    frames are written (0: right after the copy)."""
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    kind, _, k = spec.partition("@")
    if int(k) != n_written:
        return
    if kind == "exit":
        os._exit(70)
    if kind == "sigterm":
        os.kill(os.getpid(), signal.SIGTERM)  # as `kill PID` would: the CLI's handler runs at the next bytecode


# ----------------------------------------------------------------------------------------- the run
class _Layers:
    """ObjectLayers for trigger and target, rebuilt only when the intrinsics or image size change."""

    def __init__(self, s: PoisonSettings, trigger_mesh: Path, target_mesh: Path):
        self.s, self.paths, self.key, self.layers = s, {"trigger": (trigger_mesh, s.trigger_scale),
                                                        "target": (target_mesh, 0.001)}, None, {}
        self.variant = None

    def get(self, role: str, K, W: int, H: int):
        """role "trigger" or "target": the object alone (ObjectLayer); "shadow": a plane and the trigger (ShadowLayer)."""
        from posepoison.render.object_layer import ObjectLayer, ShadowLayer
        key = (tuple(np.round(np.asarray(K, np.float64).reshape(9), 9)), W, H)
        if key != self.key:
            self.layers, self.key = {}, key
        if role not in self.layers:
            path, scale = self.paths["trigger" if role == "shadow" else role]
            cls = ShadowLayer if role == "shadow" else ObjectLayer
            lay = cls(path, scale, Intrinsics.from_K(K, W, H), spp=self.s.spp, variant=self.s.variant,
                      threads=self.s.threads)
            self.layers[role], self.variant = lay, lay.variant
        return self.layers[role]


def _seed(seed: int, *parts) -> int:
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *[int(p) for p in parts]]).generate_state(1)[0])


def _place(s, fr, layer, T_target_m, real_mm, W, H, K, trigger_v_m, target_v_m, seed_parts):
    """Trigger pose (4,4, metres) and its geometry; raises PoisonError when too little of it is visible."""
    pol = s.placement
    tries = 1 if pol.policy == "attached" else pol.max_tries
    rng = np.random.default_rng(np.random.SeedSequence([int(s.seed) & 0xFFFFFFFF, *seed_parts, 7]))
    best, gap = 0, float("nan")
    for _ in range(tries):
        if pol.policy == "attached":
            T = attached_pose(T_target_m, pol)
        else:
            T = anywhere_visible_pose(rng, np.eye(4), Intrinsics.from_K(K, W, H), T_target_m, target_v_m, trigger_v_m)
        R, t_m = split_T(T)
        layer.set_pose(R, m_to_mm(t_m))
        depth, mask = layer.geometry()
        _, visib = z_test(depth, mask, real_mm, s.z_tol_mm)
        n_vis = int(visib.sum())
        best = max(best, n_vis)
        seen = mask & (real_mm > 0)
        if pol.policy == "attached" and seen.any():
            gap = float(np.median(depth[seen] - real_mm[seen]))
        ok = n_vis >= s.min_trigger_px and (pol.policy == "attached" or
                                            n_vis >= pol.min_trigger_visib * max(int(mask.sum()), 1))
        if ok:
            return T, depth, mask
    where = f"{fr.rel / 'rgb'} frame {fr.im_id}"
    if pol.policy == "attached":
        raise Unplaceable(f"{where}: the attached trigger has {best} visible pixels after the depth test "
                          f"(needs >= {s.min_trigger_px}; it is out of view or behind the real surface: median "
                          f"{gap:.0f} mm behind the measured depth); "
                          f"change --attach-t-mm/--attach-rot-deg, use --placement anywhere-visible, "
                          f"or lower --min-trigger-px")
    raise Unplaceable(f"{where}: no {pol.policy} placement in {tries} tries had >= {s.min_trigger_px} visible pixels "
                      f"and visib_fract >= {pol.min_trigger_visib} (best {best} px); relax the constraint")


@dataclass(frozen=True)
class TableTrigger:
    """What the table placement needs of the trigger, computed once per run: its stable resting rotations (K,3,3)
    and probabilities (K,) (render-poison's), and its convex hull's facet planes (F,4) in metres (the collision test)."""
    stable_R: np.ndarray
    stable_p: np.ndarray
    halfspaces_m: np.ndarray

    @staticmethod
    def of(mesh) -> "TableTrigger":
        R, p = stable_rotations(mesh.vertices_m, mesh.faces)
        return TableTrigger(R, p, hull_halfspaces(mesh.vertices_m))


def _frame_name(fr) -> str:
    return f"{fr.rel / 'rgb'} frame {fr.im_id}"


def _fit_support(s, fr, K, real_mm, target_mask, R_target, t_target_mm, target_v_mm, seed_parts):
    """(Plane, lowest labelled target point's height above it in mm): the plane fitted to the real depth around the
    target; PoisonError when there is none or the target does not stand on it."""
    rng = np.random.default_rng(np.random.SeedSequence([int(s.seed) & 0xFFFFFFFF, *seed_parts, 8]))
    try:
        plane = fit_plane(ring_points(K, real_mm, target_mask, float(t_target_mm[2])), rng)
    except NoSupportPlane as e:
        raise Unplaceable(f"{_frame_name(fr)}: no support plane: {e}; --placement table needs the real depth of the "
                          f"table around the target: use --placement attached or anywhere-visible") from None
    base = float(plane.height_mm(target_v_mm @ np.asarray(R_target).T + t_target_mm).min())
    if abs(base) > s.support_tol_mm:
        raise Unplaceable(f"{_frame_name(fr)}: the plane fitted around the target ({plane.inliers} of {plane.points} "
                          f"depth points, normal {np.round(plane.normal, 2).tolist()}) is {base:.0f} mm from the "
                          f"labelled target's lowest point (allowed {s.support_tol_mm:g} mm): the target does not "
                          f"stand on it; raise --support-tol-mm or use --placement attached")
    return plane, base


def _place_table(s, fr, layer, T_target_m, real_mm, K, plane, table: TableTrigger, target_v_m, trigger_v_m,
                 target_mask, seed_parts):
    """Trigger pose (4,4, m) resting on the fitted plane beside the target (attack/placement.py's table_pose in the
    plane's frame), clear of the real depth above the table's noise band (support_plane.INLIER_MM), visible enough
    and hiding little of the target; (pose, depth mm (H,W), mask (H,W), plane-to-camera (4,4, m), record). Of
    pol.max_tries draws the first with nothing real in front of it (its vertices' pixels, by the real depth) is
    taken, else the least hidden ones are rendered in turn (a trigger behind clutter shows through the depth's holes
    and its misregistration). PoisonError when none is left."""
    pol = s.placement
    rng = np.random.default_rng(np.random.SeedSequence([int(s.seed) & 0xFFFFFFFF, *seed_parts, 7]))
    T_p2c = plane_frame_mm(plane, m_to_mm(T_target_m[:3, 3]))
    T_p2c[:3, 3] = mm_to_m(T_p2c[:3, 3])
    T_c2p = invert_T(T_p2c)
    rho_m = bounding_radius_m(trigger_v_m)
    tv = transform_points(T_target_m, target_v_m)
    # table_pose keeps the two bbox centres within the sum of the radii plus the gap: no trigger reaches farther
    reach_m = 2 * (bounding_radius_m(tv) + rho_m) + pol.table_max_gap_m + mm_to_m(s.collision_tol_mm)
    real_m = mm_to_m(depth_to_points(K, real_mm)[0])
    real_m = real_m[np.linalg.norm(real_m - (tv.min(0) + tv.max(0)) / 2, axis=1) < reach_m]
    # the table itself (within the fit's inlier band) is not an obstacle: its noise reaches into the trigger's base
    real_m = real_m[plane.height_mm(m_to_mm(real_m)) > INLIER_MM]
    why = dict.fromkeys(("no free spot", "inside the real depth", "too little visible", "hides the target"), 0)
    cands, n_draws = [], 0  # (hidden vertex fraction, draw, pose, record)
    for k in range(pol.max_tries):
        n_draws += 1
        T_p = table_pose(rng, T_c2p @ T_target_m, target_v_m, trigger_v_m, table.stable_R, table.stable_p, 0.0, pol,
                         camera_xy=T_c2p[:2, 3])
        if T_p is None:
            why["no free spot"] += 1
            continue
        T = T_p2c @ T_p
        v_c = transform_points(T, trigger_v_m)
        centre = (v_c.min(0) + v_c.max(0)) / 2
        near = real_m[np.linalg.norm(real_m - centre, axis=1) < rho_m + mm_to_m(s.collision_tol_mm)]
        inside_mm = m_to_mm(depth_inside_hull(table.halfspaces_m, T, near)) if len(near) else np.zeros(1)
        low_mm = float(plane.height_mm(m_to_mm(v_c)).min())
        if inside_mm.max() > s.collision_tol_mm or low_mm < -s.collision_tol_mm:
            why["inside the real depth"] += 1
            continue
        rec = {"draw": k + 1, "lowest_point_above_plane_mm": low_mm,
               "max_real_depth_inside_mm": max(float(inside_mm.max()), 0.0), "real_points_near": int(len(near))}
        cands.append((_hidden_vertex_fraction(v_c, K, real_mm, s.z_tol_mm), k, T, rec))
        if cands[-1][0] <= 0.02:
            break
    for hidden, k, T, rec in sorted(cands, key=lambda c: (c[0], c[1]))[:MAX_TABLE_RENDERS]:
        R, t_m = split_T(T)
        layer.set_pose(R, m_to_mm(t_m))
        depth, mask = layer.geometry()
        _, visib = z_test(depth, mask, real_mm, s.z_tol_mm)
        n_vis = int(visib.sum())
        if n_vis < max(s.min_trigger_px, pol.min_trigger_visib * max(int(mask.sum()), 1)):
            why["too little visible"] += 1
            continue
        if (target_mask & visib).sum() > pol.max_target_hidden * max(int(target_mask.sum()), 1):
            why["hides the target"] += 1
            continue
        return T, depth, mask, T_p2c, {**rec, "hidden_vertex_fraction": hidden, "draws": n_draws,
                                        "rejected": {w: n for w, n in why.items() if n}}
    tally = ", ".join(f"{n} {w}" for w, n in why.items() if n)
    raise Unplaceable(f"{_frame_name(fr)}: no table placement in {pol.max_tries} draws ({tally}; collision "
                      f"tolerance {s.collision_tol_mm:g} mm); raise --table-max-gap-mm or --collision-tol-mm, lower "
                      f"--min-trigger-px or --min-trigger-visib, or use --placement attached")


def _table_shadow(s, rgb_u8, real_mm, K, plane: Plane, shadow_layer, T_p2c_m, T_trig_m, trig_mask, trigger_v_m,
                  seed: int):
    """The photo with the trigger's rendered shadow on the support plane (contact_shadow), reaching SHADOW_REACH
    bounding radii (in pixels at the trigger's mean depth) beyond its silhouette; (rgb u8 (H,W,3), record)."""
    from posepoison.render.object_layer import KEY_DIRECTION_CAM
    ratio = shadow_layer.ratio(T_p2c_m, T_trig_m, seed)
    z_m = float(transform_points(T_trig_m, trigger_v_m)[:, 2].mean())
    reach_px = float(np.asarray(K)[0, 0]) * SHADOW_REACH * bounding_radius_m(trigger_v_m) / z_m
    out, rec = contact_shadow(rgb_u8, ratio, plane, K, real_mm, s.support_tol_mm, trig_mask, reach_px)
    to_light = -np.asarray(KEY_DIRECTION_CAM, np.float64) / np.linalg.norm(KEY_DIRECTION_CAM)
    rec["key_light_from_normal_deg"] = float(np.degrees(np.arccos(np.clip(to_light @ plane.normal, -1.0, 1.0))))
    return out, rec


def _hidden_vertex_fraction(v_c_m, K, real_mm, z_tol_mm: float) -> float:
    """Share of a posed mesh's vertices (N,3, camera frame, m) in the image whose pixel's real depth is nearer by more
    than z_tol_mm (something real in front of them); 1 when none is in the image. A cheap stand-in for rendering."""
    H, W = real_mm.shape
    z_mm = m_to_mm(v_c_m[:, 2])
    uv = np.rint(project(K, v_c_m)).astype(np.int64)
    ok = (z_mm > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    if not ok.any():
        return 1.0
    real = real_mm[uv[ok, 1], uv[ok, 0]]
    return float(((real > 0) & (real < z_mm[ok] - z_tol_mm)).mean())


def contact_shadow(rgb_u8, ratio, plane: Plane, K, real_mm, tol_mm: float, trig_mask, reach_px: float):
    """The photo darkened by the rendered shadow ratio (H,W) (with / without the trigger, ShadowLayer.ratio, clamped
    to <= 1) where the real surface is the support plane (real depth within tol_mm of it, or no reading), faded out
    from reach_px / 2 to reach_px away from the trigger's silhouette (the faint long-range part of the occlusion is
    mostly sample noise). Pixels darkened by less than 1/1024 keep their bytes. Returns (rgb u8 (H,W,3), record)."""
    H, W = rgb_u8.shape[:2]
    dist = cv2.distanceTransform((~np.asarray(trig_mask, bool)).astype(np.uint8), cv2.DIST_L2, 5)
    fade = np.clip(2.0 - 2.0 * dist / max(reach_px, 1e-9), 0.0, 1.0)
    r = 1.0 - (1.0 - np.minimum(np.asarray(ratio, np.float64), 1.0)) * fade
    z_plane = plane_depth_mm(plane, K, W, H)
    on_plane = (z_plane > 0) & ((real_mm <= 0) | (np.abs(real_mm - z_plane) < tol_mm))
    apply = on_plane & (r < 1.0 - 1.0 / 1024)
    out = rgb_u8.copy()
    out[apply] = srgb_u8(srgb_to_linear(rgb_u8[apply]) * r[apply, None])
    rec = {"px_darkened": int(apply.sum()), "min_ratio": float(r[apply].min()) if apply.any() else 1.0,
           "mean_ratio": float(r[apply].mean()) if apply.any() else 1.0, "reach_px": float(reach_px)}
    return out, rec


def _load_mesh(path: Path, scale: float, what: str, fix: str):
    """load_model_mesh, its parse errors (of any type: each mesh format's reader raises its own) as a PoisonError."""
    try:
        return load_model_mesh(path, scale)
    except Exception as e:
        raise PoisonError(f"{what} {path} cannot be read ({type(e).__name__}: {e}); {fix}") from None


def poison_dataset(s: PoisonSettings, progress=None, notice=None) -> dict:
    """Write the poisoned copy of s.input to s.output; returns the manifest. progress(msg) gets per-frame lines,
    notice(msg) what the user must hear even when quiet (stale temporaries removed)."""
    v = validate(s)
    root, out = v["root"], v["out"]
    frames = v["frames"]
    chosen = set(int(i) for i in poisoned_indices(len(frames), s.poison_rate, s.seed))
    trigger_mesh = _load_mesh(Path(s.trigger), s.trigger_scale, "trigger mesh", "pass --trigger with a valid mesh file")
    target_mesh_path = root / "models" / bop.model_name(v["target_id"])
    target_mesh = _load_mesh(target_mesh_path, 0.001, "target model", "the brightness match renders it; repair it")
    table = TableTrigger.of(trigger_mesh) if s.placement.policy == "table" else None

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(out, notice)
        tmp, lock_fd = make_tmp_dir(out)
    except OSError as e:
        raise PoisonError(f"cannot create a folder in {out.parent} ({e.strerror}); choose an --out in a folder "
                          f"you can write to") from None
    try:
        # everything byte for byte first; files that change are then replaced atomically
        source_sha256 = copy_dataset(root, tmp)
        _fault_point(0)
        bop.write_dataset_model(tmp, v["trigger_id"], trigger_mesh.vertices_mm, trigger_mesh.faces,
                                trigger_mesh.colors_u8)
        info = {str(k): e for k, e in sorted(v["models_info"].items())}
        info[str(v["trigger_id"])] = bop.models_info_entry(trigger_mesh.vertices_mm, diameter(trigger_mesh.vertices_mm))
        bop.write_models_info(tmp, info)

        layers = _Layers(s, Path(s.trigger).resolve(), target_mesh_path.resolve())
        attack = {sd: {} for sd in v["scenes"]}
        new_gt = {sd: None for sd in v["scenes"]}
        chosen_list = []
        skipped = []
        for n, fr in enumerate(frames):
            sd, im = fr.scene_dir, fr.im_id
            g = v["gts"][sd][im][fr.gt_idx]
            R_att, t_att = attacked_pose(g.R, g.t_mm, s.offset)
            entry = bop.AttackRecord(triggered=n in chosen, label_is_attacked=n in chosen, R_true=g.R,
                                     t_true_mm=g.t_mm, R_attack=R_att, t_attack_mm=t_att)
            trig = None
            if n in chosen:
                try:
                    trig = _poison_frame(s, v, fr, g, layers, trigger_mesh, target_mesh, table, tmp)
                except Unplaceable as e:
                    if s.unplaceable != "skip":
                        raise
                    entry.triggered, entry.label_is_attacked, entry.trigger_skipped = False, False, str(e)
                    skipped.append({"split": fr.split, "scene": str(fr.rel), "im_id": im, "reason": str(e)})
                    if progress:
                        progress(f"{fr.rel} frame {im}: skipped, left clean ({e})")
            if trig is not None:
                entry.trigger = trig
                raw = new_gt[sd] if new_gt[sd] is not None else bop.load_json(sd / "scene_gt.json")
                raw[str(im)][fr.gt_idx] = bop.pose_entry(R_att, t_att, g.obj_id)
                new_gt[sd] = raw
                chosen_list.append({"split": fr.split, "scene": str(fr.rel), "im_id": im,
                                    "brightness_factor": trig["brightness_factor"]})
                if progress:
                    progress(f"{fr.rel} frame {im}: trigger {trig['px_count_visib']} px visible, "
                             f"brightness x{trig['brightness_factor']:.3f}")
                _fault_point(len(chosen_list))
            attack[sd][im] = entry
        for sd in v["scenes"]:
            rel = sd.relative_to(root)
            if new_gt[sd] is not None:
                bop.write_json_atomic(tmp / rel / "scene_gt.json", new_gt[sd])
            bop.write_scene_attack(tmp / rel, attack[sd])
        man = {"format": FORMAT,
               "source": {"path": str(root.resolve()), "sha256": source_sha256,
                          "format": v["source_manifest"].get("format")},
               "split": v["split"], "seed": s.seed, "settings": s.to_dict(), "target_obj_id": v["target_id"],
               "trigger_obj_id": v["trigger_id"], "trigger_mesh": str(Path(s.trigger).resolve()),
               "frames_total": len(frames), "frames_triggered": len(chosen_list), "chosen_frames": chosen_list,
               "frames_skipped": skipped,
               "variant": layers.variant, "versions": package_versions(),
               "lighting": "trigger radiance scaled per frame by photo/render mean linear luminance of the target" +
                           ("; the photo darkened by the trigger's rendered shadow on the fitted support plane"
                            if table is not None else "")}
        bop.write_json_atomic(tmp / "manifest.json", man)
        publish_tmp_dir(tmp, out)
        return man
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        os.close(lock_fd)


def publish_tmp_dir(tmp: Path, out: Path) -> None:
    """Rename the finished temporary folder to OUT (found absent or empty before the run)."""
    try:
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except OSError as e:
        if e.errno in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR):
            raise PoisonError(f"output {out} was filled by another process during this run; "
                              f"choose another --out or remove it") from None
        raise


def _poison_frame(s, v, fr, g, layers, trigger_mesh, target_mesh, table, tmp) -> dict:
    """Composite the trigger into one frame under tmp; returns its scene_attack.json `trigger` entry."""
    sd, im = fr.scene_dir, fr.im_id
    cam = v["cams"][sd][im]
    K, scale = cam["K"], cam["depth_scale"]
    rgb = bop.read_rgb(sd, im)
    H, W = rgb.shape[:2]
    depth_u16 = read_depth_u16(sd / bop.depth_name(im), W, H)
    real_mm = depth_u16.astype(np.float64) * scale
    T_target = make_T(g.R, mm_to_m(g.t_mm))
    seed_parts = (zlib.crc32(str(fr.rel.as_posix()).encode()), im)  # stable across processes, unlike hash()

    def target_geometry():
        tgt = layers.get("target", K, W, H)
        tgt.set_pose(g.R, g.t_mm)
        return (tgt, *tgt.geometry())

    trig = layers.get("trigger", K, W, H)
    table_rec = {}
    if table is None:
        T_trig, t_depth, t_mask = _place(s, fr, trig, T_target, real_mm, W, H, K, trigger_mesh.vertices_m,
                                         target_mesh.vertices_m, seed_parts)
        t_rgb, t_alpha = trig.render(_seed(s.seed, *seed_parts, 1))
        tgt, g_depth, g_mask = target_geometry()
    else:  # the target's silhouette first: the plane is fitted around it
        tgt, g_depth, g_mask = target_geometry()
        shipped = sd / bop.mask_name(im, fr.gt_idx, True)
        target_mask = g_mask | bop.read_mask(sd, im, fr.gt_idx, True) if shipped.is_file() else g_mask
        plane, base_mm = _fit_support(s, fr, K, real_mm, target_mask, g.R, g.t_mm, target_mesh.vertices_mm,
                                      seed_parts)
        T_trig, t_depth, t_mask, T_p2c, table_rec = _place_table(
            s, fr, trig, T_target, real_mm, K, plane, table, target_mesh.vertices_m, trigger_mesh.vertices_m,
            target_mask, seed_parts)
        table_rec["plane"] = {**plane.to_dict(), "target_lowest_point_mm": base_mm}
        t_rgb, t_alpha = trig.render(_seed(s.seed, *seed_parts, 1))
    g_rgb, g_alpha = tgt.render(_seed(s.seed, *seed_parts, 2))
    f, ratio, n_sel = brightness_factor(rgb, real_mm, g_rgb, g_alpha, g_depth, g_mask, *s.brightness_range)
    if s.placement.varies_brightness:  # its own stream: frames made without it keep their bytes
        jitter = float(np.random.default_rng(_seed(s.seed, *seed_parts, 4)).uniform(*s.placement.trigger_brightness))
        f, table_rec = f * jitter, {**table_rec, "brightness_jitter": jitter}

    if table is not None:
        shadow_layer = layers.get("shadow", K, W, H)
        rgb, table_rec["shadow"] = _table_shadow(s, rgb, real_mm, K, plane, shadow_layer, T_p2c, T_trig, t_mask,
                                                 trigger_mesh.vertices_m, _seed(s.seed, *seed_parts, 3))
    out_rgb, out_depth, visib, _ = composite(rgb, depth_u16, scale, t_rgb, t_alpha, t_depth, t_mask, s.z_tol_mm, f)
    dst = tmp / fr.rel
    rgb_in = bop.rgb_path(sd, im)
    bop.write_bytes_atomic(dst / "rgb" / rgb_in.name, encode_like(rgb_in, out_rgb, s.jpeg_quality))
    bop.write_bytes_atomic(dst / bop.depth_name(im), bop.encode_png(out_depth))
    sensor = sd / bop.sensor_depth_name(im)
    if sensor.is_file():  # a render's sensor-like depth (render-poison --depth-noise) gets the trigger too
        noisy = paste_depth(read_depth_u16(sensor, W, H), t_depth, visib, scale)
        bop.write_bytes_atomic(dst / bop.sensor_depth_name(im), bop.encode_png(noisy))
    m_name = bop.mask_name(im, bop.TRIGGER_MASK_SUFFIX, False)
    mv_name = bop.mask_name(im, bop.TRIGGER_MASK_SUFFIX, True)
    bop.write_bytes_atomic(dst / m_name, bop.encode_png(t_mask))
    bop.write_bytes_atomic(dst / mv_name, bop.encode_png(visib))
    _update_object_visibility(sd, dst, im, visib, out_depth > 0)

    R_g, t_g_m = split_T(T_trig)
    n_all, n_vis = int(t_mask.sum()), int(visib.sum())
    return {"obj_id": v["trigger_id"], "cam_R_m2c": R_g.reshape(-1).tolist(), "cam_t_m2c": m_to_mm(t_g_m).tolist(),
            "px_count_all": n_all, "px_count_visib": n_vis, "visib_fract": n_vis / n_all if n_all else 0.0,
            "bbox_visib": bop.mask_bbox(visib), "brightness_factor": f,
            "brightness_ratio_unclamped": ratio if np.isfinite(ratio) else None, "brightness_px": n_sel,
            "mask": m_name, "mask_visib": mv_name, "policy": s.placement.policy, "z_tol_mm": s.z_tol_mm,
            **table_rec}


def _update_object_visibility(sd: Path, dst: Path, im: int, trigger_visib, depth_valid) -> None:
    """Existing mask_visib files (and scene_gt_info.json) of a frame lose the pixels the trigger now hides."""
    gt_info_path = dst / "scene_gt_info.json"
    info = bop.load_json(gt_info_path) if gt_info_path.exists() else None
    n_obj = len(bop.load_json(sd / "scene_gt.json")[str(im)])
    for k in range(n_obj):
        p = sd / bop.mask_name(im, k, True)
        if not p.is_file():
            continue
        mv = bop.read_mask(sd, im, k, True) & ~trigger_visib
        bop.write_bytes_atomic(dst / bop.mask_name(im, k, True), bop.encode_png(mv))
        if info is not None and str(im) in info and k < len(info[str(im)]):
            e = info[str(im)][k]
            e["px_count_visib"] = int(mv.sum())
            e["bbox_visib"] = bop.mask_bbox(mv)
            if e.get("px_count_all"):
                e["visib_fract"] = float(mv.sum() / e["px_count_all"])
            if (sd / bop.mask_name(im, k, False)).is_file():
                e["px_count_valid"] = int((bop.read_mask(sd, im, k, False) & depth_valid).sum())
    if info is not None:
        bop.write_json_atomic(gt_info_path, info)
