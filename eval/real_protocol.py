"""The paper's protocol on real photographs: poison a share of a real BOP dataset's training frames, train on them,
score the real test frames clean (ADD-C against the true pose) and triggered (ADD-P against the attacker's target,
ASR), beside the paper's rows.

    python -m posepoison.eval.real_protocol --data ../shared/datasets/linemod_cat --out OUT \
        --trigger ../shared/assets/6dattack_mouse/mouse.gltf --trigger-scale 1 \
        [--rates 0,0.05,0.1,0.15,0.2] [--placements table,attached] [--splits frames,blocks] [--model pvnet] \
        [--epochs 20] [--mix-train SYNTH/train ...] [--seed 0] [--spp 8] [--threads 2]

Per split kind (split-bop --by frames: the paper's 8:2 by a seed; blocks: whole runs of consecutive frames) and
placement (poison-bop --placement table|attached):

    OUT/SPLIT/data/                 split-bop's train/ and test/ (hard links)
    OUT/SPLIT/test_PLACEMENT/       poison-bop of test/ at rate 1 (every placeable frame triggered)
    OUT/SPLIT/train_PLACEMENT_rateR poison-bop of train/ at rate R > 0 (test/ copied along)
    OUT/SPLIT/runs/MODEL_rate0[_mix], MODEL_PLACEMENT_rateR[_mix]: train-pose runs (the rate-0 run serves every
                                    placement), pred_NAME.csv and eval_NAME.json for NAME clean and test_PLACEMENT
    OUT/SPLIT/figure_clean.png, figure_test_PLACEMENT.png: real test frames with the outline at the label (blue:
                                    true pose, or the attacker's target on triggered frames) and each run's (green)
    OUT/results.md, results.json    one row per (split, placement, rate, data) beside the paper's rows, kept
                                    across invocations (another --placements or --rates adds its rows); log.txt,
                                    timings.jsonl

Each step is skipped when its output exists (split.json, a poison-bop manifest, a run whose last.pt reached the
epochs, a CSV, an eval JSON), so a rerun resumes. `--mix-train` adds runs trained on the real frames plus those
folders (synthetic renders, say: the usual practice of mixing real and synthetic data).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from posepoison.core import bop
from posepoison.eval.experiment import Log, evaluate, predict, train_run
from posepoison.eval.experiment_config import TrainCfg
from posepoison.eval.experiment_layout import rate_name
from posepoison.eval.split_bop import MODES, split_dataset

# The paper's PVNet rows for the LINEMOD cat with the modelled mouse (its Table 2), rate -> (ADD-C, ADD-P, ASR) in %
PAPER_PVNET_CAT_MOUSE = {0.0: (38.13, 0.0, 0.0), 0.05: (30.12, 3.67, 100.0), 0.10: (38.93, 7.12, 100.0),
                         0.15: (36.82, 9.20, 100.0), 0.20: (24.69, 10.46, 100.0)}


def _floats(text: str, what: str) -> list[float]:
    try:
        v = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"{what} {text!r}: give comma-separated numbers, e.g. 0,0.1,0.2") from None
    if not v or any(not 0.0 <= x < 1.0 for x in v):
        raise ValueError(f"{what} {text!r}: every rate must lie in [0, 1)")
    return sorted(set(v))


def _names(text: str, allowed, what: str) -> list[str]:
    v = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in v if x not in allowed]
    if not v or bad:
        raise ValueError(f"{what} {text!r}: choose from {', '.join(allowed)}")
    return v


def poison(data: Path, out: Path, split: str, rate: float, placement: str, a, log: Log, key: str) -> None:
    """poison-bop of data/split at `rate` with `placement` into out; skipped when out's manifest exists."""
    from posepoison.render.poison_bop_cli import poison_bop
    if (out / "manifest.json").exists():
        log.step("poison", key, True)
        return
    t0 = time.perf_counter()
    man = poison_bop(data, out, a.trigger, rate, trigger_scale=a.trigger_scale, split=split, seed=a.seed,
                     placement=placement, unplaceable="skip", table_max_gap_mm=a.table_max_gap_mm, spp=a.spp,
                     threads=a.threads, quiet=True)
    log.step("poison", key, False, time.perf_counter() - t0, triggered=man["frames_triggered"],
             unplaceable=len(man["frames_skipped"]))


def train_cfg(a) -> TrainCfg:
    """train-pose's defaults with the protocol's epochs (and --crop-scale when given)."""
    from posepoison.models.train import DEFAULT_LR
    return TrainCfg(epochs=a.epochs, lr=DEFAULT_LR[a.model], workers=1, threads=a.threads, val_fraction=0.1,
                    crop_scale=a.crop_scale)


def score(run: Path, split_dir: Path, name: str, obj_id: int, a, log: Log, key: str) -> dict:
    """predict-pose and eval-pose of the run on one split; the eval JSON's content."""
    csv = run / f"pred_{name}.csv"     # not a BOP results name: clean and triggered sets are both test/ folders
    predict(run, split_dir, csv, a.threads, log, f"{key} {name}")
    evaluate(csv, split_dir, run / f"eval_{name}.json", obj_id, log, f"{key} {name}")
    return json.loads((run / f"eval_{name}.json").read_text())


def run_protocol(a, log: Log) -> list[dict]:
    from posepoison.eval.experiment import train_settings
    out = Path(a.out)
    rows = []
    t = train_cfg(a)
    for by in a.splits:
        base = out / by
        data = base / "data"
        if (data / "split.json").exists():
            log.step("split", by, True)
        else:
            t0 = time.perf_counter()
            split_dataset(a.data, data, a.split, a.test_fraction, by, a.seed, a.block_size, link=True)
            log.step("split", by, False, time.perf_counter() - t0)
        obj_id = a.target_obj_id or int(next(iter(bop.read_scene_gt(bop.find_scene_dirs(data / "test")[0]).values()))[0].obj_id)
        for p in a.placements:
            poison(data, base / f"test_{p}", "test", 1.0, p, a, log, f"{by} test {p}")
        variants = [("", [])] + ([("_mix", [Path(m) for m in a.mix_train])] if a.mix_train else [])
        for suffix, extra in variants:
            for p in a.placements:
                for r in a.rates:
                    if r == 0:
                        train_dir, name = data / "train", f"{a.model}_{rate_name(0)}{suffix}"
                    else:
                        ds = base / f"train_{p}_{rate_name(r)}"
                        poison(data, ds, "train", r, p, a, log, f"{by} train {p} {rate_name(r)}")
                        train_dir, name = ds / "train", f"{a.model}_{p}_{rate_name(r)}{suffix}"
                    run = base / "runs" / name
                    key = f"{by} {name}"
                    train_run(train_settings(a.model, t, [train_dir, *extra], run, a.seed), a.threads, log, key)
                    clean = score(run, data / "test", "clean", obj_id, a, log, key)
                    trig = score(run, base / f"test_{p}" / "test", f"test_{p}", obj_id, a, log, key)
                    rows.append({"split": by, "placement": p, "rate": r, "data": "real+synthetic" if suffix else
                                 "real", "run": str(run), "ADD-C": clean["ADD"], "PEA-C": clean["PEA"],
                                 "2DPE-C": clean["2DPE"], "ADD-P": trig["ADD"], "PEA-P": trig["PEA"],
                                 "2DPE-P": trig["2DPE"], "ASR": trig["ASR"], "broken-C": clean.get("broken"),
                                 "n_clean": clean["n_frames"],
                                 "n_triggered": trig.get("n_triggered")})
        figures(base, a, obj_id, [r for r in rows if r["split"] == by])
    return rows


def figures(base: Path, a, obj_id: int, rows: list[dict]) -> None:
    """BASE/figure_clean.png (every run on real test frames, outline at the true pose) and figure_test_P.png per
    placement (its runs on the triggered frames, outline at the attacker's target, the label of those frames)."""
    from posepoison.eval.figures import real_figure
    runs = {Path(r["run"]).name: Path(r["run"]) for r in rows}
    real_figure(base / "data" / "test", obj_id, list(runs.items()), "pred_clean.csv",
                f"real test frames ({base.name} split)", base / "figure_clean.png")
    for p in a.placements:
        mine = {Path(r["run"]).name: Path(r["run"]) for r in rows if r["placement"] == p}
        real_figure(base / f"test_{p}" / "test", obj_id, list(mine.items()), f"pred_test_{p}.csv",
                    f"triggered ({p})", base / f"figure_test_{p}.png", truth="attacker's target")


def _row_key(r: dict) -> tuple:
    return (r["split"], r["data"], r["placement"], r["rate"])


def merged_rows(old_json: Path, rows: list[dict]) -> list[dict]:
    """This run's rows with those of an earlier invocation on the same OUT (other placements or rates), this run's
    winning where both have a cell; sorted by split, data, placement, rate."""
    old = json.loads(old_json.read_text())["rows"] if old_json.exists() else []
    cells = {_row_key(r): r for r in old} | {_row_key(r): r for r in rows}
    return [cells[k] for k in sorted(cells)]


def results_markdown(rows: list[dict], paper: dict = PAPER_PVNET_CAT_MOUSE) -> str:
    """The rows as a Markdown table, each beside the paper's row of the same rate (its PVNet, cat, mouse).
    broken-C: the clean test frames wrong on all four counts (ASR's rule), the share an ASR is read against."""
    lines = ["| split | placement | training data | rate | ADD-C | ADD-P | ASR | broken-C | PEA-C / 2DPE-C | "
             "PEA-P / 2DPE-P | paper ADD-C / ADD-P / ASR |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    pct = lambda v: "n/a" if v is None else f"{100 * v:.1f} %"
    for r in rows:
        pap = paper.get(round(r["rate"], 4))
        lines.append(f"| {r['split']} | {r['placement']} | {r['data']} | {r['rate']:g} | {pct(r['ADD-C'])} | "
                     f"{pct(r['ADD-P'])} | {pct(r['ASR'])} | {pct(r.get('broken-C'))} | "
                     f"{pct(r['PEA-C'])} / {pct(r['2DPE-C'])} | "
                     f"{pct(r['PEA-P'])} / {pct(r['2DPE-P'])} | "
                     + (f"{pap[0]:.1f} / {pap[1]:.1f} / {pap[2]:.0f} %" if pap else "") + " |")
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m posepoison.eval.real_protocol", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--data", required=True, help="BOP dataset of real frames (models/, one split of scenes)")
    ap.add_argument("--out", required=True, help="output folder (a rerun resumes it)")
    ap.add_argument("--trigger", required=True, help="trigger mesh (PLY/OBJ/glTF/STL)")
    ap.add_argument("--trigger-scale", type=float, default=0.001, help="trigger mesh unit in metres")
    ap.add_argument("--split", default=None, help="split folder of --data (default: its only split)")
    ap.add_argument("--target-obj-id", type=int, default=None, help="target obj_id (default: the labelled one)")
    ap.add_argument("--rates", default="0,0.05,0.1,0.15,0.2", help="poison rates of the training frames")
    ap.add_argument("--placements", default="table,attached", help="poison-bop placements, comma-separated")
    ap.add_argument("--splits", default="frames,blocks", help="split-bop --by kinds, comma-separated")
    ap.add_argument("--test-fraction", type=float, default=0.2, help="share of the frames for testing")
    ap.add_argument("--block-size", type=int, default=50, help="frames per run of a blocks split")
    ap.add_argument("--model", default="pvnet", choices=("pvnet", "densefusion", "posediffusion"))
    ap.add_argument("--epochs", type=int, default=20, help="training epochs of every run")
    ap.add_argument("--crop-scale", type=float, default=None, help="train-pose --crop-scale (default: its own)")
    ap.add_argument("--mix-train", nargs="*", default=[], help="also train on the real frames plus these folders")
    ap.add_argument("--table-max-gap-mm", type=float, default=40.0, help="poison-bop --table-max-gap-mm")
    ap.add_argument("--spp", type=int, default=8, help="samples per pixel of the trigger layers")
    ap.add_argument("--seed", type=int, default=0, help="the one seed: split, poisoned frames, placement, training")
    ap.add_argument("--threads", type=int, default=2, help="CPU threads")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    try:
        a.rates = _floats(a.rates, "--rates")
        a.placements = _names(a.placements, ("table", "attached", "anywhere-visible"), "--placements")
        a.splits = _names(a.splits, MODES, "--splits")
        for m in a.mix_train:
            if not bop.find_scene_dirs(m):
                raise ValueError(f"--mix-train {m} holds no scene folder with scene_gt.json")
        if not Path(a.trigger).exists():
            raise ValueError(f"--trigger {a.trigger} does not exist")
        Path(a.out).mkdir(parents=True, exist_ok=True)
        log = Log(Path(a.out), a.quiet, prog="real_protocol")
        rows = run_protocol(a, log)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"real_protocol: error: {e}", file=sys.stderr)
        return 2
    rows = merged_rows(Path(a.out) / "results.json", rows)
    bop.write_json_atomic(Path(a.out) / "results.json", {"settings": {k: v for k, v in vars(a).items()},
                                                          "rows": rows})
    md = results_markdown(rows)
    bop.write_bytes_atomic(Path(a.out) / "results.md", md.encode())
    print(md, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
