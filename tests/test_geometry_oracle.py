"""An independent z-buffer oracle for the geometry pass: per-pixel depth, amodal and visible masks, and 0 where
nothing is hit, rebuilt from the written dataset alone (models/*.ply, scene_gt.json, scene_attack.json,
scene_camera.json) by casting one ray per pixel centre with trimesh.

Nothing of posepoison's geometry code is used (no back-projection, ray casting or pose helpers): files are read with
cv2/json/trimesh, the pixel-to-ray formula is K^-1 [u, v, 1] with pixel centres at integer (u, v) (BOP/OpenCV), and
the intrinsics are strongly anisotropic (fy = 1.3 fx) with an off-centre principal point, so a swapped fx/fy, a
half-pixel shift or a cx/cy mix-up shows as wrong pixels. Frames are triggered with the anywhere-visible policy, so
the trigger occludes the target in some of them (asserted, so the occlusion checks are not vacuous).
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from trimesh import intersections
from trimesh import triangles as triangles_mod
from trimesh.constants import tol

from posepoison.attack.placement import PlacementPolicy

from helpers import DEFAULT_SCENE, REPO, render

SIZE = (120, 90)                       # W, H: small frames, the objects still 20 to 60 px across
K_ANISO = (120.0, 156.0, 50.0, 34.0)   # fx, fy = 1.3 fx, principal point 9.5 and 10.5 px off the image centre
# Depth is stored as uint16 in 0.1 mm steps: rounding is off by at most 0.05 mm; Mitsuba traces float32 rays in
# metres (ulp 6e-8 m at 1 m, i.e. 6e-5 mm), so 0.001 mm of slack covers it (measured: at most 0.05010 mm).
DEPTH_TOL_MM = 0.05 + 0.001
TABLE_HALF_MM = 900.0                  # scenes/ycb_banana.xml: rectangle scaled 0.9 at z = 0
# scenes/ycb_banana.xml's key light: a 0.5 m square centred at (0.3, -0.4, 1.4) m, moved up to 0.15 m in x and y per
# frame (LightConfig.position_jitter_m); the oracle proves no pixel ray can reach it instead of modelling it.
KEY_LIGHT_BOX_M = ((0.3 - 0.25 - 0.15, 0.3 + 0.25 + 0.15), (-0.4 - 0.25 - 0.15, -0.4 + 0.25 + 0.15), 1.4)

BARE_XML = """<scene version="3.0.0">
    <shape type="obj" id="target"><string name="filename" value="{standins}/pitcher.obj"/></shape>
    <shape type="obj" id="trigger"><string name="filename" value="{standins}/banana.obj"/></shape>
    <emitter type="constant"><rgb name="radiance" value="1.0"/></emitter>
</scene>
"""


def pixel_rays(K: np.ndarray, W: int, H: int) -> np.ndarray:
    """(H*W, 3) camera-frame ray directions with z = 1 through the pixel centres (u, v) = (col, row), row-major."""
    v, u = np.mgrid[0:H, 0:W]
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)]).astype(np.float64)
    return np.linalg.solve(K, pix).T


def candidate_pairs(tri_mm: np.ndarray, K: np.ndarray, W: int, H: int):
    """(ray index, triangle index) pairs that may intersect: a triangle in front of the camera only meets the rays
    of the pixel centres inside its projected box; one reaching behind the camera (the table) meets every ray."""
    front = np.all(tri_mm[..., 2] > 0, axis=1)
    uvw = tri_mm[front] @ K.T
    uv = uvw[..., :2] / uvw[..., 2:]
    lo = np.clip(np.floor(uv.min(axis=1)), 0, [W, H]).astype(np.int64)
    hi = np.clip(np.ceil(uv.max(axis=1)), -1, [W - 1, H - 1]).astype(np.int64)
    n_u, n_v = np.maximum(hi - lo + 1, 0).T
    count = n_u * n_v
    tri_ix = np.repeat(np.nonzero(front)[0], count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)  # position inside each triangle's box
    nu, l = np.repeat(n_u, count), np.repeat(lo, count, axis=0)
    ray_ix = (l[:, 1] + k // np.maximum(nu, 1)) * W + l[:, 0] + k % np.maximum(nu, 1)
    back = np.nonzero(~front)[0]
    ray_ix = np.r_[ray_ix, np.tile(np.arange(W * H), len(back))]
    tri_ix = np.r_[tri_ix, np.repeat(back, W * H)]
    return ray_ix, tri_ix


def ray_hits_z_mm(tri_mm: np.ndarray, K: np.ndarray, W: int, H: int):
    """Every hit in front of the camera of the pixel-centre rays with a triangle soup (T,3,3) in camera mm:
    (ray index, z mm). The narrow phase is trimesh's ray_triangle_id (what mesh.ray.intersects_location runs:
    line-plane intersection, then barycentric containment with its tolerance); its rtree broad phase (rtree is not
    installed here or on CI, and an axis-aligned box per oblique ray holds thousands of triangles) is replaced by
    candidate_pairs."""
    dirs = pixel_rays(K, W, H)
    ray_ix, tri_ix = candidate_pairs(tri_mm, K, W, H)
    normals = np.zeros((len(tri_mm), 3))
    n, ok_tri = triangles_mod.normals(tri_mm)
    normals[ok_tri] = n
    keep = ok_tri[tri_ix]  # degenerate triangles have no area to hit
    ray_ix, tri_ix = ray_ix[keep], tri_ix[keep]
    loc, ok = intersections.planes_lines(tri_mm[tri_ix, 0], normals[tri_ix], np.zeros((len(ray_ix), 3)), dirs[ray_ix])
    bary = triangles_mod.points_to_barycentric(tri_mm[tri_ix[ok]], loc)
    inside = np.all(bary > -tol.zero, axis=1) & np.all(bary < 1 + tol.zero, axis=1) & (loc[:, 2] > 0)
    return ray_ix[ok][inside], loc[inside, 2]


def to_camera(vertices_mm, R, t_mm):
    return np.asarray(vertices_mm, np.float64) @ np.reshape(R, (3, 3)).T + np.asarray(t_mm, np.float64)


def load_model_mm(root: Path, obj_id: int):
    m = trimesh.load(root / "models" / f"obj_{obj_id:06d}.ply", process=False)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def oracle(root: Path, scene_dir: Path, im_id: int, with_table: bool) -> dict:
    """Z-buffer of frame im_id from its files: depth mm (H,W) of the nearest hit (0: none), the nearest hit's role
    ('' none), per-role any-hit masks."""
    gt = json.loads((scene_dir / "scene_gt.json").read_text())[str(im_id)]
    cam = json.loads((scene_dir / "scene_camera.json").read_text())[str(im_id)]
    att = json.loads((scene_dir / "scene_attack.json").read_text())[str(im_id)]
    K = np.reshape(cam["cam_K"], (3, 3))
    W, H = SIZE
    dirs = pixel_rays(K, W, H)
    objects = {"target": (gt[0]["obj_id"], att["true_cam_R_m2c"], att["true_cam_t_m2c"])}
    if att["triggered"]:
        tr = att["trigger"]
        objects["trigger"] = (tr["obj_id"], tr["cam_R_m2c"], tr["cam_t_m2c"])
    tris = {}
    for role, (obj_id, R, t) in objects.items():
        v, f = load_model_mm(root, obj_id)
        tris[role] = to_camera(v, R, t)[f]
    R_w2c, t_w2c = np.reshape(cam["cam_R_w2c"], (3, 3)), np.asarray(cam["cam_t_w2c"], np.float64)
    if with_table:
        a = TABLE_HALF_MM
        quad = np.array([[-a, -a, 0], [a, -a, 0], [a, a, 0], [-a, a, 0]], np.float64)
        tris["table"] = to_camera(quad, R_w2c, t_w2c)[[[0, 1, 2], [0, 2, 3]]]
        assert_key_light_out_of_reach(R_w2c, t_w2c, dirs)
    depth = np.full(W * H, np.inf)
    nearest = np.full(W * H, "", dtype=object)
    amodal = {}
    for role, tri in tris.items():
        ray, z = ray_hits_z_mm(tri, K, W, H)
        zmin = np.full(W * H, np.inf)
        np.minimum.at(zmin, ray, z)
        amodal[role] = np.isfinite(zmin).reshape(H, W)
        nearer = zmin < depth
        depth[nearer], nearest[nearer] = zmin[nearer], role
    depth[~np.isfinite(depth)] = 0.0
    return {"depth": depth.reshape(H, W), "nearest": nearest.reshape(H, W), "amodal": amodal, "K": K}


def assert_key_light_out_of_reach(R_w2c, t_w2c_mm, dirs_cam):
    """Every pixel ray that climbs to the key light's height crosses it outside the light's reachable box."""
    centre_w = -R_w2c.T @ t_w2c_mm / 1000.0
    d_w = dirs_cam @ R_w2c  # rows: R_c2w @ d
    (x0, x1), (y0, y1), z = KEY_LIGHT_BOX_M
    assert centre_w[2] < z
    up = d_w[:, 2] > 0
    s = (z - centre_w[2]) / d_w[up, 2]
    p = centre_w + s[:, None] * d_w[up]
    inside = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
    assert not inside.any(), "a pixel ray may reach the key light, which the oracle does not model"


def read_frame(scene_dir: Path, im_id: int, depth_scale: float) -> dict:
    rd = lambda p: cv2.imread(str(scene_dir / p), cv2.IMREAD_UNCHANGED)
    out = {"depth": rd(f"depth/{im_id:06d}.png").astype(np.float64) * depth_scale,
           "amodal": {"target": rd(f"mask/{im_id:06d}_000000.png") > 0},
           "visib": {"target": rd(f"mask_visib/{im_id:06d}_000000.png") > 0}}
    if (scene_dir / f"mask/{im_id:06d}_trigger.png").exists():
        out["amodal"]["trigger"] = rd(f"mask/{im_id:06d}_trigger.png") > 0
        out["visib"]["trigger"] = rd(f"mask_visib/{im_id:06d}_trigger.png") > 0
    return out


def frames_with_oracle(root: Path, with_table: bool) -> list:
    frames = []
    for sd in sorted(p for p in (root / "train").iterdir() if p.is_dir()):
        cams = json.loads((sd / "scene_camera.json").read_text())
        for k in sorted(cams, key=int):
            i = int(k)
            frames.append((f"{sd.name}/{i}", oracle(root, sd, i, with_table),
                           read_frame(sd, i, cams[k]["depth_scale"])))
    return frames


def render_aniso(out: Path, scene: Path, seed: int):
    render(out, scene=scene, frames=4, test_frames=0, spp=1, K=K_ANISO, size=SIZE, poison_rate=1.0, seed=seed,
           trigger_policy=PlacementPolicy(policy="anywhere-visible", min_trigger_px=40))


@pytest.fixture(scope="module", params=["ycb_banana", "bare"])
def frames(request, tmp_path_factory):
    """(name, oracle, rendered) of 4 triggered frames of the shipped scene (target, trigger, table) or of a scene
    holding only the target and trigger (most pixels hit nothing)."""
    base = tmp_path_factory.mktemp(request.param)
    if request.param == "bare":
        scene = base / "bare.xml"
        scene.write_text(BARE_XML.format(standins=REPO / "scenes" / "standins"))
        render_aniso(base / "out", scene, seed=2)
        return frames_with_oracle(base / "out", with_table=False)
    render_aniso(base / "out", DEFAULT_SCENE, seed=2)
    return frames_with_oracle(base / "out", with_table=True)


def test_frames_use_the_anisotropic_K(frames):
    for name, o, r in frames:
        K = o["K"]
        assert (K[0, 0], K[1, 1], K[0, 2], K[1, 2]) == K_ANISO and K[0, 1] == 0, name
        assert r["depth"].shape == (SIZE[1], SIZE[0]), name
        assert set(r["amodal"]) == set(r["visib"]) == {"target", "trigger"}, f"{name}: every frame is triggered"


def test_depth_is_the_nearest_hit_within_the_storage_step(frames):
    for name, o, r in frames:
        hit = o["depth"] > 0
        err = np.abs(r["depth"] - o["depth"])[hit]
        assert err.max() <= DEPTH_TOL_MM, f"{name}: depth off the nearest hit by up to {err.max():.4f} mm"


def test_depth_is_zero_exactly_where_no_ray_hits(frames):
    n_empty = 0
    for name, o, r in frames:
        empty = o["depth"] == 0
        n_empty += int(empty.sum())
        assert np.array_equal(r["depth"] == 0, empty), \
            f"{name}: {int(((r['depth'] == 0) != empty).sum())} pixels disagree on 'no hit'"
    if not any("table" in o["amodal"] for _, o, _ in frames):  # the bare scene: most rays hit nothing
        assert n_empty > 0.5 * len(frames) * SIZE[0] * SIZE[1]


def test_amodal_masks_are_any_hit_of_the_object(frames):
    for name, o, r in frames:
        for role, m in r["amodal"].items():
            extra, missing = int((m & ~o["amodal"][role]).sum()), int((~m & o["amodal"][role]).sum())
            assert extra == missing == 0, f"{name} {role}: amodal mask differs from the ray casts ({extra} extra, " \
                                          f"{missing} missing pixels)"


def test_visible_masks_are_the_nearest_hit_including_occlusion_by_the_trigger(frames):
    occluded_px = 0
    for name, o, r in frames:
        for role, m in r["visib"].items():
            bad = m != (o["nearest"] == role)
            assert not bad.any(), f"{name} {role}: {int(bad.sum())} visible pixels differ from the nearest hits"
        occluded_px += int((o["amodal"]["target"] & (o["nearest"] == "trigger")).sum())
    assert occluded_px >= 20, "no frame where the trigger hides the target: the occlusion check would be vacuous"
