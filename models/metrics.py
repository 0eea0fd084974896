"""Validation pose error for training: the evaluation package's ADD / ADD-S for one pose."""
from __future__ import annotations

from posepoison.core.metrics import add, adds


def pose_error_mm(R_est, t_est, R_gt, t_gt, pts, symmetric: bool) -> float:
    """ADD-S for symmetric objects, ADD otherwise, in pts' unit (mm)."""
    return float((adds if symmetric else add)(R_est, t_est, R_gt, t_gt, pts)[0])
