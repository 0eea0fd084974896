"""The sRGB transfer curve, both ways (IEC 61966-2-1): floats in [0, 1] (srgb_decode / srgb_encode) and 8-bit
colours and images (srgb_to_linear / srgb_u8). Every sRGB conversion in the package goes through here."""
from __future__ import annotations

import numpy as np


def srgb_decode(s: np.ndarray) -> np.ndarray:
    """sRGB values in [0, 1] (any shape) to linear float64."""
    s = np.asarray(s, dtype=np.float64)
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4)


def srgb_encode(lin: np.ndarray) -> np.ndarray:
    """Linear values in [0, 1] (any shape) to sRGB float64 in [0, 1]; not clipped: clip first if out of range."""
    x = np.asarray(lin, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_to_linear(c_u8: np.ndarray) -> np.ndarray:
    """8-bit sRGB colours to linear floats in [0, 1]."""
    return srgb_decode(np.asarray(c_u8, dtype=np.float64) / 255.0)


def srgb_u8(linear: np.ndarray) -> np.ndarray:
    """Linear RGB float (H,W,3) to 8-bit sRGB with the standard transfer curve (clipped to [0, 1] first)."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.rint(srgb_encode(x) * 255.0).astype(np.uint8)
