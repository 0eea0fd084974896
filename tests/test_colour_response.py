"""A camera's colour response: eval/colour_stats.py measures per-channel gains of photos against the model's own
colours, render-poison's --rgb-gains applies such gains, and the measurement sees them."""
from __future__ import annotations

import numpy as np
import pytest

from posepoison.eval import colour_stats
from posepoison.render.cli import main as render_main
from posepoison.render.sensor_noise import RgbDegradeConfig, degrade_rgb, white_balance_u8

from helpers import REPO, SHARED, render

REAL = SHARED / "datasets" / "linemod_cat" / "test" / "000006"


def test_white_balance_identity_and_one_channel():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(8, 9, 3), dtype=np.uint8)
    assert np.array_equal(white_balance_u8(img, (1, 1, 1)), img)
    out = white_balance_u8(img, (1, 1, 0.25))
    assert np.array_equal(out[..., :2], img[..., :2])
    lin = lambda u8: colour_stats.srgb_to_linear(u8)
    big = lin(img[..., 2]) > 0.05   # away from 8-bit quantisation
    assert np.allclose(lin(out[..., 2])[big] / lin(img[..., 2])[big], 0.25, rtol=0.06)


def test_degrade_without_gains_keeps_its_bytes_and_settings():
    """Gains off: the same random stream, bytes and settings as before gains existed."""
    img = np.full((16, 16, 3), 120, np.uint8)
    a, done_a = degrade_rgb(np.random.default_rng(3), img, RgbDegradeConfig())
    b, _ = degrade_rgb(np.random.default_rng(3), img, RgbDegradeConfig(wb_gains=None, wb_jitter=0.3))
    assert np.array_equal(a, b) and "wb_gains" not in done_a
    assert set(RgbDegradeConfig().to_dict()) == {"noise_sigma", "blur_sigma_px", "jpeg_quality", "exposure_stops"}
    with pytest.raises(ValueError, match="three positive numbers"):
        RgbDegradeConfig(wb_gains=(1, 0, 1))


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """The same two frames rendered with and without blue halved by the camera."""
    from posepoison.render.sensor_noise import RgbDegradeConfig as C
    base = dict(frames=2, test_frames=0, splits=("train",), size=(160, 120), spp=4, seed=2)
    plain, blue = tmp_path_factory.mktemp("plain"), tmp_path_factory.mktemp("blue")
    render(plain, rgb_degrade=C(noise_sigma=0.0, jpeg_quality=(100, 100)), **base)
    render(blue, rgb_degrade=C(noise_sigma=0.0, jpeg_quality=(100, 100), wb_gains=(1.0, 1.0, 0.5)), **base)
    return plain, blue


def test_measured_gains_see_the_applied_gains(pair):
    plain, blue = (colour_stats.split_colour_stats(d / "train" / "000000", obj_id=1) for d in pair)
    assert plain["vertices"] > 200
    assert blue["gains_rgb"][2] / plain["gains_rgb"][2] == pytest.approx(0.5, rel=0.08)
    assert blue["gains_rgb"][0] / plain["gains_rgb"][0] == pytest.approx(1.0, rel=0.05)


def test_rgb_gains_need_rgb_degrade(tmp_path, capsys):
    assert render_main([str(REPO / "scenes" / "ycb_banana.xml"), "--out", str(tmp_path / "o"), "--frames", "1", "--rgb-gains", "1,1,0.5"]) == 2
    err = capsys.readouterr().err
    assert "add --rgb-degrade" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.shared
@pytest.mark.skipif(not REAL.is_dir(), reason="needs ../shared/datasets/linemod_cat")
def test_real_kinect_frames_hold_less_blue_than_the_scan(capsys):
    """The LINEMOD Kinect photographs hold less blue, relative to green, than the cat scan's own vertex colours."""
    assert colour_stats.main([str(REAL), "--obj-id", "6", "--stride", "100"]) == 0
    out = capsys.readouterr().out
    st = colour_stats.split_colour_stats(REAL, 6, stride=100)
    assert st["frames"] == 8 and 0.5 < st["gains_rgb"][2] < 0.85 and st["gains_rgb"][1] == 1.0
    assert "gains R" in out
