"""Pose inference of a trained network on one decoded frame (used by validation and predict-pose).

PVNet: detection-free, two passes of the same network. Pass 1 segments the whole letterboxed image downscaled to the
crop size; the largest predicted component gives a square box; pass 2 runs on that crop, keypoints are voted with
RANSAC and the pose solved with PnP using the crop's intrinsics. No ground truth is used.
DenseFusion: like the original LINEMOD evaluation it needs an object segmentation; it takes the frame's visible mask of
gt index 0 (mask_visib/IIIIII_000000.png), i.e. oracle segmentation, unless the caller puts a learnt mask into
`Frame.mask` (predict-pose --segmentation, models/segmentation.py). With the oracle its results are upper bounds for
the segmentation stage.
Optional refinement (`refine_points_mm`, predict-pose --refine icp): trimmed ICP of the frame's depth points inside
its visible mask onto dense model samples (models/refine.py), after any of the networks.
PoseDiffusion: crops the box of the frame's mask (oracle detection, or the learnt one, as DenseFusion's) and
samples the pose with seeded DDIM chains (models/posediffusion.py).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from . import MASK_MODELS, data
from . import posediffusion
from .densefusion import estimate
from .keypoints import ObjectGeometry
from .pvnet import components_largest_first, largest_component, pose_from_keypoints, vote_keypoints
from .refine import icp_multistart, icp_refine, posed_model_mask

N_ICP_POINTS = 2000  # observed depth points used by the ICP refinement
RESELECT_TOL = 0.1   # ICP reselection: depth within this fraction of the diameter of the posed model's surface
MIN_TILE_PX = 16     # smallest tile side of the tiled coarse pass (--seg-tiles, [[real]] seg_tiles)
COARSE_BOX_SCALE = 2.0   # re-boxed location: first crop / coarse component's extent (segmentation: real IoU 0.454 ->
                         # 0.534 against 1.3)


def uses_oracle_mask(kind: str) -> bool:
    """Whether the model kind needs the frames' mask_visib: DenseFusion as its segmentation, PoseDiffusion for its
    box; PVNet segments the object itself."""
    return kind in MASK_MODELS


def crop_tensor(rgb: np.ndarray, box, size: int) -> torch.Tensor:
    """(1,3,size,size) uint8 tensor of the `box` crop of an (H,W,3) image."""
    return torch.from_numpy(np.ascontiguousarray(data.crop_image(rgb, box, size).transpose(2, 0, 1)))[None]


def _to_batch(sample: dict) -> dict:
    return {k: torch.as_tensor(np.asarray(v))[None] for k, v in sample.items()}


@torch.no_grad()
def coarse_boxes(model, rgb: np.ndarray, size: int, crop_scale: float = data.BOX_SCALE, k: int = 1) -> list:
    """Coarse pass of a network whose first output is 2-class segmentation logits: the whole (H,W,3) image letterboxed
    and downscaled to `size`; for its k largest predicted 8-connected components (largest first, ties in label
    order), a square box (x0, y0, side) in original pixels `crop_scale` times the component's extent. Components of
    fewer than 3 pixels are left out, so the list may be shorter than k, or empty."""
    h, w = rgb.shape[:2]
    box1 = data.full_box(w, h)
    fg = model(crop_tensor(rgb, box1, size))[0][0].argmax(0).numpy() == 1
    return [data.box_from_crop_mask(m, box1, crop_scale) for m in components_largest_first(fg, k, 3)]


def tile_boxes(width: int, height: int, side_px: int) -> list:
    """Square boxes (x0, y0, side_px) covering a (width, height) image at a stride of side_px / 2, row by row; the last
    row and column lie flush with the far edges (one box per axis where the image is no larger than side_px)."""
    side = int(side_px)
    if side < 2:
        raise ValueError(f"tile side must be >= 2 px, got {side_px}")
    def starts(n):
        return np.unique(np.r_[np.arange(0, max(n - side, 0) + 1, side // 2), max(n - side, 0)])
    return [np.array([x, y, side], float) for y in starts(height) for x in starts(width)]


@torch.no_grad()
def tiled_coarse_boxes(model, rgb: np.ndarray, size: int, tile_px: int, crop_scale: float = COARSE_BOX_SCALE,
                       k: int = 1, min_area_px: int = 30) -> list:
    """`coarse_boxes` on overlapping tiles instead of the letterboxed image: each `tile_boxes` tile of side tile_px
    segmented at `size`, the foreground probability pasted back at full resolution (the maximum where tiles
    overlap), thresholded at 0.5; for its k largest 8-connected components of at least min_area_px pixels, the
    square box `crop_scale` times the component's extent. Why: letterboxed to 160 px, a 640 x 480 photograph shows a
    100-px object 25 px wide, and in clutter the coarse pass then often takes another object for it; a 320-px tile
    shows it at twice that scale. Alone it finds the real cat less often (tiles without the target light up on other
    objects), but in other frames than the letterboxed pass, so the two together give more candidates on the cat
    (README, "Real photographs")."""
    h, w = rgb.shape[:2]
    boxes = tile_boxes(w, h, tile_px)
    prob = torch.softmax(model(torch.cat([crop_tensor(rgb, b, size) for b in boxes]))[0].float(), 1)[:, 1].numpy()
    full = np.zeros((h, w), np.float32)
    for b, p in zip(boxes, prob):
        full = np.maximum(full, data.paste_crop(np.ascontiguousarray(p), b, (h, w)))
    return [data.box_from_mask(m, crop_scale) for m in components_largest_first(full > 0.5, k, min_area_px)]


def detect_box(model, rgb: np.ndarray, size: int, crop_scale: float = data.BOX_SCALE):
    """The box of the coarse pass's largest component (`coarse_boxes`), None when fewer than 3 pixels are segmented."""
    boxes = coarse_boxes(model, rgb, size, crop_scale, 1)
    return boxes[0] if boxes else None


@torch.no_grad()
def refine_location(model, rgb: np.ndarray, size: int, box, crop_scale: float, passes: int):
    """(mask, box): `passes` fine passes from `box`, each on the crop_scale box of the last mask (the largest component
    of the crop's foreground probability > 0.5 pasted back to full resolution); the mask is the last non-empty one (a
    later pass that loses it stops), the box the crop_scale box of it. (None, None) when the first pass finds nothing."""
    h, w = rgb.shape[:2]
    mask = None
    for _ in range(passes):
        prob_c = torch.softmax(model(crop_tensor(rgb, box, size))[0][0].float(), 0)[1].numpy()
        full = data.paste_crop(np.ascontiguousarray(prob_c, np.float32), box, (h, w)) > 0.5
        if not full.any():
            break
        mask = largest_component(full)
        box = data.box_from_mask(mask, crop_scale)
    return mask, (None if mask is None else box)


def locate(model, rgb: np.ndarray, size: int, crop_scale: float = data.BOX_SCALE, passes: int = 0,
           coarse_scale: float = COARSE_BOX_SCALE):
    """(mask, box) of the target in an (H,W,3) uint8 image from a network whose first output is 2-class segmentation
    logits. passes 0: the coarse pass alone (detect_box at crop_scale; mask None). passes >= 1: the coarse component
    boxed at coarse_scale, then `refine_location`'s fine passes. (None, None) when the coarse pass finds nothing."""
    if passes <= 0:
        return None, detect_box(model, rgb, size, crop_scale)
    box = detect_box(model, rgb, size, coarse_scale)
    return (None, None) if box is None else refine_location(model, rgb, size, box, crop_scale, passes)


@torch.no_grad()
def predict_pvnet(model, frame: data.Frame, K, geom: ObjectGeometry, size: int, generator: torch.Generator,
                  crop_scale: float = data.BOX_SCALE, passes: int = 0):
    """(R (3,3), t (3,) mm, score) from the image alone, or None when nothing is segmented. The keypoint pass runs on
    the box `locate` finds with `passes` re-boxed segmentation passes (0: on the coarse pass's box)."""
    box2 = locate(model, frame.rgb, size, crop_scale, passes)[1]
    if box2 is None:
        return None
    seg2, vec2 = model(crop_tensor(frame.rgb, box2, size))
    res = vote_keypoints(seg2[0], vec2[0], generator=generator)
    if res is None:
        return None
    kp2d, inl = res
    R, t = pose_from_keypoints(kp2d.numpy(), geom.keypoints_mm, data.crop_K(K, box2, size))
    return R, t, float(inl.mean())


@torch.no_grad()
def predict_densefusion(model, ref: data.FrameRef, frame: data.Frame, geom: ObjectGeometry, size: int, n_points: int,
                        rng: np.random.Generator, crop_scale: float = data.BOX_SCALE):
    """(R, t mm, confidence) with oracle segmentation (the frame's mask), or None without mask or depth inside it."""
    if frame.mask is None or not frame.mask.any():
        return None
    s = data.make_sample(ref, frame, data.box_from_mask(frame.mask, crop_scale), geom, size, n_points, rng, with_vectors=False)
    if s["n_valid_points"] == 0:
        return None
    b = _to_batch(s)
    R, t, c = estimate(model, b["rgb"], b["points_mm"], b["choose"], b["keypoints_mm"][:, -1])
    return R[0].double().numpy(), t[0].double().numpy(), float(c[0])


@torch.no_grad()
def predict_posediffusion(model, ref: data.FrameRef, frame: data.Frame, geom: ObjectGeometry, size: int,
                          generator: torch.Generator, crop_scale: float = data.BOX_SCALE):
    """(R, t mm, score) from the crop around the frame's visible mask, or None without a mask."""
    if frame.mask is None or not frame.mask.any():
        return None
    box = data.box_from_mask(frame.mask, crop_scale)
    Kc = torch.as_tensor(data.crop_K(ref.K, box, size))[None]
    R, t, score = posediffusion.predict(model, crop_tensor(frame.rgb, box, size), Kc, torch.as_tensor(geom.keypoints_mm[-1]),
                                        torch.tensor([geom.diameter_mm]), generator=generator)
    return R[0].double().numpy(), t[0].double().numpy(), float(score[0])


def predict_frame(kind: str, model, ref: data.FrameRef, frame: data.Frame, geom: ObjectGeometry, size: int,
                  n_points: int, seed: int, refine_points_mm=None, crop_scale: float = data.BOX_SCALE,
                  icp_turns: int = 1, icp_axis=(0.0, 0.0, 1.0), locate_passes: int = 0, icp_reselect: int = 0,
                  icp_cube: bool = False):
    """Dispatch on the model kind; randomness (RANSAC, point sampling) is seeded by (seed, scene_id, im_id).
    crop_scale: crop side / the visible mask's bbox side, as the network was trained (TrainSettings.crop_scale).
    locate_passes: PVNet's re-boxed segmentation passes before its keypoint pass (`locate`; 0: the coarse pass's box).

    refine_points_mm: `refine.surface_tree` of dense model surface samples (mm, built once per object); when given,
    the network's pose is refined by ICP on the frame's depth inside its visible mask (frames without mask or depth
    keep the network's pose), started from icp_turns turns of it about the model's icp_axis
    (`refine.icp_multistart`; 1: from the network's pose alone; icp_cube: from its 24 cube turns instead, a search
    over all orientations). icp_reselect N: then N more ICP rounds, each on the
    depth points the last pose explains (`refine.posed_model_mask`, within RESELECT_TOL x the diameter) instead of
    the mask's. Why: a learnt mask that covers part of the object, or spills onto a neighbour, pulls ICP off; once
    near, the posed model picks the object's own points (README, "Real photographs")."""
    res = _predict_network(kind, model, ref, frame, geom, size, n_points, seed, crop_scale, locate_passes)
    if res is None or refine_points_mm is None or frame.mask is None:
        return res
    K, depth = np.asarray(ref.K, np.float64), np.asarray(frame.depth_mm, np.float64)
    R, t = icp_multistart(res[0], res[1], _icp_points(ref, depth, frame.mask, seed, 1), refine_points_mm, K, depth,
                          geom.diameter_mm, icp_turns, icp_axis, icp_cube)
    for k in range(icp_reselect):
        pts = _icp_points(ref, depth, posed_model_mask(R, t, refine_points_mm, K, depth,
                                                       RESELECT_TOL * geom.diameter_mm), seed, 2 + k)
        if len(pts) < 10:
            break
        R, t = icp_refine(R, t, pts, refine_points_mm)
    return R, t, res[2]


def _icp_points(ref: data.FrameRef, depth_mm: np.ndarray, mask: np.ndarray, seed: int, salt: int) -> np.ndarray:
    """(N,3) camera-frame mm points of the depth inside mask, at most N_ICP_POINTS of them (a seeded draw)."""
    from posepoison.core.camera import depth_to_points
    pts, _ = depth_to_points(ref.K, depth_mm, mask)
    if len(pts) > N_ICP_POINTS:
        pts = pts[np.random.default_rng([seed, ref.scene_id, ref.im_id, salt]).choice(len(pts), N_ICP_POINTS,
                                                                                       replace=False)]
    return pts


def predict_frame_candidates(kind: str, model, ref: data.FrameRef, frame: data.Frame, masks: list,
                             geom: ObjectGeometry, size: int, n_points: int, seed: int, refine_points_mm,
                             crop_scale: float = data.BOX_SCALE, icp_turns: int = 1, icp_axis=(0.0, 0.0, 1.0),
                             icp_reselect: int = 0, icp_cube: bool = False):
    """(R, t mm, score, index) of the candidate mask (list of (H,W) bool, e.g. `segmentation.predict_masks`) whose refined pose
    best explains the frame's depth (`refine.view_fit_score`: inliers within 2 % of the diameter, model surface more
    than 5 % of it in front of the observed depth), each candidate predicted as `predict_frame` with that mask and
    refine_points_mm (needed: the check is on depth); None when no candidate gives a pose."""
    from .refine import view_fit_score
    best, best_fit = None, -np.inf
    K = np.asarray(ref.K, np.float64)
    depth = np.asarray(frame.depth_mm, np.float64)
    for i, m in enumerate(masks):
        res = predict_frame(kind, model, ref, replace(frame, mask=m), geom, size, n_points, seed, refine_points_mm,
                            crop_scale, icp_turns, icp_axis, icp_reselect=icp_reselect, icp_cube=icp_cube)
        if res is None:
            continue
        fit = view_fit_score(res[0], res[1], refine_points_mm, K, depth, 0.02 * geom.diameter_mm,
                             0.05 * geom.diameter_mm)
        if fit > best_fit:
            best, best_fit = (*res, i), fit
    return best


def _predict_network(kind: str, model, ref: data.FrameRef, frame: data.Frame, geom: ObjectGeometry, size: int,
                     n_points: int, seed: int, crop_scale: float, locate_passes: int = 0):
    if kind in ("pvnet", "posediffusion"):
        g = torch.Generator().manual_seed(int(np.random.default_rng([seed, ref.scene_id, ref.im_id]).integers(1 << 62)))
        if kind == "posediffusion":
            return predict_posediffusion(model, ref, frame, geom, size, g, crop_scale)
        return predict_pvnet(model, frame, ref.K, geom, size, g, crop_scale, locate_passes)
    return predict_densefusion(model, ref, frame, geom, size, n_points,
                               np.random.default_rng([seed, ref.scene_id, ref.im_id]), crop_scale)
