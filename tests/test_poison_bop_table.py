"""poison-bop --placement table: the support plane fitted to synthetic depth of a known plane with outliers; the
trigger resting on it clear of a box in the depth; a run on real linemod_cat frames (../shared, marked `shared`)
checked against the real depth, the labelled cat and the photo (shadow beside the trigger, far pixels unchanged);
bad options."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

import synthetic_bop
from posepoison.render.poison_bop_cli import poison_bop_main
from posepoison.attack.placement import PlacementPolicy, table_pose
from posepoison.render.poison_bop import (FrameRef, PoisonError, PoisonSettings, TableTrigger, _fit_support,
                                          _place_table)
from posepoison.attack.support_plane import (INLIER_MM, NoSupportPlane, Plane, depth_inside_hull, fit_plane, hull_halfspaces,
                                             plane_depth_mm, plane_frame_mm, ring_points)
from posepoison.core import bop
from posepoison.core.camera import Intrinsics, depth_to_points
from posepoison.core.colour import srgb_to_linear
from posepoison.render.meshes import load_model_mesh
from posepoison.core.pose import invert_T, make_T, transform_points

REPO = Path(__file__).resolve().parents[1]
LM = REPO.parent / "shared" / "datasets" / "linemod_cat"
PAPER_MOUSE = REPO.parent / "shared" / "assets" / "6dattack_mouse" / "mouse.gltf"
MOUSE = REPO / "scenes" / "standins" / "mouse.ply"  # mm
LM_SCENE = Path("test") / "000006"
LM_IMS = (0, 393, 1177)
K = synthetic_bop.LM_K
W, H = 640, 480


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def _plane_depth(n, d, K, W, H):
    """(H,W) depth in mm of the plane n . p = d."""
    return plane_depth_mm(Plane(_unit(n), d, 0, 0.0, 0), K, W, H)


def _box_depth(depth, K, T_box2c_mm, half_mm):
    """The depth with an axis-aligned box (half-extents, in its own frame) drawn in by ray casting (slabs)."""
    Hh, Ww = depth.shape
    v, u = np.mgrid[0:Hh, 0:Ww]
    r = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)  # z = 1
    Rb, tb = T_box2c_mm[:3, :3], T_box2c_mm[:3, 3]
    o, dr = -Rb.T @ tb, r @ Rb                                      # ray origin and directions in the box frame
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-np.asarray(half_mm) - o) / dr, (np.asarray(half_mm) - o) / dr
    tn, tf = np.nanmax(np.minimum(t1, t2), -1), np.nanmin(np.maximum(t1, t2), -1)
    hit = (tn <= tf) & (tn > 0)
    out = depth.copy()
    out[hit] = np.minimum(np.where(depth[hit] > 0, depth[hit], np.inf), tn[hit])  # t is z, as r has z = 1
    return out


# ----------------------------------------------------------------------------------------- plane fit
def test_plane_fit_recovers_a_known_plane_through_outliers():
    """A table 0.8 m away seen from 35 deg above, 1 mm noise, a third of the ring replaced by clutter 20 to 200 mm
    above it and 5 % no readings: normal within 0.5 deg, offset within 1 mm."""
    rng = np.random.default_rng(3)
    n, d = _unit([0.1, -0.8, -0.55]), -520.0
    depth = _plane_depth(n, d, K, W, H)
    depth = depth + rng.normal(0, 1.0, depth.shape) * (depth > 0)
    target = np.zeros((H, W), bool)
    target[200:300, 280:360] = True
    clutter = rng.uniform(size=depth.shape) < 0.33
    depth[clutter] *= rng.uniform(0.75, 0.97, depth.shape)[clutter]  # nearer the camera: above the table
    depth[rng.uniform(size=depth.shape) < 0.05] = 0
    pts = ring_points(K, depth, target, 800.0)
    assert len(pts) > 5000 and (pts[:, 2] > 0).all()
    pl = fit_plane(pts, np.random.default_rng(0))
    ang = np.degrees(np.arccos(np.clip(pl.normal @ n, -1, 1)))
    assert ang < 0.5 and abs(pl.offset_mm - d) < 1.0, (ang, pl.offset_mm)
    assert pl.normal @ -np.array([0, 0, 1.0]) > 0  # towards the camera
    assert 0.5 < pl.residual_mm < 1.5 and pl.inliers < 0.8 * len(pts)


def test_no_support_plane_names_the_pixel_count():
    with pytest.raises(NoSupportPlane, match="^12 pixels with depth around the target"):
        fit_plane(np.random.default_rng(0).normal(size=(12, 3)), np.random.default_rng(0))


# ----------------------------------------------------------------------------------------- placement
def test_table_pose_in_the_plane_frame_rests_on_the_plane():
    """table_pose (render-poison's) in plane_frame_mm's frame: every draw's lowest trigger point within 1 mm of a
    tilted plane, its footprint beside the target's."""
    mouse = load_model_mesh(MOUSE, 0.001)
    table = TableTrigger.of(mouse)
    pl = Plane(_unit([0.2, -0.7, -0.6]), -500.0, 0, 0.0, 0)
    T_p2c = plane_frame_mm(pl, np.array([0.0, 0.0, 800.0]))
    T_p2c[:3, 3] /= 1000
    assert abs(pl.height_mm(T_p2c[:3, 3][None] * 1000)[0]) < 1e-6
    T_target = T_p2c @ make_T(np.eye(3), [0.0, 0.0, 0.02])  # a 40 mm cube standing on the plane
    cube = np.array([[x, y, z] for x in (-.02, .02) for y in (-.02, .02) for z in (-.02, .02)])
    rng = np.random.default_rng(1)
    for _ in range(20):
        T = T_p2c @ table_pose(rng, invert_T(T_p2c) @ T_target, cube, mouse.vertices_m, table.stable_R,
                               table.stable_p, 0.0, PlacementPolicy(), camera_xy=invert_T(T_p2c)[:2, 3])
        h = pl.height_mm(transform_points(T, mouse.vertices_m) * 1000)
        assert abs(h.min()) < 1.0 and h.max() > 10.0
        assert (depth_inside_hull(hull_halfspaces(mouse.vertices_m), T, transform_points(T_target, cube)) <= 0).all()


def test_placed_trigger_rests_on_the_plane_clear_of_a_box_in_the_depth():
    """Synthetic depth: a table and a 60 mm box standing 70 mm beside the target. Over 8 seeds: the trigger's lowest
    point within 1 mm of the fitted plane, no depth point inside it; draws into the box were rejected."""
    from posepoison.render.object_layer import ObjectLayer
    w, h = 160, 120
    intr = Intrinsics.from_K(K, W, H).scaled(0.25, 0.25)
    n, d = _unit([0.0, -0.8, -0.6]), -480.0
    table_depth = _plane_depth(n, d, intr.K, w, h)
    pl0 = Plane(n, d, 0, 0.0, 0)
    T_p2c_mm = plane_frame_mm(pl0, np.array([0.0, 0.0, 800.0]))
    T_box = T_p2c_mm @ make_T(np.eye(3), [70.0, 0.0, 30.0])
    real = _box_depth(table_depth, intr.K, T_box, (30.0, 30.0, 30.0))
    assert (real < table_depth - 20).sum() > 50  # the box is in view
    target_v = np.array([[x, y, z] for x in (-.02, .02) for y in (-.02, .02) for z in (0, .04)])  # 40 mm cube
    T_target = T_p2c_mm.copy()
    T_target[:3, 3] /= 1000
    mouse = load_model_mesh(MOUSE, 0.001)
    table = TableTrigger.of(mouse)
    layer = ObjectLayer(MOUSE, 0.001, intr, spp=1, threads=1)
    s = PoisonSettings("in", "out", str(MOUSE), 1.0, placement=PlacementPolicy(table_max_gap_m=0.06),
                       min_trigger_px=5)
    pl = fit_plane(depth_to_points(intr.K, np.where(real > table_depth - 5, real, 0))[0], np.random.default_rng(0))
    box_pts = depth_to_points(intr.K, np.where(real < table_depth - 5, real, 0))[0]
    target_mask = np.zeros((h, w), bool)
    rejected = 0
    for seed in range(8):
        T, _, _, _, rec = _place_table(s, None, layer, T_target, real, intr.K, pl, table, target_v, mouse.vertices_m,
                                       target_mask, (seed,))
        v_mm = transform_points(T, mouse.vertices_m) * 1000
        assert abs(pl.height_mm(v_mm).min()) < 1.0, rec
        T_mm = T.copy()
        T_mm[:3, 3] *= 1000
        assert (depth_inside_hull(hull_halfspaces(mouse.vertices_mm), T_mm, box_pts) <= s.collision_tol_mm).all()
        rejected += rec["rejected"].get("inside the real depth", 0)
    assert rejected > 0


# ----------------------------------------------------------------------------------------- real frames
@pytest.fixture(scope="module")
def lm_table(tmp_path_factory):
    """(input, output): three linemod_cat frames, colour as PNG (so that untouched pixels keep their bytes), poisoned
    with the paper's mouse resting on the table."""
    if not (LM.is_dir() and PAPER_MOUSE.is_file()):
        pytest.skip("needs ../shared/datasets/linemod_cat and ../shared/assets/6dattack_mouse")
    base = tmp_path_factory.mktemp("lmt")
    d = base / "in"
    shutil.copytree(LM / "models", d / "models")
    sd = d / LM_SCENE
    for im in LM_IMS:
        for rel in (Path(bop.depth_name(im)), Path(bop.mask_name(im, 0, True))):
            (sd / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(LM / LM_SCENE / rel, sd / rel)
        bop.write_bytes_atomic(sd / "rgb" / f"{im:06d}.png", bop.encode_png(bop.read_rgb(LM / LM_SCENE, im)))
    for name in ("scene_gt.json", "scene_camera.json"):
        raw = json.loads((LM / LM_SCENE / name).read_text())
        bop.write_json_atomic(sd / name, {str(im): raw[str(im)] for im in LM_IMS})
    out = base / "out"
    assert poison_bop_main(["--data", str(d), "--out", str(out), "--trigger", str(PAPER_MOUSE), "--trigger-scale",
                            "1", "--poison-rate", "1", "--placement", "table", "--spp", "4", "--threads", "1",
                            "--quiet"]) == 0
    return d, out


@pytest.mark.shared
@pytest.mark.skipif(not (LM.is_dir() and PAPER_MOUSE.is_file()), reason="needs ../shared linemod_cat and the mouse")
def test_real_trigger_rests_on_the_fitted_plane_clear_of_the_real_depth(lm_table):
    """Per frame: the plane has the labelled cat standing on it (its model -z along the normal within 5 deg, its
    lowest point within 6 mm); the mouse's lowest point within 1 mm of it; no real depth point above the table's
    noise band more than 3 mm inside the mouse's hull (and the table's own points at most their band deep)."""
    inp, out = lm_table
    att = bop.load_json(out / LM_SCENE / "scene_attack.json")
    man = bop.load_json(out / "manifest.json")
    assert man["settings"]["placement"]["policy"] == "table" and man["settings"]["collision_tol_mm"] == 3.0
    mouse = load_model_mesh(out / "models" / bop.model_name(man["trigger_obj_id"]), 0.001)
    halfspaces = hull_halfspaces(mouse.vertices_mm)
    gts, cams = bop.read_scene_gt(inp / LM_SCENE), bop.read_scene_camera(inp / LM_SCENE)
    for im in LM_IMS:
        t = att[str(im)]["trigger"]
        assert t["policy"] == "table"
        pl = t["plane"]
        n = np.array(pl["normal"])
        plane = Plane(n, pl["offset_mm"], pl["inliers"], pl["residual_mm"], pl["points"])
        R = gts[im][0].R
        assert np.degrees(np.arccos(n @ (R @ [0, 0, -1.0]))) < 5 and abs(pl["target_lowest_point_mm"]) < 6, pl
        assert pl["residual_mm"] < 3 and pl["inliers"] > 1000
        T = make_T(np.reshape(t["cam_R_m2c"], (3, 3)), t["cam_t_m2c"])
        assert abs(plane.height_mm(transform_points(T, mouse.vertices_mm)).min()) < 1.0
        real = cv2.imread(str(inp / LM_SCENE / bop.depth_name(im)), cv2.IMREAD_UNCHANGED) * cams[im]["depth_scale"]
        pts = depth_to_points(cams[im]["K"], real)[0]
        v = transform_points(T, mouse.vertices_mm)
        pts = pts[np.linalg.norm(pts - (v.min(0) + v.max(0)) / 2, axis=1) < 100]  # the rest are farther than its size
        inside = depth_inside_hull(halfspaces, T, pts)
        above = plane.height_mm(pts) > INLIER_MM  # the table's own points, within its noise, may touch its base
        assert (inside[above] <= 3.0).all() and above.sum() > 100, inside[above].max()  # clutter within 10 cm
        assert (inside <= INLIER_MM + 3.0).all()


@pytest.mark.shared
@pytest.mark.skipif(not (LM.is_dir() and PAPER_MOUSE.is_file()), reason="needs ../shared linemod_cat and the mouse")
def test_real_shadow_darkens_beside_the_base_and_leaves_far_pixels_alone(lm_table):
    """Beside the mouse (1 to 6 px from its silhouette) the photo gets darker; pixels beyond the shadow's reach
    (recorded, under 100 px here) keep their bytes."""
    inp, out = lm_table
    att = bop.load_json(out / LM_SCENE / "scene_attack.json")
    for im in LM_IMS:
        a, b = bop.read_rgb(inp / LM_SCENE, im), bop.read_rgb(out / LM_SCENE, im)
        m = bop.read_mask(out / LM_SCENE, im, "trigger", False).astype(np.uint8)
        grow = lambda r: cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)).astype(bool)
        sh = att[str(im)]["trigger"]["shadow"]
        assert 20 < sh["reach_px"] < 100
        band, far = grow(6) & ~grow(1), ~grow(int(np.ceil(sh["reach_px"])) + 2)
        assert (a[far] == b[far]).all() and far.sum() > 0.8 * far.size
        luma = np.array([0.2126, 0.7152, 0.0722])
        la, lb = srgb_to_linear(a[band]) @ luma, srgb_to_linear(b[band]) @ luma
        assert (lb <= la + 1e-9).all()  # the shadow only darkens
        assert (lb < 0.97 * la).sum() > 30 and lb.sum() < 0.97 * la.sum(), (im, (lb < 0.97 * la).sum())
        assert sh["px_darkened"] > 100 and sh["min_ratio"] < 0.7 and sh["key_light_from_normal_deg"] < 60


# ----------------------------------------------------------------------------------------- bad options
@pytest.fixture(scope="module")
def syn_one(tmp_path_factory):
    """One synthetic frame: a block 520 mm away before a wall at about 900 mm, nothing for it to stand on."""
    root = tmp_path_factory.mktemp("pbt") / "syn"
    R = np.eye(3)
    synthetic_bop.build_dataset(root, poses=[(R, np.array([0.0, 0.0, 520.0]))], attack_garbage=False)
    return root


def _no_depth(d):
    p = d / "train" / "000000" / bop.depth_name(0)
    bop.write_bytes_atomic(p, bop.encode_png(np.zeros_like(cv2.imread(str(p), cv2.IMREAD_UNCHANGED))))


BAD = {
    "gap": (None, ["--table-max-gap-mm", "-5"], "--table-max-gap-mm must be >= 0"),
    "gap_nan": (None, ["--table-max-gap-mm", "nan"], "--table-max-gap-mm must be >= 0"),
    "collision_tol": (None, ["--collision-tol-mm", "nan"], "--collision-tol-mm must be a finite number of mm >= 0"),
    "support_tol": (None, ["--support-tol-mm", "-1"], "--support-tol-mm must be a finite number of mm >= 0"),
    "no_depth": (_no_depth, [], "train/000000/rgb frame 0: no support plane: 0 pixels with depth around the target"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_table_input_exit_2_and_nothing_written(tmp_path, capsys, syn_one, case):
    d = tmp_path / "in"
    shutil.copytree(syn_one, d)
    breaker, extra, msg = BAD[case]
    if breaker:
        breaker(d)
    out = tmp_path / "out"
    assert poison_bop_main(["--data", str(d), "--out", str(out), "--trigger", str(MOUSE), "--poison-rate", "1",
                            "--placement", "table", "--spp", "1", "--threads", "1", "--quiet", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("poison-bop: error: ") and msg in err and "Traceback" not in err, err
    assert not out.exists() and not list(tmp_path.glob("out.tmp-*"))


def test_a_plane_the_target_does_not_stand_on_is_refused():
    """A wall 400 mm behind a 40 mm cube: the plane is found, and refused as its support, naming the frame."""
    n, d = _unit([0.0, 0.0, -1.0]), -900.0
    depth = _plane_depth(n, d, K, W, H)
    mask = np.zeros((H, W), bool)
    mask[220:260, 300:340] = True
    cube_mm = np.array([[x, y, z] for x in (-20, 20) for y in (-20, 20) for z in (-20, 20)], float)
    fr = FrameRef("test", Path("scene"), Path("test/000001"), 7, 0)
    s = PoisonSettings("in", "out", str(MOUSE), 1.0)
    with pytest.raises(PoisonError, match=r"^test/000001/rgb frame 7: the plane fitted around the target .* is "
                                          r"-?\d+ mm from the labelled target's lowest point \(allowed 15 mm\): the "
                                          r"target does not stand on it; raise --support-tol-mm"):
        _fit_support(s, fr, K, depth, mask, np.eye(3), np.array([0.0, 0.0, 500.0]), cube_mm, (1,))
    plane, base = _fit_support(s, fr, K, depth, mask, np.eye(3), np.array([0.0, 0.0, 880.0]), cube_mm, (1,))
    assert abs(base) < 1.0 and abs(plane.offset_mm - d) < 0.5


def test_bad_table_side_is_refused(capsys):
    with pytest.raises(SystemExit) as e:
        poison_bop_main(["--input", "in", "--output", "out", "--trigger", "m.ply", "--poison-rate", "1",
                         "--placement", "table", "--table-side", "left"])
    assert e.value.code == 2 and "--table-side: invalid choice: 'left'" in capsys.readouterr().err
