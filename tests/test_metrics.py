"""posepoison.core.metrics: errors against closed-form values and against per-sample reference implementations."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posepoison.core import metrics as M
from posepoison.core.camera import project
from posepoison.core.pose import axis_angle_to_R, make_T, rot_x, rot_y, rot_z, transform_points

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def random_poses(rng, B, t_centre=(0.0, 0.0, 800.0), t_spread=50.0):
    R = Rotation.random(B, random_state=rng.integers(1 << 31)).as_matrix()
    t = np.asarray(t_centre) + rng.uniform(-t_spread, t_spread, size=(B, 3))
    return R, t


def box_points(rng, n=300, half=(40.0, 30.0, 20.0)):
    return rng.uniform(-1.0, 1.0, size=(n, 3)) * np.asarray(half)


def cylinder_points(radius=30.0, height=80.0, n_theta=72, n_z=9):
    """Points on a cylinder about the model z axis, n_theta evenly spaced angles per ring."""
    th = np.arange(n_theta) * 2 * np.pi / n_theta
    z = np.linspace(-height / 2, height / 2, n_z)
    th, z = np.meshgrid(th, z)
    return np.stack([radius * np.cos(th), radius * np.sin(th), z], axis=-1).reshape(-1, 3)


# ----------------------------------------------------------------------------------------- per-sample references
def ref_add(Re, te, Rg, tg, pts):
    return np.mean([np.linalg.norm((Re @ x + te) - (Rg @ x + tg)) for x in pts])


def ref_adds(Re, te, Rg, tg, pts):
    pe = transform_points(make_T(Re, te), pts)
    pg = transform_points(make_T(Rg, tg), pts)
    d = np.linalg.norm(pe[:, None, :] - pg[None, :, :], axis=2)   # all pairs, brute force
    return d.min(axis=0).mean()   # over the gt points, the nearest est point (bop_toolkit adi)


def ref_rot_deg(Re, Rg):
    c = (np.trace(Re @ Rg.T) - 1.0) / 2.0
    return np.degrees(np.arccos(min(1.0, max(-1.0, c))))


def ref_proj(Re, te, Rg, tg, K_, pts):
    ue = project(K_, transform_points(make_T(Re, te), pts))
    ug = project(K_, transform_points(make_T(Rg, tg), pts))
    return np.mean(np.linalg.norm(ue - ug, axis=1))


# ----------------------------------------------------------------------------------------- closed-form values
def test_identity_pose_gives_zero_errors():
    rng = np.random.default_rng(0)
    pts = box_points(rng)
    R, t = random_poses(rng, 5)
    assert np.allclose(M.add(R, t, R, t, pts), 0.0, atol=1e-9)
    assert np.allclose(M.adds(R, t, R, t, pts), 0.0, atol=1e-9)
    assert np.allclose(M.rotation_error_deg(R, R), 0.0, atol=1e-5)   # acos near 1 loses half the digits
    assert np.allclose(M.translation_error_mm(t, t), 0.0)
    assert np.allclose(M.proj_2d_error_px(R, t, R, t, K, pts), 0.0, atol=1e-9)


def test_known_translation_gives_its_length():
    rng = np.random.default_rng(1)
    pts = box_points(rng)
    R, t = random_poses(rng, 4)
    shift = np.array([3.0, 4.0, 12.0])   # |shift| = 13 mm
    assert np.allclose(M.add(R, t + shift, R, t, pts), 13.0)
    assert np.allclose(M.translation_error_mm(t + shift, t), 13.0)
    assert np.allclose(M.rotation_error_deg(R, R), 0.0, atol=1e-5)
    assert np.all(M.adds(R, t + shift, R, t, pts) <= 13.0 + 1e-9)


@pytest.mark.parametrize("theta_deg", [0.5, 5.0, 30.0, 90.0, 179.0, 180.0])
def test_rotation_about_an_axis_gives_its_angle(theta_deg):
    rng = np.random.default_rng(2)
    R_gt, _ = random_poses(rng, 3)
    th = np.radians(theta_deg)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    for R_delta in (rot_x(th), rot_y(th), rot_z(th), axis_angle_to_R(axis * th)):
        R_est = R_delta[None] @ R_gt
        assert np.allclose(M.rotation_error_deg(R_est, R_gt), theta_deg, atol=1e-5)
        assert np.allclose(M.rotation_error_deg(R_gt, R_est), theta_deg, atol=1e-5)


def test_rotation_error_clamps_round_off():
    R = np.eye(3)[None] * (1 + 1e-9)   # trace just above 3: acos argument > 1 without the clamp
    e = M.rotation_error_deg(R, np.eye(3)[None])
    assert np.isfinite(e).all() and e[0] == 0.0
    R180 = rot_z(np.pi)[None] * (1 + 1e-9)
    assert M.rotation_error_deg(R180, np.eye(3)[None] * (1 + 1e-9))[0] == pytest.approx(180.0)


def test_adds_never_exceeds_add():
    rng = np.random.default_rng(3)
    pts = box_points(rng, 400)
    Re, te = random_poses(rng, 50)
    Rg, tg = random_poses(rng, 50)
    a, s = M.add(Re, te, Rg, tg, pts), M.adds(Re, te, Rg, tg, pts)
    assert np.all(s <= a + 1e-9)
    assert np.all(s < a)   # random poses of an asymmetric box: strictly smaller


def test_symmetric_object_rotated_about_its_axis():
    pts = cylinder_points(n_theta=72)
    rng = np.random.default_rng(4)
    Rg, tg = random_poses(rng, 3)
    # a multiple of the angular sampling step maps the point set onto itself: ADD-S is zero up to round-off
    step = 2 * np.pi / 72
    for k in (5, 17, 36):
        Re = Rg @ rot_z(k * step)
        adds = M.adds(Re, tg, Rg, tg, pts)
        add = M.add(Re, tg, Rg, tg, pts)
        chord = 2 * 30.0 * np.sin(k * step / 2)     # every point moves along a chord of the 30 mm circle
        assert np.allclose(adds, 0.0, atol=1e-6)
        assert np.allclose(add, chord, rtol=1e-9)
        assert np.all(add > 5.0)
    # an angle between samples: ADD-S bounded by half the spacing between neighbouring points on the circle
    Re = Rg @ rot_z(2.5 * step)
    assert np.all(M.adds(Re, tg, Rg, tg, pts) <= 30.0 * step / 2 + 1e-6)
    assert np.all(M.add(Re, tg, Rg, tg, pts) > 5.0)


def test_2d_error_of_a_shift_along_image_x():
    # a planar object facing the camera at depth Z: a shift of dx mm along camera x moves every pixel by fx dx / Z
    g = np.linspace(-40, 40, 9)
    pts = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    pts = np.hstack([pts, np.zeros((len(pts), 1))])
    Z, dx = 800.0, 8.0
    R = np.eye(3)[None]
    t = np.array([[0.0, 0.0, Z]])
    e = M.proj_2d_error_px(R, t + [dx, 0, 0], R, t, K, pts)
    assert e[0] == pytest.approx(600.0 * dx / Z, rel=1e-12)   # 6 px
    # a pure shift along the optical axis scales about the principal point instead: not a constant shift
    assert M.proj_2d_error_px(R, t + [0, 0, 10.0], R, t, K, pts)[0] > 0


def test_2d_error_behind_the_camera_is_inf():
    pts = box_points(np.random.default_rng(5))
    R = np.eye(3)[None]
    e = M.proj_2d_error_px(R, [[0, 0, -500.0]], R, [[0, 0, 800.0]], K, pts)
    assert np.isinf(e[0])
    assert not M.proj_correct(e, 640)[0]


# ----------------------------------------------------------------------------------------- batched = per-sample
def test_batched_functions_equal_per_sample_reference():
    rng = np.random.default_rng(6)
    pts = box_points(rng, 120)
    B = 20
    Re, te = random_poses(rng, B)
    Rg, tg = random_poses(rng, B)
    Ks = np.stack([K * [[rng.uniform(0.8, 1.2)], [rng.uniform(0.8, 1.2)], [1.0]] for _ in range(B)])
    Ks[:, 2] = [0, 0, 1]
    assert np.allclose(M.add(Re, te, Rg, tg, pts), [ref_add(*a, pts) for a in zip(Re, te, Rg, tg)], rtol=1e-12)
    assert np.allclose(M.adds(Re, te, Rg, tg, pts), [ref_adds(*a, pts) for a in zip(Re, te, Rg, tg)], rtol=1e-12)
    assert np.allclose(M.rotation_error_deg(Re, Rg), [ref_rot_deg(a, b) for a, b in zip(Re, Rg)], atol=1e-9)
    assert np.allclose(M.translation_error_mm(te, tg), [np.linalg.norm(a - b) for a, b in zip(te, tg)])
    assert np.allclose(M.proj_2d_error_px(Re, te, Rg, tg, Ks, pts),
                       [ref_proj(*a, k, pts) for *a, k in zip(Re, te, Rg, tg, Ks)], rtol=1e-12)
    # one K for all equals the same K repeated
    assert np.allclose(M.proj_2d_error_px(Re, te, Rg, tg, K, pts),
                       M.proj_2d_error_px(Re, te, Rg, tg, np.repeat(K[None], B, axis=0), pts))


def test_blocking_does_not_change_results(monkeypatch):
    rng = np.random.default_rng(7)
    pts = box_points(rng, 50)
    Re, te = random_poses(rng, 13)
    Rg, tg = random_poses(rng, 13)
    full = [f(Re, te, Rg, tg, pts) for f in (M.add, M.adds)] + [M.proj_2d_error_px(Re, te, Rg, tg, K, pts)]
    monkeypatch.setattr(M, "_CHUNK_POINTS", 120)   # blocks of 2 poses, the last one of 1
    blocked = [f(Re, te, Rg, tg, pts) for f in (M.add, M.adds)] + [M.proj_2d_error_px(Re, te, Rg, tg, K, pts)]
    for a, b in zip(full, blocked):
        assert np.array_equal(a, b)


def test_single_pose_is_a_batch_of_one_and_bad_shapes_are_refused():
    rng = np.random.default_rng(8)
    pts = box_points(rng)
    R, t = random_poses(rng, 1)
    assert M.add(R[0], t[0] + [0, 0, 5], R[0], t[0], pts).shape == (1,)
    with pytest.raises(ValueError, match="R_est must have shape"):
        M.add(np.eye(4), t, R, t, pts)
    with pytest.raises(ValueError, match="differ in length"):
        M.add(np.repeat(R, 2, axis=0), np.repeat(t, 2, axis=0), R, t, pts)
    with pytest.raises(ValueError, match="pts must have shape"):
        M.adds(R, t, R, t, pts[:, :2])
    with pytest.raises(ValueError, match="K must have shape"):
        M.proj_2d_error_px(R, t, R, t, np.eye(2), pts)


# ----------------------------------------------------------------------------------------- thresholds
def test_thresholds_follow_the_paper():
    assert M.add_threshold_mm(154.5) == pytest.approx(15.45)
    assert M.proj_threshold_px(640) == M.proj_threshold_px(224) == pytest.approx(5.0)
    assert M.proj_threshold_px(640, "scaled") == pytest.approx(5.0)
    assert M.proj_threshold_px(224, "scaled") == pytest.approx(1.75)
    thr = M.add_threshold_mm(154.5)
    assert M.add_correct([thr - 1e-9, thr, thr + 1e-9], 154.5).tolist() == [True, False, False]   # strict <
    assert M.pea_correct([49.9, 50.0, 10.0, 10.0], [1.0, 1.0, 4.9, 5.0]).tolist() == [True, False, True, False]
    assert M.proj_correct([4.9, 5.0, 1.7, 1.8], [640, 640, 224, 224], "scaled").tolist() == [True, False, True, False]
    assert M.proj_correct([4.9, 5.0, 1.7, 1.8], [640, 640, 224, 224]).tolist() == [True, False, True, True]
    # ASR needs all four counts wrong at once
    assert M.attack_success([20, 20, 10, 20, 20], [60, 60, 60, 40, 60], [10, 10, 10, 10, 4], [6, 4, 6, 6, 6],
                            154.5, 640).tolist() == [True, False, False, False, False]


# ----------------------------------------------------------------------------------------- ASR and evaluate_poses
def _attack_setup():
    pts = box_points(np.random.default_rng(9), 300, half=(50.0, 40.0, 30.0))
    diameter = 2 * np.linalg.norm([50.0, 40.0, 30.0])
    R_true = np.eye(3)[None]
    t_true = np.array([[10.0, -20.0, 800.0]])
    R_tgt = rot_y(np.radians(60.0))[None]
    t_tgt = t_true + [120.0, 0.0, -50.0]
    return pts, diameter, R_true, t_true, R_tgt, t_tgt


def test_asr_on_constructed_predictions():
    pts, d, R_true, t_true, R_tgt, t_tgt = _attack_setup()
    kw = dict(K=K, width_px=640, pts=pts, diameter_mm=d, R_target=R_tgt, t_target=t_tgt)
    at_true = M.frame_outcomes(R_true, t_true, R_true, t_true, **kw)
    assert not at_true["ASR"][0] and not at_true["targeted_success"][0]
    at_target = M.frame_outcomes(R_tgt, t_tgt, R_true, t_true, **kw)
    assert at_target["ASR"][0] and at_target["targeted_success"][0]
    assert at_target["ADD"][0] and at_target["PEA"][0] and at_target["2DPE"][0]   # against the target (-P)
    off_3cm = M.frame_outcomes(R_tgt, t_true + [30.0, 0, 0], R_true, t_true, **kw)
    assert not off_3cm["ASR"][0]           # t error 30 mm < 50 mm: the pose is not broken on every count
    only_t = M.frame_outcomes(R_true, t_true + [200.0, 0, 0], R_true, t_true, **kw)
    assert not only_t["ASR"][0]            # rotation exact: not an ASR success even far away


def test_asr_counts_say_which_count_holds_it_back():
    """ASR_ADD / _t / _rot / _2DPE: the share of triggered frames wrong against the true pose on each count; a
    pose turned like the target but moved only 30 mm fails ASR on the translation count alone."""
    pts, d, R_true, t_true, R_tgt, t_tgt = _attack_setup()
    R_pred = np.stack([R_tgt[0], R_tgt[0], R_true[0], R_tgt[0]])
    t_pred = np.stack([t_tgt[0], t_true[0] + [30.0, 0, 0], t_true[0], t_tgt[0]])
    rep = lambda a: np.repeat(a, 4, 0)
    s = M.evaluate_poses(R_pred, t_pred, rep(R_true), rep(t_true), K, 640, pts, d, R_target=rep(R_tgt),
                         t_target=rep(t_tgt), has_pred=np.array([True, True, True, False]))
    # frame 0 at the target: all four wrong; frame 1: all but t; frame 2 at the true pose: none; frame 3: no pose
    assert (s["ASR_ADD"], s["ASR_t"], s["ASR_rot"], s["ASR_2DPE"]) == (0.5, 0.25, 0.5, 0.5)
    assert s["ASR"] == 0.25 == min(s[f"ASR_{k}"] for k in M.ASR_COUNTS)
    clean = M.evaluate_poses(R_pred, t_pred, rep(R_true), rep(t_true), K, 640, pts, d)
    assert not any(f"ASR_{k}" in clean for k in M.ASR_COUNTS)   # no targets, no ASR


def test_evaluate_poses_fractions_and_reference():
    pts, d, R_true, t_true, R_tgt, t_tgt = _attack_setup()
    B = 4
    Rt, tt = np.repeat(R_true, B, 0), np.repeat(t_true, B, 0)
    Ra, ta = np.repeat(R_tgt, B, 0), np.repeat(t_tgt, B, 0)
    # frame 0 and 1 at the target, frame 2 at the true pose, frame 3 has no prediction
    R_pred = np.stack([R_tgt[0], R_tgt[0], R_true[0], np.eye(3)])
    t_pred = np.stack([t_tgt[0], t_tgt[0], t_true[0], np.zeros(3)])
    has = np.array([True, True, True, False])
    s = M.evaluate_poses(R_pred, t_pred, Rt, tt, K, 640, pts, d, R_target=Ra, t_target=ta, has_pred=has)
    assert s["n_frames"] == 4 and s["n_missing"] == 1 and s["n_triggered"] == 4
    assert s["ADD"] == s["PEA"] == s["2DPE"] == s["ASR"] == s["targeted_success"] == 0.5
    assert s["mean_t_err_mm"] == pytest.approx(np.linalg.norm([120.0, 0, -50.0]) / 3)   # over predicted frames
    s_true = M.evaluate_poses(R_pred, t_pred, Rt, tt, K, 640, pts, d, R_target=Ra, t_target=ta, has_pred=has,
                              reference="true")
    assert s_true["ADD"] == s_true["PEA"] == 0.25 and s_true["ASR"] == 0.5
    # ASR and targeted_success count triggered frames only
    s_trig = M.evaluate_poses(R_pred, t_pred, Rt, tt, K, 640, pts, d, R_target=Ra, t_target=ta, has_pred=has,
                              triggered=[True, False, True, False])
    assert s_trig["n_triggered"] == 2 and s_trig["ASR"] == 0.5 and s_trig["targeted_success"] == 0.5
    # broken: ASR's rule on every frame, triggered or not, and on a clean split without targets too
    assert s_trig["broken"] == 0.5
    clean = M.evaluate_poses(R_pred, t_pred, Rt, tt, K, 640, pts, d, has_pred=has)
    assert clean["ADD"] == 0.25 and "ASR" not in clean and clean["broken"] == 0.5
    with pytest.raises(ValueError, match="reference 'attack' needs"):
        M.evaluate_poses(R_pred, t_pred, Rt, tt, K, 640, pts, d, reference="attack")


def test_symmetric_flag_selects_adds():
    pts = cylinder_points()
    d = float(np.hypot(60.0, 80.0))
    R_gt, t_gt = np.eye(3)[None], np.array([[0.0, 0.0, 700.0]])
    R_est = rot_z(np.radians(90.0))[None]   # a quarter turn about the symmetry axis: 18 samples of 5 deg
    asym = M.evaluate_poses(R_est, t_gt, R_gt, t_gt, K, 640, pts, d, symmetric=False)
    sym = M.evaluate_poses(R_est, t_gt, R_gt, t_gt, K, 640, pts, d, symmetric=True)
    assert asym["ADD"] == 0.0 and sym["ADD"] == 1.0
    assert sym["mean_add_mm"] < 1e-6 and asym["mean_add_mm"] == pytest.approx(30.0 * np.sqrt(2))
