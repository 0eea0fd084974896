"""A frame's PNGs compressed side by side on threads (core/threads.py) are the bytes one thread writes; sRGB encoding
of float32 images by lookup tables (core/colour.py) gives the reference curve's bytes."""
from __future__ import annotations

import numpy as np
import pytest

from posepoison.core import bop, colour, threads


@pytest.fixture
def cores(monkeypatch):
    """Set the core count core/threads.py sees (so the threaded path runs on a one-core CI machine too)."""
    def set_cores(n: int):
        monkeypatch.setattr(threads, "cpu_cores", lambda: n)
    return set_cores


def test_thread_map_keeps_order_and_raises(cores):
    cores(4)
    assert threads.thread_map(lambda x: x * x, range(10)) == [x * x for x in range(10)]

    def fail(x):
        if x == 3:
            raise ValueError("item 3")
        return x
    with pytest.raises(ValueError, match="item 3"):
        threads.thread_map(fail, range(6))


def _frame(rng) -> bop.FrameRecord:
    H, W = 120, 160
    masks = [rng.random((H, W)) < 0.3 for _ in range(4)]
    obj = bop.ObjectAnnotation(1, np.eye(3), np.array([0.0, 0.0, 500.0]), masks[0], masks[0] & masks[1],
                               [0, 0, W, H])
    return bop.FrameRecord(im_id=0, rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                           depth_mm=rng.uniform(0, 2000, (H, W)), K=np.diag([500.0, 500.0, 1.0]),
                           R_w2c=np.eye(3), t_w2c_mm=np.zeros(3), objects=[obj],
                           extra_masks={"trigger": (masks[2], masks[2] & masks[3])},
                           extra_images={"depth_noisy": rng.integers(0, 60000, (H, W), dtype=np.uint16)})


def test_frame_pngs_compressed_in_threads_are_one_threads_bytes(cores, tmp_path):
    written = {}
    for n in (1, 4):
        cores(n)
        w = bop.SceneWriter(tmp_path / f"cores{n}")
        w.write_frame(_frame(np.random.default_rng(5)))
        written[n] = {p.relative_to(w.dir): p.read_bytes() for p in sorted(w.dir.rglob("*")) if p.is_file()}
    assert len(written[1]) == 8  # rgb, depth, depth_noisy, 2 target and 2 trigger masks, the frame record
    assert written[4] == written[1]


def test_srgb_u8_float32_lookup_is_the_reference_curve():
    """Exact where it can go wrong: every float32 within 300 ulps of each of the 255 steps, the special values, and a
    random image (all 2^32 bit patterns agreed when checked once, in 3 minutes: too long for the suite)."""
    base, step = colour._f32_tables()
    steps = step[step != 0xFFFFFFFF].astype(np.int64)
    assert len(steps) == 255  # one step per 8-bit value, each in its own bucket
    near = (steps[:, None] + np.arange(-300, 301)[None, :]).reshape(-1).astype(np.uint32).view(np.float32)
    special = np.array([0.0, -0.0, 1.0, 1.5, -1.0, np.inf, -np.inf, np.nan, -np.nan, 1e-45, 0.0031308, 1e30],
                       dtype=np.float32)
    rng = np.random.default_rng(0)
    image = rng.uniform(-0.1, 1.2, (480, 640, 3)).astype(np.float32)
    with np.errstate(invalid="ignore"):
        for x in (near, np.resize(special, colour.F32_TABLE_MIN_SIZE), image):
            assert np.array_equal(colour._srgb_u8_f32(x), colour._srgb_u8(x))
            assert np.array_equal(colour.srgb_u8(x), colour._srgb_u8(x))
    assert colour.srgb_u8(image[::2, ::2]).shape == (240, 320, 3)  # a strided view is read by value, not by bits
