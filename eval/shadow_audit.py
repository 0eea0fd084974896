"""audit-shadows: flag frames in which an object stands on the table without the shading a real contact gives it, an
image-statistics detector for pasted triggers (beyond the paper; issue 15's paste-against-physical comparison).

An object resting on a surface darkens the surface right around its footprint: its shadow from every light above
and the ambient light it blocks (contact shadow, ambient occlusion). A trigger pasted over the frame the way the
paper's reference code inserts it (`render-poison --trigger-composite paste`) is lit by its own lights and leaves the
table around it as bright as elsewhere. The detector is blind: it reads a frame's RGB, depth and cam_K only, no
labels, masks or attack metadata, so a defender can run it on a dataset it was handed.

Per frame (lengths in mm, camera frame OpenCV):
1. the dominant plane of the depth points (attack/support_plane.py's RANSAC): the support;
2. objects: connected groups of pixels more than `OBJECT_MM` above it (at least `MIN_OBJECT_PX` pixels);
3. per object, with z its median depth, the support's pixels (within the plane's inlier distance) in a near band
   `NEAR_MM` around the object's silhouette and a far band `FAR_MM` around it (widths converted to pixels at z), and
   the median linear luminance L of each;
4. the object's ratio L_near / L_far (below 1: the surface is darker next to it) and the frame's score, the largest
   ratio of its objects: the least shadowed object in view.

A frame is flagged when its score exceeds a threshold: given (`--threshold`), or the `--fpr` quantile of the scores
of a split trusted to be clean (`--calibrate`), so that about that share of clean frames is flagged.

Where it cannot work: objects that do not rest on the dominant plane (on another object, hanging, cut by the image
border), a support with strong texture in the bands, frames lit so flatly that real objects cast no visible shadow,
and an attacker who renders the trigger physically (posepoison's default), which is what it is meant to show.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from posepoison.attack.support_plane import NoSupportPlane, fit_plane, ring_mask
from posepoison.core import bop
from posepoison.core.camera import depth_to_points
from posepoison.core.colour import srgb_to_linear
from posepoison.eval.audit import detection_counts, roc_auc
from posepoison.eval.report import InputError, locate_split, run_and_report

OBJECT_MM = 8.0            # higher above the support than this: an object (the support's own noise stays below)
EDGE_MM = 15.0             # a depth step larger than this between neighbouring pixels separates two objects
MIN_OBJECT_PX = 60         # smaller groups are noise or specks
NEAR_MM = (3.0, 12.0)      # the band next to the silhouette (its first pixels mix object and support: skipped)
FAR_MM = (30.0, 60.0)      # the band the near one is compared with: the same support, out of the contact shadow
MIN_BAND_PX = 20           # fewer support pixels in a band: the object is not scored
PLANE_STRIDE = 3           # every 3rd pixel's depth point feeds the plane fit
FPR = 0.05                 # --calibrate: flag this share of the clean frames
LUMA = np.array([0.2126, 0.7152, 0.0722])   # linear sRGB / Rec. 709 luminance


def luminance(rgb_u8: np.ndarray) -> np.ndarray:
    """(H,W) linear luminance of an (H,W,3) sRGB image (RGB order)."""
    return srgb_to_linear(rgb_u8) @ LUMA


def height_map_mm(K: np.ndarray, depth_mm: np.ndarray, rng: np.random.Generator):
    """(plane, (H,W) height above it in mm, NaN where there is no depth); NoSupportPlane when none fits."""
    K = np.asarray(K, np.float64).reshape(3, 3)
    sub = np.zeros(depth_mm.shape, bool)
    sub[::PLANE_STRIDE, ::PLANE_STRIDE] = True
    pts, _ = depth_to_points(K, depth_mm, sub)
    plane = fit_plane(pts, rng)
    all_pts, uv = depth_to_points(K, depth_mm)
    h = np.full(depth_mm.shape, np.nan)
    h[uv[:, 1], uv[:, 0]] = plane.height_mm(all_pts)
    return plane, h


def depth_edges(depth_mm: np.ndarray, step_mm: float) -> np.ndarray:
    """(H,W) bool: pixels with a 4-neighbour more than step_mm nearer or farther (occlusion boundaries), so that
    an object in front of another is a group of its own."""
    d = np.asarray(depth_mm, np.float64)
    e = np.zeros(d.shape, bool)
    dx = np.abs(np.diff(d, axis=1)) > step_mm
    dy = np.abs(np.diff(d, axis=0)) > step_mm
    e[:, :-1] |= dx
    e[:, 1:] |= dx
    e[:-1, :] |= dy
    e[1:, :] |= dy
    return e


def object_ratios(lum: np.ndarray, depth_mm: np.ndarray, height_mm: np.ndarray, fx: float,
                  support_tol_mm: float, bands: bool = False) -> list[dict]:
    """Per object on the support: {'px', 'z_mm', 'near_px', 'far_px', 'ratio'} (ratio L_near / L_far; objects
    with too few support pixels in a band are left out); with `bands`, also its (H,W) bool 'near' and 'far'."""
    import cv2
    obj = (np.nan_to_num(height_mm, nan=-np.inf) > OBJECT_MM) & ~depth_edges(depth_mm, EDGE_MM)
    support = np.abs(np.nan_to_num(height_mm, nan=np.inf)) < support_tol_mm
    n, labels, stats, _ = cv2.connectedComponentsWithStats(obj.astype(np.uint8), connectivity=8)
    H, W = obj.shape
    out = []
    for k in range(1, n):
        px = int(stats[k, cv2.CC_STAT_AREA])
        if px < MIN_OBJECT_PX:
            continue
        x, y, w, h = (int(stats[k, c]) for c in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                  cv2.CC_STAT_HEIGHT))
        m_full = labels[y:y + h, x:x + w] == k
        z = float(np.median(depth_mm[y:y + h, x:x + w][m_full]))
        # the bands lie within the far band's width of the object's box: work on that window only
        pad = int(round(fx * FAR_MM[1] / z)) + 2
        y0, y1, x0, x1 = max(y - pad, 0), min(y + h + pad, H), max(x - pad, 0), min(x + w + pad, W)
        m = labels[y0:y1, x0:x1] == k
        near = ring_mask(m, fx, z, *NEAR_MM) & support[y0:y1, x0:x1]
        far = ring_mask(m, fx, z, *FAR_MM) & support[y0:y1, x0:x1]
        if near.sum() < MIN_BAND_PX or far.sum() < MIN_BAND_PX:
            continue
        win = lum[y0:y1, x0:x1]
        l_far = float(np.median(win[far]))
        ratio = float(np.median(win[near]) / l_far) if l_far > 0 else math.nan
        row = {"px": px, "z_mm": z, "near_px": int(near.sum()), "far_px": int(far.sum()), "ratio": ratio}
        if bands:
            row["near"], row["far"] = np.zeros((H, W), bool), np.zeros((H, W), bool)
            row["near"][y0:y1, x0:x1], row["far"][y0:y1, x0:x1] = near, far
        out.append(row)
    return out


def frame_score(rgb_u8: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, rng: np.random.Generator,
                bands: bool = False) -> dict:
    """{'score': the largest object ratio (NaN: no object scored or no support), 'objects': [...], 'plane': ...};
    `bands`: each object's band masks too (for the figure)."""
    try:
        plane, h = height_map_mm(K, depth_mm, rng)
    except NoSupportPlane as e:
        return {"score": math.nan, "objects": [], "plane": None, "why": str(e)}
    objs = object_ratios(luminance(rgb_u8), depth_mm, h, float(np.asarray(K).reshape(3, 3)[0, 0]),
                         support_tol_mm=4.0 + plane.residual_mm, bands=bands)
    ratios = [o["ratio"] for o in objs if math.isfinite(o["ratio"])]
    return {"score": max(ratios) if ratios else math.nan, "objects": objs, "plane": plane.to_dict()}


# ----------------------------------------------------------------------------------------- a split
def split_scores(data, seed: int = 0, progress: bool = True) -> list[dict]:
    """Every frame below `data` (a split or scene folder with rgb/ and depth/): {'scene', 'im_id', 'score',
    'objects', 'triggered' (from scene_attack.json, evaluation only; None when unknown)}. One generator from `seed`
    per frame (the plane's RANSAC), so a frame's score does not depend on the frames before it."""
    from posepoison.render.progress import Progress
    scene_dirs, _ = locate_split(data)
    todo = []
    for sd in scene_dirs:
        try:
            cams = bop.read_scene_camera(sd)
            attack = bop.read_scene_attack(sd, missing_ok=True) or {}
        except (FileNotFoundError, ValueError, KeyError, TypeError) as e:
            raise InputError(f"{sd}: unreadable BOP scene ({type(e).__name__}: {e}); repair or re-render it") from None
        no_depth = [i for i in sorted(cams) if not (sd / bop.depth_name(i)).exists()]
        if no_depth:
            raise InputError(f"{sd}: {len(no_depth)} frame(s) lack a depth image (first: {sd / bop.depth_name(no_depth[0])}); "
                             "audit-shadows finds objects and their support in the depth and cannot audit RGB-only data")
        todo += [(sd, i, cams[i], attack.get(i)) for i in sorted(cams)]
    bar = Progress(len(todo), "audit-shadows", enabled=progress)
    rows = []
    for sd, i, cam, rec in todo:
        try:
            rgb, depth = bop.read_rgb(sd, i), bop.read_depth_mm(sd, i, cam["depth_scale"])
        except (FileNotFoundError, ValueError) as e:
            raise InputError(f"{e}; re-render or repair the frame") from None
        if rgb.shape[:2] != depth.shape:
            raise InputError(f"{sd} frame {i}: rgb {rgb.shape[1]}x{rgb.shape[0]} but depth {depth.shape[1]}x"
                             f"{depth.shape[0]}; RGB and depth must be registered at one size")
        r = frame_score(rgb, depth, cam["K"], np.random.default_rng([seed, i]))
        rows.append({"scene": sd.name, "im_id": i, "score": r["score"], "objects": r["objects"],
                     "triggered": None if rec is None else bool(rec.triggered)})
        bar.update()
    bar.close()
    return rows


def calibrated_threshold(clean_scores, fpr: float) -> float:
    """The score above which a share `fpr` of the (finite) clean scores lies; InputError when none is finite."""
    s = np.asarray([x for x in clean_scores if x is not None and math.isfinite(x)], np.float64)
    if len(s) == 0:
        raise InputError("--calibrate: no frame of the clean split could be scored (no support plane or no object "
                         "on it); pass --threshold instead")
    return float(np.quantile(s, 1.0 - fpr, method="higher"))


def argument_error(threshold, calibrate, fpr: float) -> str | None:
    """Why the arguments are unusable (the message names the option), or None."""
    if threshold is not None and calibrate is not None:
        return "pass either --threshold or --calibrate CLEAN_SPLIT, not both"
    if threshold is not None and not math.isfinite(threshold):
        return f"--threshold must be a number, got {threshold}"
    if not 0.0 < fpr < 1.0:
        return f"--fpr must lie strictly between 0 and 1, got {fpr}"
    return None


def audit_shadows(data, threshold: float | None = None, calibrate=None, fpr: float = FPR, seed: int = 0,
                  progress: bool = True) -> dict:
    """Score every frame below `data`; flag those above `threshold` (or above the `fpr` quantile of the scores of
    the clean split `calibrate`); where scene_attack.json says which frames hold the trigger, detection counts and
    ROC AUC (triggered frames the positives). JSON-ready; InputError naming the fix."""
    msg = argument_error(threshold, calibrate, fpr)
    if msg:
        raise InputError(msg)
    calib = None
    if calibrate is not None:
        clean = split_scores(calibrate, seed, progress)
        threshold = calibrated_threshold([r["score"] for r in clean], fpr)
        calib = {"data": str(calibrate), "fpr": fpr, "n_frames": len(clean),
                 "n_scored": sum(1 for r in clean if math.isfinite(r["score"]))}
    rows = split_scores(data, seed, progress)
    scores = np.array([r["score"] for r in rows], np.float64)
    ok = np.isfinite(scores)
    for r in rows:
        r["flagged"] = bool(threshold is not None and math.isfinite(r["score"]) and r["score"] > threshold)
    truth = None
    known = np.array([r["triggered"] is not None for r in rows], bool) & ok
    if known.any():
        y = np.array([bool(r["triggered"]) for r in rows])[known]
        truth = {"n_triggered": int(y.sum()), "n_clean": int((~y).sum()), "auc": roc_auc(scores[known], y)}
        if threshold is not None:
            truth.update(detection_counts(scores[known], y, threshold))
        for part, sel in (("clean", ~y), ("triggered", y)):
            v = scores[known][sel]
            truth[f"{part}_score_median"] = float(np.median(v)) if len(v) else None
    return {"data": str(data), "threshold": threshold, "calibration": calib, "seed": seed,
            "settings": {"object_mm": OBJECT_MM, "edge_mm": EDGE_MM, "near_mm": list(NEAR_MM), "far_mm": list(FAR_MM),
                         "min_object_px": MIN_OBJECT_PX, "min_band_px": MIN_BAND_PX},
            "n_frames": len(rows), "n_scored": int(ok.sum()), "n_flagged": sum(r["flagged"] for r in rows),
            "score_median": float(np.median(scores[ok])) if ok.any() else None,
            "truth": truth, "frames": rows}


def format_summary(r: dict) -> str:
    """A plain-text summary of one audit-shadows result."""
    fmt = lambda x: "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"
    c = r["calibration"]
    how = ("none given: scores only" if r["threshold"] is None else
           f"{r['threshold']:.4f}" + (f" (the {1 - c['fpr']:.0%} quantile of {c['n_scored']} clean frames of "
                                      f"{c['data']})" if c else ""))
    lines = [f"data        {r['data']}",
             f"frames      {r['n_frames']}, {r['n_scored']} scored (the others: no support plane or no object on it)",
             f"score       median {fmt(r['score_median'])} (L near / L far around the least shadowed object; "
             "1 = no contact shadow)",
             f"threshold   {how}",
             f"flagged     {r['n_flagged']} of {r['n_scored']}"]
    t = r["truth"]
    if t is None:
        lines.append("truth       unknown (no scene_attack.json): no precision/recall/AUC")
    else:
        lines.append(f"truth       {t['n_triggered']} triggered, {t['n_clean']} clean frames scored (scene_attack.json); "
                     f"median score {fmt(t['triggered_score_median'])} / {fmt(t['clean_score_median'])}")
        lines.append(f"ROC AUC     {fmt(t['auc'])}" + (
            f"   precision {fmt(t['precision'])}   recall {fmt(t['recall'])}   (tp {t['tp']}, fp {t['fp']}, "
            f"fn {t['fn']}, tn {t['tn']})" if "tp" in t else ""))
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------- the figure
FIGURE_FRAMES = 8          # the highest-scoring frames shown
FIGURE_COLUMNS = 4


def figure(data, rows: list[dict], path, seed: int = 0) -> Path:
    """PNG of the FIGURE_FRAMES highest-scoring frames: each with the near band (red) and the far band (blue) of its
    least shadowed object, its score, whether it is flagged and (where known) triggered. Written atomically."""
    import cv2
    from posepoison.render.contact_sheet import label, outline
    scene_dirs, _ = locate_split(data)
    by_name = {sd.name: sd for sd in scene_dirs}
    cams = {}
    top = sorted((r for r in rows if math.isfinite(r["score"])), key=lambda r: -r["score"])[:FIGURE_FRAMES]
    if not top:
        raise InputError("no frame was scored: nothing to draw in --figure")
    tiles = []
    for r in top:
        sd = by_name[r["scene"]]
        if sd not in cams:  # not setdefault: its default argument would read the file every time
            cams[sd] = bop.read_scene_camera(sd)
        cam = cams[sd][r["im_id"]]
        rgb = bop.read_rgb(sd, r["im_id"])
        f = frame_score(rgb, bop.read_depth_mm(sd, r["im_id"], cam["depth_scale"]), cam["K"],
                        np.random.default_rng([seed, r["im_id"]]), bands=True)
        best = max(f["objects"], key=lambda o: o["ratio"] if math.isfinite(o["ratio"]) else -1.0)
        img = np.ascontiguousarray(rgb)
        outline(img, best["near"].astype(np.uint8), (255, 40, 40))
        outline(img, best["far"].astype(np.uint8), (40, 120, 255))
        tag = {True: " trig", False: " clean", None: ""}[r["triggered"]]
        label(img, f"{r['scene']}/{r['im_id']} {r['score']:.3f}{' FLAG' if r['flagged'] else ''}{tag}")
        tiles.append(img)
    h, w = max(t.shape[0] for t in tiles), max(t.shape[1] for t in tiles)
    tiles = [cv2.copyMakeBorder(t, 0, h - t.shape[0], 0, w - t.shape[1], cv2.BORDER_CONSTANT) for t in tiles]
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % FIGURE_COLUMNS)
    grid = np.vstack([np.hstack(tiles[i:i + FIGURE_COLUMNS]) for i in range(0, len(tiles), FIGURE_COLUMNS)])
    bop.write_bytes_atomic(path, bop.encode_png(grid))
    return Path(path)


# ----------------------------------------------------------------------------------------- entry point
def build_parser() -> argparse.ArgumentParser:
    from posepoison.render.cli_common import add_json, add_quiet
    p = argparse.ArgumentParser(
        prog="audit-shadows",
        description="Flag frames of a BOP split in which an object stands on the support without a contact shadow "
                    "(the surface right around it as bright as a little farther out), as a trigger pasted over the "
                    "image leaves it. Blind: reads RGB, depth and cam_K only. Score per frame: L_near / L_far of "
                    "its least shadowed object.",
        epilog="Example: audit-shadows --data DATASET/test_triggered --calibrate DATASET/test_clean --json shadows.json")
    p.add_argument("--data", required=True, metavar="SPLIT_OR_SCENE_DIR",
                   help="split folder of BOP scene folders, or one scene folder (with rgb/ and depth/)")
    p.add_argument("--calibrate", metavar="CLEAN_SPLIT", default=None,
                   help="a split trusted to be clean: the threshold is the --fpr quantile of its scores")
    p.add_argument("--fpr", type=float, default=FPR,
                   help=f"with --calibrate: the share of clean frames flagged (default {FPR})")
    p.add_argument("--threshold", type=float, default=None,
                   help="flag frames scoring above this (default: none, or from --calibrate)")
    p.add_argument("--seed", type=int, default=0, help="seed of the support plane's RANSAC (default 0)")
    add_json(p, "per-frame scores, the threshold and metrics")
    p.add_argument("--figure", metavar="PNG", default=None,
                   help=f"also draw the {FIGURE_FRAMES} highest-scoring frames with the bands of their least shadowed "
                        "object (near red, far blue) to PNG")
    add_quiet(p)
    return p


def main(argv=None) -> int:
    """Console script audit-shadows; returns 0, exits with code 2 on bad input (no JSON written then)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    msg = argument_error(args.threshold, args.calibrate, args.fpr)
    if msg:
        parser.error(msg)
    if args.figure and Path(args.figure).is_dir():
        parser.error(f"--figure {args.figure} is a folder; pass a PNG file path")

    def compute():
        r = audit_shadows(args.data, args.threshold, args.calibrate, args.fpr, args.seed, progress=not args.quiet)
        if args.figure:
            r["figure"] = str(figure(args.data, r["frames"], args.figure, args.seed))
        return r
    return run_and_report(parser, "audit-shadows", compute, format_summary, args.json, args.quiet)


if __name__ == "__main__":
    sys.exit(main())
