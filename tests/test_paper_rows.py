"""The paper's rows beside ours (eval/paper_rows.py, tables.paper_markdown) on a fake experiment folder, per-scene
model lists and defence in a config, and eval/configs/paper_full.toml staging every setup of the paper."""
from __future__ import annotations

import json
import re
import zlib

import numpy as np
import pytest

from helpers import REPO, SHARED
from posepoison.eval.experiment_config import ConfigError, parse_config
from posepoison.eval.paper_rows import PAPER_ROWS, PAPER_SETUPS, paper_setup

NOTES = SHARED / "notes" / "paper.md"


def _pct(cell: str) -> float:
    return float(cell.strip().rstrip("%").strip())


@pytest.mark.skipif(not NOTES.is_file(), reason=f"{NOTES} absent")
def test_paper_rows_are_the_notes_headline_table():
    """Every row of the notes' 'Headline results' table, number for number, and nothing else."""
    text = NOTES.read_text()
    table = text[text.index("## Headline results"):].split("\n## ")[0]
    found = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 5 or not re.match(r"0 % / \d+ %", cells[1]):
            continue
        r = _pct(cells[1].split("/")[1]) / 100.0
        cols = [[_pct(x) for x in c.split("/")] for c in cells[2:]]
        found[cells[0]] = {0.0: tuple(c[0] for c in cols), r: tuple(c[1] for c in cols)}
    assert len(found) == 5
    assert {s.label: s.rows for s in PAPER_SETUPS} == found


def _raw(tmp_path, scenes, rates=(0.0, 0.1, 0.15), seeds=(0, 1), defence=False):
    return {"output": str(tmp_path / "exp"), "models": ["densefusion"], "rates": list(rates), "seeds": list(seeds),
            "scenes": scenes, "defence": {"enabled": defence, "ratios": [0.5, 1.0]},
            "render": {"train_frames": 4, "test_frames": 2}}


SCENES = [{"name": "banana", "xml": "scenes/ycb_banana.xml", "models": ["densefusion", "posediffusion"]},
          {"name": "can", "xml": "scenes/lm_can_mouse.xml", "models": ["pvnet"]}]


def _value(scene: str, model: str, rate: float, seed: int, key: str) -> float:
    """A made-up score in [0, 1], different for every run and metric."""
    h = zlib.crc32(f"{scene} {model} {rate:g} {key}".encode())
    return round(0.05 + 0.9 * (h % 1000) / 1000.0 - 0.03 * seed, 4)


def _fake_runs(cfg) -> None:
    """eval_test_clean.json and eval_test_triggered.json of every main run, as run-experiment writes them."""
    from posepoison.eval.experiment_layout import paths
    for sc in cfg.scenes:
        for s in cfg.seeds:
            for m in sc.models:
                for r in cfg.rates:
                    run = paths(cfg, sc.name, s)["run"](m, r)
                    run.mkdir(parents=True)
                    for split, keys in (("test_clean", ("ADD", "PEA", "2DPE")),
                                        ("test_triggered", ("ADD", "PEA", "2DPE", "ASR", "targeted_success"))):
                        ev = {k: _value(sc.name, m, r, s, f"{split}/{k}") for k in keys}
                        (run / f"eval_{split}.json").write_text(json.dumps({**ev, "n_frames": 2}))


def _section(md: str, title: str) -> list:
    """The table rows (lists of cells) under the '### title' heading of results.md."""
    part = md.split(f"### {title}\n", 1)[1]
    rows = []
    for line in part.strip().splitlines():
        if not line.startswith("|"):
            if rows:
                break
            continue
        rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows


def test_fake_report_prints_the_paper_beside_ours(tmp_path, monkeypatch):
    from posepoison.eval.experiment import Log
    from posepoison.eval.tables import write_report
    monkeypatch.chdir(REPO)
    cfg = parse_config(_raw(tmp_path, SCENES))
    cfg.output.mkdir(parents=True)
    _fake_runs(cfg)
    write_report(cfg, Log(cfg.output, quiet=True))
    md = (cfg.output / "report" / "results.md").read_text()
    assert "## Beside the paper" in md
    # posediffusion on the pitcher is not a setup of the paper: no table for it
    assert "### banana, posediffusion" not in md
    rows = _section(md, "banana, densefusion (paper: DenseFusion, YCB pitcher base, banana)")
    assert rows[0] == ["rate", "ADD-C % ours", "ADD-C % paper", "ADD-P % ours", "ADD-P % paper", "ASR % ours",
                       "ASR % paper"]
    body = {r[0]: r[1:] for r in rows[2:]}
    assert list(body) == ["0 %", "10 %", "15 %"]  # ours at 0 / 10 / 15 %, the paper's at 0 / 10 %
    assert [body["0 %"][k] for k in (1, 3, 5)] == ["99.9", "0.0", "0.0"]
    assert [body["10 %"][k] for k in (1, 3, 5)] == ["100.0", "91.9", "100.0"]
    assert [body["15 %"][k] for k in (1, 3, 5)] == ["", "", ""]
    # ours: mean ± std over the two seeds of what the eval JSONs hold
    for rate, r in ((0.0, "0 %"), (0.1, "10 %"), (0.15, "15 %")):
        for k, (split, key) in enumerate((("test_clean", "ADD"), ("test_triggered", "ADD"), ("test_triggered", "ASR"))):
            x = 100 * np.array([_value("banana", "densefusion", rate, s, f"{split}/{key}") for s in (0, 1)])
            assert body[r][2 * k] == f"{x.mean():.1f} ± {x.std(ddof=1):.1f}"
    can = {r[0]: r[1:] for r in _section(md, "can, pvnet (paper: PVNet, LINEMOD can, mouse)")[2:]}
    assert list(can) == ["0 %", "10 %", "15 %", "20 %"]
    assert can["20 %"] == ["n/a", "28.9", "n/a", "18.0", "n/a", "100.0"]  # a rate the config did not run
    assert can["0 %"][1] == "54.4"


def test_no_paper_section_without_a_paper_setup(tmp_path, monkeypatch):
    from posepoison.eval.experiment import Log
    from posepoison.eval.tables import collect, paper_markdown, write_report
    monkeypatch.chdir(REPO)
    cfg = parse_config(_raw(tmp_path, [{"xml": "scenes/ycb_banana.xml", "models": ["pvnet"]}]))
    cfg.output.mkdir(parents=True)
    _fake_runs(cfg)
    assert paper_markdown(cfg, collect(cfg)[0]) == ""
    write_report(cfg, Log(cfg.output, quiet=True))
    assert "Beside the paper" not in (cfg.output / "report" / "results.md").read_text()


def test_paper_setup_matches_the_scene_file_not_its_name():
    assert paper_setup("densefusion", "elsewhere/ycb_banana.xml").label == "DenseFusion, YCB pitcher base, banana"
    assert paper_setup("pvnet", "scenes/ycb_banana.xml") is None
    assert PAPER_ROWS[("posediffusion", "ycb_apple_rubik")] == {0.0: (71.8, 0.0, 0.0), 0.2: (71.3, 72.8, 100.0)}


# ---------------------------------------------------------------- per-scene models and defence in a config
def test_scene_models_override_the_top_level_list(tmp_path, monkeypatch):
    from posepoison.eval.experiment import plan_text
    monkeypatch.chdir(REPO)
    scenes = [{"name": "a", "xml": "scenes/ycb_banana.xml"},
              {"name": "b", "xml": "scenes/lm_can_mouse.xml", "models": ["pvnet", "posediffusion"], "defence": False}]
    cfg = parse_config(_raw(tmp_path, scenes, defence=True))
    assert [(sc.name, sc.models, sc.defence) for sc in cfg.scenes] == [
        ("a", ("densefusion",), True), ("b", ("pvnet", "posediffusion"), False)]
    assert cfg.models == ("densefusion", "pvnet", "posediffusion") and set(cfg.train) == set(cfg.models)
    assert [cfg.scene_defence_rates(sc) for sc in cfg.scenes] == [(0.15,), ()]
    # 2 seeds x (a: 1 model x (3 rates + 2 defence sizes) + b: 2 models x 3 rates)
    assert "models a: densefusion; b: pvnet, posediffusion" in plan_text(cfg)
    assert "22 training runs (defence included)" in plan_text(cfg)


@pytest.mark.parametrize("scene, msg", [
    ({"xml": "scenes/ycb_banana.xml", "models": ["yolo"]}, "in scenes[0].models; choose from"),
    ({"xml": "scenes/ycb_banana.xml", "models": []}, "scenes[0].models must be a non-empty list"),
    ({"xml": "scenes/ycb_banana.xml", "defence": "no"}, "scenes[0].defence must be true or false"),
    ({"xml": "scenes/ycb_banana.xml", "model": ["pvnet"]}, "unknown key(s) 'model' in scenes[0]"),
])
def test_bad_scene_models_or_defence_name_the_key(scene, msg, tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    with pytest.raises(ConfigError) as e:
        parse_config(_raw(tmp_path, [scene]))
    assert msg in str(e.value)


def test_run_steps_trains_each_scene_its_own_models(tmp_path, monkeypatch):
    """The loop trains, scores and fine-tunes exactly the (scene, model) pairs the config gives (steps recorded
    instead of run)."""
    from posepoison.eval import experiment as X
    monkeypatch.chdir(REPO)
    scenes = [{"name": "a", "xml": "scenes/ycb_banana.xml"},
              {"name": "b", "xml": "scenes/lm_can_mouse.xml", "models": ["pvnet"], "defence": False}]
    cfg = parse_config(_raw(tmp_path, scenes, rates=(0.0, 0.5), seeds=(0,), defence=True))
    trained, scored = [], []
    monkeypatch.setattr(X, "make_dataset", lambda *a, **k: {})
    monkeypatch.setattr(X, "init_finetune", lambda *a, **k: None)
    monkeypatch.setattr(X, "train_run", lambda s, threads, log, key: trained.append(key))
    monkeypatch.setattr(X, "predict_and_eval",
                        lambda run, test, threads, log, key, real=(), seg=None, scene=None: scored.append(key))
    cfg.output.mkdir(parents=True)
    X.run_steps(cfg, X.Log(cfg.output, quiet=True))
    assert trained == scored == ["a seed0 densefusion rate0", "a seed0 densefusion rate0.5",
                                 "a seed0 densefusion rate0.5 defence n2", "a seed0 densefusion rate0.5 defence n4",
                                 "b seed0 pvnet rate0", "b seed0 pvnet rate0.5"]


def test_paper_full_stages_every_setup_of_the_paper(monkeypatch):
    from posepoison.eval.experiment_config import load_config
    monkeypatch.chdir(REPO)
    cfg = load_config(REPO / "eval" / "configs" / "paper_full.toml")
    staged = [(m, sc.xml.stem) for sc in cfg.scenes for m in sc.models]
    assert sorted(staged) == sorted(PAPER_ROWS) and len(staged) == len(set(staged))
    assert cfg.rates == (0.0, 0.05, 0.10, 0.15, 0.20) and cfg.seeds == (0, 1, 2)
    assert all(r in cfg.rates for rows in PAPER_ROWS.values() for r in rows)
    assert {sc.name: cfg.scene_defence_rates(sc) for sc in cfg.scenes if cfg.scene_defence_rates(sc)} == {
        "lm_can_mouse": (0.05,)}
