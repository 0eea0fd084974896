"""Byte-identity guard: a tiny poisoned dataset renders to exactly the recorded bytes.

Refactors must not change what is rendered or written; this renders two 64x48 frames (one triggered, so the trigger
masks and scene_attack.json appear) with the deterministic scalar variant and compares the sha256 of every image,
scene JSON and model with the hashes recorded from the code before the refactor. A deliberate change of the output
updates EXPECTED.
"""
from __future__ import annotations

import hashlib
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
    "train/000000/rgb/000000.png": "14081fb67aca94fc3bc942eb553cfd510a28c5ba1aabbd917acfe11cc5c07562",
    "train/000000/rgb/000001.png": "40da65b00fe85334d99e5f988477e2807b6a6cb00c6aaedcbc4afc200001c318",
    "train/000000/scene_attack.json": "de6c242e9972bbc39a23c98338dfa8949012df31d7a4398a9d593d0f7fe472ff",
    "train/000000/scene_camera.json": "ece30977d9c849a9d3fc653b08567b05e01d3aa33c7a48bd2ecebd2572679edb",
    "train/000000/scene_gt.json": "3344429e863e7a875ea0f9443756ac43dd9963331b504c4bf68dca89ef082745",
    "train/000000/scene_gt_info.json": "007e430c5e3a0f2801669ec608c5caf14e3b57544fabe39cbeddfb020d602ed9",
}


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    """Two 64x48 train frames at 1 spp, frame 0 triggered; thresholds lowered so the tiny image can place both."""
    out = tmp_path_factory.mktemp("hashes") / "ds"
    render(out, frames=2, test_frames=0, poison_rate=0.5, seed=3, spp=1, size=(64, 48), variant="scalar_rgb",
           threads=1, placement=PlacementConfig(min_px=20), trigger_policy=PlacementPolicy(min_trigger_px=10))
    return out


def rendered_files(root: Path) -> list[str]:
    """Relative paths of the images, scene JSONs and models that the hashes cover."""
    sd = root / "train" / "000000"
    paths = [*sd.glob("*/*.png"), *sd.glob("scene_*.json"), *(root / "models").glob("*")]
    return sorted(str(p.relative_to(root)) for p in paths if p.name != "scene_sha256.json")


def test_tiny_dataset_bytes_unchanged(tiny_dataset):
    assert rendered_files(tiny_dataset) == sorted(EXPECTED)
    got = {n: hashlib.sha256((tiny_dataset / n).read_bytes()).hexdigest() for n in EXPECTED}
    assert {n: h for n, h in got.items() if h != EXPECTED[n]} == {}


def test_rendered_scene_attack_round_trips_byte_for_byte(tiny_dataset, tmp_path):
    from posepoison.core import bop
    sd = tiny_dataset / "train" / "000000"
    recs = bop.read_scene_attack(sd)
    assert recs[0].triggered and recs[0].trigger is not None and not recs[1].triggered
    bop.write_scene_attack(tmp_path, recs)
    assert (tmp_path / bop.ATTACK_FILE).read_bytes() == (sd / bop.ATTACK_FILE).read_bytes()
