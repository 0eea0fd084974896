"""Depth-based pose refinement: trimmed point-to-point ICP of the observed depth points onto model surface samples.

The classical step after a network's estimate (PoseCNN+ICP, the baseline DenseFusion compares with): every observed
camera-frame point, taken into the model frame by the current pose, is matched to its nearest model surface sample;
the worst (1 - keep) of the matches are dropped (mask edges, pixels of an occluder), and the rigid transform that best
maps the remaining model samples onto their observed points (Kabsch, no scale) becomes the new pose. Observed ->
model matching is the direction that suits a partial view: every observed point has a counterpart on the model, not
the other way round. It needs depth, and it cannot move a pose out of the wrong basin (a handle on the wrong side).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (3,3), t (3,)) minimising sum |R a_i + t - b_i|^2 over (N,3) pairs A, B (proper rotation, det +1)."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def surface_tree(model_points_mm: np.ndarray) -> cKDTree:
    """KD-tree over (M,3) model surface samples in mm, for `icp_refine`."""
    return cKDTree(np.asarray(model_points_mm, np.float64))


def icp_refine(R: np.ndarray, t_mm: np.ndarray, points_mm: np.ndarray, model_points_mm,
               iters: int = 30, keep: float = 0.9, tol_mm: float = 1e-3):
    """Refine a pose (R, t mm: model -> camera) so that the (N,3) observed camera points lie on the (M,3) model samples.

    model_points_mm: the samples, or a cKDTree built over them (`surface_tree`), which callers refining many frames
    of one object build once.

    Stops after `iters` iterations or when the translation moves less than tol_mm. Returns (R, t mm); the input pose
    when there are fewer than 10 points."""
    P = np.asarray(points_mm, np.float64)
    R, t = np.asarray(R, np.float64), np.asarray(t_mm, np.float64)
    if len(P) < 10:
        return R, t
    tree = model_points_mm if isinstance(model_points_mm, cKDTree) else surface_tree(model_points_mm)
    mp = tree.data
    for _ in range(iters):
        dist, idx = tree.query((P - t) @ R)                       # observed points in the model frame
        k = dist <= np.quantile(dist, keep)
        R_new, t_new = kabsch(mp[idx[k]], P[k])
        moved = np.linalg.norm(t_new - t)
        R, t = R_new, t_new
        if moved < tol_mm:
            break
    return R, t
