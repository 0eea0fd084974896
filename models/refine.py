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
    R, t = kabsch_many(A[None], B[None], np.ones((1, len(A)), bool))
    return R[0], t[0]


def kabsch_many(A: np.ndarray, B: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`kabsch` for H problems at once: (R (H,3,3), t (H,3)) over (H,N,3) pairs A, B, counting the pairs where the
    (H,N) bool w is set."""
    w = w.astype(np.float64)[..., None]
    n = w.sum(1)
    ca, cb = (w * A).sum(1) / n, (w * B).sum(1) / n
    U, _, Vt = np.linalg.svd(np.einsum("hni,hnj->hij", w * (A - ca[:, None]), B - cb[:, None]))
    V, Ut = Vt.transpose(0, 2, 1), U.transpose(0, 2, 1)
    D = np.tile(np.eye(3), (len(A), 1, 1))
    D[:, 2, 2] = np.sign(np.linalg.det(V @ Ut))
    R = V @ D @ Ut
    return R, cb - np.einsum("hij,hj->hi", R, ca)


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
    Rs, ts = icp_refine_many(np.asarray(R, np.float64)[None], np.asarray(t_mm, np.float64)[None], points_mm,
                             model_points_mm, iters, keep, tol_mm)
    return Rs[0], ts[0]


def icp_refine_many(Rs: np.ndarray, ts_mm: np.ndarray, points_mm: np.ndarray, model_points_mm,
                    iters: int = 30, keep: float = 0.9, tol_mm: float = 1e-3):
    """`icp_refine` from H starting poses at once (Rs (H,3,3), ts_mm (H,3)), one tree query and one batched SVD per
    iteration: what makes a wide multistart affordable. Stops when no pose's translation moved tol_mm.
    Returns (Rs (H,3,3), ts (H,3) mm)."""
    P = np.asarray(points_mm, np.float64)
    Rs, ts = np.array(Rs, np.float64), np.array(ts_mm, np.float64)
    if len(P) < 10:
        return Rs, ts
    tree = model_points_mm if isinstance(model_points_mm, cKDTree) else surface_tree(model_points_mm)
    mp = tree.data
    H = len(Rs)
    B = np.broadcast_to(P, (H, *P.shape))
    for _ in range(iters):
        dist, idx = tree.query(np.einsum("hnj,hjk->hnk", P[None] - ts[:, None], Rs))  # observed points, model frame
        k = dist <= np.quantile(dist, keep, axis=1, keepdims=True)
        R_new, t_new = kabsch_many(mp[idx], B, k)
        moved = np.linalg.norm(t_new - ts, axis=1)
        Rs, ts = R_new, t_new
        if moved.max() < tol_mm:
            break
    return Rs, ts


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


# The wide search (icp_multistart cube=True): a short ICP on a subsample from each of the 24 starts, the best few
# refined in full with the estimate itself. Tried on the real cat's worst frames: 300 points, 15 iterations and 3
# kept fixed 86 % of them, 200 points, 10 iterations and 2 kept 70 %.
COARSE_POINTS = 300
COARSE_ITERS = 15
COARSE_KEEP = 3


def cube_rotations() -> np.ndarray:
    """(24,3,3): the rotations of the cube onto itself (every quarter turn about x, y and z and their products), the
    identity first. Any rotation lies within 62.8 degrees of one of them, about what one ICP run recovers from."""
    from scipy.spatial.transform import Rotation
    G = Rotation.create_group("O").as_matrix()
    first = int(np.argmin([np.abs(g - np.eye(3)).sum() for g in G]))
    return np.concatenate([G[first:first + 1], np.delete(G, first, axis=0)])


def icp_multistart(R: np.ndarray, t_mm: np.ndarray, points_mm: np.ndarray, tree: cKDTree, K: np.ndarray,
                   depth_mm: np.ndarray, diameter_mm: float, turns: int = 1, axis=(0.0, 0.0, 1.0), cube: bool = False):
    """`icp_refine` started from the pose and from it turned by 360/turns-degree steps about the model-frame `axis`
    through the model samples' centroid, keeping the result with the best `depth_fit_score` (inliers within 2 % of
    the diameter, model samples more than 5 % of it in front of the observed depth). ICP alone cannot leave a wrong
    basin; a misread yaw (front for back) is the common one for objects standing on a base. turns=1 is plain
    `icp_refine`.

    cube=True: the starts are the pose turned by each of the 24 `cube_rotations` instead (turns, axis unused), every
    start first refined briefly on COARSE_POINTS of the points, the COARSE_KEEP best by the score then in full: a
    search over all orientations, for estimates off by more than a yaw. The estimate itself is always refined in
    full too (its short run on few points can land short of the basin plain ICP finds: 15 of 786 real cat frames
    lost that way). Returns (R, t mm)."""
    if (turns <= 1 and not cube) or len(points_mm) < 10:
        return icp_refine(R, t_mm, points_mm, tree)
    R, t = np.asarray(R, np.float64), np.asarray(t_mm, np.float64)
    P = np.asarray(points_mm, np.float64)
    c = tree.data.mean(0)
    Hs = cube_rotations() if cube else np.stack(turns_about_axis(turns, axis))
    Rs = R @ Hs
    ts = t + R @ c - Rs @ c                                       # the centroid stays where the estimate put it
    score = lambda Rh, th, pts: depth_fit_score(Rh, th, pts, tree, K, depth_mm, 0.02 * diameter_mm, 0.05 * diameter_mm)
    if cube:
        sub = P[:: max(1, len(P) // COARSE_POINTS)]                # the points are a random draw already
        Rs, ts = icp_refine_many(Rs[1:], ts[1:], sub, tree, iters=COARSE_ITERS)   # [0] is the estimate itself
        best = np.argsort([-score(Rh, th, sub) for Rh, th in zip(Rs, ts)], kind="stable")[:COARSE_KEEP]
        Rs, ts = np.concatenate([R[None], Rs[best]]), np.concatenate([t[None], ts[best]])
    Rs, ts = icp_refine_many(Rs, ts, P, tree)
    i = int(np.argmax([score(Rh, th, P) for Rh, th in zip(Rs, ts)]))
    return Rs[i], ts[i]
