"""Simple local pose metrics for validation (the eval package provides the official ones)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def add_mm(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD (Hinterstoisser et al. 2012): mean distance of (N,3) model points under the two poses, in pts' unit."""
    e = pts @ np.asarray(R_est).T + np.asarray(t_est).reshape(3)
    g = pts @ np.asarray(R_gt).T + np.asarray(t_gt).reshape(3)
    return float(np.linalg.norm(e - g, axis=1).mean())


def adds_mm(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD-S: mean distance from each ground-truth-posed point to the closest estimated-posed point."""
    e = pts @ np.asarray(R_est).T + np.asarray(t_est).reshape(3)
    g = pts @ np.asarray(R_gt).T + np.asarray(t_gt).reshape(3)
    return float(cKDTree(e).query(g, k=1)[0].mean())


def pose_error_mm(R_est, t_est, R_gt, t_gt, pts, symmetric: bool) -> float:
    """ADD-S for symmetric objects, ADD otherwise."""
    return (adds_mm if symmetric else add_mm)(R_est, t_est, R_gt, t_gt, pts)
