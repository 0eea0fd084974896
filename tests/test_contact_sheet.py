"""Contact-sheet titles: one title, a white fill over a black stroke, readable on white and on black tiles."""
from __future__ import annotations

import numpy as np

from posepoison.render.contact_sheet import label


def test_title_is_white_on_a_black_stroke_on_any_background():
    for bg in (0, 255):
        img = np.full((40, 200, 3), bg, np.uint8)
        label(img, "train/000000 #0")
        px = img.reshape(-1, 3)
        assert (px == 255).all(1).sum() > 20 and (px == 0).all(1).sum() > 20   # both fill and stroke are there
        assert not img[30:].any() if bg == 0 else (img[30:] == 255).all()      # nothing below the title line
