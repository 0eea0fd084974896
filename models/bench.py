"""Throughput of the pose networks: `python -m posepoison.models.bench --data DIR [DIR ...]`.

Prints, per model at the default settings (128 x 128 crops, width 32, batch 8): data loading samples/s (DataLoader
with workers, no compute), training compute samples/s (forward+backward+step on a cached batch), end-to-end training
samples/s, and inference samples/s (network forward only, and the full per-frame predict path incl. RANSAC + PnP).
"""
from __future__ import annotations

import argparse
import itertools
import tempfile
import time

import torch
from torch.utils.data import DataLoader

from . import MODELS, data, infer
from .train import PRECISIONS, TrainSettings, batch_loss, build_model, make_dataset, prepare


def _rate(n: int, dt: float) -> float:
    return n / max(dt, 1e-9)


def bench_model(kind: str, data_dirs, batch_size: int, steps: int, workers: int, crop: int, width: int,
                precision: str = "auto") -> dict:
    """Samples/s of loading, training compute, end-to-end training, and inference for one model kind."""
    with tempfile.TemporaryDirectory() as tmp:
        s = TrainSettings(model=kind, data=list(data_dirs), out=tmp, batch_size=batch_size, workers=workers,
                          crop_size=crop, width=width, val_fraction=0.0, precision=precision).resolved()
        tr, _, geom = prepare(s)
        ds = make_dataset(s, tr, geom, train=True)
        sampler = data.EpochSampler(len(ds), 0)
        loader = DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=workers,
                            persistent_workers=workers > 0, drop_last=True)
        n_b = min(steps, len(loader))
        t0 = time.perf_counter()
        batches = list(itertools.islice(iter(loader), n_b))  # first epoch: decode from disk
        t_load = time.perf_counter() - t0
        model = build_model(s)
        opt = torch.optim.Adam(model.parameters(), 1e-3)
        model.train()
        batch_loss(kind, model, batches[0], s.precision)[0].backward()  # warm-up
        t0 = time.perf_counter()
        for b in batches:
            loss, _ = batch_loss(kind, model, b, s.precision)
            opt.zero_grad()
            loss.backward()
            opt.step()
        t_comp = time.perf_counter() - t0
        sampler.set_epoch(1)
        t0, n = time.perf_counter(), 0
        for b in itertools.islice(iter(loader), n_b):  # end to end (workers prefetch while computing)
            loss, _ = batch_loss(kind, model, b, s.precision)
            opt.zero_grad()
            loss.backward()
            opt.step()
            n += len(b["rgb"])
        t_e2e = time.perf_counter() - t0
        model.eval()
        with torch.no_grad():
            t0 = time.perf_counter()
            for b in batches:
                model(b["rgb"]) if kind != "densefusion" else model(b["rgb"], b["points_mm"], b["choose"])
            t_fwd = time.perf_counter() - t0
        refs = tr[:min(len(tr), 2 * batch_size)]
        frames = [data.load_frame(r, need_mask=infer.uses_oracle_mask(kind)) for r in refs]
        t0 = time.perf_counter()
        for r, f in zip(refs, frames):
            infer.predict_frame(kind, model, r, f, geom, crop, s.n_points, 0)
        t_pred = time.perf_counter() - t0
    ns = n_b * batch_size
    return {"model": kind, "precision": s.precision, "load_sps": _rate(ns, t_load), "train_compute_sps": _rate(ns, t_comp),
            "train_e2e_sps": _rate(n, t_e2e), "infer_forward_sps": _rate(ns, t_fwd),
            "infer_full_sps": _rate(len(refs), t_pred)}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m posepoison.models.bench", description=__doc__.splitlines()[0])
    p.add_argument("--data", nargs="+", required=True, help="BOP split/scene folders to load from")
    p.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--crop-size", type=int, default=128)
    p.add_argument("--width", type=int, default=32)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--precision", nargs="+", default=["auto"], choices=PRECISIONS,
                   help="training precisions to measure (each model is measured once per precision)")
    a = p.parse_args(argv)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    print(f"torch threads {torch.get_num_threads()}, workers {a.workers}, batch {a.batch_size}, crop {a.crop_size}, width {a.width}")
    print(f"{'model':12s} {'precision':>9s} {'load/s':>8s} {'train-compute/s':>16s} {'train-e2e/s':>12s} {'fwd/s':>8s} {'predict/s':>10s}")
    for kind, prec in itertools.product(a.models, a.precision):
        r = bench_model(kind, a.data, a.batch_size, a.steps, a.workers, a.crop_size, a.width, prec)
        print(f"{kind:12s} {r['precision']:>9s} {r['load_sps']:8.1f} {r['train_compute_sps']:16.1f} {r['train_e2e_sps']:12.1f} "
              f"{r['infer_forward_sps']:8.1f} {r['infer_full_sps']:10.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
