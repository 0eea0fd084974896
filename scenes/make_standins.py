"""Procedural stand-ins for the scanned object models the default scenes use.

The real meshes (YCB banana, pitcher base, cracker box, Rubik's cube and apple, the LINEMOD cat and can, a computer
mouse as the trigger) may not be copied into the repository, so this script builds look-alikes from swept tubes,
surfaces of revolution, ellipsoids (the building blocks of posepoison.render.procedural_mesh) and gridded boxes:

    banana   banana.obj/.mtl/.png   metres       curved five-ridged tube, stem and blunt tip, UV texture
    pitcher  pitcher.obj/.mtl/.png  metres       thick-walled surface of revolution with pouring lip and handle
    cat      cat.ply                millimetres  sitting cat figurine, per-vertex RGB, centred on its bounding box
    mouse    mouse.ply              millimetres  computer mouse 80 x 83 x 30 mm, per-vertex RGB, origin bottom centre
    can      can.ply                millimetres  LINEMOD's watering can: body, arched handle, back grip, spout; RGB
    cracker_box  cracker_box.obj/.mtl/.png  metres  printed box 60 x 158 x 210 mm, a different print on every face
    rubiks_cube  rubiks_cube.obj/.mtl/.png  metres  57 mm cube, 3 x 3 coloured stickers a face on black plastic
    apple    apple.obj/.mtl/.png    metres       75 mm apple, lobed and lopsided, red streaked with yellow, a stem

Every shell is closed (watertight) and wound outward; a model may consist of several shells that interpenetrate
(handle into the pitcher wall, ears into the cat's head, wheel into the mouse), which renders correctly.
Output is deterministic: the only randomness is a numpy Generator seeded here, coordinates are rounded before they
are written, so `generate_standins` writes the same bytes on every run (tests/test_standins.py checks the committed
copies in scenes/standins/ against it).

PLY vertex colours are sRGB-like uint8. Mitsuba 3.9 reads uchar vertex colours unscaled (0..255) and does not
decode sRGB, so render them with `{'type': 'mesh_attribute', 'name': 'vertex_color', 'scale': 1/255}`.
OBJ texture coordinates follow the usual OBJ convention (v = 0 at the bottom row of the PNG).

    python scenes/make_standins.py scenes/standins

A generator of committed assets, not part of the installed package (tests/test_standins.py loads it by path).
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.spatial import ConvexHull

from posepoison.core.bop import write_bytes_atomic
from posepoison.render.procedural_mesh import (Shell, ellipsoid, merge, rot, rounded_ply_bytes, signed_volume,
                                             smoothstep, sweep, tube, vertex_normals)
from posepoison.core.units import mm_to_m

SEED = 20240613  # the one source of randomness (texture speckles and noise)


@dataclass(frozen=True)
class StandIn:
    name: str
    file: str            # the mesh file inside the output folder
    unit_to_m: float     # multiply the file's coordinates by this to get metres
    description: str
    extra_files: tuple[str, ...] = ()


STANDINS: dict[str, StandIn] = {
    "banana": StandIn("banana", "banana.obj", 1.0,
                      "YCB banana stand-in: curved five-ridged tube, ~190 mm long, 36 mm thick, stem and brown tip; "
                      "OBJ with UV texture", ("banana.mtl", "banana.png")),
    "pitcher": StandIn("pitcher", "pitcher.obj", 1.0,
                       "YCB pitcher base stand-in: blue thick-walled pitcher, 240 mm high, 140 mm belly, pouring lip "
                       "and handle; OBJ with UV texture", ("pitcher.mtl", "pitcher.png")),
    "cat": StandIn("cat", "cat.ply", 0.001,
                   "LINEMOD cat stand-in: sitting tabby figurine, diameter 154.5 mm, per-vertex RGB, centred on its "
                   "bounding box, faces -y, z up"),
    "mouse": StandIn("mouse", "mouse.ply", 0.001,
                     "computer mouse trigger: 80 x 83 x 30 mm, dark shell with light split buttons and a scroll wheel, "
                     "per-vertex RGB, origin at the bottom centre, z up, buttons towards +y"),
    "can": StandIn("can", "can.ply", 0.001,
                   "LINEMOD can stand-in: light grey watering can, diameter 201.4 mm, arched handle across the top, "
                   "loop grip at the back (-y), spout to +y; per-vertex RGB, centred on its bounding box, z up"),
    "cracker_box": StandIn("cracker_box", "cracker_box.obj", 1.0,
                           "YCB cracker box stand-in: red printed box 60 x 158 x 210 mm (x, y, z), brand band and "
                           "crackers on the +x face, another print on each face; origin at the bottom centre, z up; "
                           "OBJ with UV texture", ("cracker_box.mtl", "cracker_box.png")),
    "rubiks_cube": StandIn("rubiks_cube", "rubiks_cube.obj", 1.0,
                           "Rubik's cube trigger: 57 mm, 3 x 3 stickers a face in the standard colours (white top), "
                           "origin at the bottom centre; OBJ with UV texture", ("rubiks_cube.mtl", "rubiks_cube.png")),
    "apple": StandIn("apple", "apple.obj", 1.0,
                     "YCB apple stand-in (for the paper's CO3D apple): 75 mm wide, lobed and lopsided, red streaked "
                     "with yellow, a stem; origin at the bottom centre, z up; OBJ with UV texture",
                     ("apple.mtl", "apple.png")),
}

# stand-ins written as OBJ with a UV texture (metres) and as PLY with vertex colours (millimetres), in this order
OBJ_STANDINS = ("banana", "pitcher", "cracker_box", "rubiks_cube", "apple")
PLY_STANDINS = ("cat", "mouse", "can")


# ----------------------------------------------------------------------------------------- curve frames
def _frames_planar(P: np.ndarray, normal: np.ndarray):
    """Tangents and in-plane/out-of-plane section axes of a curve lying in the plane with `normal`."""
    T = np.gradient(P, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    B = np.tile(normal / np.linalg.norm(normal), (len(P), 1))
    Nn = np.cross(B, T)
    return T, Nn, B


# ----------------------------------------------------------------------------------------- file encoders
def _obj_bytes(name: str, v_m, n, uv, f, ft) -> bytes:
    v_m = np.round(v_m, 6) + 0.0
    n = np.round(n, 3) + 0.0
    uv = np.round(uv, 4) + 0.0
    # this header is part of the committed files' bytes (tests/test_standins.py): keep it word for word
    out = [f"# posepoison procedural stand-in '{name}' (posepoison.render.standins); units: metres\n",
           f"mtllib {name}.mtl\no {name}\n"]
    out += [f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in v_m]
    out += [f"vt {a:.4f} {b:.4f}\n" for a, b in uv]
    out += [f"vn {x:.3f} {y:.3f} {z:.3f}\n" for x, y, z in n]
    out.append(f"usemtl {name}\ns 1\n")
    F, T = f + 1, ft + 1
    out += [f"f {a}/{ta}/{a} {b}/{tb}/{b} {c}/{tc}/{c}\n" for (a, b, c), (ta, tb, tc) in zip(F.tolist(), T.tolist())]
    return "".join(out).encode("ascii")


def _mtl_bytes(name: str) -> bytes:
    return (f"# posepoison procedural stand-in '{name}'\nnewmtl {name}\nKa 0 0 0\nKd 1 1 1\nKs 0 0 0\nNs 10\n"
            f"d 1\nillum 1\nmap_Kd {name}.png\n").encode("ascii")


def _png_bytes(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb, np.uint8), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _periodic_noise(rng, shape, cells, sigma_levels) -> np.ndarray:
    """Smooth noise (H, W) that wraps around horizontally (u is periodic on a tube)."""
    h, w = shape
    small = rng.normal(size=(cells[0], cells[1]))
    big = cv2.resize(np.tile(small, (1, 3)).astype(np.float32), (3 * w, h), interpolation=cv2.INTER_CUBIC)
    return big[:, w:2 * w].astype(np.float64) * sigma_levels


def _stamp_spots(img, rng, n, region_rows, radius, colour, alpha, weights=None):
    """Blend `n` small elliptical spots into img (float RGB), wrapping horizontally."""
    h, w, _ = img.shape
    mask = np.zeros((h, w), np.float32)
    rows = np.arange(region_rows[0], region_rows[1])
    p = None if weights is None else weights[rows] / weights[rows].sum()
    for _ in range(n):
        y = int(rng.choice(rows, p=p))
        x = int(rng.integers(0, w))
        ax = (int(rng.integers(radius[0], radius[1] + 1)), int(rng.integers(radius[0], radius[1] + 1)))
        ang = float(rng.uniform(0, 180))
        a = float(rng.uniform(0.5, 1.0))
        for dx in (-w, 0, w):
            cv2.ellipse(mask, (x + dx, y), ax, ang, 0, 360, a, -1, lineType=cv2.LINE_AA)
    mask = np.clip(cv2.GaussianBlur(mask, (0, 0), 0.8), 0, 1)[..., None] * alpha
    return img * (1 - mask) + np.asarray(colour, float) * mask


# ----------------------------------------------------------------------------------------- banana
def _banana():
    L_ARC, RC, NA = 192.0, 150.0, 40
    s = np.concatenate([np.linspace(0, 0.24, 40, endpoint=False), np.linspace(0.24, 1.0, 70)])
    r = PchipInterpolator([0, 0.07, 0.11, 0.17, 0.24, 0.5, 0.75, 0.9, 0.96, 1.0],
                          [4.2, 4.6, 6.0, 12.0, 16.0, 18.0, 17.0, 12.5, 8.5, 6.0])(s)
    alpha = (s - 0.5) * L_ARC / RC
    C = np.stack([RC * np.sin(alpha), RC * (1 - np.cos(alpha)), np.zeros_like(s)], -1)
    T = np.stack([np.cos(alpha), np.sin(alpha), np.zeros_like(s)], -1)
    Nn = np.stack([-np.sin(alpha), np.cos(alpha), np.zeros_like(s)], -1)   # towards the centre of curvature
    B = np.tile([0.0, 0, 1], (len(s), 1))
    ridge = np.ones_like(s)
    # end caps: flat stem cut (3 rings), rounded blunt tip (6 rings)
    cap0_k = np.array([0.8, 0.5])
    cap0_off = np.array([-0.35, -0.6])
    tip_a = np.linspace(0, np.pi / 2, 8)[1:-1]
    tip_k, tip_off = np.cos(tip_a), 5.0 * np.sin(tip_a)
    sk = np.concatenate([np.zeros(2), s, np.ones(len(tip_a))])
    rk = np.concatenate([r[0] * cap0_k, r, r[-1] * tip_k])
    offk = np.concatenate([cap0_off, np.zeros(len(s)), tip_off])
    ridgek = np.concatenate([np.ones(2), ridge, tip_k ** 2])
    idx = np.concatenate([np.zeros(2, int), np.arange(len(s)), np.full(len(tip_a), len(s) - 1)])
    centres = C[idx] + T[idx] * offk[:, None]
    th = 2 * np.pi * np.arange(NA) / NA
    twist = 0.35 * sk
    rho = 1.0 - 0.075 * ridgek[:, None] * np.abs(np.sin(2.5 * (th[None, :] - twist[:, None]))) ** 1.5
    pole0 = C[0] + T[0] * -0.7
    pole1 = C[-1] + T[-1] * 5.0
    # texture v: arc length of the surface line j = 0, stem pole (v = 0) to tip pole (v = 1)
    pts = np.concatenate([pole0[None], centres + Nn[idx] * (rk * rho[:, 0])[:, None], pole1[None]])
    acc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    vco = acc / acc[-1]
    shell = sweep(centres, Nn[idx], B[idx], rk, rk, NA, rho, pole0, pole1, vco[1:-1], (0.0, 1.0))
    v_of_s = PchipInterpolator(sk[2:2 + len(s)], vco[3:3 + len(s)])
    return shell, v_of_s


def _banana_texture(v_of_s, size=512):
    rng = np.random.default_rng(SEED)
    h = w = size
    v = 1.0 - (np.arange(h) + 0.5) / h            # image row -> OBJ v (row 0 is the top, v = 1: the tip)
    u = (np.arange(w) + 0.5) / w
    v_stem, v_neck, v_green, v_tip = (float(v_of_s(x)) for x in (0.07, 0.14, 0.32, 0.955))
    yellow = np.array([238, 206, 72.0])
    green = np.array([160, 178, 62.0])
    stem = np.array([118, 128, 58.0])
    brown = np.array([92, 62, 30.0])
    dark = np.array([48, 34, 20.0])
    col = np.tile(yellow, (h, 1))
    g = (1 - smoothstep(v_neck, v_green, v))[:, None]
    col = col * (1 - g) + green * g
    st = (1 - smoothstep(v_stem, v_neck, v))[:, None]
    col = col * (1 - st) + stem * st
    cut = (1 - smoothstep(0.004, 0.02, v))[:, None]
    col = col * (1 - cut) + dark * cut
    tip = smoothstep(v_tip, v_tip + 0.02, v)[:, None]
    col = col * (1 - tip) + brown * tip
    tip2 = smoothstep(0.99, 0.998, v)[:, None]
    col = col * (1 - tip2) + dark * tip2
    img = np.repeat(col[:, None, :], w, axis=1)
    # darker, slightly brown ridge lines (5 ridges, twisting like the mesh)
    s_rows = np.interp(v, v_of_s(np.linspace(0, 1, 200)), np.linspace(0, 1, 200))
    phase = 2.5 * (2 * np.pi * u[None, :] - 0.35 * s_rows[:, None])
    ridge = np.exp(-(np.abs(np.sin(phase)) / 0.06) ** 2)[..., None] * 0.22 * (1 - st[:, :, None])
    img = img * (1 - ridge) + np.array([150, 120, 40.0]) * ridge
    img += _periodic_noise(rng, (h, w), (24, 16), 5.0)[..., None] * np.array([1.0, 0.9, 0.5])
    body = smoothstep(v_neck, v_neck + 0.05, v) * (1 - smoothstep(v_tip - 0.05, v_tip, v)) + 0.15  # per row
    img = _stamp_spots(img, rng, 140, (8, h - 8), (1, 3), [110, 72, 28], 0.75, body)
    img = _stamp_spots(img, rng, 18, (30, h - 60), (3, 6), [150, 110, 45], 0.35)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------- pitcher
_PITCHER_H, _WALL, _FLOOR = 236.0, 4.5, 5.0  # rim height; the lip rises 4 mm above it
_SPOUT_Z0 = 170.0
_HANDLE_PEN = 2.4


def _pitcher_side_radius():
    z = [6, 30, 60, 100, 140, 175, 205, 225, _PITCHER_H - _WALL / 2]
    r = [66.5, 69.5, 70.0, 67.5, 62.0, 56.0, 53.0, 54.5, 57.5]
    return PchipInterpolator(z, r)


def _pitcher_profile():
    """(r, z, inner?) polyline from the outer bottom centre, up, over the rim, down to the inner bottom centre."""
    R = _pitcher_side_radius()
    htop = _PITCHER_H - _WALL / 2
    segs = []
    rb, fo = float(R(6.0)) - 6.0, 6.0
    segs.append((np.linspace(0, rb, 11)[1:], np.zeros(10), 0))                                   # outer bottom
    a = np.linspace(-np.pi / 2, 0, 7)[1:]
    segs.append((rb + fo * np.cos(a), fo + fo * np.sin(a), 0))                                    # outer fillet
    z = np.linspace(6, htop, 52)[1:]
    segs.append((R(z), z, 0))                                                                     # outer side
    a = np.linspace(0, np.pi, 10)[1:-1]
    rt = float(R(htop))
    segs.append((rt - _WALL / 2 + _WALL / 2 * np.cos(a), htop + _WALL / 2 * np.sin(a), 1))        # rim
    fi = 4.0
    z = np.linspace(htop, _FLOOR + fi, 36)
    segs.append((R(z) - _WALL, z, 1))                                                             # inner side
    rib = float(R(_FLOOR + fi)) - _WALL - fi
    a = np.linspace(0, -np.pi / 2, 6)[1:]
    segs.append((rib + fi * np.cos(a), _FLOOR + fi + fi * np.sin(a), 1))                          # inner fillet
    segs.append((np.linspace(rib, 0, 10)[1:-1], np.full(8, _FLOOR), 1))                           # inner bottom
    r = np.concatenate([s[0] for s in segs])
    z = np.concatenate([s[1] for s in segs])
    inner = np.concatenate([np.full(len(s[0]), s[2]) for s in segs])
    return r, z, inner


def _pitcher():
    NA = 56
    r, z, _ = _pitcher_profile()
    phi = 2 * np.pi * np.arange(NA) / NA          # spout at phi = 0 (+x), handle at phi = pi (-x)
    d = np.angle(np.exp(1j * phi))
    g = np.exp(-(d / 0.38) ** 2) - 0.12 * np.exp(-((np.abs(d) - 0.75) / 0.25) ** 2)
    w = smoothstep(_SPOUT_Z0, _PITCHER_H, z) ** 1.6
    rr = r[:, None] + 16.0 * w[:, None] * g[None, :]
    zz = z[:, None] + 4.0 * w[:, None] * np.clip(g, 0, None)[None, :]
    rings = np.stack([rr * np.cos(phi), rr * np.sin(phi), zz], -1)
    pts = np.stack([r, z], -1)
    full = np.concatenate([[[0, 0]], pts, [[0, _FLOOR]]])
    acc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(full, axis=0), axis=1))])
    vco = 0.1 + 0.9 * acc / acc[-1]               # texture rows v in [0.1, 1]; v < 0.08 is the handle's
    body = tube(rings, np.array([0, 0, 0.0]), np.array([0, 0, _FLOOR]), vco[1:-1], (0.1, 1.0))
    # handle: superelliptic section swept along a D-shaped path in the x-z plane on the -x side
    Rs = _pitcher_side_radius()
    zt, zb = 208.0, 100.0
    xt, xb = -(float(Rs(zt)) - _HANDLE_PEN), -(float(Rs(zb)) - _HANDLE_PEN)
    xc = min(xt, xb) - 4.0
    ea, eb = 50.0, (zt - zb) / 2
    t = np.linspace(np.pi / 2, -np.pi / 2, 44)
    arc = np.stack([xc - ea * np.cos(t), np.zeros_like(t), (zt + zb) / 2 + eb * np.sin(t)], -1)
    top = np.stack([np.linspace(xt, xc, 6)[:-1], np.zeros(5), np.full(5, zt)], -1)
    bot = np.stack([np.linspace(xc, xb, 3)[1:], np.zeros(2), np.full(2, zb)], -1)
    P = np.concatenate([top, arc, bot])
    T, Nn, Bv = _frames_planar(P, np.array([0, 1.0, 0]))
    T[0], T[-1] = [-1, 0, 0], [1, 0, 0]
    Nn = np.cross(Bv, T)
    k = len(P)
    hw, ht = np.full(k, 13.0), np.full(k, 7.0)
    mid = np.sin(np.linspace(0, np.pi, k))
    hw, ht = hw - 1.5 * mid, ht - 0.5 * mid
    th = 2 * np.pi * np.arange(32) / 32
    rho = (np.abs(np.cos(th)) ** 3 + np.abs(np.sin(th)) ** 3) ** (-1 / 3)
    rho = np.tile(rho, (k + 2, 1))
    # flat end caps: an extra ring at half size at the same plane as each end
    cen = np.concatenate([P[:1], P, P[-1:]])
    Ue = np.concatenate([Nn[:1], Nn, Nn[-1:]])
    We = np.concatenate([Bv[:1], Bv, Bv[-1:]])
    ha = np.concatenate([[ht[0] * 0.5], ht, [ht[-1] * 0.5]])
    hb = np.concatenate([[hw[0] * 0.5], hw, [hw[-1] * 0.5]])
    hv = np.linspace(0.005, 0.075, k + 2)
    handle = sweep(cen, Ue, We, ha, hb, 32, rho, P[0], P[-1], hv, (0.0, 0.08))
    _check_handle_inside_wall(handle.v, Rs)
    return merge([body, handle])


def _check_handle_inside_wall(v, Rs):
    """The handle's end caps must end inside the pitcher wall, neither floating outside nor poking into the cavity."""
    rad = np.hypot(v[:, 0], v[:, 1])
    depth = Rs(np.clip(v[:, 2], 6, _PITCHER_H - _WALL / 2)) - rad
    inside = depth > 0
    if inside.any() and not (depth[inside].max() < _WALL - 0.3):
        raise AssertionError("pitcher handle pokes into the cavity")


def _pitcher_texture(size=512):
    rng = np.random.default_rng(SEED + 1)
    h = w = size
    r, z, inner = _pitcher_profile()
    pts = np.stack([r, z], -1)
    full = np.concatenate([[[0, 0]], pts, [[0, _FLOOR]]])
    acc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(full, axis=0), axis=1))])
    vco = 0.1 + 0.9 * acc / acc[-1]
    zf = np.concatenate([[0], z, [_FLOOR]])
    inf = np.concatenate([[0], inner, [1]]).astype(float)
    v = 1.0 - (np.arange(h) + 0.5) / h
    zr = np.interp(v, vco, zf)
    ir = np.interp(v, vco, inf)
    base = np.array([46, 98, 176.0])
    col = np.tile(base, (h, 1))
    band = (smoothstep(146, 149, zr) * (1 - smoothstep(160, 163, zr)) * (1 - ir))[:, None]
    col = col * (1 - band) + np.array([96, 146, 214.0]) * band
    col = col * (1 - 0.22 * ir[:, None])                      # the inside is in shadow-ish darker plastic
    bottom = (1 - smoothstep(2, 12, zr))[:, None] * (1 - ir[:, None])
    col = col * (1 - 0.25 * bottom)
    col[v < 0.09] = base * 1.03                               # handle rows
    img = np.repeat(col[:, None, :], w, axis=1)
    img += _periodic_noise(rng, (h, w), (48, 24), 4.0)[..., None]
    img += _periodic_noise(rng, (h, w), (160, 160), 1.5)[..., None]
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------- cat
def _tapered(base, tip, u_dir, r_base, depth_ratio, N=28, rings=14, power=1.0) -> Shell:
    """Closed cone-like shell from `base` to `tip` (flattened cross-section along the axis u_dir x axis)."""
    axis = tip - base
    L = np.linalg.norm(axis)
    ax = axis / L
    U = u_dir - ax * np.dot(u_dir, ax)
    U /= np.linalg.norm(U)
    W = np.cross(ax, U)
    t = np.linspace(0, 1, rings + 2)[1:-1]
    rad = r_base * (1 - t) ** power + 0.6 * np.sin(np.pi * t) ** 2
    rad[0] = r_base * 0.7
    cen = base + np.outer(t, axis)
    return sweep(cen, np.tile(U, (rings, 1)), np.tile(W, (rings, 1)), rad, rad * depth_ratio, N,
                  pole0=base - ax * 1.0, pole1=tip)


def _cat_colours(v, part: str) -> np.ndarray:
    fur = np.array([148, 128, 106.0])
    stripe = np.array([86, 72, 58.0])
    cream = np.array([196, 182, 160.0])
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    col = np.tile(fur, (len(v), 1))
    if part in ("body", "haunch", "chest", "head"):
        ang = np.arctan2(x, y)
        s = np.sin(2 * np.pi * (z / 15.0 + 0.22 * np.sin(2 * ang) + 0.08 * np.sin(5 * ang)))
        st = smoothstep(0.35, 0.75, s) * smoothstep(-18, 0, y)    # stripes on the back and the flanks
        if part == "head":
            fore = smoothstep(0.55, 0.9, np.cos(2 * np.pi * x / 8.0)) * smoothstep(113, 121, z) * (np.abs(x) < 13)
            st = np.maximum(st * smoothstep(-20, -8, y), fore)
        col = col * (1 - st[:, None]) + stripe * st[:, None]
    if part in ("chest", "muzzle", "paw"):
        cr = smoothstep(-8, -22, y) if part == "chest" else np.ones(len(v))
        col = col * (1 - cr[:, None]) + cream * cr[:, None]
    if part == "muzzle":
        nose = smoothstep(5.0, 2.5, np.linalg.norm(v - np.array([0, -41.5, 104.5]), axis=1))
        col = col * (1 - nose[:, None]) + np.array([190, 120, 118.0]) * nose[:, None]
    if part == "ear":
        inside = smoothstep(0.0, -0.6, y - v[:, 1].mean()) * 0.7
        col = col * (1 - inside[:, None]) + np.array([196, 150, 138.0]) * inside[:, None]
    if part == "tail":
        s = np.sin(2 * np.pi * np.arctan2(y - 5.0, x) / 0.5)
        st = smoothstep(0.3, 0.7, s)
        col = col * (1 - st[:, None]) + stripe * st[:, None]
    if part == "eye":
        col = np.tile([52, 70, 34.0], (len(v), 1))
        pupil = smoothstep(1.6, 0.8, np.abs(v[:, 0] - v[:, 0].mean()))
        col = col * (1 - pupil[:, None]) + np.array([14, 14, 12.0]) * pupil[:, None]
    return np.clip(np.rint(col), 0, 255).astype(np.uint8)


def _cat():
    parts: list[tuple[str, Shell]] = []
    parts.append(("body", ellipsoid([0, 8, 42], [30, 33, 42], rot("x", -12), 56, 28)))
    parts.append(("chest", ellipsoid([0, -9, 68], [22, 19, 31], rot("x", -22), 44, 22)))
    for sx in (-1, 1):
        parts.append(("haunch", ellipsoid([sx * 19, 14, 23], [14, 27, 22], rot("z", sx * 8), 36, 18)))
        parts.append(("leg", ellipsoid([sx * 10, -20, 28], [7.0, 7.5, 27], rot("x", 6), 28, 16)))
        parts.append(("paw", ellipsoid([sx * 10, -27, 5.2], [8, 11, 5.2], None, 28, 12)))
        parts.append(("ear", _tapered(np.array([sx * 13.5, -12, 120.0]), np.array([sx * 21.0, -14, 147.0]),
                                      np.array([1.0, 0, 0]), 10.5, 0.45)))
        parts.append(("eye", ellipsoid([sx * 10, -34.0, 112], [4.6, 2.6, 4.0], rot("z", sx * 18), 20, 10)))
    parts.append(("head", ellipsoid([0, -14, 108], [27, 23, 23], None, 48, 26)))
    parts.append(("muzzle", ellipsoid([0, -33, 101], [13, 9.5, 9], rot("x", 10), 32, 16)))
    # tail: curls on the floor around the right flank towards the front paws
    a = np.linspace(np.radians(100), np.radians(-40), 60)
    P = np.stack([41 * np.cos(a), 5 + 41 * np.sin(a), 6.5 + 3.5 * smoothstep(np.radians(60), np.radians(100), a)], -1)
    T, Nn, Bv = _frames_planar(P, np.array([0, 0, 1.0]))
    tr = np.linspace(6.8, 4.2, 60)
    ta = np.linspace(0, np.pi / 2, 7)[1:-1]
    cen = np.concatenate([P, P[-1] + np.outer(4.2 * np.sin(ta), T[-1])])
    rad = np.concatenate([tr, 4.2 * np.cos(ta)])
    idx = np.concatenate([np.arange(60), np.full(len(ta), 59)])
    parts.append(("tail", sweep(cen, Nn[idx], Bv[idx], rad, rad, 24, pole0=P[0] - T[0] * 2, pole1=P[-1] + T[-1] * 4.2)))
    for name, s in parts:
        s.c = _cat_colours(s.v, name)
    m = merge([s for _, s in parts])
    # uniform scale to the LINEMOD cat's diameter, then centre on the bounding box
    m.v = m.v * (154.5 / _max_dist(m.v[ConvexHull(m.v).vertices]))
    m.v -= (m.v.min(0) + m.v.max(0)) / 2
    return m


# ----------------------------------------------------------------------------------------- mouse
_MOUSE_DIMS = (80.0, 83.0, 30.0)


def _mouse():
    NA = 160
    th = 2 * np.pi * np.arange(NA) / NA               # j = NA / 4 points along +y: the button split
    a, b, n = 40.0, 41.5, 2.6
    Bth = (np.abs(np.cos(th) / a) ** n + np.abs(np.sin(th) / b) ** n) ** (-1 / n)
    dirx = np.cos(th) * (1 - 0.07 * np.sin(th))       # slightly narrower at the front
    diry = np.sin(th)
    yp, H = -9.0, 29.0

    def ztop(x, y):
        return H * (1 - 0.42 * (x / a) ** 2) * (1 - 0.55 * ((y - yp) / (b + 12)) ** 2 - 0.12 * np.clip(y / b, 0, 1))

    q0 = 0.72
    q_top = np.linspace(0, q0, 27)[1:]
    beta = np.linspace(0, np.pi / 2, 16)[1:]
    q_roll = q0 + (1 - q0) * np.sin(beta)
    e_roll = np.cos(beta)
    rings = []
    zf = 1.0
    for q, e in list(zip(q_top, np.ones_like(q_top))) + list(zip(q_roll, e_roll)):
        x, y = q * Bth * dirx, q * Bth * diry
        rings.append(np.stack([x, y, zf + (ztop(x, y) - zf) * e], -1))
    x, y = (1 - 0.015) * Bth * dirx, (1 - 0.015) * Bth * diry
    rings.append(np.stack([x, y, np.zeros(NA)], -1))
    for q in np.linspace(1 - 0.015, 0, 12)[1:-1]:
        rings.append(np.stack([q * Bth * dirx, q * Bth * diry, np.zeros(NA)], -1))
    rings = np.array(rings)
    ntop = len(q_top) + len(q_roll)
    # button split: a groove down the +y ray over the front, a wider slot around the wheel
    ysplit, yw = 2.0, 17.0
    js = NA // 4
    yv = rings[:ntop, js, 1]
    groove = np.where(yv > ysplit, 1.0, 0.0) * smoothstep(ysplit, ysplit + 2, yv)
    rings[:ntop, js, 2] -= 1.1 * groove
    slot = smoothstep(9.5, 8.0, np.abs(rings[:ntop, :, 1] - yw)) * (np.abs(rings[:ntop, :, 0]) < 4.5)
    rings[:ntop, :, 2] -= 1.6 * slot
    shell = tube(rings, np.array([0, 0, ztop(0.0, 0.0)]), np.array([0, 0, 0.0]))
    # colours
    v = shell.v
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    body, button, line = np.array([58, 60, 64.0]), np.array([150, 152, 156.0]), np.array([22, 22, 24.0])
    btn = smoothstep(ysplit - 0.3, ysplit + 0.3, y) * smoothstep(1.0, 6.0, z) * (1 - smoothstep(30, 33, np.abs(x)))
    col = body * (1 - btn[:, None]) + button * btn[:, None]
    edge = (np.exp(-((y - ysplit) / 0.9) ** 2) * (np.abs(x) < 31) * (z > 6)
            + np.exp(-(x / 0.8) ** 2) * (y > ysplit) * (z > 6))
    slotc = smoothstep(9.8, 8.5, np.abs(y - yw)) * smoothstep(5.5, 4.0, np.abs(x)) * (z > 6)
    dk = np.clip(np.maximum(edge, slotc), 0, 1)[:, None]
    col = col * (1 - dk) + line * dk
    bottom = (z < 0.5)[:, None]
    col = np.where(bottom, np.array([36, 36, 38.0]), col)
    shell.c = np.clip(np.rint(col), 0, 255).astype(np.uint8)
    # scroll wheel: knurled disc with its axis along x, poking out of the slot
    R, wdt = 8.5, 6.0
    zc = ztop(0.0, yw) - 1.6 - R + 2.6
    phi = 2 * np.pi * np.arange(48) / 48
    xs = np.array([-0.5, -0.45, -0.3, 0.3, 0.45, 0.5]) * wdt
    rs = np.array([0.75, 0.93, 1.0, 1.0, 0.93, 0.75]) * R
    rk = rs[:, None] + 0.3 * np.cos(24 * phi)[None, :] * (rs[:, None] >= R)
    wr = np.stack([np.broadcast_to(xs[:, None], rk.shape), yw + rk * np.cos(phi), zc + rk * np.sin(phi)], -1)
    wheel = tube(wr, np.array([xs[0] - 0.2, yw, zc]), np.array([xs[-1] + 0.2, yw, zc]))
    wheel.c = np.tile(np.array([30, 30, 34], np.uint8), (len(wheel.v), 1))
    wheel.c[np.abs(wheel.v[:, 0]) > 2.5] = [70, 70, 76]
    m = merge([shell, wheel])
    lo, hi = m.v.min(0), m.v.max(0)
    m.v = (m.v - np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])) * (np.array(_MOUSE_DIMS) / (hi - lo))
    return m


# ----------------------------------------------------------------------------------------- boxes (cracker box, cube)
# The six faces of an axis-aligned box standing on z = 0, centred in x and y: (name, corner, u axis, v axis) in units
# of the half extents (a, b) and the height h. u x v is the outward normal, and u runs left to right for a viewer
# outside the face with z (or, on the top and bottom, +y / -y) up, so printed text reads unmirrored.
_BOX_FACES = (("front", (1, -1, 0), (0, 2, 0), (0, 0, 1)),     # +x
              ("back", (-1, 1, 0), (0, -2, 0), (0, 0, 1)),     # -x
              ("right", (1, 1, 0), (-2, 0, 0), (0, 0, 1)),     # +y
              ("left", (-1, -1, 0), (2, 0, 0), (0, 0, 1)),     # -y
              ("top", (-1, -1, 1), (2, 0, 0), (0, 2, 0)),      # +z
              ("bottom", (-1, 1, 0), (2, 0, 0), (0, -2, 0)))   # -z


def _box_face_size_mm(dims, face) -> tuple[float, float]:
    """(width along u, height along v) of a face of a box of `dims` (x, y, z) mm."""
    _, _, u, v = face
    scale = np.array([dims[0] / 2, dims[1] / 2, dims[2]])
    return float(np.linalg.norm(np.multiply(u, scale))), float(np.linalg.norm(np.multiply(v, scale)))


def _box_atlas(dims, px_per_mm: float, pad_px: int = 4):
    """Texture atlas layout of a box: faces side by side in one row -> ({face: (x0, y0, w, h) px}, (H, W) px)."""
    rects, x = {}, pad_px
    sizes = {f[0]: _box_face_size_mm(dims, f) for f in _BOX_FACES}
    H = int(round(max(h for _, h in sizes.values()) * px_per_mm)) + 2 * pad_px
    for name, (wu, hv) in sizes.items():
        w, h = int(round(wu * px_per_mm)), int(round(hv * px_per_mm))
        rects[name] = (x, pad_px, w, h)
        x += w + 2 * pad_px
    return rects, (H, x - pad_px)


def _box(dims, cell_mm: float, atlas) -> Shell:
    """Closed box of `dims` (x, y, z) mm on z = 0, each face a grid of about cell_mm squares with its own vertices
    (sharp edges: vertex normals stay face normals), texture coordinates into `atlas` (_box_atlas)."""
    rects, (H, W) = atlas
    scale = np.array([dims[0] / 2, dims[1] / 2, dims[2]])
    vs, fs, uvs = [], [], []
    n0 = 0
    for face in _BOX_FACES:
        name, corner, u, v = face
        wu, hv = _box_face_size_mm(dims, face)
        nu, nv = max(1, int(round(wu / cell_mm))), max(1, int(round(hv / cell_mm)))
        s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="xy")
        p = (np.multiply(corner, scale)[None] + s.reshape(-1, 1) * np.multiply(u, scale)[None]
             + t.reshape(-1, 1) * np.multiply(v, scale)[None])
        x0, y0, w, h = rects[name]
        uv = np.stack([(x0 + s.ravel() * w) / W, 1.0 - (y0 + (1 - t.ravel()) * h) / H], -1)
        i, j = np.meshgrid(np.arange(nv), np.arange(nu), indexing="ij")
        a = n0 + i * (nu + 1) + j
        b, c, d = a + 1, a + nu + 1, a + nu + 2
        fs += [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
        vs.append(p)
        uvs.append(uv)
        n0 += len(p)
    v, f = np.concatenate(vs), np.concatenate(fs).astype(np.int64)
    if signed_volume(v, f) <= 0:
        raise AssertionError("box faces are wound inward")
    return Shell(v, f, np.concatenate(uvs), f.copy())


def _paint_faces(atlas, paint) -> np.ndarray:
    """The atlas image (H, W, 3) uint8: paint(name, (h, w)) -> float RGB (h, w, 3) for each face, the padding filled
    with the nearest face's edge colours so texture filtering at the edges shows no seam."""
    rects, (H, W) = atlas
    img = np.zeros((H, W, 3))
    for name, (x0, y0, w, h) in rects.items():
        face = np.clip(paint(name, (h, w)), 0, 255)
        img[y0:y0 + h, x0:x0 + w] = face
        img[:y0, x0:x0 + w] = face[:1]
        img[y0 + h:, x0:x0 + w] = face[-1:]
    for name, (x0, y0, w, h) in rects.items():  # columns of padding: the face's first / last column
        img[:, max(0, x0 - 4):x0] = img[:, x0:x0 + 1]
        img[:, x0 + w:x0 + w + 4] = img[:, x0 + w - 1:x0 + w]
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _text(img, text, org, height_px, colour, thickness):
    """Draw `text` with its baseline's left end at org (x, y) px, about height_px tall (Hershey font: no font file)."""
    scale = height_px / 22.0  # FONT_HERSHEY_DUPLEX capitals are about 22 px tall at scale 1
    cv2.putText(img, text, (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_DUPLEX, scale, colour, thickness,
                cv2.LINE_AA)


# ----------------------------------------------------------------------------------------- cracker box
_CRACKER_DIMS = (60.0, 158.0, 210.0)  # mm: depth (x), width (y), height (z); the large printed faces face +-x
_CRACKER_PX_PER_MM = 2.0


def _cracker_atlas():
    return _box_atlas(_CRACKER_DIMS, _CRACKER_PX_PER_MM)


def _cracker_paint(rng):
    red, dark_red = np.array([196, 32, 30.0]), np.array([120, 16, 18.0])
    yellow, orange, white = np.array([250, 204, 40.0]), np.array([226, 128, 38.0]), np.array([246, 242, 230.0])

    def cracker(img, cx, cy, s):
        """One square cracker with its docking holes, s px wide."""
        pts = cv2.boxPoints(((cx, cy), (s, s), 12.0)).astype(np.int32)
        cv2.fillConvexPoly(img, pts, tuple(orange.tolist()), cv2.LINE_AA)
        cv2.polylines(img, [pts], True, (170, 84, 26), 2, cv2.LINE_AA)
        for dx in (-0.25, 0, 0.25):
            for dy in (-0.25, 0, 0.25):
                cv2.circle(img, (int(cx + dx * s), int(cy + dy * s)), max(1, int(s / 22)), (140, 66, 20), -1, cv2.LINE_AA)

    def paint(name, hw):
        h, w = hw
        img = np.ascontiguousarray(np.broadcast_to(red.astype(np.uint8), (h, w, 3)).copy())  # putText: 8 bit
        if name == "front":          # brand band high on the left, crackers low on the right, a white badge
            cv2.rectangle(img, (0, int(0.08 * h)), (w, int(0.30 * h)), tuple(yellow.tolist()), -1)
            _text(img, "CRACKERS", (0.05 * w, 0.205 * h), 0.075 * h, (150, 20, 20), 4)
            _text(img, "BAKED SNACK", (0.07 * w, 0.275 * h), 0.035 * h, (150, 20, 20), 2)
            cv2.circle(img, (int(0.80 * w), int(0.38 * h)), int(0.10 * w), tuple(white.tolist()), -1, cv2.LINE_AA)
            _text(img, "NEW", (0.72 * w, 0.395 * h), 0.03 * h, (196, 32, 30), 2)
            for k, (cx, cy, s) in enumerate(((0.62, 0.72, 0.30), (0.33, 0.80, 0.26), (0.78, 0.88, 0.24))):
                cracker(img, cx * w, cy * h, s * w)
            cv2.rectangle(img, (0, int(0.95 * h)), (w, h), tuple(dark_red.tolist()), -1)
        elif name == "back":         # nutrition panel on the left, text lines on the right
            cv2.rectangle(img, (int(0.06 * w), int(0.35 * h)), (int(0.46 * w), int(0.90 * h)), tuple(white.tolist()), -1)
            for k in range(14):
                y = int((0.39 + 0.036 * k) * h)
                cv2.line(img, (int(0.09 * w), y), (int((0.43 if k % 3 else 0.30) * w), y), (30, 30, 30), 1, cv2.LINE_AA)
            for k in range(9):
                y = int((0.40 + 0.05 * k) * h)
                cv2.line(img, (int(0.52 * w), y), (int((0.93 - 0.1 * (k % 2)) * w), y), (250, 230, 200), 2, cv2.LINE_AA)
            cv2.rectangle(img, (0, int(0.05 * h)), (w, int(0.22 * h)), tuple(yellow.tolist()), -1)
            cracker(img, 0.80 * w, 0.14 * h, 0.14 * w)
        elif name in ("left", "right"):  # a yellow stripe at different heights, a bar code on the right side
            y0 = 0.12 if name == "left" else 0.55
            cv2.rectangle(img, (0, int(y0 * h)), (w, int((y0 + 0.12) * h)), tuple(yellow.tolist()), -1)
            if name == "right":
                cv2.rectangle(img, (int(0.15 * w), int(0.78 * h)), (int(0.85 * w), int(0.92 * h)),
                              tuple(white.tolist()), -1)
                xs = rng.integers(int(0.18 * w), int(0.82 * w), 26)
                for x in np.sort(xs):
                    cv2.line(img, (int(x), int(0.80 * h)), (int(x), int(0.90 * h)), (20, 20, 20), 1)
        else:                        # top and bottom: a flap line
            cv2.line(img, (0, h // 2), (w, h // 2), tuple(dark_red.tolist()), 2, cv2.LINE_AA)
        # smooth print variation (a per-pixel noise would triple the PNG's size)
        small = rng.normal(size=(max(2, h // 24), max(2, w // 24))).astype(np.float32)
        return img.astype(np.float64) + cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)[..., None] * 3.0

    return paint


def _cracker_box():
    return _box(_CRACKER_DIMS, 6.0, _cracker_atlas())


def _cracker_texture():
    return _paint_faces(_cracker_atlas(), _cracker_paint(np.random.default_rng(SEED + 2)))


# ----------------------------------------------------------------------------------------- Rubik's cube
_CUBE_MM = 57.0
_CUBE_PX_PER_MM = 4.0
# the standard colour scheme: white opposite yellow, red opposite orange, green opposite blue
_CUBE_COLOURS = {"top": (244, 244, 240), "bottom": (250, 214, 20), "front": (200, 24, 32), "back": (250, 120, 20),
                 "right": (20, 150, 70), "left": (24, 70, 190)}


def _cube_atlas():
    return _box_atlas((_CUBE_MM,) * 3, _CUBE_PX_PER_MM)


def _cube_paint(name, hw):
    """Black plastic with 3 x 3 rounded stickers of the face's colour."""
    h, w = hw
    img = np.full((h, w, 3), 18.0)
    pitch = w / 3
    gap, r = 0.09 * pitch, 0.14 * pitch
    for i in range(3):
        for j in range(3):
            x0, y0 = j * pitch + gap, i * pitch + gap
            x1, y1 = (j + 1) * pitch - gap, (i + 1) * pitch - gap
            col = _CUBE_COLOURS[name]
            for (cx, cy) in ((x0 + r, y0 + r), (x1 - r, y0 + r), (x0 + r, y1 - r), (x1 - r, y1 - r)):
                cv2.circle(img, (int(cx), int(cy)), int(r), col, -1, cv2.LINE_AA)
            cv2.rectangle(img, (int(x0 + r), int(y0)), (int(x1 - r), int(y1)), col, -1)
            cv2.rectangle(img, (int(x0), int(y0 + r)), (int(x1), int(y1 - r)), col, -1)
    return img


def _rubiks_cube():
    return _box((_CUBE_MM,) * 3, 3.0, _cube_atlas())


def _rubiks_cube_texture():
    return _paint_faces(_cube_atlas(), _cube_paint)


# ----------------------------------------------------------------------------------------- apple
_APPLE_R, _APPLE_H = 37.5, 72.0   # mm: equator radius, height without the stem


def _apple_profile(n=60):
    """(r, z) of the apple's surface line from the bottom pole to the top pole (dimpled at both), z from 0."""
    t = np.linspace(0, np.pi, n + 2)[1:-1]
    r = _APPLE_R * np.sin(t) * (1 + 0.10 * np.cos(t)) / 1.0   # the shoulders wider than the base
    z = (_APPLE_H / 2) * (1 - np.cos(t))
    z += 7.0 * np.exp(-(t / 0.45) ** 2) - 8.0 * np.exp(-((np.pi - t) / 0.5) ** 2)   # calyx and stem cavities
    z -= z.min()
    return r, z


def _apple():
    NA = 64
    r, z = _apple_profile()
    phi = 2 * np.pi * np.arange(NA) / NA
    # five faint lobes and a lopsided belly: not a surface of revolution, so its yaw is observable
    k = (1 + 0.025 * np.cos(5 * phi + 0.4)[None, :] * np.sin(np.pi * z / z.max())[:, None]
         + 0.04 * np.cos(phi - 0.7)[None, :] * np.sin(np.pi * z / z.max())[:, None] ** 2)
    rings = np.stack([r[:, None] * k * np.cos(phi), r[:, None] * k * np.sin(phi), np.broadcast_to(z[:, None], k.shape)],
                     -1)
    pole0, pole1 = np.array([0, 0, z[0] - 0.8]), np.array([0, 0, z[-1] - 0.8])
    vco = 0.1 + 0.9 * (np.arange(len(z)) + 1) / (len(z) + 1)      # v in [0.1, 1]; v < 0.08: the stem's rows
    body = tube(rings, pole0, pole1, vco, (0.1, 1.0))
    # stem: a thin curved twig rising from inside the stem cavity
    s = np.linspace(0, 1, 16)
    P = np.stack([5.0 * s ** 2, np.zeros_like(s), z[-1] - 4.0 + 17.0 * s], -1)
    T, Nn, Bv = _frames_planar(P, np.array([0, 1.0, 0]))
    rad = 2.1 - 0.6 * s
    stem = sweep(P, Nn, Bv, rad, rad, 12, pole0=P[0] - T[0], pole1=P[-1] + T[-1] * 0.8,
                 vcoord=np.linspace(0.005, 0.075, len(s)), v_pole=(0.0, 0.08))
    return merge([body, stem])


def _apple_texture(size=512):
    rng = np.random.default_rng(SEED + 3)
    h = w = size
    v = 1.0 - (np.arange(h) + 0.5) / h
    u = (np.arange(w) + 0.5) / w
    red, dark, yellow = np.array([178, 28, 30.0]), np.array([112, 16, 26.0]), np.array([214, 170, 60.0])
    # the sunny side deep red, the other side streaked towards yellow, the cavities yellow-green
    side = 0.5 + 0.5 * np.cos(2 * np.pi * (u - 0.15))[None, :]
    streak = np.clip(_periodic_noise(rng, (h, w), (6, 40), 1.0) + 0.2, 0, 1) * (1 - side)
    img = red + (dark - red) * side[..., None] * 0.6
    img = img * (1 - 0.4 * streak[..., None]) + yellow * 0.4 * streak[..., None]
    cav = (smoothstep(0.88, 0.97, v) + (1 - smoothstep(0.11, 0.18, v)))[:, None, None] * (v[:, None, None] >= 0.09)
    img = img * (1 - 0.7 * cav) + np.array([170, 160, 60.0]) * 0.7 * cav
    img += _periodic_noise(rng, (h, w), (64, 32), 6.0)[..., None] * np.array([1.0, 0.5, 0.4])
    img = _stamp_spots(img, rng, 220, (60, h - 60), (1, 2), [230, 200, 120], 0.6)   # lenticels
    img[v < 0.09] = np.array([96, 70, 38.0])                                          # the stem's rows
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------- LINEMOD can
def _can_body_radius():
    z = [3, 10, 60, 100, 112, 118, 121]
    r = [48.0, 50.0, 50.0, 49.0, 44.0, 34.0, 20.0]
    return PchipInterpolator(z, r)


def _can():
    """A watering can like LINEMOD's 'can': a body on the floor, an arched handle across the top (in the x-z plane),
    a loop grip at the back (-y) and a spout to the front (+y) with a rose at its end."""
    NA = 64
    R = _can_body_radius()
    zs = np.concatenate([[0.0, 0.0], np.linspace(3, 121, 40)])
    rs = np.concatenate([[30.0, 45.0], R(np.linspace(3, 121, 40))])
    phi = 2 * np.pi * np.arange(NA) / NA
    rings = np.stack([rs[:, None] * np.cos(phi), rs[:, None] * np.sin(phi), np.broadcast_to(zs[:, None], (len(zs), NA))],
                     -1)
    body = tube(rings, np.array([0, 0, 0.0]), np.array([0, 0, 123.0]))
    body.c = _can_colours(body.v, "body")
    parts = [body]
    # top handle: a flat band arching over the lid in the x-z plane
    t = np.linspace(np.pi, 2 * np.pi, 40)   # both ends 40 mm out at z = 105, inside the body's shoulder
    P = np.stack([40 * np.cos(t), np.full_like(t, 8.0), 105 - 85 * np.sin(t)], -1)
    T, Nn, Bv = _frames_planar(P, np.array([0, 1.0, 0]))
    hw = np.full(len(t), 6.0)
    parts.append(sweep(P, Nn, Bv, hw, hw * 1.7, 20))
    # back grip: a loop from the body's upper back out to -y and down again
    t = np.linspace(-np.pi / 2, np.pi / 2, 36)
    P = np.stack([np.zeros_like(t), -44 - 38 * np.cos(t), 78 + 30 * np.sin(t)], -1)
    T, Nn, Bv = _frames_planar(P, np.array([1.0, 0, 0]))
    rg = np.full(len(t), 6.5)
    parts.append(sweep(P, Nn, Bv, rg, rg, 20))
    # spout: a tapered tube from low on the front of the body up and out along +y, ending in a flared rose
    s = np.linspace(0, 1, 30)
    P = np.stack([np.zeros_like(s), 30 + 62 * s, 22 + 58 * s + 6 * s ** 2], -1)
    T, Nn, Bv = _frames_planar(P, np.array([1.0, 0, 0]))
    rad = 11.0 - 5.0 * s + 7.0 * smoothstep(0.88, 1.0, s)
    parts.append(sweep(P, Nn, Bv, rad, rad, 24, pole0=P[0] - T[0], pole1=P[-1] + T[-1] * 1.5))
    for p, name in zip(parts[1:], ("handle", "grip", "spout")):
        p.c = _can_colours(p.v, name)
    m = merge(parts)
    # uniform scale to the LINEMOD can's diameter, then centre on the bounding box (the LINEMOD models' frame)
    m.v = m.v * (201.4 / _max_dist(m.v[ConvexHull(m.v).vertices]))
    m.v -= (m.v.min(0) + m.v.max(0)) / 2
    return m


def _can_colours(v, part: str) -> np.ndarray:
    """Light grey plastic (LINEMOD's can is about sRGB (196, 188, 185)), shading by a little seeded noise, a darker
    rose and a blue band round the body so the yaw is visible in colour as well as shape."""
    rng = np.random.default_rng(SEED + 4 + len(part))
    col = np.tile(np.array([198, 190, 186.0]), (len(v), 1)) + rng.normal(0, 3.0, (len(v), 1))
    if part == "body":
        band = smoothstep(52, 55, v[:, 2]) * (1 - smoothstep(70, 73, v[:, 2])) * (v[:, 1] > -20)
        col = col * (1 - band[:, None]) + np.array([60, 96, 170.0]) * band[:, None]
    if part == "spout":
        rose = smoothstep(86, 90, v[:, 1])
        col = col * (1 - rose[:, None]) + np.array([120, 118, 116.0]) * rose[:, None]
    return np.clip(np.rint(col), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------- public API
def _max_dist(p) -> float:
    return float(np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1).max()))


def _centre_bbox(v):
    return v - (v.min(0) + v.max(0)) / 2


def build_meshes() -> dict:
    """The stand-ins in memory, all in millimetres (the OBJ_STANDINS are written in metres), plus the banana's
    centreline-to-texture-v map under '_banana_v_of_s'."""
    banana, v_of_s = _banana()
    hv = banana.v[ConvexHull(banana.v).vertices]
    banana.v = _centre_bbox(banana.v) * (190.0 / _max_dist(hv))   # YCB banana: 190 mm stem to tip
    pitcher = _pitcher()
    return {"banana": banana, "pitcher": pitcher, "cat": _cat(), "mouse": _mouse(), "can": _can(),
            "cracker_box": _cracker_box(), "rubiks_cube": _rubiks_cube(), "apple": _apple(),
            "_banana_v_of_s": v_of_s}


def _encode_all() -> dict[str, bytes]:
    m = build_meshes()
    files: dict[str, bytes] = {}
    textures = {"banana": lambda: _banana_texture(m["_banana_v_of_s"]), "pitcher": _pitcher_texture,
                "cracker_box": _cracker_texture, "rubiks_cube": _rubiks_cube_texture, "apple": _apple_texture}
    for name in OBJ_STANDINS:
        s, tex = m[name], textures[name]()
        files[f"{name}.obj"] = _obj_bytes(name, mm_to_m(s.v), vertex_normals(s.v, s.f), s.uv, s.f, s.ft)
        files[f"{name}.mtl"] = _mtl_bytes(name)
        files[f"{name}.png"] = _png_bytes(tex)
    for name in PLY_STANDINS:
        s = m[name]
        files[f"{name}.ply"] = rounded_ply_bytes(s.v, s.f, s.c, vertex_normals(s.v, s.f))
    return files


def generate_standins(out_dir) -> dict[str, Path]:
    """Write all stand-ins into `out_dir` (atomically, file by file); returns name -> mesh file path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for fname, data in _encode_all().items():
        write_bytes_atomic(out_dir / fname, data)
    return {name: out_dir / st.file for name, st in STANDINS.items()}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or argv[0] in ("-h", "--help"):
        print("usage: python scenes/make_standins.py OUT_DIR", file=sys.stderr)
        return 2
    for name, path in generate_standins(argv[0]).items():
        print(f"{name}: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
