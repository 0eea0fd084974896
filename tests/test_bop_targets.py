"""bop_toolkit's estimation targets files (DATASET/<split>_targets_bop19.json) for eval_bop19_pose.py.

bop_toolkit (scripts/create_test_targets.py with inout.get_im_targets) lists one target per image and object:
{"im_id", "inst_count", "obj_id", "scene_id"}, inst_count = instances with visib_fract >= 0.1. The cases below are
written by hand with their answers worked out by hand.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from posepoison.core import bop

R9 = np.eye(3).reshape(9).tolist()


def _scene(split_dir, scene_id: int, frames: dict[int, list[tuple[int, float]]], t_mm=(0.0, 0.0, 500.0)) -> None:
    """A scene folder whose scene_gt.json / scene_gt_info.json hold, per image, (obj_id, visib_fract) instances."""
    d = split_dir / f"{scene_id:06d}"
    gt = {str(i): [{"obj_id": o, "cam_R_m2c": R9, "cam_t_m2c": list(t_mm)} for o, _ in inst]
          for i, inst in frames.items()}
    info = {str(i): [{"visib_fract": v, "px_count_visib": 10} for _, v in inst] for i, inst in frames.items()}
    bop.write_json_atomic(d / "scene_gt.json", gt)
    bop.write_json_atomic(d / "scene_gt_info.json", info)


def _hand_split(split_dir) -> None:
    _scene(split_dir, 0, {0: [(1, 0.9), (2, 0.05)],            # obj 2 under 10 % visible: no target
                          3: [(1, 0.1), (2, 0.8), (1, 0.5)],   # 0.1 counts (>=); two instances of obj 1
                          1: [(1, 0.0999)]})                   # nothing visible enough: no entry for image 1
    _scene(split_dir, 2, {5: [(2, 1.0)]})


HAND_TARGETS = [
    {"im_id": 0, "inst_count": 1, "obj_id": 1, "scene_id": 0},
    {"im_id": 3, "inst_count": 2, "obj_id": 1, "scene_id": 0},
    {"im_id": 3, "inst_count": 1, "obj_id": 2, "scene_id": 0},
    {"im_id": 5, "inst_count": 1, "obj_id": 2, "scene_id": 2},
]


def test_targets_hand_case(tmp_path):
    _hand_split(tmp_path / "test_clean")
    assert bop.split_targets(tmp_path / "test_clean") == HAND_TARGETS


def test_targets_visib_min_zero_keeps_every_instance(tmp_path):
    _hand_split(tmp_path / "test_clean")
    t = bop.split_targets(tmp_path / "test_clean", visib_min=0.0)
    assert [(e["scene_id"], e["im_id"], e["obj_id"], e["inst_count"]) for e in t] == [
        (0, 0, 1, 1), (0, 0, 2, 1), (0, 1, 1, 1), (0, 3, 1, 2), (0, 3, 2, 1), (2, 5, 2, 1)]


def test_write_test_targets_one_file_per_split_at_the_root(tmp_path):
    _hand_split(tmp_path / "test_clean")
    _scene(tmp_path / "test_triggered", 0, {0: [(1, 0.7)], 1: [(1, 0.02)]})
    p_clean = bop.write_split_targets(tmp_path, "test_clean")
    p_trig = bop.write_split_targets(tmp_path, "test_triggered")
    assert p_clean == tmp_path / "test_clean_targets_bop19.json"
    assert p_trig == tmp_path / "test_triggered_targets_bop19.json"
    # bop_toolkit reads it with json.load (inout.load_json): a list of plain objects, keys exactly these
    assert json.loads(p_clean.read_text()) == HAND_TARGETS
    assert json.loads(p_trig.read_text()) == [{"im_id": 0, "inst_count": 1, "obj_id": 1, "scene_id": 0}]
    assert bop.targets_filename("test") == "test_targets_bop19.json"  # bop_toolkit's default --targets_filename


def test_targets_on_synthetic_dataset(tmp_path):
    from synthetic_bop import OBJ_ID, build_dataset
    build_dataset(tmp_path, n_frames=3, split="test_clean", attack_garbage=False)
    info = bop.read_scene_gt_info(tmp_path / "test_clean" / "000000")
    assert all(e[0]["visib_fract"] == 1.0 for e in info.values())  # mask_visib == mask in this fixture
    assert bop.split_targets(tmp_path / "test_clean") == [
        {"im_id": i, "inst_count": 1, "obj_id": OBJ_ID, "scene_id": 0} for i in range(3)]


def test_targets_refuse_a_folder_without_scenes_and_mismatched_info(tmp_path):
    (tmp_path / "test_clean").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no BOP scene folder"):
        bop.split_targets(tmp_path / "test_clean")
    _scene(tmp_path / "test_clean", 0, {0: [(1, 0.9)]})
    bop.write_json_atomic(tmp_path / "test_clean" / "000000" / "scene_gt_info.json", {"0": []})
    with pytest.raises(ValueError, match="image 0 has 1 poses in scene_gt.json but 0 entries"):
        bop.write_split_targets(tmp_path, "test_clean")
    assert not (tmp_path / "test_clean_targets_bop19.json").exists()


# ----------------------------------------------------------------------------------------- dataset_params lines
def _hand_dataset(root):
    bop.write_json_atomic(root / "camera.json", bop.dataset_camera_entry(np.eye(3), 160, 120))
    info = {"1": {"diameter": 100.0}, "2": {"diameter": 50.0, "symmetries_continuous": [{"axis": [0, 0, 1],
                                                                                        "offset": [0, 0, 0]}]}}
    bop.write_json_atomic(root / "models_eval" / "models_info.json", info)
    _scene(root / "train", 0, {0: [(1, 1.0)]})
    _scene(root / "train", 1, {0: [(1, 1.0)]})
    _scene(root / "test_clean", 0, {0: [(1, 1.0)], 1: [(1, 0.5)]}, t_mm=(30.0, 40.0, 1200.0))  # |t| = 1201.04 mm
    _scene(root / "test_triggered", 0, {0: [(1, 1.0)]}, t_mm=(0.0, 0.0, 450.0))


def test_bop_toolkit_params_registration_and_lines(tmp_path, capsys):
    from posepoison.eval import bop_toolkit_params as btp
    _hand_dataset(tmp_path)
    assert btp.bop_split("test_clean") == ("test", "clean") and btp.bop_split("train") == ("train", None)
    reg = btp.registration(tmp_path)
    assert reg == {"name": "posepoison", "obj_ids": [1, 2], "symmetric_obj_ids": [2], "im_size": (160, 120),
                   "scene_ids": {"test": [0], "train": [0, 1]}, "depth_range": (450.0, 1201.04)}
    assert btp.main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for line in ['        "posepoison": [1, 2],', '        "posepoison": [2],',
                 '    elif dataset_name == "posepoison":',
                 '        p["scene_ids"] = {"test": [0], "train": [0, 1]}[split]',
                 '        p["im_size"] = (160, 120)',
                 '            p["depth_range"] = (450.00, 1201.04)  # Range of camera-object distances.']:
        assert line in out.splitlines()


def test_bop_toolkit_params_bad_input_exits_2(tmp_path, capsys):
    from posepoison.eval import bop_toolkit_params as btp
    with pytest.raises(SystemExit) as e:
        btp.main([str(tmp_path / "missing")])
    assert e.value.code == 2
    assert "lacks camera.json or models_eval/models_info.json" in capsys.readouterr().err
    _hand_dataset(tmp_path)
    with pytest.raises(SystemExit) as e:
        btp.main([str(tmp_path), "--name", "my_data"])
    assert e.value.code == 2 and "holds '_' or '-'" in capsys.readouterr().err


def test_render_poison_writes_the_targets_of_each_test_split(tmp_path):
    """A complete render-poison dataset carries one targets file per test split, equal to split_targets of it."""
    from helpers import render
    out = tmp_path / "ds"
    render(out, frames=1, test_frames=2, size=(96, 72), K=(150.0, 150.0, 47.5, 35.5), spp=1, threads=1)
    for split in ("test_clean", "test_triggered"):
        t = json.loads((out / bop.targets_filename(split)).read_text())
        assert t == bop.split_targets(out / split)
        assert [e["im_id"] for e in t] == [0, 1] and {e["obj_id"] for e in t} == {1}
    assert not (out / bop.targets_filename("train")).exists()
