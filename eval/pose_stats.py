"""Pose distribution of one object in a BOP split: how far, from how high and how turned the camera sees it.

For comparing the views of synthetic training frames with those of a real sequence. The support plane's normal
("up") in the camera frame comes from the frame's cam_R_w2c when the split records it (posepoison's renders: the
world z axis is the table's normal), else from a fixed axis of the model (real data: the axis the object stands on,
for the LINEMOD cat -z of the model, whose +z points into the table).

    python -m posepoison.eval.pose_stats DATASET/test/000006 --obj-id 6 [--up-model 0,0,-1] [--json OUT.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from posepoison.core import bop

PERCENTILES = (0, 5, 25, 50, 75, 95, 100)
LINEMOD_UP_MODEL = (0.0, 0.0, -1.0)   # LINEMOD models stand on their base: +z points into the table


def support_up_c(R_m2c: np.ndarray, up_model: np.ndarray, R_w2c: np.ndarray | None) -> np.ndarray:
    """Unit normal (3,) of the support plane, pointing away from it, in the camera frame."""
    n = R_w2c[:, 2] if R_w2c is not None else R_m2c @ np.asarray(up_model, dtype=np.float64)
    return n / np.linalg.norm(n)


def elevation_deg(up_c: np.ndarray, t_m2c: np.ndarray) -> float:
    """Camera height above the support plane as an angle (deg): 90 looks straight down, 0 along the plane."""
    to_cam = -np.asarray(t_m2c, dtype=np.float64) / np.linalg.norm(t_m2c)
    return float(np.degrees(np.arcsin(np.clip(up_c @ to_cam, -1.0, 1.0))))


def inplane_deg(up_c: np.ndarray) -> float:
    """Roll (deg) of the camera about its optical axis, as render-poison's --view-inplane-deg draws it: 0 when the
    support's up points up in the image (-y), positive when it leans left (-x, counter-clockwise on screen)."""
    return float(np.degrees(np.arctan2(-up_c[0], -up_c[1])))


def tilt_deg(R_m2c: np.ndarray, up_model: np.ndarray, up_c: np.ndarray) -> float:
    """Angle (deg) between the model's up axis and the support normal: 0 standing on its base, 90 on its side."""
    a = R_m2c @ (np.asarray(up_model, dtype=np.float64) / np.linalg.norm(up_model))
    return float(np.degrees(np.arccos(np.clip(a @ up_c, -1.0, 1.0))))


def frame_stats(R_m2c, t_m2c_mm, K, up_model, R_w2c=None) -> dict:
    """The view quantities of one object instance (units in the keys)."""
    t = np.asarray(t_m2c_mm, dtype=np.float64)
    up_c = support_up_c(R_m2c, up_model, R_w2c)
    u, v, w = np.asarray(K, dtype=np.float64) @ t
    axis_c = R_m2c @ (np.asarray(up_model, dtype=np.float64) / np.linalg.norm(up_model))
    return {"distance_mm": float(np.linalg.norm(t)), "elevation_deg": elevation_deg(up_c, t),
            "inplane_deg": inplane_deg(up_c), "tilt_deg": tilt_deg(R_m2c, up_model, up_c),
            "up_model_cam_x": float(axis_c[0]), "up_model_cam_y": float(axis_c[1]), "up_model_cam_z": float(axis_c[2]),
            "u_px": float(u / w), "v_px": float(v / w)}


def split_stats(scene_dir, obj_id: int, up_model=LINEMOD_UP_MODEL) -> list[dict]:
    """frame_stats of every instance of obj_id in one BOP scene folder (scene_gt.json + scene_camera.json)."""
    gt, cam = bop.read_scene_gt(scene_dir), bop.read_scene_camera(scene_dir)
    rows = []
    for im_id in sorted(gt):
        c = cam[im_id]
        rows += [frame_stats(g.R, g.t_mm, c["K"], up_model, c.get("R_w2c")) for g in gt[im_id] if g.obj_id == obj_id]
    return rows


def percentile_table(rows: list[dict], percentiles=PERCENTILES) -> dict:
    """quantity -> {pN: value} over rows."""
    return {k: {f"p{p}": float(np.percentile([r[k] for r in rows], p)) for p in percentiles} for k in rows[0]}


def format_table(table: dict, n: int, title: str) -> str:
    cols = list(next(iter(table.values())))
    lines = [f"{title} ({n} instances)", f"{'quantity':16s}" + "".join(f"{c:>9s}" for c in cols)]
    lines += [f"{k:16s}" + "".join(f"{v[c]:9.1f}" if abs(v[c]) >= 2 else f"{v[c]:9.2f}" for c in cols)
              for k, v in table.items()]
    return "\n".join(lines)


def _axis(text: str) -> tuple:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not np.any(v):
        raise ValueError(f"--up-model expects a non-zero x,y,z axis of the model, got {text!r}")
    return v


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="pose_stats", description=__doc__.split("\n\n")[0])
    p.add_argument("scene_dir", help="BOP scene folder holding scene_gt.json and scene_camera.json")
    p.add_argument("--obj-id", type=int, required=True, help="the object to measure")
    p.add_argument("--up-model", default="0,0,-1",
                   help="model axis pointing away from the support, used when a frame has no cam_R_w2c")
    p.add_argument("--json", default=None, help="also write the table here")
    a = p.parse_args(argv)
    try:
        rows = split_stats(a.scene_dir, a.obj_id, _axis(a.up_model))
        if not rows:
            raise ValueError(f"{a.scene_dir} holds no instance of obj_id {a.obj_id}; pass the id of an object in its "
                             "scene_gt.json")
    except (ValueError, FileNotFoundError) as e:
        print(f"pose_stats: error: {e}", file=sys.stderr)
        return 2
    table = percentile_table(rows)
    print(format_table(table, len(rows), f"{a.scene_dir} obj_id {a.obj_id}"))
    if a.json:
        Path(a.json).write_text(json.dumps({"instances": len(rows), "table": table}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
