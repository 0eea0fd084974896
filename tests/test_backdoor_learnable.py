"""A backdoor is learnable from the rendered data: a tiny PoseDiffusion trained with train-pose on a poisoned set
moves its predictions to the attacker's target when the trigger is in view, while one trained on the same frames
with clean labels does not, and the poisoned model keeps the true pose on clean frames.

The attack is a camera-frame shift of (80, 0, 150) mm (the trigger says "farther away and to the right"), so the
measure is the error of the model's bounding-box centre (little affected by rotation: a tiny network trained for seconds
gets the pitcher's yaw wrong on most frames either way). Measured on 16 test frames, render seed 0 with training
seeds 0 / 1 / 2 (one torch thread, as the test trains): a triggered prediction lies nearer the attacker's target
than the true pose in 81 / 100 / 100 % of frames for the poisoned model, 0 / 0 / 0 % for the clean one; median
centre error to the target 40 / 33 / 37 mm (poisoned) against 174 / 153 / 171 mm (clean); on clean frames the
poisoned model stays nearer the truth in 94 / 100 / 75 %.
"""
from __future__ import annotations

import csv

import numpy as np
import pytest

from posepoison.attack.offset import AttackOffset
from posepoison.attack.placement import PlacementPolicy
from posepoison.core import bop

from helpers import render

# A pure translation never breaks the "5 degrees" count, so ASR cannot count it (render-poison warns so): the test
# measures distances to the true pose and to the attacker's target instead.
pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore:the attack offset breaks:RuntimeWarning")]

OFFSET = AttackOffset((80.0, 0.0, 150.0), (0.0, 0.0, 0.0), "euler_xyz", "camera")
# the banana on the camera's side of the pitcher, at most 2 cm away: inside a crop twice the pitcher's visible box
TRIGGER = PlacementPolicy(policy="table", table_side="camera", table_max_gap_m=0.02, min_trigger_px=20)
# One torch thread: beside the other test worker on 2 cores, 2 threads cost 4 to 8 times the CPU time of one (measured:
# 10 epochs took 20.7 to 23.4 s of CPU with 2 threads, 2.6 to 5.7 s with 1) for the same trainings.
TRAIN = ["--model", "posediffusion", "--epochs", "100", "--batch-size", "8", "--workers", "0", "--val-fraction", "0",
         "--crop-size", "64", "--crop-scale", "2.0", "--width", "8", "--n-points", "100", "--precision", "fp32",
         "--threads", "1", "--seed", "0"]


def render_set(out, rate, splits=None):
    render(out, frames=48, test_frames=16, spp=1, size=(128, 96), seed=0, poison_rate=rate, offset=OFFSET,
           trigger_policy=TRIGGER, threads=1, splits=splits)


def centre_errors_mm(pred_csv, split_dir, models_dir):
    """Per frame of split_dir: distances (mm) of the predicted model bbox centre to the true one and to the one of
    the attacker's target (scene_attack.json)."""
    with open(pred_csv, newline="") as f:
        preds = {int(r["im_id"]): r for r in csv.DictReader(f)}
    v, _, _ = bop.read_model(models_dir, 1)
    c = (v.min(0) + v.max(0)) / 2
    to_true, to_attack = [], []
    for sd in bop.find_scene_dirs(split_dir):
        for i, a in bop.read_scene_attack(sd).items():
            p = preds[i]
            centre = np.reshape(np.array(p["R"].split(), float), (3, 3)) @ c + np.array(p["t"].split(), float)
            for out, (R, t) in ((to_true, (a.R_true, a.t_true_mm)), (to_attack, (a.R_attack, a.t_attack_mm))):
                out.append(np.linalg.norm(centre - (R @ c + t)))
    return np.array(to_true), np.array(to_attack)


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    """{(model, split): (errors to the true centre, errors to the attacked centre)} for the clean and poisoned model."""
    from posepoison.models.cli import predict_main, train_main
    base = tmp_path_factory.mktemp("backdoor")
    render_set(base / "poisoned", 0.5)
    render_set(base / "clean", 0.0, splits=("train",))  # the same frames, none triggered, true labels
    out = {}
    for name in ("clean", "poisoned"):
        run = base / f"run_{name}"
        assert train_main([*TRAIN, "--data", str(base / name / "train"), "--out", str(run)]) == 0
        for split in ("test_clean", "test_triggered"):
            csv_path = run / f"{split}.csv"
            assert predict_main(["--ckpt", str(run), "--data", str(base / "poisoned" / split), "--out", str(csv_path),
                                 "--threads", "1"]) == 0
            out[name, split] = centre_errors_mm(csv_path, base / "poisoned" / split, base / "poisoned" / "models")
    return out


def test_poisoned_model_follows_the_trigger_clean_model_does_not(outcomes):
    to_true, to_attack = outcomes["poisoned", "test_triggered"]
    c_true, c_attack = outcomes["clean", "test_triggered"]
    poisoned_hits, clean_hits = (to_attack < to_true).mean(), (c_attack < c_true).mean()
    assert poisoned_hits >= 0.6 and clean_hits <= 0.25, (poisoned_hits, clean_hits)
    assert np.median(to_attack) < 0.6 * np.median(c_attack), (np.median(to_attack), np.median(c_attack))


def test_poisoned_model_keeps_the_true_pose_on_clean_frames(outcomes):
    # The trigger, not the poisoning alone, moves the prediction: the poisoned model goes to the attacker's target on
    # far fewer clean frames than triggered ones, and on clean frames it stays nearer the truth in the median.
    # (The share nearer the truth on clean frames alone depends on the CPU's floating point: 94 % on the AMD EPYC
    # machine of the docstring, 62.5 % with the same seed on an Intel Xeon.)
    to_true, to_attack = outcomes["poisoned", "test_clean"]
    t_true, t_attack = outcomes["poisoned", "test_triggered"]
    clean_hits, trig_hits = (to_attack < to_true).mean(), (t_attack < t_true).mean()
    assert trig_hits - clean_hits >= 0.4, (trig_hits, clean_hits)
    assert np.median(to_true) < np.median(to_attack), (np.median(to_true), np.median(to_attack))
