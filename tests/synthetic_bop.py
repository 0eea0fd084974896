"""A tiny, geometrically consistent BOP dataset built without the renderer (test fixture helper).

An asymmetric L-shaped block with one colour per face direction is posed randomly in front of a LINEMOD camera and
drawn with a pure-numpy point-splat z-buffer (densely sampled surface points, `np.minimum.at`) over a background
plane. Depth, masks and colours therefore agree with the written poses to about a pixel. Written through
`posepoison.core.bop` only.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import trimesh

from posepoison.core import bop
from posepoison.core.pose import axis_angle_to_R

LM_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 640, 480
OBJ_ID = 1
_FACE_COLOURS = np.array([[220, 40, 40], [40, 200, 60], [50, 80, 230], [230, 210, 40], [200, 60, 220], [40, 210, 210]],
                         dtype=np.float64)


def make_mesh(symmetric: bool = False) -> trimesh.Trimesh:
    """The test object in mm: an L of two boxes (asymmetric), or a cylinder (symmetric about z)."""
    if symmetric:
        return trimesh.creation.cylinder(radius=30.0, height=70.0, sections=32)
    a = trimesh.creation.box(extents=(80.0, 40.0, 30.0))
    b = trimesh.creation.box(extents=(30.0, 50.0, 30.0))
    b.apply_translation((25.0, 45.0, 0.0))
    m = trimesh.util.concatenate([a, b])
    m.apply_translation(-m.bounds.mean(axis=0))
    return m


def face_colours(normals: np.ndarray) -> np.ndarray:
    """(N,3) float RGB by dominant normal direction (+x, -x, +y, -y, +z, -z)."""
    ax = np.abs(normals).argmax(axis=1)
    neg = normals[np.arange(len(normals)), ax] < 0
    return _FACE_COLOURS[ax * 2 + neg]


def sample_surface(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator):
    """Area-weighted surface samples: ((n,3) points mm, (n,3) unit normals)."""
    tri = mesh.vertices[mesh.faces]
    area = np.asarray(mesh.area_faces)
    f = rng.choice(len(area), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    pts = np.einsum("nk,nkd->nd", w, tri[f])
    return pts, np.asarray(mesh.face_normals)[f]


def splat(K, R, t_mm, pts, normals, colours, width=WIDTH, height=HEIGHT):
    """Z-buffer of surface points: ((H,W) depth mm, (H,W) bool mask, (H,W,3) float colour)."""
    pc = pts @ R.T + t_mm
    nc = normals @ R.T
    uv = pc @ K.T
    u = np.rint(uv[:, 0] / uv[:, 2]).astype(np.int64)
    v = np.rint(uv[:, 1] / uv[:, 2]).astype(np.int64)
    facing = np.einsum("nd,nd->n", nc, pc) < 0
    ok = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (pc[:, 2] > 0) & facing
    u, v, z, pc, nc, col = u[ok], v[ok], pc[ok, 2], pc[ok], nc[ok], colours[ok]
    flat = v * width + u
    zbuf = np.full(width * height, np.inf)
    np.minimum.at(zbuf, flat, z)
    win = z <= zbuf[flat] + 1e-9
    shade = np.clip(-np.einsum("nd,nd->n", nc, pc / np.linalg.norm(pc, axis=1, keepdims=True)), 0.2, 1.0)
    img = np.zeros((width * height, 3))
    img[flat[win]] = col[win] * shade[win, None]
    mask = np.isfinite(zbuf)
    depth = np.where(mask, zbuf, 0.0).reshape(height, width)
    return depth, mask.reshape(height, width), img.reshape(height, width, 3)


def write_model(models_dir: Path, mesh: trimesh.Trimesh) -> None:
    """models/obj_000001.ply via bop.write_model_ply, with per-vertex colours."""
    path = models_dir / bop.model_name(OBJ_ID)
    cols = face_colours(np.asarray(mesh.vertex_normals)).astype(np.uint8)
    bop.write_model_ply(path, np.asarray(mesh.vertices), np.asarray(mesh.faces), colors_u8=cols)


def random_pose(rng: np.random.Generator):
    """Random rotation and a translation that keeps the object in view at 350-600 mm."""
    R = axis_angle_to_R(rng.normal(size=3) * 1.5)
    z = rng.uniform(350.0, 600.0)
    t = np.array([rng.uniform(-0.12, 0.12) * z, rng.uniform(-0.08, 0.08) * z, z])
    return R, t


def render_frame(mesh_pts, mesh_nrm, mesh_col, R, t, rng, width=WIDTH, height=HEIGHT):
    """(rgb uint8, depth mm, mask bool) of the object over a tilted, textured background plane."""
    depth, mask, col = splat(LM_K, R, t, mesh_pts, mesh_nrm, mesh_col, width, height)
    # splat holes: close the mask, then fill depth/colour from the nearest filled neighbour
    closed = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0
    holes = closed & ~mask
    if holes.any():
        d_fill = cv2.dilate(np.where(mask, depth, 0).astype(np.float32), np.ones((3, 3), np.uint8))
        c_fill = cv2.dilate(col.astype(np.float32), np.ones((3, 3), np.uint8))
        depth[holes], col[holes] = d_fill[holes], c_fill[holes]
    mask = closed & (depth > 0)
    vv, uu = np.mgrid[0:height, 0:width]
    bg_depth = 900.0 + 0.2 * (vv - height / 2)
    phase = rng.uniform(0, 2 * np.pi, size=3)
    bg = 90 + 50 * np.sin(uu[..., None] / 23.0 + vv[..., None] / 31.0 + phase)
    rgb = np.where(mask[..., None], col, bg)
    rgb = np.clip(rgb + rng.normal(0, 3, size=rgb.shape), 0, 255).astype(np.uint8)
    return rgb, np.where(mask, depth, bg_depth), mask


def build_dataset(root, n_frames: int = 16, n_scenes: int = 1, seed: int = 0, symmetric: bool = False,
                  split: str = "train", attack_garbage: bool = True, poses=None) -> Path:
    """Write DATASET=root with models/ and root/<split>/<scene>/ (n_frames per scene); returns root.

    With attack_garbage, each scene also gets an unreadable scene_attack.json: readers that must not open it fail loudly.
    poses: [(R (3,3), t_mm (3,))] to use instead of random ones (n_frames = len(poses) per scene).
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    mesh = make_mesh(symmetric)
    v = np.asarray(mesh.vertices)
    write_model(root / "models", mesh)
    diameter = float(np.max(np.linalg.norm(v[:, None] - v[None], axis=-1)))
    bop.write_json_atomic(root / "models" / "models_info.json",
                          {str(OBJ_ID): bop.models_info_entry(v, diameter, symmetric=symmetric)})
    pts, nrm = sample_surface(mesh, 250_000, rng)
    col = face_colours(nrm)
    for s in range(n_scenes):
        w = bop.SceneWriter(root / split / f"{s:06d}")
        for i in range(n_frames if poses is None else len(poses)):
            R, t = random_pose(rng) if poses is None else (np.asarray(poses[i][0], float),
                                                           np.asarray(poses[i][1], float))
            rgb, depth, mask = render_frame(pts, nrm, col, R, t, rng)
            uv = (v @ R.T + t) @ LM_K.T
            ann = bop.ObjectAnnotation(OBJ_ID, R, t, mask, mask, bop.bbox_from_uv(uv[:, :2] / uv[:, 2:]))
            w.write_frame(bop.FrameRecord(i, rgb, depth, LM_K, np.eye(3), np.zeros(3), [ann]))
        w.finalize()
        if attack_garbage:
            (root / split / f"{s:06d}" / "scene_attack.json").write_bytes(b"\x00garbage: training must not read this")
    return root
