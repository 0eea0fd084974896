"""`import posepoison as pp`: light to import, documented, and each function gives what its command gives."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_bop  # noqa: E402
from helpers import DEFAULT_SCENE  # noqa: E402

import posepoison as pp  # noqa: E402

TINY_TRAIN = dict(workers=0, crop_size=64, width=8, n_points=100, val_fraction=0.25)


def test_import_loads_neither_torch_nor_mitsuba(tmp_path):
    code = ("import json, sys, posepoison as pp; print(json.dumps({'heavy': [m for m in ('torch', 'mitsuba', 'drjit') "
            "if m in sys.modules], 'names': pp.__all__}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True).stdout
    assert json.loads(out) == {"heavy": [], "names": pp.__all__}, out


def test_every_public_name_exists_and_is_documented():
    assert len(set(pp.__all__)) == len(pp.__all__) and set(pp.__all__) <= set(dir(pp))
    for name in pp.__all__:
        doc = (getattr(pp, name).__doc__ or "").strip()
        assert doc and not doc.startswith(name + "("), name  # a written docstring, not a dataclass's signature
    with pytest.raises(AttributeError, match="the API is"):
        pp.no_such_function


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(dataset, the run train-pose wrote, the run pp.train wrote): one epoch of DenseFusion on 4 frames, each way."""
    import torch
    from posepoison.models.cli import train_main
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("api")
    ds = synthetic_bop.build_dataset(root / "ds", n_frames=4, seed=0, attack_garbage=False)
    (ds / "train" / "000000" / "scene_attack.json").unlink(missing_ok=True)  # a clean split: no attack metadata
    argv = ["--model", "densefusion", "--data", str(ds / "train"), "--epochs", "1", "--out", str(root / "cli_run")]
    for k, v in TINY_TRAIN.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    assert train_main(argv) == 0
    pp.train("densefusion", ds / "train", root / "api_run", 1, progress=False, log=lambda *_: None, **TINY_TRAIN)
    return ds, root / "cli_run", root / "api_run"


def test_train_equals_train_pose(tiny):
    import torch
    from posepoison.models.train import load_checkpoint
    _, cli_run, api_run = tiny
    a, b = load_checkpoint(cli_run / "last.pt"), load_checkpoint(api_run / "last.pt")
    assert a["settings"] == {**b["settings"], "out": str(cli_run)}
    assert a["model"].keys() == b["model"].keys() and all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    with pytest.raises(TypeError, match="unknown setting.*crop_sise"):
        pp.train("densefusion", tiny[0] / "train", tiny[0].parent / "x", 1, crop_sise=64)


def test_predict_equals_predict_pose_and_evaluate_equals_eval_pose(tiny, tmp_path, capsys):
    from posepoison.eval.cli import main as eval_main
    from posepoison.eval.report import json_safe
    from posepoison.models.cli import predict_main
    ds, run, _ = tiny
    csv, js = tmp_path / "pred.csv", tmp_path / "scores.json"
    assert predict_main(["--ckpt", str(run), "--data", str(ds / "train"), "--out", str(csv)]) == 0
    written = pp.read_results_csv(csv)
    poses = pp.predict(run, ds / "train")
    assert len(poses) == len(written) == 4 and all(isinstance(p, pp.PoseEstimate) for p in poses)
    for p, w in zip(poses, written):
        assert (p.scene_id, p.im_id, p.obj_id) == (w.scene_id, w.im_id, w.obj_id)
        assert np.abs(p.R - w.R).max() < 1e-6 and np.abs(p.t_mm - w.t_mm).max() < 1e-6 and abs(p.score - w.score) < 1e-6
    assert eval_main(["--pred", str(csv), "--data", str(ds / "train"), "--json", str(js)]) == 0
    cli = json.loads(js.read_text())
    as_json = lambda r: json.loads(json.dumps(json_safe(r)))
    assert as_json(pp.evaluate(csv, ds / "train")) == cli
    from_list = as_json(pp.evaluate(poses, ds / "train"))
    assert from_list.pop("pred") == "4 predictions given in Python" and cli.pop("pred") == str(csv)
    assert from_list == cli and 0.0 <= cli["ADD"] <= 1.0 and cli["n_frames"] == 4
    with pytest.raises(pp.InputError, match="against must be one of"):
        pp.evaluate(poses, ds / "train", against="target")


def test_evaluate_a_list_against_the_attack_equals_eval_pose(tmp_path):
    from test_eval_cli import N_FRAMES, OBJ, make_dataset, run, target_pose
    ds = make_dataset(tmp_path / "ds")
    est = [pp.PoseEstimate(0, i, OBJ, 1.0, *target_pose(i)) for i in range(N_FRAMES)]
    pp.write_results_csv(tmp_path / "p.csv", est)
    cli = run(tmp_path, tmp_path / "p.csv", ds / "test_triggered", "--metrics", "ADD,ASR")
    got = pp.evaluate(est, ds / "test_triggered", metrics=["ADD", "ASR"])
    assert got["reference"] == cli["reference"] == "attack" and got["ADD"] == cli["ADD"] == 1.0
    assert got["ASR"] == cli["ASR"] == 1.0 and got["metrics"] == cli["metrics"] == ["ADD", "ASR"]


def test_render_options_mean_what_the_command_line_says():
    """Python values for render-poison's options give the RenderSettings of the same command line, without rendering."""
    from posepoison.render.cli import build_parser, settings_from_args, settings_from_options
    argv = [str(DEFAULT_SCENE), "--out", "x", "--frames", "5", "--size", "64x48", "--offset-t-mm", "-40,10,0",
            "--view-distance-m", "0.5:0.9", "--distractors", "1:3", "--splits", "train,test_clean", "-D",
            "target_obj_id=6", "--poison-rate", "0.2", "--trigger-policy", "attached"]
    want = settings_from_args(build_parser().parse_args(argv))
    kw = dict(out="x", frames=5, size=(64, 48), offset_t_mm=(-40, 10, 0), view_distance_m=(0.5, 0.9),
              distractors=(1, 3), splits=("train", "test_clean"), defines={"target_obj_id": 6}, poison_rate=0.2,
              trigger_policy="attached")
    got = settings_from_options(DEFAULT_SCENE, **kw)
    assert got == want and got.size == (64, 48) and got.offset.t_mm == (-40.0, 10.0, 0.0)
    assert settings_from_options(DEFAULT_SCENE, **{**kw, "defines": ["target_obj_id=6"]}) == want  # -D as a list
    with pytest.raises(TypeError, match="'frame' \\(did you mean 'frames'\\?\\)"):
        pp.render_dataset(DEFAULT_SCENE, "x", frame=5)
    with pytest.raises(ValueError, match="trigger_policy='shelf' is not one of"):
        pp.render_dataset(DEFAULT_SCENE, "x", trigger_policy="shelf")
    with pytest.raises(TypeError, match="json is an option of the command only"):
        pp.render_dataset(DEFAULT_SCENE, "x", json="summary.json")


def test_poison_bop_options_mean_what_the_command_line_says():
    from posepoison.render.poison_bop_cli import build_parser, settings_from_args
    from posepoison.render.cli import options_namespace
    argv = ["--input", "in", "--output", "out", "--trigger", "t.ply", "--poison-rate", "0.3", "--placement", "table",
            "--attach-t-mm", "0,-60,0", "--seed", "4"]
    want = settings_from_args(build_parser().parse_args(argv))
    got = settings_from_args(options_namespace(build_parser(), input="in", output="out", trigger="t.ply",
                                               poison_rate=0.3, placement="table", attach_t_mm=(0, -60, 0), seed=4))
    assert got == want and got.placement.attach_t_mm == (0.0, -60.0, 0.0)
    with pytest.raises(ValueError, match="poison_rate must be given"):
        options_namespace(build_parser(), input="in", output="out", trigger="t.ply")
