"""Rigid transforms as 4x4 numpy matrices (float64): composition, inversion, rotation parametrisations.

Conventions: T_a2b maps points in frame a to frame b (p_b = T_a2b @ p_a). Rotations act on column vectors.
Euler angles are extrinsic about fixed axes in the given order ('xyz': first x, then y, then z), in degrees,
as scipy's lower-case convention. Axis-angle is a 3-vector whose direction is the axis and whose norm is the angle.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R, t) -> np.ndarray:
    """(3,3) rotation and (3,) translation to a (4,4) transform."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def split_T(T):
    """(4,4) transform to ((3,3) R, (3,) t)."""
    T = np.asarray(T, dtype=np.float64)
    return T[:3, :3].copy(), T[:3, 3].copy()


def invert_T(T) -> np.ndarray:
    """Inverse of a rigid (4,4) transform, exact for orthonormal R."""
    R, t = split_T(T)
    return make_T(R.T, -R.T @ t)


def transform_points(T, pts) -> np.ndarray:
    """Apply a (4,4) transform to (N,3) points."""
    T = np.asarray(T, dtype=np.float64)
    pts = np.asarray(pts, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


def is_rotation(R, tol: float = 1e-6) -> bool:
    """True if R is a (3,3) proper rotation (orthonormal, det +1) within tol."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.abs(R @ R.T - np.eye(3)).max() < tol and abs(np.linalg.det(R) - 1.0) < tol)


def axis_angle_to_R(rotvec_rad) -> np.ndarray:
    """Axis-angle (3,) in radians to (3,3)."""
    return Rotation.from_rotvec(np.asarray(rotvec_rad, dtype=np.float64)).as_matrix()


def R_to_axis_angle(R) -> np.ndarray:
    """(3,3) to axis-angle (3,) in radians."""
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def euler_deg_to_R(angles_deg, order: str = "xyz") -> np.ndarray:
    """Extrinsic Euler angles in degrees (rotate about fixed x, then y, then z for 'xyz') to (3,3)."""
    return Rotation.from_euler(order, np.asarray(angles_deg, dtype=np.float64), degrees=True).as_matrix()


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def rotation_angle_deg(R_a, R_b) -> float:
    """Geodesic angle between two rotations in degrees (acos argument clamped)."""
    c = (np.trace(np.asarray(R_a) @ np.asarray(R_b).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def look_at_cv(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world (4,4) at `eye` looking at `target`: x right, y down, z forward.

    `up` is the world direction that appears upward in the image; it must not be parallel to the view axis.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    n = np.linalg.norm(x)
    if n < 1e-9:
        raise ValueError("look_at_cv: up vector is parallel to the viewing direction")
    x /= n
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)


def rest_on_plane(R_model2w: np.ndarray, vertices_m: np.ndarray, xy: np.ndarray, z_plane: float) -> np.ndarray:
    """(4,4) pose with rotation R whose lowest vertex touches z = z_plane and whose bbox centre is above xy."""
    v = vertices_m @ R_model2w.T
    lo, hi = v.min(axis=0), v.max(axis=0)
    c = (lo + hi) / 2
    t = np.array([xy[0] - c[0], xy[1] - c[1], z_plane - lo[2]])
    return make_T(R_model2w, t)
