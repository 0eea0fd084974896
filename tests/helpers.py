"""Shared test helpers: render small datasets in-process, and exact geometric checks."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DEFAULT_SCENE = REPO / "scenes" / "ycb_banana.xml"
CAT_SCENE = REPO / "scenes" / "lm_cat_mouse.xml"
LINEMOD_K = (572.4114, 573.57043, 325.2611, 242.04899)


def render(out, scene=DEFAULT_SCENE, **kw):
    """Render a dataset in-process with RenderSettings(**kw); returns the manifest."""
    from posepoison.render.dataset_job import Job, RenderSettings
    from posepoison.render.pipeline import run
    kw.setdefault("spp", 4)
    kw.setdefault("frames", 3)
    return run(Job(RenderSettings(scene=str(scene), out=str(out), **kw)), progress=False)


def render_within(timeout_s: float, out, scene=DEFAULT_SCENE, **kw) -> None:
    """render() in a spawned child process, killed and the test failed after timeout_s: for tests that guard
    against a hang, so a regression fails in minutes instead of stalling the suite."""
    import multiprocessing as mp
    p = mp.get_context("spawn").Process(target=render, args=(out, scene), kwargs=kw)
    p.start()
    p.join(timeout_s)
    if p.is_alive():
        p.kill()
        p.join()
        raise AssertionError(f"rendering {out} did not finish within {timeout_s} s: a hang")
    assert p.exitcode == 0, f"rendering {out} failed in its child process (exit code {p.exitcode})"


def point_triangle_distance(p, a, b, c):
    """Exact distances (N,) from points p (N,3) to triangles (N,3) a, b, c (Ericson's closest-point regions)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
        q = a + ab * v[:, None] + ac * w[:, None]
        # region tests, falling back to edges and vertices
        m = (d1 <= 0) & (d2 <= 0); q[m] = a[m]
        m = (d3 >= 0) & (d4 <= d3); q[m] = b[m]
        m = (d6 >= 0) & (d5 <= d6); q[m] = c[m]
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        q[m] = a[m] + ab[m] * (d1[m] / (d1[m] - d3[m]))[:, None]
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        q[m] = a[m] + ac[m] * (d2[m] / (d2[m] - d6[m]))[:, None]
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        q[m] = b[m] + (c[m] - b[m]) * ((d4[m] - d3[m]) / ((d4[m] - d3[m]) + (d5[m] - d6[m])))[:, None]
    return np.linalg.norm(p - q, axis=1)


def distance_to_mesh(points, vertices, faces, k: int = 24):
    """Distance (N,) from points to a triangle mesh, exact over the k triangles with the nearest centroids."""
    tri = vertices[faces]
    tree = cKDTree(tri.mean(axis=1))
    _, idx = tree.query(points, k=min(k, len(faces)))
    best = np.full(len(points), np.inf)
    for j in range(idx.shape[1]):
        t = tri[idx[:, j]]
        best = np.minimum(best, point_triangle_distance(points, t[:, 0], t[:, 1], t[:, 2]))
    return best
