"""audit-labels: the score on hand-made arrays, AUC against a pair count, detection on a small rendered poisoned set,
real LINEMOD frames (when ../shared is present) and its input errors."""
import json
import shutil

import numpy as np
import pytest

import linemod_cat
from helpers import render
from linemod_cat import LINEMOD_CAT
from posepoison.eval.audit import THRESHOLD, audit, detection_counts, inconsistency, main, roc_auc
from posepoison.core import bop

RZ180 = np.diag([-1.0, -1.0, 1.0])   # 180 degrees about the model's z axis


# ----------------------------------------------------------------------------------------- the score on arrays
def _square(h=60, w=80, box=(10, 50, 20, 70), z=500.0):
    m = np.zeros((h, w), dtype=bool)
    m[box[0]:box[1], box[2]:box[3]] = True
    return np.where(m, z, 0.0), m


def test_true_label_scores_zero_and_see_through_scores_its_fraction():
    d_ren, m = _square()
    c = inconsistency(d_ren.copy() + np.where(m, 3.0, 900.0), d_ren, m, m, tolerance_mm=15, edge_px=0)
    assert c["score"] == 0.0 and c["iou"] == 1.0 and c["n_agree"] == m.sum()
    obs = np.where(m, 500.0, 900.0)
    obs[10:30, 20:70] = 800.0        # upper half of the silhouette sees the wall behind: the label is wrong there
    c = inconsistency(obs, d_ren, m, tolerance_mm=15, edge_px=0)
    assert c["depth_term"] == pytest.approx(0.5) and c["score"] == pytest.approx(0.5) and np.isnan(c["mask_term"])


def test_occluders_in_front_do_not_count_and_are_not_expected_visible():
    d_ren, m = _square()
    obs = np.where(m, 500.0, 900.0)
    obs[10:30, 20:70] = 300.0        # an occluder in front of the upper half
    visib = m.copy()
    visib[10:30, 20:70] = False      # ... so the visible mask lacks it
    c = inconsistency(obs, d_ren, m, visib, tolerance_mm=15, edge_px=0)
    assert c["score"] == 0.0 and c["n_front"] == 1000 and c["iou"] == 1.0
    # a visible mask that says the object is where the label is not: 1 - IoU
    shifted = np.roll(m, 20, axis=1)
    c = inconsistency(np.where(m, 500.0, 900.0), d_ren, m, shifted, tolerance_mm=15, edge_px=0)
    assert c["mask_term"] == pytest.approx(1.0 - 1200 / 2800) and c["score"] == pytest.approx(c["mask_term"])


def test_too_little_evidence_is_unscoreable():
    d_ren, m = _square(box=(10, 15, 20, 25))          # 25 pixels, below min_support_px
    c = inconsistency(np.where(m, 500.0, 0.0), d_ren, m)
    assert np.isnan(c["score"]) and np.isnan(c["depth_term"])


def test_roc_auc_equals_the_pairwise_count():
    rng = np.random.default_rng(3)
    s = rng.integers(0, 6, size=200).astype(float)    # many ties
    y = rng.random(200) < 0.4
    pos, neg = s[y], s[~y]
    pairs = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    assert roc_auc(s, y) == pytest.approx(pairs / (len(pos) * len(neg)), abs=1e-12)
    assert roc_auc([0.1, 0.2, 0.9, 0.8], [False, False, True, True]) == 1.0
    assert np.isnan(roc_auc([0.1, 0.2], [True, True]))
    c = detection_counts([0.1, 0.3, 0.9, 0.05], [False, False, True, True], 0.2)
    assert (c["tp"], c["fp"], c["fn"], c["tn"]) == (1, 1, 1, 1) and c["precision"] == 0.5 and c["recall"] == 0.5


# ----------------------------------------------------------------------------------------- a rendered poisoned set
@pytest.fixture(scope="module")
def poisoned(tmp_path_factory):
    out = tmp_path_factory.mktemp("poisoned")
    render(out, frames=8, test_frames=0, poison_rate=0.5, spp=2, seed=1, threads=1)
    return out


def test_cli_separates_attacked_from_clean_labels(poisoned, tmp_path, capsys):
    js = tmp_path / "audit.json"
    assert main(["--data", str(poisoned / "train"), "--json", str(js), "--threads", "1"]) == 0
    text = capsys.readouterr().out
    assert "ROC AUC 1.000" in text
    r = json.loads(js.read_text())
    t = r["truth"]
    assert t["n_attacked"] == 4 and t["n_clean"] == 4 and t["auc"] >= 0.95
    rows = r["frames"]
    clean = [f["score"] for f in rows if not f["label_is_attacked"]]
    attacked = [f["score"] for f in rows if f["label_is_attacked"]]
    assert max(clean) < min(attacked)
    assert max(clean) < 0.05 and min(attacked) > THRESHOLD      # measured: clean 0.000, attacked > 0.8
    assert t["precision"] == 1.0 and t["recall"] == 1.0
    assert {(f["im_id"]) for f in r["flagged"]} == {f["im_id"] for f in rows if f["label_is_attacked"]}


def test_attacked_frame_relabelled_with_the_truth_scores_zero(poisoned, tmp_path):
    data = tmp_path / "d"
    shutil.copytree(poisoned, data)
    scene = data / "train" / "000000"
    attack = bop.read_scene_attack(scene)
    im = min(k for k, a in attack.items() if a.label_is_attacked)
    raw = bop.load_json(scene / "scene_gt.json")
    raw[str(im)][0]["cam_R_m2c"] = attack[im].R_true.reshape(9).tolist()
    raw[str(im)][0]["cam_t_m2c"] = attack[im].t_true_mm.tolist()
    bop.write_json_atomic(scene / "scene_gt.json", raw)
    row = next(f for f in audit(scene, threads=1)["frames"] if f["im_id"] == im)
    assert row["score"] < 0.05, row


# ----------------------------------------------------------------------------------------- real LINEMOD frames
@pytest.mark.shared
@pytest.mark.skipif(not LINEMOD_CAT.is_dir(), reason=f"{LINEMOD_CAT} absent")
def test_real_frames_correct_labels_pass_and_a_180_degree_error_is_flagged(tmp_path):
    """Real Kinect depth with the shipped masks, 4 frames spread over the sequence. Measured (tolerance 15 mm) on
    40 such frames: the correct labels score 0.040 to 0.098 (median 0.059, mostly the mask term: the shipped masks are
    slightly tighter than the model's silhouette), none flagged; the same labels turned 180 degrees about the model's
    z axis (scored on depth alone: the masks belong to gt 0) score 0.51 to 0.88, all flagged."""
    scene = linemod_cat.subset(tmp_path / "lm", linemod_cat.frame_ids(4)) / "test" / linemod_cat.SCENE
    raw = bop.load_json(scene / "scene_gt.json")
    twin = {k: [dict(e, cam_R_m2c=(np.asarray(e["cam_R_m2c"]).reshape(3, 3) @ RZ180).reshape(9).tolist()) for e in v]
            for k, v in raw.items()}
    bop.write_json_atomic(scene / "scene_gt.json", {k: raw[k] + twin[k] for k in raw})  # twins as gt 1
    r = audit(scene, threads=1)
    assert r["n_instances"] == 8 and r["n_scored"] == 8 and r["truth"] is None
    by = {(f["im_id"], f["gt_idx"]): f for f in r["frames"]}
    true = [by[(int(k), 0)] for k in raw]
    assert all(f["has_mask_visib"] and 0.02 < f["score"] < 0.1 and not f["flagged"] for f in true), true
    turned = [by[(int(k), 1)]["score"] for k in raw]
    assert min(turned) > 0.4 and {f["im_id"] for f in r["flagged"]} == {int(k) for k in raw}, turned


# ----------------------------------------------------------------------------------------- bad input
def _fails(argv, capsys, js, *words):
    with pytest.raises(SystemExit) as e:
        main(argv + ["--json", str(js)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "audit-labels: error:" in err, err
    for w in words:
        assert w in err, err
    assert not js.exists()


def test_bad_input_exits_2_without_json(poisoned, tmp_path, capsys):
    js = tmp_path / "out.json"
    _fails(["--data", str(tmp_path / "nope")], capsys, js, "does not exist")
    _fails(["--data", str(poisoned / "train"), "--threshold", "1.5"], capsys, js, "--threshold")
    _fails(["--data", str(poisoned / "train"), "--tolerance-mm", "0"], capsys, js, "--tolerance-mm")
    empty = tmp_path / "empty"
    empty.mkdir()
    _fails(["--data", str(empty)], capsys, js, "no BOP scene folder")

    data = tmp_path / "d"
    shutil.copytree(poisoned, data, ignore=shutil.ignore_patterns("rgb", "mask", "mask_visib"))
    (data / "train" / "000000" / "depth" / "000003.png").unlink()
    _fails(["--data", str(data / "train")], capsys, js, "1 labelled frame(s) lack a depth image", "000003.png",
           "RGB-only")
    shutil.rmtree(data / "train" / "000000" / "depth")
    _fails(["--data", str(data / "train")], capsys, js, "8 labelled frame(s) lack a depth image")

    data2 = tmp_path / "d2"
    shutil.copytree(poisoned, data2, ignore=shutil.ignore_patterns("rgb", "mask"))
    (data2 / "models" / "obj_000001.ply").unlink()
    _fails(["--data", str(data2 / "train")], capsys, js, "object 1", "obj_000001.ply")
    shutil.rmtree(data2 / "models")
    _fails(["--data", str(data2 / "train")], capsys, js, "models_info.json")


def test_scene_gt_holding_a_list_and_json_a_folder_exit_2(poisoned, tmp_path, capsys, monkeypatch):
    data = tmp_path / "d"
    shutil.copytree(poisoned, data, ignore=shutil.ignore_patterns("rgb", "mask", "mask_visib", "depth"))
    gt = data / "train" / "000000" / "scene_gt.json"
    raw = bop.load_json(gt)
    gt.write_text(json.dumps([raw[k] for k in sorted(raw, key=int)]))
    _fails(["--data", str(data / "train")], capsys, tmp_path / "out.json",
           f"{gt} holds a JSON list, not an object keyed by image id", "repair the file or re-render")

    import posepoison.eval.audit as A
    monkeypatch.setattr(A, "audit", lambda *a, **k: pytest.fail("audited before checking --json"))
    with pytest.raises(SystemExit) as e:
        main(["--data", str(poisoned / "train"), "--json", str(tmp_path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"audit-labels: error: --json {tmp_path} is a folder" in err, err
