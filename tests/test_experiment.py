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
MAIN_COLS = ["ADD-C", "PEA-C", "2DPE-C", "ADD-P", "PEA-P", "2DPE-P", "ASR", "broken-C", "targeted"]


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
    ev = json.loads((tiny / "runs/ycb_banana/seed0/densefusion/rate0.5/eval_test_clean.json").read_text())
    assert float(rows[1]["broken-C"]) == pytest.approx(100 * ev["broken"], abs=1e-3)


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
    from posepoison.render.manifest import folder_sha256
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
    from posepoison.eval.experiment import init_finetune, train_settings
    from posepoison.eval.experiment_config import TrainCfg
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
    "bad ema": ("crop_size = 64", "crop_size = 64\nema = 1.0", "train.ema must be in [0, 1)"),
    "defence without a poisoned rate": ("rates = [0.0, 0.5]", "rates = [0.0]", "add a rate > 0"),
    "segmentation key unknown": ("[defence]", "[train.segmentation]\nepochz = 1\n\n[defence]",
                                 "unknown key(s) 'epochz' in [train.segmentation]"),
    "segmentation bad crop": ("[defence]", "[train.segmentation]\ncrop_size = 100\n\n[defence]",
                              "train.segmentation.crop_size"),
    "segmentation without a mask model": ('models = ["densefusion"]', 'models = ["pvnet"]',
                                          "no scene trains either"),
    "not toml": ("seeds = [0]", "seeds = [", "not valid TOML"),
    "trigger brightness not a range": ("min_trigger_px = 20", "min_trigger_px = 20\ntrigger_brightness = [0.5]",
                                       "attack.trigger_brightness"),
    "trigger brightness zero": ("min_trigger_px = 20", "min_trigger_px = 20\ntrigger_brightness = [0.0, 1.0]",
                                "--trigger-brightness MIN:MAX needs 0 < MIN"),
    "train insertion unknown": ("min_trigger_px = 20", "min_trigger_px = 20\ntrain_insertion = \"pasted\"",
                                "train_insertion must be one of render, poison-bop"),
    "trigger brightness with paste": ("min_trigger_px = 20", "min_trigger_px = 20\ntrigger_brightness = [0.5, 1.0]"
                                      "\ntrigger_composite = \"paste\"", "drop one of the two"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_invalid_config_exits_2_and_writes_nothing(case, tmp_path, capsys, monkeypatch):
    old, new, msg = BAD[case]
    text = TINY.read_text()
    assert text.count(old) == 1
    if case == "segmentation without a mask model":  # PVNet only, and a segmentation table
        text = text.replace("[defence]\n", "[train.segmentation]\nepochs = 1\n\n[defence]\n")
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
    from posepoison.eval.experiment_config import load_config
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
    from posepoison.eval.experiment_config import load_config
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


# ---------------------------------------------------------------- [real] sets and [randomize]
from helpers import SHARED  # noqa: E402

REAL_CAT = REPO / "eval" / "configs" / "real_cat.toml"
LINEMOD_CAT = SHARED / "datasets" / "linemod_cat"


def _with_real(text: str, entries: str) -> str:
    """tiny.toml's text without the defence plus [[real]] entries."""
    assert text.count("[defence]\n") == 1
    return text.replace("[defence]\n", "[defence]\nenabled = false\n") + "\n" + entries


def _real_entry(name, path, split, obj_id, **extra) -> str:
    lines = [f'name = "{name}"', f'path = "{path}"', f'split = "{split}"', f"obj_id = {obj_id}"]
    lines += [f"{k} = {str(v).lower() if isinstance(v, bool) else v}" for k, v in extra.items()]
    return "[[real]]\n" + "\n".join(lines) + "\n"


def _subset_by_hand(src, split, scene, keep, dst):
    """A BOP copy of src holding only frames `keep` of split/scene: files copied, scene JSONs cut (made here, not by
    the runner, so the comparison below does not rest on the runner's own subset)."""
    import shutil
    shutil.copytree(src / "models", dst / "models")
    if (src / "camera.json").exists():
        shutil.copy(src / "camera.json", dst / "camera.json")
    s, d = src / split / scene, dst / split / scene
    for sub in (p for p in s.iterdir() if p.is_dir()):
        (d / sub.name).mkdir(parents=True)
        for f in sub.iterdir():
            if int(f.name[:6]) in keep:
                shutil.copy(f, d / sub.name / f.name)
    for js in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json", "scene_attack.json"):
        if (s / js).exists():
            (d / js).write_text(json.dumps({k: v for k, v in json.loads((s / js).read_text()).items() if int(k) in keep}))
    return dst / split


def _by_hand(run, data, tmp, refine="none", *extra) -> dict:
    """predict-pose (with `extra` options) and eval-pose run by hand on `data` with the run's checkpoint; ADD-S
    counted here from the CSV."""
    import numpy as np
    from posepoison.eval.cli import main as eval_main
    from posepoison.eval.metrics import adds
    from posepoison.models.cli import predict_main
    from posepoison.core import bop
    csv_p, js = tmp / f"hand_{refine}.csv", tmp / f"hand_{refine}.json"
    assert predict_main(["--ckpt", str(run), "--data", str(data), "--out", str(csv_p), "--refine", refine,
                         *extra]) == 0
    assert eval_main(["--pred", str(csv_p), "--data", str(data), "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    models = bop.find_models_dir(bop.find_scene_dirs(data)[0])
    est = bop.read_results_csv(csv_p)
    obj = est[0].obj_id
    pts, diameter = bop.read_model(models, obj)[0], bop.read_models_info(models)[obj]["diameter"]
    ok = []
    for sd in bop.find_scene_dirs(data):
        for im, gts in sorted(bop.read_scene_gt(sd).items()):
            g = next(x for x in gts if x.obj_id == obj)
            e = [x for x in est if (x.scene_id, x.im_id) == (int(sd.name), im)]
            ok.append(bool(e) and adds(e[0].R[None], e[0].t_mm[None], g.R[None], g.t_mm[None], pts)[0] < 0.1 * diameter)
    res["ADD-S"] = float(np.mean(ok))
    return res


def _check_rows(rows, label, hand):
    """The report's real.csv row `label` holds the by-hand numbers (in %, the rotation error in degrees)."""
    row = next(r for r in rows if r["set"] == label)
    assert int(row["frames"]) == hand["n_frames"]
    for col, key in (("ADD", "ADD"), ("ADD-S", "ADD-S"), ("5cm5deg", "PEA"), ("2DPE", "2DPE")):
        assert float(row[col]) == pytest.approx(100 * hand[key], abs=1e-3), (label, col)
    assert float(row["mean rot. err."]) == pytest.approx(hand["mean_rot_err_deg"], abs=1e-3), label


@pytest.fixture(scope="module")
def real_exp(tmp_path_factory):
    """tiny.toml at rate 0 without the defence, its target numbered 6 (LINEMOD's cat), with [real] sets: a split
    rendered here (a synthetic BOP split standing in for photographs) whole and at stride 2, and, with ../shared,
    the first 3 frames of linemod_cat (the pitcher model scored on the cat: the numbers mean nothing, the test is
    that they are eval-pose's). Returns (experiment folder, the rendered "real" dataset, the config)."""
    import torch
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("real")
    fake = tmp / "fake"
    render(fake, frames=0, test_frames=3, spp=2, size=(160, 120), splits=("test_clean",), seed=7, threads=1,
           defines={"target_obj_id": "6"})
    text = TINY.read_text()
    for old, new in (("rates = [0.0, 0.5]", "rates = [0.0]"), ("defines = {}", 'defines = { target_obj_id = "6" }'),
                     ("[defence]\n", "[train.segmentation]\nepochs = 1\nlr = 3e-3\n\n[defence]\n")):
        assert text.count(old) == 1
        text = text.replace(old, new)
    real = _real_entry("fake", fake, "test_clean", 6) + _real_entry("fake_sub", fake, "test_clean", 6, stride=2,
                                                                    icp=True, icp_turns=2, seg_candidates=2, seg_tiles=64,
                                                                    icp_reselect=1)
    real += _real_entry("fake_cube", fake, "test_clean", 6, icp_cube=True, icp_reselect=1)
    if LINEMOD_CAT.is_dir():
        real += _real_entry("linemod_cat", "../shared/datasets/linemod_cat", "test", 6, max_frames=3)
    cfg = tmp / "real.toml"
    cfg.write_text(_with_real(text, real))
    out = tmp / "exp"
    assert run_in_repo(cfg, out) == 0
    return out, fake, cfg


def test_real_rows_equal_predict_and_eval_by_hand(real_exp, tmp_path):
    out, fake, _ = real_exp
    rows = [r for r in _csv(out / "report/real.csv") if r["model"] == "densefusion" and float(r["rate"]) == 0]
    assert [r["set"] for r in rows][:8] == ["test_clean (synthetic)", "test_clean (synthetic), own segmentation",
                                            "fake", "fake + ICP", "fake, own segmentation",
                                            "fake + ICP, own segmentation", "fake_sub",
                                            "fake_sub + ICP (2 turns, 1 reselection)"]
    run = out / "runs/ycb_banana/seed0/densefusion/rate0"
    _check_rows(rows, "fake", _by_hand(run, fake / "test_clean", tmp_path))
    _check_rows(rows, "fake + ICP", _by_hand(run, fake / "test_clean", tmp_path, "icp"))
    # [train.segmentation]: one segmentation run per scene and seed, trained on rate 0's frames, whose masks
    # replace the oracle's in the rows named ", own segmentation"
    seg = out / "runs/ycb_banana/seed0/segmentation"
    assert json.loads((seg / "settings.json").read_text())["model"] == "segmentation"
    (tmp_path / "g").mkdir()
    _check_rows(rows, "fake, own segmentation", _by_hand(run, fake / "test_clean", tmp_path / "g", "none",
                                                          "--segmentation", str(seg)))
    _check_rows(rows, "fake + ICP, own segmentation", _by_hand(run, fake / "test_clean", tmp_path / "g", "icp",
                                                                "--segmentation", str(seg)))
    assert json.loads((run / "eval_real_fake_seg.json").read_text())["segmentation"] == str(seg)
    sub = _subset_by_hand(fake, "test_clean", "000000", {0, 2}, tmp_path / "sub")
    (tmp_path / "s").mkdir()
    _check_rows(rows, "fake_sub", _by_hand(run, sub, tmp_path / "s"))
    _check_rows(rows, "fake_sub + ICP (2 turns, 1 reselection)",
                _by_hand(run, sub, tmp_path / "s", "icp", "--icp-turns", "2", "--icp-reselect", "1"))
    ev_r = json.loads((run / "eval_real_fake_sub_icp2r1.json").read_text())
    assert ev_r["icp_turns"] == 2 and ev_r["icp_reselect"] == 1
    # seg_candidates, seg_tiles: the own-segmentation ICP row is predict-pose --seg-candidates K --seg-tiles T, the
    # others do not take them
    _check_rows(rows, "fake_sub + ICP (2 turns, 1 reselection), own segmentation (2 candidates, 64-px tiles)",
                _by_hand(run, sub, tmp_path / "s", "icp", "--icp-turns", "2", "--icp-reselect", "1",
                         "--segmentation", str(seg), "--seg-candidates", "2", "--seg-tiles", "64"))
    ev_c = json.loads((run / "eval_real_fake_sub_icp2r1_c2t64_seg.json").read_text())
    assert ev_c["seg_candidates"] == 2 and ev_c["seg_tiles"] == 64
    assert "seg_candidates" not in json.loads((run / "eval_real_fake_sub_seg.json").read_text())
    # icp_cube: the ICP row is predict-pose --icp-cube
    _check_rows(rows, "fake_cube + ICP (cube starts, 1 reselection)",
                _by_hand(run, fake / "test_clean", tmp_path / "s", "icp", "--icp-cube", "--icp-reselect", "1"))
    ev_q = json.loads((run / "eval_real_fake_cube_icpcuber1.json").read_text())
    assert ev_q["icp_cube"] is True and "icp_turns" not in ev_q
    ev = json.loads((run / "eval_test_clean.json").read_text())
    _check_rows(rows, "test_clean (synthetic)", ev)
    # the Markdown report holds the same table, one per model and rate
    md = (out / "report/results.md").read_text()
    assert "### densefusion, trained on ycb_banana renders, poison rate 0 %" in md
    assert "| set | frames | ADD % | ADD-S % | 5cm5deg % | 2DPE % | mean rot. err. deg |" in md
    js = json.loads((out / "report/real.json").read_text())
    assert [r["set"] for r in js["rows"]] == [r["set"] for r in rows]
    assert js["rows"][1]["ADD-S"] == pytest.approx(float(rows[1]["ADD-S"]), abs=1e-3)


def test_real_figure_has_one_row_per_model_and_a_column_per_frame(real_exp):
    import cv2
    import numpy as np
    from posepoison.eval.figures import BLUE, GREEN, REAL_LEGEND_H, REAL_PANEL_W
    out, _, _ = real_exp
    for name, n_frames in (("fake", 3), ("fake_sub", 2)):
        img = cv2.imread(str(out / f"report/real_{name}_ycb_banana.png"))[..., ::-1]
        # 160 x 120 frames: panels 320 x 240; one model (densefusion), then the legend strip
        assert img.shape == (240 + REAL_LEGEND_H, n_frames * REAL_PANEL_W, 3), name
        photo = img[:240]
        for c in (BLUE, GREEN):  # both outlines are drawn on the frames
            assert np.all(photo == c, axis=-1).sum() > 50, (name, c)


def test_real_rerun_skips_and_a_changed_selection_is_scored_again(real_exp):
    out, fake, cfg = real_exp
    n_log = len((out / "log.txt").read_text().splitlines())
    assert run_in_repo(cfg, out) == 0
    new = (out / "log.txt").read_text().splitlines()[n_log:]
    assert not [line for line in new if " done " in line]
    text = cfg.read_text()
    assert text.count("stride = 2") == 1
    cfg.write_text(text.replace("stride = 2", "stride = 1\nmax_frames = 1"))
    try:
        n_log = len((out / "log.txt").read_text().splitlines())
        assert run_in_repo(cfg, out) == 0
        done = [line.split(" done ", 1)[1].split(" (")[0]
                for line in (out / "log.txt").read_text().splitlines()[n_log:] if " done " in line]
        assert [d for d in done if not d.startswith("report")] == [
            "real subset fake_sub", "predict ycb_banana seed0 densefusion rate0 real_fake_sub",
            "eval ycb_banana seed0 densefusion rate0 real_fake_sub",
            "predict ycb_banana seed0 densefusion rate0 real_fake_sub_icp2r1",
            "eval ycb_banana seed0 densefusion rate0 real_fake_sub_icp2r1",
            "predict ycb_banana seed0 densefusion rate0 real_fake_sub_seg",
            "eval ycb_banana seed0 densefusion rate0 real_fake_sub_seg",
            "predict ycb_banana seed0 densefusion rate0 real_fake_sub_icp2r1_c2t64_seg",
            "eval ycb_banana seed0 densefusion rate0 real_fake_sub_icp2r1_c2t64_seg"]
        ev = json.loads((out / "runs/ycb_banana/seed0/densefusion/rate0/eval_real_fake_sub.json").read_text())
        assert ev["n_frames"] == 1 and ev["real_set"]["max_frames"] == 1
    finally:
        cfg.write_text(text)


@pytest.fixture
def bop_labels(tmp_path):
    """A BOP folder of labels only (no images: the config check reads JSON): objects 1 and 2 modelled, two frames
    labelling object 2 only."""
    info = {"diameter": 100.0, "min_x": -50, "min_y": -50, "min_z": -50, "size_x": 100, "size_y": 100, "size_z": 100}
    (tmp_path / "bop/models").mkdir(parents=True)
    (tmp_path / "bop/models/models_info.json").write_text(json.dumps({"1": info, "2": info}))
    sc = tmp_path / "bop/test/000000"
    sc.mkdir(parents=True)
    g = {"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 800], "obj_id": 2}
    (sc / "scene_gt.json").write_text(json.dumps({"0": [g], "1": [g]}))
    cam = {"cam_K": [500, 0, 80, 0, 500, 60, 0, 0, 1], "depth_scale": 1.0}
    (sc / "scene_camera.json").write_text(json.dumps({"0": cam, "1": cam}))
    (tmp_path / "bop/train").mkdir()
    return tmp_path / "bop"


BAD_REAL = {  # case: ([[real]] keys, words the message must hold); BOP stands for the bop_labels folder
    "missing folder": (dict(path="BOP/nope"), "real[0].path: BOP folder"),
    "split without scene_gt.json": (dict(split="train"), "real[0].split: "),
    "obj_id not labelled": (dict(obj_id=1), "real[0].obj_id 1 is not labelled in any frame"),
    "obj_id not the target": (dict(obj_id=2), "real[0].obj_id 2 is not the target"),
    "obj_id without a model": (dict(obj_id=1, models="drop 1"), "real[0].obj_id 1 has no model"),
    "unknown key": (dict(stridee=2), "unknown key(s) 'stridee' in real[0]"),
    "missing obj_id": (dict(obj_id=None), "real[0].obj_id is required"),
    "max_frames 0": (dict(max_frames=0), "real[0].max_frames must be >= 1"),
    "stride not an integer": (dict(stride=1.5), "real[0].stride must be an integer"),
    "icp not a boolean": (dict(icp='"yes"'), "real[0].icp must be true or false"),
    "icp_turns 0": (dict(icp_turns=0), "real[0].icp_turns must be >= 1"),
    "icp_turns without icp": (dict(icp="false", icp_turns=4), "real[0].icp_turns 4 sets where ICP starts; set icp = true"),
    "seg_candidates 0": (dict(seg_candidates=0), "real[0].seg_candidates must be >= 1"),
    "seg_candidates without icp": (dict(icp="false", seg_candidates=3), "real[0].seg_candidates 3 picks among learnt masks"),
    "seg_candidates without a segmentation": (dict(seg_candidates=3), "add a [train.segmentation] table or drop it"),
    "seg_tiles negative": (dict(seg_tiles=-1), "real[0].seg_tiles must be >= 0"),
    "icp_reselect without icp": (dict(icp="false", icp_reselect=2), "real[0].icp_reselect 2 adds ICP rounds"),
    "icp_cube not a boolean": (dict(icp_cube=1), "real[0].icp_cube must be true or false"),
    "icp_cube without icp": (dict(icp="false", icp_cube="true"), "real[0].icp_cube sets where ICP starts; set icp = true"),
    "icp_cube with icp_turns": (dict(icp_cube="true", icp_turns=4), "real[0].icp_cube starts ICP from every quarter turn"),
    "seg_tiles without candidates": (dict(seg_tiles=320), "real[0].seg_tiles 320 is a tile side in pixels"),
    "triggered not a boolean": (dict(triggered='"yes"'), "real[0].triggered must be true or false"),
    "name with a slash": (dict(name='"a/b"'), "real[0].name 'a/b' must be unique"),
}


@pytest.mark.parametrize("case", sorted(BAD_REAL))
def test_invalid_real_set_exits_2_naming_the_key(case, bop_labels, tmp_path, capsys, monkeypatch):
    keys, msg = BAD_REAL[case]
    keys = dict(keys)
    if keys.pop("models", None):
        p = bop_labels / "models/models_info.json"
        p.write_text(json.dumps({"2": json.loads(p.read_text())["2"]}))
    entry = {"name": '"lab"', "path": f'"{bop_labels}"', "split": '"test"', "obj_id": 1}
    for k, v in keys.items():
        if k == "path":
            v = f'"{str(v).replace("BOP", str(bop_labels))}"'
        elif k == "split":
            v = f'"{v}"'
        entry[k] = v
    lines = [f"{k} = {v}" for k, v in entry.items() if v is not None]
    cfg = tmp_path / "bad.toml"
    cfg.write_text(_with_real(TINY.read_text(), "[[real]]\n" + "\n".join(lines) + "\n"))
    out = tmp_path / "out"
    monkeypatch.chdir(REPO)
    assert run_main(cfg, "--out", out) == 2
    err = capsys.readouterr().err
    assert err.startswith("run-experiment: error:") and msg in err and "Traceback" not in err, err
    assert not out.exists()


def test_real_as_one_table_or_a_list(bop_labels, monkeypatch):
    """[real] (one table) and [[real]] (a list) read alike; frames are taken with stride, then max_frames."""
    from posepoison.eval.experiment_config import parse_config, real_frames
    monkeypatch.chdir(REPO)
    raw = tomllib.loads(TINY.read_text())
    raw["defence"]["enabled"] = False
    (bop_labels / "models/models_info.json").write_text(
        (bop_labels / "models/models_info.json").read_text().replace('"1"', '"3"').replace('"2"', '"1"'))
    gt = bop_labels / "test/000000/scene_gt.json"
    gt.write_text(gt.read_text().replace('"obj_id": 2', '"obj_id": 1'))
    one = dict(name="lab", path=str(bop_labels), split="test", obj_id=1)
    a = parse_config({**raw, "real": one}).real
    b = parse_config({**raw, "real": [one]}).real
    assert a == b and len(a) == 1 and a[0].icp and a[0].split_dir == bop_labels / "test"
    r = parse_config({**raw, "real": [{**one, "stride": 2}]}).real[0]
    assert [im for _, im in real_frames(r, "x")] == [0]
    r = parse_config({**raw, "real": [{**one, "max_frames": 1}]}).real[0]
    assert [im for _, im in real_frames(r, "x")] == [0]
    assert [im for _, im in real_frames(a[0], "x")] == [0, 1]


def test_randomize_and_the_scene_view_defaults_reach_the_renderer(monkeypatch):
    """[randomize] sets render-poison's options; the scene's view and upright <default>s apply as render-poison
    applies them (lm_cat_real.xml: 0.65 to 1.1 m, 80 % upright)."""
    from posepoison.eval.experiment import render_settings
    from posepoison.eval.experiment_config import parse_config
    monkeypatch.chdir(REPO)
    raw = tomllib.loads(TINY.read_text())
    raw.update(rates=[0.0], scenes=[{"name": "cat", "xml": "scenes/lm_cat_real.xml"}],
               randomize={"textures": True, "envmap": "sky", "area_lights": [0, 2], "depth_noise": True,
                          "rgb_degrade": True, "view_inplane_deg": "-10:10"})
    raw["defence"]["enabled"] = False
    cfg = parse_config(raw)
    s = render_settings(cfg, cfg.scenes[0], REPO / "x", 3, 0.0, 7, ("train",))
    assert s.view.distance_m == (0.65, 1.1) and s.view.elevation_deg == (10.0, 85.0)
    assert s.view.inplane_deg == (-10.0, 10.0) and s.view.lookat_jitter_m == 0.1
    assert s.placement.upright_fraction == 0.8 and s.placement.up_model == (0.0, 0.0, -1.0)
    assert s.randomization.textures and s.randomization.envmap == "sky" and s.randomization.area_lights == (0, 2)
    assert s.depth_noise is not None and s.rgb_degrade is not None
    assert (s.frames, s.seed, s.spp, s.size, s.splits) == (7, 3, 2, (160, 120), ("train",))
    assert s.trigger_policy.min_trigger_px == 20 and s.placement.min_visib_fract == 0.6


def test_tiny_render_settings_are_unchanged_by_the_randomize_section(monkeypatch):
    """Without [randomize] a dataset's settings are those the runner always gave (finished datasets stay valid)."""
    from posepoison.attack.offset import AttackOffset
    from posepoison.attack.placement import PlacementPolicy
    from posepoison.eval.experiment import render_settings
    from posepoison.eval.experiment_config import load_config
    from posepoison.render.dataset_job import RenderSettings
    from posepoison.render.sampling import PlacementConfig
    monkeypatch.chdir(REPO)
    cfg = load_config(TINY)
    s = render_settings(cfg, cfg.scenes[0], REPO / "x", 0, 0.5, 4, ("train",))
    assert s == RenderSettings(scene="scenes/ycb_banana.xml", out=str(REPO / "x"), frames=4, test_frames=2, spp=2,
                               seed=0, size=(160, 120), defines={}, poison_rate=0.5,
                               offset=AttackOffset((80.0, 0.0, 0.0), (0.0, 0.0, 90.0), "euler_xyz", "object"),
                               trigger_policy=PlacementPolicy(policy="table", min_trigger_px=20),
                               placement=PlacementConfig(min_visib_fract=0.6), threads=1, splits=("train",))


BAD_RANDOMIZE = {
    "unknown key": ("texturez = true", "unknown key(s) 'texturez' in [randomize]"),
    "flag not a boolean": ('textures = "yes"', "randomize.textures must be true or false"),
    "bad range": ('area_lights = "0-2"', "--area-lights expects MIN:MAX"),
    "distractors without a folder": ('distractors = "1:3"', "distractors need a folder of meshes"),
    "missing distractor folder": ('distractors = [1, 3]\ndistractor_dir = "nope/dir"', "distractor folder nope/dir does not exist"),
    "range of three": ("area_lights = [0, 1, 2]", "randomize.area_lights must be a list of 2"),
    "upright fraction above 1": ("upright_fraction = 1.5", "--upright-fraction must be within 0 to 1"),
}


@pytest.mark.parametrize("case", sorted(BAD_RANDOMIZE))
def test_invalid_randomize_exits_2(case, tmp_path, capsys, monkeypatch):
    line, msg = BAD_RANDOMIZE[case]
    cfg = tmp_path / "bad.toml"
    cfg.write_text(TINY.read_text().replace("[defence]\n", f"[randomize]\n{line}\n\n[defence]\n"))
    monkeypatch.chdir(REPO)
    assert run_main(cfg, "--out", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert err.startswith("run-experiment: error:") and msg in err and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.skipif(not LINEMOD_CAT.is_dir(), reason=f"{LINEMOD_CAT} absent")
def test_real_cat_config_reads_and_plans(capsys, monkeypatch):
    monkeypatch.chdir(REPO)
    assert run_main(REAL_CAT, "--dry-run") == 0
    out = capsys.readouterr().out
    assert ("models pvnet, densefusion, posediffusion, rates [0.0], 500+40+40 frames at 8 spp, 3 training runs "
            "(defence included) and 1 segmentation run(s) (their masks scored beside the oracle's), scored on real "
            "set linemod_cat (../shared/datasets/linemod_cat/test, obj_id 6, with and without ICP (ICP from the 24 "
            "cube turns) (2 ICP reselections); own segmentation + ICP from 3 candidate masks (also from 320-px tiles))") \
        in out, out


@pytest.mark.skipif(not LINEMOD_CAT.is_dir(), reason=f"{LINEMOD_CAT} absent")
def test_real_linemod_frames_equal_predict_and_eval_by_hand(real_exp, tmp_path):
    """The report's linemod_cat rows (max_frames 3, a path relative to ../shared) are predict-pose + eval-pose run by
    hand on a copy of those 3 real frames; the figure shows them in 320 x 240 panels."""
    import cv2
    from posepoison.eval.figures import REAL_LEGEND_H, REAL_PANEL_W
    out, _, _ = real_exp
    rows = [r for r in _csv(out / "report/real.csv") if r["set"].startswith("linemod_cat")]
    assert [r["set"] for r in rows] == ["linemod_cat", "linemod_cat + ICP", "linemod_cat, own segmentation",
                                        "linemod_cat + ICP, own segmentation"]
    run = out / "runs/ycb_banana/seed0/densefusion/rate0"
    sub = _subset_by_hand(LINEMOD_CAT, "test", "000006", {0, 1, 3}, tmp_path / "lm3")  # the first 3 labelled frames
    hand = _by_hand(run, sub, tmp_path)
    assert hand["n_frames"] == 3 and hand["mean_rot_err_deg"] > 0
    _check_rows(rows, "linemod_cat", hand)
    _check_rows(rows, "linemod_cat + ICP", _by_hand(run, sub, tmp_path, "icp"))
    img = cv2.imread(str(out / "report/real_linemod_cat_ycb_banana.png"))
    assert img.shape == (240 + REAL_LEGEND_H, 3 * REAL_PANEL_W, 3)  # 640 x 480 photos, halved
