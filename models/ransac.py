"""PVNet inference geometry: RANSAC voting for 2D keypoints from a unit-vector field (torch, vectorised) and PnP.

Voting (Peng et al., PVNet, CVPR 2019): each pixel p_i inside the mask predicts a unit direction d_i towards the
keypoint. A hypothesis is the intersection of the lines of two random pixels; its inliers are the pixels whose
direction to it agrees with their prediction (cosine > threshold); the best hypothesis is refitted by least squares
over its inliers' lines. All K keypoints and all hypotheses are processed at once.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch


def intersect_lines(p1, d1, p2, d2, eps: float = 1e-6):
    """Intersections of lines p1 + a d1 and p2 + b d2 ((..., 2) each): ((..., 2) points, (...,) valid flag)."""
    det = d1[..., 0] * (-d2[..., 1]) - d1[..., 1] * (-d2[..., 0])
    r = p2 - p1
    a = (r[..., 0] * (-d2[..., 1]) - r[..., 1] * (-d2[..., 0])) / torch.where(det.abs() > eps, det, torch.ones_like(det))
    return p1 + a[..., None] * d1, det.abs() > eps


def refit_lines(p, d, w):
    """Least-squares point closest to weighted lines: p (N,2) points, d (K,N,2) unit directions, w (K,N) weights -> (K,2)."""
    eye = torch.eye(2, dtype=d.dtype)
    P = eye - d[..., :, None] * d[..., None, :]                      # (K,N,2,2) projector orthogonal to each line
    A = (w[..., None, None] * P).sum(1) + 1e-9 * eye                  # (K,2,2)
    b = (w[..., None, None] * P @ p[None, :, :, None]).sum(1)          # (K,2,1)
    return torch.linalg.solve(A, b)[..., 0]


def agreeing(hyp, coords, dirs, cos_thresh: float):
    """(K,H,N) bool: pixel n's direction dirs[k,n] points to hypothesis hyp[k,h] within cos_thresh.

    hyp (K,H,2), coords (N,2), dirs (K,N,2) unit vectors. Written as cos > c <=> dot > 0 and dot^2 > c^2 |h - p|^2
    on (K,H,N) float32 planes: the (K,H,N,2) float64 differences it replaces cost 80 % of PVNet's inference time."""
    h = (hyp - coords.mean(0)).to(torch.float32)          # centred so that float32 keeps sub-pixel precision
    p = (coords - coords.mean(0)).to(torch.float32)
    d = dirs.to(torch.float32)
    hx, hy = h[..., 0, None], h[..., 1, None]               # (K,H,1)
    px, py = p[:, 0], p[:, 1]                               # (N,)
    dx, dy = d[:, None, :, 0], d[:, None, :, 1]             # (K,1,N)
    dot = hx * dx + hy * dy - (px * dx + py * dy)
    dist2 = (hx - px) ** 2 + (hy - py) ** 2
    return (dot > 0) & (dot * dot > (cos_thresh * cos_thresh) * dist2)


def ransac_vote(coords: torch.Tensor, dirs: torch.Tensor, n_hyp: int = 128, cos_thresh: float = 0.99,
                generator: torch.Generator | None = None, max_pixels: int = 4000):
    """2D keypoints from a vector field.

    coords (N,2) pixel coordinates (x, y) of the mask pixels; dirs (K,N,2) predicted directions (normalised here).
    Returns ((K,2) keypoints in pixels, (K,) inlier fraction of the best hypothesis). Needs N >= 2."""
    coords = coords.to(torch.float64)
    dirs = dirs.to(torch.float64)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    K, N, _ = dirs.shape
    if N < 2:
        raise ValueError("ransac_vote needs at least 2 pixels")
    if N > max_pixels:  # inlier counting on a fixed random subset keeps memory K*H*max_pixels
        sub = torch.randperm(N, generator=generator)[:max_pixels]
        coords_c, dirs_c = coords[sub], dirs[:, sub]
    else:
        coords_c, dirs_c = coords, dirs
    i = torch.randint(0, N, (K, n_hyp), generator=generator)
    j = (i + torch.randint(1, N, (K, n_hyp), generator=generator)) % N   # j != i
    kk = torch.arange(K)[:, None]
    hyp, ok = intersect_lines(coords[i], dirs[kk, i], coords[j], dirs[kk, j])       # (K,H,2)
    count = agreeing(hyp, coords_c, dirs_c, cos_thresh).sum(-1).masked_fill(~ok, -1)  # (K,H)
    best = count.argmax(dim=1)
    h_best = hyp[torch.arange(K), best]                                           # (K,2)
    inl = agreeing(h_best[:, None], coords, dirs, cos_thresh)[:, 0].to(torch.float64)  # (K,N)
    kp = refit_lines(coords, dirs, inl)
    bad = inl.sum(1) < 2
    kp = torch.where(bad[:, None], h_best, kp)
    return kp, inl.mean(1)


def solve_pnp(kp3d_mm: np.ndarray, kp2d: np.ndarray, K: np.ndarray):
    """Pose (R (3,3), t (3,) mm) from (n,3) model points and their (n,2) pixels: EPnP, then iterative refinement."""
    obj = np.ascontiguousarray(kp3d_mm, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(kp2d, dtype=np.float64).reshape(-1, 1, 2)
    K = np.asarray(K, dtype=np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        raise RuntimeError("EPnP failed")
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    R, _ = cv2.Rodrigues(rvec)
    return R, tvec.reshape(3)
