"""Console entry points: train-pose and predict-pose (exit code 2 with a message on bad input)."""
from __future__ import annotations

import argparse
import sys

from .predict import default_results_name, mask_source_of, prediction_meta_path  # noqa: F401 (re-exported)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse already exits 2; keep its message format
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _fail(prog: str, msg: str):
    print(f"{prog}: error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def train_main(argv=None):
    from .train import DEFAULT_LR, KINDS, PRECISIONS, train_pose
    p = _Parser(prog="train-pose", description="Train a PVNet-, DenseFusion- or PoseDiffusion-style pose network, or "
                                               "the target's segmentation, on BOP scene folders.")
    p.add_argument("--model", required=True, choices=KINDS)
    p.add_argument("--data", required=True, nargs="+", help="dataset split folders or scene folders (scene_gt.json)")
    p.add_argument("--epochs", type=int, required=True)
    p.add_argument("--out", required=True, help="run folder: settings.json, last.pt, best.pt, log.jsonl (one that holds "
                                                "a run is refused without --resume, and so is one inside a dataset)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=None,
                   help="peak learning rate of the cosine schedule (default per model: "
                        + ", ".join(f"{k} {v:g}" for k, v in DEFAULT_LR.items()) + ")")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--crop-size", type=int, default=128)
    p.add_argument("--crop-scale", type=float, default=None,
                   help="crop side / the object's visible bbox side: context around it (default 1.3)")
    p.add_argument("--width", type=int, default=32, help="network width multiplier")
    p.add_argument("--n-points", type=int, default=500)
    p.add_argument("--no-augment", action="store_true", help="no training-time augmentation (crop jitter, colour)")
    p.add_argument("--photometric", choices=("basic", "camera"), default="basic",
                   help="colour augmentation: basic (per-channel gain, offset) or camera (also hue, saturation, "
                        "grey, blur and noise, as a real camera differs from a render)")
    p.add_argument("--refine-iters", type=int, default=2,
                   help="densefusion: iterations of the learnt pose refiner, trained with the network (0: none)")
    p.add_argument("--precision", choices=PRECISIONS, default="auto",
                   help="training arithmetic: bf16 autocast (about 2x faster where the CPU has native bfloat16), "
                        "fp32, or auto (bf16 where native); recorded in settings.json")
    p.add_argument("--resume", action="store_true", help="continue RUN/last.pt (settings come from the checkpoint)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    a = p.parse_args(argv)
    try:
        train_pose(a.model, a.data, a.out, a.epochs, resume=a.resume, threads=a.threads, batch_size=a.batch_size,
                   lr=a.lr, seed=a.seed, workers=a.workers, val_fraction=a.val_fraction, crop_size=a.crop_size,
                   **({} if a.crop_scale is None else {"crop_scale": a.crop_scale}),
                   width=a.width, n_points=a.n_points, augment=not a.no_augment, photometric=a.photometric,
                   precision=a.precision, refine_iters=a.refine_iters)
    except (ValueError, FileNotFoundError, KeyError) as e:
        _fail(p.prog, str(e))
    return 0


def predict_main(argv=None):
    from .predict import PredictError, write_predictions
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
    p.add_argument("--segmentation", metavar="SEG_RUN",
                   help="run folder (last.pt) or checkpoint of train-pose --model segmentation: its masks (and their "
                        "boxes) replace the frames' oracle mask_visib, for the network and for --refine icp")
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args(argv)
    try:
        write_predictions(a.ckpt, a.data, a.out, refine=a.refine, segmentation=a.segmentation, best=a.best,
                          threads=a.threads)
    except PredictError as e:
        _fail(p.prog, str(e))
    return 0
