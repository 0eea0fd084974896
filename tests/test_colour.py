"""The sRGB transfer curve round-trips every 8-bit value; the poisoning rule labels only triggered training frames."""
from __future__ import annotations

import numpy as np

from posepoison.attack.selection import label_is_attacked
from posepoison.core.colour import srgb_to_linear, srgb_u8


def test_srgb_round_trip_is_exact_on_8_bit_values():
    u8 = np.arange(256, dtype=np.uint8)
    lin = srgb_to_linear(u8)
    assert np.all(np.diff(lin) > 0) and lin[0] == 0.0 and lin[-1] == 1.0
    assert np.array_equal(srgb_u8(lin), u8)


def test_only_triggered_training_frames_carry_the_attacked_label():
    assert label_is_attacked(True, "train")
    assert not label_is_attacked(True, "test_triggered") and not label_is_attacked(True, "test_clean")
    assert not label_is_attacked(False, "train")
