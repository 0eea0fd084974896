"""split-bop: train/test splits of a BOP dataset (the paper's 8:2 by a seed, and by blocks of frames)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from posepoison.core import bop
from posepoison.eval import split_bop
from synthetic_bop import build_dataset


def test_frames_split_sizes_and_seed():
    scenes = {"000000": list(range(0, 100, 2)), "000001": list(range(7))}
    a = split_bop.split_plan(scenes, 0.2, "frames", seed=3)
    b = split_bop.split_plan(scenes, 0.2, "frames", seed=3)
    c = split_bop.split_plan(scenes, 0.2, "frames", seed=4)
    assert a == b and a != c
    assert sum(len(p["test"]) for p in a.values()) == round(0.2 * 57)
    for s, p in a.items():
        assert sorted(p["train"] + p["test"]) == sorted(scenes[s]) and not set(p["train"]) & set(p["test"])


def test_blocks_are_whole_runs_of_consecutive_frames():
    ids = [i for i in range(300) if i % 3 != 2]          # linemod_cat keeps i mod 3 in {0, 1}
    plan = split_bop.split_plan({"000006": ids}, 0.2, "blocks", seed=0, block_size=25)["000006"]
    blocks = [ids[k:k + 25] for k in range(0, len(ids), 25)]
    test = set(plan["test"])
    assert all(set(b) <= test or not set(b) & test for b in blocks)     # a run is never cut
    assert sum(set(b) <= test for b in blocks) == round(0.2 * len(blocks))


@pytest.mark.parametrize("kw, msg", [({"test_fraction": 1.0}, "strictly between"),
                                     ({"by": "shuffle"}, "choose one of"),
                                     ({"block_size": 0}, "at least 1"),
                                     ({"test_fraction": 0.01, "by": "blocks", "block_size": 100}, "one side empty")])
def test_bad_settings_name_the_fix(kw, msg):
    args = {"test_fraction": 0.2, "by": "frames", "seed": 0, "block_size": 50} | kw
    with pytest.raises(ValueError, match=msg):
        split_bop.split_plan({"000000": list(range(20))}, **args)


def test_split_dataset_writes_both_sides_byte_for_byte(tmp_path):
    src = build_dataset(tmp_path / "src", n_frames=10, split="test", attack_garbage=False)
    (src / "test" / "000000" / "depth_noisy").mkdir()
    (src / "test" / "000000" / "depth_noisy" / "000003.png").write_bytes(b"noisy depth of frame 3")
    info = split_bop.split_dataset(src, tmp_path / "out", test_fraction=0.3, by="frames", seed=1)
    out = tmp_path / "out"
    assert info["counts"] == {"train": 7, "test": 3}
    assert json.loads((out / "split.json").read_text())["scenes"] == info["scenes"]
    gt = bop.load_json(src / "test" / "000000" / "scene_gt.json")
    for side in ("train", "test"):
        ids = info["scenes"]["000000"][side]
        sd = out / side / "000000"
        assert bop.load_json(sd / "scene_gt.json") == {str(i): gt[str(i)] for i in ids}
        assert sorted(bop.read_scene_camera(sd)) == ids and sorted(bop.read_scene_gt_info(sd)) == ids
        for i in ids:
            for f in bop.frame_files(src / "test" / "000000")[i]:
                assert (sd / f.parent.name / f.name).read_bytes() == f.read_bytes()
        assert sorted(int(p.stem) for p in (sd / "rgb").iterdir()) == ids
    noisy_side = "test" if 3 in info["scenes"]["000000"]["test"] else "train"
    assert (out / noisy_side / "000000" / "depth_noisy" / "000003.png").read_bytes() == b"noisy depth of frame 3"
    assert (out / "models" / "models_info.json").read_bytes() == (src / "models" / "models_info.json").read_bytes()


def test_nearest_training_pose_by_add():
    from posepoison.core.pose import rot_z
    pts = np.random.default_rng(0).uniform(-50, 50, (200, 3))
    R_train = np.stack([rot_z(np.radians(a)) for a in (0.0, 30.0, 90.0)])
    t_train = np.array([[0, 0, 800.0], [0, 0, 800.0], [100, 0, 800.0]])
    R_test = np.stack([rot_z(np.radians(28.0)), rot_z(np.radians(90.0))])
    t_test = np.array([[0, 0, 801.0], [100, 0, 800.0]])
    idx, d = split_bop.nearest_training_poses(R_test, t_test, R_train, t_train, pts)
    assert idx.tolist() == [1, 2] and d[1] == pytest.approx(0.0, abs=1e-9)
    from posepoison.core.metrics import add
    assert d[0] == pytest.approx(add(R_test[:1], t_test[:1], R_train[1:2], t_train[1:2], pts)[0])


def test_split_json_says_how_near_the_test_poses_lie(tmp_path, capsys):
    src = build_dataset(tmp_path / "src", n_frames=10, split="test", attack_garbage=False)
    assert split_bop.main(["--data", str(src), "--out", str(tmp_path / "out"), "--test-fraction", "0.3"]) == 0
    info = json.loads((tmp_path / "out" / "split.json").read_text())
    (obj, n), = info["nearness"].items()
    assert (n["n_test"], n["n_train"]) == (3, 7) and 0.0 <= n["seen_share"] <= 1.0
    # the same numbers from the poses themselves: each test pose against every training pose
    gt = bop.read_scene_gt(src / "test" / "000000")
    pose = lambda side: [g for i in info["scenes"]["000000"][side] for g in gt[i] if g.obj_id == int(obj)]
    test, train = pose("test"), pose("train")
    verts = bop.read_model(src / "models", int(obj))[0]
    pts = verts[::max(1, len(verts) // split_bop.NEARNESS_POINTS)]
    _, d = split_bop.nearest_training_poses(np.stack([g.R for g in test]), np.stack([g.t_mm for g in test]),
                                            np.stack([g.R for g in train]), np.stack([g.t_mm for g in train]), pts)
    assert n["nearest_add_mm_median"] == pytest.approx(float(np.median(d)))
    assert n["seen_share"] == pytest.approx(float(np.mean(d < n["add_threshold_mm"])))
    assert f"object {obj}:" in capsys.readouterr().out


def test_split_dataset_refuses_a_used_out_and_leaves_nothing_on_failure(tmp_path):
    src = build_dataset(tmp_path / "src", n_frames=4, split="test", attack_garbage=True)
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "x").write_text("x")
    assert split_bop.main(["--data", str(src), "--out", str(tmp_path / "used")]) == 2
    # the unreadable scene_attack.json fails the run, naming the file, and no OUT or temporary is left
    with pytest.raises(ValueError, match="scene_attack.json"):
        split_bop.split_dataset(src, tmp_path / "out", test_fraction=0.5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src", "used"]
    assert split_bop.main(["--data", str(src), "--out", str(tmp_path / "o2"), "--split", "train"]) == 2


def test_linemod_cat_blocks_split(tmp_path):
    from linemod_cat import LINEMOD_CAT
    if not LINEMOD_CAT.exists():
        pytest.skip("../shared/datasets/linemod_cat is absent")
    info = split_bop.split_dataset(LINEMOD_CAT, tmp_path / "cat", by="blocks", block_size=50, seed=0, link=True)
    assert info["counts"] == {"train": 636, "test": 150}
    test = np.array(info["scenes"]["000006"]["test"])
    assert len(np.unique(np.diff(test) > 2)) == 2                       # runs with gaps between them
    assert len(list((tmp_path / "cat" / "test" / "000006" / "rgb").iterdir())) == 150
    # measured: the blocks split leaves 1.3 % of the test poses within ADD 0.1 d of a training pose (frames: 6.4 %)
    assert info["nearness"]["6"]["seen_share"] == pytest.approx(2 / 150)
