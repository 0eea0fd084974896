"""Domain randomisation and sensor realism: geometry stays exact, distractors never intersect, determinism,
the depth noise model's statistics, and visibly different scenery per frame."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from posepoison.core import bop
from posepoison.core.camera import depth_to_points, project
from posepoison.render.randomize import RandomizationConfig
from posepoison.render.sensor_noise import DepthNoiseConfig, RgbDegradeConfig, noisy_depth

from helpers import REPO, distance_to_mesh, render


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    """A distractor folder of four meshes made of the repository's own stand-ins (the target and trigger are the
    pitcher and banana), so that a frame can hold three or more distractors."""
    d = tmp_path_factory.mktemp("pool")
    for name in ("cat", "mouse"):
        for copy in ("a", "b"):
            shutil.copy(REPO / "scenes" / "standins" / f"{name}.ply", d / f"{name}_{copy}.ply")
    return d


def dr_settings(pool, **kw):
    rand = RandomizationConfig(textures=True, distractor_dir=str(pool), distractors=(3, 4), annotate_distractors=True,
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
                    R, t = np.reshape(att[i].R_true, (3, 3)), np.asarray(att[i].t_true_mm)
                yield sd, i, k, g.obj_id, R, t, k
            if att[i].triggered:
                tr = att[i].trigger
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


@pytest.mark.slow
def test_geometry_exact_with_everything_randomised(randomised):
    assert check_geometry(randomised) == {"target", "trigger", "distractor"}


def world_vertices_m(root, sd, i) -> dict:
    """{name: (N,3) world vertices in m} of the target (true pose), the trigger and every distractor of frame i."""
    cam, att = bop.read_scene_camera(sd)[i], bop.read_scene_attack(sd)[i]
    c2w_R = np.asarray(cam["R_w2c"]).T
    c2w_t = -c2w_R @ np.asarray(cam["t_w2c_mm"])
    def from_camera(obj_id, R, t):
        v, _, _ = bop.read_model(root / "models", obj_id)
        return ((v @ np.reshape(R, (3, 3)).T + t) @ c2w_R.T + c2w_t) / 1000.0
    out = {"target": from_camera(bop.read_scene_gt(sd)[i][0].obj_id, att.R_true, att.t_true_mm)}
    if att.triggered:
        out["trigger"] = from_camera(att.trigger["obj_id"], att.trigger["cam_R_m2c"], att.trigger["cam_t_m2c"])
    for k, d in enumerate(bop.load_json(sd / "scene_scenery.json")[str(i)]["distractors"]):
        T = np.asarray(d["model_to_world"])
        v, _, _ = bop.read_model(root / "models", d["obj_id"])
        out[f"distractor {k}"] = (v / 1000.0) @ T[:3, :3].T + T[:3, 3]
    return out


def footprint(v_world_m):
    """Convex hull of the xy footprint, in 0.1 mm units (cv2 wants float32)."""
    import cv2
    return cv2.convexHull((v_world_m[:, :2] * 1e4).astype(np.float32))


def test_distractors_never_intersect(randomised):
    """Three or more distractors per frame rest on the table; the footprints (xy convex hulls) of every pair of
    distractors, target and trigger are disjoint."""
    import cv2
    root = randomised
    n_frames = 0
    for sd in bop.find_scene_dirs(root):
        for i in bop.read_scene_gt(sd):
            n_frames += 1
            w = world_vertices_m(root, sd, i)
            names = sorted(w)
            assert sum(n.startswith("distractor") for n in names) >= 3, f"{sd.name}/{i}: {names}"
            for n in names:
                if n.startswith("distractor"):
                    assert abs(w[n][:, 2].min()) < 1e-6, f"{sd.name}/{i}: {n} floats or sinks"
            for a in range(len(names)):
                for b in range(a + 1, len(names)):
                    area, _ = cv2.intersectConvexConvex(footprint(w[names[a]]), footprint(w[names[b]]))
                    assert area == 0.0, f"{sd.name}/{i}: footprints of {names[a]} and {names[b]} overlap"
    assert n_frames == 5


@pytest.mark.slow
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


# Published coefficients, written out here rather than read from DepthNoiseConfig: Nguyen, Izadi, Lovell 2012 (axial
# sigma 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2) and Khoshelham and Elberink 2012 (depth resolution 2.85 mm at 1 m, ~ z^2).
def nguyen_axial_sigma_mm(z_mm):
    return 1.2 + 1.9 * (z_mm / 1000.0 - 0.4) ** 2


def khoshelham_step_mm(z_mm):
    return 2.85 * (z_mm / 1000.0) ** 2


def test_depth_noise_statistics_on_a_flat_plane():
    rng = np.random.default_rng(0)
    cfg = DepthNoiseConfig(angle_noise=False, edge_px=1)
    K = np.array([[572.4, 0, 160], [0, 573.6, 120], [0, 0, 1.0]])
    for z in (600.0, 1000.0, 2000.0):
        depth = np.full((240, 320), z)
        noisy = noisy_depth(rng, depth, K, cfg)
        inner = noisy[5:-5, 5:-5]
        assert np.all(inner > 0), "a fronto-parallel plane loses no pixels"
        err = inner - z
        step = khoshelham_step_mm(z)
        # Gaussian noise rounded to a grid of `step`: variance sigma^2 + step^2 / 12 (Sheppard)
        expected = np.sqrt(nguyen_axial_sigma_mm(z) ** 2 + step ** 2 / 12)
        assert abs(err.mean()) < 0.05 * expected + 0.02
        assert err.std() == pytest.approx(expected, rel=0.05)
        levels = np.unique(np.round(inner / step, 6))
        assert np.allclose(levels, np.round(levels)), "values lie on the quantisation grid"


def test_depth_noise_drops_grazing_angles_and_edges():
    """No reading beyond 78 degrees of incidence (README): readings at 77 degrees and below, none at 79 and above."""
    rng = np.random.default_rng(1)
    cfg = DepthNoiseConfig()
    fx, fy, cx, cy = 572.4, 573.6, 160.0, 120.0
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    v, u = np.mgrid[0:240, 0:320].astype(float)
    x, y = (u - cx) / fx, (v - cy) / fy
    # a plane through (0, 0, 1000) mm with normal n = (0, -sin a, cos a), tilted a = 78 degrees: z (c - s y) = 1000 c
    a = np.radians(78.0)
    c, s = np.cos(a), np.sin(a)
    depth = np.where(c - s * y > 1e-3, c * 1000 / (c - s * y), 0.0)
    incidence = np.degrees(np.arccos(np.abs(c - s * y) / np.sqrt(x ** 2 + y ** 2 + 1)))
    noisy = noisy_depth(rng, depth, K, cfg)
    inner = np.zeros_like(depth, bool)
    inner[3:-3, 3:-3] = True  # the normals at the image border come from one-sided differences
    below, above = inner & (incidence <= 77.0), inner & (incidence >= 79.0)
    assert below.sum() > 5000 and above.sum() > 5000, (below.sum(), above.sum())
    assert np.all(noisy[below] > 0), f"{int((noisy[below] == 0).sum())} pixels seen at <= 77 degrees lost"
    assert np.all(noisy[above] == 0), f"{int((noisy[above] > 0).sum())} pixels seen at >= 79 degrees kept"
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


def physics_settings(pool, physics: bool) -> dict:
    rand = RandomizationConfig(distractor_dir=str(pool), distractors=(2, 2), annotate_distractors=True, physics=physics)
    return dict(frames=2, test_frames=1, poison_rate=0.5, seed=4, size=(320, 240), randomization=rand)


@pytest.fixture(scope="module")
def settled(pool, tmp_path_factory):
    pytest.importorskip("pybullet")
    out = tmp_path_factory.mktemp("physics")
    render(out, **physics_settings(pool, physics=True))
    return out


@pytest.fixture(scope="module")
def unsettled(pool, tmp_path_factory):
    """The same frames placed without physics (quasi-static stable poses): the camera and draws are the same."""
    out = tmp_path_factory.mktemp("no_physics")
    render(out, **physics_settings(pool, physics=False))
    return out


@pytest.mark.slow
def test_physics_moves_the_objects_and_they_come_to_rest_on_the_table(settled, unsettled):
    """Dropped tilted and lifted, the objects end elsewhere than the quasi-static placement puts them; each one's lowest
    vertex then lies on the table (z = 0) within 1 mm, but for at most one leaning on another object; none sinks."""
    moved = []
    for sd in bop.find_scene_dirs(settled):
        sd0 = unsettled / sd.relative_to(settled)
        for i in bop.read_scene_gt(sd):
            cam, cam0 = bop.read_scene_camera(sd)[i], bop.read_scene_camera(sd0)[i]
            assert np.allclose(cam["R_w2c"], cam0["R_w2c"]) and np.allclose(cam["t_w2c_mm"], cam0["t_w2c_mm"])
            w, w0 = world_vertices_m(settled, sd, i), world_vertices_m(unsettled, sd0, i)
            assert set(w) >= {"target", "distractor 0", "distractor 1"}, sorted(w)
            for name in ("target", "trigger"):
                if name in w:
                    moved.append(np.abs(w[name] - w0[name]).max() * 1000.0)  # mm, same model, other pose
            lowest_mm = {n: v[:, 2].min() * 1000.0 for n, v in w.items()}
            assert min(lowest_mm.values()) > -1.0, f"{sd.name}/{i}: something sinks into the table {lowest_mm}"
            on_table = [n for n, z in lowest_mm.items() if abs(z) <= 1.0]
            assert len(on_table) >= len(w) - 1, f"{sd.name}/{i}: lowest vertices {lowest_mm} mm"
    # measured: 6.9 to 330 mm; with the settling step a no-op, 0.0 mm
    assert len(moved) >= 4 and min(moved) > 1.0, f"physics left objects where they were: moved {moved} mm"


def test_physics_settled_objects_do_not_interpenetrate(settled):
    from scipy.spatial import Delaunay
    root = settled
    for sd in bop.find_scene_dirs(root):
        for i in bop.read_scene_gt(sd):
            world = list(world_vertices_m(root, sd, i).values())
            for a in range(len(world)):
                for b in range(len(world)):
                    if a != b:
                        hull = Delaunay(world[b][np.random.default_rng(0).choice(len(world[b]), 800)])
                        inside = hull.find_simplex(world[a][::5]) >= 0
                        assert inside.mean() < 0.02, f"objects {a} and {b} interpenetrate"


@pytest.mark.slow
def test_physics_frames_are_deterministic_and_geometry_exact(settled, pool, tmp_path):
    render(tmp_path, **physics_settings(pool, physics=True))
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


def test_distractor_radius_bounds_the_clutter_and_default_keeps_the_fingerprint():
    """--distractor-radius-m: every distractor's centre lies within the radius of the target's; at the default 0.3 m
    the dataset fingerprint has no new key (datasets rendered before the option resume)."""
    from posepoison.render.dataset_job import RenderSettings
    from posepoison.render.randomize import DISTRACTOR_RADIUS_M, place_distractors
    cube = np.array([[x, y, z] for x in (-0.01, 0.01) for y in (-0.01, 0.01) for z in (0.0, 0.02)])
    stable = [([np.eye(3)], np.array([1.0]))] * 12
    for radius in (0.08, 0.3):
        poses, _ = place_distractors(np.random.default_rng(1), 12, (12, 12), stable, [cube] * 12,
                                     [(np.zeros(2), 0.03)], np.zeros(2), radius, 0.0)
        centres = np.array([T[:2, 3] for T in poses if T is not None])
        assert len(centres) >= 6
        assert np.linalg.norm(centres, axis=1).max() <= radius + 1e-9
    base = RenderSettings(scene="scenes/ycb_banana.xml", out="x").fingerprint_dict()
    assert "distractor_radius_m" not in base["randomization"] and DISTRACTOR_RADIUS_M == 0.3
    near = RenderSettings(scene="scenes/ycb_banana.xml", out="x",
                          randomization=RandomizationConfig(distractor_radius_m=0.15)).fingerprint_dict()
    assert near["randomization"]["distractor_radius_m"] == 0.15
