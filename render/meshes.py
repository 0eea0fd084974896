"""Object meshes as plain arrays (trimesh, no mitsuba): loading in the model frame, colours, diameter,
stable resting poses, and conversion of glTF/STL files into PLY for Mitsuba."""
from __future__ import annotations

import hashlib
import io
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from posepoison.core.bop import write_bytes_atomic
from posepoison.core.colour import srgb_to_linear
from posepoison.core.units import m_to_mm


@dataclass
class ModelMesh:
    vertices_m: np.ndarray          # (N,3) model frame, metres
    faces: np.ndarray               # (F,3)
    colors_u8: np.ndarray | None    # (N,3) per-vertex RGB (textures sampled at the vertices)

    @property
    def vertices_mm(self) -> np.ndarray:
        return m_to_mm(self.vertices_m)


class MeshError(ValueError):
    """A mesh file that cannot be used; the message names the file, what is wrong and the fix."""


_REEXPORT = "re-export the mesh or copy it again"


def read_trimesh(path, **kw):
    """trimesh.load(path, process=False) with every failure raised as MeshError naming the file (trimesh's own
    messages, such as 'Not a ply file!', name neither the file nor the fix)."""
    path = Path(path)
    if path.is_dir():
        raise MeshError(f"mesh {path} is a directory; give the mesh file itself (OBJ, PLY, glTF/GLB or STL)")
    if not path.is_file():
        raise MeshError(f"mesh file {path} does not exist; fix the path")
    if path.stat().st_size == 0:
        raise MeshError(f"mesh file {path} is empty (0 bytes); {_REEXPORT}")
    fmt = path.suffix.lstrip(".").upper() or "mesh"
    header = _ply_header(path) if fmt == "PLY" else None
    if fmt == "PLY" and header is None:
        raise MeshError(f"mesh file {path} is not a PLY file or its header is cut off (no 'ply' ... 'end_header'); "
                        f"{_REEXPORT}")
    try:
        loaded = trimesh.load(str(path), process=False, **kw)
    except Exception as e:  # any parser failure is a damaged file here; keep trimesh's words as the detail
        raise MeshError(f"mesh file {path} could not be read as {fmt} ({type(e).__name__}: {e}): it is damaged, "
                        f"truncated or not a valid {fmt} file; {_REEXPORT}") from None
    if header is not None:
        _check_ply_counts(path, loaded, header)
    return loaded


def _ply_header(path) -> str | None:
    """The text of a PLY header ('ply' to 'end_header'), None if the file does not hold one."""
    with open(path, "rb") as f:
        head = f.read(65536)
    if not head.startswith(b"ply") or b"end_header" not in head:
        return None
    return head.split(b"end_header", 1)[0].decode("ascii", errors="replace")


def _check_ply_counts(path, loaded, header: str) -> None:
    """A PLY cut inside its data (ASCII ones load without complaint) holds fewer elements than its header declares."""
    declared = dict((m.group(1), int(m.group(2))) for m in re.finditer(r"element\s+(\w+)\s+(\d+)", header))
    parts = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    n_v = sum(len(getattr(p, "vertices", ())) for p in parts)
    n_f = sum(len(getattr(p, "faces", ())) for p in parts)
    # polygons are split into triangles, so more faces than declared is fine; fewer means the data stops early
    for what, n, want in (("vertices", n_v, declared.get("vertex", 0)), ("faces", n_f, declared.get("face", 0))):
        if n < want:
            raise MeshError(f"mesh file {path} is truncated: its header declares {want} {what}, the file holds {n}; "
                            f"{_REEXPORT}")


def load_model_mesh(path, unit_scale: float) -> ModelMesh:
    """Mesh file (OBJ/PLY/glTF/STL) scaled by `unit_scale` into metres, in the file's own frame.

    Raises MeshError naming the file when it is missing, a directory, damaged, truncated or holds no triangles."""
    loaded = read_trimesh(path)
    parts = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    parts = [p for p in parts if isinstance(p, trimesh.Trimesh) and len(p.faces)]
    if not parts:
        raise MeshError(f"mesh file {path} holds no triangles (damaged, truncated, not a mesh of its suffix's "
                        f"format, or a point cloud); re-export the mesh with its faces or copy it again")
    verts, faces, cols, off = [], [], [], 0
    for p in parts:
        verts.append(np.asarray(p.vertices, dtype=np.float64))
        faces.append(np.asarray(p.faces, dtype=np.int64) + off)
        cols.append(_vertex_colors(p, path))
        off += len(p.vertices)
    colors = None if any(c is None for c in cols) else np.concatenate(cols)
    verts, faces = np.concatenate(verts), np.concatenate(faces)
    if not np.isfinite(verts).all():
        raise MeshError(f"mesh file {path} has non-finite vertex coordinates (NaN or inf); {_REEXPORT}")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise MeshError(f"mesh file {path} has faces that refer to vertex {int(faces.max())}, but it holds only "
                        f"{len(verts)} vertices; {_REEXPORT}")
    return ModelMesh(verts * float(unit_scale), faces, colors)


def _vertex_colors(mesh: trimesh.Trimesh, path) -> np.ndarray | None:
    """(N,3) uint8 colours of a mesh part: its texture sampled at the vertices, vertex colours, or its material colour."""
    vis = mesh.visual
    n = len(mesh.vertices)
    if vis.kind == "texture":
        uv = getattr(vis, "uv", None)
        if uv is not None and len(uv) == n and Path(path).suffix.lower() == ".obj":
            tex, _ = read_mtl_texture(path)
            if tex is not None:
                return sample_texture(tex, np.asarray(uv))
        mat = getattr(vis, "material", None)
        base = getattr(mat, "baseColorFactor", None)
        if base is None:
            base = getattr(mat, "main_color", None)
        if base is not None:
            return np.tile(np.asarray(base)[:3].astype(np.uint8), (n, 1))
        return None
    if vis.kind in ("vertex", "face"):
        vc = np.asarray(vis.vertex_colors)
        if len(vc) == n:
            return vc[:, :3].astype(np.uint8)
    return None


def sample_texture(image_path, uv: np.ndarray) -> np.ndarray:
    """(N,3) uint8 colours of a texture image at OBJ texture coordinates (N,2) (v = 0 at the image bottom)."""
    import cv2
    img = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"texture {image_path} could not be read")
    h, w = img.shape[:2]
    x = np.clip(np.rint((uv[:, 0] % 1.0) * w - 0.5), 0, w - 1).astype(int)
    y = np.clip(np.rint((1.0 - uv[:, 1] % 1.0) * h - 0.5), 0, h - 1).astype(int)
    return img[y, x, ::-1].copy()


def hull_vertices(vertices: np.ndarray) -> np.ndarray:
    """The (K,3) vertices of the convex hull of (N,3) points (all of them for flat or degenerate sets): every
    support value, bounding box and projected box of the points is theirs."""
    from scipy.spatial import ConvexHull
    v = np.asarray(vertices, dtype=np.float64)
    try:
        return v[ConvexHull(v).vertices]
    except Exception:  # flat or degenerate point sets: all vertices
        return v


def diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (BOP's diameter): exact, over the convex hull's vertices."""
    hull = hull_vertices(vertices)
    best = 0.0
    for i in range(0, len(hull), 1024):  # blocks bound the memory of the pairwise distances
        d2 = ((hull[i:i + 1024, None, :] - hull[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


def stable_rotations(vertices_m: np.ndarray, faces: np.ndarray, min_prob: float = 0.02, max_poses: int = 8,
                     cache_dir=None):
    """Rotations (K,3,3) that rest the model on a horizontal plane (z up) and their probabilities (K,).

    Uses trimesh's quasi-static analysis on the convex hull; low-probability poses (balanced on an edge) are dropped.
    The analysis takes 0.3 to 5 s a mesh (pure Python), so its result is cached under cache_dir (default
    cache_root()/stable) keyed by the mesh's bytes, the arguments and the trimesh version: every process and worker
    that meets the same mesh reads the same arrays back."""
    from .cache import cache_root
    v = np.ascontiguousarray(vertices_m, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    key = hashlib.sha256(b"|".join([v.tobytes(), f.tobytes(), repr((min_prob, max_poses)).encode(),
                                    trimesh.__version__.encode()])).hexdigest()[:24]
    path = Path(cache_dir) if cache_dir is not None else cache_root() / "stable"
    path = path / f"{key}.npz"
    if path.is_file():
        try:
            with np.load(path) as z:
                return z["R"], z["p"]
        except (OSError, ValueError, KeyError, EOFError):
            pass  # damaged entry: computed again and replaced below
    Rs, p = _stable_rotations(v, f, min_prob, max_poses)
    buf = io.BytesIO()
    np.savez(buf, R=Rs, p=p)
    write_bytes_atomic(path, buf.getvalue(), fault_hook=False)
    return Rs, p


def _stable_rotations(vertices_m, faces, min_prob, max_poses):
    mesh = trimesh.Trimesh(vertices_m, faces, process=True)
    transforms, probs = trimesh.poses.compute_stable_poses(mesh, n_samples=1)
    keep = np.argsort(-probs)[:max_poses]
    keep = [k for k in keep if probs[k] >= min_prob] or [int(np.argmax(probs))]
    Rs = np.stack([transforms[k][:3, :3] for k in keep])
    p = probs[keep] / probs[keep].sum()
    return Rs, p


def obj_mtl_files(obj_path) -> list[Path]:
    """The MTL files an OBJ names (`mtllib` lines, relative to the OBJ), in order; they may not exist."""
    obj_path = Path(obj_path)
    return [obj_path.parent / line.split(None, 1)[1].strip()
            for line in obj_path.read_text(errors="replace").splitlines()
            if line.startswith("mtllib") and len(line.split(None, 1)) == 2]


def read_mtl_texture(obj_path) -> tuple[Path | None, tuple[float, float, float] | None]:
    """The first map_Kd image and Kd colour of an OBJ's MTL file (either may be None)."""
    mtl = next(iter(obj_mtl_files(obj_path)), None)
    if mtl is None or not mtl.exists():
        return None, None
    tex, kd = None, None
    for line in mtl.read_text(errors="replace").splitlines():
        parts = line.strip().split()
        if not parts:
            continue
        if parts[0] == "map_Kd" and tex is None:
            cand = mtl.parent / parts[-1]
            tex = cand if cand.exists() else None
        elif parts[0] == "Kd" and kd is None and len(parts) >= 4:
            kd = tuple(float(x) for x in parts[1:4])
    return tex, kd


def ply_has_vertex_colors(path) -> bool:
    head = Path(path).read_bytes()[:4096].split(b"end_header")[0].decode(errors="replace")
    return "property uchar red" in head or "property float red" in head


def convert_to_ply(path, cache_dir) -> Path:
    """Convert a glTF/STL/OFF mesh into a PLY with vertex colours (no alpha) under cache_dir; cached by content hash."""
    from posepoison.core.bop import write_model_ply
    path = Path(path)
    h = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    out = Path(cache_dir) / f"{path.stem}-{h}.ply"
    if not out.exists():
        m = load_model_mesh(path, 1.0)
        cols = m.colors_u8 if m.colors_u8 is not None else np.full((len(m.vertices_m), 3), 160, np.uint8)
        write_model_ply(out, m.vertices_m, m.faces, cols)
    return out


def linear_color_ply(path, cache_dir) -> Path:
    """A copy of a vertex-coloured PLY with colours decoded from sRGB to linear floats, which is what Mitsuba's
    mesh_attribute texture expects (it neither rescales nor decodes uchar colours); cached by content hash."""
    from posepoison.core.bop import ply_bytes, write_bytes_atomic
    path = Path(path)
    h = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    out = Path(cache_dir) / f"{path.stem}-{h}-linear.ply"
    if not out.exists():
        m = read_trimesh(path, force="mesh")
        head = path.read_bytes()[:4096].split(b"end_header")[0]
        normals = np.asarray(m.vertex_normals) if b"property float nx" in head else None
        cols = srgb_to_linear(np.asarray(m.visual.vertex_colors)[:, :3]).astype(np.float32)
        write_bytes_atomic(out, ply_bytes(np.asarray(m.vertices), np.asarray(m.faces), cols, normals))
    return out
