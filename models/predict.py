"""Prediction over datasets: load a trained run, estimate the target's pose in every frame, write a BOP results CSV.

`predict` returns the poses (list[bop.PoseEstimate]: R (3,3) and t (3,) in mm, model -> camera, OpenCV camera);
`write_predictions` is predict-pose: the same poses written as a BOP results CSV with a .predict.json beside it
saying how they were made. Per-frame inference lives in models/infer.py.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from posepoison.core import bop

from . import data, infer

REFINES = ("none", "icp")


class PredictError(ValueError):
    """Bad input to a prediction (run, data, --out, masks); the message names the fix (predict-pose exits 2)."""


@dataclass
class Predictor:
    """A loaded pose run: its network in eval mode, settings and object geometry, and the optional learnt
    segmentation ((model, settings) of models/segmentation.load_segmenter) and refinement."""
    ck_path: Path
    kind: str
    model: torch.nn.Module
    settings: object        # models.train.TrainSettings
    geom: object            # models.keypoints.ObjectGeometry
    refine: str = "none"
    segmentation: str | None = None
    seg: tuple | None = None
    icp_turns: int = 1                  # ICP starts: the estimate turned 360/icp_turns degrees at a time about icp_axis
    icp_axis: tuple = (0.0, 0.0, 1.0)   # model frame
    locate_passes: int = 0              # PVNet: re-boxed segmentation passes before the keypoint pass (infer.locate)
    seg_candidates: int = 1             # learnt masks tried per frame, the best depth fit kept (infer.predict_frame_candidates)
    seg_tiles: int = 0                  # > 0: candidates also from a coarse pass on tiles of this side, px (predict_masks)
    icp_reselect: int = 0               # ICP rounds more on the depth points the last pose explains (infer.predict_frame)
    icp_cube: bool = False              # ICP starts: the estimate turned by each of the 24 cube rotations (refine)
    refine_iters: int | None = None     # DenseFusion: its learnt refiner's iterations (None: as trained)

    @property
    def mask_source(self) -> str:
        return mask_source_of(self.kind, self.segmentation, self.refine == "icp")


def _dirs(data_dirs) -> list:
    return [data_dirs] if isinstance(data_dirs, (str, Path)) else list(data_dirs)


def checkpoint_path(run, best: bool = False) -> Path:
    """The checkpoint file of `run`: a run folder's last.pt (best.pt with best=True), or the file itself."""
    p = Path(run)
    return p / ("best.pt" if best else "last.pt") if p.is_dir() else p


def load_predictor(run, *, refine: str = "none", segmentation=None, best: bool = False, icp_turns: int = 1,
                   icp_axis=(0.0, 0.0, 1.0), locate_passes: int = 0, seg_candidates: int = 1,
                   seg_tiles: int = 0, icp_reselect: int = 0, icp_cube: bool = False,
                   refine_iters: int | None = None) -> Predictor:
    """The Predictor of a pose run folder (or checkpoint file); ValueError or FileNotFoundError naming the fix.
    refine_iters: DenseFusion's learnt refiner applied that many times instead of the count it was trained with."""
    from .train import MAX_REFINE_ITERS, load_checkpoint, model_from_checkpoint
    if refine not in REFINES:
        raise ValueError(f"refine must be one of {', '.join(REFINES)}, got {refine!r}")
    if int(icp_turns) != icp_turns or icp_turns < 1:
        raise ValueError(f"--icp-turns must be a whole number >= 1, got {icp_turns}")
    if icp_turns > 1 and refine != "icp":
        raise ValueError(f"--icp-turns {icp_turns} sets where ICP starts; add --refine icp")
    icp_axis = tuple(float(x) for x in icp_axis)
    if len(icp_axis) != 3 or not np.isfinite(icp_axis).all() or np.linalg.norm(icp_axis) == 0:
        raise ValueError(f"--icp-axis must be a non-zero model-frame direction x,y,z, got {icp_axis}")
    if int(locate_passes) != locate_passes or locate_passes < 0:
        raise ValueError(f"--locate-passes must be a whole number >= 0, got {locate_passes}")
    if int(seg_candidates) != seg_candidates or seg_candidates < 1:
        raise ValueError(f"--seg-candidates must be a whole number >= 1, got {seg_candidates}")
    if seg_candidates > 1 and (segmentation is None or refine != "icp"):
        raise ValueError(f"--seg-candidates {seg_candidates} picks among learnt masks by how well each one's refined "
                         "pose explains the depth; add --segmentation SEG_RUN and --refine icp")
    if int(icp_reselect) != icp_reselect or icp_reselect < 0:
        raise ValueError(f"--icp-reselect must be a whole number >= 0, got {icp_reselect}")
    if icp_reselect and refine != "icp":
        raise ValueError(f"--icp-reselect {icp_reselect} adds ICP rounds; add --refine icp")
    if icp_cube and refine != "icp":
        raise ValueError("--icp-cube sets where ICP starts; add --refine icp")
    if icp_cube and icp_turns > 1:
        raise ValueError(f"--icp-cube starts ICP from every quarter turn about x, y and z already; drop --icp-turns "
                         f"{icp_turns}")
    if int(seg_tiles) != seg_tiles or seg_tiles < 0 or 0 < seg_tiles < infer.MIN_TILE_PX:
        raise ValueError(f"--seg-tiles is a tile side in pixels, >= {infer.MIN_TILE_PX} (0: off), got {seg_tiles}")
    if seg_tiles and seg_candidates < 2:
        raise ValueError(f"--seg-tiles {seg_tiles} adds candidate masks for the depth check to pick from; add "
                         "--seg-candidates K (K >= 2)")
    ck_path = checkpoint_path(run, best)
    kind, model, s, geom = model_from_checkpoint(load_checkpoint(ck_path), where=ck_path)
    if locate_passes and kind != "pvnet":
        raise ValueError(f"--locate-passes: {kind} takes its box from a mask (oracle or --segmentation); only PVNet "
                         "finds the object itself; drop --locate-passes")
    if kind == "segmentation":
        raise ValueError(f"--ckpt {ck_path} is a segmentation run; pass a pose run as --ckpt and this one as "
                         "--segmentation")
    if refine_iters is not None:
        if getattr(model, "refiner", None) is None:
            why = "was trained with --refine-iters 0" if kind == "densefusion" else f"is {kind}"
            raise ValueError(f"--refine-iters: {ck_path} has no learnt refiner (it {why}); drop --refine-iters")
        if int(refine_iters) != refine_iters or not 0 <= refine_iters <= MAX_REFINE_ITERS:
            raise ValueError(f"--refine-iters must be a whole number in [0, {MAX_REFINE_ITERS}], got {refine_iters}")
        model.refine_iters = int(refine_iters)  # the refiner is one shared module, applied in a loop
    seg = None
    if segmentation is not None and not infer.uses_oracle_mask(kind) and refine != "icp":
        raise ValueError(f"--segmentation: {kind} segments the object itself and uses no mask without "
                         "--refine icp; drop --segmentation or add --refine icp")
    if segmentation is not None:
        from .segmentation import load_segmenter
        try:
            seg = load_segmenter(segmentation, geom.obj_id)
        except (ValueError, FileNotFoundError) as e:
            raise ValueError(f"--segmentation: {e}") from None
    return Predictor(ck_path, kind, model, s, geom, refine, None if segmentation is None else str(segmentation), seg,
                     int(icp_turns), icp_axis, int(locate_passes), int(seg_candidates), int(seg_tiles),
                     int(icp_reselect), bool(icp_cube), None if refine_iters is None else int(refine_iters))


def icp_surface(p: Predictor, refs: list):
    """The dense model surface tree ICP refines onto (None without refine="icp"); PredictError without the model."""
    if p.refine != "icp":
        return None
    from .keypoints import object_geometry
    from .refine import surface_tree
    try:
        return surface_tree(object_geometry(bop.find_models_dir(refs[0].scene_dir), p.geom.obj_id, 5000).model_points_mm)
    except (ValueError, FileNotFoundError, KeyError) as e:
        raise PredictError(f"--refine icp needs the object's model in the dataset's models/: {e}") from None


def predict_refs(p: Predictor, refs: list, dense=None, progress: bool = False) -> tuple:
    """(poses, counts, ious) over the frames `refs`: a bop.PoseEstimate per frame with a pose (time_s: load and
    inference seconds), {"frames", "poses", "frames_without_pose"} (+ "frames_not_segmented",
    "mean_iou_vs_mask_visib" with a learnt segmentation), and the learnt masks' IoUs against mask_visib.
    PredictError when a frame lacks the mask it needs. progress: frames done, rate and ETA on stderr."""
    from posepoison.render.progress import Progress
    bar = Progress(len(refs), "predict-pose", enabled=progress)
    need_mask = p.mask_source.startswith("oracle")
    s = p.settings
    est, n_fail, n_unseg, ious = [], 0, 0, []
    for ref in refs:
        t0 = time.perf_counter()
        try:
            frame = data.load_frame(ref, need_mask=need_mask)
        except FileNotFoundError as e:
            raise PredictError(f"{e} ({p.kind if infer.uses_oracle_mask(p.kind) else '--refine icp'} needs masks, "
                               "or pass --segmentation") from None
        if p.seg_candidates > 1:
            res, pred = _predict_candidates(p, ref, frame, dense)
        else:
            if p.seg is not None:
                from .segmentation import predict_mask
                pred = predict_mask(p.seg[0], frame.rgb, p.seg[1].crop_size, p.seg[1].crop_scale)
            res = infer.predict_frame(p.kind, p.model, ref, frame if p.seg is None else replace(frame, mask=pred),
                                      p.geom, s.crop_size, s.n_points, s.seed, refine_points_mm=dense,
                                      crop_scale=s.crop_scale, icp_turns=p.icp_turns, icp_axis=p.icp_axis,
                                      locate_passes=p.locate_passes, icp_reselect=p.icp_reselect,
                                      icp_cube=p.icp_cube)
        if p.seg is not None:
            from .segmentation import mask_iou
            if frame.mask is not None:
                ious.append(mask_iou(pred, frame.mask))
            n_unseg += int(not pred.any())
        dt = time.perf_counter() - t0
        bar.update()
        if res is None:
            n_fail += 1
            continue
        R, t, score = res
        est.append(bop.PoseEstimate(ref.scene_id, ref.im_id, p.geom.obj_id, score, R, t, dt))
    bar.close()
    counts = {"frames": len(refs), "poses": len(est), "frames_without_pose": n_fail}
    if p.seg is not None:
        counts["frames_not_segmented"] = n_unseg
        counts["mean_iou_vs_mask_visib"] = float(np.mean(ious)) if ious else None
    return est, counts, ious


def _predict_candidates(p: Predictor, ref, frame, dense) -> tuple:
    """(predict_frame's result or None, the chosen (H,W) bool mask) with p.seg_candidates learnt masks tried."""
    from .segmentation import predict_masks
    s = p.settings
    masks = predict_masks(p.seg[0], frame.rgb, p.seg[1].crop_size, p.seg[1].crop_scale, p.seg_candidates,
                          tile_px=p.seg_tiles)
    res = infer.predict_frame_candidates(p.kind, p.model, ref, frame, masks, p.geom, s.crop_size, s.n_points, s.seed,
                                         dense, s.crop_scale, p.icp_turns, p.icp_axis, p.icp_reselect,
                                         p.icp_cube)
    if res is None:
        return None, (masks[0] if masks else np.zeros(frame.rgb.shape[:2], bool))
    return res[:3], masks[res[3]]


def predict(run, data_dirs, *, refine: str | None = None, segmentation=None, best: bool = False,
            threads: int = 0, icp_turns: int = 1, icp_axis=(0.0, 0.0, 1.0), locate_passes: int = 0,
            seg_candidates: int = 1, seg_tiles: int = 0, icp_reselect: int = 0, icp_cube: bool = False,
            refine_iters: int | None = None) -> list:
    """The target's pose in every frame of `data_dirs` (a split or scene folder, or a list of them) by the pose run
    `run` (a run folder: its last.pt, best.pt with best=True; or a checkpoint file), as predict-pose predicts them:
    list[bop.PoseEstimate] (scene_id, im_id, obj_id, score, R (3,3), t_mm (3,) model -> camera in mm, time_s),
    frames without a detection left out.

    refine: None or "none", or "icp" (refine each pose by ICP on the frame's depth inside its mask); segmentation:
    a segmentation run (folder or checkpoint) whose masks replace the frames' mask_visib; threads: torch CPU threads
    (0: torch's default); icp_turns, icp_axis: ICP also started from the estimate turned about that model-frame axis
    (models/refine.icp_multistart); locate_passes: PVNet's re-boxed segmentation passes before its keypoint pass
    (infer.locate; 0: the coarse pass's box); seg_candidates: learnt masks tried per frame, from the segmentation's
    largest coarse components, keeping the refined pose that best explains the depth (needs segmentation and refine
    "icp"); seg_tiles: > 0, those candidates also from a coarse pass on tiles of that side in pixels (needs
    seg_candidates >= 2); icp_reselect: ICP rounds more, each on the depth points the last pose explains (needs
    refine "icp"); icp_cube: ICP started from the estimate turned by each of the 24 cube rotations instead
    (needs refine "icp", not with icp_turns); refine_iters: DenseFusion's learnt refiner applied that many times
    (None: as trained; 0: the most confident hypothesis as it is). ValueError or FileNotFoundError naming the fix."""
    if threads > 0:
        torch.set_num_threads(threads)
    p = load_predictor(run, refine=refine or "none", segmentation=segmentation, best=best, icp_turns=icp_turns,
                       icp_axis=icp_axis, locate_passes=locate_passes, seg_candidates=seg_candidates,
                       seg_tiles=seg_tiles, icp_reselect=icp_reselect, icp_cube=icp_cube, refine_iters=refine_iters)
    refs = data.index_frames(_dirs(data_dirs), labelled=False)
    return predict_refs(p, refs, icp_surface(p, refs))[0]


def _stderr(msg: str) -> None:
    print(f"predict-pose: {msg}", file=sys.stderr)


def write_predictions(run, data_dirs, out=None, *, refine: str | None = None, segmentation=None, best: bool = False,
                      threads: int = 0, say=_stderr, icp_turns: int = 1, icp_axis=(0.0, 0.0, 1.0),
                      locate_passes: int = 0, seg_candidates: int = 1, seg_tiles: int = 0,
                      icp_reselect: int = 0, icp_cube: bool = False, refine_iters: int | None = None,
                      progress: bool = True) -> Path:
    """predict-pose: `predict`'s poses written as a BOP results CSV at `out` (default: in the run folder, named as
    bop_toolkit parses it, default_results_name) and its .predict.json (prediction_meta_path); returns the CSV's
    path. `say` takes the summary lines (default: stderr); progress: frames done, rate and ETA on stderr while it
    predicts. PredictError naming the fix, before predicting where
    the input allows."""
    data_dirs = _dirs(data_dirs)
    if threads > 0:
        torch.set_num_threads(threads)
    try:
        p = load_predictor(run, refine=refine or "none", segmentation=segmentation, best=best, icp_turns=icp_turns,
                           icp_axis=icp_axis, locate_passes=locate_passes, seg_candidates=seg_candidates,
                           seg_tiles=seg_tiles, icp_reselect=icp_reselect, icp_cube=icp_cube,
                           refine_iters=refine_iters)
        out = Path(out) if out else p.ck_path.parent / default_results_name(p.kind, data_dirs)
        refs = data.index_frames(data_dirs, labelled=False)
    except (ValueError, FileNotFoundError) as e:
        raise PredictError(str(e)) from None
    if out.is_dir():  # found before predicting, not when writing
        raise PredictError(f"--out {out} is a folder; pass the results CSV's file path, or leave --out out to write "
                           f"{p.kind}_posepoison-SPLIT[-TYPE].csv into the run folder")
    dense = icp_surface(p, refs)
    if p.mask_source != "none":
        say(f"mask: {p.mask_source}")
    est, counts, ious = predict_refs(p, refs, dense, progress)
    bop.write_results_csv(out, est)
    meta = {"ckpt": str(p.ck_path), "data": [str(d) for d in data_dirs], "refine": p.refine, "mask": p.mask_source,
            **({"icp_turns": p.icp_turns, "icp_axis": list(p.icp_axis)} if p.icp_turns > 1 else {}),
            **({"locate_passes": p.locate_passes} if p.locate_passes else {}),
            **({"seg_candidates": p.seg_candidates} if p.seg_candidates > 1 else {}),
            **({"seg_tiles": p.seg_tiles} if p.seg_tiles else {}),
            **({"icp_reselect": p.icp_reselect} if p.icp_reselect else {}),
            **({"icp_cube": True} if p.icp_cube else {}),
            **({"refine_iters": p.refine_iters} if p.refine_iters is not None else {}), **counts}
    say(f"{len(est)} poses written to {out} ({counts['frames_without_pose']} frames without a detection)")
    if p.seg is not None:
        n_unseg, miou = counts["frames_not_segmented"], counts["mean_iou_vs_mask_visib"]
        say(f"the segmentation found nothing in {n_unseg} of {len(refs)} frames (no pose written for them)"
            + (f"; mean IoU against mask_visib {miou:.4f} over {len(ious)} frames" if ious else ""))
    bop.write_json_atomic(prediction_meta_path(out), meta)
    return out


def default_results_name(kind: str, data_dirs) -> str:
    """bop.results_csv_name of predictions by a `kind` model on one split folder (or scene folders of one split);
    ValueError asking for --out otherwise."""
    scene = lambda d: (Path(d) / "scene_camera.json").exists()
    splits = {(Path(d).resolve().parent if scene(d) else Path(d).resolve()).name for d in data_dirs}
    if len(splits) != 1:
        raise ValueError(f"--data spans the splits {', '.join(sorted(splits))}; pass --out to name the results CSV")
    return bop.results_csv_name(kind, splits.pop())


def prediction_meta_path(csv: Path) -> Path:
    """The JSON beside a results CSV that says how predict-pose made it (checkpoint, which mask, counts)."""
    return Path(csv).with_name(Path(csv).stem + ".predict.json")


def mask_source_of(kind: str, segmentation, icp: bool) -> str:
    """Which mask a prediction uses, as predict-pose reports it: "segmentation RUN (learnt)", "oracle ..." (the
    frames' mask_visib of gt index 0) or "none" (PVNet without ICP segments the object itself)."""
    if segmentation is not None:
        return f"segmentation {segmentation} (learnt)"
    if infer.uses_oracle_mask(kind):
        return (f"oracle: the frames' mask_visib of gt index 0, as {kind}'s "
                f"{'segmentation' if kind == 'densefusion' else 'detection box'}" + (" and for ICP" if icp else ""))
    return "oracle: the frames' mask_visib of gt index 0, for ICP" if icp else "none"
