"""Learnt segmentation of the target (train-pose --model segmentation), the mask DenseFusion- and PoseDiffusion-style
prediction uses instead of the frames' oracle mask_visib (predict-pose --segmentation RUN).

The network is PVNet's encoder-decoder with only its 2-class segmentation head (`build_segmenter`), trained with
PVNet's loader: crops around the visible mask (jittered, colour-augmented) and, with probability
TrainSettings.full_frame_prob, the whole letterboxed image. Prediction (`predict_mask`) starts as PVNet's two
stages: the whole image downscaled to the crop size gives a coarse mask, whose largest component gives a square box
(`infer.detect_box`), COARSE_BOX_SCALE times its extent; the crop of that box is segmented again at crop resolution
and the foreground probability is pasted back to full resolution (`data.paste_crop`), thresholded at 0.5, its largest
component the mask. The fine pass is repeated FINE_PASSES times in all, each on the box of the previous mask at the
training crop scale. Why: on real photographs the coarse pass often finds only part of the object (a small object in
a 640 x 480 image downscaled to 160 px), and a box 1.3 x that part hides the rest from the fine pass; a wider first box
and re-boxing on the fine mask recover it (measured in the README's "Real photographs"). An empty mask means "not
found".

Measuring it: `mean_iou` against mask_visib over a split, printed by
`python -m posepoison.models.segmentation --ckpt RUN --data SPLIT` (and by predict-pose --segmentation where the
frames have masks).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from . import SEGMENTATION, data
from .infer import COARSE_BOX_SCALE, coarse_boxes, locate, refine_location, tiled_coarse_boxes
from .pvnet import PVNet

KIND = SEGMENTATION
FINE_PASSES = 3          # fine passes, each re-boxed on the last mask (with the 2.0 box: real IoU 0.534 -> 0.551)


def build_segmenter(width: int = 32) -> PVNet:
    """PVNet's network without keypoint vectors: forward(rgb) -> ((B,2,S,S) logits, an empty (B,0,S,S) field)."""
    return PVNet(n_kp=0, width=width)


def segmentation_loss(seg: torch.Tensor, batch: dict):
    """Cross-entropy of (B,2,S,S) logits against the crop's (B,S,S) visible mask (PVNet's segmentation term)."""
    loss = F.cross_entropy(seg, batch["mask"])
    return loss, {"seg": float(loss.detach())}


@torch.no_grad()
def predict_mask(model, rgb: np.ndarray, size: int, crop_scale: float = data.BOX_SCALE,
                 coarse_scale: float = COARSE_BOX_SCALE, passes: int = FINE_PASSES) -> np.ndarray:
    """(H,W) bool mask of the target in an (H,W,3) uint8 image: the coarse pass, then `passes` fine passes, the first
    on a box `coarse_scale` x the coarse component, each next one on a box `crop_scale` x the last mask (module
    docstring); all False when the coarse pass finds nothing, the last non-empty mask when a later pass loses it."""
    mask = locate(model, rgb, size, crop_scale, passes, coarse_scale)[0]
    return np.zeros(rgb.shape[:2], bool) if mask is None else mask


@torch.no_grad()
def predict_masks(model, rgb: np.ndarray, size: int, crop_scale: float = data.BOX_SCALE, k: int = 1,
                  coarse_scale: float = COARSE_BOX_SCALE, passes: int = FINE_PASSES, same_iou: float = 0.5,
                  tile_px: int = 0) -> list:
    """Up to k candidate (H,W) bool masks of the target: `predict_mask`'s fine passes started from each of the coarse
    pass's k largest components instead of the largest alone, in that order (the first is `predict_mask`'s mask where
    that is not empty); a mask overlapping an earlier one by IoU > same_iou is the same find and left out. Empty list
    when nothing is found. Why: on real photographs the coarse pass often takes another object for the target and
    finds the target as a smaller component; `infer.predict_frame_candidates` picks by the depth.
    tile_px > 0: then also from the k largest components of the coarse pass on tiles of that side
    (`infer.tiled_coarse_boxes`), after the letterboxed pass's, for targets that pass misses."""
    boxes = coarse_boxes(model, rgb, size, coarse_scale, k)
    if tile_px:
        boxes += tiled_coarse_boxes(model, rgb, size, tile_px, coarse_scale, k)
    masks = []
    for box in boxes:
        m = refine_location(model, rgb, size, box, crop_scale, passes)[0]
        if m is not None and all(mask_iou(m, q) <= same_iou for q in masks):
            masks.append(m)
    return masks


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """Intersection over union of two (H,W) bool masks; 1 when both are empty."""
    union = np.logical_or(pred, gt).sum()
    return 1.0 if union == 0 else float(np.logical_and(pred, gt).sum() / union)


def mean_iou(model, refs, size: int, crop_scale: float = data.BOX_SCALE) -> dict:
    """{"miou": mean IoU of predict_mask against each frame's mask_visib, "n": frames, "empty": frames where
    nothing was found (IoU 0)}."""
    model.eval()
    ious, empty = [], 0
    for ref in refs:
        frame = data.load_frame(ref, need_mask=True)
        pred = predict_mask(model, frame.rgb, size, crop_scale)
        empty += int(not pred.any())
        ious.append(mask_iou(pred, frame.mask))
    return {"miou": float(np.mean(ious)) if ious else float("nan"), "n": len(ious), "empty": empty}


def load_segmenter(path, obj_id: int | None = None):
    """(model in eval mode, TrainSettings) of a segmentation run folder (its last.pt) or checkpoint file; ValueError
    when it is another kind of run or segments another object than `obj_id`, FileNotFoundError when missing."""
    from .train import load_checkpoint, model_from_checkpoint
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; pass a run folder written by train-pose --model {KIND}")
    kind, model, s, geom = model_from_checkpoint(load_checkpoint(path), where=path)
    if kind != KIND:
        raise ValueError(f"{path} is a {kind} run, not a {KIND} run; pass a run trained with "
                         f"train-pose --model {KIND}")
    if obj_id is not None and geom.obj_id != obj_id:
        raise ValueError(f"{path} segments object {geom.obj_id}, the pose run estimates object {obj_id}; pass a "
                         "segmentation run trained on the same object")
    return model, s


def main(argv=None) -> int:
    """python -m posepoison.models.segmentation --ckpt RUN --data SPLIT...: print the mean IoU against mask_visib."""
    from .cli import _Parser, _fail
    p = _Parser(prog="posepoison.models.segmentation",
                description="Mean IoU of a segmentation run's masks against the frames' mask_visib.")
    p.add_argument("--ckpt", required=True, help="segmentation run folder (uses last.pt) or checkpoint file")
    p.add_argument("--data", required=True, nargs="+", help="split or scene folders with mask_visib/")
    p.add_argument("--best", action="store_true", help="use RUN/best.pt instead of RUN/last.pt")
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args(argv)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    ck = Path(a.ckpt) / "best.pt" if a.best and Path(a.ckpt).is_dir() else Path(a.ckpt)
    try:
        model, s = load_segmenter(ck)
        refs = data.index_frames(a.data, labelled=True)
        r = mean_iou(model, refs, s.crop_size, s.crop_scale)
    except (ValueError, FileNotFoundError) as e:
        _fail(p.prog, str(e))
    print(f"mean IoU {r['miou']:.4f} over {r['n']} frames ({r['empty']} with nothing segmented) of "
          f"{' '.join(a.data)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
