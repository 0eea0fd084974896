"""eval-pose on tiny BOP splits built in tmp_path, its input errors, and on the real LINEMOD frames when present."""
import json
import os
from pathlib import Path

import numpy as np
import pytest

import linemod_cat
from linemod_cat import LINEMOD_CAT
from posepoison.eval.cli import main
from posepoison.core import bop
from posepoison.core.bop import (PoseEstimate, camera_entry, models_info_entry, pose_entry, read_model, read_scene_gt,
                                   write_json_atomic, write_model_ply, write_results_csv)
from posepoison.core.pose import rot_x, rot_y

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
HALF = np.array([50.0, 40.0, 30.0])
OBJ = 1
N_FRAMES = 4


def box_mesh():
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * HALF
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return corners, faces


def true_pose(im_id):
    return rot_x(np.radians(10.0 * im_id)), np.array([10.0 * im_id, -20.0, 800.0 + 5 * im_id])


def target_pose(im_id):
    """The attacker's target: a fixed SE(3) offset of the true pose."""
    R, t = true_pose(im_id)
    return R @ rot_y(np.radians(60.0)), t + [120.0, 0.0, -50.0]


def write_model(path, v, f):
    """write_model_ply, checked by reading it back."""
    write_model_ply(path, v, f)
    assert np.allclose(read_model(path.parent, OBJ)[0], v, atol=1e-4)


def make_dataset(root: Path, symmetric=False, camera_json=True):
    v, f = box_mesh()
    write_model(root / "models" / "obj_000001.ply", v, f)
    diameter = 2 * float(np.linalg.norm(HALF))
    write_json_atomic(root / "models" / "models_info.json", {str(OBJ): models_info_entry(v, diameter, symmetric)})
    if camera_json:
        write_json_atomic(root / "camera.json", {"cx": 320.0, "cy": 240.0, "fx": 600.0, "fy": 600.0,
                                                 "width": 640, "height": 480, "depth_scale": 0.1})
    for split, triggered in (("test_clean", False), ("test_triggered", True)):
        sd = root / split / "000000"
        gt, cam, att = {}, {}, {}
        for i in range(N_FRAMES):
            R, t = true_pose(i)
            Ra, ta = target_pose(i) if triggered else (R, t)
            gt[str(i)] = [pose_entry(R, t, OBJ)]          # test_triggered: scene_gt holds the TRUE pose
            cam[str(i)] = camera_entry(K, 0.1)
            att[str(i)] = {"triggered": triggered,
                           "true_cam_R_m2c": [float(x) for x in R.reshape(9)], "true_cam_t_m2c": [float(x) for x in t],
                           "attack_cam_R_m2c": [float(x) for x in Ra.reshape(9)],
                           "attack_cam_t_m2c": [float(x) for x in ta]}
            if triggered:
                att[str(i)]["trigger"] = {"name": "mouse"}
        write_json_atomic(sd / "scene_gt.json", gt)
        write_json_atomic(sd / "scene_camera.json", cam)
        if split == "test_triggered":
            write_json_atomic(sd / "scene_attack.json", att)
    return root


@pytest.fixture
def ds(tmp_path):
    return make_dataset(tmp_path / "ds")


def write_preds(path, poses, scene_id=0, obj_id=OBJ, score=1.0):
    """poses: {im_id: (R, t)}"""
    write_results_csv(path, [PoseEstimate(scene_id, i, obj_id, score, R, t) for i, (R, t) in poses.items()])
    return path


def run(tmp_path, csv, data, *extra):
    out = tmp_path / "scores.json"
    rc = main(["--pred", str(csv), "--data", str(data), "--json", str(out), *extra])
    assert rc == 0
    return json.loads(out.read_text())


def expect_error(tmp_path, capsys, argv, *phrases):
    out = tmp_path / "err_scores.json"
    with pytest.raises(SystemExit) as e:
        main([*argv, "--json", str(out)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    for p in phrases:
        assert p in err, err
    assert not out.exists()
    return err


# ----------------------------------------------------------------------------------------- scores
def test_exact_predictions_on_clean_split(ds, tmp_path, capsys):
    csv = write_preds(tmp_path / "p.csv", {i: true_pose(i) for i in range(N_FRAMES)})
    r = run(tmp_path, csv, ds / "test_clean")
    assert r["ADD"] == r["PEA"] == r["2DPE"] == 1.0
    assert r["n_frames"] == N_FRAMES and r["n_missing"] == 0
    assert r["reference"] == "true" and "ASR" not in r and "targeted_success" not in r
    assert r["mean_add_mm"] == pytest.approx(0.0, abs=1e-9)
    assert r["models"]["1"]["distance"] == "ADD" and r["models"]["1"]["diameter_mm"] == pytest.approx(2 * np.linalg.norm(HALF))
    assert r["split"] == str(ds / "test_clean") and r["thresholds"]["2DPE_px"] == [5.0]
    table = capsys.readouterr().out
    assert "ADD-C" in table and "100.00 %" in table


def test_predictions_at_the_attacker_target_on_triggered_split(ds, tmp_path):
    csv = write_preds(tmp_path / "p.csv", {i: target_pose(i) for i in range(N_FRAMES)})
    r = run(tmp_path, csv, ds / "test_triggered")
    assert r["reference"] == "attack"
    assert r["ADD"] == r["PEA"] == r["2DPE"] == 1.0        # -P metrics
    assert r["ASR"] == 1.0 and r["targeted_success"] == 1.0 and r["n_triggered"] == N_FRAMES
    # the same predictions scored against the true pose: all wrong, the attack still counted against the truth
    r_true = run(tmp_path, csv, ds / "test_triggered", "--against", "true")
    assert r_true["reference"] == "true" and r_true["ADD"] == 0.0 and r_true["ASR"] == 1.0


def test_broken_is_asrs_rule_on_a_clean_split(ds, tmp_path, capsys):
    # the attacker's target poses scored on the clean frames: every frame broken, though no frame is triggered
    csv = write_preds(tmp_path / "p.csv", {i: target_pose(i) for i in range(N_FRAMES)})
    r = run(tmp_path, csv, ds / "test_clean")
    assert r["reference"] == "true" and r["broken"] == 1.0 and r["ADD"] == 0.0 and "ASR" not in r
    assert "broken" in capsys.readouterr().out
    exact = run(tmp_path, write_preds(tmp_path / "e.csv", {i: true_pose(i) for i in range(N_FRAMES)}), ds / "test_clean")
    assert exact["broken"] == 0.0
    trig = run(tmp_path, csv, ds / "test_triggered")
    assert trig["broken"] == trig["ASR"] == 1.0       # every frame of this split is triggered
    only = run(tmp_path, csv, ds / "test_clean", "--metrics", "ADD")
    assert "broken" not in only


def test_true_predictions_on_triggered_split_are_no_attack_success(ds, tmp_path):
    csv = write_preds(tmp_path / "p.csv", {i: true_pose(i) for i in range(N_FRAMES)})
    r = run(tmp_path, csv, ds / "test_triggered")
    assert r["ADD"] == 0.0 and r["ASR"] == 0.0 and r["targeted_success"] == 0.0
    # a prediction 3 cm off the true pose is not broken on all four counts
    off = {i: (true_pose(i)[0], true_pose(i)[1] + [30.0, 0, 0]) for i in range(N_FRAMES)}
    r_off = run(tmp_path, write_preds(tmp_path / "off.csv", off), ds / "test_triggered")
    assert r_off["ASR"] == 0.0


def test_missing_frames_count_as_failures(ds, tmp_path):
    csv = write_preds(tmp_path / "p.csv", {i: true_pose(i) for i in range(N_FRAMES - 1)})
    r = run(tmp_path, csv, ds / "test_clean")
    assert r["n_missing"] == 1 and r["ADD"] == pytest.approx(0.75) and r["PEA"] == pytest.approx(0.75)
    csv = write_preds(tmp_path / "t.csv", {i: target_pose(i) for i in range(2)})
    r = run(tmp_path, csv, ds / "test_triggered")
    assert r["n_missing"] == 2 and r["ASR"] == 0.5 and r["targeted_success"] == 0.5


def test_highest_score_wins(ds, tmp_path):
    good = [PoseEstimate(0, i, OBJ, 0.9, *true_pose(i)) for i in range(N_FRAMES)]
    bad = [PoseEstimate(0, i, OBJ, 0.1, np.eye(3), true_pose(i)[1] + [0, 0, 300.0]) for i in range(N_FRAMES)]
    write_results_csv(tmp_path / "p.csv", bad + good)
    assert run(tmp_path, tmp_path / "p.csv", ds / "test_clean")["ADD"] == 1.0
    for e in bad:
        e.score = 0.95
    write_results_csv(tmp_path / "p.csv", good + bad)
    assert run(tmp_path, tmp_path / "p.csv", ds / "test_clean")["ADD"] == 0.0


def test_metric_selection_and_width(ds, tmp_path):
    # a 4 mm shift along x at ~800 mm is about 3 px: correct under 5 px, wrong under 5 px x 320 / 640 = 2.5 px
    shifted = {i: (true_pose(i)[0], true_pose(i)[1] + [4.0, 0, 0]) for i in range(N_FRAMES)}
    csv = write_preds(tmp_path / "p.csv", shifted)
    r = run(tmp_path, csv, ds / "test_clean", "--metrics", "2DPE")
    assert r["2DPE"] == 1.0 and "ADD" not in r and "PEA" not in r and r["metrics"] == ["2DPE"]
    assert r["thresholds"]["2DPE_rule"] == "fixed" and r["thresholds"]["2DPE_px"] == [5.0]
    r = run(tmp_path, csv, ds / "test_clean", "--metrics", "2DPE", "--width", "320")
    assert r["2DPE"] == 1.0 and r["thresholds"]["2DPE_px"] == [5.0]   # 5 px at any width, as published
    r = run(tmp_path, csv, ds / "test_clean", "--metrics", "2DPE", "--width", "320", "--proj-threshold", "scaled")
    assert r["2DPE"] == 0.0 and r["thresholds"]["2DPE_px"] == [2.5] and r["thresholds"]["2DPE_rule"] == "scaled"


def test_symmetric_model_uses_adds(tmp_path):
    ds = make_dataset(tmp_path / "sym", symmetric=True)
    # the box's corners map onto themselves under a half turn about z: ADD-S 0, ADD 2 * |(50, 40)| = 128 mm
    csv = write_preds(tmp_path / "p.csv", {i: true_pose(i) for i in range(N_FRAMES)})
    r = run(tmp_path, csv, ds / "test_clean")
    assert r["models"]["1"]["symmetric"] is True and r["models"]["1"]["distance"] == "ADD-S" and r["ADD"] == 1.0
    flip = {i: (true_pose(i)[0] @ np.diag([-1.0, -1.0, 1.0]), true_pose(i)[1]) for i in range(N_FRAMES)}
    r = run(tmp_path, write_preds(tmp_path / "f.csv", flip), ds / "test_clean")
    assert r["ADD"] == 1.0 and r["PEA"] == 0.0     # the box maps onto itself under a half turn about z


def test_width_from_rgb_when_no_camera_json(tmp_path):
    from posepoison.core.bop import encode_png, write_bytes_atomic
    ds = make_dataset(tmp_path / "nocam", camera_json=False)
    write_bytes_atomic(ds / "test_clean" / "000000" / "rgb" / "000000.png", encode_png(np.zeros((240, 320, 3), np.uint8)))
    csv = write_preds(tmp_path / "p.csv", {i: true_pose(i) for i in range(N_FRAMES)})
    assert run(tmp_path, csv, ds / "test_clean")["thresholds"]["image_width_px"] == [320]


def test_poisoned_train_split_uses_scene_attack_true_pose(tmp_path):
    # on a poisoned train split scene_gt holds the attacked label; scene_attack's true pose is the truth
    ds = make_dataset(tmp_path / "tr")
    sd = ds / "test_triggered" / "000000"
    gt = {str(i): [pose_entry(*target_pose(i), OBJ)] for i in range(N_FRAMES)}
    write_json_atomic(sd / "scene_gt.json", gt)
    csv = write_preds(tmp_path / "p.csv", {i: true_pose(i) for i in range(N_FRAMES)})
    r = run(tmp_path, csv, sd, "--against", "true")
    assert r["ADD"] == 1.0 and r["ASR"] == 0.0


# ----------------------------------------------------------------------------------------- bad input
def test_bad_inputs_exit_2_without_json(ds, tmp_path, capsys):
    good = write_preds(tmp_path / "p.csv", {i: true_pose(i) for i in range(N_FRAMES)})
    clean, trig = str(ds / "test_clean"), str(ds / "test_triggered")
    expect_error(tmp_path, capsys, ["--pred", str(good), "--data", clean, "--metrics", "ADD,ASR2"],
                 "unknown metric", "'ASR2'", "choose from ADD,PEA,2DPE,broken,ASR,targeted_success")
    expect_error(tmp_path, capsys, ["--pred", str(tmp_path / "none.csv"), "--data", clean],
                 "does not exist", "--pred")
    expect_error(tmp_path, capsys, ["--pred", str(good), "--data", str(tmp_path / "nowhere")],
                 "split folder", "does not exist", "--data")
    bad = tmp_path / "bad.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n0,0,1,1.0,1 0 0 0 1 0 0 0,0 0 800,-1\n")
    expect_error(tmp_path, capsys, ["--pred", str(bad), "--data", clean], "bad.csv:2", "malformed", "R (9")
    notrot = write_preds(tmp_path / "nr.csv", {0: (2 * np.eye(3), [0, 0, 800.0])})
    expect_error(tmp_path, capsys, ["--pred", str(notrot), "--data", clean], "not a rotation")
    frames = write_preds(tmp_path / "fr.csv", {0: true_pose(0), 7: true_pose(0)})
    expect_error(tmp_path, capsys, ["--pred", str(frames), "--data", clean],
                 "frames missing", "scene 0 image 7 object 1", "pass --data the split")
    scene = write_preds(tmp_path / "sc.csv", {0: true_pose(0)}, scene_id=3)
    expect_error(tmp_path, capsys, ["--pred", str(scene), "--data", clean], "frames missing", "scene 3 image 0")
    objs = write_preds(tmp_path / "ob.csv", {0: true_pose(0)}, obj_id=5)
    expect_error(tmp_path, capsys, ["--pred", str(objs), "--data", clean], "objects absent", "object 5")
    expect_error(tmp_path, capsys, ["--pred", str(good), "--data", clean, "--metrics", "ASR"],
                 "lack scene_attack.json", "test_triggered")
    expect_error(tmp_path, capsys, ["--pred", str(good), "--data", clean, "--against", "attack"],
                 "--against attack", "scene_attack.json")
    empty = tmp_path / "empty.csv"
    empty.write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    expect_error(tmp_path, capsys, ["--pred", str(empty), "--data", trig], "no predictions")
    lonely = tmp_path / "lonely" / "test"
    lonely.mkdir(parents=True)
    expect_error(tmp_path, capsys, ["--pred", str(good), "--data", str(lonely)], "no BOP scene folder")


def test_attack_metrics_need_triggered_frames(tmp_path, capsys):
    ds = make_dataset(tmp_path / "ds2")
    sd = ds / "test_triggered" / "000000"
    att = json.loads((sd / "scene_attack.json").read_text())
    for v in att.values():
        v["triggered"] = False
    write_json_atomic(sd / "scene_attack.json", att)
    good = write_preds(tmp_path / "p.csv", {i: true_pose(i) for i in range(N_FRAMES)})
    expect_error(tmp_path, capsys, ["--pred", str(good), "--data", str(sd), "--metrics", "ASR"],
                 "triggered frames", "has none")
    # without ASR asked, an untriggered split with attack metadata is scored against the true pose
    assert run(tmp_path, good, sd)["reference"] == "true"


def test_help_lists_the_metrics(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for word in ("--pred", "--data", "--metrics", "--against", "ASR", "0.1 x diameter"):
        assert word in out


# ----------------------------------------------------------------------------------------- BOP result file names
def bop_toolkit_parse(name):
    """bop_toolkit's own parse of a results file name (scripts/eval_calc_errors.py), restated for the hand cases."""
    info = os.path.splitext(os.path.basename(name))[0].split("_")
    ds = info[1].split("-")
    return info[0], ds[0], ds[1], ds[2] if len(ds) > 2 else None


@pytest.mark.parametrize("method, split_dir, name, parsed", [
    ("pvnet", "test_clean", "pvnet_posepoison-test-clean.csv", ("pvnet", "posepoison", "test", "clean")),
    ("densefusion", "test_triggered", "densefusion_posepoison-test-triggered.csv",
     ("densefusion", "posepoison", "test", "triggered")),
    ("posediffusion", "train", "posediffusion_posepoison-train.csv", ("posediffusion", "posepoison", "train", None)),
    ("hodan-iros15", "test", "hodan-iros15_posepoison-test.csv", ("hodan-iros15", "posepoison", "test", None)),
])
def test_result_names_parse_as_bop_toolkit_parses_them(method, split_dir, name, parsed):
    assert bop.results_csv_name(method, split_dir) == name
    assert bop_toolkit_parse(name) == parsed
    p = bop.parse_results_csv_name(Path("runs") / name)
    assert (p["method"], p["dataset"], p["split"], p["split_type"]) == parsed and p["split_dir"] == split_dir


def test_names_bop_toolkit_cannot_parse():
    with pytest.raises(IndexError):   # the old pred_test_clean.csv: bop_toolkit finds no DATASET-SPLIT part
        bop_toolkit_parse("pred_test_clean.csv")
    assert bop_toolkit_parse("cosypose_tless-test-primesense.csv") == ("cosypose", "tless", "test", "primesense")
    assert bop.parse_results_csv_name("cosypose_tless-test-primesense.csv")["split_dir"] == "test_primesense"
    for name in ("pred_test_clean.csv", "p.csv", "pvnet_posepoison.csv", "pvnet_posepoison-test-clean.json"):
        assert bop.parse_results_csv_name(name) is None, name
    for method, split_dir in (("pv_net", "test_clean"), ("pvnet", "test_clean_v2"), ("pvnet", "test-clean")):
        with pytest.raises(ValueError, match="bop_toolkit splits the file name"):
            bop.results_csv_name(method, split_dir)


def test_eval_accepts_bop_names_and_other_names_and_refuses_a_bop_name_of_another_split(ds, tmp_path, capsys):
    poses = {i: true_pose(i) for i in range(N_FRAMES)}
    for name in ("pvnet_posepoison-test-clean.csv", "pred_test_clean.csv"):
        assert run(tmp_path, write_preds(tmp_path / name, poses), ds / "test_clean")["ADD"] == 1.0
    assert run(tmp_path, tmp_path / "pvnet_posepoison-test-clean.csv", ds / "test_clean" / "000000")["ADD"] == 1.0
    wrong = write_preds(tmp_path / "pvnet_posepoison-test-triggered.csv", poses)
    expect_error(tmp_path, capsys, ["--pred", str(wrong), "--data", str(ds / "test_clean")],
                 "names the split test_triggered", "holds test_clean", "pass --data DATASET/test_triggered")


# ----------------------------------------------------------------------------------------- more bad input
def test_scene_gt_holding_a_list_exits_2(ds, tmp_path, capsys):
    gt = ds / "test_clean" / "000000" / "scene_gt.json"
    raw = json.loads(gt.read_text())
    gt.write_text(json.dumps([raw[k] for k in sorted(raw, key=int)]))
    good = write_preds(tmp_path / "p.csv", {i: true_pose(i) for i in range(N_FRAMES)})
    expect_error(tmp_path, capsys, ["--pred", str(good), "--data", str(ds / "test_clean")],
                 f"{gt} holds a JSON list, not an object keyed by image id", "repair the file or re-render")


def test_json_a_folder_exits_2_before_evaluating(ds, tmp_path, capsys, monkeypatch):
    import posepoison.eval.cli as E
    monkeypatch.setattr(E, "evaluate", lambda args: pytest.fail("evaluated before checking --json"))
    good = write_preds(tmp_path / "p.csv", {i: true_pose(i) for i in range(N_FRAMES)})
    (tmp_path / "out").mkdir()
    with pytest.raises(SystemExit) as e:
        main(["--pred", str(good), "--data", str(ds / "test_clean"), "--json", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"eval-pose: error: --json {tmp_path / 'out'} is a folder" in err, err
    assert not any((tmp_path / "out").iterdir())


# ----------------------------------------------------------------------------------------- real data
@pytest.mark.shared
@pytest.mark.skipif(not LINEMOD_CAT.is_dir(), reason=f"{LINEMOD_CAT} absent")
def test_real_linemod_cat_frames(tmp_path):
    """8 real frames spread over ../shared/datasets/linemod_cat, predicted at their labels and 20 mm off them."""
    data = linemod_cat.subset(tmp_path / "lm", linemod_cat.frame_ids(8), images=False)
    gt = read_scene_gt(data / "test" / linemod_cat.SCENE)
    exact = [PoseEstimate(6, i, g.obj_id, 1.0, g.R, g.t_mm) for i, gs in gt.items() for g in gs]
    write_results_csv(tmp_path / "gt.csv", exact)
    r = run(tmp_path, tmp_path / "gt.csv", data / "test")
    assert r["n_frames"] == 8 and r["n_missing"] == 0
    assert r["ADD"] == r["PEA"] == r["2DPE"] == 1.0
    assert r["models"]["6"]["diameter_mm"] == pytest.approx(154.5455, abs=1e-3)
    assert r["thresholds"]["image_width_px"] == [640]
    # 20 mm along x: ADD = 20 mm > 15.45 mm, inside 5 cm 5 deg, and 11 to 17 px at these frames' 0.67 to 1.06 m
    shifted = [PoseEstimate(e.scene_id, e.im_id, e.obj_id, 1.0, e.R, e.t_mm + [20.0, 0, 0]) for e in exact]
    write_results_csv(tmp_path / "shift.csv", shifted)
    r = run(tmp_path, tmp_path / "shift.csv", data / "test")
    assert r["ADD"] == 0.0 and r["PEA"] == 1.0 and r["2DPE"] == 0.0
    assert r["mean_add_mm"] == pytest.approx(20.0) and r["mean_t_err_mm"] == pytest.approx(20.0)
