"""bop_toolkit's conventions, each on a hand case whose answer is worked out here, not taken from the implementation.

References (github.com/thodan/bop_toolkit): pose_error.adi (ADD-S), misc.calc_2d_bbox ([x, y, w, h] with
w = x_max - x_min), scripts/calc_gt_info.py (px_count_all, visib_fract and bbox_obj from the silhouette rendered on a
canvas three times the image), the 5 px 2DPE threshold, inout.load_ply (vertex normals nx, ny, nz) and the
models_eval/ folder its evaluation reads.
"""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from posepoison.eval import metrics as M
from posepoison.core import bop
from posepoison.core.camera import Intrinsics

from helpers import render

# ----------------------------------------------------------------------------------------- ADD-S direction
# Model points on a line, x = 0, 1, 10 mm; gt pose: identity at z = 1000 mm; est: shifted by 9 mm along x.
# gt points 0, 1, 10; est points 9, 10, 19.
# bop's adi: over the gt points, distance to the nearest est point: |0-9|, |1-9|, |10-10| -> (9 + 8 + 0) / 3 = 17/3.
# The reverse (over est points, nearest gt point): |9-10|, |10-10|, |19-10| -> (1 + 0 + 9) / 3 = 10/3.
LINE_PTS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
T_GT = np.array([0.0, 0.0, 1000.0])
T_EST = T_GT + [9.0, 0.0, 0.0]


def test_adds_averages_over_the_true_pose_points_as_bop_adi():
    e = M.adds(np.eye(3), T_EST, np.eye(3), T_GT, LINE_PTS)
    assert e == pytest.approx([17.0 / 3.0], abs=1e-12)


def test_adds_with_rotation_hand_case():
    # a half turn about z maps x -> -x: est points -0, -1, -10 (+ t). gt 0, 1, 10 (same t):
    # nearest est to gt 0 is 0 (0), to 1 is 0 (1), to 10 is 0 (10): 11/3. (Reverse: est -1 -> 0, -10 -> 0: 11/3 too.)
    Rz = np.diag([-1.0, -1.0, 1.0])
    assert M.adds(Rz, T_GT, np.eye(3), T_GT, LINE_PTS) == pytest.approx([11.0 / 3.0], abs=1e-12)
    # and shifted by +9 along x: est 9, 8, -1; gt 0 -> -1 (1), 1 -> -1 (2), 10 -> 9 (1): 4/3 (reverse: 9->10 1,
    # 8->10 2, -1->0 1: 4/3); a shift of +5: est 5, 4, -5; gt 0 -> 4 (4), 1 -> 4 (3), 10 -> 5 (5): 4 (reverse:
    # 5 -> 1 (4), 4 -> 1 (3), -5 -> 0 (5): 4). Both directions agree here: only the first case tells them apart.
    assert M.adds(Rz, T_GT + [5.0, 0, 0], np.eye(3), T_GT, LINE_PTS) == pytest.approx([4.0], abs=1e-12)


# ----------------------------------------------------------------------------------------- 2DPE threshold
def test_2dpe_threshold_is_5px_at_any_width_by_default():
    # 4 points on the plane z = 1000 mm, fx = 600: a 5 mm shift along x moves every projection by exactly 3 px
    K = np.array([[600.0, 0, 160.0], [0, 600.0, 120.0], [0, 0, 1]])
    pts = np.array([[-20.0, -20, 0], [20, -20, 0], [20, 20, 0], [-20, 20, 0]])
    e = M.proj_2d_error_px(np.eye(3), T_GT + [5.0, 0, 0], np.eye(3), T_GT, K, pts)
    assert e == pytest.approx([3.0], abs=1e-9)
    assert M.proj_threshold_px(320) == 5.0 and M.proj_threshold_px(1280) == 5.0
    assert M.proj_correct(e, 320).tolist() == [True]                 # 3 px < 5 px: correct as published
    assert M.proj_correct(e, 320, "scaled").tolist() == [False]      # 3 px > 5 * 320 / 640 = 2.5 px
    assert M.proj_threshold_px(320, "scaled") == pytest.approx(2.5)
    out = M.frame_outcomes(np.eye(3), T_GT + [5.0, 0, 0], np.eye(3), T_GT, K, 320, pts, 100.0)
    assert out["2DPE"].tolist() == [True]
    with pytest.raises(ValueError, match="2DPE threshold rule"):
        M.proj_threshold_px(320, "half")


# ----------------------------------------------------------------------------------------- boxes
def test_mask_bbox_is_calc_2d_bbox():
    m = np.zeros((10, 12), dtype=bool)
    m[3:5, 2:6] = True               # columns 2..5, rows 3..4
    assert bop.mask_bbox(m) == [2, 3, 3, 1]      # w = 5 - 2, h = 4 - 3
    one = np.zeros((4, 4), dtype=bool)
    one[1, 2] = True
    assert bop.mask_bbox(one) == [2, 1, 0, 0]    # one pixel: w = h = 0 in calc_2d_bbox
    assert bop.mask_bbox(np.zeros((4, 4), dtype=bool)) == [-1, -1, -1, -1]
    assert bop.mask_extent(m) == [2, 3, 4, 2]    # the pixel extent crops use


def test_bbox_from_uv_spans_the_covered_pixel_centres():
    # u from -2.3 to 4.7 covers centres -2..4; v from 0.5 to 0.9 covers none
    assert bop.bbox_from_uv(np.array([[-2.3, 1.0], [4.7, 3.2]])) == [-2, 1, 6, 2]
    assert bop.bbox_from_uv(np.array([[1.1, 0.5], [1.9, 0.9]])) == [-1, -1, -1, -1]


def test_gt_info_entry_counts_the_whole_silhouette():
    mask = np.zeros((6, 8), dtype=bool)
    mask[2:4, 0:3] = True            # 6 px in the image
    visib = mask.copy()
    visib[2, 0] = False              # 5 visible
    e = bop.gt_info_entry(mask, visib, np.ones_like(mask), [-4, 2, 6, 1], px_count_all=12)
    assert e["px_count_all"] == 12 and e["px_count_visib"] == 5 and e["visib_fract"] == pytest.approx(5 / 12)
    assert e["bbox_obj"] == [-4, 2, 6, 1] and e["bbox_visib"] == [0, 2, 2, 1] and e["px_count_valid"] == 6
    hidden = bop.gt_info_entry(mask, np.zeros_like(mask), np.ones_like(mask), [-4, 2, 6, 1], px_count_all=12)
    assert hidden["bbox_obj"] == [-1, -1, -1, -1] and hidden["visib_fract"] == 0.0   # calc_gt_info: none visible


# ----------------------------------------------------------------------------------------- silhouettes on the 3x canvas
# Camera at the origin, fx = fy = 500 px, cx = 31.5, cy = 23.5, image 64 x 48. A plane at z = 500 mm maps 1 mm to 1 px.
INTR = Intrinsics(500.0, 500.0, 31.5, 23.5, 64, 48)


def _write_ply(path, v_mm, f):
    bop.write_model_ply(path, np.asarray(v_mm, float), np.asarray(f))
    return path


def _quad(tmp_path):
    """A 20 x 20 mm square in the model's z = 0 plane (two triangles)."""
    v = [[-10, -10, 0], [10, -10, 0], [10, 10, 0], [-10, 10, 0]]
    return _write_ply(tmp_path / "quad.ply", v, [[0, 1, 2], [0, 2, 3]])


def _cube(tmp_path):
    """A cube of side 20 mm centred on the model origin (12 triangles)."""
    import trimesh
    c = trimesh.creation.box(extents=(20.0, 20.0, 20.0))
    return _write_ply(tmp_path / "cube.ply", c.vertices, c.faces)


def _measure(mesh_path, t_mm):
    """FrameRenderer._measure on a scene holding only the mesh as the target, at translation t_mm, no rotation."""
    from posepoison.render.frame import FrameRenderer
    from posepoison.render.object_layer import ObjectLayer
    from posepoison.core.pose import make_T
    lay = ObjectLayer(mesh_path, 0.001, INTR, spp=1, cache_dir=mesh_path.parent / "cache")
    T = make_T(np.eye(3), np.asarray(t_mm, float) / 1000.0)
    lay.set_pose(np.eye(3), t_mm)
    fr = FrameRenderer.__new__(FrameRenderer)   # only what _measure reads
    fr.ms, fr.meshes, fr.cfg = lay.ms, {"target": lay.mesh}, SimpleNamespace(intr=INTR)
    _, amodal, visib, bbox_obj, px_all = fr._measure(np.eye(4), {"target": T})
    return amodal["target"], visib["target"], bbox_obj["target"], px_all["target"]


def test_silhouette_inside_the_image(tmp_path):
    # cube centred on the axis at z = 510 mm: its front face (z = 500) spans x, y in [-10, 10] mm -> u in
    # [21.5, 41.5], v in [13.5, 33.5]; the back face projects inside it. Pixel centres u 22..41, v 14..33: 20 x 20.
    amodal, visib, bbox, n_all = _measure(_cube(tmp_path), [0.0, 0.0, 510.0])
    assert n_all == 400 and amodal.sum() == 400 and visib.sum() == 400
    assert bbox == [22, 14, 19, 19] and bop.mask_bbox(amodal) == [22, 14, 19, 19]


def test_silhouette_cut_by_the_border_is_counted_whole(tmp_path):
    # the square at x = -30 mm, z = 500 mm: u in [31.5 - 40, 31.5 - 20] = [-8.5, 11.5] -> centres -8..11 (20 columns,
    # 12 of them, 0..11, in the image); v in [13.5, 33.5] -> rows 14..33. Whole: 400 px, in the image 240, so
    # visib_fract 0.6, bbox_obj [-8, 14, 19, 19] (beyond the border, as calc_gt_info's) and bbox_visib [0, 14, 11, 19].
    amodal, visib, bbox, n_all = _measure(_quad(tmp_path), [-30.0, 0.0, 500.0])
    assert amodal.sum() == 240 and visib.sum() == 240
    assert n_all == 400 and bbox == [-8, 14, 19, 19]
    e = bop.gt_info_entry(amodal, visib, visib, bbox, n_all)
    assert e["visib_fract"] == pytest.approx(0.6) and e["bbox_visib"] == [0, 14, 11, 19]
    # the mask file stays the image-sized in-image part: columns 0..11, rows 14..33
    expected = np.zeros((48, 64), dtype=bool)
    expected[14:34, 0:12] = True
    assert np.array_equal(amodal, expected)


def test_silhouette_beyond_the_canvas_is_clipped_to_it(tmp_path):
    # x = -100 mm: u in [-78.5, -58.5], beyond the canvas's left edge u = -64 (centres -64..-59: 6 columns);
    # nothing in the image, so this object has px_count_all 6 x 20 = 120 and bbox_obj [-64, 14, 5, 19].
    amodal, visib, bbox, n_all = _measure(_quad(tmp_path), [-100.0, 0.0, 500.0])
    assert amodal.sum() == 0 and n_all == 120 and bbox == [-64, 14, 5, 19]


# ----------------------------------------------------------------------------------------- rendered datasets
def _silhouette_oracle(v_cam_mm, faces, K, W, H):
    """(3H, 3W) bool: pixel centres of the 3x canvas (offset W, H) inside some projected triangle, all z > 0."""
    uv = v_cam_mm[:, :2] / v_cam_mm[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    out = np.zeros((3 * H, 3 * W), dtype=bool)
    for a, b, c in uv[faces]:
        lo = np.maximum(np.ceil(np.minimum(np.minimum(a, b), c)), [-W, -H]).astype(int)
        hi = np.minimum(np.floor(np.maximum(np.maximum(a, b), c)), [2 * W - 1, 2 * H - 1]).astype(int)
        if np.any(hi < lo):
            continue
        yy, xx = np.mgrid[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
        p = np.stack([xx, yy], -1).astype(float)
        cross = lambda o, d: (d[0] - o[0]) * (p[..., 1] - o[1]) - (d[1] - o[1]) * (p[..., 0] - o[0])
        s1, s2, s3 = cross(a, b), cross(b, c), cross(c, a)
        inside = ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
        out[yy[inside] + H, xx[inside] + W] = True
    return out


@pytest.fixture(scope="module")
def cut_dataset(tmp_path_factory):
    """A small dataset whose close camera and large look-at jitter cut the target by the border in some frames."""
    from posepoison.render.sampling import PlacementConfig, ViewConfig
    out = tmp_path_factory.mktemp("cut")
    render(out, frames=4, test_frames=0, seed=5, size=(64, 48), K=(60.0, 60.0, 31.5, 23.5), spp=1,
           view=ViewConfig(distance_m=(0.25, 0.35), lookat_jitter_m=0.06),
           placement=PlacementConfig(min_visib_fract=0.0, min_px=20), threads=1)
    return out


def test_gt_info_matches_an_independent_silhouette_on_the_3x_canvas(cut_dataset):
    root = cut_dataset
    n_cut = 0
    for sd in bop.find_scene_dirs(root / "train"):
        gt, cam, info = bop.read_scene_gt(sd), bop.read_scene_camera(sd), bop.read_scene_gt_info(sd)
        att = bop.read_scene_attack(sd)
        for i in sorted(gt):
            v, f, _ = bop.read_model(root / "models", gt[i][0].obj_id)
            R = np.asarray(att[i].R_true).reshape(3, 3)
            t = np.asarray(att[i].t_true_mm)
            m = bop.read_mask(sd, i, 0, visib=False)
            mv = bop.read_mask(sd, i, 0, visib=True)
            H, W = m.shape
            sil = _silhouette_oracle(v @ R.T + t, f, cam[i]["K"], W, H)
            e = info[i][0]
            ys, xs = np.nonzero(sil)
            assert abs(e["px_count_all"] - sil.sum()) <= 2, (sd.name, i, e["px_count_all"], sil.sum())
            assert np.abs(np.subtract(e["bbox_obj"], bop.bbox_of_pixels(xs - W, ys - H))).max() <= 1
            assert e["visib_fract"] == pytest.approx(mv.sum() / e["px_count_all"], abs=1e-12)
            # the mask file is the image part of the same silhouette
            assert np.count_nonzero(m != sil[H:2 * H, W:2 * W]) <= 2
            n_cut += int(sil.sum() > m.sum())
    assert n_cut >= 1, "no frame cut the target by the border: the case this test is about did not occur"


def test_models_and_models_eval_carry_normals_and_info(cut_dataset):
    root = cut_dataset
    info = json.loads((root / "models" / "models_info.json").read_text())
    assert json.loads((root / "models_eval" / "models_info.json").read_text()) == info
    for k in info:
        name = bop.model_name(int(k))
        data = (root / "models" / name).read_bytes()
        assert (root / "models_eval" / name).read_bytes() == data
        head = data[:data.index(b"end_header")].decode()
        assert "property float nx\nproperty float ny\nproperty float nz" in head   # what inout.load_ply reads
        v, f, _ = bop.read_model(root / "models", int(k))
        n = _read_normals(root / "models" / name, len(v))
        used = np.unique(f)
        assert np.allclose(np.linalg.norm(n[used], axis=1), 1.0, atol=1e-5)
        # trimesh's own vertex normals (angle-weighted face normals, by winding) agree but at sharp edges
        import trimesh
        dot = np.sum(n[used] * trimesh.Trimesh(v, f, process=False).vertex_normals[used], axis=1)
        assert np.median(dot) > 0.9999 and np.mean(dot > 0.0) > 0.99


def _read_normals(path, n_vertices):
    """(N,3) nx, ny, nz of a binary little-endian PLY, read from its header as bop_toolkit's load_ply reads it."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    types = {"float": "<f4", "uchar": "u1", "int": "<i4", "double": "<f8"}
    props, in_vertex = [], False
    for line in data[:end].decode().splitlines():
        w = line.split()
        if w[:1] == ["element"]:
            in_vertex = w[1] == "vertex"
        elif w[:1] == ["property"] and in_vertex:
            props.append((w[2], types[w[1]]))
    vert = np.frombuffer(data, dtype=props, count=n_vertices, offset=end)
    return np.stack([vert["nx"], vert["ny"], vert["nz"]], 1).astype(float)
