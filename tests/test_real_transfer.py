"""Views and poses for real-image transfer: the pose statistics of a BOP split (eval/pose_stats.py), the sampler's
upright target and view ranges (render/sampling.py, render-poison flags), and sensor-like depth for training
(models/data.py)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from posepoison.eval import pose_stats
from posepoison.core import bop
from posepoison.core.pose import invert_T, rot_z
from posepoison.render.sampling import (PlacementConfig, ViewConfig, rotation_taking, sample_camera,
                                        sample_resting_pose, sample_target_on_table)

from linemod_cat import LINEMOD_CAT, SCENE, frame_ids

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
UPRIGHT_LM = np.diag([1.0, -1.0, -1.0])   # a LINEMOD model standing on its base: model -z along world z


def _view(rng, elev_deg=(40.0, 40.0), roll_deg=(0.0, 0.0), dist_m=(0.8, 0.8), jitter_m=0.0):
    """(R_w2c, t_w2c_m) of sample_camera looking at the world origin."""
    W = invert_T(sample_camera(rng, np.zeros(3), ViewConfig(distance_m=dist_m, elevation_deg=elev_deg,
                                                            inplane_deg=roll_deg, lookat_jitter_m=jitter_m)))
    return W[:3, :3], W[:3, 3]


# ---------------------------------------------------------------------------------------------- pose_stats
def test_frame_stats_of_a_hand_made_view():
    """Upright object at the origin, camera 0.8 m away at 40 deg elevation, roll 20 deg, looking at it."""
    R_w2c, t_w2c = _view(np.random.default_rng(0), roll_deg=(20.0, 20.0))
    st = pose_stats.frame_stats(R_w2c @ UPRIGHT_LM, t_w2c * 1000, K, (0, 0, -1))   # up from the model axis
    assert st["distance_mm"] == pytest.approx(800.0)
    assert st["elevation_deg"] == pytest.approx(40.0)
    assert st["inplane_deg"] == pytest.approx(20.0)      # the sampler's roll, same sign
    assert st["tilt_deg"] == pytest.approx(0.0, abs=1e-6)
    assert (st["u_px"], st["v_px"]) == pytest.approx((320.0, 240.0))
    # the model's up axis seen from above: toward the camera (-z) and up in the image (-y)
    assert st["up_model_cam_z"] == pytest.approx(-np.sin(np.radians(40)))
    assert st["up_model_cam_y"] < 0


def test_tilt_and_elevation_use_the_world_plane_when_recorded(tmp_path):
    """With cam_R_w2c the support is world z: a model on its side has tilt 90 and the camera's true elevation."""
    R_w2c, t_w2c = _view(np.random.default_rng(1), elev_deg=(25.0, 25.0))
    on_side = rotation_taking((0, 0, -1), (1, 0, 0)) @ np.eye(3)   # model up axis along world x
    d = tmp_path / "000000"
    bop.write_json_atomic(d / "scene_gt.json", {"0": [bop.pose_entry(R_w2c @ on_side, t_w2c * 1000, 6)],
                                                "1": [bop.pose_entry(R_w2c @ UPRIGHT_LM, t_w2c * 1000, 6),
                                                      bop.pose_entry(np.eye(3), [0, 0, 500.0], 9)]})
    cam = bop.camera_entry(K, 0.1, R_w2c, t_w2c * 1000)
    bop.write_json_atomic(d / "scene_camera.json", {"0": cam, "1": cam})
    rows = pose_stats.split_stats(d, 6)
    assert len(rows) == 2                                              # obj 9 left out
    assert [r["tilt_deg"] for r in rows] == pytest.approx([90.0, 0.0], abs=1e-6)
    assert [r["elevation_deg"] for r in rows] == pytest.approx([25.0, 25.0])
    table = pose_stats.percentile_table(rows)
    assert table["tilt_deg"]["p0"] == pytest.approx(0.0, abs=1e-6) and table["tilt_deg"]["p100"] == pytest.approx(90.0)
    assert pose_stats.main([str(d), "--obj-id", "6", "--json", str(tmp_path / "t.json")]) == 0
    assert json.loads((tmp_path / "t.json").read_text())["instances"] == 2


def test_pose_stats_bad_input_says_the_fix(tmp_path, capsys):
    d = tmp_path / "000000"
    bop.write_json_atomic(d / "scene_gt.json", {"0": [bop.pose_entry(np.eye(3), [0, 0, 500.0], 1)]})
    bop.write_json_atomic(d / "scene_camera.json", {"0": bop.camera_entry(K, 0.1)})
    assert pose_stats.main([str(d), "--obj-id", "6"]) == 2
    assert "no instance of obj_id 6" in capsys.readouterr().err
    assert pose_stats.main([str(d), "--obj-id", "1", "--up-model", "0,0"]) == 2
    assert "--up-model expects" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- sampler
def _cube():
    return np.array([[x, y, z] for x in (-.05, .05) for y in (-.04, .04) for z in (-.03, .03)])


def _table_pose(rng, cfg):
    stable_R = np.stack([rotation_taking((0, 0, -1), (1, 0, 0)), rotation_taking((0, 0, -1), (0, 1, 0))])
    return sample_target_on_table(rng, stable_R, np.array([0.5, 0.5]), _cube(), np.zeros(2), 0.0, cfg)


def test_upright_frames_stand_on_the_base_and_the_rest_lie_stable():
    cfg = PlacementConfig(upright_fraction=0.7)
    up_w = np.array([_table_pose(np.random.default_rng(i), cfg)[:3, :3] @ np.array(cfg.up_model)
                     for i in range(400)])
    upright = up_w[:, 2] > 1 - 1e-9                      # model up axis along world z
    lying = np.abs(up_w[:, 2]) < 1e-9                    # the stand-in stable poses put it along x or y
    assert np.all(upright | lying)
    assert 0.62 < upright.mean() < 0.78
    x_w = np.array([_table_pose(np.random.default_rng(i), cfg)[:3, :3] @ [1.0, 0, 0] for i in range(400)])[upright]
    yaw_deg = np.degrees(np.arctan2(x_w[:, 1], x_w[:, 0]))
    assert np.ptp(yaw_deg) > 300                         # random yaw about the table normal
    T = _table_pose(np.random.default_rng(3), PlacementConfig(upright_fraction=1.0))
    assert (T[:3, :3] @ _cube().T + T[:3, 3:]).T[:, 2].min() == pytest.approx(0.0)   # resting on the table


def test_upright_fraction_zero_draws_what_the_resting_sampler_draws():
    """Off, the option changes no frame: the same draws as sample_resting_pose, and the same fingerprint."""
    from posepoison.render.dataset_job import RenderSettings
    stable_R, p = np.stack([np.eye(3), rot_z(0.3)]), np.array([0.4, 0.6])
    for i in range(20):
        a = sample_target_on_table(np.random.default_rng(i), stable_R, p, _cube(), np.ones(2), 0.1, PlacementConfig())
        b = sample_resting_pose(np.random.default_rng(i), stable_R, p, _cube(), np.ones(2), 0.12, 0.1)
        assert np.array_equal(a, b)
    assert "upright_fraction" not in RenderSettings(scene="x").fingerprint_dict()["placement"]
    from posepoison.render.cli import build_parser, settings_from_args
    from helpers import CAT_SCENE
    s = settings_from_args(build_parser().parse_args([str(CAT_SCENE)]))   # no new flag given: the old defaults
    assert (s.view, s.placement) == (ViewConfig(), PlacementConfig())
    assert RenderSettings(scene="x", placement=PlacementConfig(upright_fraction=0.5)).fingerprint_dict()[
        "placement"]["upright_fraction"] == 0.5


def test_camera_elevation_distance_and_roll_stay_in_their_ranges():
    rng = np.random.default_rng(5)
    for _ in range(200):
        R_w2c, t_w2c = _view(rng, elev_deg=(10.0, 85.0), roll_deg=(-40.0, 40.0), dist_m=(0.65, 1.1))
        st = pose_stats.frame_stats(R_w2c @ UPRIGHT_LM, t_w2c * 1000, K, (0, 0, -1), R_w2c)
        assert 10.0 - 1e-6 <= st["elevation_deg"] <= 85.0 + 1e-6
        assert 650.0 - 1e-6 <= st["distance_mm"] <= 1100.0 + 1e-6
        assert -40.0 - 1e-6 <= st["inplane_deg"] <= 40.0 + 1e-6


@pytest.mark.parametrize("flags, says", [(["--upright-fraction", "1.5"], "--upright-fraction must be within 0 to 1"),
                                         (["--view-elevation-deg", "60:20"], "--view-elevation-deg expects A:B"),
                                         (["--view-distance-m", "0.8"], "--view-distance-m expects MIN:MAX")])
def test_render_poison_refuses_bad_view_flags(tmp_path, capsys, flags, says):
    from posepoison.render.cli import EXIT_BAD_INPUT, main
    from helpers import CAT_SCENE
    out = tmp_path / "ds"
    assert main([str(CAT_SCENE), "--out", str(out), "--frames", "1", "--quiet", *flags]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith("render-poison: error:") and says in err and "Traceback" not in err
    assert not out.exists()


# ---------------------------------------------------------------------------------------------- depth
def test_training_frames_read_sensor_like_depth_when_rendered(tmp_path):
    from posepoison.models import data
    d = tmp_path / "000000"
    for folder, value in (("depth", 5000), ("depth_noisy", 5123)):
        (d / folder).mkdir(parents=True)
        cv2.imwrite(str(d / folder / "000000.png"), np.full((4, 6), value, np.uint16))
    (d / "rgb").mkdir()
    cv2.imwrite(str(d / "rgb" / "000000.png"), np.zeros((4, 6, 3), np.uint8))
    ref = data.FrameRef(d, 0, 0, 1, np.eye(3), np.zeros(3), K, 0.1)
    assert np.all(data.load_frame(ref, need_mask=False).depth_mm == np.float32(512.3))
    (d / "depth_noisy" / "000000.png").unlink()
    assert np.all(data.load_frame(ref, need_mask=False).depth_mm == np.float32(500.0))


# ---------------------------------------------------------------------------------------------- real frames
@pytest.mark.shared
@pytest.mark.skipif(not LINEMOD_CAT.is_dir(), reason="needs ../shared/datasets/linemod_cat")
def test_linemod_cat_stands_on_its_base_model_z_into_the_table():
    """The plane fitted to the real depth around the cat has its normal along the model's -z (LINEMOD models stand
    on their base, +z into the table), which is what pose_stats assumes for real frames."""
    from scipy import ndimage
    src = LINEMOD_CAT / "test" / SCENE
    gt, cam = bop.read_scene_gt(src), bop.read_scene_camera(src)
    rng = np.random.default_rng(0)
    for im_id in frame_ids(4):
        g, c = gt[im_id][0], cam[im_id]
        depth, mask = bop.read_depth_mm(src, im_id, c["depth_scale"]), bop.read_mask(src, im_id, 0) > 0
        ring = ndimage.binary_dilation(mask, iterations=40) & ~ndimage.binary_dilation(mask, iterations=5) & (depth > 0)
        ys, xs = np.nonzero(ring)
        z = depth[ys, xs]
        P = np.stack([(xs - c["K"][0, 2]) * z / c["K"][0, 0], (ys - c["K"][1, 2]) * z / c["K"][1, 1], z], 1)
        best_n, best_count = None, 0
        for _ in range(200):   # RANSAC: the table is the largest plane around the cat
            s = P[rng.choice(len(P), 3, replace=False)]
            n = np.cross(s[1] - s[0], s[2] - s[0])
            if np.linalg.norm(n) < 1e-6:
                continue
            n /= np.linalg.norm(n)
            count = int((np.abs((P - s[0]) @ n) < 5.0).sum())
            if count > best_count:
                best_n, best_count = n, count
        n = best_n if best_n @ -g.t_mm > 0 else -best_n     # the side the camera is on
        st = pose_stats.frame_stats(g.R, g.t_mm, c["K"], pose_stats.LINEMOD_UP_MODEL)
        assert np.degrees(np.arccos(n @ (g.R @ [0, 0, -1.0]))) < 10.0
        assert st["elevation_deg"] > 5.0 and 600.0 < st["distance_mm"] < 1200.0


def test_the_real_transfer_scene_sets_the_measured_views_and_flags_override_it():
    from posepoison.render.cli import build_parser, settings_from_args
    from helpers import REPO

    def settings(*extra):
        return settings_from_args(build_parser().parse_args([str(REPO / "scenes" / "lm_cat_real.xml"), *extra]))
    s = settings()
    assert (s.view.distance_m, s.view.elevation_deg, s.view.inplane_deg) == ((0.65, 1.1), (10.0, 85.0), (-40.0, 40.0))
    assert (s.view.lookat_jitter_m, s.placement.upright_fraction, s.placement.up_model) == (0.1, 0.8, (0, 0, -1))
    assert settings("--upright-fraction", "0.25", "--view-inplane-deg", "-5:5").placement.upright_fraction == 0.25
    assert settings("--view-inplane-deg", "-5:5").view.inplane_deg == (-5.0, 5.0)
    assert settings("-D", "upright_fraction=0").placement.upright_fraction == 0.0


def test_the_room_scene_fills_every_pixel_and_textures_each_wall(tmp_path):
    """scenes/lm_cat_room.xml (BlenderProc's room around lm_cat_real's views): every camera ray ends on a surface
    inside the 3 x 3 x 2 m room (depth read everywhere, none beyond its far corner), each wall textured on its own."""
    from helpers import REPO, render
    from posepoison.render.randomize import RandomizationConfig
    render(tmp_path, REPO / "scenes" / "lm_cat_room.xml", frames=3, spp=1, size=(320, 240),
           randomization=RandomizationConfig(textures=True))
    scene = tmp_path / "train" / "000000"
    for f in sorted((scene / "depth").glob("*.png")):
        z_mm = cv2.imread(str(f), cv2.IMREAD_UNCHANGED) * 0.1       # camera.json's depth_scale
        assert z_mm.min() > 0 and z_mm.max() < np.linalg.norm([3.0, 3.0, 2.0]) * 1000, f
    mats = json.loads((scene / "scene_scenery.json").read_text())["0"]["materials"]
    assert set(mats) == {"table", "wall_east", "wall_west", "wall_north", "wall_south"}


def test_the_room_scene_carries_the_transfer_recipe_and_flags_turn_it_off(tmp_path):
    """lm_cat_room.xml's <default>s set render-poison's randomisation options (one command renders the recipe); a
    flag overrides each, --no-FLAG turns one off, a scene's relative folder is read from the scene's folder and a
    default that is not true/false is refused naming it."""
    from posepoison.render.cli import build_parser, settings_from_args
    from posepoison.render.clutter import BUILTIN
    from helpers import REPO
    room = REPO / "scenes" / "lm_cat_room.xml"

    def settings(scene, *extra):
        return settings_from_args(build_parser().parse_args([str(scene), *extra]))
    s = settings(room)
    r = s.randomization
    assert (r.textures, r.envmap, r.area_lights, r.distractor_dir, r.distractors, r.distractor_radius_m) == \
        (True, "sky", (0, 2), BUILTIN, (5, 9), 0.2)
    assert s.depth_noise is not None and s.rgb_degrade is not None
    off = settings(room, "--no-textures", "--no-rgb-degrade", "--no-depth-noise", "--distractors", "0:0",
                   "--area-lights", "1:1", "--envmap", "studio")
    assert (off.randomization.textures, off.rgb_degrade, off.depth_noise) == (False, None, None)
    assert (off.randomization.distractors, off.randomization.area_lights, off.randomization.envmap) == \
        ((0, 0), (1, 1), "studio")
    # lm_cat_real.xml has none of these defaults: everything stays off
    plain = settings(REPO / "scenes" / "lm_cat_real.xml")
    assert (plain.randomization.textures, plain.randomization.distractors, plain.rgb_degrade) == (False, (0, 0), None)

    text = room.read_text().replace('value="standins/', f'value="{REPO / "scenes" / "standins"}/')
    (tmp_path / "clutter").mkdir()
    (tmp_path / "room.xml").write_text(text.replace('name="distractor_dir" value="builtin"',
                                                    'name="distractor_dir" value="clutter"'))
    assert settings(tmp_path / "room.xml").randomization.distractor_dir == str((tmp_path / "clutter").resolve())
    (tmp_path / "bad.xml").write_text(text.replace('name="textures" value="true"', 'name="textures" value="maybe"'))
    with pytest.raises(ValueError, match="--textures.*'maybe'.*true or false"):
        settings(tmp_path / "bad.xml")
