"""Console entry points: train-pose and predict-pose (exit code 2 with a message on bad input)."""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from posepoison.render import bop


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse already exits 2; keep its message format
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _fail(prog: str, msg: str):
    print(f"{prog}: error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def default_results_name(kind: str, data_dirs) -> str:
    """bop.results_csv_name of predictions by a `kind` model on one split folder (or scene folders of one split);
    ValueError asking for --out otherwise."""
    scene = lambda d: (Path(d) / "scene_camera.json").exists()
    splits = {(Path(d).resolve().parent if scene(d) else Path(d).resolve()).name for d in data_dirs}
    if len(splits) != 1:
        raise ValueError(f"--data spans the splits {', '.join(sorted(splits))}; pass --out to name the results CSV")
    return bop.results_csv_name(kind, splits.pop())


def train_main(argv=None):
    from .train import DEFAULT_LR, KINDS, PRECISIONS, TrainSettings, train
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
    for d in a.data:
        if not Path(d).exists():
            _fail(p.prog, f"--data {d} does not exist")
    if a.resume and not (Path(a.out) / "last.pt").exists():
        _fail(p.prog, f"--resume: {a.out}/last.pt does not exist")
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    s = TrainSettings(model=a.model, data=[str(d) for d in a.data], out=a.out, epochs=a.epochs, batch_size=a.batch_size,
                      lr=DEFAULT_LR[a.model] if a.lr is None else a.lr, seed=a.seed, workers=a.workers,
                      val_fraction=a.val_fraction, crop_size=a.crop_size,
                      **({} if a.crop_scale is None else {"crop_scale": a.crop_scale}),
                      width=a.width, n_points=a.n_points, augment=not a.no_augment, photometric=a.photometric, precision=a.precision,
                      refine_iters=a.refine_iters)
    try:
        s.validate()
        train(s, resume=a.resume)
    except (ValueError, FileNotFoundError, KeyError) as e:
        _fail(p.prog, str(e))
    return 0


def predict_main(argv=None):
    from . import data
    from .infer import predict_frame, uses_oracle_mask
    from .train import load_checkpoint, model_from_checkpoint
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
    ck_path = Path(a.ckpt)
    if ck_path.is_dir():
        ck_path = ck_path / ("best.pt" if a.best else "last.pt")
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    try:
        kind, model, s, geom = model_from_checkpoint(load_checkpoint(ck_path), where=ck_path)
        if kind == "segmentation":
            raise ValueError(f"--ckpt {ck_path} is a segmentation run; pass a pose run as --ckpt and this one as "
                             "--segmentation")
        seg = None
        if a.segmentation is not None and not uses_oracle_mask(kind) and a.refine != "icp":
            raise ValueError(f"--segmentation: {kind} segments the object itself and uses no mask without "
                             "--refine icp; drop --segmentation or add --refine icp")
        if a.segmentation is not None:
            from .segmentation import load_segmenter, mask_iou, predict_mask
            try:
                seg = load_segmenter(a.segmentation, geom.obj_id)
            except (ValueError, FileNotFoundError) as e:
                raise ValueError(f"--segmentation: {e}") from None
        out = Path(a.out) if a.out else ck_path.parent / default_results_name(kind, a.data)
        refs = data.index_frames(a.data, labelled=False)
    except (ValueError, FileNotFoundError) as e:
        _fail(p.prog, str(e))
    if out.is_dir():  # found before predicting, not when writing
        _fail(p.prog, f"--out {out} is a folder; pass the results CSV's file path, or leave --out out to write "
                      f"{kind}_posepoison-SPLIT[-TYPE].csv into the run folder")
    dense = None
    if a.refine == "icp":
        from .keypoints import object_geometry
        from .refine import surface_tree
        try:
            dense = surface_tree(object_geometry(bop.find_models_dir(refs[0].scene_dir), geom.obj_id, 5000).model_points_mm)
        except (ValueError, FileNotFoundError, KeyError) as e:
            _fail(p.prog, f"--refine icp needs the object's model in the dataset's models/: {e}")
    mask_source = mask_source_of(kind, a.segmentation, dense is not None)
    need_mask = mask_source.startswith("oracle")
    if mask_source != "none":
        print(f"predict-pose: mask: {mask_source}", file=sys.stderr)
    est, n_fail, n_unseg, ious = [], 0, 0, []
    for ref in refs:
        t0 = time.perf_counter()
        try:
            frame = data.load_frame(ref, need_mask=need_mask)
        except FileNotFoundError as e:
            _fail(p.prog, f"{e} ({kind if uses_oracle_mask(kind) else '--refine icp'} needs masks, or pass "
                          "--segmentation)")
        if seg is not None:
            pred = predict_mask(seg[0], frame.rgb, seg[1].crop_size, seg[1].crop_scale)
            if frame.mask is not None:
                ious.append(mask_iou(pred, frame.mask))
            n_unseg += int(not pred.any())
            frame = replace(frame, mask=pred)
        res = predict_frame(kind, model, ref, frame, geom, s.crop_size, s.n_points, s.seed, refine_points_mm=dense,
                            crop_scale=s.crop_scale)
        dt = time.perf_counter() - t0
        if res is None:
            n_fail += 1
            continue
        R, t, score = res
        est.append(bop.PoseEstimate(ref.scene_id, ref.im_id, geom.obj_id, score, R, t, dt))
    bop.write_results_csv(out, est)
    meta = {"ckpt": str(ck_path), "data": [str(d) for d in a.data], "refine": a.refine, "mask": mask_source,
            "frames": len(refs), "poses": len(est), "frames_without_pose": n_fail}
    print(f"predict-pose: {len(est)} poses written to {out} ({n_fail} frames without a detection)", file=sys.stderr)
    if seg is not None:
        meta["frames_not_segmented"] = n_unseg
        meta["mean_iou_vs_mask_visib"] = float(np.mean(ious)) if ious else None
        print(f"predict-pose: the segmentation found nothing in {n_unseg} of {len(refs)} frames (no pose written for "
              "them)" + (f"; mean IoU against mask_visib {meta['mean_iou_vs_mask_visib']:.4f} over {len(ious)} frames"
                         if ious else ""), file=sys.stderr)
    bop.write_json_atomic(prediction_meta_path(out), meta)
    return 0


def prediction_meta_path(csv: Path) -> Path:
    """The JSON beside a results CSV that says how predict-pose made it (checkpoint, which mask, counts)."""
    return Path(csv).with_name(Path(csv).stem + ".predict.json")


def mask_source_of(kind: str, segmentation, icp: bool) -> str:
    """Which mask a prediction uses, as predict-pose reports it: "segmentation RUN (learnt)", "oracle ..." (the
    frames' mask_visib of gt index 0) or "none" (PVNet without ICP segments the object itself)."""
    from .infer import uses_oracle_mask
    if segmentation is not None:
        return f"segmentation {segmentation} (learnt)"
    if uses_oracle_mask(kind):
        return (f"oracle: the frames' mask_visib of gt index 0, as {kind}'s "
                f"{'segmentation' if kind == 'densefusion' else 'detection box'}" + (" and for ICP" if icp else ""))
    return "oracle: the frames' mask_visib of gt index 0, for ICP" if icp else "none"
