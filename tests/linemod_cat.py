"""A few frames of ../shared/datasets/linemod_cat (786 real LINEMOD cat frames, BOP layout, checked labels) copied
into a small BOP dataset, so that tests on real data stay fast (test fixture helper)."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from posepoison.core import bop

LINEMOD_CAT = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "linemod_cat"
SCENE = "000006"   # the cat's scene folder (obj_id 6)
OBJ_ID = 6


def frame_ids(n: int) -> list[int]:
    """n image ids spread evenly over the sequence (consecutive frames are near-copies of each other)."""
    ids = sorted(bop.read_scene_gt(LINEMOD_CAT / "test" / SCENE))
    return [ids[int(i)] for i in np.linspace(0, len(ids) - 1, n).round()]


def subset(dst, im_ids, images: bool = True) -> Path:
    """DST/camera.json, DST/models/ and DST/test/000006/ holding only `im_ids` (with their image files when
    `images`, else the scene JSONs alone), as writable copies; returns DST."""
    dst, src = Path(dst), LINEMOD_CAT / "test" / SCENE
    shutil.copytree(LINEMOD_CAT / "models", dst / "models", copy_function=shutil.copyfile)
    shutil.copyfile(LINEMOD_CAT / "camera.json", dst / "camera.json")
    if images:
        bop.write_scene_subset(src, dst / "test" / SCENE, im_ids)
        return dst
    keep = {str(i) for i in im_ids}
    for name in ("scene_gt.json", "scene_camera.json"):
        raw = bop.load_json(src / name)
        bop.write_json_atomic(dst / "test" / SCENE / name, {k: v for k, v in raw.items() if k in keep})
    return dst
