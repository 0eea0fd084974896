"""Length units: the world and Mitsuba work in metres, BOP files in millimetres. Convert only here.

Scalars, lists and numpy arrays come back as float64 numpy; a torch tensor stays a tensor of its own dtype and device
(multiplied by the factor, so float32 model code keeps its rounding). torch is never imported here."""
from __future__ import annotations

import numpy as np

MM_PER_M = 1000.0
M_PER_MM = 1.0 / MM_PER_M


def _is_tensor(x) -> bool:
    """True for a torch tensor, told by its module so that render/ needs no torch."""
    return type(x).__module__.startswith("torch")


def m_to_mm(x_m):
    """Metres to millimetres (scalar, array or tensor)."""
    if _is_tensor(x_m):
        return x_m * MM_PER_M
    return np.asarray(x_m, dtype=np.float64) * MM_PER_M


def mm_to_m(x_mm):
    """Millimetres to metres (scalar, array or tensor)."""
    if _is_tensor(x_mm):
        return x_mm * M_PER_MM
    return np.asarray(x_mm, dtype=np.float64) / MM_PER_M
