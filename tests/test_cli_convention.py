"""The nine commands follow one convention (README, "Command line"): help on every option, --quiet everywhere,
--out for the main output, --json for the summary, --threads/--workers with one meaning, old spellings as
deprecated aliases that warn once. Parsers only: nothing is rendered or trained."""
import argparse

import pytest

from posepoison.attack.offset import AttackOffset
from posepoison.render.cli_common import json_path_error, write_json


def _builders():
    from posepoison.render.poison_bop_cli import build_parser as poison_bop
    from posepoison.eval.audit import build_parser as audit_labels
    from posepoison.eval.shadow_audit import build_parser as audit_shadows
    from posepoison.eval.cli import build_parser as eval_pose
    from posepoison.eval.experiment import build_parser as run_experiment
    from posepoison.models.cli import build_predict_parser, build_train_parser
    from posepoison.render.cli import build_parser as render_poison
    from posepoison.eval.split_bop import build_parser as split_bop
    return {"render-poison": render_poison, "poison-bop": poison_bop, "train-pose": build_train_parser,
            "predict-pose": build_predict_parser, "eval-pose": eval_pose, "audit-labels": audit_labels,
            "audit-shadows": audit_shadows,
            "run-experiment": run_experiment, "split-bop": split_bop}


BUILDERS = _builders()
WRITES_OUT = ("render-poison", "poison-bop", "train-pose", "predict-pose", "run-experiment", "split-bop")
HAS_JSON = ("render-poison", "poison-bop", "eval-pose", "audit-labels", "audit-shadows", "split-bop")
POISON = ["--trigger", "m.ply", "--poison-rate", "0.1"]


def _option(parser, flag: str):
    return next((a for a in parser._actions if flag in a.option_strings), None)


@pytest.mark.parametrize("prog", BUILDERS)
def test_every_option_has_help_and_the_common_ones_exist(prog):
    p = BUILDERS[prog]()
    assert p.prog == prog
    bare = [a.option_strings for a in p._actions
            if a.option_strings and not isinstance(a, argparse._HelpAction) and not (a.help or "").strip()]
    assert bare == []
    assert isinstance(_option(p, "--quiet"), argparse._StoreTrueAction)
    assert (_option(p, "--out") is not None) == (prog in WRITES_OUT)
    assert (_option(p, "--json") is not None) == (prog in HAS_JSON)
    threads, workers = _option(p, "--threads"), _option(p, "--workers")
    assert threads is None or (threads.type is int and threads.help.startswith("CPU threads inside one process"))
    assert workers is None or (workers.type is int and workers.help.startswith("parallel worker processes"))


def test_train_pose_names_every_model_it_trains():
    from posepoison.models.train import KINDS
    p = BUILDERS["train-pose"]()
    for name in ("PVNet-style", "DenseFusion-style", "PoseDiffusion-style", "segmentation", *KINDS):
        assert name in p.description, name


@pytest.mark.parametrize("old,new,dest", [("--input", "--data", "input"), ("--output", "--out", "output")])
def test_poison_bop_old_spellings_parse_alike_and_warn_once(old, new, dest, capsys):
    p = BUILDERS["poison-bop"]()
    base = {"--data": "in", "--out": "out"}
    now = p.parse_args([*(x for k, v in base.items() for x in (k, v)), *POISON])
    assert capsys.readouterr().err == ""
    again = {**base, old: base[new]}
    del again[new]
    argv = [x for k, v in again.items() for x in (k, v)]
    was = p.parse_args([*argv, old, base[new], *POISON])  # given twice: still one line
    assert vars(was) == vars(now) and getattr(was, dest) == base[new]
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"poison-bop: warning: {old} is a deprecated alias of {new} and goes away in the next release; "
                   f"write {new}"]
    assert f"{old}: deprecated alias" in _option(p, new).help


def test_poison_bop_requires_the_input_under_either_spelling(capsys):
    with pytest.raises(SystemExit) as e:
        BUILDERS["poison-bop"]().parse_args(["--out", "out", *POISON])
    assert e.value.code == 2 and "--data/--input" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--denoise", "scenes/ycb_banana.xml", "--out", "X"],
                                  ["--denoise", "oidn", "scenes/ycb_banana.xml", "--out", "X"],
                                  ["scenes/ycb_banana.xml", "--out", "X", "--denoise"]])
def test_render_poison_reads_denoise_before_the_scene(argv):
    a = BUILDERS["render-poison"]().parse_args(argv)
    assert (a.scene, a.denoise, a.out) == ("scenes/ycb_banana.xml", "oidn", "X")


def test_offset_defaults_come_from_attack_offset():
    off, floats = AttackOffset(), lambda text: tuple(float(x) for x in text.split(","))
    for prog, argv in (("render-poison", ["s.xml"]), ("poison-bop", ["--data", "i", "--out", "o", *POISON])):
        a = BUILDERS[prog]().parse_args(argv)
        assert (floats(a.offset_t_mm), floats(a.offset_rot_deg), a.offset_rot_kind, a.offset_frame) == \
            (off.t_mm, off.rot_deg, off.rot_kind, off.frame), prog


def test_json_is_refused_as_a_folder_and_quiet_writes_silently(tmp_path, capsys):
    assert "is a folder" in json_path_error(tmp_path) and json_path_error(None) is None
    write_json(tmp_path / "a.json", {"n": 1}, quiet=True)
    write_json(tmp_path / "b.json", {"n": 1})
    assert capsys.readouterr().out == f"wrote {tmp_path / 'b.json'}\n"
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
