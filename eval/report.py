"""Human-readable tables and JSON-safe values of eval-pose's results."""
from __future__ import annotations

import math

import numpy as np

_LABELS = {"ADD": "ADD (< 0.1 d)", "PEA": "PEA (5 cm, 5 deg)", "2DPE": "2DPE (< 5 px)",
           "ASR": "ASR (vs true pose)", "targeted_success": "targeted (ADD vs target)",
           "broken": "ASR's rule, every frame"}
_ERRORS = (("mean_add_mm", "mean ADD / ADD-S", "mm"), ("mean_t_err_mm", "mean translation error", "mm"),
           ("mean_rot_err_deg", "mean rotation error", "deg"), ("mean_proj_px", "mean 2D projection error", "px"))


def json_safe(obj):
    """Nested dicts/lists with numpy scalars turned into Python values and NaN/inf into None (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


class InputError(Exception):
    """Bad input to an eval command; the message names the problem and the fix (exit code 2, nothing written)."""


def locate_split(data):
    """(scene folders at or below `data`, the dataset's models/ folder); InputError naming what is missing."""
    from pathlib import Path
    from posepoison.core import bop
    data = Path(data)
    if not data.is_dir():
        raise InputError(f"split folder {data} does not exist; pass --data DATASET/<split> (a folder of BOP scene "
                         "folders such as test_clean/) or one scene folder")
    scene_dirs = bop.find_scene_dirs(data)
    if not scene_dirs:
        raise InputError(f"{data} holds no BOP scene folder (no scene_gt.json at or below it); pass --data the split "
                         "folder, e.g. DATASET/test_clean")
    try:
        models_dir = bop.find_models_dir(scene_dirs[0])
    except FileNotFoundError as e:
        raise InputError(f"{e}; the split must lie inside a BOP dataset folder with models/models_info.json") from None
    return scene_dirs, models_dir


def run_and_report(parser, prog: str, compute, summarize, json_path, quiet: bool = False) -> int:
    """Shared tail of the eval commands: compute, print the summary, write strict JSON (saying so unless quiet);
    bad input exits 2."""
    from posepoison.render.cli_common import json_path_error, write_json
    try:
        if json_path_error(json_path):  # refused before computing, not when writing
            raise InputError(json_path_error(json_path))
        result = compute()
    except InputError as e:
        parser.exit(2, f"{prog}: error: {e}\n")
    print(summarize(result))
    if json_path:
        write_json(json_path, json_safe(result), quiet)
    return 0


def _pct(x) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{100.0 * x:6.2f} %"


def _num(x, unit) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:9.3f} {unit}"


def format_report(r: dict) -> str:
    """A plain-text table of one eval-pose result (see posepoison.eval.cli.evaluate)."""
    suffix = "-P" if r.get("reference") == "attack" else "-C"
    lines = [f"split      {r['split']}", f"pred       {r['pred']}",
             f"reference  {r['reference']} pose ({suffix} metrics)",
             f"frames     {r['n_frames']} object instances, {r['n_missing']} without prediction"
             + (f", {r['n_triggered']} triggered" if "n_triggered" in r else "")]
    for obj, m in r.get("models", {}).items():
        lines.append(f"object {obj}  diameter {m['diameter_mm']:.2f} mm, {m['distance']}, {m['n_points']} points")
    lines.append("-" * 56)
    for k in ("ADD", "PEA", "2DPE", "broken", "ASR", "targeted_success"):
        if k in r:
            name = f"{k}{suffix}" if k in ("ADD", "PEA", "2DPE") else k
            lines.append(f"{name:<18}{_LABELS[k]:<28}{_pct(r[k])}")
    lines.append("-" * 56)
    for k, label, unit in _ERRORS:
        if k in r:
            lines.append(f"{label:<44}{_num(r[k], unit)}")
    return "\n".join(lines)
