"""The built-in distractor set: procedural household clutter for `--distractor-dir builtin`.

Twenty-four closed meshes built from render/procedural_mesh.py's building blocks, in millimetres with per-vertex sRGB
colours, each resting on z = 0 and centred in x, y, their largest extent between SIZE_RANGE_MM:

    box_*     bevelled boxes (dice to cereal box), a coloured label patch
    can_*     cans with rolled rims, label band and metal ends
    cup_*     open cups (a wall swept up, over the rim and down to the inner floor), with or without a handle
    bottle_*  bottles with shoulder, neck and cap
    ball_*    spheres and ellipsoids, two-tone or spotted
    cone_*    cones with a rounded tip, striped
    ring_*    tori (tape rolls, rings)
    toy_*     blobby toys: noise-displaced ellipsoid bodies with a head

The set is a pure function of VERSION and SEED (one numpy Generator per mesh, coordinates rounded before writing),
so every machine writes the same bytes. `builtin_dir()` writes it once into <cache>/VERSION/ (POSEPOISON_CACHE or
~/.cache/posepoison): generated in a hidden sibling folder and renamed into place, so a worker sees the folder
complete or not at all and concurrent workers never mix their files. From there it is an ordinary distractor folder.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from posepoison.core.bop import process_umask
from .cache import cache_root
from .procedural_mesh import (Shell, ellipsoid, merge, rot, rounded_ply_bytes, smoothstep, sweep, tube,
                              vertex_normals)

BUILTIN = "builtin"          # the --distractor-dir value that names this set
VERSION = "clutter-v1"       # bump when a mesh changes: it names the cache folder
SEED = 20261215
SIZE_RANGE_MM = (20.0, 200.0)

# household colours (sRGB): packaging, plastics, metals, ceramics
PALETTE = np.array([[200, 40, 36], [230, 120, 30], [240, 200, 60], [60, 140, 70], [40, 90, 170], [120, 60, 150],
                    [235, 232, 225], [40, 40, 44], [150, 110, 70], [200, 170, 130], [90, 160, 200], [220, 120, 150],
                    [110, 120, 60], [180, 180, 185], [20, 60, 110], [250, 245, 235]], float)
METAL = np.array([176, 178, 184.0])


# ----------------------------------------------------------------------------------------- shapes (mm, z up)
def _superellipse(n_around: int, exponent: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit superellipse (cos, sin)-like coordinates (N,), (N,): a circle at exponent 2, a rounded square above."""
    t = 2 * np.pi * np.arange(n_around) / n_around
    if exponent != 2.0:  # spaced evenly along the curve: the angle parameter crowds a squarish one into its corners
        dense = 2 * np.pi * np.arange(64 * n_around + 1) / (64 * n_around)
        x, y = _superellipse_at(dense, exponent)
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
        t = np.interp(np.arange(n_around) / n_around * arc[-1], arc, dense)
    return _superellipse_at(t, exponent)


def _superellipse_at(t: np.ndarray, exponent: float) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(t), np.sin(t)
    e = 2.0 / exponent
    return np.sign(c) * np.abs(c) ** e, np.sign(s) * np.abs(s) ** e


def _revolve(half_x, half_y, z, exponent: float = 2.0, n_around: int = 48, cap_rings: int = 6) -> Shell:
    """Closed shell through rings of half sizes (K,), (K,) at heights z (K,), capped flat at the first and last z.

    Each cap gets `cap_rings` concentric rings, so it is made of small triangles rather than long slivers."""
    fr = np.arange(1, cap_rings + 1) / (cap_rings + 1)
    half_x = np.concatenate([half_x[0] * fr, half_x, half_x[-1] * fr[::-1]])
    half_y = np.concatenate([half_y[0] * fr, half_y, half_y[-1] * fr[::-1]])
    z = np.concatenate([np.full(cap_rings, z[0]), z, np.full(cap_rings, z[-1])])
    cx, sy = _superellipse(n_around, exponent)
    rings = np.stack([np.outer(half_x, cx), np.outer(half_y, sy), np.repeat(np.asarray(z, float)[:, None],
                                                                             n_around, 1)], -1)
    return tube(rings, np.array([0, 0, z[0]], float), np.array([0, 0, z[-1]], float))


def _rounded_profile(height: float, bevel: float, steps: int = 4, rings_side: int = 6):
    """(inset (K,), z (K,)) of a side wall with quarter-circle bevels of radius `bevel` at bottom and top."""
    a = np.linspace(0, np.pi / 2, steps + 1)
    bot_z, bot_in = bevel * (1 - np.sin(a)), bevel * (1 - np.cos(a))[::-1]
    bot_z = bot_z[::-1]
    side = np.linspace(bevel, height - bevel, rings_side)[1:-1]
    z = np.concatenate([bot_z, side, height - bot_z[::-1]])
    inset = np.concatenate([bot_in, np.zeros(len(side)), bot_in[::-1]])
    return inset, z


def _box(rng, size) -> Shell:
    dims = size * np.array([1.0, rng.uniform(0.35, 1.0), rng.uniform(0.3, 1.0)])
    dims = rng.permutation(dims)
    bevel = min(dims) * rng.uniform(0.06, 0.18)
    inset, z = _rounded_profile(dims[2], bevel, rings_side=max(6, int(dims[2] / 6)))
    return _revolve(dims[0] / 2 - inset, dims[1] / 2 - inset, z, exponent=10.0, n_around=64)


def _can(rng, size) -> Shell:
    h = size
    r = h * rng.uniform(0.22, 0.42)
    rim = 0.035 * h
    inset, z = _rounded_profile(h, rim, rings_side=max(12, int(h / 6)))
    bulge = 0.02 * r * smoothstep(0.1 * h, 0.2 * h, z) * smoothstep(0.9 * h, 0.8 * h, z)
    rr = r - inset - 0.03 * r * ((z > rim) & (z < 1.6 * rim) | (z > h - 1.6 * rim) & (z < h - rim)) + bulge
    return _revolve(rr, rr, z, n_around=48)


def _cup(rng, size) -> Shell:
    """Open cup: one closed shell up the outside, over the rim, down the inside to the inner floor; optional handle."""
    h = size * rng.uniform(0.7, 1.0)
    r_top = h * rng.uniform(0.35, 0.55)
    r_bot = r_top * rng.uniform(0.7, 1.0)
    wall = max(2.5, 0.05 * r_top)
    floor = 2.0 * wall
    t_out = np.linspace(0, 1, 14)
    r_out = r_bot + (r_top - r_bot) * t_out
    z_out = h * t_out
    lip = np.linspace(0, np.pi, 7)[1:-1]
    r_lip = r_top - wall / 2 + wall / 2 * np.cos(lip)
    z_lip = h + wall / 2 * np.sin(lip)
    t_in = np.linspace(1, 0, 12)
    r_in = r_bot - wall + (r_top - r_bot) * t_in
    z_in = floor + (h - floor) * t_in
    r = np.concatenate([[r_bot * 0.96], r_out, r_lip, r_in, [0.5 * (r_bot - wall)]])
    z = np.concatenate([[0.0], z_out, z_lip, z_in, [floor]])
    body = _revolve(r, r, z, n_around=48)
    if rng.uniform() < 0.35:
        return body
    # handle: an elliptical section swept along a half ellipse in the x-z plane, ends sunk into the wall
    zt, zb = 0.8 * h, 0.3 * h
    reach = 0.45 * r_top
    t = np.linspace(np.pi / 2, -np.pi / 2, 30)
    zc = zb + (zt - zb) * (np.sin(t) + 1) / 2
    wall_x = r_bot + (r_top - r_bot) * zc / h
    x = wall_x - wall / 2 + (reach + wall / 2) * np.cos(t)
    P = np.stack([x, np.zeros_like(x), zc], -1)
    T = np.gradient(P, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    B = np.tile([0.0, 1.0, 0.0], (len(P), 1))
    Nn = np.cross(B, T)
    grow = smoothstep(wall_x - wall / 2, wall_x + 2 * wall, x)
    thick = 0.42 * wall + (max(0.42 * wall, 0.06 * h) - 0.42 * wall) * grow
    handle = sweep(P, Nn, B, thick, thick * 1.6, 20)
    return merge([body, handle])


def _bottle(rng, size) -> Shell:
    h = size
    r = h * rng.uniform(0.14, 0.22)
    r_neck = r * rng.uniform(0.3, 0.45)
    z_sh, z_neck = h * rng.uniform(0.55, 0.7), h * rng.uniform(0.8, 0.86)
    inset, zb = _rounded_profile(z_sh, 0.08 * r, rings_side=max(8, int(z_sh / 6)))
    body_r = r - inset[: len(inset) - 5]
    body_z = zb[: len(zb) - 5]
    a = np.linspace(0, np.pi / 2, 8)
    sh_r = r_neck + (r - r_neck) * np.cos(a)
    sh_z = z_sh + (z_neck - z_sh) * np.sin(a)
    cap_r = np.array([r_neck, r_neck * 1.12, r_neck * 1.12, r_neck * 1.05, r_neck * 0.8])
    cap_z = np.array([h * 0.9, h * 0.905, h * 0.985, h, h])
    rr = np.concatenate([body_r, sh_r, cap_r])
    zz = np.concatenate([body_z, sh_z, cap_z])
    return _revolve(rr, rr, zz, n_around=40)


def _ball(rng, size) -> Shell:
    semi = size / 2 * np.array([1.0, rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0)])
    s = ellipsoid([0, 0, 0], semi, None, 40, 20)
    s.v[:, 2] -= s.v[:, 2].min()
    return s


def _cone(rng, size) -> Shell:
    h = size
    r = h * rng.uniform(0.25, 0.45)
    tip = 0.08 * r
    t = np.linspace(0, 1, 16)
    foot = 0.6  # a small foot bevel instead of a knife edge at the base
    rr = np.concatenate([[r * 0.97], r + (tip - r) * t, [tip * 0.5]])
    zz = np.concatenate([[0.0], foot + (h - tip - foot) * t, [h]])
    return _revolve(rr, rr, zz, n_around=48)


def _torus(major: float, minor_x: float, minor_z: float, n_major: int = 56, n_minor: int = 20) -> Shell:
    """Closed torus about z through the origin plane (a tube swept around a circle, periodic both ways)."""
    u = 2 * np.pi * np.arange(n_major) / n_major
    w = 2 * np.pi * np.arange(n_minor) / n_minor
    U, W = np.meshgrid(u, w, indexing="ij")
    rad = major + minor_x * np.cos(W)
    v = np.stack([rad * np.cos(U), rad * np.sin(U), minor_z * np.sin(W)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a = i * n_minor + j
    b = ((i + 1) % n_major) * n_minor + j
    c = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
    d = i * n_minor + (j + 1) % n_minor
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return _wind_outward(Shell(v, f.astype(np.int64)))


def _wind_outward(s: Shell) -> Shell:
    """Wind a closed shell outward (positive signed volume)."""
    a, b, c = s.v[s.f[:, 0]], s.v[s.f[:, 1]], s.v[s.f[:, 2]]
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        s.f = s.f[:, [0, 2, 1]]
    return s


def _ring(rng, size) -> Shell:
    minor = size / 2 * rng.uniform(0.12, 0.3)
    major = size / 2 - minor
    s = _torus(major, minor, minor * rng.uniform(0.8, 2.2))
    s.v[:, 2] -= s.v[:, 2].min()
    return s


def _blob(rng, centre, semi, amp: float) -> Shell:
    """Ellipsoid whose surface is pushed in and out along its radius by smooth random waves (relative `amp`)."""
    s = ellipsoid([0, 0, 0], semi, rot("z", rng.uniform(0, 360)), 40, 20)
    d = s.v / np.asarray(semi, float)
    bump = np.zeros(len(d))
    for _ in range(5):
        k = rng.normal(size=3) * rng.uniform(1.5, 3.5)
        bump += np.sin(d @ k + rng.uniform(0, 2 * np.pi)) / 5
    s.v = s.v * (1 + amp * bump)[:, None] + np.asarray(centre, float)
    return s


def _toy(rng, size) -> Shell:
    body = size / 2 * np.array([rng.uniform(0.5, 0.8), rng.uniform(0.45, 0.7), 1.0])
    head_r = body[0] * rng.uniform(0.6, 0.9)
    parts = [_blob(rng, [0, 0, body[2]], body, 0.12),
             _blob(rng, [0, 0, 2 * body[2] + 0.55 * head_r], [head_r, head_r * 0.95, head_r * 0.9], 0.08)]
    for sx in (-1, 1):  # ears or arms
        parts.append(ellipsoid([sx * head_r * 0.7, 0, 2 * body[2] + 1.2 * head_r], [head_r * 0.3] * 3, None, 20, 10))
    m = merge(parts)
    m.v[:, 2] -= m.v[:, 2].min()
    return m


# ----------------------------------------------------------------------------------------- colours
def _colour(rng) -> np.ndarray:
    return PALETTE[rng.integers(len(PALETTE))] * rng.uniform(0.8, 1.1, 3)


def _band(z, lo, hi, soft=1.0):
    return smoothstep(lo - soft, lo + soft, z) * (1 - smoothstep(hi - soft, hi + soft, z))


def _paint(kind: str, rng, v: np.ndarray) -> np.ndarray:
    """(N,3) uint8 vertex colours for a mesh of `kind` (N,3 vertices, mm): a base colour and patches."""
    base, accent = _colour(rng), _colour(rng)
    z = v[:, 2]
    h = z.max()
    r = np.hypot(v[:, 0], v[:, 1])
    col = np.tile(base, (len(v), 1))
    if kind == "box":  # a label patch on one face and a stripe around
        d = rng.normal(size=3)
        d[2] = 0
        d /= np.linalg.norm(d)
        patch = smoothstep(0.35, 0.6, (v @ d) / np.abs(v @ d).max()) * _band(z, 0.25 * h, 0.75 * h, 0.02 * h)
        stripe = _band(z, 0.85 * h, 0.92 * h, 0.01 * h)
        w = np.maximum(patch, stripe)[:, None]
        col = col * (1 - w) + accent * w
    elif kind == "can":  # metal ends, label band, a thin second-colour line
        label = _band(z, 0.08 * h, 0.92 * h, 0.005 * h)[:, None]
        col = METAL * (1 - label) + col * label
        line = _band(z, 0.55 * h, 0.62 * h, 0.01 * h)[:, None]
        col = col * (1 - line) + accent * line
    elif kind == "cup":  # a darker inside, a rim band
        inner = (r < r[z < 0.95 * h].max() * 0.92) & (z > 0.05 * h)
        col = np.where(inner[:, None], col * 0.8, col)
        rim = _band(z, 0.86 * h, 1.2 * h, 0.01 * h)[:, None]
        col = col * (1 - rim) + accent * rim
    elif kind == "bottle":  # cap colour, label
        cap = smoothstep(0.89 * h, 0.9 * h, z)[:, None]
        label = _band(z, 0.2 * h, 0.5 * h, 0.01 * h)[:, None]
        col = col * (1 - label) + PALETTE[6] * label
        col = col * (1 - cap) + accent * cap
    elif kind == "cone":  # stripes
        s = smoothstep(0.2, 0.5, np.sin(2 * np.pi * z / (h / rng.uniform(2, 4))))[:, None]
        col = col * (1 - s) + accent * s
    else:  # ball, ring, toy: random spots
        c = (v.min(0) + v.max(0)) / 2
        u = (v - c) / np.maximum(np.linalg.norm(v - c, axis=1, keepdims=True), 1e-9)
        w = np.zeros(len(v))
        for _ in range(int(rng.integers(2, 7))):
            d = rng.normal(size=3)
            w = np.maximum(w, smoothstep(0.75, 0.85, u @ (d / np.linalg.norm(d))))
        col = col * (1 - w[:, None]) + accent * w[:, None]
    col = col * rng.uniform(0.96, 1.04, (len(v), 1))  # slight per-vertex grain
    return np.clip(np.rint(col), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------- the set
BUILDERS = {"box": _box, "can": _can, "cup": _cup, "bottle": _bottle, "ball": _ball, "cone": _cone, "ring": _ring,
            "toy": _toy}
# (kind, largest extent in mm): the 24 meshes of VERSION
CATALOGUE = (("box", 200), ("box", 120), ("box", 70), ("box", 20), ("can", 120), ("can", 95), ("can", 60),
             ("cup", 100), ("cup", 85), ("cup", 60), ("bottle", 200), ("bottle", 150), ("ball", 70), ("ball", 40),
             ("ball", 25), ("cone", 100), ("cone", 50), ("ring", 80), ("ring", 45), ("toy", 120), ("toy", 90),
             ("toy", 65), ("toy", 45), ("toy", 30))


def clutter_meshes() -> dict[str, Shell]:
    """name -> closed, outward-wound shell (mm, vertex colours), resting on z = 0, centred in x, y, its largest
    bounding-box extent exactly the catalogue's size."""
    out = {}
    for k, (kind, size_mm) in enumerate(CATALOGUE):
        rng = np.random.default_rng([SEED, k])
        s = BUILDERS[kind](rng, float(size_mm))
        lo, hi = s.v.min(0), s.v.max(0)
        s.v = (s.v - np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])) * (size_mm / (hi - lo).max())
        s.c = _paint(kind, rng, s.v)
        out[f"{kind}_{k:02d}"] = s
    return out


def clutter_files() -> dict[str, bytes]:
    """file name -> PLY bytes of the set."""
    return {f"{name}.ply": rounded_ply_bytes(s.v, s.f, s.c, vertex_normals(s.v, s.f))
            for name, s in clutter_meshes().items()}


def builtin_dir(root=None) -> Path:
    """The folder of the built-in set, <root or cache_root()>/VERSION, written first if absent.

    OSError naming the folder and the fix when it cannot be written."""
    final = Path(root or cache_root()) / VERSION
    if final.is_dir():
        return final
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{VERSION}-", dir=final.parent))
    except OSError as e:
        raise OSError(f"cannot write the built-in distractor set into {final} ({e.strerror}); set POSEPOISON_CACHE "
                      f"to a writable folder") from None
    try:
        for name, data in clutter_files().items():
            (tmp / name).write_bytes(data)
        os.chmod(tmp, 0o777 & ~process_umask())  # mkdtemp makes 0700 folders; the cache is shared
        try:
            os.rename(tmp, final)  # atomic; a concurrent worker that got there first wins
        except OSError:
            if not final.is_dir():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final

