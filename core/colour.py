"""The sRGB transfer curve, both ways (IEC 61966-2-1): floats in [0, 1] (srgb_decode / srgb_encode) and 8-bit
colours and images (srgb_to_linear / srgb_u8). Every sRGB conversion in the package goes through here."""
from __future__ import annotations

import functools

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
    """Linear RGB float (H,W,3) (or any shape) to 8-bit sRGB with the standard transfer curve (clipped to [0, 1]
    first). float32 input (what the renderer gives) goes through exact lookup tables: the same bytes, about a fifth of
    the time (7 against 32 ms for a 640 x 480 frame)."""
    linear = np.asarray(linear)
    if linear.dtype == np.float32 and linear.size >= F32_TABLE_MIN_SIZE:
        return _srgb_u8_f32(linear)
    return _srgb_u8(linear)


def _srgb_u8(linear: np.ndarray) -> np.ndarray:
    """The reference: the transfer curve evaluated in float64."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.rint(srgb_encode(x) * 255.0).astype(np.uint8)


# float32 lookup: a value's top 16 bits (sign, exponent, 7 mantissa bits) name its bucket of 65,536 consecutive
# floats; the reference is monotone, and no bucket holds more than one of its 255 steps (checked when the tables are
# built), so a bucket's first value and the bits where the step lies give every value in it.
F32_TABLE_MIN_SIZE = 4096  # below this, building nothing and evaluating the curve is as fast
_BUCKET_SHIFT = 16
_NONFINITE = 0x7F80  # bucket bits with an all-ones exponent: inf and NaN, left to the reference


@functools.lru_cache(maxsize=1)
def _f32_tables() -> tuple[np.ndarray, np.ndarray]:
    """(base (65536,) uint8, step (65536,) uint32): srgb_u8 of the float32 with bits b is base[b >> 16], plus one
    where b >= step[b >> 16] (0xFFFFFFFF: no step in the bucket)."""
    starts = np.arange(1 << 16, dtype=np.uint32) << _BUCKET_SHIFT
    ends = starts | np.uint32((1 << _BUCKET_SHIFT) - 1)
    with np.errstate(invalid="ignore"):  # the NaN buckets, evaluated here but never read
        base, last = _srgb_u8(starts.view(np.float32)), _srgb_u8(ends.view(np.float32))
    finite = (np.arange(1 << 16) & _NONFINITE) != _NONFINITE
    jump = np.nonzero((base != last) & finite)[0]
    if np.any(last[jump].astype(np.int64) - base[jump] != 1):
        raise AssertionError("a float32 bucket spans more than one sRGB step: the lookup would not be exact")
    lo, hi = starts[jump].astype(np.int64), ends[jump].astype(np.int64)  # value(lo) = base, value(hi) = base + 1
    while np.any(hi - lo > 1):  # bisect each bucket for the first bits that reach base + 1
        mid = (lo + hi) // 2
        low = _srgb_u8(mid.astype(np.uint32).view(np.float32)) == base[jump]
        lo, hi = np.where(low, mid, lo), np.where(low, hi, mid)
    step = np.full(1 << 16, 0xFFFFFFFF, dtype=np.uint32)
    step[jump] = hi
    return base, step


def _srgb_u8_f32(linear: np.ndarray) -> np.ndarray:
    base, step = _f32_tables()
    bits = np.ascontiguousarray(linear).view(np.uint32)
    bucket = bits >> _BUCKET_SHIFT
    out = base[bucket]
    out += bits >= step[bucket]
    special = (bucket & _NONFINITE) == _NONFINITE
    if special.any():
        out[special] = _srgb_u8(linear[special])
    return out
