"""Building blocks of procedural meshes: closed shells from swept tubes and ellipsoids, in millimetres.

A Shell is one closed (watertight) triangle mesh wound outward, optionally with texture coordinates and per-vertex
sRGB colours; a model may merge several shells that interpenetrate, which renders correctly. Used by the built-in
distractor set (render/clutter.py) and by the stand-in generator (scenes/make_standins.py). Everything here is
deterministic: the functions draw no random numbers and `rounded_ply_bytes` rounds coordinates before writing.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posepoison.core.bop import ply_bytes

__all__ = ["Shell", "signed_volume", "tube", "sweep", "rot", "ellipsoid", "merge", "vertex_normals", "smoothstep",
           "rounded_ply_bytes"]


@dataclass
class Shell:
    v: np.ndarray                      # (n, 3) float64
    f: np.ndarray                      # (m, 3) int64, outward
    uv: np.ndarray | None = None       # (k, 2) texture coordinates
    ft: np.ndarray | None = None       # (m, 3) indices into uv
    c: np.ndarray | None = None        # (n, 3) uint8 colours


def signed_volume(v, f) -> float:
    """Volume enclosed by faces f (m, 3) over vertices v (n, 3); negative when the shell is wound inward."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def tube(rings: np.ndarray, pole0: np.ndarray, pole1: np.ndarray, vcoord=None, v_pole=(0.0, 1.0)) -> Shell:
    """Closed shell through `rings` (R, N, 3), capped by a vertex at each end; wound outward.

    With `vcoord` (R,), texture coordinates (u = j / N around, v = vcoord along) with a seam column are added.
    """
    R, N, _ = rings.shape
    v = np.concatenate([pole0[None], rings.reshape(-1, 3), pole1[None]])
    last = len(v) - 1
    i, j = np.meshgrid(np.arange(R - 1), np.arange(N), indexing="ij")
    a, b = 1 + i * N + j, 1 + i * N + (j + 1) % N
    c, d = a + N, b + N
    quads = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    jj = np.arange(N)
    cap0 = np.stack([np.zeros(N, int), 1 + (jj + 1) % N, 1 + jj], -1)
    cap1 = np.stack([np.full(N, last), 1 + (R - 1) * N + jj, 1 + (R - 1) * N + (jj + 1) % N], -1)
    f = np.concatenate([cap0, quads, cap1]).astype(np.int64)
    uv = ft = None
    if vcoord is not None:
        M = N + 1
        gu, gv = np.meshgrid(np.arange(M) / N, np.asarray(vcoord, float), indexing="xy")
        uv = np.concatenate([np.stack([gu.ravel(), gv.ravel()], -1),
                             np.stack([(jj + 0.5) / N, np.full(N, v_pole[0])], -1),
                             np.stack([(jj + 0.5) / N, np.full(N, v_pole[1])], -1)])
        p0, p1 = R * M, R * M + N
        ta, tb = i * M + j, i * M + j + 1
        tc, td = ta + M, tb + M
        tquads = np.concatenate([np.stack([ta, tb, td], -1).reshape(-1, 3), np.stack([ta, td, tc], -1).reshape(-1, 3)])
        tcap0 = np.stack([p0 + jj, jj + 1, jj], -1)
        tcap1 = np.stack([p1 + jj, (R - 1) * M + jj, (R - 1) * M + jj + 1], -1)
        ft = np.concatenate([tcap0, tquads, tcap1]).astype(np.int64)
    if signed_volume(v, f) < 0:
        f = f[:, [0, 2, 1]]
        ft = None if ft is None else ft[:, [0, 2, 1]]
    return Shell(v, f, uv, ft)


def sweep(centres, U, W, a, b, N: int, rho=None, pole0=None, pole1=None, vcoord=None, v_pole=(0.0, 1.0)) -> Shell:
    """Tube with cross-sections C_k + U_k a_k cos(t) rho + W_k b_k sin(t) rho, t = 2 pi j / N."""
    t = 2 * np.pi * np.arange(N) / N
    rho = np.ones((len(centres), N)) if rho is None else rho
    rings = (centres[:, None, :] + U[:, None, :] * (a[:, None] * np.cos(t) * rho)[..., None]
             + W[:, None, :] * (b[:, None] * np.sin(t) * rho)[..., None])
    return tube(rings, centres[0] if pole0 is None else pole0, centres[-1] if pole1 is None else pole1, vcoord, v_pole)


def rot(axis: str, deg: float) -> np.ndarray:
    """(3, 3) rotation by `deg` degrees about axis 'x', 'y' or 'z'."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def ellipsoid(centre, semi, R=None, N=40, rings=20) -> Shell:
    """Closed ellipsoid with semi-axes `semi` (3,), turned by R (3, 3) and moved to `centre` (3,)."""
    phi = np.pi * np.arange(1, rings + 1) / (rings + 1)
    k = len(phi)
    cen = np.stack([np.zeros(k), np.zeros(k), -semi[2] * np.cos(phi)], -1)
    s = sweep(cen, np.tile([1.0, 0, 0], (k, 1)), np.tile([0, 1.0, 0], (k, 1)), semi[0] * np.sin(phi),
              semi[1] * np.sin(phi), N, pole0=np.array([0, 0, -semi[2]]), pole1=np.array([0, 0, semi[2]]))
    s.v = s.v @ (np.eye(3) if R is None else R).T + np.asarray(centre, float)
    return s


def merge(shells: list[Shell]) -> Shell:
    """One Shell holding every shell's vertices, faces, texture coordinates and colours (indices shifted)."""
    vs, fs, uvs, fts, cs = [], [], [], [], []
    nv = nt = 0
    for s in shells:
        vs.append(s.v)
        fs.append(s.f + nv)
        nv += len(s.v)
        if s.uv is not None:
            uvs.append(s.uv)
            fts.append(s.ft + nt)
            nt += len(s.uv)
        if s.c is not None:
            cs.append(s.c)
    return Shell(np.concatenate(vs), np.concatenate(fs), np.concatenate(uvs) if uvs else None,
                 np.concatenate(fts) if fts else None, np.concatenate(cs) if cs else None)


def vertex_normals(v, f) -> np.ndarray:
    """Unit vertex normals (n, 3): the area-weighted sum of the adjacent face normals."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area weighted
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def smoothstep(e0, e1, x):
    """0 below e0, 1 above e1, the cubic 3t^2 - 2t^3 between."""
    t = np.clip((np.asarray(x, float) - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def rounded_ply_bytes(v_mm, f, c, n) -> bytes:
    """PLY bytes with rounded coordinates, so the files do not change with float noise."""
    # the comment is part of every committed stand-in and cached clutter file: changing it changes their bytes
    return ply_bytes(np.round(np.asarray(v_mm, np.float64), 4) + 0.0, f, np.asarray(c, np.uint8),
                     np.round(np.asarray(n, np.float64), 6) + 0.0,
                     comments=["posepoison procedural stand-in; units: millimetres"])
