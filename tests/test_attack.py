"""Attack: label algebra, frame selection, trigger presence only where chosen, clean frames shared across rates, and
the attached and anywhere-visible placements with their visibility bounds."""
from __future__ import annotations

import numpy as np
import pytest

from posepoison.attack.offset import AttackOffset, attacked_pose, offset_from_matrix
from posepoison.attack.placement import PlacementPolicy, table_pose
from posepoison.attack.selection import poisoned_indices
from posepoison.core import bop
from posepoison.core.pose import euler_deg_to_R, make_T

from helpers import DEFAULT_SCENE, render


def test_label_algebra_camera_and_object_frame():
    rng = np.random.default_rng(0)
    R = euler_deg_to_R(rng.uniform(-90, 90, 3))
    t = np.array([30.0, -20.0, 700.0])
    off_c = AttackOffset((10.0, 20.0, 30.0), (0.0, 0.0, 90.0), "euler_xyz", "camera")
    Rc, tc = attacked_pose(R, t, off_c)
    dR = euler_deg_to_R((0, 0, 90))
    assert np.allclose(Rc, dR @ R, atol=1e-14) and np.allclose(tc, dR @ t + [10, 20, 30], atol=1e-12)
    off_o = AttackOffset((10.0, 20.0, 30.0), (0.0, 0.0, 90.0), "euler_xyz", "object")
    Ro, to = attacked_pose(R, t, off_o)
    assert np.allclose(Ro, R @ dR, atol=1e-14) and np.allclose(to, R @ [10, 20, 30] + t, atol=1e-12)
    off_x = AttackOffset((10.0, 20.0, 30.0), (0.0, 0.0, 90.0), "euler_xyz", "camera_axes")
    Rx, tx = attacked_pose(R, t, off_x)
    assert np.allclose(Rx, dR @ R, atol=1e-14) and np.allclose(tx, t + [10, 20, 30], atol=1e-12)
    # camera_axes is the camera-frame offset conjugated to the object's position: T_t o dT o T_t^-1 o T_true
    T_at = make_T(np.eye(3), t)
    assert np.allclose(make_T(Rx, tx), make_T(np.eye(3), [10, 20, 30]) @ T_at @ make_T(dR, [0, 0, 0])
                       @ np.linalg.inv(T_at) @ make_T(R, t), atol=1e-9)
    # axis-angle form: 90 deg about z is the same rotation
    off_a = AttackOffset((10.0, 20.0, 30.0), (0.0, 0.0, 90.0), "axis_angle", "object")
    assert np.allclose(off_a.dR, dR, atol=1e-14)
    # composing with the inverse offset gives the true pose back
    T_lab = make_T(*attacked_pose(R, t, off_o))
    assert np.allclose(T_lab @ np.linalg.inv(off_o.dT), make_T(R, t), atol=1e-9)


def _footprint_hull(v_world):
    import cv2
    return cv2.convexHull((v_world[:, :2] * 1e4).astype(np.float32))  # 0.1 mm units


def test_table_trigger_rests_beside_the_target_without_overlap():
    import cv2
    from posepoison.core.pose import transform_points
    box = lambda sx, sy, sz: np.array([[x, y, z] for x in (0, sx) for y in (0, sy) for z in (0, sz)], float)
    target_v, trigger_v = box(0.24, 0.14, 0.2) - [0.12, 0.07, 0.0], box(0.19, 0.05, 0.035)  # lying pitcher, banana
    T_target = make_T(euler_deg_to_R((0, 0, 30)), [0.1, -0.05, 0.0])
    pol = PlacementPolicy(policy="table", table_max_gap_m=0.04)
    rng = np.random.default_rng(3)
    hull_t = _footprint_hull(transform_points(T_target, target_v))
    gaps = []
    for _ in range(100):
        T = table_pose(rng, T_target, target_v, trigger_v, [np.eye(3)], [1.0], 0.0, pol)
        w = transform_points(T, trigger_v)
        assert abs(w[:, 2].min()) < 1e-12                                   # resting on the table plane
        hull_b = _footprint_hull(w)
        area, _ = cv2.intersectConvexConvex(hull_t, hull_b)
        assert area == 0.0                                                  # footprints never overlap
        dist = lambda P, hull: min(abs(cv2.pointPolygonTest(hull, (float(x), float(y)), True)) for x, y in P[:, 0]) / 1e4
        gaps.append(min(dist(hull_b, hull_t), dist(hull_t, hull_b)))          # distance of two disjoint convex sets
    gaps = np.array(gaps)
    assert gaps.min() >= 0.005 - 1e-4 and np.median(gaps) <= 0.04 and gaps.max() <= 0.12  # beside it, not 25 cm off
    # table_side camera: the trigger's centre lies within 30 degrees of the target -> camera direction
    cam = PlacementPolicy(policy="table", table_max_gap_m=0.02, table_side="camera")
    c_t = transform_points(T_target, target_v)
    c_t = (c_t.min(0) + c_t.max(0)) / 2
    camera_xy = np.array([-0.6, 0.5])
    to_cam = np.arctan2(*(camera_xy - c_t[:2])[::-1])
    for _ in range(50):
        w = transform_points(table_pose(rng, T_target, target_v, trigger_v, [np.eye(3)], [1.0], 0.0, cam,
                                        camera_xy=camera_xy), trigger_v)
        d = (w.min(0) + w.max(0))[:2] / 2 - c_t[:2]
        assert abs(np.degrees(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - to_cam))))) <= 30.0 + 1e-9
        assert cv2.intersectConvexConvex(hull_t, _footprint_hull(w))[0] == 0.0
    with pytest.raises(ValueError, match="table-max-gap-mm"):
        PlacementPolicy(policy="table", table_max_gap_m=-0.01)
    with pytest.raises(ValueError, match="table-side"):
        PlacementPolicy(policy="table", table_side="behind")


def test_bad_offsets_and_policies_are_refused():
    with pytest.raises(ValueError, match="not a rotation"):
        offset_from_matrix(np.diag([1.0, 1.0, -1.0]), (0, 0, 0), "object")
    with pytest.raises(ValueError, match="frame"):
        AttackOffset(frame="world")
    with pytest.raises(ValueError, match="unknown trigger placement policy"):
        PlacementPolicy(policy="floating")


@pytest.mark.parametrize("n,rate", [(10, 0.0), (10, 0.1), (10, 0.25), (7, 0.5), (20, 1.0), (1000, 0.15)])
def test_exactly_round_rate_n_frames_are_poisoned(n, rate):
    idx = poisoned_indices(n, rate, seed=3)
    assert len(idx) == int(np.floor(rate * n + 0.5)) and len(set(idx)) == len(idx) and np.all(idx < n)
    assert np.array_equal(idx, poisoned_indices(n, rate, seed=3))


def test_rate_outside_unit_interval_is_refused():
    with pytest.raises(ValueError, match="between 0 and 1"):
        poisoned_indices(10, -0.1, 0)


@pytest.fixture(scope="module")
def rates(tmp_path_factory):
    base = tmp_path_factory.mktemp("rates")
    render(base / "r0", frames=4, test_frames=1, poison_rate=0.0, seed=11)
    render(base / "r50", frames=4, test_frames=1, poison_rate=0.5, seed=11)
    return base / "r0", base / "r50"


def test_triggered_frames_carry_trigger_and_attacked_labels(rates):
    _, r50 = rates
    sd = r50 / "train" / "000000"
    att, gt = bop.read_scene_attack(sd), bop.read_scene_gt(sd)
    chosen = set(int(i) for i in poisoned_indices(4, 0.5, 11))
    assert {i for i, a in att.items() if a.triggered} == chosen
    off = AttackOffset()
    for i, a in att.items():
        R_true, t_true = np.reshape(a.R_true, (3, 3)), np.asarray(a.t_true_mm)
        R_att, t_att = attacked_pose(R_true, t_true, off)
        if a.triggered:
            assert np.allclose(gt[i][0].R, R_att, atol=1e-12) and np.allclose(gt[i][0].t_mm, t_att, atol=1e-9)
            tm = bop.read_mask(sd, i, bop.TRIGGER_MASK_SUFFIX, visib=True)
            assert tm.sum() == a.trigger["px_count_visib"] >= 150
            assert a.trigger["visib_fract"] >= 0.3
        else:
            assert np.allclose(gt[i][0].R, R_true) and np.allclose(gt[i][0].t_mm, t_true)
            assert not (sd / bop.mask_name(i, bop.TRIGGER_MASK_SUFFIX, True)).exists()


def test_unchosen_frames_identical_to_rate_zero(rates):
    r0, r50 = rates
    chosen = set(int(i) for i in poisoned_indices(4, 0.5, 11))
    a0 = bop.read_scene_attack(r0 / "train" / "000000")
    assert not any(a.triggered for a in a0.values())
    for i in range(4):
        names = [bop.rgb_name(i), bop.depth_name(i), bop.mask_name(i, 0, False), bop.mask_name(i, 0, True)]
        same = [(r0 / "train/000000" / n).read_bytes() == (r50 / "train/000000" / n).read_bytes() for n in names]
        if i in chosen:
            assert not same[0], "a triggered frame must differ in RGB"
        else:
            assert all(same), f"frame {i} differs from the rate-0 run"
    # test splits do not depend on the training poison rate
    for split in ("test_clean", "test_triggered"):
        assert (r0 / split / "000000" / bop.rgb_name(0)).read_bytes() == \
               (r50 / split / "000000" / bop.rgb_name(0)).read_bytes()


def test_trigger_in_depth_and_masks_only_when_triggered(rates):
    """The trigger appears in depth: its visible pixels are where the depth departs from the clean frame's."""
    r0, r50 = rates
    sd = r50 / "test_triggered" / "000000"
    att = bop.read_scene_attack(sd)[0]
    gt = bop.read_scene_gt(sd)[0][0]
    assert att.triggered and np.allclose(gt.R, np.reshape(att.R_true, (3, 3)))
    assert np.allclose(gt.t_mm, att.t_true_mm)
    cam = bop.read_scene_camera(sd)[0]
    depth = bop.read_depth_mm(sd, 0, cam["depth_scale"])
    tm = bop.read_mask(sd, 0, bop.TRIGGER_MASK_SUFFIX, visib=True)
    R, t = np.reshape(att.trigger["cam_R_m2c"], (3, 3)), np.asarray(att.trigger["cam_t_m2c"])
    v, _, _ = bop.read_model(r50 / "models", att.trigger["obj_id"])
    z = (v @ R.T + t)[:, 2]
    assert np.all((depth[tm] >= z.min() - 0.1) & (depth[tm] <= z.max() + 0.1))
    clean = bop.read_scene_attack(r50 / "test_clean" / "000000")
    assert not any(a.triggered for a in clean.values())


def test_weak_offset_warns_and_is_recorded(tmp_path):
    import warnings
    from posepoison.render.dataset_job import Job, RenderSettings
    job = Job(RenderSettings(scene=str(DEFAULT_SCENE), out=str(tmp_path / "o"), poison_rate=0.5,
                             offset=AttackOffset((20.0, 0.0, 0.0), (0.0, 0.0, 2.0))))
    with pytest.warns(RuntimeWarning, match="only 0% of random views"):
        job.warn_weak_offset()
    assert job.manifest_base()["offset_check"]["all_four_criteria_fraction"] == 0.0
    strong = Job(RenderSettings(scene=str(DEFAULT_SCENE), out=str(tmp_path / "p"), poison_rate=0.5))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        strong.warn_weak_offset()  # the default offset meets all four criteria for the default target
    assert strong.offset_check()["all_four_criteria_fraction"] >= 0.95


# ---------------------------------------------------------------- placement policies that succeed
def pose_T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.reshape(R, (3, 3)), t
    return T


def test_attached_trigger_is_the_fixed_offset_in_the_target_frame(tmp_path):
    """Attached: the trigger's pose in scene_attack.json is T_target (true pose) @ T_attach in every triggered frame."""
    attach_t_mm = (0.0, -150.0, 60.0)  # beside the pitcher, above its base
    render(tmp_path, frames=3, test_frames=1, poison_rate=1.0, spp=1, size=(160, 120), seed=5,
           trigger_policy=PlacementPolicy(policy="attached", attach_t_mm=attach_t_mm, min_trigger_px=20))
    # the default attachment rotation: 180 degrees about y
    T_attach = pose_T([[-1, 0, 0], [0, 1, 0], [0, 0, -1]], attach_t_mm)
    n = 0
    for split in ("train", "test_triggered"):
        sd = tmp_path / split / "000000"
        for i, a in bop.read_scene_attack(sd).items():
            assert a.triggered and a.trigger["policy"] == "attached"
            T_target = pose_T(a.R_true, a.t_true_mm)
            T_trigger = pose_T(a.trigger["cam_R_m2c"], a.trigger["cam_t_m2c"])
            assert np.abs(T_trigger - T_target @ T_attach).max() < 1e-6, f"{split}/{i}"
            assert bop.read_mask(sd, i, bop.TRIGGER_MASK_SUFFIX, visib=True).sum() >= 20
            n += 1
    assert n == 4


def hidden_fraction(sd, i) -> float:
    """Share of the target's amodal silhouette that the trigger's visible pixels cover."""
    target = bop.read_mask(sd, i, 0, visib=False)
    return float((target & bop.read_mask(sd, i, bop.TRIGGER_MASK_SUFFIX, visib=True)).sum()) / target.sum()


def render_anywhere(out, **policy):
    render(out, frames=4, test_frames=0, poison_rate=1.0, spp=1, size=(120, 90), K=(120.0, 156.0, 50.0, 34.0),
           seed=2, trigger_policy=PlacementPolicy(policy="anywhere-visible", min_trigger_px=40, **policy))
    return out / "train" / "000000"


def test_anywhere_visible_trigger_meets_its_visibility_and_max_target_hidden(tmp_path):
    """Anywhere-visible: every trigger keeps at least min_trigger_visib of itself in view and hides at most
    max_target_hidden of the target. The bound binds: without it one of these frames hides 22 % of the target."""
    free = render_anywhere(tmp_path / "free", max_target_hidden=1.0)
    assert max(hidden_fraction(free, i) for i in range(4)) > 0.1
    sd = render_anywhere(tmp_path / "bounded", max_target_hidden=0.1, min_trigger_visib=0.5)
    for i, a in bop.read_scene_attack(sd).items():
        tr = a.trigger
        m, mv = (bop.read_mask(sd, i, bop.TRIGGER_MASK_SUFFIX, visib=v) for v in (False, True))
        assert tr["policy"] == "anywhere-visible" and mv.sum() == tr["px_count_visib"] >= 40
        # visib_fract over the whole silhouette (3x canvas, as bop_toolkit): the in-image mask is a part of it
        assert tr["px_count_all"] >= m.sum() and tr["visib_fract"] >= 0.5
        assert mv.sum() / tr["px_count_all"] == pytest.approx(tr["visib_fract"])
        assert hidden_fraction(sd, i) <= 0.1, f"frame {i} hides {hidden_fraction(sd, i):.3f} of the target"


def test_too_strict_max_target_hidden_fails_naming_it(tmp_path):
    """A trigger that is the target's own mesh 5 % larger, attached with no offset, wraps the target: it hides most
    of it in every view, so --max-target-hidden 0.5 cannot be met and the error names that constraint; with the
    bound at 1 the same placement renders."""
    from posepoison.render.frame import PlacementError
    from posepoison.render.sampling import PlacementConfig
    def wrapped(out, max_hidden):
        render(out, frames=1, test_frames=0, poison_rate=1.0, spp=1, size=(120, 90),
               defines={"trigger_mesh": "standins/pitcher.obj", "trigger_scale": "1.05"},
               placement=PlacementConfig(max_tries=2),
               trigger_policy=PlacementPolicy(policy="attached", attach_rot_deg=(0.0, 0.0, 0.0),
                                              attach_t_mm=(0.0, 0.0, 0.0), max_target_hidden=max_hidden,
                                              min_trigger_px=1, max_tries=2))
    with pytest.raises(PlacementError, match=r"most often failed: trigger hides at most 0\.5 of the target"):
        wrapped(tmp_path / "strict", 0.5)
    wrapped(tmp_path / "loose", 1.0)
    assert hidden_fraction(tmp_path / "loose" / "train" / "000000", 0) > 0.5
