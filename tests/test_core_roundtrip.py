"""core/pose.py and core/camera.py: each conversion and its inverse compose to the identity (float64, tight bounds)."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from posepoison.core import camera, pose

RNG = np.random.default_rng(11)
R = Rotation.random(6, random_state=5).as_matrix()
T_MM = RNG.uniform(-500, 1500, (6, 3))


def test_invert_T_undoes_make_T_and_split_T_takes_it_apart():
    for Ri, ti in zip(R, T_MM):
        T = pose.make_T(Ri, ti)
        assert np.allclose(pose.invert_T(T) @ T, np.eye(4), atol=1e-12)
        R2, t2 = pose.split_T(T)
        assert np.array_equal(R2, Ri) and np.array_equal(t2, ti)
        pts = RNG.uniform(-100, 100, (20, 3))
        assert np.allclose(pose.transform_points(pose.invert_T(T), pose.transform_points(T, pts)), pts, atol=1e-9)


def test_axis_angle_round_trips_and_rotations_are_rotations():
    for Ri in R:
        assert pose.is_rotation(Ri)
        assert np.allclose(pose.axis_angle_to_R(pose.R_to_axis_angle(Ri)), Ri, atol=1e-12)
    assert abs(pose.rotation_angle_deg(pose.rot_z(np.pi / 3), np.eye(3)) - 60.0) < 1e-9


def test_look_at_cv_looks_along_plus_z_with_y_down():
    T = pose.look_at_cv(np.array([0.5, -0.4, 0.8]), np.zeros(3))
    target_cam = pose.transform_points(pose.invert_T(T), np.zeros((1, 3)))[0]
    assert np.allclose(target_cam[:2], 0, atol=1e-12) and target_cam[2] > 0      # the target on the optical axis
    assert pose.transform_points(pose.invert_T(T), np.array([[0, 0, 1.0]]))[0, 1] < target_cam[1]  # world up = image up


def test_project_undoes_backproject_and_intrinsics_round_trip():
    intr = camera.Intrinsics.from_K(np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]]), 640, 480)
    assert camera.Intrinsics(**intr.to_dict()) == intr
    back = intr.scaled(2.0, 0.5).scaled(0.5, 2.0)  # pixel centres stay at integer coordinates both ways
    assert back.size == intr.size and np.allclose(back.K, intr.K, atol=1e-12)
    u, v = RNG.uniform(0, 640, 50), RNG.uniform(0, 480, 50)
    z = RNG.uniform(300, 2000, 50)
    uv = camera.project(intr.K, camera.backproject(intr.K, u, v, z))
    assert np.allclose(uv, np.stack([u, v], 1), atol=1e-9)
