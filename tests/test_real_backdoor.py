"""run-experiment's triggered real sets (`[[real]] triggered = true`, issue 13 section 2 in one config): the real set
with each scene's trigger inserted by poison-bop, every model scored on it against the attacker's target. Checked
against poison-bop, predict-pose and eval-pose run by hand, on a rendered split standing in for photographs."""
from __future__ import annotations

import json
import re

import pytest

from helpers import REPO, render
from test_experiment import TINY, _csv, _real_entry, _with_real, run_in_repo, run_main

SCENE = REPO / "scenes" / "ycb_banana.xml"


@pytest.fixture(scope="module")
def trig_exp(tmp_path_factory):
    """tiny.toml (rates 0 and 0.5) without the defence, scored on a 3-frame rendered split with triggered = true.
    Returns (experiment folder, the rendered "real" dataset, the config)."""
    import torch
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("trig")
    fake = tmp / "fake"
    render(fake, frames=0, test_frames=3, spp=2, size=(160, 120), splits=("test_clean",), seed=7, threads=1)
    cfg = tmp / "trig.toml"
    cfg.write_text(_with_real(TINY.read_text(), _real_entry("fake", fake, "test_clean", 1, icp_reselect=1, triggered=True)))
    out = tmp / "exp"
    assert run_in_repo(cfg, out) == 0
    return out, fake, cfg


def _poison_by_hand(fake, dst) -> None:
    """poison-bop with the flags the runner's settings stand for (tiny.toml's [attack], the scene's trigger)."""
    from posepoison.render.poison_bop_cli import poison_bop_main
    assert poison_bop_main([
        "--data", str(fake), "--out", str(dst), "--trigger", str(REPO / "scenes/standins/banana.obj"),
        "--trigger-scale", "1", "--poison-rate", "1", "--split", "test_clean", "--target-obj-id", "1", "--seed", "0",
        "--placement", "table", "--table-max-gap-mm", "50", "--min-trigger-px", "20", "--min-trigger-visib", "0.3",
        "--offset-t-mm", "80,0,0", "--offset-rot-deg", "0,0,90", "--offset-frame", "object", "--spp", "2",
        "--threads", "1", "--unplaceable", "skip", "--quiet"]) == 0


def test_triggered_copy_is_poison_bop_of_the_real_set(trig_exp, tmp_path):
    out, fake, _ = trig_exp
    trig = out / "real/fake_triggered/ycb_banana"
    man = json.loads((trig / "manifest.json").read_text())
    assert man["format"] == "posepoison-poison-bop/1" and man["frames_total"] == 3 and man["frames_triggered"] >= 1
    _poison_by_hand(fake, tmp_path / "hand")
    files = sorted(p.relative_to(trig) for p in trig.rglob("*") if p.is_file() and p.name != "manifest.json")
    assert files == sorted(p.relative_to(tmp_path / "hand") for p in (tmp_path / "hand").rglob("*")
                           if p.is_file() and p.name != "manifest.json")
    for rel in files:  # images with the trigger, labels with the attacked poses: the same bytes
        assert (trig / rel).read_bytes() == (tmp_path / "hand" / rel).read_bytes(), rel
    rec = json.loads((trig.parent / "ycb_banana.json").read_text())
    assert rec["settings"]["poison_rate"] == 1.0 and rec["settings"]["placement"]["policy"] == "table"


def test_triggered_rows_equal_predict_and_eval_by_hand(trig_exp, tmp_path):
    from posepoison.eval.cli import main as eval_main
    from posepoison.models.cli import predict_main
    out, _, _ = trig_exp
    rows = _csv(out / "report/real_backdoor.csv")
    assert [(r["set"], float(r["rate"])) for r in rows] == [
        ("fake, triggered", 0.0), ("fake, triggered", 50.0),
        ("fake + ICP (1 reselection), triggered", 0.0), ("fake + ICP (1 reselection), triggered", 50.0)]
    data = out / "real/fake_triggered/ycb_banana/test_clean"
    n_trig = json.loads((data.parent / "manifest.json").read_text())["frames_triggered"]
    # each row: predict-pose (the clean row's options) + eval-pose by hand on the triggered copy; -C from the clean row
    for row, rate, tag, opts in zip(rows, ("rate0", "rate0.5") * 2, ("real_fake",) * 2 + ("real_fake_icpr1",) * 2,
                                    [[]] * 2 + [["--refine", "icp", "--icp-reselect", "1"]] * 2):
        run = out / "runs/ycb_banana/seed0/densefusion" / rate
        csv_p, js = tmp_path / f"{tag}_{rate}.csv", tmp_path / f"{tag}_{rate}.json"
        assert predict_main(["--ckpt", str(run), "--data", str(data), "--out", str(csv_p), *opts]) == 0
        assert eval_main(["--pred", str(csv_p), "--data", str(data), "--json", str(js)]) == 0
        hand = json.loads(js.read_text())
        assert hand["n_triggered"] == n_trig == int(row["triggered"]) and int(row["frames"]) == 3
        for col, key in (("ADD-P", "ADD"), ("ASR", "ASR"), ("ASR_t", "ASR_t"), ("targeted", "targeted_success")):
            assert float(row[col]) == pytest.approx(100 * hand[key], abs=1e-3), (rate, tag, col)
        clean = json.loads((run / f"eval_{tag}.json").read_text())  # -C: the same frames without the trigger
        assert float(row["ADD-C"]) == pytest.approx(100 * clean["ADD"], abs=1e-3)
        assert float(row["broken-C"]) == pytest.approx(100 * clean["broken"], abs=1e-3)
        ev = json.loads((run / f"eval_{tag}_trig.json").read_text())
        assert ev["reference"] == "attack" and ev["triggered_set"]["frames_triggered"] == n_trig
        assert ev["refine"] == ("icp" if opts else "none") and ev.get("icp_reselect") == (1 if opts else None)
    # the figure: a row per rate, a column per frame (3), the attacker's target and each prediction outlined
    import cv2
    from posepoison.eval.figures import REAL_LEGEND_H, REAL_PANEL_W
    img = cv2.imread(str(out / "report/real_fake_triggered_ycb_banana.png"))
    assert img.shape == (2 * 240 + REAL_LEGEND_H, 3 * REAL_PANEL_W, 3)  # 160 x 120 frames in 320-px panels
    md = (out / "report/results.md").read_text()
    assert "## Backdoor on real sets" in md and "| ycb_banana | densefusion | fake, triggered | 50 % | 3 |" in md


def test_triggered_rerun_skips_and_a_changed_selection_makes_the_copy_again(trig_exp):
    out, _, cfg = trig_exp
    n_log = len((out / "log.txt").read_text().splitlines())
    assert run_in_repo(cfg, out) == 0
    new = (out / "log.txt").read_text().splitlines()[n_log:]
    assert "skip triggered real set fake ycb_banana" in "\n".join(new)
    assert not [line for line in new if " done " in line]
    text = cfg.read_text()
    assert text.count("triggered = true") == 1
    cfg.write_text(text.replace("triggered = true", "triggered = true\nmax_frames = 2"))
    try:
        n_log = len((out / "log.txt").read_text().splitlines())
        assert run_in_repo(cfg, out) == 0
        done = [line.split(" done ", 1)[1].split(" (")[0]
                for line in (out / "log.txt").read_text().splitlines()[n_log:] if " done " in line]
        assert [d for d in done if not d.startswith("report")] == ["real subset fake", "triggered real set fake ycb_banana"] + [
            f"{kind} ycb_banana seed0 densefusion {rate} {tag}" for rate in ("rate0", "rate0.5")
            for tag in ("real_fake", "real_fake_icpr1", "real_fake_trig", "real_fake_icpr1_trig")
            for kind in ("predict", "eval")]
        man = json.loads((out / "real/fake_triggered/ycb_banana/manifest.json").read_text())
        assert man["frames_total"] == 2
        ev = json.loads((out / "runs/ycb_banana/seed0/densefusion/rate0.5/eval_real_fake_trig.json").read_text())
        assert ev["n_frames"] == 2 and ev["real_set"]["max_frames"] == 2
    finally:
        cfg.write_text(text)


def test_triggered_needs_a_trigger_in_every_scene(tmp_path, capsys, monkeypatch):
    """A scene without a trigger cannot be scored on a triggered real set: exit 2 naming the key, nothing written."""
    xml = re.sub(r'\s*<shape type="obj" id="trigger">.*?</shape>', "", SCENE.read_text(), flags=re.S)
    xml = xml.replace('value="standins/pitcher.obj"', f'value="{REPO / "scenes/standins/pitcher.obj"}"')
    (tmp_path / "notrig.xml").write_text(xml)
    fake = tmp_path / "fake"
    render(fake, frames=0, test_frames=1, spp=1, size=(160, 120), splits=("test_clean",), seed=7, threads=1)
    text = _with_real(TINY.read_text(), _real_entry("fake", fake, "test_clean", 1, triggered=True))
    text = text.replace('xml = "scenes/ycb_banana.xml"', f'xml = "{tmp_path / "notrig.xml"}"')
    text = text.replace("rates = [0.0, 0.5]", "rates = [0.0]")
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    monkeypatch.chdir(REPO)
    assert run_main(cfg, "--out", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "real[0].triggered inserts each scene's trigger" in err and "has no shape with id=\"trigger\"" in err, err
    assert not (tmp_path / "out").exists()


BACKDOOR_CFG = REPO / "eval" / "configs" / "real_cat_backdoor.toml"
LINEMOD_CAT = REPO.parent / "shared" / "datasets" / "linemod_cat"


@pytest.mark.skipif(not LINEMOD_CAT.is_dir(), reason=f"{LINEMOD_CAT} absent")
def test_real_cat_backdoor_config_reads_and_plans(capsys, monkeypatch):
    """make real-backdoor's config: three rates of DenseFusion-style on the room renders with the real mouse
    inserted by poison-bop, scored on every 4th real frame as they are and triggered; the scene's trigger is the mouse at 1 m per unit."""
    from posepoison.eval.experiment_config import load_config
    from posepoison.render.scene_spec import load_scene_spec
    monkeypatch.chdir(REPO)
    assert run_main(BACKDOOR_CFG, "--dry-run") == 0
    out = capsys.readouterr().out
    assert ("models densefusion, rates [0.0, 0.1, 0.2], 500+40+40 frames at 8 spp, the poisoned training frames' "
            "trigger inserted into the rate-0 renders by poison-bop, 3 training runs (defence "
            "included), scored on real set linemod_cat (../shared/datasets/linemod_cat/test, obj_id 6; and with "
            "the trigger of each scene inserted by poison-bop (ADD-P, ASR))") in out, out
    cfg = load_config(BACKDOOR_CFG)
    (r,), (sc,) = cfg.real, cfg.scenes
    assert r.triggered and r.stride == 4 and not r.icp and cfg.attack.train_insertion == "poison-bop"
    assert cfg.attack.offset_frame == "camera_axes"
    trig = load_scene_spec(sc.xml, sc.defines).trigger
    assert trig.mesh_path.resolve() == (REPO.parent / "shared/assets/6dattack_mouse/mouse.gltf").resolve()
    assert trig.unit_scale == 1.0
