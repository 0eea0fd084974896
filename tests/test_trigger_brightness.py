"""--trigger-brightness: the trigger's own colours scaled in triggered frames; geometry, clean frames and every other
draw as without it; recorded; refused where it cannot apply."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from posepoison.attack.placement import PlacementPolicy
from posepoison.core import bop
from posepoison.render.dataset_job import RenderSettings, validate_settings

from helpers import REPO, render

KW = dict(frames=2, test_frames=0, poison_rate=0.5, seed=3, size=(160, 120), splits=("train",))


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """The same two training frames (one clean, one triggered) as modelled and with the trigger at 0.4 x its colours."""
    root = tmp_path_factory.mktemp("brightness")
    render(root / "plain", **KW)
    render(root / "dark", trigger_policy=PlacementPolicy(trigger_brightness=(0.4, 0.4)), **KW)
    return root / "plain" / "train" / "000000", root / "dark" / "train" / "000000"


def frames(sd):
    att = bop.read_scene_attack(sd)
    return [i for i in sorted(att) if not att[i].triggered], [i for i in sorted(att) if att[i].triggered]


def test_clean_frames_and_geometry_unchanged(pair):
    a, b = pair
    clean, trig = frames(a)
    assert (clean, trig) == frames(b) and len(clean) == 1 and len(trig) == 1
    for name in ("rgb", "depth", "mask", "mask_visib"):
        for fa in sorted((a / name).iterdir()):
            fb = b / name / fa.name
            if name == "rgb" and fa.stem == f"{trig[0]:06d}":
                continue
            assert fa.read_bytes() == fb.read_bytes(), f"{name}/{fa.name} differs"
    for js in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json"):
        assert (a / js).read_bytes() == (b / js).read_bytes(), js


def test_triggered_frame_darkens_the_trigger_and_records_it(pair):
    a, b = pair
    i = frames(a)[1][0]
    tm = bop.read_mask(a, i, bop.TRIGGER_MASK_SUFFIX, visib=True)
    assert tm.sum() >= 20
    ca, cb = bop.read_rgb(a, i)[tm].astype(float).mean(), bop.read_rgb(b, i)[tm].astype(float).mean()
    # 0.4 x the albedo: direct light 0.4 x, in sRGB about 0.67 x (its own interreflection darker still)
    assert 0.5 < cb / ca < 0.8, (ca, cb)
    target = bop.read_mask(a, i, 0, visib=True) & ~tm
    ta, tb = bop.read_rgb(a, i)[target].astype(float).mean(), bop.read_rgb(b, i)[target].astype(float).mean()
    assert abs(tb / ta - 1) < 0.05, (ta, tb)  # only light bounced off the trigger changes there
    rec_a, rec_b = bop.read_scene_attack(a)[i].trigger, bop.read_scene_attack(b)[i].trigger
    assert "brightness" not in rec_a and rec_b["brightness"] == pytest.approx(0.4)


def test_default_keeps_the_fingerprint_and_bad_ranges_are_refused():
    s = RenderSettings(scene="scenes/ycb_banana.xml")
    assert "trigger_brightness" not in s.fingerprint_dict()["trigger_policy"]
    assert "trigger_brightness" not in PlacementPolicy().to_dict()
    assert PlacementPolicy(trigger_brightness=(0.3, 1.0)).to_dict()["trigger_brightness"] == (0.3, 1.0)
    for bad in ((0.0, 1.0), (1.0, 0.5), (0.5, 5.0), (float("nan"), 1.0)):
        with pytest.raises(ValueError, match="--trigger-brightness"):
            PlacementPolicy(trigger_brightness=bad)
    with pytest.raises(ValueError, match="paste"):
        validate_settings(RenderSettings(scene="scenes/ycb_banana.xml", trigger_composite="paste",
                                         trigger_policy=PlacementPolicy(trigger_brightness=(0.5, 1.0))))


def test_cli_refuses_a_bad_range(tmp_path):
    out = tmp_path / "ds"
    r = subprocess.run([sys.executable, "-m", "posepoison.render.cli", str(REPO / "scenes" / "ycb_banana.xml"),
                        "--out", str(out), "--frames", "1", "--trigger-brightness", "0:1"],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2, r.stderr
    assert "--trigger-brightness" in r.stderr and not out.exists()


def test_a_trigger_without_colours_is_refused_before_rendering(tmp_path):
    import trimesh
    plain = tmp_path / "plain_box.obj"
    trimesh.creation.box((0.06, 0.04, 0.03)).export(plain)   # no vertex colours, no material
    out = tmp_path / "ds"
    r = subprocess.run([sys.executable, "-m", "posepoison.render.cli", str(REPO / "scenes" / "ycb_banana.xml"),
                        "--out", str(out), "--frames", "2", "--poison-rate", "0.5", "--size", "160x120", "--spp",
                        "2", "-D", f"trigger_mesh={plain}", "--trigger-brightness", "0.5:1"],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2, r.stderr
    assert "--trigger-brightness" in r.stderr and "neither vertex colours nor a bitmap texture" in r.stderr
    assert not out.exists()


def test_run_experiment_gives_it_to_the_renders_not_to_the_real_copies_placement():
    """The renders' policy takes [attack] trigger_brightness; the policy for poison-bop's copies of real frames keeps
    the photograph's own brightness (poison-bop's jitter reaches only its training copies: test_experiment_inserted)."""
    from posepoison.eval.experiment import attack_policy
    from posepoison.eval.experiment_config import AttackCfg
    a = AttackCfg(trigger_brightness=(0.25, 1.0))
    assert attack_policy(a, "table").trigger_brightness == (0.25, 1.0)
    assert not attack_policy(a, "table", renders=False).varies_brightness  # the photo's brightness instead
