"""Stand-in meshes are recognised beside the scene file, wherever the scenes and the package are installed."""
from __future__ import annotations

import shutil

from posepoison.render.dataset_job import uses_standins
from posepoison.render.scene_spec import load_scene_spec

from helpers import DEFAULT_SCENE


def test_standins_found_beside_a_copied_scene(tmp_path):
    shutil.copytree(DEFAULT_SCENE.parent / "standins", tmp_path / "standins")
    shutil.copyfile(DEFAULT_SCENE, tmp_path / DEFAULT_SCENE.name)
    assert uses_standins(load_scene_spec(tmp_path / DEFAULT_SCENE.name)) == ["target", "trigger"]
    # a real mesh elsewhere is no stand-in
    real = tmp_path / "real"
    real.mkdir()
    shutil.copyfile(tmp_path / "standins" / "pitcher.obj", real / "pitcher.obj")
    spec = load_scene_spec(tmp_path / DEFAULT_SCENE.name, {"target_mesh": str(real / "pitcher.obj")})
    assert uses_standins(spec) == ["trigger"]
