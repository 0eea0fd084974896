"""Length units: the world and Mitsuba work in metres, BOP files in millimetres. Convert only here."""
from __future__ import annotations

import numpy as np

MM_PER_M = 1000.0


def m_to_mm(x_m):
    """Metres to millimetres (scalar or array)."""
    return np.asarray(x_m, dtype=np.float64) * MM_PER_M


def mm_to_m(x_mm):
    """Millimetres to metres (scalar or array)."""
    return np.asarray(x_mm, dtype=np.float64) / MM_PER_M
