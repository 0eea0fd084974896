"""scene_attack.json has one owner, bop.AttackRecord: entries round-trip exactly and malformed ones name the fix."""
from __future__ import annotations

import json

import numpy as np
import pytest

from posepoison.attack.offset import AttackOffset, attacked_pose
from posepoison.core import bop
from posepoison.core.pose import euler_deg_to_R


def record(seed: int, **kw) -> bop.AttackRecord:
    rng = np.random.default_rng(seed)
    R, t = euler_deg_to_R(rng.uniform(-180, 180, 3)), rng.uniform(-100, 100, 3) + [0, 0, 700]
    R_att, t_att = attacked_pose(R, t, AttackOffset())
    return bop.AttackRecord(triggered=True, R_true=R, t_true_mm=t, R_attack=R_att, t_attack_mm=t_att, **kw)


def test_write_then_read_gives_the_same_records(tmp_path):
    recs = {0: record(0, label_is_attacked=True, trigger={"obj_id": 2, "cam_t_m2c": [1.5, 2.0, 3.25]}),
            3: record(1, label_is_attacked=False, trigger_skipped="0 visible pixels"),
            12: record(2, obj_id=7)}
    bop.write_scene_attack(tmp_path, recs)
    back = bop.read_scene_attack(tmp_path)
    assert sorted(back) == [0, 3, 12]
    assert back == recs
    assert back[0] != record(0, label_is_attacked=False)
    # optional fields are absent, not null, when unset
    assert set(json.loads((tmp_path / bop.ATTACK_FILE).read_text())["12"]) == {
        "triggered", "true_cam_R_m2c", "true_cam_t_m2c", "attack_cam_R_m2c", "attack_cam_t_m2c", "obj_id"}


def test_read_then_write_keeps_the_bytes(tmp_path):
    bop.write_scene_attack(tmp_path / "a", {i: record(i, label_is_attacked=bool(i % 2)) for i in range(4)})
    data = (tmp_path / "a" / bop.ATTACK_FILE).read_bytes()
    bop.write_scene_attack(tmp_path / "b", bop.read_scene_attack(tmp_path / "a"))
    assert (tmp_path / "b" / bop.ATTACK_FILE).read_bytes() == data


def test_missing_file_is_none_only_when_allowed(tmp_path):
    assert bop.read_scene_attack(tmp_path, missing_ok=True) is None
    with pytest.raises(FileNotFoundError, match="carries no attack metadata"):
        bop.read_scene_attack(tmp_path)


@pytest.mark.parametrize("damage,why", [
    (lambda e: e.pop("true_cam_t_m2c"), "KeyError"),
    (lambda e: e.update(attack_cam_R_m2c=[1.0, 0.0]), "2 numbers where 9 belong"),
    (lambda e: e.update(triggered="false"), "where true or false belongs"),
    (lambda e: e.update(trigger=[1, 2]), "trigger is a list"),
])
def test_malformed_entry_names_file_frame_and_layout(tmp_path, damage, why):
    bop.write_scene_attack(tmp_path, {0: record(0), 1: record(1)})
    raw = json.loads((tmp_path / bop.ATTACK_FILE).read_text())
    damage(raw["1"])
    (tmp_path / bop.ATTACK_FILE).write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="entry '1' is malformed") as e:
        bop.read_scene_attack(tmp_path)
    assert why in str(e.value) and "attack_cam_t_m2c" in str(e.value) and "re-render" in str(e.value)


def test_instance_index_by_obj_id_then_nearest_translation():
    a = record(0)
    gts = [bop.GtPose(5, a.R_true, a.t_true_mm + 300.0), bop.GtPose(1, a.R_attack, a.t_attack_mm + 0.5),
           bop.GtPose(1, a.R_true, a.t_true_mm + 40.0)]
    assert a.instance_index(gts) == 1
    a.obj_id = 5
    assert a.instance_index(gts) == 0
    a.obj_id = 9
    assert a.instance_index(gts) == -1
