"""The built-in distractor set (`--distractor-dir builtin`, render/clutter.py): the same bytes from every generation,
closed meshes of the stated sizes that load as distractors, placed in a render whose geometry stays exact."""
from __future__ import annotations

import hashlib
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from posepoison.core import bop
from posepoison.render.clutter import CATALOGUE, SIZE_RANGE_MM, VERSION, builtin_dir
from posepoison.render.frame import load_distractors
from posepoison.render.randomize import RandomizationConfig
from posepoison.render.scene_spec import load_scene_spec

from helpers import DEFAULT_SCENE, render
from test_randomize import check_geometry

# sha256 over the sorted (name, sha256) pairs of VERSION's files: a mesh that changes must come with a new VERSION,
# since the version names the cache folder that other workers and machines reuse
SET_SHA256 = "589ce947dea2a1b731ea0485d49f7681c95883095a5e93c9ceadce76315957fd"


def set_digest(folder) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_builtin_set_is_the_same_bytes_in_every_generation(tmp_path):
    """Two generations, one in another process with another hash seed, write byte-identical files."""
    a = builtin_dir(tmp_path / "a")
    code = f"from posepoison.render.clutter import builtin_dir; builtin_dir({str(tmp_path / 'b')!r})"
    subprocess.run([sys.executable, "-c", code], check=True, env={"PYTHONHASHSEED": "123", "PATH": ""})
    da, db = set_digest(a), set_digest(tmp_path / "b" / VERSION)
    assert a.name == VERSION and len(da) == len(CATALOGUE) == 24
    assert da == db
    assert not [p for p in (tmp_path / "a").iterdir() if p.name != VERSION], "temporary folder left behind"
    total = hashlib.sha256("".join(f"{k} {v}\n" for k, v in da.items()).encode()).hexdigest()
    assert total == SET_SHA256, "the built-in set changed: bump clutter.VERSION and SET_SHA256 together"


def test_builtin_meshes_load_as_distractors_closed_and_sized(tmp_path, monkeypatch):
    """Every mesh goes through the distractor loader (millimetres guessed, vertex colours, stable poses), is closed and
    wound outward, and its largest extent lies in the stated 2 to 20 cm."""
    monkeypatch.setenv("POSEPOISON_CACHE", str(tmp_path))
    spec = load_scene_spec(DEFAULT_SCENE)
    rand = RandomizationConfig(distractor_dir="builtin", distractors=(1, 2))
    rand.validate()
    pool = load_distractors(spec, rand, {r: o.obj_id for r, o in spec.objects.items()})
    assert len(pool) == 24
    extents_mm = []
    for d in pool:
        assert d.mesh_path.startswith(str(tmp_path / VERSION))
        assert d.unit_scale == 0.001 and d.mesh.colors_u8 is not None and len(np.unique(d.mesh.colors_u8, axis=0)) > 2
        tm = trimesh.Trimesh(d.mesh.vertices_m, d.mesh.faces, process=True)
        assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0, d.mesh_path
        assert len(d.stable[0]) >= 1
        extents_mm.append(1000 * np.ptp(d.mesh.vertices_m, axis=0).max())
    assert SIZE_RANGE_MM[0] - 1e-3 <= min(extents_mm) and max(extents_mm) <= SIZE_RANGE_MM[1] + 1e-3
    assert sorted(np.round(extents_mm, 3)) == sorted(float(s) for _, s in CATALOGUE)


def test_unwritable_cache_is_a_clear_error(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("POSEPOISON_CACHE", str(blocker / "cache"))
    with pytest.raises(ValueError, match="cannot write the built-in distractor set .*set POSEPOISON_CACHE"):
        RandomizationConfig(distractor_dir="builtin", distractors=(1, 2)).validate()


def test_render_with_builtin_distractors_places_them_and_stays_exact(tmp_path, monkeypatch):
    """64 x 48, 2 frames, 1 spp, 2 to 3 built-in distractors (annotated, so their masks and depth are checked too)."""
    monkeypatch.setenv("POSEPOISON_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    rand = RandomizationConfig(distractor_dir="builtin", distractors=(2, 3), annotate_distractors=True)
    manifest = render(out, frames=2, test_frames=0, spp=1, seed=3, size=(64, 48), randomization=rand)
    counts = []
    for sd in bop.find_scene_dirs(out):
        for rec in bop.load_json(sd / "scene_scenery.json").values():
            counts.append(len(rec["distractors"]))
            assert all(f"/{VERSION}/" in d["mesh"] for d in rec["distractors"])
    assert len(counts) == 2 and all(2 <= c <= 3 for c in counts)
    assert "distractor" in check_geometry(out)
    assert manifest["settings"]["randomization"]["distractor_dir"] == "builtin"
    files = set_digest(tmp_path / "cache" / VERSION)
    inputs = {k: v for k, v in manifest["inputs"].items() if f"/{VERSION}/" in k}
    assert {k.rsplit("/", 1)[1]: v for k, v in inputs.items()} == files
