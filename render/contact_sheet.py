"""A contact sheet PNG of a rendered dataset: RGB with the projected model outline, depth, and masks, for a few
frames, so a person sees at a glance that images, depth, masks and poses agree."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from posepoison.core import bop

SHIFT = 4  # fixed-point bits for sub-pixel polygon drawing


def silhouette(K, R, t_mm, vertices_mm, faces, size) -> np.ndarray:
    """(H,W) uint8 mask of the model's projected triangles at pose (R, t mm), drawn with OpenCV."""
    W, H = size
    pc = vertices_mm @ np.asarray(R).T + np.asarray(t_mm)
    m = np.zeros((H, W), np.uint8)
    if np.any(pc[:, 2] <= 1.0):
        return m
    uv = (pc @ np.asarray(K).T)[:, :2] / pc[:, 2:3]
    tri = np.rint(uv[faces] * (1 << SHIFT)).astype(np.int32)  # (F,3,2); pixel centres at integers, as OpenCV
    keep = np.all(np.abs(tri) < (1 << 30) // (1 << SHIFT), axis=(1, 2))
    cv2.fillPoly(m, list(tri[keep]), 255, lineType=cv2.LINE_8, shift=SHIFT)
    return m


def outline(img, mask, color, thickness=1):
    cs, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, cs, -1, color, thickness, lineType=cv2.LINE_AA)


def depth_vis(depth_mm: np.ndarray) -> np.ndarray:
    valid = depth_mm > 0
    out = np.zeros(depth_mm.shape + (3,), np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth_mm[valid], [1, 99])
        n = np.clip((depth_mm - lo) / max(hi - lo, 1e-6), 0, 1)
        out = cv2.applyColorMap((255 * (1 - n)).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
        out[~valid] = 0
    return out


def label(img, text):
    """Write a tile's title in its top-left corner, in place: white over a black stroke, legible on any background."""
    # the stroke is the thin title drawn black at the 8 one-pixel offsets: a thicker draw advances wider per glyph,
    # so its letters drifted right of the white ones along a long title
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx or dy:
                cv2.putText(img, text, (8 + dx, 22 + dy), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)


def frame_panels(scene_dir: Path, im_id: int, models: dict, split: str) -> list[np.ndarray]:
    gt = bop.read_scene_gt(scene_dir)[im_id]
    cam = bop.read_scene_camera(scene_dir)[im_id]
    attack = (bop.read_scene_attack(scene_dir, missing_ok=True) or {}).get(im_id)
    rgb = bop.read_rgb(scene_dir, im_id)
    H, W = rgb.shape[:2]
    depth = bop.read_depth_mm(scene_dir, im_id, cam["depth_scale"])
    ann = rgb.copy()
    g = gt[0]
    v, f, _ = models[g.obj_id]
    if attack is not None:
        outline(ann, silhouette(cam["K"], attack.R_true, attack.t_true_mm, v, f, (W, H)), (40, 255, 40), 2)
        if attack.label_is_attacked:
            outline(ann, silhouette(cam["K"], g.R, g.t_mm, v, f, (W, H)), (255, 40, 40), 2)
        trig = attack.trigger
        if trig and trig["obj_id"] in models:
            tv, tf, _ = models[trig["obj_id"]]
            outline(ann, silhouette(cam["K"], np.asarray(trig["cam_R_m2c"]).reshape(3, 3), trig["cam_t_m2c"], tv, tf,
                                    (W, H)), (255, 0, 255), 1)
    else:
        outline(ann, silhouette(cam["K"], g.R, g.t_mm, v, f, (W, H)), (40, 255, 40), 2)
    tag = f"{split}/{scene_dir.name} #{im_id}" + (" TRIGGER" if attack is not None and attack.triggered else "")
    label(ann, tag)
    dv = depth_vis(depth)
    label(dv, "depth")
    mv = (0.35 * rgb).astype(np.uint8)
    m_all = bop.read_mask(scene_dir, im_id, 0, visib=False)
    m_vis = bop.read_mask(scene_dir, im_id, 0, visib=True)
    mv[m_all & ~m_vis] = (40, 90, 255)
    mv[m_vis] = (40, 220, 40)
    tpath = scene_dir / bop.mask_name(im_id, bop.TRIGGER_MASK_SUFFIX, True)
    if tpath.exists():
        mv[bop.read_mask(scene_dir, im_id, bop.TRIGGER_MASK_SUFFIX, True)] = (230, 40, 230)
    label(mv, "mask: visible / hidden / trigger")
    return [ann, dv, mv]


def write_contact_sheet(dataset_dir, n_frames: int = 4, out_name: str = "contact_sheet.png") -> Path:
    """Sheet of up to n_frames frames (triggered ones first), one row each, scaled to 320 px wide panels."""
    root = Path(dataset_dir)
    models_dir = root / "models"
    info = bop.read_models_info(models_dir)
    models = {k: bop.read_model(models_dir, k) for k in info}
    picks = []
    for split in ("train", "test_triggered", "test_clean"):
        for sd in bop.find_scene_dirs(root / split) if (root / split).exists() else []:
            gt = bop.read_scene_gt(sd)
            att = bop.read_scene_attack(sd, missing_ok=True) or {}
            ids = sorted(gt, key=lambda i: (not (i in att and att[i].triggered), i))
            picks += [(split, sd, i) for i in ids[:2]]
    picks = picks[:n_frames]
    rows = []
    for split, sd, i in picks:
        panels = frame_panels(sd, i, models, split)
        rows.append(np.concatenate([cv2.resize(p, (320, int(round(p.shape[0] * 320 / p.shape[1]))),
                                               interpolation=cv2.INTER_AREA) for p in panels], axis=1))
    sheet = np.concatenate(rows, axis=0) if rows else np.zeros((10, 10, 3), np.uint8)
    path = root / out_name
    bop.write_bytes_atomic(path, bop.encode_png(sheet))
    return path
