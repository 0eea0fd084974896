"""The sRGB transfer curve, both ways: 8-bit sRGB colours and images to linear floats and back (IEC 61966-2-1)."""
from __future__ import annotations

import numpy as np


def srgb_to_linear(c_u8: np.ndarray) -> np.ndarray:
    """8-bit sRGB colours to linear floats in [0, 1]."""
    c = np.asarray(c_u8, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def srgb_u8(linear: np.ndarray) -> np.ndarray:
    """Linear RGB float (H,W,3) to 8-bit sRGB with the standard transfer curve."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.rint(s * 255.0).astype(np.uint8)
