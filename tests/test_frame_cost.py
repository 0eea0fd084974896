"""The fixed per-frame work, made cheaper without changing a byte: exact geometry traces its rays once and the stable
resting poses of a mesh are computed once per content and read back bit for bit; a hidden object leaves one
zero-area triangle in the scene and comes back bit for bit; distractors of one material share a BSDF; a failed
write still fails the run; the bare renderer bench-overhead compares with draws the pipeline's frames."""
from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import DEFAULT_SCENE, render


def test_stable_rotations_cached_bit_for_bit_and_damage_recomputed(tmp_path):
    import trimesh
    from posepoison.render.meshes import _stable_rotations, stable_rotations
    box = trimesh.creation.box((0.04, 0.06, 0.10))
    v, f = np.asarray(box.vertices, np.float64), np.asarray(box.faces, np.int64)
    fresh = _stable_rotations(v, f, 0.02, 8)
    first = stable_rotations(v, f, cache_dir=tmp_path)
    entries = list(tmp_path.glob("*.npz"))
    assert len(entries) == 1
    again = stable_rotations(v, f, cache_dir=tmp_path)
    for a, b, c in zip(fresh, first, again):
        assert a.dtype == b.dtype == c.dtype and np.array_equal(a, b) and np.array_equal(a, c)
    assert len(fresh[0]) == 6 and np.isclose(fresh[1].sum(), 1.0)  # a box rests on any of its six faces
    # another mesh is another entry; a damaged entry is computed again and replaced
    stable_rotations(v * 2.0, f, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    entries[0].write_bytes(b"not an npz")
    R, p = stable_rotations(v, f, cache_dir=tmp_path)
    assert np.array_equal(R, fresh[0]) and np.array_equal(p, fresh[1])
    with np.load(entries[0]) as z:
        assert np.array_equal(z["R"], fresh[0])


def test_geometry_traces_each_ray_batch_once(tmp_path):
    """Reading t, the shape and the validity of one intersection one by one traced every ray three times."""
    from posepoison.render.variant import select_variant
    variant = select_variant(None)[0]
    if variant.startswith("scalar"):
        pytest.skip("the kernel count is a property of the vectorised (llvm) variant")
    import drjit as dr
    from posepoison.render.dataset_job import Job, RenderSettings
    from posepoison.render.bench import pose_frame
    s = RenderSettings(scene=str(DEFAULT_SCENE), out=str(tmp_path / "ds"), spp=1, size=(64, 48))
    fr = Job(s).renderer
    pose_frame(fr, s, 0)
    fr.ms.geometry({})  # warm-up: compile
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        depth, visible, _ = fr.ms.geometry({})
        launched = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert len(launched) == 1, [k.get("operation_count") for k in launched]
    assert depth.shape == (48, 64) and visible["target"].any() and set(visible) >= {"target", "trigger"}


def test_hidden_object_is_one_triangle_and_comes_back_bit_for_bit(tmp_path):
    """A hidden distractor slot keeps one zero-area triangle (its whole mesh collapsed to a point cost the BVH and
    every ray as much as drawing it); shown again, its faces, colours and the rendered pixels are those of a scene that
    never hid it, and a tint set while it was hidden is what it shows with."""
    import drjit as dr
    from posepoison.render.dataset_job import Job, RenderSettings
    from posepoison.render.randomize import RandomizationConfig
    s = RenderSettings(scene=str(DEFAULT_SCENE), out=str(tmp_path / "ds"), spp=2, size=(64, 48),
                       randomization=RandomizationConfig(distractors=(1, 2), distractor_dir="builtin"))
    from posepoison.render.bench import pose_frame
    fr = Job(s).renderer
    ms = fr.ms                # the pool is hidden from the start; mesh_buffer holds its buffers as loaded
    T_target = pose_frame(fr, s, 0)[1]
    role = "distractor_0"
    faces0, colour0 = ms.mesh_buffer(role, "faces"), ms.mesh_buffer(role, "vertex_color")
    assert faces0.size > 3 and colour0.size == 3 * len(ms.base_v[role])
    # the builtin pool's vertex-colour materials are one BSDF, the objects of interest keep their own
    bsdfs = {sh.id(): sh.bsdf() for sh in ms.scene.shapes()}
    pool = [k for k in bsdfs if k.startswith("distractor_")]
    assert len(pool) > 3 and len({id(bsdfs[k]) for k in pool}) == 1 and bsdfs["target"] is not bsdfs[pool[0]]
    T = T_target.copy()
    T[:3, 3] += (0.0, 0.0, 0.12)   # above the target, in view
    ms.set_object_pose(role, T)
    ms.update()
    img_fresh = ms.render_rgb(7)
    assert np.array_equal(np.array(ms.params[f"{role}.faces"]), faces0)
    ms.set_object_pose(role, None)
    ms.update()
    assert dr.width(ms.params[f"{role}.faces"]) == 3 and dr.width(ms.params[f"{role}.vertex_positions"]) == 9
    assert dr.width(ms.params[f"{role}.vertex_color"]) == 9
    assert not np.array_equal(ms.render_rgb(7), img_fresh)
    ms.set_object_pose(role, T)
    ms.update()
    assert np.array_equal(np.array(ms.params[f"{role}.faces"]), faces0)
    assert np.array_equal(np.array(ms.params[f"{role}.vertex_color"]), colour0)
    assert np.array_equal(ms.render_rgb(7), img_fresh)
    ms.set_object_pose(role, None)
    ms.set_object_tint(role, (0.5, 1.0, 2.0))
    assert dr.width(ms.params[f"{role}.vertex_color"]) == 9  # a hidden slot takes the tint when shown
    ms.set_object_pose(role, T)
    ms.update()
    got = np.array(ms.params[f"{role}.vertex_color"]).reshape(-1, 3)
    assert np.allclose(got, colour0.reshape(-1, 3) * (0.5, 1.0, 2.0), rtol=1e-6)


def test_write_error_fails_the_run_and_finished_frames_stay(tmp_path, monkeypatch):
    """A frame whose write fails fails the run; the frames written before it stay complete and a rerun renders only
    the rest."""
    from posepoison.core import bop
    real = bop.SceneWriter.write_frame
    calls = []

    def flaky(self, rec):
        calls.append(rec.im_id)
        if len(calls) == 3:
            raise OSError("disk full (injected)")
        return real(self, rec)

    monkeypatch.setattr(bop.SceneWriter, "write_frame", flaky)
    out = tmp_path / "ds"
    with pytest.raises(OSError, match="injected"):
        render(out, frames=5, test_frames=0, splits=("train",), spp=1, size=(160, 120), seed=3)
    recs = sorted(p.name for p in (out / "train").glob("*/.frames/*.json"))
    assert recs == ["000000.json", "000001.json"]
    monkeypatch.setattr(bop.SceneWriter, "write_frame", real)
    calls.clear()
    man = render(out, frames=5, test_frames=0, splits=("train",), spp=1, size=(160, 120), seed=3)
    assert man["complete"]
    gt = json.loads(next((out / "train").glob("*/scene_gt.json")).read_text())
    assert sorted(map(int, gt)) == [0, 1, 2, 3, 4]


def test_bench_overhead_bare_renderer_repeats_the_pipelines_frames(tmp_path):
    """The bare renderer bench-overhead compares with draws the same camera, target pose and lights as the pipeline
    kept (retries included): the images agree up to sample noise (its sensor draws other pixel samples)."""
    import cv2
    import subprocess
    import sys
    kw = dict(frames=2, test_frames=0, splits=("train",), spp=4, size=(160, 120), seed=2)
    render(tmp_path / "pipe", **kw)
    r = subprocess.run([sys.executable, "-m", "posepoison.render.bench_overhead", "--bare", str(DEFAULT_SCENE),
                        "--out", str(tmp_path / "bare"), "--frames", "2", "--spp", "4", "--size", "160x120",
                        "--poses-from", str(tmp_path / "pipe")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    for i in range(2):
        bare = cv2.imread(str(tmp_path / "bare" / f"{i:06d}.png")).astype(np.float64)
        pipe = cv2.imread(str(tmp_path / "pipe" / "train" / "000000" / "rgb" / f"{i:06d}.png")).astype(np.float64)
        blur = lambda x: cv2.GaussianBlur(x, (9, 9), 3)
        assert np.abs(blur(bare) - blur(pipe)).mean() < 2.0  # another view or pose differs by tens of levels


def test_bench_leaves_no_scratch_folder(tmp_path):
    """render-poison bench writes its frames into a scratch folder that goes when it exits (runs had left 5 MB each
    in /tmp)."""
    import os
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "posepoison.render.cli", "bench", str(DEFAULT_SCENE), "--frames", "1",
                        "--spp", "1", "--size", "64x48"], capture_output=True, text=True, timeout=600,
                       env={**os.environ, "TMPDIR": str(tmp_path)})
    assert r.returncode == 0, r.stderr[-2000:]
    assert "frames/min" in r.stdout and list(tmp_path.iterdir()) == []
