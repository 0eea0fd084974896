"""Where an experiment's files live: the folders and file names under run-experiment's output folder.

    datasets/SCENE/seedS/test/                test_clean, test_triggered
    datasets/SCENE/seedS/rateR/               train (rate R)
    datasets/SCENE/seedS/rateR_inserted/      [attack] train_insertion = "poison-bop" (R > 0): poison-bop's copy of
                                              rate0/ with the trigger in a fraction R; rateR_inserted.json beside it
                                              records what it was made from
    datasets/SCENE/seedS/defence_clean/nN/    train, N clean frames from seed S + defence.seed_offset
    real/NAME/                                a real set's selected frames (max_frames, stride), linked; only when
                                              they are not its whole split
    real/NAME_triggered/SCENE/                triggered = true: poison-bop's copy of the real set with SCENE's
                                              trigger in every frame it fits; SCENE.json beside it records the
                                              frames and settings it was made from
    runs/SCENE/seedS/MODEL/rateR[_inserted]/  run folder, MODEL_posepoison-test-{clean,triggered}.csv, eval_*.json,
                                              pred_real_NAME[_icp[N]].csv, eval_real_NAME[_icp[N]].json; with
                                              [train.segmentation] also *_seg.{csv,json} (its masks); with
                                              triggered, pred_/eval_real_NAME[_icp...]_trig (on its triggered copy)
    runs/SCENE/seedS/segmentation/            [train.segmentation]: the learnt mask, trained on rate 0's train
    runs/SCENE/seedS/MODEL/rateR/defence/nN/  the same after fine-tuning on N clean frames
    report/                                   results.{md,csv,tex}, add_c.png, add_p.png, asr.png,
                                              figure4_SCENE_MODEL.png, defence.{md,csv,tex}, defence.png, timings.csv,
                                              with [real]: real.{csv,json}, real_NAME_SCENE.png; with a
                                              triggered one real_backdoor.{csv,json}, real_NAME_triggered_SCENE.png
    log.txt, timings.jsonl
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .experiment_config import Config, RealCfg

SPLITS_TEST = ("test_clean", "test_triggered")  # the synthetic test splits every run is scored on
SEG_SUFFIX = "_seg"                              # file tags of predictions with the learnt segmentation's masks
SEG_LABEL = ", own segmentation"                 # ... and the report's row names
SEG_TEST_TAG = "test_clean" + SEG_SUFFIX          # test_clean predicted with the learnt masks: pred_/eval_TAG
TRIGGERED_SUFFIX = "_triggered"                  # real/NAME_triggered/: a real set with the trigger inserted
TRIG_SUFFIX = "_trig"                             # ... and the file tags of predictions on it
INSERTED_SUFFIX = "_inserted"                    # rateR_inserted/: a training set poison-bop made from rate0/


def rate_name(r: float) -> str:
    """The folder name of poison rate r: rate0, rate0.05, ..."""
    return f"rate{r:g}"


def rate_folder(cfg: Config, r: float) -> str:
    """The dataset and run folder name of rate r: rate_name, + INSERTED_SUFFIX for a poisoned rate whose training
    set poison-bop makes ([attack] train_insertion), so that the two kinds never share a folder."""
    inserted = r > 0 and cfg.attack.train_insertion == "poison-bop"
    return rate_name(r) + (INSERTED_SUFFIX if inserted else "")


def ratio_frames(cfg: Config, ratio: float) -> int:
    """Clean frames of the defence at `ratio` of the training set size (at least one)."""
    return max(1, int(round(ratio * cfg.render.train_frames)))


def paths(cfg: Config, scene: str, seed: int) -> dict:
    """The folders of one (scene, seed): 'test' (a path), 'rate'(r), 'clean'(n), 'run'(model, r) (functions)."""
    ds = cfg.output / "datasets" / scene / f"seed{seed}"
    return {"test": ds / "test", "rate": lambda r: ds / rate_folder(cfg, r),
            "clean": lambda n: ds / "defence_clean" / f"n{n}",
            "run": lambda m, r: cfg.output / "runs" / scene / f"seed{seed}" / m / rate_folder(cfg, r),
            "seg": cfg.output / "runs" / scene / f"seed{seed}" / "segmentation"}


def prediction_csv(run: Path, split: str) -> Path:
    """The run's BOP results CSV for a test split, named as bop_toolkit parses it (bop.results_csv_name)."""
    from posepoison.core import bop
    return run / bop.results_csv_name(json.loads((run / "settings.json").read_text())["model"], split)


def triggered_dir(cfg: Config, real_name: str, scene: str) -> Path:
    """poison-bop's output for a triggered real set and a scene (its trigger, the experiment's attack)."""
    return cfg.output / "real" / f"{real_name}{TRIGGERED_SUFFIX}" / scene


def triggered_tags(r: RealCfg) -> list:
    """[(file tag, predict-pose --refine, the clean row's tag)] of a run on the triggered copy of real set r: each of
    real_tags(r) + TRIG_SUFFIX (pred_/eval_TAG), predicted with the same options on the frames with the trigger."""
    return [(t + TRIG_SUFFIX, refine, t) for t, refine in real_tags(r)]


def triggered_label(r: RealCfg, refine: str) -> str:
    """The report's name of a triggered row: refine_label's + ", triggered"."""
    return refine_label(r, refine) + ", triggered"


def real_tags(r: RealCfg, segmentation: bool = False) -> list:
    """[(file tag, predict-pose --refine)] of a real set: real_NAME, and with r.icp real_NAME_icp (real_NAME_icpN
    with r.icp_turns N > 1, real_NAME_icpcube with r.icp_cube, + rM with r.icp_reselect M, so that a changed
    setting predicts anew); with segmentation the same tags + SEG_SUFFIX (predicted with the learnt segmentation's
    masks instead of the oracle's), the ICP one with _cK before it for r.seg_candidates K > 1 (_cKtT with
    r.seg_tiles T)."""
    icp = f"real_{r.name}_icp" + ("cube" if r.icp_cube else str(r.icp_turns) if r.icp_turns > 1 else "") \
        + (f"r{r.icp_reselect}" if r.icp_reselect else "")
    tags = [(f"real_{r.name}", "none")] + ([(icp, "icp")] if r.icp else [])
    if not segmentation:
        return tags
    cand = lambda refine: (f"_c{r.seg_candidates}" + (f"t{r.seg_tiles}" if r.seg_tiles else "")
                           if refine == "icp" and r.seg_candidates > 1 else "")
    return [(t + cand(refine) + SEG_SUFFIX, refine) for t, refine in tags]


def refine_label(r: RealCfg, refine: str, segmentation: bool = False) -> str:
    """The report's name of a real set's row: NAME, NAME + ICP, NAME + ICP (N turns | cube starts[, M
    reselections]), each + SEG_LABEL with the learnt segmentation's masks (+ " (K candidates)" on its ICP row
    with r.seg_candidates K > 1, " (K candidates, T-px tiles)" with r.seg_tiles T)."""
    how = (["cube starts"] if r.icp_cube else [f"{r.icp_turns} turns"] if r.icp_turns > 1 else []) \
        + ([f"{r.icp_reselect} reselection" + ("s" if r.icp_reselect > 1 else "")] if r.icp_reselect else [])
    label = r.name if refine != "icp" else r.name + " + ICP" + (f" ({', '.join(how)})" if how else "")
    tiles = f", {r.seg_tiles}-px tiles" if r.seg_tiles else ""
    cand = f" ({r.seg_candidates} candidates{tiles})" if segmentation and refine == "icp" and r.seg_candidates > 1 else ""
    return label + (SEG_LABEL + cand if segmentation else "")
