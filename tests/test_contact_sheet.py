"""Contact-sheet titles: one title, a white fill over a black stroke that follows it, readable on any tile."""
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


def test_stroke_follows_the_letters_along_a_long_title():
    """A thicker black draw under the white one advanced wider per glyph: along 'train/000000 #0 TRIGGER' its
    letters started 5 px right of the white ones and ended 8 px right: a second, shifted title."""
    img = np.full((40, 320, 3), 128, np.uint8)
    label(img, "train/000000 #0 TRIGGER")
    cols_white = np.nonzero((img == 255).all(2).any(0))[0]
    cols_black = np.nonzero((img == 0).all(2).any(0))[0]
    # the stroke surrounds the fill at both ends, by a few pixels
    assert 0 <= cols_white.min() - cols_black.min() <= 4 and 0 <= cols_black.max() - cols_white.max() <= 4
