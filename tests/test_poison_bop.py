"""poison-bop: the depth test against the input's depth, byte-identical copies, the label algebra, the output folder
(no render bookkeeping, modes, temporaries of killed runs) and bad inputs, on a synthetic BOP dataset
(tests/synthetic_bop.py, no ../shared needed); exact checks of the compositing arithmetic on synthetic arrays; and the
same depth test on a few real LINEMOD frames of ../shared/datasets/linemod_cat (marked `shared`)."""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import synthetic_bop
from posepoison.render.poison_bop_cli import poison_bop_main
from posepoison.attack.offset import AttackOffset, attacked_pose
from posepoison.render.poison_bop import FAULT_ENV, FORMAT, composite, z_test
from posepoison.core import bop
from posepoison.core.colour import srgb_to_linear
from posepoison.render.manifest import folder_sha256
from posepoison.core.pose import axis_angle_to_R

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
LM = SHARED / "datasets" / "linemod_cat"
PAPER_MOUSE = SHARED / "assets" / "6dattack_mouse" / "mouse.gltf"
MOUSE = REPO / "scenes" / "standins" / "mouse.ply"  # 80 x 83 x 30 mm, base at z = 0; attached turned 180 deg about y
TOL_MM = 5.0

# Synthetic: the L block (x, y within 40 and 45 mm, z within 15 mm) faces the camera (model z ~ camera z) at about
# 520 mm before a background plane at about 900 mm. The mouse, attached turned over, spans z - 30 mm to z in the
# block's frame: in front of the block at z = -20, behind it (mostly hidden) at z = 50, behind the background at 600.
SYN = Path("train") / "000000"
SYN_POSES = [(axis_angle_to_R(np.array(rv)), np.array(t)) for rv, t in (
    ((0.10, -0.15, 0.0), (0.0, 0.0, 520.0)), ((-0.12, 0.08, 0.3), (30.0, -20.0, 500.0)),
    ((0.05, 0.12, -0.4), (-35.0, 15.0, 540.0)), ((0.0, -0.1, 1.2), (10.0, 25.0, 480.0)),
    ((0.15, 0.0, -1.0), (-20.0, -25.0, 530.0)), ((-0.08, -0.06, 2.0), (25.0, 10.0, 510.0)))]
SYN_FRONT, SYN_BEHIND, SYN_INVISIBLE = "0,0,-20", "0,0,50", "0,0,600"
HOLE_COLS = slice(315, 325)  # a band of the synthetic depth with no sensor reading (0): the trigger is drawn there

# linemod_cat (model z points into the table, which is at z = +58.7 mm): frames where the camera looks along the
# cat's +x axis, so x = +90 mm on the table is between the cat and the camera, x = -75 mm behind the cat.
LM_SCENE = Path("test") / "000006"
LM_IMS = (0, 142, 240, 385)
LM_FRONT, LM_BEHIND = "90,0,58", "-75,0,58"


def _run(inp, out, *extra, rate="0.5", trigger=MOUSE):
    return poison_bop_main(["--data", str(inp), "--out", str(out), "--trigger", str(trigger), "--poison-rate",
                            rate, "--spp", "4", "--threads", "1", "--quiet", *extra])


def _hashes(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _synthetic(root: Path, n: int = len(SYN_POSES)) -> Path:
    """The synthetic dataset with camera.json and a band without depth readings."""
    synthetic_bop.build_dataset(root, poses=SYN_POSES[:n], attack_garbage=False)
    bop.write_json_atomic(root / "camera.json", bop.dataset_camera_entry(synthetic_bop.LM_K, 640, 480))
    for im in range(n):
        p = root / SYN / bop.depth_name(im)
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        d[:, HOLE_COLS] = 0
        bop.write_bytes_atomic(p, bop.encode_png(d))
    return root


def _to_jpeg(root: Path) -> None:
    """Colour as JPEG, as real datasets (LINEMOD) ship it."""
    for png in sorted((root / SYN / "rgb").glob("*.png")):
        bop.write_bytes_atomic(png.with_suffix(".jpg"), bop.encode_jpg(bop.read_rgb(root / SYN, int(png.stem)), 95))
        png.unlink()


def _add_render_bookkeeping(root: Path) -> None:
    """What a render-poison dataset holds beside its BOP data: done-files, shard locks, per-frame hashes, a manifest
    claiming completeness, a stale temporary file."""
    bop.write_json_atomic(root / ".done" / "train_000000.json", {"sha256": "0" * 64})
    (root / ".locks").mkdir()
    (root / ".locks" / "train_000000.lock").write_bytes(b"")
    bop.write_json_atomic(root / SYN / bop.SHA_FILE, {"frames": {}, "scene": {}})
    bop.write_json_atomic(root / "manifest.json", {"format": "posepoison-bop/1", "complete": True,
                                                   "shards": {"train/000000": "0" * 64},
                                                   "splits": {"train": {"frames": 6, "shards": 1}},
                                                   "settings": {"frames_per_shard": 50}})
    (root / SYN / ".scene_gt.json.abcd.tmp").write_bytes(b"half")


def _sensor_depth_u16(exact_u16: np.ndarray) -> np.ndarray:
    """A stand-in for render-poison's depth_noisy/: the exact depth 7 units deeper, every 5th row without reading."""
    d = np.where(exact_u16 > 0, exact_u16.astype(np.int64) + 7, 0).astype(np.uint16)
    d[::5] = 0
    return d


def _add_sensor_depth(root: Path) -> None:
    for p in sorted((root / SYN / "depth").glob("*.png")):
        d = _sensor_depth_u16(cv2.imread(str(p), cv2.IMREAD_UNCHANGED))
        bop.write_bytes_atomic(root / SYN / bop.sensor_depth_name(int(p.stem)), bop.encode_png(d))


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


# ----------------------------------------------------------------------------------------- depth test, checked
def _trigger_geometry(out: Path, scene: Path, im: int, entry: dict):
    """The trigger's exact depth and mask at its recorded pose, rendered independently of the run."""
    from posepoison.core.camera import Intrinsics
    from posepoison.render.object_layer import ObjectLayer
    K = bop.read_scene_camera(out / scene)[im]["K"]
    lay = ObjectLayer(out / "models" / bop.model_name(entry["obj_id"]), 0.001, Intrinsics.from_K(K, 640, 480),
                      spp=1, threads=1)
    lay.set_pose(np.reshape(entry["cam_R_m2c"], (3, 3)), entry["cam_t_m2c"])
    return lay.geometry()


def _check_z_test(inp: Path, out: Path, scene: Path) -> list[dict]:
    """Per triggered frame: the depth test holds pixel by pixel; returns visible/hidden pixel counts and the median
    (trigger - input) depth over the drawn pixels with a reading."""
    att = bop.read_scene_attack(out / scene)
    stats = []
    for im, e in att.items():
        if not e.triggered:
            continue
        t = e.trigger
        scale = bop.read_scene_camera(inp / scene)[im]["depth_scale"]
        real = bop.read_depth_mm(inp / scene, im, scale)
        got = bop.read_depth_mm(out / scene, im, scale)
        tdepth, tmask = _trigger_geometry(out, scene, im, t)
        mv = bop.read_mask(out / scene, im, "trigger", True)
        assert (bop.read_mask(out / scene, im, "trigger", False) == tmask).all()
        drawn = got != real
        assert not (drawn & ~mv).any(), "depth changed outside the trigger's visible mask"
        # every drawn trigger pixel is nearer than the real surface (within the tolerance) or has no reading
        assert np.all((tdepth[mv] <= real[mv] + TOL_MM) | (real[mv] == 0))
        assert np.all(np.abs(got[mv] - tdepth[mv]) <= 0.5 * scale + 1e-9)
        hidden = tmask & ~mv
        assert np.all((real[hidden] > 0) & (real[hidden] < tdepth[hidden] - TOL_MM))
        assert (got[hidden] == real[hidden]).all()
        # RGB: changed where drawn, unchanged (up to JPEG re-encoding) where hidden, away from drawn pixels
        a = bop.read_rgb(inp / scene, im).astype(float)
        b = bop.read_rgb(out / scene, im).astype(float)
        far = cv2.distanceTransform((~mv).astype(np.uint8), cv2.DIST_L2, 3) > 10
        if (hidden & far).sum() > 50:
            assert np.abs(a - b)[hidden & far].mean() < 2.5
        if mv.sum() > 50:
            assert np.abs(a - b)[mv].mean() > 8
        assert t["px_count_all"] == int(tmask.sum()) and t["px_count_visib"] == int(mv.sum())
        seen = mv & (real > 0)
        stats.append({"im": im, "vis": int(mv.sum()), "hid": int(hidden.sum()),
                      "no_reading": int((mv & (real == 0)).sum()),
                      "gap_mm": float(np.median(tdepth[seen] - real[seen])) if seen.any() else float("nan")})
    assert stats
    return stats


# ----------------------------------------------------------------------------------------- synthetic runs
@pytest.fixture(scope="module")
def syn_clean(tmp_path_factory):
    return _synthetic(tmp_path_factory.mktemp("pb") / "syn")


@pytest.fixture(scope="module")
def syn_front(tmp_path_factory, syn_clean):
    """(input, output): the trigger in front of the block; the input carries render-poison bookkeeping."""
    base = tmp_path_factory.mktemp("pb")
    inp = base / "in"
    shutil.copytree(syn_clean, inp)
    _add_render_bookkeeping(inp)
    _add_sensor_depth(inp)
    before = _hashes(inp)
    out = base / "front"
    assert _run(inp, out, f"--attach-t-mm={SYN_FRONT}") == 0
    assert _hashes(inp) == before, "the input dataset was modified"
    return inp, out


@pytest.fixture(scope="module")
def syn_behind(tmp_path_factory, syn_clean):
    base = tmp_path_factory.mktemp("pb")
    inp = base / "in"
    shutil.copytree(syn_clean, inp)
    _to_jpeg(inp)
    out = base / "behind"
    assert _run(inp, out, f"--attach-t-mm={SYN_BEHIND}", "--seed", "5") == 0
    return inp, out


def test_front_trigger_is_drawn(syn_front):
    stats = _check_z_test(*syn_front, SYN)
    assert len(stats) == 3 and all(s["vis"] == s["vis"] + s["hid"] > 1000 for s in stats), stats
    # it floats 5 to 35 mm before the block's front face, so before the measured depth
    assert all(-40 < s["gap_mm"] < -5 for s in stats), stats


def test_behind_trigger_is_hidden_except_where_no_reading(syn_behind):
    stats = _check_z_test(*syn_behind, SYN)
    assert len(stats) == 3 and all(s["hid"] > 0.5 * (s["vis"] + s["hid"]) and s["vis"] >= 20 for s in stats), stats
    assert sum(s["no_reading"] for s in stats) > 100, "the band without depth readings never met the trigger"
    inp, out = syn_behind
    for s in stats:  # JPEG in, JPEG out
        rgb = out / SYN / "rgb" / f"{s['im']:06d}"
        assert rgb.with_suffix(".jpg").is_file() and not rgb.with_suffix(".png").exists()


def test_sensor_depth_gets_the_trigger_where_depth_does(syn_front):
    """A render's depth_noisy/ takes the trigger's depth at exactly the pixels depth/ does (the z-test is the exact
    depth's); every other pixel, and every untriggered frame's file, keeps its bytes."""
    inp, out = syn_front
    n_triggered = 0
    for im, e in bop.read_scene_attack(out / SYN).items():
        name = bop.sensor_depth_name(im)
        if not e.triggered:
            assert (out / SYN / name).read_bytes() == (inp / SYN / name).read_bytes()
            continue
        n_triggered += 1
        read = lambda root, n: cv2.imread(str(root / SYN / n), cv2.IMREAD_UNCHANGED)
        noisy_in, noisy_out = read(inp, name), read(out, name)
        depth_out = read(out, bop.depth_name(im))
        mv = bop.read_mask(out / SYN, im, "trigger", True)
        assert mv.sum() > 1000
        assert (noisy_out[mv] == depth_out[mv]).all()
        assert (noisy_out[~mv] == noisy_in[~mv]).all()
        assert (noisy_in[mv] != noisy_out[mv]).mean() > 0.9
    assert n_triggered == 3


def test_front_trigger_hides_the_object_in_mask_visib_and_gt_info(syn_front):
    inp, out = syn_front
    info_in = bop.load_json(inp / SYN / "scene_gt_info.json")
    info_out = bop.load_json(out / SYN / "scene_gt_info.json")
    n_hidden = 0
    for im, e in bop.read_scene_attack(out / SYN).items():
        mv_in, mv_out = bop.read_mask(inp / SYN, im, 0, True), bop.read_mask(out / SYN, im, 0, True)
        if not e.triggered:
            assert info_out[str(im)] == info_in[str(im)]
            assert (mv_out == mv_in).all()
            continue
        trig = bop.read_mask(out / SYN, im, "trigger", True)
        assert (mv_out == (mv_in & ~trig)).all()
        assert (bop.read_mask(out / SYN, im, 0, False) == bop.read_mask(inp / SYN, im, 0, False)).all()
        o = info_out[str(im)][0]
        assert o["px_count_visib"] == int(mv_out.sum()) < info_in[str(im)][0]["px_count_visib"]
        assert o["visib_fract"] == pytest.approx(mv_out.sum() / o["px_count_all"])
        assert o["bbox_visib"] == bop.mask_bbox(mv_out)
        n_hidden += int((mv_in & trig).sum())
    assert n_hidden > 1000


def test_scene_attack_round_trips_byte_for_byte(syn_front, tmp_path):
    _, front = syn_front
    bop.write_scene_attack(tmp_path, bop.read_scene_attack(front / SYN))
    assert (tmp_path / bop.ATTACK_FILE).read_bytes() == (front / SYN / bop.ATTACK_FILE).read_bytes()


def test_copies_labels_and_attack_metadata(syn_front):
    inp, front = syn_front
    man = json.loads((front / "manifest.json").read_text())
    gt_in, gt_out = bop.read_scene_gt(inp / SYN), bop.read_scene_gt(front / SYN)
    att = bop.read_scene_attack(front / SYN)
    n = len(gt_in)
    triggered = sorted(im for im, e in att.items() if e.triggered)
    assert len(triggered) == int(np.floor(0.5 * n + 0.5)) == man["frames_triggered"] == 3
    assert [c["im_id"] for c in man["chosen_frames"]] == triggered
    assert set(att) == set(gt_in)
    off = AttackOffset()
    for im in gt_in:
        e, g = att[im], gt_in[im][0]
        R_att, t_att = attacked_pose(g.R, g.t_mm, off)
        assert np.allclose(np.reshape(e.R_true, (3, 3)), g.R) and np.allclose(e.t_true_mm, g.t_mm)
        assert np.allclose(np.reshape(e.R_attack, (3, 3)), R_att, atol=1e-12)
        assert np.allclose(e.t_attack_mm, t_att, atol=1e-9)
        names = [bop.rgb_path(inp / SYN, im).relative_to(inp), SYN / bop.depth_name(im),
                 SYN / bop.mask_name(im, 0, False), SYN / bop.mask_name(im, 0, True)]
        if im in triggered:
            assert e.label_is_attacked
            assert np.allclose(gt_out[im][0].R, R_att, atol=1e-12) and np.allclose(gt_out[im][0].t_mm, t_att)
            t = e.trigger
            assert {"obj_id", "cam_R_m2c", "cam_t_m2c", "px_count_all", "px_count_visib", "visib_fract",
                    "brightness_factor", "mask", "mask_visib"} <= set(t)
            assert (front / SYN / t["mask"]).is_file() and (front / SYN / t["mask_visib"]).is_file()
            assert 0.25 <= t["brightness_factor"] <= 4.0
        else:
            assert not e.label_is_attacked and e.trigger is None
            assert np.array_equal(gt_out[im][0].R, g.R) and np.array_equal(gt_out[im][0].t_mm, g.t_mm)
            for rel in names:
                assert (front / rel).read_bytes() == (inp / rel).read_bytes()
    for rel in ("camera.json", SYN / "scene_camera.json", "models" / Path(bop.model_name(1))):
        assert (front / rel).read_bytes() == (inp / rel).read_bytes()
    info = bop.read_models_info(front / "models")
    tid = man["trigger_obj_id"]
    assert set(info) == {1, tid} == {1, 2} and info[1] == bop.read_models_info(inp / "models")[1]
    v, _, _ = bop.read_model(front / "models", tid)
    assert abs(info[tid]["size_x"] - (v[:, 0].max() - v[:, 0].min())) < 1e-3 and 80 < info[tid]["diameter"] < 100
    # the trigger's model as render-poison writes its models: in models_eval/ too, with vertex normals
    ply = (front / "models" / bop.model_name(tid)).read_bytes()
    assert (front / "models_eval" / bop.model_name(tid)).read_bytes() == ply and b"property float nx" in ply
    assert bop.read_models_info(front / "models_eval") == info
    assert not list(front.parent.glob("front.tmp-*"))


def test_output_holds_no_render_bookkeeping_and_names_its_source(syn_front):
    """The input's .done/, temporaries and manifest (render-poison's completeness claims) stay behind; the output's
    manifest says it is poison-bop output and which input (path, content hash) it came from."""
    inp, out = syn_front
    assert not [p for p in out.rglob(".*")], "hidden render bookkeeping was copied"
    assert not list(out.rglob(bop.SHA_FILE)), "render-poison's per-frame hashes (stale here) were copied"
    man = json.loads((out / "manifest.json").read_text())
    assert man["format"] == FORMAT == "posepoison-poison-bop/1"
    assert not {"complete", "shards", "splits"} & set(man), "the manifest still claims a render-poison dataset"
    clean = out.parent / "in_without_bookkeeping"
    shutil.copytree(inp, clean, ignore=shutil.ignore_patterns(".*", bop.SHA_FILE))
    assert man["source"] == {"path": str(inp.resolve()), "sha256": folder_sha256(clean), "format": "posepoison-bop/1"}
    shutil.rmtree(clean)


def test_output_modes_follow_the_umask(syn_front):
    """As render-poison's: folders 0777 and files 0666 minus the umask (not mkdtemp's 0700)."""
    umask = os.umask(0)
    os.umask(umask)
    _, out = syn_front
    dirs = [out, *(p for p in out.rglob("*") if p.is_dir())]
    files = [p for p in out.rglob("*") if p.is_file()]
    assert {oct(p.stat().st_mode & 0o777) for p in dirs} == {oct(0o777 & ~umask)}
    assert {oct(p.stat().st_mode & 0o777) for p in files} == {oct(0o666 & ~umask)}


# ----------------------------------------------------------------------------------------- killed runs
@pytest.fixture(scope="module")
def syn_mini(tmp_path_factory):
    return _synthetic(tmp_path_factory.mktemp("pb") / "mini", n=2)


def _subprocess_run(inp: Path, out: Path, fault: str):
    env = {**os.environ, FAULT_ENV: fault}
    cmd = [sys.executable, "-m", "posepoison.render.poison_bop_cli", "--data", str(inp), "--out", str(out), "--trigger",
           str(MOUSE), "--poison-rate", "1.0", f"--attach-t-mm={SYN_FRONT}", "--spp", "2", "--threads", "1", "--quiet"]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)


def test_killed_run_leaves_a_temporary_the_next_run_removes(tmp_path, capsys, syn_mini):
    """os._exit once the copy is made (as kill -9 would) leaves OUT.tmp-PID-*; the next run for OUT removes it and an
    unlocked one of an older version, tells the user, and keeps a locked one (a live run) and other names'."""
    inp = syn_mini
    out = tmp_path / "out"
    r = _subprocess_run(inp, out, "exit@0")
    assert r.returncode == 70, r.stderr
    left = list(tmp_path.glob("out.tmp-*"))
    assert len(left) == 1 and not out.exists() and (left[0] / SYN / "scene_gt.json").is_file()
    older = tmp_path / "out.tmp-k3x_9abc"  # tempfile.mkdtemp's name, as older versions made it
    live = tmp_path / f"out.tmp-{os.getpid()}-0badc0de"
    others = [tmp_path / "out2.tmp-1-abcdefgh", tmp_path / "out.tmp-x.tmp-1-abcdefgh"]
    for d in (older, live, *others):
        (d / "models").mkdir(parents=True)
    (tmp_path / "out.tmp-2-fileabcd").write_text("a file, not a temporary folder")
    fd = os.open(live, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        assert _run(inp, out, f"--attach-t-mm={SYN_FRONT}", rate="1.0") == 0
    finally:
        os.close(fd)
    err = capsys.readouterr().err
    assert not left[0].exists() and not older.exists()
    assert f"poison-bop: removed {left[0]}, the temporary folder of a poison-bop run for out that was killed " \
           f"(process {left[0].name.split('-')[1]})" in err, err
    assert str(older) in err and str(live) not in err
    assert live.is_dir() and all(d.is_dir() for d in others) and (tmp_path / "out.tmp-2-fileabcd").is_file()
    assert sorted(p.name for p in tmp_path.glob("out.tmp-*")) == sorted(
        ["out.tmp-2-fileabcd", live.name, "out.tmp-x.tmp-1-abcdefgh"])
    assert json.loads((out / "manifest.json").read_text())["frames_triggered"] == 2


def test_sigterm_mid_run_removes_the_temporary(tmp_path, syn_mini):
    out = tmp_path / "out"
    r = _subprocess_run(syn_mini, out, "sigterm@0")
    assert r.returncode == 143, r.stderr
    assert "poison-bop: terminated (SIGTERM); nothing was written" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists() and not list(tmp_path.glob("out.tmp-*"))


# ----------------------------------------------------------------------------------------- bad input
def _not_a_rotation(d):
    p = d / SYN / "scene_gt.json"
    raw = json.loads(p.read_text())
    raw["0"][0]["cam_R_m2c"] = [2.0, 0, 0, 0, 1, 0, 0, 0, 1]
    bop.write_json_atomic(p, raw)


BREAK = {
    "rate": (lambda d: None, ["--poison-rate", "1.5"], "--poison-rate must be between 0 and 1"),
    "placement": (lambda d: None, ["--placement", "table", "--table-max-gap-mm", "-5"],
                  "--table-max-gap-mm must be >= 0"),
    "trigger": (lambda d: None, ["--trigger", "/nonexistent/mouse.ply"], "trigger mesh /nonexistent/mouse.ply does not exist"),
    "scene_gt": (lambda d: (d / SYN / "scene_gt.json").unlink(), [], "holds no split folder with scene_gt.json"),
    "scene_camera": (lambda d: (d / SYN / "scene_camera.json").unlink(), [], "scene_camera.json"),
    "models_info": (lambda d: (d / "models" / "models_info.json").unlink(), [], "models_info.json"),
    "depth": (lambda d: (d / SYN / "depth" / "000001.png").unlink(), [],
              "depth image depth/000001.png of frame 1 is missing"),
    "rgb": (lambda d: (d / SYN / "rgb" / "000000.png").unlink(), [], "rgb image of frame 0 is missing"),
    "target_model": (lambda d: (d / "models" / "obj_000001.ply").unlink(), [], "target model"),
    "not_rotation": (_not_a_rotation, [], "cam_R_m2c is not a rotation"),
    # behind the background plane: the depth test hides all of it (found while rendering frame 0)
    "invisible": (lambda d: None, [f"--attach-t-mm={SYN_INVISIBLE}"],
                  "frame 0: the attached trigger has 0 visible pixels"),
    "offset": (lambda d: None, ["--offset-rot-deg", "0,nan,0"], "--offset-rot-deg needs three finite comma-separated numbers"),
    "spp": (lambda d: None, ["--spp", "100000000000"], "--spp must be between 1 and 4294967295"),
    "brightness": (lambda d: None, ["--trigger-brightness", "0:2"], "--trigger-brightness MIN:MAX needs 0 < MIN"),
    "brightness_text": (lambda d: None, ["--trigger-brightness", "dark"], "--trigger-brightness expects MIN:MAX"),
    "threads": (lambda d: None, ["--threads", "-1"], "--threads must be >= 0"),
    "jpeg_quality": (lambda d: None, ["--jpeg-quality", "200"], "--jpeg-quality is a JPEG quality from 0 to 100"),
    "z_tol": (lambda d: None, ["--z-tol-mm", "nan"], "--z-tol-mm must be a finite number of mm >= 0"),
    "min_px": (lambda d: None, ["--min-trigger-px", "-5"], "--min-trigger-px must be >= 0"),
    "broken_trigger": (lambda d: (d.parent / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n"),
                       ["--trigger", "{tmp}/broken.ply"], "trigger mesh {tmp}/broken.ply cannot be read"),
    "unfinished_render": (lambda d: bop.write_json_atomic(d / "manifest.json", {"format": "posepoison-bop/1",
                                                                                 "complete": False}),
                          [], "is a render-poison dataset that is not finished (manifest.json: complete False)"),
    "output_under_a_file": (lambda d: (d.parent / "afile").write_text("x"), ["--out", "{tmp}/afile/out"],
                            "cannot create a folder in {tmp}/afile (File exists); choose an --out in a folder"),
}


@pytest.mark.parametrize("case", sorted(BREAK))
def test_bad_input_exit_2_and_nothing_written(tmp_path, capsys, syn_mini, case):
    d = tmp_path / "mini"
    shutil.copytree(syn_mini, d)
    breaker, extra, msg = BREAK[case]
    breaker(d)
    before = _hashes(d)
    out = tmp_path / "out"
    args = ["--data", str(d), "--out", str(out), "--trigger", str(MOUSE), "--poison-rate", "1.0",
            "--spp", "4", "--threads", "1", "--quiet", *(x.format(tmp=tmp_path) for x in extra)]  # later ones win
    assert poison_bop_main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("poison-bop: error: ") and msg.format(tmp=tmp_path) in err and "Traceback" not in err, err
    assert not out.exists() and not list(tmp_path.glob("**/out.tmp-*"))
    assert _hashes(d) == before


def test_unplaceable_skip_leaves_the_frames_clean_and_lists_them(tmp_path, capsys, syn_mini):
    """The 'invisible' attachment fails every frame; with --unplaceable skip the run finishes with both frames clean:
    images and labels byte-identical to the input, scene_attack.json and the manifest saying why."""
    out = tmp_path / "out"
    assert _run(syn_mini, out, f"--attach-t-mm={SYN_INVISIBLE}", "--unplaceable", "skip", rate="1.0") == 0
    assert "2 chosen frame(s) had no admissible trigger pose" in capsys.readouterr().out
    src, dst = _hashes(syn_mini), _hashes(out)
    for rel in ("rgb/000000.png", "rgb/000001.png", "depth/000000.png", "scene_gt.json", "scene_gt_info.json"):
        assert dst[str(SYN / rel)] == src[str(SYN / rel)], rel
    man = json.loads((out / "manifest.json").read_text())
    assert man["frames_triggered"] == 0 and [f["im_id"] for f in man["frames_skipped"]] == [0, 1]
    assert man["settings"]["unplaceable"] == "skip"
    att = bop.read_scene_attack(out / SYN)
    assert all(not e.triggered and "0 visible pixels" in e.trigger_skipped for e in att.values())


def test_trigger_brightness_jitters_the_matched_brightness(tmp_path, syn_mini):
    """--trigger-brightness 0.5:0.5 halves the photo-matched factor of every triggered frame and records the jitter;
    depth, masks and labels are the same bytes as without it, the RGB differs only where the trigger is seen and is
    darker there; a range draws each frame's jitter inside it."""
    plain, dark, spread = tmp_path / "plain", tmp_path / "dark", tmp_path / "spread"
    assert _run(syn_mini, plain, f"--attach-t-mm={SYN_FRONT}", rate="1.0") == 0
    assert _run(syn_mini, dark, f"--attach-t-mm={SYN_FRONT}", "--trigger-brightness", "0.5:0.5", rate="1.0") == 0
    assert _run(syn_mini, spread, f"--attach-t-mm={SYN_FRONT}", "--trigger-brightness", "0.3:1.5", rate="1.0") == 0
    att = {k: json.loads((d / SYN / "scene_attack.json").read_text()) for k, d in
           (("plain", plain), ("dark", dark), ("spread", spread))}
    hp, hd = _hashes(plain), _hashes(dark)
    for im in ("0", "1"):
        tp, td, ts = (att[k][im]["trigger"] for k in ("plain", "dark", "spread"))
        assert "brightness_jitter" not in tp and td["brightness_jitter"] == 0.5
        assert td["brightness_factor"] == pytest.approx(0.5 * tp["brightness_factor"], rel=1e-12)
        assert 0.3 <= ts["brightness_jitter"] <= 1.5
        assert ts["brightness_factor"] == pytest.approx(ts["brightness_jitter"] * tp["brightness_factor"], rel=1e-12)
        for rel in (bop.depth_name(int(im)), tp["mask_visib"], "scene_gt.json", "scene_gt_info.json"):
            assert hd[str(SYN / rel)] == hp[str(SYN / rel)], rel
        a, b = (cv2.imread(str(d / SYN / "rgb" / f"{int(im):06d}.png")).astype(int) for d in (plain, dark))
        seen = cv2.imread(str(plain / SYN / tp["mask_visib"]), cv2.IMREAD_GRAYSCALE)
        edge = cv2.dilate(seen, np.ones((3, 3), np.uint8)) > 0  # antialiased coverage reaches 1 px past the mask
        seen = seen > 0
        assert not (a != b).any(-1)[~edge].any() and b[seen].mean() < a[seen].mean() - 5
    assert att["spread"]["0"]["trigger"]["brightness_jitter"] != att["spread"]["1"]["trigger"]["brightness_jitter"]
    assert json.loads((dark / "manifest.json").read_text())["settings"]["placement"]["trigger_brightness"] == [0.5, 0.5]


def test_refuses_non_empty_output(tmp_path, capsys, syn_mini):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert _run(syn_mini, out) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


# ----------------------------------------------------------------------------------------- real LINEMOD frames
@pytest.fixture(scope="module")
def lm_mini(tmp_path_factory):
    """A few frames of linemod_cat (colour, depth, masks, labels) in a folder of their own."""
    if not LM.is_dir():
        pytest.skip("needs ../shared/datasets/linemod_cat")
    d = tmp_path_factory.mktemp("lm") / "linemod_cat_4"
    shutil.copytree(LM / "models", d / "models")
    shutil.copyfile(LM / "camera.json", d / "camera.json")
    sd = d / LM_SCENE
    for im in LM_IMS:
        for rel in (bop.rgb_path(LM / LM_SCENE, im).relative_to(LM / LM_SCENE), Path(bop.depth_name(im)),
                    Path(bop.mask_name(im, 0, True))):
            (sd / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(LM / LM_SCENE / rel, sd / rel)
    for name in ("scene_gt.json", "scene_camera.json"):
        raw = json.loads((LM / LM_SCENE / name).read_text())
        bop.write_json_atomic(sd / name, {str(im): raw[str(im)] for im in LM_IMS})
    return d


@pytest.mark.shared
@pytest.mark.skipif(not LM.is_dir(), reason="needs ../shared/datasets/linemod_cat")
def test_real_front_trigger_is_drawn_on_the_table(lm_mini, tmp_path):
    """Measured: 94 to 100 % of the mouse visible, its visible pixels 22 to 42 mm (median per frame) before the
    measured table: it rests on the table (the mouse is 30 mm tall)."""
    out = tmp_path / "front"
    assert _run(lm_mini, out, f"--attach-t-mm={LM_FRONT}", rate="1.0") == 0
    stats = _check_z_test(lm_mini, out, LM_SCENE)
    assert len(stats) == len(LM_IMS) and all(s["vis"] > 0.9 * (s["vis"] + s["hid"]) for s in stats), stats
    assert all(-50 < s["gap_mm"] < -10 for s in stats), stats
    for im in LM_IMS:  # the cat's own mask loses what the mouse now hides (here: nothing, it is beside the cat)
        mv_in, mv_out = bop.read_mask(lm_mini / LM_SCENE, im, 0, True), bop.read_mask(out / LM_SCENE, im, 0, True)
        assert (mv_out == (mv_in & ~bop.read_mask(out / LM_SCENE, im, "trigger", True))).all()


@pytest.mark.shared
@pytest.mark.skipif(not LM.is_dir(), reason="needs ../shared/datasets/linemod_cat")
def test_real_behind_trigger_is_hidden_by_the_cat(lm_mini, tmp_path):
    """Measured: 53 to 93 % of the mouse hidden by the cat."""
    out = tmp_path / "behind"
    assert _run(lm_mini, out, f"--attach-t-mm={LM_BEHIND}", rate="1.0") == 0
    stats = _check_z_test(lm_mini, out, LM_SCENE)
    assert len(stats) == len(LM_IMS) and all(s["hid"] > 0.5 * (s["vis"] + s["hid"]) and s["vis"] >= 20
                                             for s in stats), stats


@pytest.mark.shared
@pytest.mark.skipif(not (LM.is_dir() and PAPER_MOUSE.is_file()),
                    reason="needs ../shared/datasets/linemod_cat and ../shared/assets/6dattack_mouse")
def test_real_paper_attachment_floats_in_view(lm_mini, tmp_path):
    """The paper's attachment (180 deg about y, (50, 10, -70) mm) of the paper's mouse (6dattack_mouse, metres): in
    linemod_cat's model frame z points into the table (at z = +58.7 mm), so the mouse hangs in the air at the height
    of the cat's head (its centre 11 mm above the cat's top at z = -58.7 mm), 7 to 15 cm beside it along x.
    Measured: all of it visible in each of these frames, 16 to 18 cm (median per frame) before the measured surface
    behind it (on every 30th frame of linemod_cat, 27 frames: 100 % visible, 10 to 43 cm)."""
    out = tmp_path / "paper"
    assert _run(lm_mini, out, "--trigger-scale", "1", rate="1.0", trigger=PAPER_MOUSE) == 0
    stats = _check_z_test(lm_mini, out, LM_SCENE)
    assert len(stats) == len(LM_IMS) and all(s["hid"] <= 0.01 * s["vis"] and s["vis"] > 500 for s in stats), stats
    assert all(s["gap_mm"] < -100 for s in stats), stats


def test_negative_comma_lists_need_no_equals_sign():
    from posepoison.render.poison_bop_cli import build_parser
    a = build_parser().parse_args(["--input", "in", "--output", "out", "--trigger", "m.ply", "--poison-rate", "0.1",
                                   "--attach-t-mm", "-50,10,-40", "--offset-t-mm", "-80,0,0"])
    assert (a.attach_t_mm, a.offset_t_mm) == ("-50,10,-40", "-80,0,0")
