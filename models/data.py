"""Training/inference samples from BOP scene folders: object crops with adjusted intrinsics, masks, depth points.

Labels come from scene_gt.json, the camera from scene_camera.json, the object from models/ (all via core/bop.py);
scene_attack.json is never opened here. The target is gt index 0 of every frame.

Crops: a square box (x0, y0, side) in original pixels is warped to `size` x `size`; the crop's intrinsics are the
original ones shifted by the box offset and scaled with `Intrinsics.scaled`, so projecting with the crop K lands on
crop pixels exactly. At training time the box is the visible-mask bbox enlarged by `BOX_SCALE` (with random jitter
when augmenting) or, with probability `full_frame_prob`, the whole letterboxed image (so that PVNet also learns to
segment at full-frame scale, which its first inference pass needs). Depth points are back-projected with the
original cam_K inside the mask and their crop pixel is recorded in `choose` (DenseFusion's per-pixel fusion).

PoseDiffusion training also gets its diffusion draws (`diffusion_draws` times in [0, 1) and (draws, CODE_DIM) normal
noise) with the sample, so that its loss is as deterministic as the others'.

Randomness: sample `index` of epoch `epoch` uses `np.random.default_rng([seed, epoch, index])`, so results do not
depend on worker count or order; the `EpochSampler` hands out (epoch, index) keys from the main process.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from posepoison.core import bop
from posepoison.core.camera import Intrinsics, depth_to_points, project

from .keypoints import ObjectGeometry, vector_field
from .posediffusion import CODE_DIM

BOX_SCALE = 1.3        # crop side = BOX_SCALE * max(bbox w, h): context around the object
MIN_BOX_SIDE = 24.0    # px, so tiny masks do not blow up the zoom
MIN_VISIBLE_PX = 30    # frames whose target shows fewer pixels are left out of training


# ----------------------------------------------------------------------------------------- frame index
@dataclass(frozen=True)
class FrameRef:
    """One frame of one scene with its target label (gt index 0) and camera."""
    scene_dir: Path
    scene_id: int
    im_id: int
    obj_id: int
    R: np.ndarray        # (3,3) label rotation model->camera
    t_mm: np.ndarray     # (3,)
    K: np.ndarray        # (3,3) original cam_K
    depth_scale: float   # depth png value * depth_scale = mm


def scene_id_of(scene_dir) -> int:
    """BOP scene id: the scene folder's integer name."""
    name = Path(scene_dir).name
    if not name.isdigit():
        raise ValueError(f"{scene_dir}: a BOP scene folder must have an integer name such as 000000")
    return int(name)


def index_frames(data_dirs, labelled: bool = True) -> list[FrameRef]:
    """Frames of every scene folder at or below each of `data_dirs`, sorted by (scene folder, im_id).

    labelled=True reads scene_gt.json (targets) and skips frames whose target is (nearly) invisible according to
    scene_gt_info.json; labelled=False lists the frames of scene_camera.json with identity placeholders for labels."""
    out = []
    for d in data_dirs:
        scenes = bop.find_scene_dirs(d) if labelled else sorted({p.parent for p in Path(d).rglob("scene_camera.json")}
                                                                 | ({Path(d)} if (Path(d) / "scene_camera.json").exists() else set()))
        if not scenes:
            raise FileNotFoundError(f"{d}: no BOP scene folders (with {'scene_gt' if labelled else 'scene_camera'}.json) found")
        for sd in scenes:
            cams = bop.read_scene_camera(sd)
            gts = bop.read_scene_gt(sd) if labelled else {}
            info = bop.read_scene_gt_info(sd) if labelled and (sd / "scene_gt_info.json").exists() else {}
            for im_id in sorted(cams if not labelled else gts):
                if labelled:
                    if not gts[im_id]:
                        continue
                    if im_id in info and info[im_id][0].get("px_count_visib", MIN_VISIBLE_PX) < MIN_VISIBLE_PX:
                        continue
                    g = gts[im_id][0]
                    R, t, obj = g.R, g.t_mm, g.obj_id
                else:
                    R, t, obj = np.eye(3), np.zeros(3), -1
                c = cams[im_id]
                out.append(FrameRef(Path(sd), scene_id_of(sd), im_id, obj, R, t, c["K"], c["depth_scale"]))
    return out


def split_frames(frames: list, val_fraction: float, seed: int) -> tuple[list, list]:
    """Deterministic (train, val) split; val gets round(fraction * n) frames, at least 1 when fraction > 0 and n > 1."""
    n = len(frames)
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n > 1:
        n_val = min(max(n_val, 1), n - 1)
    perm = np.random.default_rng([seed, 7]).permutation(n)
    val_idx = set(perm[:n_val].tolist())
    return [f for i, f in enumerate(frames) if i not in val_idx], [f for i, f in enumerate(frames) if i in val_idx]


# ----------------------------------------------------------------------------------------- decoding
@dataclass
class Frame:
    rgb: np.ndarray       # (H,W,3) uint8
    depth_mm: np.ndarray  # (H,W) float32, 0 = no reading
    mask: np.ndarray | None  # (H,W) bool visible mask of gt index 0 (None when not available)

    def nbytes(self) -> int:
        return self.rgb.nbytes + self.depth_mm.nbytes + (0 if self.mask is None else self.mask.nbytes)


def read_frame_depth_mm(ref: FrameRef, shape_hw: tuple) -> np.ndarray:
    """(H,W) float32 depth in mm, 0 = no reading: the sensor-like depth_noisy/ where the frame has one (models that
    take depth learn the real sensor's noise and holes from it), else depth/, else zeros."""
    noisy = ref.scene_dir / bop.sensor_depth_name(ref.im_id)
    if noisy.exists():
        d = cv2.imread(str(noisy), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise FileNotFoundError(f"{noisy} is unreadable; re-render the frame or delete {noisy.parent}")
        return d.astype(np.float32) * np.float32(ref.depth_scale)
    if (ref.scene_dir / bop.depth_name(ref.im_id)).exists():
        return bop.read_depth_mm(ref.scene_dir, ref.im_id, ref.depth_scale).astype(np.float32)
    return np.zeros(shape_hw, np.float32)


def load_frame(ref: FrameRef, need_mask: bool = True) -> Frame:
    """Decode rgb, depth (read_frame_depth_mm) and the target's visible mask (mask_visib/IIIIII_000000.png, else
    mask/)."""
    rgb = bop.read_rgb(ref.scene_dir, ref.im_id)
    depth = read_frame_depth_mm(ref, rgb.shape[:2])
    mask = None
    for visib in (True, False):
        if (ref.scene_dir / bop.mask_name(ref.im_id, 0, visib)).exists():
            mask = bop.read_mask(ref.scene_dir, ref.im_id, 0, visib)
            break
    if mask is None and need_mask:
        raise FileNotFoundError(f"{ref.scene_dir}: frame {ref.im_id} has no mask_visib/ or mask/ for gt index 0")
    return Frame(rgb, depth, mask)


# ----------------------------------------------------------------------------------------- crops
def box_from_mask(mask: np.ndarray, scale: float = BOX_SCALE) -> np.ndarray:
    """Square box (x0, y0, side) in pixels around the True pixels of a (H,W) mask, side = scale * max(w, h)."""
    x, y, w, h = bop.mask_extent(mask)
    if w <= 0:
        raise ValueError("box_from_mask: empty mask")
    return box_from_bbox(x, y, w, h, scale)


def box_from_bbox(x, y, w, h, scale: float = BOX_SCALE) -> np.ndarray:
    """Square box (x0, y0, side) centred on the pixel bbox [x, y, w, h], side = scale * max(w, h)."""
    side = max(scale * max(w, h), MIN_BOX_SIDE)
    cx, cy = x + (w - 1) / 2.0, y + (h - 1) / 2.0
    return np.array([cx + 0.5 - side / 2.0, cy + 0.5 - side / 2.0, side])


def full_box(width: int, height: int) -> np.ndarray:
    """Square box (x0, y0, side) letterboxing the whole (width, height) image."""
    side = float(max(width, height))
    return np.array([(width - side) / 2.0, (height - side) / 2.0, side])


def crop_affine(box, size: int) -> np.ndarray:
    """(2,3) map original pixel -> crop pixel, u' = (u - x0 + 0.5) * size/side - 0.5 (pixel centres at integers)."""
    x0, y0, side = box
    s = size / side
    return np.array([[s, 0.0, (0.5 - x0) * s - 0.5], [0.0, s, (0.5 - y0) * s - 0.5]])


def box_from_crop_mask(mask_c: np.ndarray, box, scale: float = BOX_SCALE) -> np.ndarray:
    """Square box in ORIGINAL pixels around the True pixels of a (S,S) mask predicted on the crop `box`."""
    x, y, w, h = bop.mask_extent(mask_c)
    if w <= 0:
        raise ValueError("box_from_crop_mask: empty mask")
    x0, y0, side = box
    s = mask_c.shape[1] / side
    return box_from_bbox((x + 0.5) / s - 0.5 + x0, (y + 0.5) / s - 0.5 + y0, w / s, h / s, scale)


def crop_K(K, box, size: int) -> np.ndarray:
    """(3,3) intrinsics of the crop: cam_K shifted by the box offset, then `Intrinsics.scaled` by size/side."""
    x0, y0, side = box
    intr = Intrinsics.from_K(K, 1, 1)
    shifted = Intrinsics(intr.fx, intr.fy, intr.cx - x0, intr.cy - y0, max(int(round(side)), 1), max(int(round(side)), 1))
    return shifted.scaled(size / side, size / side).K


def crop_image(img: np.ndarray, box, size: int, nearest: bool = False) -> np.ndarray:
    """Warp the box region of an (H,W[,C]) image to (size,size[,C]); outside the image is 0. Blurred before strong zoom-out."""
    A = crop_affine(box, size)
    s = A[0, 0]
    if not nearest and s < 0.5:  # anti-alias: warpAffine has no area filter
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=0.4 / s)
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.warpAffine(img, A, (size, size), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def paste_crop(img_c: np.ndarray, box, shape_hw: tuple) -> np.ndarray:
    """Inverse of crop_image: warp a (S,S[,C]) crop of `box` back onto an (H,W[,C]) image (bilinear), 0 outside the
    box."""
    h, w = shape_hw
    A = crop_affine(box, img_c.shape[0])
    return cv2.warpAffine(img_c, A, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def jitter_box(box, rng: np.random.Generator, shift: float = 0.1, scale: float = 0.1) -> np.ndarray:
    """Random shift (fraction of side) and zoom of a square box: augmentation."""
    x0, y0, side = box
    new_side = side * np.exp(rng.uniform(-scale, scale))
    cx = x0 + side / 2 + rng.uniform(-shift, shift) * side
    cy = y0 + side / 2 + rng.uniform(-shift, shift) * side
    return np.array([cx - new_side / 2, cy - new_side / 2, new_side])


def colour_jitter(rgb: np.ndarray, rng: np.random.Generator, gain: float = 0.2, offset: float = 20.0) -> np.ndarray:
    """Per-channel gain and brightness offset on a uint8 image: augmentation."""
    g = rng.uniform(1 - gain, 1 + gain, size=3)
    o = rng.uniform(-offset, offset)
    return np.clip(rgb.astype(np.float32) * g + o, 0, 255).astype(np.uint8)


def camera_jitter(rgb: np.ndarray, rng: np.random.Generator, a: "Augment") -> np.ndarray:
    """What a real RGB camera adds to a uint8 (S,S,3) crop and a renderer does not: a hue shift (up to `a.hue_deg`),
    a saturation scale in [1 - a.saturation, 1 + a.saturation], grey with probability `a.gray_prob`, a Gaussian blur
    of sigma up to `a.blur_sigma_px` crop pixels with probability `a.blur_prob` (lens and demosaicing softness), and
    Gaussian noise of a std up to `a.noise_std` 8-bit levels. A field left at 0 draws nothing from `rng`, so the
    basic augmentation's samples stay as they were."""
    out = rgb
    if a.hue_deg or a.saturation:
        hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV).astype(np.float32)   # H in [0, 180): 2 degrees per level
        hsv[..., 0] = np.mod(hsv[..., 0] + rng.uniform(-a.hue_deg, a.hue_deg) / 2.0, 180.0)
        hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(1 - a.saturation, 1 + a.saturation), 0, 255)
        out = cv2.cvtColor(np.rint(hsv).astype(np.uint8), cv2.COLOR_HSV2RGB)
    if a.gray_prob and rng.random() < a.gray_prob:
        out = np.repeat(cv2.cvtColor(out, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)
    if a.blur_prob and rng.random() < a.blur_prob:
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=rng.uniform(0.3, a.blur_sigma_px))
    if a.noise_std:
        noise = rng.standard_normal(out.shape).astype(np.float32) * rng.uniform(0, a.noise_std)
        out = np.clip(out.astype(np.float32) + noise, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(out)


def sample_depth_points(K, depth_mm, mask, box, size: int, n: int, rng: np.random.Generator):
    """Back-project depth inside mask with cam_K; pick n (with replacement if fewer).

    Returns ((n,3) float32 points mm, (n,) int64 flat crop-pixel indices v'*size+u', number of valid depth pixels)."""
    pts, uv = depth_to_points(K, depth_mm, mask)
    if len(pts) == 0:
        return np.zeros((n, 3), np.float32), np.zeros(n, np.int64), 0
    idx = rng.choice(len(pts), size=n, replace=len(pts) < n)
    A = crop_affine(box, size)
    cuv = uv[idx].astype(np.float64) @ A[:, :2].T + A[:, 2]
    cu = np.clip(np.rint(cuv[:, 0]), 0, size - 1).astype(np.int64)
    cv_ = np.clip(np.rint(cuv[:, 1]), 0, size - 1).astype(np.int64)
    return pts[idx].astype(np.float32), cv_ * size + cu, len(pts)


def make_sample(ref: FrameRef, frame: Frame, box, geom: ObjectGeometry, size: int, n_points: int,
                rng: np.random.Generator, with_vectors: bool) -> dict:
    """Everything one model step needs for one frame and crop box (numpy arrays; see module docstring)."""
    Kc = crop_K(ref.K, box, size)
    crop = crop_image(frame.rgb, box, size)
    mask = frame.mask if frame.mask is not None else np.zeros(frame.rgb.shape[:2], bool)
    mask_c = crop_image(mask.astype(np.uint8), box, size, nearest=True) > 0
    pts, choose, n_valid = sample_depth_points(ref.K, frame.depth_mm, mask, box, size, n_points, rng)
    kp_cam = geom.keypoints_mm @ ref.R.T + ref.t_mm
    # unlabelled frames (predict-pose) carry a placeholder pose behind the camera: no keypoint targets
    kp2d = project(Kc, kp_cam).astype(np.float32) if np.all(kp_cam[:, 2] > 0) else np.zeros((len(kp_cam), 2), np.float32)
    s = {
        "rgb": np.ascontiguousarray(crop.transpose(2, 0, 1)),     # (3,S,S) uint8
        "mask": mask_c.astype(np.int64),                          # (S,S)
        "K": Kc.astype(np.float32), "K_orig": ref.K.astype(np.float32),
        "box": np.asarray(box, np.float32),                       # (3,) x0, y0, side in original pixels
        "points_mm": pts, "choose": choose, "n_valid_points": np.int64(n_valid),
        "model_points_mm": geom.model_points_mm.astype(np.float32),
        "keypoints_mm": geom.keypoints_mm.astype(np.float32),     # (9,3)
        "kp2d": kp2d,                                             # (9,2) crop pixels
        "R": ref.R.astype(np.float32), "t_mm": ref.t_mm.astype(np.float32),
        "diameter_mm": np.float32(geom.diameter_mm), "symmetric": np.bool_(geom.symmetric),
        "scene_id": np.int64(ref.scene_id), "im_id": np.int64(ref.im_id), "obj_id": np.int64(ref.obj_id),
    }
    if with_vectors:
        s["vectors"] = vector_field(kp2d, size, size)             # (18,S,S) float32
    return s


# ----------------------------------------------------------------------------------------- dataset
@dataclass(frozen=True)
class Augment:
    """Training-time augmentation; the fields after colour_offset are `camera_jitter`'s (0: off)."""
    box_shift: float = 0.1
    box_scale: float = 0.1
    colour_gain: float = 0.2
    colour_offset: float = 20.0
    hue_deg: float = 0.0
    saturation: float = 0.0
    gray_prob: float = 0.0
    blur_prob: float = 0.0
    blur_sigma_px: float = 0.0
    noise_std: float = 0.0


# train-pose --photometric: "basic" is per-channel gain and offset only; "camera" adds camera_jitter's effects
PHOTOMETRIC = {
    "basic": Augment(),
    "camera": Augment(hue_deg=10.0, saturation=0.4, gray_prob=0.05, blur_prob=0.5, blur_sigma_px=1.5, noise_std=6.0),
}


class PoseDataset(Dataset):
    """Samples of `make_sample` for a list of FrameRef; keys are an index or an (epoch, index) pair.

    Decoded frames are kept in a per-process memory cache up to `cache_mb` (each DataLoader worker keeps its own)."""

    def __init__(self, frames: list[FrameRef], geom: ObjectGeometry, size: int = 128, n_points: int = 500,
                 with_vectors: bool = False, augment: Augment | None = None, full_frame_prob: float = 0.0,
                 seed: int = 0, cache_mb: float = 2048.0, diffusion_draws: int = 0, box_scale: float = BOX_SCALE):
        if not frames:
            raise ValueError("PoseDataset: no frames")
        self.frames, self.geom, self.size, self.n_points = list(frames), geom, int(size), int(n_points)
        self.with_vectors, self.augment, self.full_frame_prob, self.seed = with_vectors, augment, full_frame_prob, seed
        self.diffusion_draws, self.box_scale = int(diffusion_draws), float(box_scale)
        self.cache_bytes = int(cache_mb * 2 ** 20)
        self._cache: dict = {}
        self._cached_bytes = 0

    def __len__(self) -> int:
        return len(self.frames)

    def frame(self, i: int) -> Frame:
        if i in self._cache:
            return self._cache[i]
        f = load_frame(self.frames[i])
        if self._cached_bytes + f.nbytes() <= self.cache_bytes:
            self._cache[i] = f
            self._cached_bytes += f.nbytes()
        return f

    def __getitem__(self, key) -> dict:
        epoch, i = key if isinstance(key, tuple) else (0, key)
        ref, fr = self.frames[i], self.frame(i)
        rng = np.random.default_rng([self.seed, epoch, i])
        h, w = fr.rgb.shape[:2]
        if self.full_frame_prob > 0 and rng.random() < self.full_frame_prob:
            box = full_box(w, h)
        else:
            box = box_from_mask(fr.mask, self.box_scale)
        if self.augment is not None:
            box = jitter_box(box, rng, self.augment.box_shift, self.augment.box_scale)
        s = make_sample(ref, fr, box, self.geom, self.size, self.n_points, rng, self.with_vectors)
        if self.augment is not None:  # on the crop only: cheaper than on the frame
            hwc = colour_jitter(s["rgb"].transpose(1, 2, 0), rng, self.augment.colour_gain, self.augment.colour_offset)
            hwc = camera_jitter(hwc, rng, self.augment)
            s["rgb"] = np.ascontiguousarray(hwc.transpose(2, 0, 1))
        if self.diffusion_draws:  # diffusion times (uniform) and noise for the PoseDiffusion loss, from the same stream
            s["diff_u"] = rng.random(self.diffusion_draws).astype(np.float32)
            s["diff_eps"] = rng.standard_normal((self.diffusion_draws, CODE_DIM)).astype(np.float32)
        return s


class EpochSampler(Sampler):
    """Yields (epoch, index) keys in a permutation seeded by (seed, epoch); `set_epoch` before each epoch."""

    def __init__(self, n: int, seed: int, shuffle: bool = True):
        self.n, self.seed, self.shuffle, self.epoch = n, seed, shuffle, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        if self.shuffle:
            g = torch.Generator().manual_seed(int(self.seed) * 1_000_003 + self.epoch)
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = range(self.n)
        return iter([(self.epoch, int(i)) for i in order])
