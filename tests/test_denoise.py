"""--denoise: OIDN on rgb/ with albedo and normals from the same pass. Without it, rgb/ is byte for byte what it was
before the option existed; with it, depth and masks are byte-identical, the image is closer to a converged one, and
the settings record the denoiser. pyoidn (the extra `denoise`) is optional: the tests that run it skip without it."""
from __future__ import annotations

import hashlib
import importlib.util
import json
import sys
import tempfile

import numpy as np
import pytest

from helpers import DEFAULT_SCENE, render

HAS_PYOIDN = importlib.util.find_spec("pyoidn") is not None
needs_pyoidn = pytest.mark.skipif(not HAS_PYOIDN, reason="pyoidn not installed (pip install 'posepoison[denoise]')")
TINY = dict(frames=2, test_frames=0, spp=4, size=(64, 48), threads=1)

# sha256 of the tiny render's files (TINY, seed 0, scenes/ycb_banana.xml, llvm_ad_rgb, Mitsuba 3.9.1) from the code
# before --denoise existed; the two RGB hashes since RGB PNGs are written at zlib level 1 (the same pixels: they
# re-encode at level 3 to the bytes recorded before), and again since the scene's environment has no light samples
# (env_sampling_weight 0; tests/test_render_hashes.py checks that 0.1 gives the images of before)
GOLDEN_LLVM = {
    "rgb/000000.png": "9071d65d0b5997d79929660a3b6c32a2328fb0cebc48a59660b66f176aba717e",
    "rgb/000001.png": "1f47ec705cf7f1a32debfe37697f6d264ee951b2a8f4acd5a266229ab5cd0c10",
    "depth/000000.png": "8967012f6ea87b226d0fef28e0443e74c2ec38a6f4c0297b71155ddb462ad205",
    "depth/000001.png": "1e261b8096d26efaf9d7fdf8c141fca1b651d8dd7b1ae4cb4ab17695e71febce",
    "mask/000000_000000.png": "1e13dfcfddf0900deea392fd652cdc7306491b57236465bf1603d152dd6b71f9",
    "mask_visib/000001_000000.png": "6e157cd93bbabe8fc6c3fce3ce36d63480820c3e1971e745059de1fc945c9734",
}


def shard_hashes(out) -> dict:
    """{path relative to train/000000: sha256} of every PNG of the first training shard."""
    d = out / "train" / "000000"
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob("*.png"))}


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    out = tmp_path_factory.mktemp("plain") / "ds"
    return out, render(out, **TINY)


@pytest.fixture(scope="module")
def denoised(tmp_path_factory):
    from posepoison.render.denoise import DenoiseConfig
    out = tmp_path_factory.mktemp("denoised") / "ds"
    return out, render(out, denoise=DenoiseConfig("oidn", "high", keep_noisy=True), **TINY)


def test_rgb_without_denoise_is_byte_identical_to_before(plain):
    out, man = plain
    if man["variant"] != "llvm_ad_rgb":
        pytest.skip(f"the recorded hashes are of llvm_ad_rgb renders, this machine renders {man['variant']}")
    got = shard_hashes(out)
    assert {k: got[k] for k in GOLDEN_LLVM} == GOLDEN_LLVM
    assert "denoise" not in man["settings"]  # off: the fingerprint of datasets made before the option
    assert not (out / "train" / "000000" / "rgb_noisy").exists()


@needs_pyoidn
def test_denoise_keeps_geometry_and_the_noisy_image_and_changes_only_rgb(plain, denoised):
    (out0, man0), (out1, man1) = plain, denoised
    h0, h1 = shard_hashes(out0), shard_hashes(out1)
    geometry = [k for k in h0 if not k.startswith("rgb")]
    assert len(geometry) == 6  # depth, mask, mask_visib of 2 frames
    assert {k: h1[k] for k in geometry} == {k: h0[k] for k in geometry}
    for i in range(2):  # rgb_noisy/ is the image rgb/ holds without --denoise: the aov pass keeps the samples
        assert h1[f"rgb_noisy/{i:06d}.png"] == h0[f"rgb/{i:06d}.png"]
        assert h1[f"rgb/{i:06d}.png"] != h0[f"rgb/{i:06d}.png"]
    from posepoison.render.denoise import oidn_version
    assert man1["settings"]["denoise"] == {"denoiser": "oidn", "quality": "high", "keep_noisy": True,
                                           "version": oidn_version()}
    assert man1["settings_sha256"] != man0["settings_sha256"]
    files = json.loads((out1 / "train" / "000000" / "scene_sha256.json").read_text())["frames"]["0"]
    assert "rgb_noisy/000000.png" in files  # hashed like every other file: verify and repair cover it


@needs_pyoidn
def test_denoised_image_is_closer_to_a_converged_one_at_2_spp():
    from posepoison.render.bench import pose_frame, rmse
    from posepoison.render.denoise import OidnDenoiser
    from posepoison.render.dataset_job import Job, RenderSettings
    s = RenderSettings(scene=str(DEFAULT_SCENE), out=tempfile.mkdtemp(), spp=2, size=(64, 48), threads=1)
    fr = Job(s).renderer
    ms, denoiser = fr.ms, OidnDenoiser("high", threads=1)
    ratios = []
    for i in range(2):
        pose_frame(fr, s, i)
        ms.spp = 256
        ref = ms.render_rgb(99)
        ms.spp = 2
        noisy, albedo, normal = ms.render_rgb_aux(7)
        assert np.array_equal(noisy, ms.render_rgb(7))  # the same radiance samples as the plain render
        assert albedo.min() >= 0 and albedo.max() <= 1 and np.abs(normal).max() <= 1 + 1e-5
        if i == 0:  # the second pass sees the same pixel samples as one aov integrator nesting the path tracer
            import mitsuba as mi
            nested = mi.load_dict({"type": "aov", "aovs": "albedo:albedo,nn:sh_normal",
                                   "integrator": ms.scene.integrator()})
            one = np.array(mi.render(ms.scene, sensor=ms.sensor, integrator=nested, spp=2, seed=7))
            assert np.array_equal(one[..., :3], noisy)
            assert np.array_equal(one[..., 3:6], albedo) and np.array_equal(one[..., 6:9], normal)
        ratios.append(rmse(denoiser(noisy, albedo, normal), ref) / rmse(noisy, ref))
    # measured 0.26 and 0.32 against a 1024-spp reference
    assert max(ratios) < 0.5, ratios


@needs_pyoidn
def test_each_quality_is_its_own_fingerprint():
    from posepoison.render.denoise import DenoiseConfig
    from posepoison.render.dataset_job import RenderSettings
    fp = [RenderSettings(scene=str(DEFAULT_SCENE), denoise=d).fingerprint_dict()
          for d in (None, DenoiseConfig(quality="fast"), DenoiseConfig(quality="high"))]
    assert "denoise" not in fp[0]
    assert fp[1]["denoise"]["quality"] == "fast" and fp[1] != fp[2]


def test_denoise_without_pyoidn_is_refused_naming_the_extra(capsys, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyoidn", None)  # import pyoidn now raises ImportError
    from posepoison.render.cli import main
    out = tmp_path / "out"
    rc = main([str(DEFAULT_SCENE), "--out", str(out), "--size", "64x48", "--spp", "1", "--frames", "1", "--quiet",
               "--no-contact-sheet", "--denoise"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("render-poison: error: ") and "pip install 'posepoison[denoise]'" in err, err
    assert not out.exists()


@pytest.mark.parametrize("flag", [["--keep-noisy"], ["--denoise-quality", "fast"]])
def test_denoise_options_without_denoise_are_refused(capsys, tmp_path, flag):
    from posepoison.render.cli import main
    out = tmp_path / "out"
    rc = main([str(DEFAULT_SCENE), "--out", str(out), "--frames", "1", "--quiet", *flag])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("render-poison: error: ") and "add --denoise" in err, err
    assert not out.exists()


@needs_pyoidn
def test_denoised_bytes_do_not_depend_on_the_thread_count():
    from posepoison.render.denoise import OidnDenoiser
    rng = np.random.default_rng(0)  # any layout of workers x threads must give the same frames
    color, albedo = rng.random((2, 48, 64, 3), dtype=np.float32)
    normal = rng.random((48, 64, 3), dtype=np.float32) * 2 - 1
    one, two = (OidnDenoiser("high", t)(color, albedo, normal) for t in (1, 2))
    assert np.array_equal(one, two) and not np.array_equal(one, color)
