"""Per-object geometry shared by the models: surface samples, farthest-point keypoints, PVNet vector fields.

Everything is in the model frame in mm. `ObjectGeometry` is computed once per (models dir, obj_id) and cached in
memory and, when a cache folder is given, as small .npy files (so a run and its predictions use the same keypoints).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posepoison.core import bop

N_FPS = 8  # PVNet's 8 farthest-point keypoints; the centre is appended as the 9th


def sample_surface_points(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n,3) area-weighted uniform samples on a triangle mesh ((V,3) vertices, (F,3) faces), in the vertices' unit."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if len(area) == 0 or area.sum() <= 0:  # point cloud without faces: sample the vertices
        return np.asarray(vertices, dtype=np.float64)[rng.integers(0, len(vertices), size=n)]
    f = rng.choice(len(area), size=n, p=area / area.sum())
    s, r2 = np.sqrt(rng.random(n)), rng.random(n)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, tri[f])


def farthest_point_sampling(points: np.ndarray, k: int, start: np.ndarray) -> np.ndarray:
    """(k,3) points chosen greedily from (N,3), each farthest from `start` (3,) and those already chosen (PVNet)."""
    points = np.asarray(points, dtype=np.float64)
    d = np.linalg.norm(points - start, axis=1)
    out = []
    for _ in range(k):
        i = int(d.argmax())
        out.append(points[i])
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return np.stack(out)


@dataclass(frozen=True)
class ObjectGeometry:
    obj_id: int
    keypoints_mm: np.ndarray      # (9,3): 8 FPS keypoints, then the 3D bounding-box centre
    model_points_mm: np.ndarray   # (M,3) fixed surface samples (loss and ADD)
    diameter_mm: float
    symmetric: bool               # models_info has symmetries_continuous or symmetries_discrete


_MEMO: dict = {}


def is_symmetric(info: dict) -> bool:
    """True when a models_info.json entry declares any continuous or discrete symmetry."""
    return bool(info.get("symmetries_continuous")) or bool(info.get("symmetries_discrete"))


def object_geometry(models_dir, obj_id: int, n_model_points: int = 500, cache_dir=None) -> ObjectGeometry:
    """Keypoints and model points of one object, computed once (seeded by obj_id) and cached."""
    models_dir = Path(models_dir).resolve()
    key = (str(models_dir), int(obj_id), int(n_model_points))
    if key in _MEMO:
        return _MEMO[key]
    info = bop.read_models_info(models_dir)
    if obj_id not in info:
        raise KeyError(f"{models_dir}/models_info.json has no entry for obj_id {obj_id}")
    kp_file = mp_file = None
    if cache_dir is not None:
        cache_dir = Path(cache_dir)
        kp_file = cache_dir / f"keypoints_obj_{obj_id:06d}.npy"
        mp_file = cache_dir / f"model_points_obj_{obj_id:06d}_{n_model_points}.npy"
    if kp_file is not None and kp_file.exists() and mp_file.exists():
        kp, mp = np.load(kp_file), np.load(mp_file)
    else:
        v, f, _ = bop.read_model(models_dir, obj_id)
        rng = np.random.default_rng([20240607, int(obj_id)])
        dense = sample_surface_points(v, f, 20_000, rng)
        centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
        kp = np.concatenate([farthest_point_sampling(dense, N_FPS, centre), centre[None]], axis=0)
        mp = sample_surface_points(v, f, n_model_points, rng)
        if kp_file is not None:
            cache_dir.mkdir(parents=True, exist_ok=True)
            bop.write_bytes_atomic(kp_file, _npy_bytes(kp))
            bop.write_bytes_atomic(mp_file, _npy_bytes(mp))
    g = ObjectGeometry(int(obj_id), kp, mp, float(info[obj_id]["diameter"]), is_symmetric(info[obj_id]))
    _MEMO[key] = g
    return g


def _npy_bytes(a: np.ndarray) -> bytes:
    import io
    buf = io.BytesIO()
    np.save(buf, np.asarray(a, dtype=np.float64))
    return buf.getvalue()


def vector_field(kp2d: np.ndarray, height: int, width: int) -> np.ndarray:
    """(2K,H,W) float32 unit vectors from every pixel centre to each of K (K,2) 2D keypoints, (x, y) per keypoint."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    d = np.asarray(kp2d, dtype=np.float32)[:, :, None, None] - np.stack([u, v])[None]  # (K,2,H,W)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)
    return d.reshape(-1, height, width)
