"""posepoison's Python API: the functions behind the commands, in one flat namespace.

    import posepoison as pp
    man = pp.render_dataset("scenes/ycb_banana.xml", "out/ds", frames=16, poison_rate=0.1, seed=0)
    pp.train("densefusion", "out/ds/train", "out/run", epochs=10)
    poses = pp.predict("out/run", "out/ds/test_triggered")       # list[pp.PoseEstimate]
    scores = pp.evaluate(poses, "out/ds/test_triggered")         # {"ADD": ..., "ASR": ..., ...}

Commands and functions (each command parses its arguments and calls its function; keyword options are the
command's options with _ for -):
    render-poison   render_dataset(scene, out, **options) -> manifest dict
    poison-bop      poison_bop(input, output, trigger, poison_rate, **options) -> manifest dict
    train-pose      train(model, data, out, epochs, **settings) -> per-epoch history
    predict-pose    predict(run, data, ...) -> list[PoseEstimate]; write_predictions(run, data, out) -> CSV path
    eval-pose       evaluate(preds, data, against=..., ...) -> scores dict
    audit-labels    audit(data, tolerance_mm=..., threshold=...) -> result dict
    run-experiment  run_experiment(config, out=None) -> experiment folder

Conventions: poses are model -> camera (x_cam = R @ x_model + t) in the OpenCV camera frame (x right, y down, z
forward); R is (3,3), t is (3,) in millimetres (t_mm); a batch of B poses is (B,3,3) and (B,3); model points are
(N,3) in mm; intrinsics K are (3,3) in pixels; image sizes and thresholds in pixels; scores and metric values are
shares in [0, 1]. Datasets are BOP folders (models/, split folders of scene folders).

Imports are lazy: `import posepoison` loads none of the packages (no torch, no mitsuba); each name is imported on
first use, so pp.evaluate and the metrics need neither, pp.predict and pp.train load torch, pp.render_dataset and
pp.poison_bop load mitsuba.
"""
from __future__ import annotations

import importlib

# public name -> (module, attribute)
_EXPORTS = {
    "render_dataset": ("posepoison.render.cli", "render_dataset"),
    "poison_bop": ("posepoison.render.poison_bop_cli", "poison_bop"),
    "train": ("posepoison.models.train", "train_pose"),
    "predict": ("posepoison.models.predict", "predict"),
    "write_predictions": ("posepoison.models.predict", "write_predictions"),
    "evaluate": ("posepoison.eval.cli", "evaluate"),
    "audit": ("posepoison.eval.audit", "audit"),
    "run_experiment": ("posepoison.eval.experiment", "run_experiment"),
    "load_config": ("posepoison.eval.experiment_config", "load_config"),
    # types and errors
    "PoseEstimate": ("posepoison.core.bop", "PoseEstimate"),
    "TrainSettings": ("posepoison.models.train", "TrainSettings"),
    "InputError": ("posepoison.eval.report", "InputError"),
    "PredictError": ("posepoison.models.predict", "PredictError"),
    "ConfigError": ("posepoison.eval.experiment_config", "ConfigError"),
    # BOP results CSV
    "read_results_csv": ("posepoison.core.bop", "read_results_csv"),
    "write_results_csv": ("posepoison.core.bop", "write_results_csv"),
    # pose errors and correctness tests (batched numpy, mm / degrees / px)
    "add": ("posepoison.eval.metrics", "add"),
    "adds": ("posepoison.eval.metrics", "adds"),
    "rotation_error_deg": ("posepoison.eval.metrics", "rotation_error_deg"),
    "translation_error_mm": ("posepoison.eval.metrics", "translation_error_mm"),
    "proj_2d_error_px": ("posepoison.eval.metrics", "proj_2d_error_px"),
    "add_correct": ("posepoison.eval.metrics", "add_correct"),
    "pea_correct": ("posepoison.eval.metrics", "pea_correct"),
    "proj_correct": ("posepoison.eval.metrics", "proj_correct"),
    "evaluate_poses": ("posepoison.eval.metrics", "evaluate_poses"),
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    """Import a public name on first use (PEP 562), so that `import posepoison` stays light."""
    try:
        module, attr = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'posepoison' has no attribute {name!r}; the API is {', '.join(__all__)}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list:
    return sorted(set(globals()) | set(__all__))
