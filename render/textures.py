"""Procedural scenery textures (pure numpy): value noise, wood, tiles, fabric and flat colours, as linear RGB.

Every function takes an explicit Generator and a size, and returns (S,S,3) float32 linear RGB in [0, 1].
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from posepoison.core.colour import srgb_decode

KINDS = ("noise", "wood", "tiles", "fabric", "flat")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr", ".hdr", ".tif", ".tiff")


def value_noise(rng, size: int, octaves: int = 5, base_cells: int = 4) -> np.ndarray:
    """(S,S) fractal value noise in [0, 1], periodic (tiles seamlessly)."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = base_cells * 2 ** o
        g = rng.random((cells, cells)).astype(np.float32)
        big = cv2.resize(np.tile(g, (3, 3)), (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)[size:2 * size, size:2 * size]
        out += amp * big
        total += amp
        amp *= 0.5
    out /= total
    return np.clip((out - out.min()) / max(float(out.max() - out.min()), 1e-6), 0, 1)


def _palette(rng, base_srgb, jitter=0.12):
    c = np.clip(np.asarray(base_srgb) + rng.uniform(-jitter, jitter, 3), 0.02, 0.98)
    return srgb_decode(c)


def tex_noise(rng, size):
    n = value_noise(rng, size)[..., None]
    a, b = _palette(rng, rng.uniform(0.1, 0.9, 3), 0.0), _palette(rng, rng.uniform(0.1, 0.9, 3), 0.0)
    return a * (1 - n) + b * n


def tex_wood(rng, size):
    y, x = np.mgrid[0:size, 0:size] / size
    warp = value_noise(rng, size, octaves=4, base_cells=2)
    freq = rng.uniform(8, 20)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (freq * (y + 0.15 * warp) + 0.3 * value_noise(rng, size, 3, 8)))
    grain = value_noise(rng, size, octaves=3, base_cells=16)
    t = (0.7 * rings + 0.3 * grain)[..., None]
    light = _palette(rng, (0.72, 0.52, 0.32), 0.1)
    dark = _palette(rng, (0.42, 0.26, 0.14), 0.08)
    return dark * (1 - t) + light * t


def tex_tiles(rng, size):
    n = int(rng.integers(3, 9))
    y, x = np.mgrid[0:size, 0:size] * n / size
    grout = (np.minimum(x % 1, y % 1) < rng.uniform(0.03, 0.08))[..., None]
    base = _palette(rng, rng.uniform(0.3, 0.95, 3), 0.0)
    ij = (np.floor(y).astype(int) * n + np.floor(x).astype(int))
    jit = rng.uniform(0.85, 1.1, n * n)[ij][..., None]
    tile = base * jit * (0.9 + 0.1 * value_noise(rng, size)[..., None])
    return np.where(grout, _palette(rng, (0.6, 0.6, 0.58), 0.1), tile)


def tex_fabric(rng, size):
    y, x = np.mgrid[0:size, 0:size] / size
    f = rng.integers(40, 120)
    warp = 0.5 + 0.5 * np.sin(2 * np.pi * f * x)
    weft = 0.5 + 0.5 * np.sin(2 * np.pi * f * y)
    check = ((np.floor(x * f) + np.floor(y * f)) % 2)[..., None]
    t = (0.5 * (check * warp[..., None] + (1 - check) * weft[..., None]) + 0.5 * value_noise(rng, size, 3, 16)[..., None])
    a = _palette(rng, rng.uniform(0.1, 0.8, 3), 0.0)
    return a * (0.6 + 0.5 * t)


def tex_flat(rng, size):
    return np.broadcast_to(_palette(rng, rng.uniform(0.05, 0.95, 3), 0.0), (size, size, 3)).copy()


_MAKERS = {"noise": tex_noise, "wood": tex_wood, "tiles": tex_tiles, "fabric": tex_fabric, "flat": tex_flat}


def procedural_texture(rng, kind: str, size: int = 256) -> np.ndarray:
    """(size, size, 3) float32 linear RGB of one procedural kind."""
    if kind not in _MAKERS:
        raise ValueError(f"unknown texture kind {kind!r}; choose from {', '.join(KINDS)}")
    return np.clip(_MAKERS[kind](rng, size), 0, 1).astype(np.float32)


def files_below(folder) -> list[Path]:
    """Every file under folder, following symbolic links to folders (Path.rglob does not); a folder reached twice
    (a cyclic link, two links to one folder) is walked once."""
    seen, out = set(), []
    for root, dirs, files in os.walk(folder, followlinks=True):
        real = os.path.realpath(root)
        if real in seen:
            dirs[:] = []
            continue
        seen.add(real)
        dirs.sort()
        out += [Path(root) / f for f in files]
    return out


def list_images(folder) -> list[Path]:
    """Image files (PNG/JPEG/EXR/...) under a folder, sorted; raises naming the folder if there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"texture folder {folder} does not exist")
    files = sorted(p for p in files_below(folder) if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ValueError(f"texture folder {folder} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def load_texture(path, size: int = 256) -> np.ndarray:
    """A user image as (size, size, 3) float32 linear RGB (8-bit images decoded from sRGB)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if img is None:
        raise ValueError(f"texture {path} could not be read")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3][..., ::-1]
    lin = srgb_decode(img / 255.0) if img.dtype == np.uint8 else (
        srgb_decode(img / 65535.0) if img.dtype == np.uint16 else img.astype(np.float64))
    return np.clip(cv2.resize(lin.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA), 0, None)
