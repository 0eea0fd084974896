"""Domain randomisation and sensor realism: geometry stays exact, distractors never intersect, determinism,
the depth noise model's statistics, and visibly different scenery per frame."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from posepoison.render import bop
from posepoison.render.camera import depth_to_points, project
from posepoison.render.randomize import RandomizationConfig
from posepoison.render.sensor_noise import DepthNoiseConfig, RgbDegradeConfig, axial_sigma_mm, noisy_depth

from helpers import REPO, distance_to_mesh, render


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    """A distractor folder made of the repository's own stand-ins (the target and trigger are the pitcher and banana)."""
    d = tmp_path_factory.mktemp("pool")
    for name in ("cat.ply", "mouse.ply"):
        shutil.copy(REPO / "scenes" / "standins" / name, d / name)
    return d


def dr_settings(pool, **kw):
    rand = RandomizationConfig(textures=True, distractor_dir=str(pool), distractors=(1, 2), annotate_distractors=True,
                               envmap="sky", area_lights=(1, 2))
    return dict(frames=3, test_frames=1, poison_rate=1 / 3, seed=5, randomization=rand,
                depth_noise=DepthNoiseConfig(), rgb_degrade=RgbDegradeConfig(), **kw)


@pytest.fixture(scope="module")
def randomised(pool, tmp_path_factory):
    out = tmp_path_factory.mktemp("dr")
    render(out, **dr_settings(pool))
    return out


def all_objects(root):
    """(scene dir, im_id, gt index, obj_id, R, t mm, mask name tag) of every annotated object, true poses."""
    for sd in bop.find_scene_dirs(root):
        gt, att = bop.read_scene_gt(sd), bop.read_scene_attack(sd)
        for i, objs in gt.items():
            for k, g in enumerate(objs):
                R, t = g.R, g.t_mm
                if k == 0:
                    R, t = np.reshape(att[i]["true_cam_R_m2c"], (3, 3)), np.asarray(att[i]["true_cam_t_m2c"])
                yield sd, i, k, g.obj_id, R, t, k
            if att[i]["triggered"]:
                tr = att[i]["trigger"]
                yield (sd, i, None, tr["obj_id"], np.reshape(tr["cam_R_m2c"], (3, 3)), np.asarray(tr["cam_t_m2c"]),
                       bop.TRIGGER_MASK_SUFFIX)


def check_geometry(root) -> set:
    """Exact masks and depth for every annotated object and the trigger; returns the kinds of objects seen."""
    kinds = set()
    for sd, i, k, obj_id, R, t, tag in all_objects(root):
        kinds.add("distractor" if (k or 0) > 0 else ("trigger" if k is None else "target"))
        v, f, _ = bop.read_model(root / "models", obj_id)
        cam = bop.read_scene_camera(sd)[i]
        m = bop.read_mask(sd, i, tag, visib=False)
        mv = bop.read_mask(sd, i, tag, visib=True)
        assert not np.any(mv & ~m)
        H, W = m.shape
        uv = project(cam["K"], v @ R.T + t)
        inside = (uv[:, 0] > 0) & (uv[:, 0] < W - 1) & (uv[:, 1] > 0) & (uv[:, 1] < H - 1)
        from scipy.ndimage import binary_dilation
        px = np.rint(uv[inside]).astype(int)
        if len(px):
            assert binary_dilation(m, iterations=1)[px[:, 1], px[:, 0]].mean() >= 0.99
        depth = bop.read_depth_mm(sd, i, cam["depth_scale"])
        pts, _ = depth_to_points(cam["K"], depth, mv)
        if len(pts) > 20:
            assert np.max(distance_to_mesh(pts[:: max(1, len(pts) // 300)], v @ R.T + t, f)) < 0.5
    return kinds


def test_geometry_exact_with_everything_randomised(randomised):
    assert check_geometry(randomised) == {"target", "trigger", "distractor"}


def test_distractors_never_intersect(randomised):
    """Footprints on the table (xy discs of the resting objects) are disjoint; all rest on the table plane."""
    root = randomised
    for sd in bop.find_scene_dirs(root):
        scen = bop.load_json(sd / "scene_scenery.json")
        for i, e in scen.items():
            discs = []
            for d in e["distractors"]:
                T = np.asarray(d["model_to_world"])
                v, _, _ = bop.read_model(root / "models", d["obj_id"])
                w = (v / 1000.0) @ T[:3, :3].T + T[:3, 3]
                c = (w.min(0) + w.max(0)) / 2
                discs.append((c[:2], np.linalg.norm((w - c)[:, :2], axis=1).max()))
                assert abs(w[:, 2].min()) < 1e-6, "a distractor floats or sinks"
            for a in range(len(discs)):
                for b in range(a + 1, len(discs)):
                    assert np.linalg.norm(discs[a][0] - discs[b][0]) > discs[a][1] + discs[b][1]


def test_randomised_frames_are_deterministic(randomised, pool, tmp_path):
    render(tmp_path, **dr_settings(pool))
    for p in sorted(randomised.rglob("*")):
        if p.is_file() and p.name not in ("manifest.json",):
            assert p.read_bytes() == (tmp_path / p.relative_to(randomised)).read_bytes(), p


def test_scenery_differs_between_frames_and_is_recorded(randomised):
    sd = randomised / "train" / "000000"
    means = []
    for i in range(3):
        rgb = bop.read_rgb(sd, i).astype(float)
        cam = bop.read_scene_camera(sd)[i]
        depth = bop.read_depth_mm(sd, i, cam["depth_scale"])
        background = depth > 0
        for k in range(len(bop.read_scene_gt(sd)[i])):
            background &= ~bop.read_mask(sd, i, k, visib=True)
        means.append(rgb[background].mean(0))
    diffs = [np.abs(means[a] - means[b]).max() for a in range(3) for b in range(a + 1, 3)]
    assert min(diffs) > 3.0, f"scenery colours too similar between frames: {means}"
    scen = bop.load_json(sd / "scene_scenery.json")
    assert {"materials", "envmap", "area_lights", "distractors", "rgb_degradation"} <= set(scen["0"])
    assert (sd / "depth_noisy" / "000000.png").exists()
    from posepoison.render.contact_sheet import write_contact_sheet
    assert write_contact_sheet(randomised).stat().st_size > 10000


def test_depth_noise_statistics_on_a_flat_plane():
    rng = np.random.default_rng(0)
    cfg = DepthNoiseConfig(angle_noise=False, edge_px=1)
    K = np.array([[572.4, 0, 320], [0, 573.6, 240], [0, 0, 1.0]])
    for z in (600.0, 1000.0, 2000.0):
        depth = np.full((240, 320), z)
        noisy = noisy_depth(rng, depth, K, cfg)
        inner = noisy[5:-5, 5:-5]
        assert np.all(inner > 0), "a fronto-parallel plane loses no pixels"
        err = inner - z
        step = (z / 1000.0) ** 2 * cfg.quant_per_m * 1000.0
        expected = np.sqrt(axial_sigma_mm(z, cfg) ** 2 + step ** 2 / 12)
        assert abs(err.mean()) < 0.05 * expected + 0.02
        assert err.std() == pytest.approx(expected, rel=0.1)
        levels = np.unique(np.round(inner / step, 6))
        assert np.allclose(levels, np.round(levels)), "values lie on the quantisation grid"


def test_depth_noise_drops_grazing_angles_and_edges():
    rng = np.random.default_rng(1)
    cfg = DepthNoiseConfig()
    K = np.array([[572.4, 0, 160], [0, 573.6, 120], [0, 0, 1.0]])
    v, u = np.mgrid[0:240, 0:320].astype(float)
    y = (v - 120) / 573.6
    # a plane through (0, 0, 1000) mm tilted 88 degrees away from facing the camera
    c = np.cos(np.radians(88.0))
    depth = np.where(c - np.sin(np.radians(88.0)) * y > 1e-3, c * 1000 / (c - np.sin(np.radians(88.0)) * y), 0.0)
    noisy = noisy_depth(rng, depth, K, cfg)
    assert np.all(noisy[60:130, 10:-10] == 0), "surfaces seen at grazing angles give no reading"
    step = np.full((240, 320), 800.0)
    step[:, 160:] = 1200.0
    n2 = noisy_depth(rng, step, K, cfg)
    assert np.all(n2[5:-5, 159:161] == 0) and np.all(n2[5:-5, 100] > 0)


def test_object_colour_jitter_changes_colours_not_geometry(tmp_path):
    render(tmp_path / "plain", frames=1, test_frames=0, size=(320, 240), seed=2)
    render(tmp_path / "tint", frames=1, test_frames=0, size=(320, 240), seed=2,
           randomization=RandomizationConfig(jitter_object_colors=True))
    a, b = tmp_path / "plain" / "train" / "000000", tmp_path / "tint" / "train" / "000000"
    m = bop.read_mask(a, 0, 0, visib=True)
    assert np.array_equal(m, bop.read_mask(b, 0, 0, visib=True))
    assert (a / "depth" / "000000.png").read_bytes() == (b / "depth" / "000000.png").read_bytes()
    tint = np.asarray(bop.load_json(b / "scene_scenery.json")["0"]["object_tints"]["target"])
    ca, cb = bop.read_rgb(a, 0)[m].astype(float).mean(0), bop.read_rgb(b, 0)[m].astype(float).mean(0)
    ratio = cb / ca
    # brighter channels of the tint come out brighter (sRGB encoding compresses the ratio)
    assert np.argmax(ratio) == np.argmax(tint) and np.argmin(ratio) == np.argmin(tint)


@pytest.fixture(scope="module")
def settled(pool, tmp_path_factory):
    pytest.importorskip("pybullet")
    out = tmp_path_factory.mktemp("physics")
    rand = RandomizationConfig(distractor_dir=str(pool), distractors=(2, 2), annotate_distractors=True, physics=True)
    render(out, frames=2, test_frames=1, poison_rate=0.5, seed=4, size=(320, 240), randomization=rand)
    return out


def test_physics_settled_objects_rest_on_the_table_without_interpenetrating(settled):
    from scipy.spatial import Delaunay
    root = settled
    for sd in bop.find_scene_dirs(root):
        gt, cam, att = bop.read_scene_gt(sd), bop.read_scene_camera(sd), bop.read_scene_attack(sd)
        for i in gt:
            T_w2c = np.eye(4)
            T_w2c[:3, :3], T_w2c[:3, 3] = cam[i]["R_w2c"], cam[i]["t_w2c_mm"]
            T_c2w = np.linalg.inv(T_w2c)
            poses = [(g.obj_id, np.reshape(att[i]["true_cam_R_m2c"], (3, 3)) if k == 0 else g.R,
                      np.asarray(att[i]["true_cam_t_m2c"]) if k == 0 else g.t_mm) for k, g in enumerate(gt[i])]
            if att[i]["triggered"]:
                tr = att[i]["trigger"]
                poses.append((tr["obj_id"], np.reshape(tr["cam_R_m2c"], (3, 3)), np.asarray(tr["cam_t_m2c"])))
            world = []
            for obj_id, R, t in poses:
                v, _, _ = bop.read_model(root / "models", obj_id)
                w = (v @ R.T + t) @ T_c2w[:3, :3].T + T_c2w[:3, 3]  # mm, world
                world.append(w)
            # nothing sinks into the table; all rest on it but at most one leaning on another object
            lowest = [w[:, 2].min() for w in world]
            assert min(lowest) > -1.0 and sum(z < 1.0 for z in lowest) >= len(world) - 1, lowest
            for a in range(len(world)):
                for b in range(len(world)):
                    if a != b:
                        hull = Delaunay(world[b][np.random.default_rng(0).choice(len(world[b]), 800)])
                        inside = hull.find_simplex(world[a][::5]) >= 0
                        assert inside.mean() < 0.02, f"objects {a} and {b} interpenetrate"


def test_physics_frames_are_deterministic_and_geometry_exact(settled, pool, tmp_path):
    rand = RandomizationConfig(distractor_dir=str(pool), distractors=(2, 2), annotate_distractors=True, physics=True)
    render(tmp_path, frames=2, test_frames=1, poison_rate=0.5, seed=4, size=(320, 240), randomization=rand)
    for p in sorted(settled.rglob("*.png")):
        assert p.read_bytes() == (tmp_path / p.relative_to(settled)).read_bytes(), p
    assert check_geometry(settled) == {"target", "trigger", "distractor"}


def test_user_texture_folder_and_hdr_environment(tmp_path):
    import cv2
    import OpenEXR
    tex = tmp_path / "textures"
    tex.mkdir()
    cv2.imwrite(str(tex / "checker.png"), (np.indices((64, 64)).sum(0) % 2 * 255).astype(np.uint8))
    env = np.zeros((32, 64, 3), np.float32)
    env[:8] = (2.0, 1.5, 1.0)  # a bright band near the zenith
    OpenEXR.File({}, {"RGB": env}).write(str(tmp_path / "env.exr"))
    rand = RandomizationConfig(textures=True, texture_dir=str(tex), texture_kinds=(), envmap=str(tmp_path / "env.exr"))
    render(tmp_path / "out", frames=2, test_frames=0, size=(160, 120), spp=4, randomization=rand)
    scen = bop.load_json(tmp_path / "out" / "train" / "000000" / "scene_scenery.json")
    assert scen["0"]["materials"]["table"]["source"].endswith("checker.png")
    assert scen["0"]["envmap"]["source"].endswith("env.exr") and scen["0"]["envmap"]["scale"] > 0
    rgb = bop.read_rgb(tmp_path / "out" / "train" / "000000", 0)
    assert rgb.mean() > 5  # lit by the user's environment (the scene's own constant light was replaced)
    with pytest.raises(ValueError, match="holds no images"):
        RandomizationConfig(textures=True, texture_dir=str(tmp_path / "out" / "models")).validate()
