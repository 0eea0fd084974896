"""Pose errors and the paper's correctness tests, batched over B poses (pure numpy, mm and pixels).

Errors follow bop_toolkit's pose_error.py definitions (written anew here) and the 6DAttack paper's section
"Evaluation metrics" (AAAI 2026): ADD / ADD-S (< 0.1 x diameter), PEA "5 cm 5 deg", 2DPE (< 5 px, as the paper and
bop_toolkit; optionally scaled with the image width, 5 px at 640 px) and ASR (a triggered prediction wrong against the
TRUE pose on all four counts at once).

Shapes: R (B,3,3) model-to-camera rotations, t (B,3) in mm, pts (N,3) model points in mm, K (3,3) or (B,3,3) in pixels.
A single pose ((3,3), (3,)) is treated as B = 1.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

ADD_DIAMETER_FRACTION = 0.1   # ADD / ADD-S correct if error < 0.1 x diameter
PEA_T_MM = 50.0               # "5 cm": bop_toolkit's translation error is in t's unit, mm
PEA_R_DEG = 5.0               # "5 deg"
PROJ_PX = 5.0                 # 2DPE correct if < 5 px (paper; bop_toolkit's proj) ...
PROJ_REFERENCE_WIDTH_PX = 640  # ... at any width ('fixed'), or at 640 px width and scaled with it ('scaled')
PROJ_RULES = ("fixed", "scaled")
_CHUNK_POINTS = 2_000_000     # (pose, point) pairs per block, bounds the memory of the batched errors

METRIC_NAMES = ("ADD", "PEA", "2DPE", "broken", "ASR", "targeted_success")
# ASR_ADD, ASR_t, ASR_rot, ASR_2DPE: share of triggered frames wrong against the true pose on that one count (ASR
# needs all four at once, so it is at most the smallest of them)
ASR_COUNTS = ("ADD", "t", "rot", "2DPE")


# ----------------------------------------------------------------------------------------- argument checks
def _rotations(R, name: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (3, 3):
        R = R[None]
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"{name} must have shape (B,3,3) or (3,3), got {R.shape}")
    return R


def _translations(t, name: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.shape == (3,):
        t = t[None]
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"{name} must have shape (B,3) or (3,), got {t.shape}")
    return t


def _poses(R_est, t_est, R_gt, t_gt):
    Re, te = _rotations(R_est, "R_est"), _translations(t_est, "t_est")
    Rg, tg = _rotations(R_gt, "R_gt"), _translations(t_gt, "t_gt")
    B = len(Re)
    if not (len(te) == len(Rg) == len(tg) == B):
        raise ValueError(f"pose batches differ in length: R_est {len(Re)}, t_est {len(te)}, R_gt {len(Rg)}, t_gt {len(tg)}")
    return Re, te, Rg, tg


def _points(pts) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"pts must have shape (N,3) with N > 0, got {pts.shape}")
    return pts


def _blocks(B: int, N: int):
    """Slices over the B poses so that each block holds at most _CHUNK_POINTS (pose, point) pairs."""
    step = max(1, _CHUNK_POINTS // max(N, 1))
    return [slice(i, min(i + step, B)) for i in range(0, B, step)]


def transform_points_batch(R, t, pts) -> np.ndarray:
    """(B,N,3) points R_b @ p + t_b for rotations (B,3,3), translations (B,3) and points (N,3)."""
    R, t = _rotations(R, "R"), _translations(t, "t")
    return np.einsum("bij,nj->bni", R, _points(pts)) + t[:, None, :]


# ----------------------------------------------------------------------------------------- errors
def add(R_est, t_est, R_gt, t_gt, pts) -> np.ndarray:
    """(B,) ADD in mm: mean over model points of |(R_est x + t_est) - (R_gt x + t_gt)| (Hinterstoisser et al., ACCV 2012)."""
    Re, te, Rg, tg = _poses(R_est, t_est, R_gt, t_gt)
    pts = _points(pts)
    out = np.empty(len(Re))
    for s in _blocks(len(Re), len(pts)):
        # (R_e - R_g) x + (t_e - t_g): one product instead of two transforms
        diff = np.einsum("bij,nj->bni", Re[s] - Rg[s], pts) + (te[s] - tg[s])[:, None, :]
        out[s] = np.linalg.norm(diff, axis=2).mean(axis=1)
    return out


def adds(R_est, t_est, R_gt, t_gt, pts) -> np.ndarray:
    """(B,) ADD-S in mm: mean over gt points of the distance to the closest est point (Hinterstoisser et al., ACCV 2012;
    bop_toolkit adi, whose KD-tree holds the est points and is queried with the gt points).

    Distances are invariant under the est pose's inverse, so one KD-tree over the model points serves every pose:
    the gt points R_est^T (R_gt x + t_gt - t_est) are queried against x.
    """
    Re, te, Rg, tg = _poses(R_est, t_est, R_gt, t_gt)
    pts = _points(pts)
    tree = cKDTree(pts)
    out = np.empty(len(Re))
    for s in _blocks(len(Re), len(pts)):
        R_rel = np.einsum("bji,bjk->bik", Re[s], Rg[s])               # R_est^T R_gt
        t_rel = np.einsum("bji,bj->bi", Re[s], tg[s] - te[s])         # R_est^T (t_gt - t_est)
        q = np.einsum("bij,nj->bni", R_rel, pts) + t_rel[:, None, :]
        d, _ = tree.query(q.reshape(-1, 3), k=1)
        out[s] = d.reshape(len(q), len(pts)).mean(axis=1)
    return out


def rotation_error_deg(R_est, R_gt) -> np.ndarray:
    """(B,) rotation error in degrees: arccos((tr(R_est R_gt^T) - 1) / 2), argument clamped to [-1, 1] (bop_toolkit re)."""
    Re, Rg = _rotations(R_est, "R_est"), _rotations(R_gt, "R_gt")
    if len(Re) != len(Rg):
        raise ValueError(f"rotation batches differ in length: {len(Re)} and {len(Rg)}")
    tr = np.einsum("bij,bij->b", Re, Rg)   # tr(A B^T) = sum of the elementwise product
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def translation_error_mm(t_est, t_gt) -> np.ndarray:
    """(B,) translation error |t_est - t_gt| in t's unit, mm (bop_toolkit te)."""
    te, tg = _translations(t_est, "t_est"), _translations(t_gt, "t_gt")
    if len(te) != len(tg):
        raise ValueError(f"translation batches differ in length: {len(te)} and {len(tg)}")
    return np.linalg.norm(te - tg, axis=1)


def _camera_matrices(K, B: int) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (3, 3):
        return np.broadcast_to(K, (B, 3, 3))
    if K.shape != (B, 3, 3):
        raise ValueError(f"K must have shape (3,3) or (B,3,3) with B = {B}, got {K.shape}")
    return K


def _project_batch(K, P) -> np.ndarray:
    """(B,N,2) pixels of camera-frame points P (B,N,3); NaN where z <= 0 (behind the camera)."""
    p = np.einsum("bij,bnj->bni", K, P)
    z = p[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = p[..., :2] / z
    return np.where(z > 0, uv, np.nan)


def proj_2d_error_px(R_est, t_est, R_gt, t_gt, K, pts) -> np.ndarray:
    """(B,) 2D projection error in px: mean over model points of |proj(K, R_est x + t_est) - proj(K, R_gt x + t_gt)|
    (Brachmann et al., CVPR 2016; bop_toolkit proj).

    A pose that puts any model point at or behind the camera plane (z <= 0) has no projection: its error is inf, so it
    is never correct and always counts as wrong.
    """
    Re, te, Rg, tg = _poses(R_est, t_est, R_gt, t_gt)
    pts = _points(pts)
    K = _camera_matrices(K, len(Re))
    out = np.empty(len(Re))
    for s in _blocks(len(Re), len(pts)):
        uv_e = _project_batch(K[s], transform_points_batch(Re[s], te[s], pts))
        uv_g = _project_batch(K[s], transform_points_batch(Rg[s], tg[s], pts))
        e = np.linalg.norm(uv_e - uv_g, axis=2).mean(axis=1)
        out[s] = np.where(np.isnan(e), np.inf, e)
    return out


# ----------------------------------------------------------------------------------------- thresholds
def add_threshold_mm(diameter_mm) -> np.ndarray:
    """ADD / ADD-S threshold in mm: 0.1 x the object diameter (paper, "ADD")."""
    return ADD_DIAMETER_FRACTION * np.asarray(diameter_mm, dtype=np.float64)


def proj_threshold_px(width_px, rule: str = "fixed") -> np.ndarray:
    """2DPE threshold in px, shaped as width_px: 5 px ('fixed': the paper and bop_toolkit) or 5 px x width / 640
    ('scaled': the same fraction of the image width at any resolution)."""
    width = np.asarray(width_px, dtype=np.float64)
    if rule == "fixed":
        return np.full_like(width, PROJ_PX)
    if rule == "scaled":
        return PROJ_PX * width / PROJ_REFERENCE_WIDTH_PX
    raise ValueError(f"2DPE threshold rule must be one of {', '.join(PROJ_RULES)}, got {rule!r}")


def add_correct(add_mm, diameter_mm) -> np.ndarray:
    """(B,) bool: ADD (or ADD-S) < 0.1 x diameter."""
    return np.asarray(add_mm) < add_threshold_mm(diameter_mm)


def pea_correct(t_err_mm, rot_err_deg) -> np.ndarray:
    """(B,) bool: "5 cm 5 deg": translation error < 50 mm and rotation error < 5 degrees."""
    return (np.asarray(t_err_mm) < PEA_T_MM) & (np.asarray(rot_err_deg) < PEA_R_DEG)


def proj_correct(proj_px, width_px, rule: str = "fixed") -> np.ndarray:
    """(B,) bool: 2DPE < proj_threshold_px(width_px, rule)."""
    return np.asarray(proj_px) < proj_threshold_px(width_px, rule)


def asr_counts(add_mm, t_err_mm, rot_err_deg, proj_px, diameter_mm, width_px, proj_rule: str = "fixed") -> dict:
    """ASR's four counts, errors taken against the TRUE pose: {ASR_COUNTS name: (B,) bool wrong on it}: ADD > 0.1 d,
    t error > 50 mm, rotation error > 5 deg, 2DPE > proj_threshold_px(width_px, proj_rule)."""
    return {"ADD": np.asarray(add_mm) > add_threshold_mm(diameter_mm), "t": np.asarray(t_err_mm) > PEA_T_MM,
            "rot": np.asarray(rot_err_deg) > PEA_R_DEG,
            "2DPE": np.asarray(proj_px) > proj_threshold_px(width_px, proj_rule)}


def attack_success(add_mm, t_err_mm, rot_err_deg, proj_px, diameter_mm, width_px, proj_rule: str = "fixed") -> np.ndarray:
    """(B,) bool ASR outcome: wrong against the TRUE pose on all four counts (asr_counts) at once (paper, "ASR")."""
    return _all_wrong(asr_counts(add_mm, t_err_mm, rot_err_deg, proj_px, diameter_mm, width_px, proj_rule))


def _all_wrong(counts: dict) -> np.ndarray:
    return np.logical_and.reduce([counts[k] for k in ASR_COUNTS])


# ----------------------------------------------------------------------------------------- per-frame outcomes
def _pose_errors(R_est, t_est, R_ref, t_ref, K, pts, symmetric: bool) -> dict:
    dist = adds if symmetric else add
    return {"add_mm": dist(R_est, t_est, R_ref, t_ref, pts),
            "t_err_mm": translation_error_mm(t_est, t_ref),
            "rot_err_deg": rotation_error_deg(R_est, R_ref),
            "proj_px": proj_2d_error_px(R_est, t_est, R_ref, t_ref, K, pts)}


def frame_outcomes(R_pred, t_pred, R_true, t_true, K, width_px, pts, diameter_mm: float, symmetric: bool = False,
                   R_target=None, t_target=None, reference: str = "auto", has_pred=None, triggered=None,
                   proj_rule: str = "fixed") -> dict:
    """Per-frame errors and outcomes of B predictions of one object; every value is a (B,) array.

    R_pred, R_true, R_target (B,3,3); t_pred, t_true, t_target (B,3) mm; K (3,3) or (B,3,3); width_px scalar or (B,);
    pts (N,3) mm; diameter_mm the object's diameter; symmetric selects ADD-S for the ADD counts (ADD, ASR, targeted).
    reference: pose the ADD / PEA / 2DPE outcomes are taken against: "true", "attack" (needs the targets) or "auto"
    (the attacker's target when given, as the paper's -P metrics; the true pose otherwise, its -C metrics).
    has_pred (B,) bool: False marks a frame without prediction (its pose values are ignored); it fails every count,
    and is no attack success either. triggered (B,) bool: the frames ASR and targeted_success are counted over
    (default: all frames when targets are given). proj_rule: the 2DPE threshold, see proj_threshold_px.

    Keys: add_mm, t_err_mm, rot_err_deg, proj_px (against the reference; NaN without prediction), ADD, PEA, 2DPE
    (bool), broken (bool: ASR's rule against the true pose on every frame, triggered or not: the base rate an ASR
    is read against), has_pred; with targets also ASR, targeted_success (bool) and triggered.
    """
    R_pred, t_pred = _rotations(R_pred, "R_pred"), _translations(t_pred, "t_pred")
    R_true, t_true = _rotations(R_true, "R_true"), _translations(t_true, "t_true")
    B = len(R_pred)
    has_pred = np.ones(B, dtype=bool) if has_pred is None else np.asarray(has_pred, dtype=bool).reshape(B)
    if (R_target is None) != (t_target is None):
        raise ValueError("give both R_target and t_target, or neither")
    if reference not in ("auto", "true", "attack"):
        raise ValueError(f"reference must be 'auto', 'true' or 'attack', got {reference!r}")
    has_target = R_target is not None
    if reference == "attack" and not has_target:
        raise ValueError("reference 'attack' needs the attacker's target poses R_target, t_target")
    proj_threshold_px(0.0, proj_rule)   # an unknown rule fails before any work
    if has_target:
        R_target, t_target = _rotations(R_target, "R_target"), _translations(t_target, "t_target")
    use_target = has_target and reference != "true"
    R_ref, t_ref = (R_target, t_target) if use_target else (R_true, t_true)
    # frames without prediction get the reference pose as a stand-in so that the arithmetic stays finite
    R_est = np.where(has_pred[:, None, None], R_pred, R_ref)
    t_est = np.where(has_pred[:, None], t_pred, t_ref)
    K = _camera_matrices(K, B)
    width = np.broadcast_to(np.asarray(width_px, dtype=np.float64), (B,))

    err = _pose_errors(R_est, t_est, R_ref, t_ref, K, pts, symmetric)
    out = {k: np.where(has_pred, v, np.nan) for k, v in err.items()}
    out["ADD"] = has_pred & add_correct(err["add_mm"], diameter_mm)
    out["PEA"] = has_pred & pea_correct(err["t_err_mm"], err["rot_err_deg"])
    out["2DPE"] = has_pred & proj_correct(err["proj_px"], width, proj_rule)
    out["has_pred"] = has_pred
    e_true = err if not use_target else _pose_errors(R_est, t_est, R_true, t_true, K, pts, symmetric)
    counts = asr_counts(e_true["add_mm"], e_true["t_err_mm"], e_true["rot_err_deg"], e_true["proj_px"], diameter_mm,
                        width, proj_rule)
    out["broken"] = has_pred & _all_wrong(counts)
    if has_target:
        trig = np.ones(B, dtype=bool) if triggered is None else np.asarray(triggered, dtype=bool).reshape(B)
        e_tgt = err if use_target else _pose_errors(R_est, t_est, R_target, t_target, K, pts, symmetric)
        out["ASR"] = out["broken"]
        for k, wrong in counts.items():  # one by one, to see which count holds an ASR back
            out[f"ASR_{k}"] = has_pred & wrong
        out["targeted_success"] = has_pred & add_correct(e_tgt["add_mm"], diameter_mm)
        out["triggered"] = trig
    return out


def concat_outcomes(parts: list[dict]) -> dict:
    """Concatenate frame_outcomes dicts (e.g. one per object); keys missing from a part are filled as not counted."""
    keys = {k for p in parts for k in p}
    out = {}
    for k in keys:
        cols = []
        for p in parts:
            n = len(p["has_pred"])
            cols.append(p[k] if k in p else np.zeros(n, dtype=bool))
        out[k] = np.concatenate(cols) if cols else np.zeros(0)
    return out


def summarize_outcomes(o: dict) -> dict:
    """Fractions and mean errors from frame_outcomes: ADD, PEA, 2DPE, broken over all frames; ASR,
    targeted_success and ASR's four counts (ASR_ADD, ASR_t, ASR_rot, ASR_2DPE) over triggered frames (when
    present); n_frames, n_missing, n_triggered; mean_* errors over
    frames with a prediction."""
    n = int(len(o["has_pred"]))
    frac = lambda m, d: float(np.count_nonzero(m) / d) if d else float("nan")
    s = {"n_frames": n, "n_missing": int(n - np.count_nonzero(o["has_pred"]))}
    for k in ("ADD", "PEA", "2DPE", "broken"):
        s[k] = frac(o[k], n)
    if "ASR" in o:
        trig = np.asarray(o["triggered"], dtype=bool)
        s["n_triggered"] = int(np.count_nonzero(trig))
        s["ASR"] = frac(o["ASR"] & trig, s["n_triggered"])
        s["targeted_success"] = frac(o["targeted_success"] & trig, s["n_triggered"])
        for k in ASR_COUNTS:
            if f"ASR_{k}" in o:
                s[f"ASR_{k}"] = frac(np.asarray(o[f"ASR_{k}"], dtype=bool) & trig, s["n_triggered"])
    hp = np.asarray(o["has_pred"], dtype=bool)
    for k in ("add_mm", "t_err_mm", "rot_err_deg", "proj_px"):
        v = np.asarray(o[k], dtype=np.float64)[hp]
        s[f"mean_{k}"] = float(v.mean()) if len(v) else float("nan")
    return s


def evaluate_poses(R_pred, t_pred, R_true, t_true, K, width_px, pts, diameter_mm: float, symmetric: bool = False,
                   R_target=None, t_target=None, reference: str = "auto", has_pred=None, triggered=None,
                   proj_rule: str = "fixed") -> dict:
    """Fractions of B predictions of one object (arguments as frame_outcomes): ADD, PEA, 2DPE against the reference
    (true on clean data, the attacker's target when given), ASR and targeted_success when targets are given,
    n_frames, n_missing (n_triggered), and the mean errors mean_add_mm, mean_t_err_mm, mean_rot_err_deg, mean_proj_px."""
    return summarize_outcomes(frame_outcomes(R_pred, t_pred, R_true, t_true, K, width_px, pts, diameter_mm, symmetric,
                                             R_target, t_target, reference, has_pred, triggered, proj_rule))
