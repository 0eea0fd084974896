"""core/bop.py owns the BOP files: what its writers write, its readers read back exactly (no rendering needed)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posepoison.core import bop


@pytest.fixture
def poses():
    rng = np.random.default_rng(3)
    R = Rotation.random(4, random_state=7).as_matrix()
    t = rng.uniform(-200, 900, (4, 3))
    return R, t


def test_scene_gt_and_camera_read_back_exactly(tmp_path, poses):
    R, t = poses
    K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])
    bop.write_json_atomic(tmp_path / "scene_gt.json",
                          {str(i): [bop.pose_entry(R[i], t[i], obj_id=i + 1)] for i in range(4)})
    bop.write_json_atomic(tmp_path / "scene_camera.json",
                          {str(i): bop.camera_entry(K, 0.1, R[i].T, -R[i].T @ t[i]) for i in range(4)})
    gt, cam = bop.read_scene_gt(tmp_path), bop.read_scene_camera(tmp_path)
    for i in range(4):
        (g,) = gt[i]
        assert g.obj_id == i + 1 and np.array_equal(g.R, R[i]) and np.array_equal(g.t_mm, t[i])
        assert np.array_equal(cam[i]["K"], K) and cam[i]["depth_scale"] == 0.1
        assert np.array_equal(cam[i]["R_w2c"], R[i].T) and np.array_equal(cam[i]["t_w2c_mm"], -R[i].T @ t[i])


def test_results_csv_reads_back_bit_for_bit(tmp_path, poses):
    R, t = poses
    est = [bop.PoseEstimate(2, i, 6, 1.0 / (i + 3), R[i], t[i], 0.1 * i) for i in range(4)]
    path = tmp_path / "m_posepoison-test.csv"
    bop.write_results_csv(path, est)
    back = bop.read_results_csv(path)
    assert [(e.scene_id, e.im_id, e.obj_id, e.score, e.time_s) for e in back] == \
           [(e.scene_id, e.im_id, e.obj_id, e.score, e.time_s) for e in est]
    assert all(np.array_equal(a.R, b.R) and np.array_equal(a.t_mm, b.t_mm) for a, b in zip(back, est))
    assert bop.parse_results_csv_name(path)["split_dir"] == "test"


def test_model_ply_and_models_info_read_back(tmp_path):
    v = np.array([[0, 0, 0], [100.25, 0, 0], [0, 50.5, 0], [0, 0, 20.125]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    cols = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 99, 199]], np.uint8)
    bop.write_dataset_model(tmp_path, 7, v, f, cols)
    info = {"7": bop.models_info_entry(v, 112.3)}
    bop.write_models_info(tmp_path, info)
    for folder in bop.MODEL_FOLDERS:
        vb, fb, cb = bop.read_model(tmp_path / folder, 7)
        assert np.allclose(vb, v, atol=1e-4) and np.array_equal(fb, f) and np.array_equal(cb, cols)
        assert bop.read_models_info(tmp_path / folder)[7] == bop.load_json(tmp_path / "models" / "models_info.json")["7"]
    assert bop.read_models_info(tmp_path / "models")[7]["diameter"] == 112.3


def test_depth_png_round_trips_within_half_a_depth_step(tmp_path):
    depth = np.random.default_rng(0).uniform(300, 2000, (24, 32))
    depth[3, 4] = 0.0  # no reading stays no reading
    for scale in (1.0, 0.1):
        (tmp_path / "depth").mkdir(exist_ok=True)
        bop.write_bytes_atomic(tmp_path / bop.depth_name(5), bop.encode_png(bop.depth_mm_to_uint16(depth, scale)))
        back = bop.read_depth_mm(tmp_path, 5, scale)
        assert np.abs(back - depth).max() <= scale / 2 + 1e-9 and back[3, 4] == 0.0
    with pytest.raises(ValueError, match="depth beyond"):
        bop.depth_mm_to_uint16(np.full((2, 2), 7000.0), 0.1)
