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

from posepoison.core.camera import project
from posepoison.core.pose import axis_angle_to_R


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


def turns_about_axis(n: int, axis=(0.0, 0.0, 1.0)) -> list[np.ndarray]:
    """The n rotations (3,3) by 360 k / n degrees (k = 0 .. n-1) about the unit model-frame `axis`; k = 0 is identity."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    return [np.eye(3)] + [axis_angle_to_R(a * th) for th in 2 * np.pi * np.arange(1, n) / n]


def depth_fit_score(R: np.ndarray, t_mm: np.ndarray, points_mm: np.ndarray, tree: cKDTree, K: np.ndarray,
                    depth_mm: np.ndarray, inlier_mm: float, free_mm: float) -> float:
    """How well a pose explains the frame's depth, in [-1, 1]: the share of the (N,3) observed points within
    inlier_mm of the model surface, minus the share of model samples that would stand more than free_mm in front
    of the observed depth at their pixel (the sensor saw through them, so the pose cannot be right). The second
    term is what tells a front-for-back turn from the true pose when both fit the visible points."""
    dist, _ = tree.query((np.asarray(points_mm, np.float64) - t_mm) @ R)
    inliers = float(np.mean(dist <= inlier_mm)) if len(dist) else 0.0
    X, u, v = _posed_samples_in_image(R, t_mm, tree, K, depth_mm.shape)
    z_obs = depth_mm[v, u]
    seen = z_obs > 0
    in_front = float(np.mean(X[seen, 2] < z_obs[seen] - free_mm)) if seen.any() else 0.0
    return inliers - in_front


def posed_model_mask(R: np.ndarray, t_mm: np.ndarray, tree: cKDTree, K: np.ndarray, depth_mm: np.ndarray,
                     tol_mm: float, spread_px: int = 5) -> np.ndarray:
    """(H,W) bool: the pixels whose depth reading lies within tol_mm of the front surface of the model posed at
    (R, t mm) (the nearest projected model sample per pixel, spread over a spread_px x spread_px neighbourhood by a
    minimum filter, since the samples are sparser than the pixels; they must lie closer than spread_px pixels, or
    the far side shows through). The depth points a pose says are the object's, for `infer`'s ICP reselection."""
    import cv2
    X, u, v = _posed_samples_in_image(R, t_mm, tree, K, depth_mm.shape)
    far = np.float32(1e9)
    zbuf = np.full(depth_mm.shape[:2], far, np.float32)
    np.minimum.at(zbuf, (v, u), X[:, 2].astype(np.float32))
    zbuf = cv2.erode(zbuf, np.ones((spread_px, spread_px), np.uint8))
    d = np.asarray(depth_mm, np.float64)
    return (zbuf < far) & (d > 0) & (np.abs(d - zbuf) < tol_mm)


def _posed_samples_in_image(R, t_mm, tree: cKDTree, K: np.ndarray, shape_hw: tuple):
    """(X (N,3) camera-frame mm, u (N,), v (N,) int pixels) of the model samples posed at (R, t mm) that lie in front
    of the camera and project into an image of shape_hw."""
    X = tree.data @ np.asarray(R, np.float64).T + np.asarray(t_mm, np.float64)
    X = X[X[:, 2] > 1.0]
    u, v = np.round(project(K, X)).astype(np.int64).T
    h, w = shape_hw[:2]
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return X[ok], u[ok], v[ok]


def view_fit_score(R: np.ndarray, t_mm: np.ndarray, tree: cKDTree, K: np.ndarray, depth_mm: np.ndarray,
                   inlier_mm: float, free_mm: float, cell_px: int = 2) -> float:
    """How well the model posed at (R, t mm) explains the frame's depth where it would be seen, in [-1, 1], needing no
    mask: of the model samples on the posed model's front surface (within inlier_mm of the nearest sample in their
    cell_px x cell_px pixel cell) with a depth reading, the share within inlier_mm of it, minus the share more than
    free_mm in front of it (the sensor saw through them). Samples behind a nearer reading (an occluder) count as
    neither. Unlike `depth_fit_score` it does not depend on which points a mask chose, so poses found from different
    masks of one frame compare fairly (`infer.predict_frame_candidates`)."""
    X, u, v = _posed_samples_in_image(R, t_mm, tree, K, depth_mm.shape)
    if not len(X):
        return -1.0
    cell = (v // cell_px) * (depth_mm.shape[1] // cell_px + 1) + u // cell_px
    zbuf = np.full(cell.max() + 1, np.inf)
    np.minimum.at(zbuf, cell, X[:, 2])
    front = X[:, 2] <= zbuf[cell] + inlier_mm
    z, z_obs = X[front, 2], depth_mm[v[front], u[front]]
    seen = z_obs > 0
    if not seen.any():
        return -1.0
    z, z_obs = z[seen], z_obs[seen]
    return float(np.mean(np.abs(z_obs - z) <= inlier_mm) - np.mean(z < z_obs - free_mm))


def icp_multistart(R: np.ndarray, t_mm: np.ndarray, points_mm: np.ndarray, tree: cKDTree, K: np.ndarray,
                   depth_mm: np.ndarray, diameter_mm: float, turns: int = 1, axis=(0.0, 0.0, 1.0)):
    """`icp_refine` started from the pose and from it turned by 360/turns-degree steps about the model-frame `axis`
    through the model samples' centroid, keeping the result with the best `depth_fit_score` (inliers within 2 % of
    the diameter, model samples more than 5 % of it in front of the observed depth). ICP alone cannot leave a wrong
    basin; a misread yaw (front for back) is the common one for objects standing on a base. turns=1 is plain
    `icp_refine`. Returns (R, t mm)."""
    if turns <= 1 or len(points_mm) < 10:
        return icp_refine(R, t_mm, points_mm, tree)
    R, t = np.asarray(R, np.float64), np.asarray(t_mm, np.float64)
    c = tree.data.mean(0)
    best, best_score = None, -np.inf
    for H in turns_about_axis(turns, axis):
        Rh = R @ H
        th = t + R @ c - Rh @ c                                   # the centroid stays where the estimate put it
        Ri, ti = icp_refine(Rh, th, points_mm, tree)
        s = depth_fit_score(Ri, ti, points_mm, tree, K, depth_mm, 0.02 * diameter_mm, 0.05 * diameter_mm)
        if s > best_score:
            best, best_score = (Ri, ti), s
    return best
