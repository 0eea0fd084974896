"""Geometry of rendered frames is exact: poses, amodal and visible masks, depth and gt_info agree."""
from __future__ import annotations

import numpy as np
import pytest

from posepoison.core import bop
from posepoison.core.camera import depth_to_points, project

from helpers import LINEMOD_K, distance_to_mesh, render


@pytest.fixture(scope="module", params=["scene_K", "linemod_K"])
def dataset(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(request.param)
    K = LINEMOD_K if request.param == "linemod_K" else None
    render(out, frames=4, test_frames=1, poison_rate=0.5, K=K, seed=3)
    return out, K


def frames_of(root):
    for sd in bop.find_scene_dirs(root):
        gt, cam = bop.read_scene_gt(sd), bop.read_scene_camera(sd)
        att = bop.read_scene_attack(sd)
        info = bop.read_scene_gt_info(sd)
        for i in sorted(gt):
            yield sd, i, gt[i], cam[i], att[i], info[i]


def true_pose(att):
    return np.asarray(att.R_true).reshape(3, 3), np.asarray(att.t_true_mm)


def test_intrinsics_are_as_asked(dataset):
    root, K = dataset
    for _, _, _, cam, _, _ in frames_of(root):
        if K is not None:
            assert np.allclose(cam["K"][[0, 1, 0, 1], [0, 1, 2, 2]], K, atol=0, rtol=0)
        assert cam["K"][0, 1] == 0 and cam["K"][2, 2] == 1


def test_projected_vertices_land_in_amodal_mask(dataset):
    root, _ = dataset
    models = root / "models"
    for sd, i, gt, cam, att, _ in frames_of(root):
        v, _, _ = bop.read_model(models, gt[0].obj_id)
        R, t = true_pose(att)
        uv = project(cam["K"], v @ R.T + t)
        m = bop.read_mask(sd, i, 0, visib=False)
        H, W = m.shape
        inside = (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
        # one pixel of slack at silhouettes: a vertex on the outline may fall between pixel centres
        from scipy.ndimage import binary_dilation
        md = binary_dilation(m, iterations=1)
        px = np.rint(uv[inside]).astype(int)
        px[:, 0] = px[:, 0].clip(0, W - 1)
        px[:, 1] = px[:, 1].clip(0, H - 1)
        frac = md[px[:, 1], px[:, 0]].mean()
        assert frac >= 0.99, f"{sd.name}/{i}: only {frac:.4f} of vertices inside the amodal mask"
        # and the other way round: the mask lies inside the projected vertices' convex hull (dilated by 1 px),
        # so a mask grown beyond the silhouette (an all-True mask) fails
        import cv2
        hull = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(hull, np.rint(cv2.convexHull(uv.astype(np.float32))[:, 0]).astype(np.int32), 1)
        outside = m & ~binary_dilation(hull.astype(bool), iterations=1)
        assert not outside.any(), f"{sd.name}/{i}: {int(outside.sum())} amodal pixels outside the projected model"


def test_depth_lies_on_the_posed_mesh(dataset):
    root, _ = dataset
    models = root / "models"
    rng = np.random.default_rng(0)
    for sd, i, gt, cam, att, _ in frames_of(root):
        v, f, _ = bop.read_model(models, gt[0].obj_id)
        R, t = true_pose(att)
        depth = bop.read_depth_mm(sd, i, cam["depth_scale"])
        mv = bop.read_mask(sd, i, 0, visib=True)
        pts, _ = depth_to_points(cam["K"], depth, mv)
        assert len(pts) > 100
        pts = pts[rng.choice(len(pts), size=min(400, len(pts)), replace=False)]
        d = distance_to_mesh(pts, v @ R.T + t, f)
        assert np.max(d) < 0.5, f"{sd.name}/{i}: depth off the surface by up to {np.max(d):.3f} mm"


def test_masks_and_gt_info_agree(dataset):
    root, _ = dataset
    for sd, i, gt, cam, att, info in frames_of(root):
        m = bop.read_mask(sd, i, 0, visib=False)
        mv = bop.read_mask(sd, i, 0, visib=True)
        assert not np.any(mv & ~m), "mask_visib must lie inside mask"
        e = info[0]
        # px_count_all counts the whole silhouette, also beyond the border (bop_toolkit's 3x canvas)
        assert e["px_count_all"] >= m.sum() and e["px_count_visib"] == mv.sum()
        assert e["visib_fract"] == pytest.approx(mv.sum() / e["px_count_all"], abs=1e-12)
        assert e["bbox_visib"] == bop.mask_bbox(mv)
        depth = bop.read_depth_mm(sd, i, cam["depth_scale"])
        assert e["px_count_valid"] == int((m & (depth > 0)).sum())


def test_depth_is_never_blended_at_edges(dataset):
    """Every target pixel's depth is that of the target surface: no value between target and background."""
    root, _ = dataset
    for sd, i, gt, cam, att, _ in frames_of(root):
        depth = bop.read_depth_mm(sd, i, cam["depth_scale"])
        mv = bop.read_mask(sd, i, 0, visib=True)
        R, t = true_pose(att)
        v, _, _ = bop.read_model(root / "models", gt[0].obj_id)
        z = (v @ R.T + t)[:, 2]
        zt = depth[mv]
        assert zt.min() >= z.min() - 0.1 and zt.max() <= z.max() + 0.1


def test_trigger_masks_and_pose(dataset):
    root, _ = dataset
    n = 0
    for sd, i, gt, cam, att, _ in frames_of(root):
        has = (sd / bop.mask_name(i, bop.TRIGGER_MASK_SUFFIX, True)).exists()
        assert has == att.triggered
        if not has:
            continue
        n += 1
        tr = att.trigger
        m = bop.read_mask(sd, i, bop.TRIGGER_MASK_SUFFIX, visib=False)
        mv = bop.read_mask(sd, i, bop.TRIGGER_MASK_SUFFIX, visib=True)
        assert not np.any(mv & ~m) and tr["px_count_visib"] == mv.sum()
        target_visible = bop.read_mask(sd, i, 0, visib=True)
        assert not np.any(target_visible & mv), "a pixel cannot show both the target and the trigger"
        v, f, _ = bop.read_model(root / "models", tr["obj_id"])
        depth = bop.read_depth_mm(sd, i, cam["depth_scale"])
        pts, _ = depth_to_points(cam["K"], depth, mv)
        R, t = np.asarray(tr["cam_R_m2c"]).reshape(3, 3), np.asarray(tr["cam_t_m2c"])
        assert np.max(distance_to_mesh(pts[:300], v @ R.T + t, f)) < 0.5
    assert n >= 2
