"""The support plane under a target in a real RGB-D frame (pure numpy): real depth back-projected in a ring around
the target's mask, a RANSAC plane refined by least squares on its inliers, the plane's frame for table_pose, and
how deep real depth points lie inside a placed object's convex hull.

Conventions: camera frame OpenCV (x right, y down, z forward), lengths in mm. A plane is n . p = d with the unit
normal n pointing to the camera's side (d < 0 for a plane in front of the camera), so "above the plane" means
n . p - d > 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from posepoison.core.camera import depth_to_points
from posepoison.core.pose import invert_T, transform_points

RING_INNER_MM = 10.0     # the ring starts this far outside the target's mask (its edge pixels mix target and table)
RING_OUTER_MM = 120.0    # ... and ends this far out: enough table beside the target for a trigger's footprint
INLIER_MM = 6.0          # RANSAC inlier distance: about the Kinect's depth noise at 1 m plus its quantisation
RANSAC_ITERS = 300
MIN_POINTS = 200         # fewer depth points around the target: no plane is fitted
MIN_INLIERS = 150


class NoSupportPlane(ValueError):
    """No plane could be fitted around the target; the message says how many pixels had depth."""


@dataclass(frozen=True)
class Plane:
    normal: np.ndarray    # (3,) unit normal, towards the camera
    offset_mm: float      # d in n . p = d (mm)
    inliers: int          # points within INLIER_MM of the refined plane
    residual_mm: float    # RMS distance of those inliers to the plane
    points: int           # depth points the fit saw

    def height_mm(self, p_mm: np.ndarray) -> np.ndarray:
        """Signed distances (N,) of points (N,3) in mm above the plane (positive on the camera's side)."""
        return np.asarray(p_mm, np.float64) @ self.normal - self.offset_mm

    def to_dict(self) -> dict:
        return {"normal": self.normal.tolist(), "offset_mm": self.offset_mm, "inliers": self.inliers,
                "residual_mm": self.residual_mm, "points": self.points}


def ring_mask(target_mask: np.ndarray, fx: float, z_mm: float, inner_mm: float = RING_INNER_MM,
              outer_mm: float = RING_OUTER_MM) -> np.ndarray:
    """(H,W) bool: pixels between inner_mm and outer_mm (at depth z_mm, focal length fx in px) outside the mask."""
    m = np.asarray(target_mask, np.uint8)
    grow = lambda mm: cv2.dilate(m, cv2.getStructuringElement(
        cv2.MORPH_ELLIPSE, (2 * max(int(round(fx * mm / z_mm)), 1) + 1,) * 2)).astype(bool)
    return grow(outer_mm) & ~grow(inner_mm)


def ring_points(K, depth_mm: np.ndarray, target_mask: np.ndarray, z_mm: float) -> np.ndarray:
    """(N,3) camera points in mm of the real depth (> 0) in the ring around the target's mask."""
    K = np.asarray(K, np.float64).reshape(3, 3)
    pts, _ = depth_to_points(K, depth_mm, ring_mask(target_mask, K[0, 0], z_mm))
    return pts


def _plane_through(p3: np.ndarray):
    """(unit normal (3,), d) of the plane through three points (3,3), or None when they are collinear."""
    n = np.cross(p3[1] - p3[0], p3[2] - p3[0])
    s = np.linalg.norm(n)
    if s < 1e-9:
        return None
    n = n / s
    return n, float(n @ p3[0])


def _least_squares(p: np.ndarray):
    """(unit normal, d) minimising the squared distances of points (N,3): the centroid and the smallest singular
    vector of the centred points."""
    c = p.mean(axis=0)
    n = np.linalg.svd(p - c, full_matrices=False)[2][-1]
    return n, float(n @ c)


def fit_plane(points_mm: np.ndarray, rng: np.random.Generator, inlier_mm: float = INLIER_MM,
              iters: int = RANSAC_ITERS) -> Plane:
    """Robust plane of (N,3) camera points in mm: RANSAC on triples (most inliers within inlier_mm), then least
    squares on the inliers, twice (the refined plane's inliers are refitted). NoSupportPlane when there are too few
    points or inliers. The normal is turned towards the camera (the origin)."""
    p = np.asarray(points_mm, np.float64).reshape(-1, 3)
    if len(p) < MIN_POINTS:
        raise NoSupportPlane(f"{len(p)} pixels with depth around the target (needs >= {MIN_POINTS})")
    best, best_n = None, -1
    for _ in range(iters):
        h = _plane_through(p[rng.choice(len(p), 3, replace=False)])
        if h is None:
            continue
        k = int((np.abs(p @ h[0] - h[1]) < inlier_mm).sum())
        if k > best_n:
            best, best_n = h, k
    if best is None:
        raise NoSupportPlane(f"{len(p)} pixels with depth around the target, all on one line")
    n, d = best
    for _ in range(2):
        inl = np.abs(p @ n - d) < inlier_mm
        if inl.sum() < 3:
            break
        n, d = _least_squares(p[inl])
    inl = np.abs(p @ n - d) < inlier_mm
    if inl.sum() < MIN_INLIERS:
        raise NoSupportPlane(f"{len(p)} pixels with depth around the target, only {int(inl.sum())} on one plane "
                             f"within {inlier_mm:g} mm (needs >= {MIN_INLIERS})")
    if d > 0:  # the camera (origin) lies on the side n points to
        n, d = -n, -d
    res = float(np.sqrt(np.mean((p[inl] @ n - d) ** 2)))
    return Plane(normal=n, offset_mm=d, inliers=int(inl.sum()), residual_mm=res, points=len(p))


def plane_frame_mm(plane: Plane, origin_near_mm: np.ndarray) -> np.ndarray:
    """(4,4) plane-to-camera transform in mm: z along the normal (up, to the camera's side), its origin the foot of
    origin_near_mm (3,) on the plane, x the camera's x axis projected on the plane (y when x is nearly normal)."""
    n = plane.normal
    o = np.asarray(origin_near_mm, np.float64) - plane.height_mm(np.asarray(origin_near_mm)[None])[0] * n
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = a - (a @ n) * n
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(n, x), n, o
    return T


def hull_halfspaces(vertices: np.ndarray) -> np.ndarray:
    """(F,4) outward facet planes [n, b] of the convex hull of (N,3) vertices: n . p + b <= 0 inside (b in the
    vertices' unit)."""
    from scipy.spatial import ConvexHull
    return ConvexHull(np.asarray(vertices, np.float64)).equations


def depth_inside_hull(halfspaces: np.ndarray, T_m2c: np.ndarray, points_c: np.ndarray) -> np.ndarray:
    """(N,) how deep camera points (N,3) lie inside a hull (model-frame halfspaces (F,4), posed by the (4,4)
    model-to-camera T in the same unit): the distance to the nearest facet plane, <= 0 outside (a signed distance,
    exact inside and a lower bound on the distance outside)."""
    p_m = transform_points(invert_T(T_m2c), np.asarray(points_c, np.float64).reshape(-1, 3))
    return -(p_m @ halfspaces[:, :3].T + halfspaces[:, 3]).max(axis=1)


def plane_depth_mm(plane: Plane, K, width: int, height: int) -> np.ndarray:
    """(H,W) depth z in mm at which each pixel centre's ray meets the plane; 0 where it never does (in front)."""
    K = np.asarray(K, np.float64).reshape(3, 3)
    v, u = np.mgrid[0:height, 0:width]
    nr = (plane.normal[0] * (u - K[0, 2]) / K[0, 0] + plane.normal[1] * (v - K[1, 2]) / K[1, 1] + plane.normal[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        z = plane.offset_mm / nr
    return np.where(np.isfinite(z) & (z > 0), z, 0.0)
