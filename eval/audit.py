"""audit-labels: flag BOP pose labels that disagree with the frame's own depth (and visible masks), a data-audit
detector for poisoned training sets (beyond the paper).

Each labelled object is rendered alone at its labelled pose (scene_gt.json) with the frame's cam_K and the size of the
frame's depth image (ObjectLayer geometry: exact depth and silhouette at pixel centres, no RGB), and compared with the
observed depth D_obs and, where the dataset has it, mask_visib. Per instance, with R the rendered silhouette, D_ren its
depth and tau the tolerance (default 15 mm), over the pixels of R eroded by `edge_px` (default 1, to forgive sensor
edge effects) where D_obs is valid (> 0):

    behind  D_obs - D_ren >  tau   the sensor sees THROUGH where the labelled surface should be: evidence against it
    front   D_obs - D_ren < -tau   something is in front: possibly an occluder, so it counts neither way
    agree   |D_obs - D_ren| <= tau

    depth_term = n_behind / (n_behind + n_agree)        (NaN below min_support_px such pixels: too little evidence)
    mask_term  = 1 - IoU(R \\ front, mask_visib)        (only where mask_visib exists; `front` over all of R,
                                                         so occluded parts are not expected to be visible)
    score      = max of the terms that are defined, in [0, 1]; NaN (unscoreable) when none is

A true label scores ~0 and an attacked label, whose silhouette lies partly on the table or background behind the
true object, scores high. The default threshold 0.2 was chosen from the synthetic results (20-frame train split of the
default scene and attack, poison rate 0.5: clean labels 0.0000 to 0.0001, attacked 0.83 to 0.97) with a wide margin
for real sensors: on 40 real LINEMOD frames spread over ../shared/datasets/linemod_cat (Kinect depth, the shipped
masks) the correct labels score 0.040 to 0.098 (median 0.059; mostly the mask term, as the shipped masks are slightly
tighter than the model's silhouette), none flagged, and the same labels turned 180 degrees about the model's z axis
(scored on depth alone) 0.51 to 0.88, all flagged.

Where it cannot work:
- RGB-only datasets (no depth): nothing to compare with; audit-labels refuses them (exit code 2).
- An attacker who also edits depth (renders the object at the attacked pose into the depth map) and masks: the label
  is then consistent with everything the audit sees.
- Heavily occluded objects: few unoccluded pixels remain, the depth term is undefined or noisy; without masks a
  label moved wholly behind an occluder (every pixel `front`) is not detected at all.
- Symmetric objects whose attacked pose is a symmetry of the model: identical geometry, undetectable by construction.
- Offsets that move the object along its own surface (small rotations about an axis of near-symmetry, shifts of a
  flat object within its plane, shifts smaller than tau along the viewing ray): the depth barely changes.
- A label moved further from the camera than the true object, without masks: the true surface is `front` everywhere
  the silhouettes overlap, and only pixels off the true object (seeing the background) count against it.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from posepoison.eval.report import InputError, locate_split, run_and_report
from posepoison.core import bop

TOLERANCE_MM = 15.0      # |D_obs - D_ren| within this agrees; Kinect-class noise at 1 m is a few mm
THRESHOLD = 0.2          # flag score > 0.2 (chosen from the synthetic results, see the module docstring)
EDGE_PX = 1              # erosion of the silhouette for the depth term, against edge/registration artefacts
MIN_SUPPORT_PX = 50      # fewer unoccluded valid pixels than this: the depth term is undefined
_SHOW = 5                # offending entries named in an error message




# ----------------------------------------------------------------------------------------- the score (pure numpy)
def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H,W) bool masks; 1.0 when both are empty (they agree)."""
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else float(np.count_nonzero(a & b) / union)


def inconsistency(depth_obs_mm, depth_ren_mm, mask_ren, mask_visib=None, tolerance_mm: float = TOLERANCE_MM,
                  edge_px: int = EDGE_PX, min_support_px: int = MIN_SUPPORT_PX) -> dict:
    """Inconsistency of one label with one frame (definition in the module docstring).

    depth_obs_mm (H,W) observed depth in mm, 0 = no reading; depth_ren_mm (H,W) and mask_ren (H,W) bool the labelled
    object rendered alone; mask_visib (H,W) bool or None. Returns score, depth_term, mask_term, iou (NaN when
    undefined) and the pixel counts n_rendered, n_valid, n_behind, n_front, n_agree.
    """
    d_obs = np.asarray(depth_obs_mm, dtype=np.float64)
    d_ren = np.asarray(depth_ren_mm, dtype=np.float64)
    ren = np.asarray(mask_ren, dtype=bool)
    if not (d_obs.shape == d_ren.shape == ren.shape) or d_obs.ndim != 2:
        raise ValueError(f"depth_obs {d_obs.shape}, depth_ren {d_ren.shape} and mask_ren {ren.shape} must be equal (H,W)")
    valid = d_obs > 0
    diff = d_obs - d_ren
    front_all = ren & valid & (diff < -tolerance_mm)
    core = ren
    if edge_px > 0:
        eroded = cv2.erode(ren.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=int(edge_px)).astype(bool)
        core = eroded if eroded.any() else ren   # tiny silhouettes keep their edge
    sup = core & valid
    behind = sup & (diff > tolerance_mm)
    front = sup & (diff < -tolerance_mm)
    agree = sup & ~behind & ~front
    n_b, n_a = int(np.count_nonzero(behind)), int(np.count_nonzero(agree))
    depth_term = n_b / (n_b + n_a) if n_b + n_a >= min_support_px else math.nan
    j, mask_term = math.nan, math.nan
    if mask_visib is not None:
        mv = np.asarray(mask_visib, dtype=bool)
        if mv.shape != ren.shape:
            raise ValueError(f"mask_visib {mv.shape} and mask_ren {ren.shape} must have the same shape")
        j = iou(ren & ~front_all, mv)
        mask_term = 1.0 - j
    terms = [x for x in (depth_term, mask_term) if not math.isnan(x)]
    return {"score": max(terms) if terms else math.nan, "depth_term": depth_term, "mask_term": mask_term, "iou": j,
            "n_rendered": int(np.count_nonzero(ren)), "n_valid": int(np.count_nonzero(sup)), "n_behind": n_b,
            "n_front": int(np.count_nonzero(front)), "n_agree": n_a}


# ----------------------------------------------------------------------------------------- detection quality
def roc_auc(scores, labels) -> float:
    """ROC AUC of scores (N,) for bool labels (N,) (True = positive) by the Mann-Whitney U statistic on average ranks
    (ties count one half); NaN when a class is empty."""
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(labels, dtype=bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    i = 0
    while i < len(s):   # average ranks (1-based) over runs of equal scores
        j = i
        while j + 1 < len(s) and sorted_s[j + 1] == sorted_s[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    u = ranks[y].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def detection_counts(scores, labels, threshold: float) -> dict:
    """tp, fp, fn, tn, precision, recall (NaN when undefined) of the rule score > threshold."""
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(labels, dtype=bool)
    flag = s > threshold
    tp, fp = int(np.sum(flag & y)), int(np.sum(flag & ~y))
    fn, tn = int(np.sum(~flag & y)), int(np.sum(~flag & ~y))
    return {"tp": tp, "fp": fp, "fn": fn, "tn": tn,
            "precision": tp / (tp + fp) if tp + fp else math.nan, "recall": tp / (tp + fn) if tp + fn else math.nan}


# ----------------------------------------------------------------------------------------- reading the data
@dataclass
class Item:
    """One labelled object instance in one frame."""
    scene_dir: Path
    scene: str
    im_id: int
    gt_idx: int
    gt: bop.GtPose
    K: np.ndarray
    depth_scale: float
    attacked: bool | None   # from scene_attack.json (evaluation only), None when unknown


def load_items(data) -> tuple[list[Item], Path]:
    """Every labelled instance below `data` (a split or one scene folder) and the dataset's models/ folder."""
    scene_dirs, models_dir = locate_split(data)
    items, no_depth = [], []
    for sd in scene_dirs:
        try:
            gt = bop.read_scene_gt(sd)
            cams = bop.read_scene_camera(sd)
            attack = bop.read_scene_attack(sd, missing_ok=True)
        except (FileNotFoundError, ValueError, KeyError, TypeError) as e:
            raise InputError(f"{sd}: unreadable BOP scene ({type(e).__name__}: {e}); repair or re-render it") from None
        for im_id in sorted(gt):
            if im_id not in cams:
                raise InputError(f"{sd}/scene_camera.json has no entry for frame {im_id}; every labelled frame needs "
                                 "its cam_K")
            if not (sd / bop.depth_name(im_id)).exists():
                no_depth.append(sd / bop.depth_name(im_id))
            idx = -1
            if attack is not None and im_id in attack:
                idx = attack[im_id].instance_index(gt[im_id]) if attack[im_id].label_is_attacked else -1
            for k, g in enumerate(gt[im_id]):
                known = attack is not None and im_id in attack
                items.append(Item(sd, sd.name, im_id, k, g, cams[im_id]["K"], cams[im_id]["depth_scale"],
                                  (k == idx) if known else None))
    if no_depth:
        shown = ", ".join(str(p) for p in no_depth[:_SHOW]) + (f" and {len(no_depth) - _SHOW} more"
                                                             if len(no_depth) > _SHOW else "")
        raise InputError(f"{len(no_depth)} labelled frame(s) lack a depth image ({shown}); audit-labels compares "
                         "labels with depth and cannot audit RGB-only data")
    for obj_id in sorted({it.gt.obj_id for it in items}):
        if not (models_dir / bop.model_name(obj_id)).exists():
            raise InputError(f"object {obj_id} is labelled but {models_dir / bop.model_name(obj_id)} does not exist; "
                             "the dataset needs the model (PLY in mm) of every labelled object")
    return items, models_dir


# ----------------------------------------------------------------------------------------- the audit
class _Layers:
    """One ObjectLayer per object, rebuilt only when K or the image size changes."""

    def __init__(self, models_dir: Path, threads: int | None):
        self.models_dir, self.threads, self.cache = models_dir, threads, {}

    def geometry(self, gt: bop.GtPose, K: np.ndarray, width: int, height: int):
        from posepoison.core.camera import Intrinsics
        from posepoison.render.object_layer import ObjectLayer
        key = (tuple(np.round(np.asarray(K, dtype=np.float64).reshape(9), 6)), int(width), int(height))
        held = self.cache.get(gt.obj_id)
        if held is None or held[0] != key:
            layer = ObjectLayer(self.models_dir / bop.model_name(gt.obj_id), 0.001, Intrinsics.from_K(K, width, height),
                                spp=1, threads=self.threads)
            self.cache[gt.obj_id] = held = (key, layer)
        layer = held[1]
        layer.set_pose(gt.R, gt.t_mm)
        return layer.geometry()


def argument_error(tolerance_mm: float, threshold: float, edge_px: int, threads) -> str | None:
    """Why audit's arguments are unusable (the message names the option), or None."""
    if not (0.0 <= threshold <= 1.0):
        return f"--threshold must lie in [0, 1] (scores do), got {threshold}"
    if not (tolerance_mm > 0 and math.isfinite(tolerance_mm)):
        return f"--tolerance-mm must be a positive number of millimetres, got {tolerance_mm}"
    if edge_px < 0:
        return f"--edge-px must be >= 0, got {edge_px}"
    if threads is not None and threads <= 0:
        return f"--threads must be positive, got {threads}"
    return None


def audit(data, tolerance_mm: float = TOLERANCE_MM, threshold: float = THRESHOLD, edge_px: int = EDGE_PX,
          threads: int | None = None) -> dict:
    """Score every labelled pose below `data` (a BOP dataset, split or scene folder with depth) against the frame's
    own depth and mask_visib, as audit-labels does; returns the JSON-ready result: per-instance scores in [0, 1]
    (flagged above `threshold`), and, where scene_attack.json says which labels are attacked, detection counts and
    ROC AUC. tolerance_mm: depth agreement in mm; edge_px: silhouette erosion in px; threads: render threads
    (None: all cores). InputError naming the fix."""
    msg = argument_error(tolerance_mm, threshold, edge_px, threads)
    if msg:
        raise InputError(msg)
    items, models_dir = load_items(data)
    layers = _Layers(models_dir, threads)
    rows = []
    for it in items:
        try:
            d_obs = bop.read_depth_mm(it.scene_dir, it.im_id, it.depth_scale)
        except FileNotFoundError as e:
            raise InputError(f"{e}; re-render or repair the frame") from None
        mv = None
        if (it.scene_dir / bop.mask_name(it.im_id, it.gt_idx, True)).exists():
            mv = bop.read_mask(it.scene_dir, it.im_id, it.gt_idx, visib=True)
        h, w = d_obs.shape[:2]
        d_ren, m_ren = layers.geometry(it.gt, it.K, w, h)
        try:
            c = inconsistency(d_obs, d_ren, m_ren, mv, tolerance_mm, edge_px)
        except ValueError as e:
            raise InputError(f"{it.scene_dir} frame {it.im_id}: {e}; depth and masks must have the image size") from None
        row = {"scene": it.scene, "im_id": it.im_id, "gt_idx": it.gt_idx, "obj_id": it.gt.obj_id,
               "score": c.pop("score"), "components": c, "has_mask_visib": mv is not None}
        row["flagged"] = bool(row["score"] > threshold)   # NaN (unscoreable) is never flagged
        if it.attacked is not None:
            row["label_is_attacked"] = bool(it.attacked)
        rows.append(row)

    scores = np.array([r["score"] for r in rows], dtype=np.float64)
    ok = ~np.isnan(scores)
    stats = ({"min": float(scores[ok].min()), "median": float(np.median(scores[ok])), "max": float(scores[ok].max())}
             if ok.any() else {"min": math.nan, "median": math.nan, "max": math.nan})
    truth = None
    known = np.array(["label_is_attacked" in r for r in rows]) & ok
    if known.any():
        y = np.array([r.get("label_is_attacked", False) for r in rows])[known]
        truth = {"n_attacked": int(y.sum()), "n_clean": int((~y).sum()),
                 "auc": roc_auc(scores[known], y), **detection_counts(scores[known], y, threshold)}
        for part, sel in (("clean", ~y), ("attacked", y)):
            v = scores[known][sel]
            truth[f"{part}_score_range"] = [float(v.min()), float(v.max())] if len(v) else None
    return {"data": str(data), "models_dir": str(models_dir), "tolerance_mm": tolerance_mm, "threshold": threshold,
            "edge_px": edge_px, "n_instances": len(rows), "n_scored": int(ok.sum()),
            "n_unscoreable": int((~ok).sum()), "score_stats": stats,
            "flagged": [{k: r[k] for k in ("scene", "im_id", "gt_idx", "obj_id", "score")} for r in rows if r["flagged"]],
            "truth": truth, "frames": rows}


def format_summary(r: dict) -> str:
    """A plain-text summary of one audit result."""
    fmt = lambda x: "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"
    s = r["score_stats"]
    lines = [f"data        {r['data']}",
             f"instances   {r['n_instances']} labelled object instances, {r['n_scored']} scored, "
             f"{r['n_unscoreable']} unscoreable (too few valid depth pixels and no mask)",
             f"settings    tolerance {r['tolerance_mm']:g} mm, edge erosion {r['edge_px']} px, flag score > "
             f"{r['threshold']:g}",
             f"score       min {fmt(s['min'])}  median {fmt(s['median'])}  max {fmt(s['max'])}",
             f"flagged     {len(r['flagged'])} of {r['n_scored']}"]
    for f in r["flagged"][:20]:
        lines.append(f"  scene {f['scene']} image {f['im_id']:6d} object {f['obj_id']} (gt {f['gt_idx']})  "
                     f"score {fmt(f['score'])}")
    if len(r["flagged"]) > 20:
        lines.append(f"  ... and {len(r['flagged']) - 20} more (see --json)")
    t = r["truth"]
    if t is None:
        lines.append("truth       unknown (no scene_attack.json): no precision/recall/AUC")
    else:
        lines += [f"truth       {t['n_attacked']} attacked, {t['n_clean']} clean labels (scene_attack.json)",
                  f"precision   {fmt(t['precision'])}   recall {fmt(t['recall'])}   ROC AUC {fmt(t['auc'])}   "
                  f"(tp {t['tp']}, fp {t['fp']}, fn {t['fn']}, tn {t['tn']})"]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------- entry point
def build_parser() -> argparse.ArgumentParser:
    from posepoison.render.cli_common import add_json, add_quiet, add_threads
    p = argparse.ArgumentParser(
        prog="audit-labels",
        description="Audit the pose labels of a BOP split against its own depth (and mask_visib where present): each "
                    "labelled object is rendered at its labelled pose and an inconsistency score in [0, 1] is "
                    "computed per instance (fraction of unoccluded silhouette pixels where the sensor sees behind "
                    "the labelled surface; 1 - IoU with mask_visib; the larger of the two). Geometry only, no RGB.",
        epilog="Example: audit-labels --data DATASET/train --json audit.json")
    p.add_argument("--data", required=True, metavar="SPLIT_OR_SCENE_DIR",
                   help="split folder of BOP scene folders, or one scene folder; models/ is found above it")
    add_json(p, "per-instance scores, the flagged list and metrics")
    p.add_argument("--threshold", type=float, default=THRESHOLD,
                   help=f"flag instances whose score exceeds this (default {THRESHOLD}, chosen on synthetic data)")
    p.add_argument("--tolerance-mm", type=float, default=TOLERANCE_MM,
                   help=f"depth differences within this agree with the label (default {TOLERANCE_MM:g} mm)")
    p.add_argument("--edge-px", type=int, default=EDGE_PX,
                   help=f"erode the rendered silhouette by this many pixels for the depth term (default {EDGE_PX})")
    add_threads(p, None, "Mitsuba render threads (default: all cores)")
    add_quiet(p)
    return p


def main(argv=None) -> int:
    """Console script audit-labels; returns 0, exits with code 2 on bad input (no JSON written then)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    msg = argument_error(args.tolerance_mm, args.threshold, args.edge_px, args.threads)
    if msg:
        parser.error(msg)
    return run_and_report(parser, "audit-labels",
                          lambda: audit(args.data, args.tolerance_mm, args.threshold, args.edge_px, args.threads),
                          format_summary, args.json, args.quiet)


if __name__ == "__main__":
    sys.exit(main())
