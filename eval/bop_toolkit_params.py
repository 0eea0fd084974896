"""The lines that register a posepoison dataset in bop_toolkit, so that its evaluation scripts
(scripts/eval_bop19_pose.py, eval_calc_errors.py, eval_calc_scores.py) run on the dataset unchanged otherwise.

    python -m posepoison.eval.bop_toolkit_params DATASET [--name posepoison]

prints the entries to add to bop_toolkit_lib/dataset_params.py: the dataset's object ids and symmetric object ids
(get_model_params) and a branch of get_split_params with its scene ids, image size and camera-object distance range.
bop_toolkit names the dataset after the folder under $BOP_PATH and after the results file
(METHOD_NAME-test-clean.csv), so NAME must be both. The test splits test_clean and test_triggered are bop_toolkit's
split "test" with split types "clean" and "triggered".
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from posepoison.eval.report import InputError, run_and_report
from posepoison.core import bop


def bop_split(split_dir_name: str) -> tuple[str, str | None]:
    """bop_toolkit's (split, split_type) of a split folder: test_clean -> ('test', 'clean'), train -> ('train', None)."""
    split, _, split_type = split_dir_name.partition("_")
    return split, split_type or None


def registration(dataset_dir, name: str = "posepoison") -> dict:
    """What bop_toolkit needs to know of a dataset: name, obj_ids, symmetric_obj_ids, im_size (w, h),
    scene_ids {split: [ids]} and depth_range (min, max) mm of the camera-object distances |t| in the test splits."""
    try:
        return _registration(Path(dataset_dir), name)
    except ValueError as e:  # a malformed BOP file, named by the reader
        raise InputError(str(e)) from None


def _registration(ds: Path, name: str) -> dict:
    cam = bop.read_dataset_camera(ds)
    if cam is None or not (ds / "models_eval" / "models_info.json").exists():
        raise InputError(f"{ds} lacks camera.json or models_eval/models_info.json; pass a dataset folder written by "
                         "render-poison (it holds both)")
    info = bop.read_models_info(ds / "models_eval")
    scene_ids: dict[str, set] = {}
    dists = []
    for split_dir in sorted(p for p in ds.iterdir() if p.is_dir() and bop.find_scene_dirs(p)):
        split, _ = bop_split(split_dir.name)
        for sd in bop.find_scene_dirs(split_dir):
            scene_ids.setdefault(split, set()).add(int(sd.name))
            if split == "test":
                dists += [float(np.linalg.norm(g.t_mm)) for gts in bop.read_scene_gt(sd).values() for g in gts]
    return {"name": name, "obj_ids": sorted(info),
            "symmetric_obj_ids": sorted(i for i, e in info.items()
                                        if "symmetries_continuous" in e or "symmetries_discrete" in e),
            "im_size": (cam["width"], cam["height"]),
            "scene_ids": {k: sorted(v) for k, v in sorted(scene_ids.items())},
            "depth_range": (round(min(dists), 2), round(max(dists), 2)) if dists else None}


def snippet(reg: dict) -> str:
    """The dataset_params.py lines of a registration, in bop_toolkit's own layout."""
    n = f'"{reg["name"]}"'
    depth = "None  # no test split" if reg["depth_range"] is None else \
        f"({reg['depth_range'][0]:.2f}, {reg['depth_range'][1]:.2f})  # Range of camera-object distances."
    return "\n".join([
        "# bop_toolkit_lib/dataset_params.py, get_model_params(): add to the dict `obj_ids = {`",
        f"        {n}: {reg['obj_ids']},",
        "# ... and to the dict `symmetric_obj_ids = {`",
        f"        {n}: {reg['symmetric_obj_ids']},",
        "# get_split_params(): add before the final `else: raise ValueError(\"Unknown BOP dataset ...\")`",
        f"    elif dataset_name == {n}:",
        f"        p[\"scene_ids\"] = {json.dumps(reg['scene_ids'])}[split]",
        f"        p[\"im_size\"] = {tuple(reg['im_size'])}",
        "",
        "        if split == \"test\":",
        f"            p[\"depth_range\"] = {depth}",
        "            p[\"azimuth_range\"] = None",
        "            p[\"elev_range\"] = None",
        "# scripts/eval_bop19_pose.py (VSD only): add to the dict `\"vsd_deltas\": {`",
        f"                {n}: 15,",
    ])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bop_toolkit_params", description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", help="dataset folder written by render-poison (camera.json, models_eval/, splits)")
    ap.add_argument("--name", default="posepoison",
                    help="bop_toolkit's dataset name: the folder name under $BOP_PATH and the DATASET of the results "
                         "file METHOD_DATASET-test-clean.csv (default posepoison, as predict-pose names it)")
    args = ap.parse_args(argv)
    if "_" in args.name or "-" in args.name:
        ap.exit(2, f"bop_toolkit_params: error: --name {args.name!r} holds '_' or '-', where bop_toolkit splits "
                   "results file names; pass a name without them\n")
    return run_and_report(ap, "bop_toolkit_params", lambda: registration(args.dataset, args.name), snippet, None)


if __name__ == "__main__":
    sys.exit(main())
