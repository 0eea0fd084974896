"""The continuous 6D rotation representation (Zhou et al., CVPR 2019): the first two COLUMNS of R, (r00 r10 r20 r01 r11 r21).

Any 6-vector maps back to a rotation by Gram-Schmidt (`sixd_to_R`); R -> 6D -> R is exact. Rotations act on column
vectors (p' = R p), as everywhere in the package. These are the only 6D conversions in the package.
"""
from __future__ import annotations

import torch
from torch.nn import functional as F


def R_to_sixd(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 6): column 0 then column 1."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def sixd_to_R(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) rotation: normalise a, make b orthogonal to it and normalise, c = a x b."""
    a, b = x[..., :3], x[..., 3:]
    c0 = F.normalize(a, dim=-1, eps=eps)
    c1 = F.normalize(b - (c0 * b).sum(-1, keepdim=True) * c0, dim=-1, eps=eps)
    c2 = torch.cross(c0, c1, dim=-1)
    return torch.stack([c0, c1, c2], dim=-1)
