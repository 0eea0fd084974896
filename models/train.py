"""Training of the pose networks: settings, model construction, epochs, validation, checkpoints, resume.

Checkpoints (RUN/last.pt, RUN/best.pt) are `torch.save`d dicts of tensors and plain JSON-able values only and are
read with `torch.load(weights_only=True)`, which refuses pickled objects. Everything random is derived from the seed:
the data order and augmentation from (seed, epoch, index), the initial weights from the seed, so resuming from
last.pt continues exactly as an uninterrupted run would (same number of epochs; the cosine schedule spans them).
"""
from __future__ import annotations

import json
import math
import pickle
import sys
import time
import zipfile
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from posepoison.core import bop
from posepoison.core.units import m_to_mm

from . import MODELS, SEGMENTATION, data, infer
from .densefusion import DenseFusion, densefusion_loss, most_confident, refine_loss
from .posediffusion import N_DRAWS, PoseDiffusion, diffusion_loss
from .keypoints import ObjectGeometry, object_geometry
from .metrics import pose_error_mm
from .pvnet import PVNet, pvnet_loss
from .segmentation import build_segmenter, mean_iou, segmentation_loss

MAX_REFINE_ITERS = 8  # DenseFusion's learnt refiner: iterations allowed in training and at prediction
CKPT_FORMAT = "posepoison.models.checkpoint/3"  # raised whenever a network's weights change meaning; others are refused
# train-pose's --lr default per model (README, "Pose models", says how each was chosen)
DEFAULT_LR = {"pvnet": 1e-3, "densefusion": 2e-3, "posediffusion": 1e-3, "segmentation": 1e-3}
# what train-pose trains: the pose networks and the learnt segmentation they can use instead of mask_visib
KINDS = MODELS + (SEGMENTATION,)
# "bf16": forward passes under CPU autocast to bfloat16 (losses, optimiser and weights stay fp32) with channels-last
# convolutions, faster where the CPU has native bfloat16; emulated it is slower than fp32, hence "auto".
PRECISIONS = ("auto", "fp32", "bf16")


def resolve_precision(precision: str) -> str:
    """"auto" -> "bf16" on CPUs with native bfloat16 (AVX512-BF16 or AMX), else "fp32"; others unchanged."""
    if precision != "auto":
        return precision
    native = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    return "bf16" if native else "fp32"


@dataclass
class TrainSettings:
    """What a run trains and how (recorded in RUN/settings.json and its checkpoints); train-pose's options."""
    model: str
    data: list
    out: str
    epochs: int = 10
    batch_size: int = 8
    lr: float = 1e-3
    lr_final_fraction: float = 0.05  # cosine decay per step from lr to lr * this
    weight_decay: float = 0.0
    seed: int = 0
    workers: int = 2
    val_fraction: float = 0.1
    crop_size: int = 128       # px; divisible by 8 (PVNet)
    crop_scale: float = data.BOX_SCALE  # crop side / the visible mask's longer bbox side (context around the object)
    n_points: int = 500        # depth points per sample (DenseFusion)
    n_model_points: int = 500  # model points per object (loss uses the first N_LOSS_POINTS, ADD all)
    width: int = 32            # network width multiplier
    full_frame_prob: float = 0.25  # PVNet, segmentation: share of whole-image crops (for their detection pass)
    augment: bool = True
    photometric: str = "basic"  # data.PHOTOMETRIC: which colour augmentation (with augment)
    cache_mb: float = 2048.0
    refine_iters: int = 2      # DenseFusion: iterations of its learnt refiner (0: none)
    precision: str = "auto"    # training arithmetic: "fp32", "bf16" (see PRECISIONS), "auto": bf16 where native
    # per-step decay of an exponential moving average of the weights (0: off); when on, validation, best.pt, last.pt's
    # "model" and so every prediction use the average, and last.pt keeps the trained weights apart for --resume
    ema: float = 0.0

    def validate(self) -> None:
        if self.model not in KINDS:
            raise ValueError(f"--model must be one of {', '.join(KINDS)}, got {self.model!r}")
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.workers < 0:
            raise ValueError("--epochs and --batch-size must be >= 1, --lr > 0, --workers >= 0")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"--val-fraction must be in [0, 1), got {self.val_fraction}")
        if self.crop_size % 8 or self.crop_size < 32:
            raise ValueError(f"crop size must be a multiple of 8 and >= 32, got {self.crop_size}")
        if not 1.0 <= self.crop_scale <= 4.0:
            raise ValueError(f"--crop-scale must be in [1, 4] (crop side / object bbox side), got {self.crop_scale}")
        if not 0 <= self.refine_iters <= MAX_REFINE_ITERS:
            raise ValueError(f"--refine-iters must be in [0, {MAX_REFINE_ITERS}], got {self.refine_iters}")
        if self.photometric not in data.PHOTOMETRIC:
            raise ValueError(f"--photometric must be one of {', '.join(data.PHOTOMETRIC)}, got {self.photometric!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"--precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"--ema must be in [0, 1) (a per-step decay such as 0.998; 0: off), got {self.ema}")

    def resolved(self) -> "TrainSettings":
        """These settings as the run records them: precision "auto" replaced by what this machine trains with, and
        refine_iters 0 for the models without a refiner (all but DenseFusion)."""
        return replace(self, precision=resolve_precision(self.precision),
                       refine_iters=self.refine_iters if self.model == "densefusion" else 0)

    @staticmethod
    def from_dict(d: dict) -> "TrainSettings":
        names = {f.name for f in fields(TrainSettings)}
        # runs recorded before these settings existed were trained in fp32, without DenseFusion's refiner
        return TrainSettings(**{"precision": "fp32", "refine_iters": 0, **{k: v for k, v in d.items() if k in names}})


def build_model(s: TrainSettings) -> torch.nn.Module:
    """The network of `s.model`, initialised from `s.seed` (channels-last weights for bf16 training)."""
    torch.manual_seed(s.seed)
    if s.model == "pvnet":
        model = PVNet(width=s.width)
    elif s.model == "posediffusion":
        model = PoseDiffusion(width=s.width)
    elif s.model == "densefusion":
        model = DenseFusion(emb=s.width, width=2 * s.width, refine_iters=s.refine_iters)
    elif s.model == "segmentation":
        model = build_segmenter(s.width)
    else:
        raise ValueError(f"unknown model kind {s.model!r}; the kinds are {', '.join(KINDS)}")
    if resolve_precision(s.precision) == "bf16":
        model = model.to(memory_format=torch.channels_last)
    return model


def make_dataset(s: TrainSettings, refs, geom: ObjectGeometry, train: bool) -> data.PoseDataset:
    return data.PoseDataset(refs, geom, size=s.crop_size, n_points=s.n_points, with_vectors=s.model == "pvnet",
                            augment=data.PHOTOMETRIC[s.photometric] if (train and s.augment) else None,
                            full_frame_prob=s.full_frame_prob if (train and s.model in ("pvnet", "segmentation")) else 0.0,
                            seed=s.seed, cache_mb=s.cache_mb,
                            diffusion_draws=N_DRAWS if s.model == "posediffusion" else 0, box_scale=s.crop_scale)


def batch_loss(kind: str, model, batch: dict, precision: str = "fp32"):
    """(scalar loss, {name: float}) of one batch; precision "bf16" runs the forward pass under bfloat16 autocast
    and computes the loss from its outputs in fp32."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        if kind in ("pvnet", "segmentation"):
            seg, vec = model(batch["rgb"])
        elif kind == "posediffusion":
            return diffusion_loss(model, batch)  # casts the denoiser's output to fp32 itself
        else:
            q, t, c, ce = model(batch["rgb"], batch["points_mm"], batch["choose"], with_features=True)
            refined = None
            if model.refiner is not None:  # refines the estimator's (detached) most confident hypothesis
                q1, t1, _ = most_confident(q, t, c)
                refined = model.refine(batch["points_mm"], ce, q1, t1)
    if kind == "segmentation":
        return segmentation_loss(seg.float(), batch)
    if kind == "pvnet":
        return pvnet_loss(seg.float(), vec.float(), batch)
    loss, add_m = densefusion_loss(q.float(), t.float(), c.float(), batch)
    logs = {"add_mm": float(m_to_mm(float(add_m)))}
    if refined is not None:
        loss_r, add_r = refine_loss(refined, batch)
        loss = loss + loss_r
        logs["refined_add_mm"] = float(m_to_mm(float(add_r)))
    return loss, logs


def lr_at(s: TrainSettings, step: int, total: int) -> float:
    """Cosine schedule from lr to lr * lr_final_fraction over `total` steps."""
    f = s.lr_final_fraction + (1 - s.lr_final_fraction) * 0.5 * (1 + math.cos(math.pi * min(step / max(total, 1), 1.0)))
    return s.lr * f


def evaluate(kind: str, model, s: TrainSettings, refs, geom: ObjectGeometry) -> dict:
    """Fraction of frames with ADD(-S) < 0.1 diameter (failed predictions count as wrong) and mean error in mm; for
    a segmentation run segmentation.mean_iou against mask_visib."""
    if kind == "segmentation":
        return mean_iou(model, refs, s.crop_size, s.crop_scale)
    model.eval()
    errs = []
    for ref in refs:
        frame = data.load_frame(ref, need_mask=infer.uses_oracle_mask(kind))
        res = infer.predict_frame(kind, model, ref, frame, geom, s.crop_size, s.n_points, s.seed,
                                   crop_scale=s.crop_scale)
        errs.append(np.inf if res is None else
                    pose_error_mm(res[0], res[1], ref.R, ref.t_mm, geom.model_points_mm, geom.symmetric))
    errs = np.asarray(errs)
    fin = errs[np.isfinite(errs)]
    return {"add01": float(np.mean(errs < 0.1 * geom.diameter_mm)) if len(errs) else float("nan"),
            "add_mean_mm": float(fin.mean()) if len(fin) else float("nan"), "n": int(len(errs)),
            "failed": int(np.sum(~np.isfinite(errs)))}


# ----------------------------------------------------------------------------------------- checkpoints
def geometry_to_dict(g: ObjectGeometry) -> dict:
    return {"obj_id": g.obj_id, "keypoints_mm": torch.from_numpy(g.keypoints_mm),
            "model_points_mm": torch.from_numpy(g.model_points_mm), "diameter_mm": g.diameter_mm, "symmetric": g.symmetric}


def geometry_from_dict(d: dict) -> ObjectGeometry:
    return ObjectGeometry(int(d["obj_id"]), d["keypoints_mm"].numpy(), d["model_points_mm"].numpy(),
                          float(d["diameter_mm"]), bool(d["symmetric"]))


def save_checkpoint(path, s: TrainSettings, model, opt, epoch: int, step: int, geom: ObjectGeometry, history: list,
                    trained=None) -> None:
    """Tensors and plain values only (see module docstring); written atomically. `model` holds the weights every
    reader predicts with; `trained`, when given (an --ema run: `model` is the average), the optimiser's own weights,
    which only --resume reads ("trained_model")."""
    import io
    ck = {"format": CKPT_FORMAT, "settings": asdict(s.resolved()), "epoch": int(epoch), "step": int(step),
          "model": model.state_dict(), "optimizer": opt.state_dict(), "geometry": geometry_to_dict(geom),
          "history": history}
    if trained is not None:
        ck["trained_model"] = trained.state_dict()
    buf = io.BytesIO()
    torch.save(ck, buf)
    bop.write_bytes_atomic(path, buf.getvalue())


def load_checkpoint(path) -> dict:
    """Read a checkpoint without executing code; ValueError saying whether the file is empty, truncated or damaged,
    refused (pickled objects beyond tensors and plain values), or not a posepoison checkpoint of a known model."""
    path = Path(path)
    if path.is_dir():
        path = path / "last.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    redo = "retrain the run or copy the checkpoint again"
    if path.stat().st_size == 0:
        raise ValueError(f"{path} is empty (0 bytes): the checkpoint was never completely written; {redo}")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; a cut-off one has no central directory
        raise ValueError(f"{path} is truncated or damaged, or not a PyTorch checkpoint (no complete zip archive); "
                         f"{redo}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError(f"{path}: refused to load: it holds pickled Python objects other than tensors and plain "
                         "values, which could run code when loaded; use only checkpoints written by train-pose") from None
    except Exception as e:  # zip members cut or corrupted: RuntimeError, EOFError, ... from the zip reader
        raise ValueError(f"{path} is damaged ({type(e).__name__} while reading its zip archive); {redo}") from None
    if not isinstance(ck, dict) or ck.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path} is not a {CKPT_FORMAT} checkpoint; pass a last.pt or best.pt written by train-pose")
    missing = [k for k in ("settings", "model", "geometry", "epoch", "step") if k not in ck]
    kind = ck.get("settings", {}).get("model") if isinstance(ck.get("settings"), dict) else None
    if missing or kind not in KINDS:
        what = f"lacks {', '.join(missing)}" if missing else f"names the model kind {kind!r}"
        raise ValueError(f"{path} {what}; train-pose writes checkpoints of the model kinds {', '.join(KINDS)}: "
                         f"retrain the run")
    return ck


def load_weights(model: torch.nn.Module, state, kind: str, where="checkpoint") -> None:
    """model.load_state_dict(state); ValueError counting the mismatch when the weights belong to another network."""
    own = model.state_dict()
    if not isinstance(state, dict):
        state = {}
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    reshaped = [k for k in own if k in state and (not isinstance(state[k], torch.Tensor) or state[k].shape != own[k].shape)]
    if missing or unexpected or reshaped:
        raise ValueError(f"{where}: its weights do not fit the {kind} network its settings describe ({len(missing)} "
                         f"of {len(own)} tensors missing, {len(unexpected)} unexpected, {len(reshaped)} of another "
                         "shape); the file was altered or mixed with another run's: use the run's own last.pt or "
                         "retrain")
    model.load_state_dict(state)


def model_from_checkpoint(ck: dict, where="checkpoint"):
    """(kind, model in eval mode, settings, geometry) of a loaded checkpoint (`where` names it in errors)."""
    s = TrainSettings.from_dict(ck["settings"])
    model = build_model(s)
    load_weights(model, ck["model"], s.model, where)
    model.eval()
    return s.model, model, s, geometry_from_dict(ck["geometry"])


# ----------------------------------------------------------------------------------------- training
def prepare(s: TrainSettings):
    """(train refs, val refs, geometry): frames indexed from scene_gt.json, one target object required."""
    refs = data.index_frames(s.data, labelled=True)
    obj_ids = sorted({r.obj_id for r in refs})
    if len(obj_ids) != 1:
        raise ValueError(f"one target object per run: the data's gt index 0 holds obj_ids {obj_ids}")
    models_dir = bop.find_models_dir(refs[0].scene_dir)
    geom = object_geometry(models_dir, obj_ids[0], s.n_model_points, cache_dir=Path(s.out) / "cache")
    tr, va = data.split_frames(refs, s.val_fraction, s.seed)
    return tr, va, geom


class _Progress:
    """tqdm bar on a TTY, plain lines otherwise."""

    def __init__(self, total: int, desc: str, enabled: bool):
        self.enabled, self.tty, self.desc, self.total, self.n = enabled, sys.stderr.isatty(), desc, total, 0
        self.bar = None
        if enabled and self.tty:
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=desc, leave=False)

    def update(self, logs: dict) -> None:
        self.n += 1
        if self.bar is not None:
            self.bar.set_postfix({k: f"{v:.4g}" for k, v in logs.items()})
            self.bar.update(1)
        elif self.enabled and (self.n == self.total or self.n % max(self.total // 4, 1) == 0):
            print(f"{self.desc} {self.n}/{self.total} " + " ".join(f"{k}={v:.4g}" for k, v in logs.items()),
                  file=sys.stderr, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def val_score(val: dict) -> float:
    """The validation number best.pt maximises: ADD < 0.1 d for pose runs, mean IoU for segmentation runs."""
    return val["miou"] if "miou" in val else val.get("add01", -1)


def val_summary(v: dict) -> str:
    if "miou" in v:
        return f"mean IoU {v['miou']:.3f} ({v['empty']}/{v['n']} empty)"
    return f"ADD<0.1d {v['add01']:.3f} mean {v['add_mean_mm']:.1f} mm ({v['failed']}/{v['n']} failed)"


RUN_FILES = ("last.pt", "best.pt", "log.jsonl")  # a folder holding any of them holds a run's results


def check_run_folder(out, data_dirs, resume: bool) -> None:
    """ValueError unless `out` can take this run: a folder (or a new path) outside every BOP dataset and --data
    folder, holding no other run unless resuming (a fresh start would replace its checkpoints and extend its log)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a run folder; pass a folder path (created when missing)")
    for d in data_dirs:
        d = Path(d).resolve()
        if out.resolve() == d or d in out.resolve().parents:
            raise ValueError(f"--out {out} lies in the training data {d}; keep runs out of datasets: pass another --out")
    try:
        models = bop.find_models_dir(out)
    except FileNotFoundError:
        models = None
    if models is not None or (out / "scene_gt.json").exists():
        where = models.parent if models is not None else out
        raise ValueError(f"--out {out} lies in the BOP dataset {where}; keep runs out of datasets: pass another --out")
    held = [f for f in RUN_FILES if (out / f).exists()]
    if held and not resume:
        raise ValueError(f"--out {out} already holds a run ({', '.join(held)}); pass --resume to continue it, or "
                         "another --out for a new run")


def ema_decay_at(decay: float, n_averaged: int) -> float:
    """The decay of the update after `n_averaged` earlier ones: min(decay, (1 + n) / (10 + n)), the warm-up of
    TensorFlow's and timm's weight EMA. Without it, at 0.998, the average of a 1,400-step run held 31 % of the
    random initial weights at step 590 (validation ADD 0 % where the trained weights had 80 %) and 6 % at the end;
    with it the average spans about the last n / 9 steps until it reaches `decay`."""
    n = float(n_averaged)
    return min(decay, (1.0 + n) / (10.0 + n))


def weight_average(model, decay: float, ck, where):
    """torch's AveragedModel keeping an exponential moving average of `model`'s weights and BatchNorm statistics
    (per step: avg = d avg + (1 - d) w with d = ema_decay_at(decay, updates so far); the first update copies), or
    None at decay 0. Resumed from a checkpoint `ck`, it starts from the average saved there. Why: the average of the
    last steps' weights is a flatter solution than the last step's, which is what weight averaging buys on data
    unlike the training set (SWA, SWAD); README "Pose models" says what it measured."""
    if decay <= 0:
        return None
    from torch.optim.swa_utils import AveragedModel

    @torch.no_grad()
    def ema_update(avg_params, params, n_averaged):
        w = 1.0 - ema_decay_at(decay, int(n_averaged))
        if torch.is_floating_point(avg_params[0]):
            torch._foreach_lerp_(avg_params, params, w)
        else:  # BatchNorm's integer batch counters
            for a, p in zip(avg_params, params):
                a.copy_(a * (1.0 - w) + p * w)

    average = AveragedModel(model, multi_avg_fn=ema_update, use_buffers=True)
    if ck is not None and "trained_model" in ck:  # without it (a fine-tuning start) the first update copies
        load_weights(average.module, ck["model"], TrainSettings.from_dict(ck["settings"]).model, where)
        average.n_averaged.fill_(max(int(ck["step"]), 1))  # not 0: the next update averages, not copies
    return average


def train(s: TrainSettings, resume: bool = False, progress: bool = True, log=print) -> list:
    """Train (or resume) a run in s.out; returns the per-epoch history. A fresh run (resume=False) refuses a folder
    that holds another run's files (see check_run_folder)."""
    s.validate()
    s = s.resolved()
    out = Path(s.out)
    check_run_folder(out, s.data, resume)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # read-only or missing parent: say so instead of a traceback
        raise ValueError(f"--out {out} cannot be created ({e.strerror}); choose a writable folder") from None
    ck = load_checkpoint(out / "last.pt") if resume and (out / "last.pt").exists() else None
    if ck is not None:  # the checkpoint's settings (precision, refiner, ...) decide the network
        old = TrainSettings.from_dict(ck["settings"])
        if old.model != s.model:
            raise ValueError(f"{out}/last.pt is a {old.model} run, not {s.model}")
        s = TrainSettings.from_dict({**ck["settings"], "epochs": s.epochs, "workers": s.workers, "out": s.out})
    model = build_model(s)
    opt = torch.optim.Adam(model.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    start_epoch, step, history = 0, 0, []
    if ck is not None:
        load_weights(model, ck.get("trained_model", ck["model"]), s.model, out / "last.pt")
        opt.load_state_dict(ck["optimizer"])
        start_epoch, step, history = int(ck["epoch"]), int(ck["step"]), list(ck["history"])
        log(f"resumed {out}/last.pt after epoch {start_epoch}")
    average = weight_average(model, s.ema, ck, out / "last.pt")
    scored = model if average is None else average.module  # what validation, best.pt and prediction use
    tr, va, geom = prepare(s)
    bop.write_json_atomic(out / "settings.json", {**asdict(s), "n_train": len(tr), "n_val": len(va),
                                                   "obj_id": geom.obj_id})
    ds = make_dataset(s, tr, geom, train=True)
    sampler = data.EpochSampler(len(ds), s.seed)
    loader = DataLoader(ds, batch_size=s.batch_size, sampler=sampler, num_workers=s.workers, drop_last=len(ds) > s.batch_size,
                        persistent_workers=s.workers > 0, prefetch_factor=4 if s.workers > 0 else None)
    steps_per_epoch = len(loader)
    total = steps_per_epoch * s.epochs
    best = max([val_score(h["val"]) for h in history if "val" in h] + [-1])
    for epoch in range(start_epoch, s.epochs):
        sampler.set_epoch(epoch)
        model.train()
        bar = _Progress(steps_per_epoch, f"epoch {epoch + 1}/{s.epochs}", progress)
        sums, t0, t_data = {}, time.perf_counter(), 0.0
        t_last = time.perf_counter()
        for batch in loader:
            t_data += time.perf_counter() - t_last
            for g in opt.param_groups:
                g["lr"] = lr_at(s, step, total)
            loss, logs = batch_loss(s.model, model, batch, s.precision)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if average is not None:
                average.update_parameters(model)
            step += 1
            logs = {"loss": float(loss.detach()), **logs}
            for k, v in logs.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.update(logs)
            t_last = time.perf_counter()
        bar.close()
        rec = {"epoch": epoch + 1, "step": step, "lr": lr_at(s, step, total),
               **{k: v / max(steps_per_epoch, 1) for k, v in sums.items()},
               "time_s": time.perf_counter() - t0, "data_wait_s": t_data}
        if va:
            rec["val"] = evaluate(s.model, scored, s, va, geom)
        history.append(rec)
        trained = None if average is None else model
        save_checkpoint(out / "last.pt", s, scored, opt, epoch + 1, step, geom, history, trained)
        if va and val_score(rec["val"]) > best:
            best = val_score(rec["val"])
            save_checkpoint(out / "best.pt", s, scored, opt, epoch + 1, step, geom, history, trained)
        with open(out / "log.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        v = rec.get("val")
        log(f"epoch {epoch + 1}/{s.epochs} loss {rec['loss']:.4f} lr {rec['lr']:.2e} {rec['time_s']:.1f}s"
            + (f" | val {val_summary(v)}" if v else ""))
    return history


def train_pose(model: str, data_dirs, out, epochs: int, *, resume: bool = False, threads: int = 0,
               progress: bool = True, log=print, **settings) -> list:
    """Train (or, with resume=True, continue) a `model` run (a KINDS name) on the BOP split or scene folders
    `data_dirs` (one path or a list) into the run folder `out` for `epochs` epochs, as train-pose does; returns the
    per-epoch history (also in out/log.jsonl; checkpoints out/last.pt and out/best.pt).

    settings: TrainSettings fields, e.g. batch_size=8, lr (default per model, DEFAULT_LR), seed=0, workers=2 (loader
    processes), crop_size=128 (px), crop_scale, width=32, n_points=500, augment=True, precision="auto". threads:
    torch CPU threads (0: torch's default). ValueError, FileNotFoundError or KeyError naming the fix."""
    data_dirs = [data_dirs] if isinstance(data_dirs, (str, Path)) else list(data_dirs)
    allowed = [f.name for f in fields(TrainSettings) if f.name not in ("model", "data", "out", "epochs")]
    unknown = sorted(set(settings) - set(allowed))
    if unknown:
        raise TypeError(f"train_pose: unknown setting(s) {', '.join(unknown)}; choose from the TrainSettings fields "
                        f"{', '.join(allowed)}")
    for d in data_dirs:
        if not Path(d).exists():
            raise FileNotFoundError(f"--data {d} does not exist")
    if resume and not (Path(out) / "last.pt").exists():
        raise FileNotFoundError(f"--resume: {out}/last.pt does not exist")
    if threads > 0:
        torch.set_num_threads(threads)
    lr = settings.pop("lr", None)
    s = TrainSettings(model=model, data=[str(d) for d in data_dirs], out=str(out), epochs=epochs,
                      lr=DEFAULT_LR.get(model, TrainSettings.lr) if lr is None else lr, **settings)
    s.validate()
    return train(s, resume=resume, progress=progress, log=log)
