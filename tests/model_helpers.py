"""Shared by the pose-network tests: a tiny training configuration and one batch of a synthetic BOP dataset."""
from __future__ import annotations

from torch.utils.data import DataLoader

from posepoison.models import data, keypoints, train as T


def settings(dataset, tmp_path, model, **kw):
    """TrainSettings of a tiny run on dataset/train (64 px crops, width 8, 100 points), writing under tmp_path."""
    base = dict(model=model, data=[str(dataset / "train")], out=str(tmp_path / "run"), epochs=2, batch_size=8,
                workers=0, crop_size=64, width=8, n_points=100, val_fraction=0.25, augment=True)
    return T.TrainSettings(**{**base, **kw})


def batch(s, dataset, n=16):
    """(one batch of the first n frames, not augmented; their FrameRefs; the object geometry)."""
    refs = data.index_frames(s.data)
    geom = keypoints.object_geometry(dataset / "models", refs[0].obj_id, s.n_model_points)
    return next(iter(DataLoader(T.make_dataset(s, refs[:n], geom, train=False), batch_size=n))), refs[:n], geom


def add_over_diameter(R, t, b):
    """(B,) ADD of poses R (B,3,3), t (B,3) mm against the batch's labels, as a share of the object's diameter."""
    mp = b["model_points_mm"].double()
    pred = mp @ R.double().transpose(1, 2) + t.double()[:, None]
    gt = mp @ b["R"].double().transpose(1, 2) + b["t_mm"].double()[:, None]
    return ((pred - gt).norm(dim=-1).mean(-1) / b["diameter_mm"].double()).numpy()
