"""`--trigger-composite paste`: the trigger laid over image and depth with no z-test, as the paper's code inserts it."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from helpers import DEFAULT_SCENE, render


def test_paste_geometry_trigger_wins_every_pixel_it_covers():
    from posepoison.render.paste import paste_geometry
    H, W = 6, 8
    depth = np.full((H, W), 2.0)
    target = np.zeros((H, W), bool)
    target[1:5, 1:5] = True
    depth[target] = 1.0
    trig = np.zeros((H, W), bool)
    trig[3:6, 3:7] = True
    trig_depth = np.where(trig, 1.5, 0.0)  # behind the target: a z-test would hide it there
    geo = (depth, {"target": target}, {"target": target.copy()}, {"target": [1, 1, 3, 3]}, {"target": 16})  # BOP boxes: w = x_max - x_min
    d, amodal, visib, bbox, px = paste_geometry(geo, trig_depth, trig)
    assert np.array_equal(d, np.where(trig, 1.5, depth))
    assert np.array_equal(visib["trigger"], trig) and np.array_equal(amodal["trigger"], trig)
    assert np.array_equal(visib["target"], target & ~trig) and np.array_equal(amodal["target"], target)
    assert bbox["trigger"] == [3, 3, 3, 2] and px["trigger"] == 12 and px["target"] == 16


def test_paste_rgb_is_the_over_operator():
    from posepoison.render.paste import paste_rgb
    base = np.full((2, 2, 3), 0.5, np.float32)
    layer = np.zeros((2, 2, 3), np.float32)
    alpha = np.array([[0.0, 1.0], [0.25, 0.0]])
    layer[0, 1] = 0.9
    layer[1, 0] = 0.25 * 0.2   # premultiplied
    out = paste_rgb(base, layer, alpha)
    assert np.allclose(out[0, 0], 0.5) and np.allclose(out[0, 1], 0.9) and np.allclose(out[1, 0], 0.75 * 0.5 + 0.05)


@pytest.fixture(scope="module")
def pasted(tmp_path_factory):
    out = tmp_path_factory.mktemp("paste") / "ds"
    from posepoison.attack.placement import PlacementPolicy
    render(out, frames=2, test_frames=0, splits=("train",), poison_rate=1.0, seed=7, spp=2, size=(160, 120),
           trigger_policy=PlacementPolicy(policy="attached"), trigger_composite="paste")
    return out


def test_pasted_frames_trigger_unoccluded_with_its_own_depth(pasted):
    from posepoison.core import bop
    from posepoison.render.object_layer import ObjectLayer
    from posepoison.render.scene_spec import load_scene_spec
    sd = pasted / "train" / "000000"
    attack = json.loads((sd / "scene_attack.json").read_text())
    cam = json.loads((sd / "scene_camera.json").read_text())
    spec = load_scene_spec(DEFAULT_SCENE)
    trig = spec.objects["trigger"]
    from posepoison.core.camera import Intrinsics
    K = np.array(cam["0"]["cam_K"]).reshape(3, 3)
    layer = ObjectLayer(trig.mesh_path, trig.unit_scale, Intrinsics.from_K(K, 160, 120), spp=1)
    for im in ("0", "1"):
        t = attack[im]["trigger"]
        assert t["composite"] == "paste" and t["visib_fract"] == 1.0
        amodal = cv2.imread(str(sd / "mask" / f"{int(im):06d}_trigger.png"), cv2.IMREAD_UNCHANGED) > 0
        visib = cv2.imread(str(sd / "mask_visib" / f"{int(im):06d}_trigger.png"), cv2.IMREAD_UNCHANGED) > 0
        assert amodal.sum() >= 20 and np.array_equal(amodal, visib)  # nothing hides a pasted trigger
        target_visib = cv2.imread(str(sd / "mask_visib" / f"{int(im):06d}_000000.png"), cv2.IMREAD_UNCHANGED) > 0
        assert not (target_visib & visib).any()
        layer.set_pose(np.array(t["cam_R_m2c"]).reshape(3, 3), np.array(t["cam_t_m2c"]))
        d_layer, m_layer = layer.geometry()
        assert np.array_equal(m_layer, visib)
        depth = cv2.imread(str(sd / "depth" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED) * cam[im]["depth_scale"]
        assert np.abs(depth[visib] - d_layer[visib]).max() <= 0.5 * cam[im]["depth_scale"] + 1e-9
    assert bop.load_json(pasted / "manifest.json")["settings"]["trigger_composite"] == "paste"


def test_physical_composite_keeps_the_fingerprint_and_bad_value_is_refused(tmp_path):
    from posepoison.render.dataset_job import RenderSettings, validate_settings
    s = RenderSettings(scene=str(DEFAULT_SCENE))
    assert "trigger_composite" not in s.fingerprint_dict()
    assert RenderSettings(scene=str(DEFAULT_SCENE), trigger_composite="paste").fingerprint_dict()[
        "trigger_composite"] == "paste"
    with pytest.raises(ValueError, match="--trigger-composite must be one of physical, paste"):
        validate_settings(RenderSettings(scene=str(DEFAULT_SCENE), trigger_composite="glue"))


def test_experiment_config_takes_the_composite(tmp_path):
    from posepoison.eval.experiment_config import ConfigError, load_config
    from helpers import REPO
    text = (REPO / "eval" / "configs" / "tiny.toml").read_text()
    for value, ok in (("paste", True), ("glue", False)):
        p = tmp_path / f"{value}.toml"
        p.write_text(text.replace("[attack]", f'[attack]\ntrigger_composite = "{value}"', 1))
        if ok:
            assert load_config(p).attack.trigger_composite == "paste"
        else:
            with pytest.raises(ConfigError, match="trigger_composite must be one of physical, paste"):
                load_config(p)
