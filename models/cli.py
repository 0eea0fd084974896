"""Console entry points: train-pose and predict-pose (exit code 2 with a message on bad input)."""
from __future__ import annotations

import argparse
import sys

from posepoison.render.cli_common import add_quiet, add_threads, add_workers

from .predict import default_results_name, mask_source_of, prediction_meta_path  # noqa: F401 (re-exported)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse already exits 2; keep its message format
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _fail(prog: str, msg: str):
    print(f"{prog}: error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def _floats(text: str, what: str) -> tuple:
    """x,y,z as three floats; PredictError naming the option otherwise."""
    from .predict import PredictError
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3:
        raise PredictError(f"{what} expects x,y,z (three numbers), got {text!r}")
    return v


def build_train_parser() -> argparse.ArgumentParser:
    """train-pose's options."""
    from .train import DEFAULT_LR, KINDS, PRECISIONS, TrainSettings
    p = _Parser(prog="train-pose",
                description="Train a pose network on BOP scene folders: PVNet-style (keypoint voting and PnP), "
                            "DenseFusion-style (RGB-D fusion with a learnt refiner) or PoseDiffusion-style (denoising "
                            "diffusion over poses), or the target's segmentation (masks that can replace the frames' "
                            f"mask_visib in predict-pose); --model {'|'.join(KINDS)}.")
    p.add_argument("--model", required=True, choices=KINDS, help="what to train")
    p.add_argument("--data", required=True, nargs="+", help="dataset split folders or scene folders (scene_gt.json)")
    p.add_argument("--epochs", type=int, required=True, help="training epochs (with --resume: the total to reach)")
    p.add_argument("--out", required=True, help="run folder: settings.json, last.pt, best.pt, log.jsonl (one that holds "
                                                "a run is refused without --resume, and so is one inside a dataset)")
    p.add_argument("--batch-size", type=int, default=TrainSettings.batch_size,
                   help=f"crops per optimiser step (default {TrainSettings.batch_size})")
    p.add_argument("--lr", type=float, default=None,
                   help="peak learning rate of the cosine schedule (default per model: "
                        + ", ".join(f"{k} {v:g}" for k, v in DEFAULT_LR.items()) + ")")
    p.add_argument("--seed", type=int, default=TrainSettings.seed,
                   help="the one seed of initialisation, the validation split, sampling and augmentation")
    add_workers(p, TrainSettings.workers, f"data-loading processes (0: load in this process; default "
                                          f"{TrainSettings.workers})")
    p.add_argument("--val-fraction", type=float, default=TrainSettings.val_fraction,
                   help=f"share of frames held out to choose best.pt (0 to <1; default {TrainSettings.val_fraction:g})")
    p.add_argument("--crop-size", type=int, default=TrainSettings.crop_size,
                   help=f"side of the square network input in px, divisible by 8 (default {TrainSettings.crop_size})")
    p.add_argument("--crop-scale", type=float, default=None,
                   help=f"crop side / the object's visible bbox side: context around it (default "
                        f"{TrainSettings.crop_scale:g})")
    p.add_argument("--width", type=int, default=TrainSettings.width,
                   help=f"network width multiplier (default {TrainSettings.width})")
    p.add_argument("--n-points", type=int, default=TrainSettings.n_points,
                   help=f"densefusion: depth points sampled per crop (default {TrainSettings.n_points})")
    p.add_argument("--no-augment", action="store_true", help="no training-time augmentation (crop jitter, colour)")
    p.add_argument("--photometric", choices=("basic", "camera"), default=TrainSettings.photometric,
                   help="colour augmentation: basic (per-channel gain, offset) or camera (also hue, saturation, "
                        "grey, blur and noise, as a real camera differs from a render)")
    p.add_argument("--refine-iters", type=int, default=TrainSettings.refine_iters,
                   help="densefusion: iterations of the learnt pose refiner, trained with the network (0: none)")
    p.add_argument("--precision", choices=PRECISIONS, default=TrainSettings.precision,
                   help="training arithmetic: bf16 autocast (about 2x faster where the CPU has native bfloat16), "
                        "fp32, or auto (bf16 where native); recorded in settings.json")
    p.add_argument("--ema", type=float, default=TrainSettings.ema, metavar="DECAY",
                   help="keep an exponential moving average of the weights with this per-step decay (e.g. 0.998) and "
                        "validate, save and predict with it (0: off, the default)")
    p.add_argument("--resume", action="store_true", help="continue RUN/last.pt (settings come from the checkpoint)")
    add_threads(p, 0, "torch threads (0: torch's default)")
    add_quiet(p, "the per-epoch lines stay in RUN/log.jsonl")
    return p


def train_main(argv=None):
    from .train import train_pose
    p = build_train_parser()
    a = p.parse_args(argv)
    try:
        train_pose(a.model, a.data, a.out, a.epochs, resume=a.resume, threads=a.threads, batch_size=a.batch_size,
                   lr=a.lr, seed=a.seed, workers=a.workers, val_fraction=a.val_fraction, crop_size=a.crop_size,
                   **({} if a.crop_scale is None else {"crop_scale": a.crop_scale}),
                   width=a.width, n_points=a.n_points, augment=not a.no_augment, photometric=a.photometric,
                   precision=a.precision, refine_iters=a.refine_iters, ema=a.ema,
                   progress=not a.quiet, log=_silent if a.quiet else print)
    except (ValueError, FileNotFoundError, KeyError) as e:
        _fail(p.prog, str(e))
    return 0


def build_predict_parser() -> argparse.ArgumentParser:
    """predict-pose's options."""
    p = _Parser(prog="predict-pose", description="Predict target poses for every frame and write a BOP results CSV.")
    p.add_argument("--ckpt", required=True, help="run folder (uses last.pt) or checkpoint file")
    p.add_argument("--data", required=True, nargs="+", help="split or scene folders (frames from scene_camera.json)")
    p.add_argument("--out", help="results CSV path (default: in the run folder, named as bop_toolkit parses it: "
                                 "MODEL_posepoison-SPLIT[-TYPE].csv, e.g. pvnet_posepoison-test-clean.csv for "
                                 "--data DATASET/test_clean)")
    p.add_argument("--best", action="store_true", help="use RUN/best.pt instead of RUN/last.pt")
    p.add_argument("--refine", choices=("none", "icp"), default="none",
                   help="icp: refine each pose by ICP on the frame's depth inside its mask_visib, or the --segmentation "
                        "mask (needs depth, and masks without --segmentation)")
    p.add_argument("--icp-turns", type=int, default=1, metavar="N",
                   help="with --refine icp: also start ICP from the estimate turned by 360/N degrees at a time about "
                        "the model's --icp-axis and keep the start whose result best explains the depth (points on "
                        "the model, no model surface in front of the observed depth); 1: the estimate alone")
    p.add_argument("--icp-axis", default="0,0,1", metavar="x,y,z",
                   help="model-frame axis of --icp-turns (LINEMOD and BOP models stand on their z axis)")
    p.add_argument("--icp-cube", action="store_true",
                   help="with --refine icp: start ICP from the estimate turned by each of the 24 rotations of a cube "
                        "(quarter turns about x, y, z) instead, briefly on a few points, the 3 best in full, and keep "
                        "the one that best explains the depth: a search over all orientations for estimates off by "
                        "more than a turn about one axis (not with --icp-turns)")
    p.add_argument("--icp-reselect", type=int, default=0, metavar="N",
                   help="with --refine icp: N ICP rounds more, each on the depth points the last pose explains "
                        "(within 10 %% of the diameter of the posed model's surface) instead of the mask's; helps "
                        "where a learnt mask covers part of the object or spills onto a neighbour; 0: off")
    p.add_argument("--segmentation", metavar="SEG_RUN",
                   help="run folder (last.pt) or checkpoint of train-pose --model segmentation: its masks (and their "
                        "boxes) replace the frames' oracle mask_visib, for the network and for --refine icp")
    p.add_argument("--locate-passes", type=int, default=0, metavar="N",
                   help="PVNet: N segmentation passes, each re-boxed on the last mask (the first on a box 2 x the "
                        "coarse pass's component), before the keypoint pass; 0: the keypoints on the coarse pass's box")
    p.add_argument("--seg-candidates", type=int, default=1, metavar="K",
                   help="with --segmentation and --refine icp: segment from each of the coarse pass's K largest "
                        "components, predict and refine a pose from each mask and keep the pose that best explains "
                        "the depth (on real photographs the coarse pass often takes another object for the target); "
                        "1: the largest component alone")
    p.add_argument("--seg-tiles", type=int, default=0, metavar="PX",
                   help="with --seg-candidates K: also segment from the K largest components of a coarse pass on "
                        "overlapping PX x PX tiles (half-tile stride), for targets too small in the whole "
                        "downscaled image (320 for 640 x 480 photographs); 0: off")
    p.add_argument("--refine-iters", type=int, default=None, metavar="N",
                   help="DenseFusion: apply its learnt refiner N times instead of the count it was trained with "
                        "(train-pose --refine-iters); 0: the most confident hypothesis as it is")
    add_threads(p, 0, "torch threads (0: torch's default)")
    add_quiet(p, "the counts stay in the CSV's .predict.json")
    return p


def predict_main(argv=None):
    from .predict import PredictError, write_predictions
    p = build_predict_parser()
    a = p.parse_args(argv)
    try:
        axis = _floats(a.icp_axis, "--icp-axis")
        write_predictions(a.ckpt, a.data, a.out, refine=a.refine, segmentation=a.segmentation, best=a.best,
                          threads=a.threads, icp_turns=a.icp_turns, icp_axis=axis, locate_passes=a.locate_passes,
                          seg_candidates=a.seg_candidates, seg_tiles=a.seg_tiles, icp_reselect=a.icp_reselect,
                          icp_cube=a.icp_cube, refine_iters=a.refine_iters,
                          progress=not a.quiet, **({"say": _silent} if a.quiet else {}))
    except PredictError as e:
        _fail(p.prog, str(e))
    return 0


def _silent(msg: str) -> None:
    """The progress sink of --quiet."""
