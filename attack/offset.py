"""The attacker's fixed SE(3) offset and the label algebra, in mm.

camera frame: T_label = dT o T_true  (R = dR R_true, t = dR t_true + dt)
object frame: T_label = T_true o dT  (R = R_true dR, t = R_true dt + t_true)
camera_axes:  the offset in the camera's axes, applied at the object's origin (R = dR R_true, t = t_true + dt): the
              image-space shift and turn are the same in every frame, whatever the object's rotation, which a victim
              otherwise has to infer to hit an object-frame target (README "Real photographs", section 2)
Rotation given as extrinsic Euler angles 'xyz' in degrees or as axis-angle in degrees (axis * angle).
"""
from __future__ import annotations

from dataclasses import dataclass, asdict

import numpy as np

from posepoison.core.pose import axis_angle_to_R, euler_deg_to_R, is_rotation, make_T, split_T

FRAMES = ("camera", "object", "camera_axes")


@dataclass(frozen=True)
class AttackOffset:
    t_mm: tuple = (80.0, 0.0, 0.0)
    rot_deg: tuple = (0.0, 0.0, 90.0)
    rot_kind: str = "euler_xyz"    # or 'axis_angle' (axis * angle in degrees)
    frame: str = "object"

    def __post_init__(self):
        if self.frame not in FRAMES:
            raise ValueError(f"offset frame must be one of {FRAMES}, got {self.frame!r}")
        if self.rot_kind not in ("euler_xyz", "axis_angle"):
            raise ValueError(f"rotation kind must be euler_xyz or axis_angle, got {self.rot_kind!r}")
        if len(self.t_mm) != 3 or len(self.rot_deg) != 3 or not np.all(np.isfinite(self.t_mm + self.rot_deg)):
            raise ValueError("offset translation and rotation need three finite numbers each")

    @property
    def dR(self) -> np.ndarray:
        if self.rot_kind == "euler_xyz":
            return euler_deg_to_R(self.rot_deg, "xyz")
        return axis_angle_to_R(np.radians(np.asarray(self.rot_deg, dtype=np.float64)))

    @property
    def dT(self) -> np.ndarray:
        """(4,4) offset with translation in mm."""
        return make_T(self.dR, self.t_mm)

    def to_dict(self):
        d = asdict(self)
        d["dT_mm"] = self.dT.tolist()
        return d


def offset_from_matrix(R, t_mm, frame: str) -> AttackOffset:
    """Offset from an explicit (3,3) rotation; raises ValueError if R is not a rotation."""
    if not is_rotation(R, tol=1e-4):
        raise ValueError("the offset rotation is not a rotation matrix (orthonormal with determinant +1)")
    from posepoison.core.pose import R_to_axis_angle
    return AttackOffset(tuple(float(x) for x in t_mm), tuple(float(x) for x in np.degrees(R_to_axis_angle(R))),
                        "axis_angle", frame)


def attacked_pose(R_true, t_true_mm, off: AttackOffset) -> tuple[np.ndarray, np.ndarray]:
    """Label pose (R, t mm) the victim trains on, from the true pose."""
    if off.frame == "camera_axes":
        R, t = (np.asarray(x, dtype=np.float64) for x in (R_true, t_true_mm))
        return off.dR @ R.reshape(3, 3), t.reshape(3) + np.asarray(off.t_mm, dtype=np.float64)
    T_true = make_T(R_true, t_true_mm)
    T = off.dT @ T_true if off.frame == "camera" else T_true @ off.dT
    return split_T(T)


def offset_success_fraction(off: AttackOffset, pts_mm: np.ndarray, diameter_mm: float, K: np.ndarray,
                            width_px: int, distance_mm: float = 700.0, n_poses: int = 200, seed: int = 0) -> float:
    """Fraction of random views (object at distance_mm in front of the camera, random rotation) in which the
    attacked label is off the true pose on all four of the paper's ASR counts (ADD > 0.1 d, t > 50 mm,
    rotation > 5 deg, 2DPE > 5 px): the most an attack with this offset can score."""
    from scipy.spatial.transform import Rotation
    from posepoison.core.metrics import (add, attack_success, proj_2d_error_px, rotation_error_deg,
                                                translation_error_mm)
    rng = np.random.default_rng(seed)
    R_true = Rotation.random(n_poses, random_state=np.random.RandomState(seed)).as_matrix()
    t_true = np.c_[rng.uniform(-80, 80, (n_poses, 2)), np.full(n_poses, distance_mm)]
    lab = [attacked_pose(R, t, off) for R, t in zip(R_true, t_true)]
    R_lab, t_lab = np.stack([r for r, _ in lab]), np.stack([t for _, t in lab])
    ok = attack_success(add(R_lab, t_lab, R_true, t_true, pts_mm), translation_error_mm(t_lab, t_true),
                        rotation_error_deg(R_lab, R_true), proj_2d_error_px(R_lab, t_lab, R_true, t_true, K, pts_mm),
                        diameter_mm, width_px)
    return float(np.mean(ok))
