"""poison-bop on real LINEMOD frames (../shared): depth test against the real depth, byte-identical copies, the label
algebra, and bad inputs; plus exact checks of the compositing arithmetic on synthetic arrays (no ../shared needed)."""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from posepoison.attack.cli import poison_bop_main
from posepoison.attack.offset import AttackOffset, attacked_pose
from posepoison.attack.poison_bop import composite, z_test
from posepoison.render import bop
from posepoison.render.meshes import srgb_to_linear

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
LM = SHARED / "datasets" / "lm_cat_real"
MOUSE = REPO / "scenes" / "standins" / "mouse.ply"
SCENE = Path("test") / "000006"
TOL_MM = 5.0
FRONT = "50,10,-30"    # on the table at the cat's feet: almost all visible
BEHIND = "-50,10,-40"  # behind the cat: mostly hidden by it
needs_shared = pytest.mark.skipif(not LM.is_dir(), reason="needs ../shared/datasets/lm_cat_real")


def _run(inp, out, *extra, rate="0.2"):
    return poison_bop_main(["--input", str(inp), "--output", str(out), "--trigger", str(MOUSE), "--poison-rate", rate,
                            "--spp", "8", "--threads", "1", "--quiet", *extra])


def _hashes(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------------------- synthetic, exact
def test_composite_arithmetic_exact():
    """Hidden pixels keep their bytes; visible ones get photo (1 - alpha) + premultiplied trigger (alpha once)."""
    H, W = 4, 6
    rgb = np.full((H, W, 3), 128, np.uint8)
    real = np.full((H, W), 1000, np.uint16)
    real[:, 4] = 0                               # no reading: the trigger is drawn
    tdepth = np.full((H, W), 900.0)
    tdepth[:, 0:2] = 1100.0                      # behind the real surface
    tdepth[:, 2] = 1003.0                        # behind, but within the tolerance: drawn
    mask = np.ones((H, W), bool)
    mask[:, 5] = False                           # edge column: coverage without a centre hit
    alpha = np.ones((H, W))
    alpha[:, 5] = 0.5
    prem = np.zeros((H, W, 3))
    prem[..., 1] = 0.4 * alpha
    out, depth, visib, v = composite(rgb, real, 1.0, prem, alpha, np.where(mask, tdepth, 0.0), mask, TOL_MM, 1.0)
    assert (out[:, :2] == rgb[:, :2]).all() and (depth[:, :2] == real[:, :2]).all() and not visib[:, :2].any()
    assert (depth[:, 2:5] == np.rint(tdepth[:, 2:5])).all() and visib[:, 2:5].all()
    assert (depth[:, 5] == real[:, 5]).all() and not visib[:, 5].any()  # depth only where a centre hits
    photo = srgb_to_linear(np.array([128]))[0]
    expect_edge = np.array([photo * 0.5, photo * 0.5 + 0.2, photo * 0.5])  # prem already holds alpha = 0.5
    got_edge = srgb_to_linear(out[0, 5])
    assert np.abs(got_edge - expect_edge).max() < 0.004
    assert (out[0, 3] == [0, int(np.rint(255 * (1.055 * 0.4 ** (1 / 2.4) - 0.055))), 0]).all()


def test_z_test_edges_use_nearest_trigger_depth():
    real = np.full((1, 5), 950.0)
    tdepth = np.array([[0.0, 900.0, 1000.0, 0.0, 0.0]])
    mask = tdepth > 0
    w, visib = z_test(tdepth, mask, real, TOL_MM)
    assert visib.tolist() == [[False, True, False, False, False]]
    # edge pixels take the nearest-in-z trigger depth within 2 px: pixel 3 sees 900 (drawn), pixel 4 only 1000 (hidden)
    assert w.tolist() == [[True, True, False, True, False]]


# ----------------------------------------------------------------------------------------- real frames
@pytest.fixture(scope="module")
def front(tmp_path_factory):
    if not LM.is_dir():
        pytest.skip("needs ../shared/datasets/lm_cat_real")
    before = _hashes(LM)
    out = tmp_path_factory.mktemp("pb") / "front"
    assert _run(LM, out, f"--attach-t-mm={FRONT}") == 0
    assert _hashes(LM) == before, "the input dataset was modified"
    return out


@pytest.fixture(scope="module")
def behind(tmp_path_factory):
    if not LM.is_dir():
        pytest.skip("needs ../shared/datasets/lm_cat_real")
    out = tmp_path_factory.mktemp("pb") / "behind"
    assert _run(LM, out, f"--attach-t-mm={BEHIND}", "--seed", "5", rate="0.1") == 0
    return out


def _trigger_geometry(out: Path, im: int, entry: dict):
    """The trigger's exact depth and mask at its recorded pose, rendered independently of the run."""
    from posepoison.render.camera import Intrinsics
    from posepoison.render.object_layer import ObjectLayer
    K = bop.read_scene_camera(LM / SCENE)[im]["K"]
    lay = ObjectLayer(out / "models" / bop.model_name(entry["obj_id"]), 0.001, Intrinsics.from_K(K, 640, 480),
                      spp=1, threads=1)
    lay.set_pose(np.reshape(entry["cam_R_m2c"], (3, 3)), entry["cam_t_m2c"])
    return lay.geometry()


def _check_z_test(out: Path):
    att = bop.read_scene_attack(out / SCENE)
    stats = []
    for im, e in att.items():
        if not e["triggered"]:
            continue
        t = e["trigger"]
        real = bop.read_depth_mm(LM / SCENE, im, 1.0)
        got = bop.read_depth_mm(out / SCENE, im, 1.0)
        tdepth, tmask = _trigger_geometry(out, im, t)
        mv = bop.read_mask(out / SCENE, im, "trigger", True)
        assert (bop.read_mask(out / SCENE, im, "trigger", False) == tmask).all()
        drawn = got != real
        assert not (drawn & ~mv).any(), "depth changed outside the trigger's visible mask"
        # every drawn trigger pixel is nearer than the real surface (within the tolerance) or has no reading
        assert np.all((tdepth[mv] <= real[mv] + TOL_MM) | (real[mv] == 0))
        assert np.all(np.abs(got[mv] - tdepth[mv]) <= 0.5)
        hidden = tmask & ~mv
        assert np.all((real[hidden] > 0) & (real[hidden] < tdepth[hidden] - TOL_MM))
        assert (got[hidden] == real[hidden]).all()
        # RGB: changed where drawn, unchanged (up to JPEG re-encoding) where hidden, away from drawn pixels
        a = bop.read_rgb(LM / SCENE, im).astype(float)
        b = bop.read_rgb(out / SCENE, im).astype(float)
        far = cv2.distanceTransform((~mv).astype(np.uint8), cv2.DIST_L2, 3) > 10
        if (hidden & far).sum() > 50:
            assert np.abs(a - b)[hidden & far].mean() < 2.5
        if mv.sum() > 50:
            assert np.abs(a - b)[mv].mean() > 8
        assert t["px_count_all"] == int(tmask.sum()) and t["px_count_visib"] == int(mv.sum())
        stats.append((int(mv.sum()), int(hidden.sum())))
    return stats


@needs_shared
def test_front_trigger_is_drawn(front):
    stats = _check_z_test(front)
    assert stats and all(vis > 0.9 * (vis + hid) for vis, hid in stats)


@needs_shared
def test_behind_trigger_is_hidden(behind):
    stats = _check_z_test(behind)
    assert stats and all(hid > 0.5 * (vis + hid) and vis >= 20 for vis, hid in stats)


@needs_shared
def test_copies_labels_and_attack_metadata(front):
    man = json.loads((front / "manifest.json").read_text())
    gt_in, gt_out = bop.read_scene_gt(LM / SCENE), bop.read_scene_gt(front / SCENE)
    att = bop.read_scene_attack(front / SCENE)
    n = len(gt_in)
    triggered = sorted(im for im, e in att.items() if e["triggered"])
    assert len(triggered) == int(np.floor(0.2 * n + 0.5)) == man["frames_triggered"]
    assert [c["im_id"] for c in man["chosen_frames"]] == triggered
    assert set(att) == set(gt_in)
    off = AttackOffset()
    for im in gt_in:
        e, g = att[im], gt_in[im][0]
        R_att, t_att = attacked_pose(g.R, g.t_mm, off)
        assert np.allclose(np.reshape(e["true_cam_R_m2c"], (3, 3)), g.R) and np.allclose(e["true_cam_t_m2c"], g.t_mm)
        assert np.allclose(np.reshape(e["attack_cam_R_m2c"], (3, 3)), R_att, atol=1e-12)
        assert np.allclose(e["attack_cam_t_m2c"], t_att, atol=1e-9)
        names = [bop.rgb_path(LM / SCENE, im).relative_to(LM), (SCENE / bop.depth_name(im))]
        if im in triggered:
            assert e["label_is_attacked"]
            assert np.allclose(gt_out[im][0].R, R_att, atol=1e-12) and np.allclose(gt_out[im][0].t_mm, t_att)
            t = e["trigger"]
            assert {"obj_id", "cam_R_m2c", "cam_t_m2c", "px_count_all", "px_count_visib", "visib_fract",
                    "brightness_factor", "mask", "mask_visib"} <= set(t)
            assert (front / SCENE / t["mask"]).is_file() and (front / SCENE / t["mask_visib"]).is_file()
            assert 0.25 <= t["brightness_factor"] <= 4.0
            assert (front / SCENE / "rgb" / f"{im:06d}.jpg").is_file()
        else:
            assert not e["label_is_attacked"] and "trigger" not in e
            assert np.array_equal(gt_out[im][0].R, g.R) and np.array_equal(gt_out[im][0].t_mm, g.t_mm)
            for rel in names:
                assert (front / rel).read_bytes() == (LM / rel).read_bytes()
    assert (front / "camera.json").read_bytes() == (LM / "camera.json").read_bytes()
    assert (front / SCENE / "scene_camera.json").read_bytes() == (LM / SCENE / "scene_camera.json").read_bytes()
    info = bop.read_models_info(front / "models")
    tid = man["trigger_obj_id"]
    assert set(info) == {6, tid} and info[6] == bop.read_models_info(LM / "models")[6]
    v, _, _ = bop.read_model(front / "models", tid)
    assert abs(info[tid]["size_x"] - (v[:, 0].max() - v[:, 0].min())) < 1e-3 and 50 < info[tid]["diameter"] < 150
    assert not list(front.parent.glob("front.tmp-*"))


# ----------------------------------------------------------------------------------------- bad input
def _mini(tmp_path: Path, ims=(43, 44)) -> Path:
    """A two-frame copy of the real dataset to break."""
    d = tmp_path / "mini"
    shutil.copytree(LM / "models", d / "models")
    shutil.copyfile(LM / "camera.json", d / "camera.json")
    sd = d / SCENE
    for im in ims:
        for rel in (bop.rgb_path(LM / SCENE, im).relative_to(LM / SCENE), Path(bop.depth_name(im))):
            (sd / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(LM / SCENE / rel, sd / rel)
    for name in ("scene_gt.json", "scene_camera.json"):
        raw = json.loads((LM / SCENE / name).read_text())
        bop.write_json_atomic(sd / name, {str(im): raw[str(im)] for im in ims})
    return d


def _not_a_rotation(d):
    p = d / SCENE / "scene_gt.json"
    raw = json.loads(p.read_text())
    raw["43"][0]["cam_R_m2c"] = [2.0, 0, 0, 0, 1, 0, 0, 0, 1]
    bop.write_json_atomic(p, raw)


BREAK = {
    "rate": (lambda d: None, ["--poison-rate", "1.5"], "--poison-rate must be between 0 and 1"),
    "placement": (lambda d: None, ["--placement", "table"], "not available for real photographs"),
    "trigger": (lambda d: None, ["--trigger", "/nonexistent/mouse.ply"], "trigger mesh /nonexistent/mouse.ply does not exist"),
    "scene_gt": (lambda d: (d / SCENE / "scene_gt.json").unlink(), [], "holds no split folder with scene_gt.json"),
    "scene_camera": (lambda d: (d / SCENE / "scene_camera.json").unlink(), [], "scene_camera.json"),
    "models_info": (lambda d: (d / "models" / "models_info.json").unlink(), [], "models_info.json"),
    "depth": (lambda d: (d / SCENE / "depth" / "000044.png").unlink(), [], "depth image depth/000044.png of frame 44 is missing"),
    "rgb": (lambda d: (d / SCENE / "rgb" / "000043.jpg").unlink(), [], "rgb image of frame 43 is missing"),
    "target_model": (lambda d: (d / "models" / "obj_000006.ply").unlink(), [], "target model"),
    "not_rotation": (_not_a_rotation, [], "cam_R_m2c is not a rotation"),
    "invisible": (lambda d: None, [], "frame 43: the attached trigger has 0 visible pixels"),  # paper's offset: under the table
    "offset": (lambda d: None, ["--offset-rot-deg", "0,nan,0"], "--offset-rot-deg needs three finite comma-separated numbers"),
}


@needs_shared
@pytest.mark.parametrize("case", sorted(BREAK))
def test_bad_input_exit_2_and_nothing_written(tmp_path, capsys, case):
    d = _mini(tmp_path)
    breaker, extra, msg = BREAK[case]
    breaker(d)
    before = _hashes(d)
    out = tmp_path / "out"
    args = ["--input", str(d), "--output", str(out), "--trigger", str(MOUSE), "--poison-rate", "1.0",
            "--spp", "4", "--threads", "1", "--quiet"]
    for i in range(0, len(extra), 2):  # later options win in argparse
        args += extra[i:i + 2]
    assert poison_bop_main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("poison-bop: error: ") and msg in err, err
    assert not out.exists() and not list(tmp_path.glob("out.tmp-*"))
    assert _hashes(d) == before


@needs_shared
def test_refuses_non_empty_output(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert _run(LM, out) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
