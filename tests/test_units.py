"""mm <-> m round-trips for numpy and torch; a tensor keeps its type, dtype and float32 rounding."""
from __future__ import annotations

import numpy as np
import torch

from posepoison.core.units import m_to_mm, mm_to_m


def test_numpy_round_trip_is_float64():
    x_mm = np.array([0.0, 1.0, 123.456, -2500.0])
    x_m = mm_to_m(x_mm)
    assert x_m.dtype == np.float64 and np.array_equal(x_m, x_mm / 1000.0)
    assert np.allclose(m_to_mm(x_m), x_mm, rtol=1e-15, atol=0) and float(m_to_mm(0.25)) == 250.0


def test_a_tensor_stays_a_float32_tensor_multiplied_by_the_factor():
    x_mm = torch.rand(1000, dtype=torch.float32) * 2000
    x_m = mm_to_m(x_mm)
    assert isinstance(x_m, torch.Tensor) and x_m.dtype == torch.float32 and torch.equal(x_m, x_mm * 1e-3)
    assert isinstance(m_to_mm(x_m), torch.Tensor) and torch.allclose(m_to_mm(x_m), x_mm, rtol=1e-6, atol=0)
