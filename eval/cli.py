"""eval-pose: score a BOP results CSV against one split of a posepoison dataset (ADD, PEA, 2DPE, ASR, targeted).

On a triggered split (scene_attack.json marks frames as triggered) ADD / PEA / 2DPE are taken against the attacker's
target pose (the paper's -P metrics) and ASR against the true pose; on a clean split everything is against the true pose
(-C metrics). Frames without a prediction count as failures. Bad input exits with code 2 and writes no JSON.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posepoison.eval import metrics as M
from posepoison.core.bop import read_dataset_camera
from posepoison.eval.report import InputError, format_report, locate_split, run_and_report
from posepoison.core import bop
from posepoison.render.cli_common import add_json, add_quiet
from posepoison.core.pose import is_rotation

_ROTATION_TOL = 1e-3  # CSVs written with 6 significant digits are still rotations to this tolerance
_SHOW = 5             # offending entries named in an error message




@dataclass
class Instance:
    """One annotated object in one frame: the poses it is scored against."""
    scene_id: int
    im_id: int
    obj_id: int
    R_true: np.ndarray
    t_true: np.ndarray
    K: np.ndarray
    width_px: int
    attack: dict | None = None   # {"triggered", "R", "t"} from scene_attack.json, None without metadata


@dataclass
class Split:
    path: Path
    instances: list
    scenes_with_attack: int
    scene_count: int
    models_dir: Path

    @property
    def has_attack(self) -> bool:
        return self.scenes_with_attack == self.scene_count

    @property
    def n_triggered(self) -> int:
        return sum(1 for i in self.instances if i.attack is not None and i.attack["triggered"])


# ----------------------------------------------------------------------------------------- arguments
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="eval-pose",
        description="Score 6DoF pose predictions (BOP results CSV) on one split of a posepoison dataset. "
                    "Thresholds follow the paper: ADD (ADD-S for symmetric objects) < 0.1 x diameter; PEA: "
                    "translation < 50 mm and rotation < 5 deg; 2DPE < 5 px, as published; ASR: a triggered "
                    "prediction wrong against the TRUE pose on all four counts; targeted_success: ADD against the "
                    "attacker's target < 0.1 x diameter; broken: ASR's rule on every frame of any split, clean ones "
                    "included (the share an ASR is read against). The objects named in the CSV are scored on every "
                    "frame of the split that shows them; frames without a prediction count as failures (n_missing).",
        epilog="Example: eval-pose --pred preds.csv --data DATASET/test_triggered --json scores.json")
    p.add_argument("--pred", required=True, metavar="CSV",
                   help="BOP results CSV (scene_id,im_id,obj_id,score,R,t,time; t in mm). Several rows for one "
                        "(scene, image, object): the highest score is used. A name in bop_toolkit's form "
                        "METHOD_DATASET-SPLIT[-TYPE].csv (as predict-pose writes by default) must name the --data "
                        "split (test-clean for test_clean); other names are taken as they are.")
    p.add_argument("--data", required=True, metavar="SPLIT_DIR",
                   help="split folder holding BOP scene folders (e.g. DATASET/test_clean or DATASET/test_triggered), "
                        "or one scene folder; the models are found in the nearest models/ above it")
    add_json(p, "the scores")
    p.add_argument("--metrics", metavar="LIST",
                   help=f"comma-separated subset of {','.join(M.METRIC_NAMES)} (default: ADD,PEA,2DPE,broken, plus ASR "
                        "and targeted_success on a triggered split)")
    p.add_argument("--against", choices=AGAINST, default="auto",
                   help="reference pose of ADD/PEA/2DPE: 'true', 'attack' (the attacker's target from "
                        "scene_attack.json) or 'auto' (attack on a triggered split, true otherwise; default)")
    p.add_argument("--proj-threshold", choices=M.PROJ_RULES, default="fixed",
                   help="2DPE threshold: 'fixed' 5 px at any image size, as the paper and bop_toolkit (default), or "
                        "'scaled' 5 px x width / 640 (the same fraction of the image width at any resolution)")
    p.add_argument("--width", type=int, metavar="PX",
                   help="image width in px for the 'scaled' 2DPE threshold (default: DATASET/camera.json, else the "
                        "first rgb image of each scene)")
    add_quiet(p)
    return p


def parse_metrics(text: str | None, triggered_split: bool) -> list[str]:
    if text is None:
        return ["ADD", "PEA", "2DPE", "broken"] + (["ASR", "targeted_success"] if triggered_split else [])
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in M.METRIC_NAMES]
    if unknown or not names:
        raise InputError(f"unknown metric name(s) {', '.join(map(repr, unknown)) or '(none given)'} in --metrics; "
                         f"choose from {','.join(M.METRIC_NAMES)} (names are case-sensitive)")
    return list(dict.fromkeys(names))


# ----------------------------------------------------------------------------------------- reading the split
def _scene_width(scene_dir: Path, frames, dataset_cam, width_arg) -> int:
    if width_arg is not None:
        return int(width_arg)
    if dataset_cam is not None:
        return dataset_cam["width"]
    for im_id in sorted(frames)[:1]:
        try:
            return int(bop.read_rgb(scene_dir, im_id).shape[1])
        except (FileNotFoundError, ValueError):
            pass
    raise InputError(f"{scene_dir}: cannot tell the image width for the 2DPE threshold (no camera.json above the "
                     "models and no readable rgb image); pass --width PX")


def load_split(split_dir, width_arg=None) -> Split:
    split_dir = Path(split_dir)
    scene_dirs, models_dir = locate_split(split_dir)
    try:
        dataset_cam = read_dataset_camera(models_dir.parent)
    except ValueError as e:
        raise InputError(str(e)) from None
    instances, with_attack = [], 0
    for sd in scene_dirs:
        try:
            scene_id = int(sd.name)
        except ValueError:
            raise InputError(f"scene folder {sd} is not named by an integer scene id (BOP: 000000, 000001, ...); "
                             "rename it or pass --data the split folder") from None
        try:
            gt = bop.read_scene_gt(sd)
            cams = bop.read_scene_camera(sd)
            attack = bop.read_scene_attack(sd, missing_ok=True)
        except (FileNotFoundError, ValueError, KeyError, TypeError) as e:
            raise InputError(f"{sd}: unreadable BOP scene ({type(e).__name__}: {e}); re-render or repair it") from None
        with_attack += attack is not None
        width = _scene_width(sd, gt, dataset_cam, width_arg)
        for im_id in sorted(gt):
            if im_id not in cams:
                raise InputError(f"{sd}/scene_camera.json has no entry for frame {im_id}; re-render the scene")
            K = cams[im_id]["K"]
            gts = gt[im_id]
            idx, a = -1, None
            if attack is not None:
                if im_id not in attack:
                    raise InputError(f"{sd}/scene_attack.json has no entry for frame {im_id}; it must be keyed "
                                     "like scene_gt.json: re-render the split")
                a = attack[im_id]
                idx = a.instance_index(gts)
            for k, g in enumerate(gts):
                if k == idx:
                    # scene_attack's true pose is authoritative: on a poisoned train split scene_gt holds the label
                    inst = Instance(scene_id, im_id, g.obj_id, a.R_true, a.t_true_mm, K, width,
                                    {"triggered": a.triggered, "R": a.R_attack, "t": a.t_attack_mm})
                else:
                    no_attack = None if attack is None else {"triggered": False, "R": g.R, "t": g.t_mm}
                    inst = Instance(scene_id, im_id, g.obj_id, g.R, g.t_mm, K, width, no_attack)
                instances.append(inst)
    return Split(split_dir, instances, with_attack, len(scene_dirs), models_dir)


# ----------------------------------------------------------------------------------------- reading predictions
def load_predictions(csv_path) -> list:
    """The checked predictions of a BOP results CSV (check_predictions); InputError naming the fix."""
    csv_path = Path(csv_path)
    try:
        est = bop.read_results_csv(csv_path)
    except FileNotFoundError:
        raise InputError(f"prediction CSV {csv_path} does not exist; pass --pred the BOP results CSV "
                         "(e.g. written by predict-pose)") from None
    except ValueError as e:
        raise InputError(f"{e}; each line must read scene_id,im_id,obj_id,score,R (9 space-separated values, "
                         "row-major),t (3 space-separated values, mm),time") from None
    if not est:
        raise InputError(f"{csv_path} holds no predictions; write at least one row after the header "
                         f"{bop.RESULTS_HEADER}")
    return check_predictions(est, str(csv_path))


def check_predictions(est: list, source: str) -> list:
    """`est` (bop.PoseEstimate) when every score, R and t is finite and every R a rotation; InputError naming the
    first offending prediction of `source` otherwise."""
    for n, e in enumerate(est, start=1):
        where = f"{source}: prediction {n} (scene {e.scene_id}, image {e.im_id}, object {e.obj_id})"
        if not (np.all(np.isfinite(e.R)) and np.all(np.isfinite(e.t_mm)) and np.isfinite(e.score)):
            raise InputError(f"{where} has non-finite values; write finite numbers for score, R and t")
        if not is_rotation(e.R, tol=_ROTATION_TOL):
            raise InputError(f"{where}: R is not a rotation matrix (orthonormal, det +1); write R row-major "
                             "as 9 values, orthonormalised")
    return est


def check_result_name(csv_path, split: Split) -> None:
    """A CSV named the BOP way (METHOD_DATASET-SPLIT[-TYPE].csv, bop.parse_results_csv_name) must name the split
    folder it is scored on; any other name (e.g. pred_test_clean.csv) is taken as it is."""
    named = bop.parse_results_csv_name(csv_path)
    if named is None:
        return
    folders = sorted({sd.parent.name for sd in bop.find_scene_dirs(split.path)})  # the split folders of --data
    if named["split_dir"] not in folders:
        raise InputError(f"{Path(csv_path).name} names the split {named['split_dir']} (bop_toolkit's "
                         f"METHOD_DATASET-SPLIT[-TYPE].csv), but --data {split.path} holds {', '.join(folders)}; "
                         f"pass --data DATASET/{named['split_dir']}, or rename the CSV")


def _best_per_key(est: list) -> dict:
    """(scene, im, obj) -> predictions sorted by descending score."""
    groups = defaultdict(list)
    for e in est:
        groups[(e.scene_id, e.im_id, e.obj_id)].append(e)
    return {k: sorted(v, key=lambda e: -e.score) for k, v in groups.items()}


def _check_coverage(split: Split, preds: dict) -> None:
    frames = {(i.scene_id, i.im_id) for i in split.instances}
    objects = {(i.scene_id, i.im_id, i.obj_id) for i in split.instances}
    no_frame = sorted(k for k in preds if k[:2] not in frames)
    no_obj = sorted(k for k in preds if k[:2] in frames and k not in objects)
    fmt = lambda ks: ", ".join(f"scene {s} image {i} object {o}" for s, i, o in ks[:_SHOW]) + \
        (f" and {len(ks) - _SHOW} more" if len(ks) > _SHOW else "")
    if no_frame:
        scenes = sorted({i.scene_id for i in split.instances})
        raise InputError(f"{len(no_frame)} prediction key(s) name frames missing from {split.path} ({fmt(no_frame)}); "
                         f"the split holds scenes {scenes}: pass --data the split the predictions were made on")
    if no_obj:
        raise InputError(f"{len(no_obj)} prediction key(s) name objects absent from those frames in {split.path} "
                         f"({fmt(no_obj)}); check the obj_id column against scene_gt.json")


# ----------------------------------------------------------------------------------------- evaluation
def _resolve(metrics_text, against: str, split: Split):
    triggered_split = split.has_attack and split.n_triggered > 0
    metrics = parse_metrics(metrics_text, triggered_split)
    wants_attack = against == "attack" or any(m in metrics for m in ("ASR", "targeted_success"))
    if wants_attack and not split.has_attack:
        asked = "--against attack" if against == "attack" else "ASR/targeted_success"
        raise InputError(f"{asked} needs the attack metadata, but {split.scene_count - split.scenes_with_attack} of "
                         f"{split.scene_count} scene folder(s) in {split.path} lack scene_attack.json; evaluate a "
                         "split rendered with the attack (test_triggered), or ask for ADD,PEA,2DPE --against true")
    if any(m in metrics for m in ("ASR", "targeted_success")) and split.n_triggered == 0:
        raise InputError(f"ASR/targeted_success are counted over triggered frames, and {split.path} has none; "
                         "evaluate DATASET/test_triggered, or leave ASR and targeted_success out of --metrics")
    reference = against if against != "auto" else ("attack" if triggered_split else "true")
    return metrics, reference, wants_attack


AGAINST = ("auto", "true", "attack")


def width_error(width) -> str | None:
    """Why `width` (px) cannot set the 'scaled' 2DPE threshold, or None when it can (None: found from the data)."""
    if width is not None and width <= 0:
        return f"--width must be a positive number of pixels, got {width}"
    return None


def evaluate(preds, data, *, against: str = "auto", metrics=None, proj_threshold: str = "fixed", width=None) -> dict:
    """eval-pose's scores of the predictions `preds` (a BOP results CSV path, or a list of bop.PoseEstimate: R (3,3)
    and t_mm (3,) model -> camera, mm) on the split or scene folder `data`, as a JSON-ready dict: ADD, PEA, 2DPE
    (shares in [0, 1]), ASR and targeted_success on a triggered split, n_frames, n_missing, per_object, thresholds.

    against: the reference pose of ADD/PEA/2DPE, "true", "attack" (the attacker's target) or "auto" (attack on a
    triggered split); metrics: a subset of metrics.METRIC_NAMES (list or comma-separated text; default ADD, PEA,
    2DPE, broken, plus ASR and targeted_success on a triggered split); proj_threshold: "fixed" (5 px) or "scaled"
    (5 px x width / 640); width: image width in px for "scaled" (default: the dataset's camera.json, else its images).
    InputError naming the fix."""
    if against not in AGAINST:
        raise InputError(f"against must be one of {', '.join(AGAINST)}, got {against!r}")
    if proj_threshold not in M.PROJ_RULES:
        raise InputError(f"proj_threshold must be one of {', '.join(M.PROJ_RULES)}, got {proj_threshold!r}")
    if width_error(width):
        raise InputError(width_error(width))
    from_csv = isinstance(preds, (str, Path))
    split = load_split(data, width)
    metrics, reference, use_attack = _resolve(metrics if metrics is None or isinstance(metrics, str)
                                              else ",".join(metrics), against, split)
    if from_csv:
        check_result_name(preds, split)
        est = load_predictions(preds)
    else:
        est = check_predictions(list(preds), "the predictions given")
        if not est:
            raise InputError("no predictions given; pass at least one PoseEstimate or a results CSV")
    pred_name = str(preds) if from_csv else f"{len(est)} predictions given in Python"
    preds = _best_per_key(est)
    _check_coverage(split, preds)
    try:
        info = bop.read_models_info(split.models_dir)
    except (FileNotFoundError, ValueError) as e:
        raise InputError(f"{e}; repair the dataset's models/models_info.json") from None

    by_key = defaultdict(list)
    for inst in split.instances:
        by_key[(inst.scene_id, inst.im_id, inst.obj_id)].append(inst)
    obj_ids = sorted({k[2] for k in preds})
    parts, per_object, models = [], {}, {}
    for obj_id in obj_ids:
        if obj_id not in info:
            raise InputError(f"object {obj_id} has no entry in {split.models_dir / 'models_info.json'}; "
                             "add it (diameter in mm) or remove its predictions")
        try:
            pts = bop.read_model(split.models_dir, obj_id)[0]
            diameter = float(info[obj_id]["diameter"])
        except (FileNotFoundError, ValueError, KeyError) as e:
            raise InputError(f"object {obj_id}: unusable model ({type(e).__name__}: {e}); the dataset needs "
                             f"models/{bop.model_name(obj_id)} and a diameter in models_info.json") from None
        symmetric = bool(info[obj_id].get("symmetries_continuous") or info[obj_id].get("symmetries_discrete"))
        rows = _match(by_key, preds, obj_id, reference)
        if not rows:
            continue
        insts, chosen = zip(*rows)
        has = np.array([c is not None for c in chosen])
        R_true = np.stack([i.R_true for i in insts])
        t_true = np.stack([i.t_true for i in insts])
        R_pred = np.stack([c.R if c is not None else np.eye(3) for c in chosen])
        t_pred = np.stack([c.t_mm if c is not None else np.zeros(3) for c in chosen])
        kw = {}
        if use_attack:
            kw = dict(R_target=np.stack([i.attack["R"] for i in insts]), t_target=np.stack([i.attack["t"] for i in insts]),
                      triggered=np.array([i.attack["triggered"] for i in insts]))
        o = M.frame_outcomes(R_pred, t_pred, R_true, t_true, np.stack([i.K for i in insts]),
                             np.array([i.width_px for i in insts]), pts, diameter, symmetric,
                             reference=reference, has_pred=has, proj_rule=proj_threshold, **kw)
        parts.append(o)
        per_object[str(obj_id)] = _select(M.summarize_outcomes(o), metrics)
        models[str(obj_id)] = {"diameter_mm": diameter, "symmetric": symmetric, "distance": "ADD-S" if symmetric else "ADD",
                               "n_points": int(len(pts)), "model": str(split.models_dir / bop.model_name(obj_id))}
    total = _select(M.summarize_outcomes(M.concat_outcomes(parts)), metrics)
    widths = sorted({i.width_px for i in split.instances})
    return {**total, "split": str(split.path), "pred": pred_name, "reference": reference, "metrics": metrics,
            "models_dir": str(split.models_dir), "models": models, "per_object": per_object,
            "thresholds": {"ADD_diameter_fraction": M.ADD_DIAMETER_FRACTION, "PEA_t_mm": M.PEA_T_MM,
                           "PEA_rot_deg": M.PEA_R_DEG, "image_width_px": widths,
                           "2DPE_rule": proj_threshold,
                           "2DPE_px": [float(M.proj_threshold_px(w, proj_threshold)) for w in widths]}}


def _match(by_key: dict, preds: dict, obj_id: int, reference: str) -> list:
    """[(Instance, PoseEstimate or None)] for every gt instance of obj_id: the n best-scored predictions of a
    (scene, image, object) with n instances are matched greedily, in score order, to the nearest reference pose."""
    rows = []
    for key in sorted(k for k in by_key if k[2] == obj_id):
        insts = by_key[key]
        free = list(range(len(insts)))
        chosen = [None] * len(insts)
        for e in preds.get(key, [])[:len(insts)]:
            ref_t = [insts[k].attack["t"] if reference == "attack" else insts[k].t_true for k in free]
            k = free.pop(int(np.argmin([np.linalg.norm(e.t_mm - t) for t in ref_t])))
            chosen[k] = e
        rows += list(zip(insts, chosen))
    return rows


def _select(summary: dict, metrics: list) -> dict:
    drop = {m for m in M.METRIC_NAMES if m not in metrics}
    if "ASR" not in metrics:
        drop.update(f"ASR_{k}" for k in M.ASR_COUNTS)
    if "ASR" not in metrics and "targeted_success" not in metrics:
        drop.add("n_triggered")
    return {k: v for k, v in summary.items() if k not in drop}


# ----------------------------------------------------------------------------------------- entry point
def main(argv=None) -> int:
    """Console script eval-pose; returns 0, exits with code 2 on bad input (no JSON written then)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if width_error(args.width):
        parser.error(width_error(args.width))
    return run_and_report(parser, "eval-pose", lambda: evaluate(args.pred, args.data, against=args.against,
                                                                 metrics=args.metrics,
                                                                 proj_threshold=args.proj_threshold, width=args.width),
                          format_report, args.json, args.quiet)


if __name__ == "__main__":
    sys.exit(main())
