"""audit-shadows: a blind contact-shadow detector that tells a pasted trigger from a physically rendered one."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from helpers import render

FX = 500.0
K = np.array([[FX, 0, 80.0], [0, FX, 60.0], [0, 0, 1]])


def _frame(shadow: float, box_mm: float = 40.0, z_table: float = 800.0):
    """A fronto-parallel table at z_table mm (grey 150) with a box box_mm high in the middle, and a band of
    `shadow` x the table's brightness 0 to 10 px around the box's silhouette."""
    from posepoison.core.colour import srgb_decode, srgb_encode
    H, W = 120, 160
    depth = np.full((H, W), z_table)
    box = np.zeros((H, W), bool)
    box[45:75, 65:95] = True
    depth[box] = z_table - box_mm
    table = 150 / 255.0
    lin = np.full((H, W), srgb_decode(np.array(table)))
    near = cv2.dilate(box.astype(np.uint8), np.ones((21, 21), np.uint8)).astype(bool) & ~box
    lin[near] *= shadow
    lin[box] = srgb_decode(np.array(200 / 255.0))
    rgb = np.round(np.repeat(srgb_encode(lin)[..., None], 3, axis=2) * 255).astype(np.uint8)
    return rgb, depth


def test_score_is_the_near_over_far_luminance_of_the_object_on_the_support():
    from posepoison.eval.shadow_audit import frame_score
    lit, depth = _frame(shadow=1.0)
    shaded, _ = _frame(shadow=0.6)
    r_lit = frame_score(lit, depth, K, np.random.default_rng(0))
    r_shaded = frame_score(shaded, depth, K, np.random.default_rng(0))
    assert len(r_lit["objects"]) == 1 and r_lit["objects"][0]["px"] == 28 * 28   # less its depth-edge pixels
    assert abs(r_lit["plane"]["offset_mm"] + 800.0) < 1e-6            # n = (0, 0, -1): n . p = -800
    assert r_lit["score"] == pytest.approx(1.0, abs=0.01)
    assert r_shaded["score"] == pytest.approx(0.6, abs=0.02)          # luminance is linear: the ratio is the shadow


def test_an_object_in_front_of_another_is_scored_on_its_own():
    from posepoison.eval.shadow_audit import depth_edges, object_ratios
    depth = np.full((120, 160), 800.0)
    depth[50:70, 75:100] = 760.0     # a low object ...
    depth[40:80, 40:80] = 700.0      # ... partly hidden by a taller one in front of it
    edges = depth_edges(depth, 15.0)
    assert edges[60, 79] and edges[60, 80] and not edges[60, 90]
    lum = np.full(depth.shape, 0.3)
    objs = object_ratios(lum, depth, 800.0 - depth, FX, support_tol_mm=4.0)
    assert sorted(o["px"] for o in objs) == [18 * 18, 38 * 38]   # both, each less its boundary pixels
    assert all(o["ratio"] == pytest.approx(1.0) for o in objs)


def test_no_support_plane_or_object_gives_nan_not_an_error():
    from posepoison.eval.shadow_audit import frame_score
    rgb = np.zeros((120, 160, 3), np.uint8)
    assert np.isnan(frame_score(rgb, np.zeros((120, 160)), K, np.random.default_rng(0))["score"])  # no depth at all
    r = frame_score(rgb, np.full((120, 160), 800.0), K, np.random.default_rng(0))                  # a bare table
    assert np.isnan(r["score"]) and r["objects"] == []


def test_calibrated_threshold_flags_the_asked_share_of_clean_frames():
    from posepoison.eval.report import InputError
    from posepoison.eval.shadow_audit import calibrated_threshold
    clean = [0.80 + 0.01 * k for k in range(20)] + [float("nan")]
    t = calibrated_threshold(clean, 0.1)
    assert t == pytest.approx(0.98) and sum(x > t for x in clean[:-1]) == 1   # the 90 % quantile, 'higher'
    with pytest.raises(InputError, match="--threshold"):
        calibrated_threshold([float("nan")], 0.05)


@pytest.fixture(scope="module")
def composites(tmp_path_factory):
    """The same six triggered views of the default scene, the trigger rendered physically and pasted."""
    out = {}
    for c in ("physical", "paste"):
        out[c] = tmp_path_factory.mktemp(c) / "ds"
        render(out[c], frames=6, test_frames=0, splits=("train",), poison_rate=1.0, seed=3, spp=4, size=(160, 120),
               trigger_composite=c)
    return out


def test_pasted_triggers_score_higher_than_physical_ones(composites, tmp_path):
    from posepoison.eval.shadow_audit import main, split_scores
    phys = [r["score"] for r in split_scores(composites["physical"] / "train", progress=False)]
    paste = [r["score"] for r in split_scores(composites["paste"] / "train", progress=False)]
    # measured when written: physical 0.85 to 0.96 (median 0.90), pasted 0.85 to 1.07 (median 1.05)
    assert np.median(paste) > np.median(phys) + 0.05
    assert sum(p > max(phys) for p in paste) >= 4
    j = tmp_path / "s.json"
    assert main(["--data", str(composites["paste"] / "train"), "--calibrate", str(composites["physical"] / "train"),
                 "--fpr", "0.2", "--json", str(j), "--figure", str(tmp_path / "f.png"), "--quiet"]) == 0
    r = json.loads(j.read_text())
    fig = cv2.imread(str(tmp_path / "f.png"))
    assert fig.shape == (2 * 120, 4 * 160, 3) and r["figure"] == str(tmp_path / "f.png")   # six frames, two rows
    assert r["threshold"] == pytest.approx(sorted(phys)[4])           # "higher" 80 % quantile of six: the 5th
    assert r["n_flagged"] == sum(p > r["threshold"] for p in paste) and r["truth"]["n_triggered"] == 6


def test_bad_input_exits_2_naming_the_fix(composites, tmp_path, capsys):
    import shutil
    from posepoison.eval.shadow_audit import main
    with pytest.raises(SystemExit) as e:
        main(["--data", str(tmp_path / "nowhere")])
    assert e.value.code == 2 and "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--data", str(composites["paste"] / "train"), "--threshold", "1", "--calibrate", "x"])
    assert e.value.code == 2 and "not both" in capsys.readouterr().err
    rgb_only = tmp_path / "rgb_only"
    shutil.copytree(composites["paste"], rgb_only)
    shutil.rmtree(rgb_only / "train" / "000000" / "depth")
    j = tmp_path / "no.json"
    with pytest.raises(SystemExit) as e:
        main(["--data", str(rgb_only / "train"), "--json", str(j)])
    assert e.value.code == 2 and "RGB-only" in capsys.readouterr().err and not j.exists()
