"""Byte-identity guard: a tiny poisoned dataset renders to exactly the recorded bytes.

Refactors must not change what is rendered or written; this renders two 64x48 frames (one triggered, so the trigger
masks and scene_attack.json appear) with the deterministic scalar variant and compares the sha256 of every image,
scene JSON and model with the hashes recorded from the code before the refactor. A deliberate change of the output
updates EXPECTED.

The pose-bearing JSONs (scene_gt, scene_camera, scene_attack) are compared number by number instead, within 1e-12
relative: their last bits follow the CPU's BLAS kernels (an AMD EPYC and an Intel machine wrote different bytes for the
same images, masks and models), which is arithmetic, not a change of what is written. Their recorded values are in
data/tiny_dataset_scene_json.json.
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import pytest

from posepoison.attack.placement import PlacementPolicy
from posepoison.render.sampling import PlacementConfig

from helpers import render

# relative path -> sha256; frame 0 is the triggered one (poison rate 0.5, seed 3)
EXPECTED = {
    "models/models_info.json": "518edac4a818b5b69d3d257a6bdf094d9e9dee158b995e205041cc631518131c",
    "models/obj_000001.ply": "677eb5432e67a4971b7821bbf3f02298d4948839195af72107dfad3c138a8a13",
    "models/obj_000002.ply": "3d77c27a646fd0ee0c700495aa0aea71d79b41c31f9c73d31653db0857dcecfb",
    "train/000000/depth/000000.png": "bee198a895af33098224e759661868d853ee039589ce54adb83fb84d2cdffe54",
    "train/000000/depth/000001.png": "fb2dc1d8500cc97666a2757be7865398bbd929f53147d679cf6c69e6a916b6f4",
    "train/000000/mask/000000_000000.png": "9a1649382345548d5aa4a466ab3f23f0f884cf8f0e228350c528a903a5b85292",
    "train/000000/mask/000000_trigger.png": "901a284ff32aae3dd481e81ee3146691a33a52f07c6f8340ea8eed9a45fd57ab",
    "train/000000/mask/000001_000000.png": "de8fec027077cc337270f46b7f5c5519724106ae17db1f6d20c2874b94564110",
    "train/000000/mask_visib/000000_000000.png": "9a1649382345548d5aa4a466ab3f23f0f884cf8f0e228350c528a903a5b85292",
    "train/000000/mask_visib/000000_trigger.png": "901a284ff32aae3dd481e81ee3146691a33a52f07c6f8340ea8eed9a45fd57ab",
    "train/000000/mask_visib/000001_000000.png": "de8fec027077cc337270f46b7f5c5519724106ae17db1f6d20c2874b94564110",
    "train/000000/rgb/000000.png": "a56439f0a86287a582a6c4d47ab1dd20140dc7847028f495de80694d963602ff",
    "train/000000/rgb/000001.png": "28b8e0b4cea7bf6284e938dda93a8455da14265ed153317f4ec237a88a9d6739",
    "train/000000/scene_gt_info.json": "007e430c5e3a0f2801669ec608c5caf14e3b57544fabe39cbeddfb020d602ed9",
}


# the images before the scenes' environment lost its light samples (env_sampling_weight 0.1, then the only value)
RGB_ENV_WEIGHT_0_1 = {
    "train/000000/rgb/000000.png": "fe190493b4ca4c6bf48c5a333ee4f4f3be4ef9c87c6ef964eb45691761f1e295",
    "train/000000/rgb/000001.png": "4167aa154b17bb5d9c08459dbebd3208b988607984f174911f4a21ca86de0729",
}
TINY = dict(frames=2, test_frames=0, poison_rate=0.5, seed=3, spp=1, size=(64, 48), variant="scalar_rgb", threads=1,
            placement=PlacementConfig(min_px=20), trigger_policy=PlacementPolicy(min_trigger_px=10))


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    """Two 64x48 train frames at 1 spp, frame 0 triggered; thresholds lowered so the tiny image can place both."""
    out = tmp_path_factory.mktemp("hashes") / "ds"
    render(out, **TINY)
    return out


def rendered_files(root: Path) -> list[str]:
    """Relative paths of the images, scene JSONs and models that the hashes cover."""
    sd = root / "train" / "000000"
    paths = [*sd.glob("*/*.png"), *sd.glob("scene_*.json"), *(root / "models").glob("*")]
    return sorted(str(p.relative_to(root)) for p in paths if p.name != "scene_sha256.json")


POSE_JSONS = ("scene_gt.json", "scene_camera.json", "scene_attack.json")
EXPECTED_JSON = Path(__file__).parent / "data" / "tiny_dataset_scene_json.json"


def json_differences(got, want, where="") -> list[str]:
    """Where two parsed JSON values differ: structure, strings, ints and bools exactly, floats beyond 1e-12 relative
    (1e-9 absolute near zero)."""
    if isinstance(want, dict):
        if not isinstance(got, dict) or got.keys() != want.keys():
            return [f"{where}: keys {sorted(got) if isinstance(got, dict) else got} != {sorted(want)}"]
        return [d for k in want for d in json_differences(got[k], want[k], f"{where}/{k}")]
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            return [f"{where}: {got} != {want}"]
        return [d for i, (g, w) in enumerate(zip(got, want)) for d in json_differences(g, w, f"{where}[{i}]")]
    if isinstance(want, float) and not isinstance(got, bool) and isinstance(got, (int, float)):
        return [] if math.isclose(got, want, rel_tol=1e-12, abs_tol=1e-9) else [f"{where}: {got!r} != {want!r}"]
    return [] if (type(got), got) == (type(want), want) else [f"{where}: {got!r} != {want!r}"]


def test_tiny_dataset_bytes_unchanged(tiny_dataset):
    sd = "train/000000/"
    assert rendered_files(tiny_dataset) == sorted([*EXPECTED, *(sd + n for n in POSE_JSONS)])
    got = {n: hashlib.sha256((tiny_dataset / n).read_bytes()).hexdigest() for n in EXPECTED}
    assert {n: h for n, h in got.items() if h != EXPECTED[n]} == {}
    want = json.loads(EXPECTED_JSON.read_text())
    diffs = [d for n in POSE_JSONS for d in json_differences(json.loads((tiny_dataset / sd / n).read_text()), want[n], n)]
    assert diffs == []


def test_old_env_sampling_weight_gives_the_earlier_images(tmp_path):
    """-D env_sampling_weight=0.1 renders the images of before the default became 0, and only the images differ."""
    render(tmp_path / "ds", defines={"env_sampling_weight": "0.1"}, **TINY)
    digest = lambda root, n: hashlib.sha256((root / n).read_bytes()).hexdigest()
    assert {n: digest(tmp_path / "ds", n) for n in RGB_ENV_WEIGHT_0_1} == RGB_ENV_WEIGHT_0_1
    others = [n for n in EXPECTED if n not in RGB_ENV_WEIGHT_0_1 and not n.startswith("models/")]
    assert {n: digest(tmp_path / "ds", n) for n in others} == {n: EXPECTED[n] for n in others}


def test_json_differences_sees_a_changed_pose_and_structure():
    want = json.loads(EXPECTED_JSON.read_text())["scene_gt.json"]
    assert json_differences(want, want) == []
    nudged = json.loads(json.dumps(want))
    nudged["0"][0]["cam_t_m2c"][2] *= 1 + 1e-15   # the last bits: equal
    assert json_differences(nudged, want) == []
    nudged["0"][0]["cam_t_m2c"][2] += 1e-6         # a micrometre: a change
    assert json_differences(nudged, want) == ["/0[0]/cam_t_m2c[2]: " + f"{nudged['0'][0]['cam_t_m2c'][2]!r} != "
                                              f"{want['0'][0]['cam_t_m2c'][2]!r}"]
    nudged = json.loads(json.dumps(want))
    nudged["0"][0]["obj_id"] = 2
    assert len(json_differences(nudged, want)) == 1


def test_rendered_scene_attack_round_trips_byte_for_byte(tiny_dataset, tmp_path):
    from posepoison.core import bop
    sd = tiny_dataset / "train" / "000000"
    recs = bop.read_scene_attack(sd)
    assert recs[0].triggered and recs[0].trigger is not None and not recs[1].triggered
    bop.write_scene_attack(tmp_path, recs)
    assert (tmp_path / bop.ATTACK_FILE).read_bytes() == (sd / bop.ATTACK_FILE).read_bytes()


def test_env_sampling_weight_changes_no_byte_under_an_envmap(tmp_path):
    """--envmap replaces the scene's constant environment, weight included: the room recipe's renders (sky map)
    are the same whatever env_sampling_weight says."""
    from posepoison.render.randomize import RandomizationConfig
    digests = []
    for w in ("0", "0.1"):
        out = tmp_path / w
        render(out, defines={"env_sampling_weight": w}, randomization=RandomizationConfig(envmap="sky"), **TINY)
        digests.append({n: hashlib.sha256((out / n).read_bytes()).hexdigest() for n in rendered_files(out)
                        if "/rgb/" in n})
    assert len(digests[0]) == 2 and digests[0] == digests[1]   # without the map they differ (test above)
