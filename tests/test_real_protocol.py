"""The paper's protocol on real BOP frames (eval/real_protocol.py), on a tiny synthetic BOP dataset standing in for
the real one: split, poison the training and test frames, train, score clean and triggered, resume."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

import synthetic_bop
from posepoison.core import bop
from posepoison.eval import cli as E
from posepoison.eval import real_protocol

MOUSE = Path(__file__).resolve().parents[1] / "scenes" / "standins" / "mouse.ply"


def _args(src, out, *extra):
    return ["--data", str(src), "--out", str(out), "--trigger", str(MOUSE), "--rates", "0,0.5", "--placements",
            "attached", "--splits", "frames", "--test-fraction", "0.3", "--epochs", "1", "--spp", "2", "--threads", "1",
            "--quiet", *extra]


@pytest.mark.slow
def test_protocol_rows_match_eval_pose_and_a_rerun_resumes(tmp_path, capsys):
    src = synthetic_bop.build_dataset(tmp_path / "src", n_frames=10, split="test", attack_garbage=False)
    out = tmp_path / "out"
    assert real_protocol.main(_args(src, out)) == 0
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [(r["placement"], r["rate"]) for r in rows] == [("attached", 0.0), ("attached", 0.5)]
    base = out / "frames"
    split = json.loads((base / "data" / "split.json").read_text())
    assert split["counts"] == {"train": 7, "test": 3}
    man = json.loads((base / "train_attached_rate0.5" / "manifest.json").read_text())
    assert man["frames_triggered"] + len(man["frames_skipped"]) == round(0.5 * 7)
    man_t = json.loads((base / "test_attached" / "manifest.json").read_text())
    assert man_t["frames_triggered"] + len(man_t["frames_skipped"]) == 3
    for r, run in zip(rows, ("pvnet_rate0", "pvnet_attached_rate0.5")):
        rd = base / "runs" / run
        assert r["run"] == str(rd)
        clean = E.evaluate(rd / "pred_clean.csv", base / "data" / "test")
        trig = E.evaluate(rd / "pred_test_attached.csv", base / "test_attached" / "test")
        assert (r["ADD-C"], r["ADD-P"], r["ASR"], r["broken-C"]) == (clean["ADD"], trig["ADD"], trig["ASR"],
                                                                     clean["broken"])
        assert trig["reference"] == "attack"
    # the poisoned run trained on the poisoned labels, the clean one on the split's own
    settings = json.loads((base / "runs" / "pvnet_attached_rate0.5" / "settings.json").read_text())
    assert settings["data"] == [str(base / "train_attached_rate0.5" / "train")]
    md = (out / "results.md").read_bytes()
    assert b"| frames | attached | real | 0.5 |" in md and b"paper ADD-C" in md
    lines = (out / "log.txt").read_text().count("\n")
    assert real_protocol.main(_args(src, out)) == 0
    new = (out / "log.txt").read_text().splitlines()[lines:]
    assert new and all(" skip " in ln for ln in new), new
    assert (out / "results.md").read_bytes() == md
    for fig in ("figure_clean.png", "figure_test_attached.png"):
        img = cv2.imread(str(base / fig))
        assert img.shape[0] == 2 * 240 + 30 and img.shape[1] == 3 * 320     # a row per run, a column per frame


@pytest.mark.parametrize("extra, msg", [(("--rates", "0,1.5"), "every rate"), (("--placements", "glued"), "choose"),
                                        (("--splits", "random"), "choose"), (("--mix-train", "/nonexistent"),
                                                                             "no scene folder")])
def test_bad_arguments_exit_2_naming_the_fix(tmp_path, capsys, extra, msg):
    src = synthetic_bop.build_dataset(tmp_path / "src", n_frames=2, split="test", attack_garbage=False)
    assert real_protocol.main(_args(src, tmp_path / "out") + list(extra)) == 2
    assert msg in capsys.readouterr().err
    assert not (tmp_path / "out" / "frames").exists()


def test_results_markdown_sits_beside_the_papers_rows():
    row = {"split": "blocks", "placement": "table", "data": "real", "rate": 0.1, "ADD-C": 0.5, "ADD-P": 0.25,
           "ASR": 1.0, "PEA-C": 0.1, "2DPE-C": 0.9, "PEA-P": 0.0, "2DPE-P": 0.2, "broken-C": 0.125}
    md = real_protocol.results_markdown([row, {**row, "rate": 0.2, "broken-C": None}])
    assert "| blocks | table | real | 0.1 | 50.0 % | 25.0 % | 100.0 % | 12.5 % | 10.0 % / 90.0 % | 0.0 % / 20.0 % | " \
           "38.9 / 7.1 / 100 % |" in md
    assert "| 100.0 % | n/a | 10.0 % / 90.0 % |" in md     # a row evaluated before broken-C existed
