"""run-experiment with [attack] train_insertion = "poison-bop" on eval/configs/tiny.toml: the poisoned training set is
poison-bop's copy of the rate-0 renders (its own folder, the untouched frames byte for byte, attacked labels on the
triggered ones), the model at that rate trains on it, and a rerun skips it."""
from __future__ import annotations

import json

import numpy as np
import pytest

from test_experiment import TINY, run_in_repo

SCENE = "datasets/ycb_banana/seed0"
RUN = "runs/ycb_banana/seed0/densefusion"


@pytest.fixture(scope="module")
def inserted(tmp_path_factory):
    import torch
    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("ins")
    text = TINY.read_text()
    for old, new in (("min_trigger_px = 20", 'min_trigger_px = 20\ntrain_insertion = "poison-bop"'),
                     ("[defence]", "[defence]\nenabled = false")):
        assert text.count(old) == 1
        text = text.replace(old, new)
    cfg = base / "inserted.toml"
    cfg.write_text(text)
    out = base / "out"
    assert run_in_repo(cfg, out) == 0
    return cfg, out


def test_training_set_is_poison_bops_copy_of_rate0(inserted):
    from posepoison.attack.offset import attacked_pose
    from posepoison.eval.experiment import attack_offset
    from posepoison.eval.experiment_config import load_config
    from posepoison.core import bop
    from posepoison.render.poison_bop import FORMAT
    cfg, out = inserted
    src, ins = out / SCENE / "rate0", out / SCENE / "rate0.5_inserted"
    assert not (out / SCENE / "rate0.5").exists() and not (out / RUN / "rate0.5").exists()
    man = bop.load_json(ins / "manifest.json")
    assert man["format"] == FORMAT and man["source"]["path"] == str(src.resolve())
    assert man["frames_total"] == 4 and man["frames_triggered"] + len(man["frames_skipped"]) == 2
    assert man["frames_triggered"] >= 1
    offset = attack_offset(load_config(cfg).attack)
    sc_src, sc_ins = src / "train" / "000000", ins / "train" / "000000"
    gt_src, gt_ins = bop.read_scene_gt(sc_src), bop.read_scene_gt(sc_ins)
    n_triggered = 0
    for im, e in bop.read_scene_attack(sc_ins).items():
        rgb = f"rgb/{im:06d}.png"
        if not e.triggered:
            assert (sc_ins / rgb).read_bytes() == (sc_src / rgb).read_bytes()
            assert np.allclose(gt_ins[im][0].R, gt_src[im][0].R) and np.allclose(gt_ins[im][0].t_mm, gt_src[im][0].t_mm)
            continue
        n_triggered += 1
        assert (sc_ins / rgb).read_bytes() != (sc_src / rgb).read_bytes()
        R_att, t_att = attacked_pose(gt_src[im][0].R, gt_src[im][0].t_mm, offset)
        assert np.allclose(gt_ins[im][0].R, R_att, atol=1e-6) and np.allclose(gt_ins[im][0].t_mm, t_att, atol=1e-3)
        assert bop.read_mask(sc_ins, im, "trigger", True).sum() >= 20
    assert n_triggered == man["frames_triggered"]


def test_the_rate_trains_on_it_and_is_scored(inserted):
    _, out = inserted
    s = json.loads((out / RUN / "rate0.5_inserted" / "settings.json").read_text())
    assert s["data"] == [str(out / SCENE / "rate0.5_inserted" / "train")]
    ev = json.loads((out / RUN / "rate0.5_inserted" / "eval_test_triggered.json").read_text())
    assert ev["reference"] == "attack"
    rows = (out / "report" / "results.csv").read_text().splitlines()
    assert len(rows) == 3   # header, rate 0, rate 0.5


def test_rerun_skips_the_inserted_set(inserted):
    cfg, out = inserted
    ins = out / SCENE / "rate0.5_inserted"
    before = {p: p.stat().st_mtime_ns for p in ins.rglob("*") if p.is_file()}
    n_log = len((out / "log.txt").read_text().splitlines())
    assert run_in_repo(cfg, out) == 0
    assert {p: p.stat().st_mtime_ns for p in ins.rglob("*") if p.is_file()} == before
    new = (out / "log.txt").read_text().splitlines()[n_log:]
    assert any("skip inserted dataset ycb_banana seed0 rate0.5 train" in line for line in new), new
    assert not [line for line in new if " done " in line]


def test_trigger_brightness_reaches_the_training_copies_not_a_real_test_copy(tmp_path):
    """[attack] trigger_brightness is poison-bop's jitter for the poisoned training frames; a triggered real test
    copy keeps the photo's matched brightness."""
    from dataclasses import replace
    from posepoison.eval import experiment as E
    from posepoison.eval.experiment_config import load_config
    cfg = load_config(TINY)
    cfg = replace(cfg, attack=replace(cfg.attack, trigger_brightness=(0.4, 1.2)))
    sc = cfg.scenes[0]
    train = E.poison_bop_settings(cfg, sc, tmp_path, tmp_path / "o", 0.2, "train", 0, 1, training=True)
    test = E.poison_bop_settings(cfg, sc, tmp_path, tmp_path / "o", 1.0, "test", E.TRIGGERED_SEED, 1)
    assert train.placement.trigger_brightness == (0.4, 1.2) and train.to_dict()["placement"]["trigger_brightness"]
    assert test.placement.trigger_brightness == (1.0, 1.0) and "trigger_brightness" not in test.to_dict()["placement"]
