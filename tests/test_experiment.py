"""run-experiment on eval/configs/tiny.toml: every report file with the paper's columns, a rerun that skips
everything, clean frames shared byte for byte with a full render, the defence's weight initialisation, bad configs."""
from __future__ import annotations

import csv
import json
import os
import tomllib

import pytest

from helpers import REPO, render

TINY = REPO / "eval" / "configs" / "tiny.toml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MAIN_COLS = ["ADD-C", "PEA-C", "2DPE-C", "ADD-P", "PEA-P", "2DPE-P", "ASR", "targeted"]


def run_main(*argv) -> int:
    from posepoison.eval.experiment import main
    return main([*map(str, argv), "--quiet"])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny experiment run once (from the repository root, where the config's scene paths are relative to)."""
    import torch
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("exp") / "tiny"
    rerun_tiny(out)
    return out


def _csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_report_files_and_columns(tiny):
    rep = tiny / "report"
    rows = _csv(rep / "results.csv")
    assert list(rows[0])[:4] == ["scene", "model", "rate", "n_seeds"]
    for c in MAIN_COLS:
        assert c in rows[0] and f"{c}_std" in rows[0]
    assert [(r["model"], float(r["rate"])) for r in rows] == [("densefusion", 0.0), ("densefusion", 50.0)]
    for r in rows:
        for c in MAIN_COLS:
            assert 0.0 <= float(r[c]) <= 100.0
        assert r["ADD-C_std"] == ""  # one seed: no std
    md = (rep / "results.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| scene"))
    assert [h.strip() for h in header.strip("|").split("|")] == ["scene", "model", "rate"] + [f"{c} %" for c in MAIN_COLS]
    tex = (rep / "results.tex").read_text()
    assert r"\begin{tabular}" in tex and "ADD-C" in tex and "2DPE-P" in tex and tex.count(r"\\") >= 3
    d = _csv(rep / "defence.csv")
    assert [(float(r["ratio"]), int(r["n_clean"])) for r in d] == [(0.0, 0), (0.5, 2), (1.0, 4)]
    for c in ("ADD-C", "ADD-P", "ASR"):
        assert c in d[0]
    dh = next(line for line in (rep / "defence.md").read_text().splitlines() if line.startswith("| scene"))
    assert [h.strip() for h in dh.strip("|").split("|")] == ["scene", "model", "rate", "ratio", "n_clean", "ADD-C %",
                                                            "ADD-P %", "ASR %", "targeted %"]
    assert r"\begin{tabular}" in (rep / "defence.tex").read_text()
    for name in ("add_c.png", "add_p.png", "asr.png", "defence.png", "figure4_ycb_banana_densefusion.png"):
        b = (rep / name).read_bytes()
        assert b[:8] == PNG_MAGIC and len(b) > 5000, name
    # the rate-0 row's ADD-C is the eval JSON's ADD on test_clean, in %
    import json
    ev = json.loads((tiny / "runs/ycb_banana/seed0/densefusion/rate0/eval_test_clean.json").read_text())
    assert float(rows[0]["ADD-C"]) == pytest.approx(100 * ev["ADD"], abs=1e-3)
    ev = json.loads((tiny / "runs/ycb_banana/seed0/densefusion/rate0.5/eval_test_triggered.json").read_text())
    assert ev["reference"] == "attack" and float(rows[1]["ASR"]) == pytest.approx(100 * ev["ASR"], abs=1e-3)


def test_rerun_skips_everything(tiny):
    def snapshot():
        return {p: p.stat().st_mtime_ns for p in tiny.rglob("*")
                if p.is_file() and p.name not in ("log.txt", "timings.jsonl")}
    before = snapshot()
    n_log = len((tiny / "log.txt").read_text().splitlines())
    rerun_tiny(tiny)
    assert snapshot() == before
    new = (tiny / "log.txt").read_text().splitlines()[n_log:]
    assert not [line for line in new if " done " in line]
    steps = [line for line in new if " skip " in line]
    # 5 datasets, 4 trainings, 8 predictions, 8 evaluations, the report
    assert len(steps) == 26 and "0 steps run, 26 skipped" in new[-1]


def run_in_repo(cfg, out) -> int:
    """run-experiment CONFIG --out OUT from the repository root, where the configs' scene paths are relative to."""
    cwd = os.getcwd()
    os.chdir(REPO)
    try:
        return run_main(cfg, "--out", out)
    finally:
        os.chdir(cwd)


def rerun_tiny(tiny):
    """Run the tiny config into `tiny` (again, when it exists)."""
    assert run_in_repo(TINY, tiny) == 0


def test_resume_redoes_only_what_is_missing(tiny, tmp_path):
    ev = tiny / "runs/ycb_banana/seed0/densefusion/rate0.5/eval_test_triggered.json"
    old = ev.read_bytes()
    ev.unlink()
    n_log = len((tiny / "log.txt").read_text().splitlines())
    rerun_tiny(tiny)
    done = [line.split(" done ", 1)[1] for line in (tiny / "log.txt").read_text().splitlines()[n_log:] if " done " in line]
    # the same bytes come back, so the report (keyed by its inputs' hash) stays as it is
    assert [d.split(" (")[0] for d in done] == ["eval ycb_banana seed0 densefusion rate0.5 test_triggered"]
    assert ev.read_bytes() == old


def test_shared_frames_equal_a_full_render(tiny, tmp_path):
    """The rate-0.5 train split built from linked rate-0 frames is byte-identical to rendering it whole."""
    from posepoison.attack.placement import PlacementPolicy
    from posepoison.render.pipeline import folder_sha256
    cfg = tomllib.loads(TINY.read_text())
    r = cfg["render"]
    full = tmp_path / "full"
    render(full, frames=r["train_frames"], test_frames=r["test_frames"], spp=r["spp"], size=tuple(r["size"]),
           poison_rate=0.5, splits=("train",), threads=1,
           trigger_policy=PlacementPolicy(policy="table", min_trigger_px=cfg["attack"]["min_trigger_px"]))
    ds = tiny / "datasets/ycb_banana/seed0"
    shard = ds / "rate0.5/train/000000"
    assert folder_sha256(shard) == folder_sha256(full / "train/000000")
    # frames 0 and 3 are the unpoisoned ones: the same inode (or at least the same bytes) as the rate-0 frames
    import json
    att = json.loads((shard / "scene_attack.json").read_text())
    clean = [int(k) for k, v in att.items() if not v["triggered"]]
    assert len(clean) == 2
    for i in clean:
        a, b = shard / f"rgb/{i:06d}.png", ds / f"rate0/train/000000/rgb/{i:06d}.png"
        assert a.read_bytes() == b.read_bytes()
    man = json.loads((ds / "rate0.5/manifest.json").read_text())
    assert man["complete"] and man["run"]["frames_linked"] == 2 and man["run"]["frames_rendered"] == 2
    # the defence's smaller clean set is a prefix of the bigger one, linked, with no frame rendered
    man = json.loads((ds / "defence_clean/n2/manifest.json").read_text())
    assert man["run"]["frames_linked"] == 2 and man["run"]["frames_rendered"] == 0
    assert man["settings"]["seed"] == 0 + 1000


def test_finetune_starts_from_the_backdoored_weights(tiny, tmp_path):
    import torch
    from posepoison.eval.experiment import TrainCfg, init_finetune, train_settings
    from posepoison.models.train import load_checkpoint
    src = tiny / "runs/ycb_banana/seed0/densefusion/rate0.5"
    cfg = tomllib.loads(TINY.read_text())["train"]
    t = TrainCfg(**{k: v for k, v in cfg.items()})
    s = train_settings("densefusion", t, [tiny / "datasets/ycb_banana/seed0/defence_clean/n2/train"], tmp_path / "ft", 0)
    init_finetune(src, s)
    a, b = load_checkpoint(src / "last.pt"), load_checkpoint(tmp_path / "ft" / "last.pt")
    assert b["epoch"] == 0 and b["settings"]["data"] == s.data and b["optimizer"]["state"] == {}
    assert a["model"].keys() == b["model"].keys()
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    # and the fine-tuned run of the experiment did move away from them
    c = load_checkpoint(src / "defence/n4/last.pt")
    assert c["epoch"] == 1 and not all(torch.equal(a["model"][k], c["model"][k]) for k in a["model"])


BAD = {  # case: (line of tiny.toml, its replacement, words the message must hold)
    "rate above 1": ("rates = [0.0, 0.5]", "rates = [0.0, 1.5]", "outside [0, 1]"),
    "negative rate": ("rates = [0.0, 0.5]", "rates = [-0.1, 0.5]", "outside [0, 1]"),
    "unknown model": ('models = ["densefusion"]', 'models = ["yolo"]', "choose from pvnet, densefusion"),
    "missing scene": ('xml = "scenes/ycb_banana.xml"', 'xml = "scenes/nope.xml"', "scenes/nope.xml does not exist"),
    "unknown top key": ("seeds = [0]", "seeds = [0]\nepochz = 3", "unknown key(s) 'epochz' in the top level"),
    "unknown render key": ("spp = 2", "spp = 2\nframez = 3", "unknown key(s) 'framez' in [render]"),
    "unknown train key": ("[defence]", "[train.densefusion]\nlrr = 1\n\n[defence]",
                          "unknown key(s) 'lrr' in [train.densefusion]"),
    "bad crop": ("crop_size = 64", "crop_size = 60", "multiple of 8"),
    "bad crop scale": ("crop_size = 64", "crop_size = 64\ncrop_scale = 0.5", "train.crop_scale must be >= 1"),
    "bad precision": ("crop_size = 64", 'crop_size = 64\nprecision = "fp16"', "train.precision must be one of"),
    "bad refine iters": ("crop_size = 64", "crop_size = 64\nrefine_iters = -1", "train.refine_iters must be >= 0"),
    "defence without a poisoned rate": ("rates = [0.0, 0.5]", "rates = [0.0]", "add a rate > 0"),
    "not toml": ("seeds = [0]", "seeds = [", "not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_invalid_config_exits_2_and_writes_nothing(case, tmp_path, capsys, monkeypatch):
    old, new, msg = BAD[case]
    text = TINY.read_text()
    assert text.count(old) == 1
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text.replace(old, new))
    out = tmp_path / "out"
    monkeypatch.chdir(REPO)
    assert run_main(cfg, "--out", out) == 2
    err = capsys.readouterr().err
    assert err.startswith("run-experiment: error:") and msg in err, err
    assert not out.exists()


def test_changed_training_settings_are_refused(tiny, tmp_path, capsys):
    """A config whose training settings differ from a finished run's must not skip it (its table would be stale)."""
    text = TINY.read_text()
    assert text.count("crop_size = 64") == 1
    cfg = tmp_path / "changed.toml"
    cfg.write_text(text.replace("crop_size = 64", "crop_size = 64\ncrop_scale = 1.5"))
    runs = tiny / "runs"
    before = {p: p.stat().st_mtime_ns for p in runs.rglob("*") if p.is_file()}
    assert run_in_repo(cfg, tiny) == 1
    err = capsys.readouterr().err
    assert err.startswith("run-experiment: error:") and "crop_scale 1.3 -> 1.5" in err and "delete" in err, err
    assert {p: p.stat().st_mtime_ns for p in runs.rglob("*") if p.is_file()} == before


def test_finetune_of_a_retrained_model_is_refused(tiny, capsys):
    """A defence run made from an earlier version of its source model must not be kept as if it were current."""
    import torch
    ck_path = tiny / "runs/ycb_banana/seed0/densefusion/rate0.5/last.pt"
    original = ck_path.read_bytes()
    ck = torch.load(ck_path, weights_only=True)
    k = next(k for k, v in ck["model"].items() if v.is_floating_point())
    ck["model"][k] = ck["model"][k] + 1e-3  # what training it again would do
    torch.save(ck, ck_path)
    try:
        assert run_in_repo(TINY, tiny) == 1
    finally:
        ck_path.write_bytes(original)
    err = capsys.readouterr().err
    assert "defence/n2 was fine-tuned from an earlier" in err and "delete" in err, err


def test_timings_count_a_rerun_step_once(tmp_path):
    """A step run again in a later sitting replaces its earlier time; skipped steps are left out."""
    from posepoison.eval.tables import timings_table
    rows = [{"step": "train", "key": "a", "skipped": False, "wall_s": 100.0},
            {"step": "train", "key": "b", "skipped": False, "wall_s": 50.0},
            {"step": "train", "key": "a", "skipped": True, "wall_s": 0.0},
            {"step": "train", "key": "a", "skipped": False, "wall_s": 70.0},   # retrained after a config change
            {"step": "render", "key": "a", "skipped": False, "wall_s": 10.0, "rendered": 5, "linked": 2}]
    (tmp_path / "timings.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    lines = timings_table(tmp_path).splitlines()
    assert lines[1:] == ["render,1,10.00,10.00,5,2", "train,2,120.00,60.00,0,0"], lines


# ---------------------------------------------------------------- YAML configs, --dry-run
TINY_YAML = """\
# eval/configs/tiny.toml, line for line, in YAML
output: out/experiments/tiny
models: [densefusion]
rates: [0.0, 0.5]
seeds: [0]
scenes:
  - name: ycb_banana
    xml: scenes/ycb_banana.xml
    defines: {}
render:
  train_frames: 4
  test_frames: 2
  spp: 2
  size: [160, 120]
  threads: 1
attack:
  offset_t_mm: [80.0, 0.0, 0.0]
  offset_rot_deg: [0.0, 0.0, 90.0]
  offset_frame: object
  min_trigger_px: 20
train:
  epochs: 1
  batch_size: 4
  crop_size: 64
  width: 8
  n_points: 100
  workers: 0
  threads: 1
defence:
  ratios: [0.5, 1.0]
  epochs: 1
  lr: LR
report:
  figure_frame: 0
"""


def _without_source(cfg):
    import dataclasses
    return dataclasses.replace(cfg, source=None)


def test_yaml_config_equals_its_toml_equivalent(tmp_path, monkeypatch):
    from posepoison.eval.experiment import load_config
    monkeypatch.chdir(REPO)
    y = tmp_path / "tiny.yaml"
    y.write_text(TINY_YAML.replace("LR", "1.0e-4"))
    a, b = load_config(TINY), load_config(y)
    assert b.source == y and b.defence.lr == 1e-4 and b.render.size == a.render.size
    assert _without_source(a) == _without_source(b)
    # and a change in the YAML shows: the comparison is not vacuous
    y.write_text(TINY_YAML.replace("LR", "1.0e-4").replace("spp: 2", "spp: 3"))
    assert _without_source(load_config(y)) != _without_source(a)


def test_yaml_exponent_without_a_dot_is_a_number(tmp_path, monkeypatch):
    from posepoison.eval.experiment import load_config
    monkeypatch.chdir(REPO)
    y = tmp_path / "tiny.yaml"
    y.write_text(TINY_YAML.replace("LR", "1e-4"))
    assert _without_source(load_config(y)) == _without_source(load_config(TINY))


def test_invalid_yaml_exits_2_naming_it(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(REPO)
    y = tmp_path / "bad.yaml"
    y.write_text(TINY_YAML.replace("LR", "1.0e-4").replace("rates: [0.0, 0.5]", "rates: [0.0, 0.5"))
    assert run_main(y, "--out", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert err.startswith("run-experiment: error:") and "is not valid YAML" in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("suffix", [".toml", ".yaml"])
def test_dry_run_prints_the_plan_and_writes_nothing(tmp_path, capsys, monkeypatch, suffix):
    """Without --out the config's own output folder (relative to the working directory) stays unwritten too."""
    work = tmp_path / "work"
    (work / "scenes").mkdir(parents=True)
    for p in (REPO / "scenes").iterdir():
        (work / "scenes" / p.name).symlink_to(p)
    cfg = work / f"tiny{suffix}"
    cfg.write_text(TINY.read_text() if suffix == ".toml" else TINY_YAML.replace("LR", "1.0e-4"))
    before = sorted(str(p) for p in work.rglob("*"))
    monkeypatch.chdir(work)
    assert run_main(cfg, "--dry-run") == 0
    out = capsys.readouterr().out
    assert out == ("run-experiment: config ok: 1 scene(s) x 1 seed(s), models densefusion, rates [0.0, 0.5], "
                   "4+2+2 frames at 2 spp, 4 training runs (defence included) into out/experiments/tiny\n"), out
    assert sorted(str(p) for p in work.rglob("*")) == before
    assert run_main(cfg, "--dry-run", "--out", tmp_path / "elsewhere") == 0
    assert "into " + str(tmp_path / "elsewhere") in capsys.readouterr().out
    assert not (tmp_path / "elsewhere").exists() and sorted(str(p) for p in work.rglob("*")) == before
