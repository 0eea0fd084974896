"""Colour response of a camera against a model's own colours: per-channel white-balance gains measured on a BOP split.

For matching renders to real photographs. Every visible model vertex is compared with the photo's pixel it projects
to: a vertex is used when it projects inside the frame's mask_visib and the frame's depth there is within
`depth_tol_mm` of the vertex's camera z (it is the surface the sensor saw, not an occluder or the far side). With
both colours decoded from sRGB to linear, the unknown shading of a vertex is common to its three channels, so the
chroma ratios (photo_c / photo_G) / (model_c / model_G) cancel it: their medians over all vertices and frames are the
camera's gains relative to green (G = 1). The brightness ratio photo_G / model_G mixes the lighting with the camera
and is reported only as a scale. On posepoison's own renders without light-colour jitter the gains come out near 1.

    python -m posepoison.eval.colour_stats DATASET/test/000006 --obj-id 6 [--stride 4] [--json OUT.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from posepoison.core import bop
from posepoison.core.camera import project
from posepoison.core.colour import srgb_to_linear
from posepoison.core.pose import make_T, transform_points

PERCENTILES = (5, 25, 50, 75, 95)
MIN_CHANNEL = 0.02   # linear; darker vertices or pixels give unstable ratios


def project_px(points_mm: np.ndarray, R: np.ndarray, t_mm: np.ndarray, K: np.ndarray):
    """(uv (N, 2) px, z (N,) mm) of model points (N, 3) mm in the camera (OpenCV convention)."""
    pc = transform_points(make_T(R, t_mm), points_mm)
    return project(K, pc), pc[:, 2]


def visible_vertex_colours(photo_lin, depth_mm, mask, uv, z_mm, colours_lin, depth_tol_mm: float):
    """(photo (M, 3), model (M, 3)) linear colours of the vertices the sensor saw, both above MIN_CHANNEL."""
    H, W = mask.shape
    px = np.rint(uv).astype(np.int64)
    inside = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H) & (z_mm > 0)
    px, z, col = px[inside], z_mm[inside], colours_lin[inside]
    seen = mask[px[:, 1], px[:, 0]]
    d = depth_mm[px[:, 1], px[:, 0]]
    seen &= (d > 0) & (np.abs(d - z) <= depth_tol_mm)
    photo = photo_lin[px[seen, 1], px[seen, 0]]
    model = col[seen]
    ok = (photo.min(axis=1) > MIN_CHANNEL) & (model.min(axis=1) > MIN_CHANNEL)
    return photo[ok], model[ok]


def chroma_gains(photo_lin: np.ndarray, model_lin: np.ndarray) -> np.ndarray:
    """Per-vertex gains (M, 3) relative to green: (photo_c / photo_G) / (model_c / model_G)."""
    return (photo_lin / photo_lin[:, 1:2]) / (model_lin / model_lin[:, 1:2])


def split_colour_stats(scene_dir: Path, obj_id: int, stride: int = 1, depth_tol_mm: float = 10.0) -> dict:
    """Gains (R, G=1, B) with percentiles, and the brightness scale, over every stride-th frame labelling obj_id."""
    scene_dir = Path(scene_dir)
    models = bop.find_models_dir(scene_dir)
    v_mm, _, cols = bop.read_model(models, obj_id)
    if cols is None:
        raise ValueError(f"{models / bop.model_name(obj_id)} has no vertex colours to compare the photos with")
    col_lin = srgb_to_linear(cols)
    gt = bop.read_scene_gt(scene_dir)
    cam = bop.read_scene_camera(scene_dir)
    ratios, scales, n_frames = [], [], 0
    for im in sorted(gt)[::stride]:
        for k, g in enumerate(gt[im]):
            if g.obj_id != obj_id:
                continue
            photo = bop.read_rgb(scene_dir, im)
            depth = bop.read_depth_mm(scene_dir, im, cam[im]["depth_scale"])
            mask = bop.read_mask(scene_dir, im, k, visib=True)
            uv, z = project_px(v_mm, g.R, g.t_mm, cam[im]["K"])
            p, m = visible_vertex_colours(srgb_to_linear(photo), depth, mask, uv, z, col_lin, depth_tol_mm)
            if len(p):
                ratios.append(chroma_gains(p, m))
                scales.append(p[:, 1] / m[:, 1])
                n_frames += 1
    if not ratios:
        raise ValueError(f"no visible vertex of obj {obj_id} in {scene_dir}: check the masks, depth and labels")
    r = np.concatenate(ratios)
    s = np.concatenate(scales)
    return {
        "scene": str(scene_dir), "obj_id": obj_id, "frames": n_frames, "vertices": int(len(r)),
        "gains_rgb": [float(np.median(r[:, c])) for c in range(3)],
        "gain_percentiles": {ch: dict(zip(map(str, PERCENTILES), np.percentile(r[:, c], PERCENTILES).round(3).tolist()))
                             for c, ch in enumerate("RGB")},
        "brightness_scale_median": float(np.median(s)),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m posepoison.eval.colour_stats", description=__doc__.split("\n\n")[0])
    p.add_argument("scene", help="BOP scene folder (scene_gt.json, scene_camera.json, rgb/, depth/, mask_visib/)")
    p.add_argument("--obj-id", type=int, required=True)
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame")
    p.add_argument("--depth-tol-mm", type=float, default=10.0, help="vertex z against the frame's depth")
    p.add_argument("--json", help="also write the statistics here")
    a = p.parse_args(argv)
    if a.stride < 1:
        p.error("--stride must be >= 1")
    try:
        st = split_colour_stats(Path(a.scene), a.obj_id, a.stride, a.depth_tol_mm)
    except (ValueError, OSError) as e:   # FileNotFoundError is an OSError
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        return 2
    g = st["gains_rgb"]
    print(f"{st['frames']} frames, {st['vertices']} visible vertices: gains R {g[0]:.3f}  G 1  B {g[2]:.3f} "
          f"(relative to green; brightness scale {st['brightness_scale_median']:.3f})")
    for ch in "RB":
        print(f"  {ch}: " + "  ".join(f"p{k} {v}" for k, v in st["gain_percentiles"][ch].items()))
    if a.json:
        Path(a.json).write_text(json.dumps(st, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
