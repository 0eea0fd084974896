"""PoseDiffusion-style pose model (after Wang et al., ICCV 2023), small enough for a CPU: a denoising diffusion over
ONE object's pose, conditioned on image features of the object crop.

Pose code x0 (9,) = [R's first two columns (6D, models/rot6d.py), TRANS_SCALE * (du, dv, log_z)]; the translation part
is relative to the crop, so it is scale-invariant like CDPN's SITE: (du, dv) = (u_c, v_c) / S - 1/2 for the crop-pixel
projection (u_c, v_c) of the model's bounding-box centre c (keypoint 8), and log_z = log(Z_c * S / (f_c * D)) with the
crop's focal length f_c = (fx + fy) / 2, the crop side S px and the model diameter D: an object that fills the crop
has log_z near 0 whatever its distance. `decode_pose` inverts this exactly with the crop's intrinsics.

Diffusion: continuous time s in (0, 1], cosine schedule alpha_bar(s) = cos^2((s + 0.008) / 1.008 * pi / 2) (Nichol and
Dhariwal), x_s = sqrt(alpha_bar) x0 + sqrt(1 - alpha_bar) eps; the denoiser predicts x0 (MSE on the code). Each image
is used with N_DRAWS (s, eps) draws per step (the encoder runs once, the denoiser is a small MLP). The draws come with
the samples (data.py, seeded by seed/epoch/index), so training is deterministic and resumable like the other models.
Sampling: deterministic DDIM (eta = 0) from x_1 ~ N(0, I) in a few steps, several chains per image; the pose is the
mean code of the chains (rotation re-orthonormalised), its score exp(-spread of the chains).
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from .layers import BasicBlock, normalize_rgb
from .rot6d import R_to_sixd, sixd_to_R

CODE_DIM = 9
TRANS_SCALE = 5.0   # brings the crop-relative translation codes (std ~0.05 to 0.1) to the 6D entries' O(1) spread
N_DRAWS = 8         # (s, eps) draws per image and step
S_MIN = 1e-3        # smallest diffusion time used in training


def alpha_bar(s: torch.Tensor) -> torch.Tensor:
    """Cosine schedule at diffusion time s in [0, 1] (0: clean, 1: pure noise)."""
    return torch.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2


def encode_pose(R, t_mm, centre_mm, K_crop, size: int, diameter_mm):
    """(B,3,3) R, (B,3) t of the model origin, (B,3) or (3,) bbox centre, (B,3,3) crop K, crop side px, (B,) diameter
    -> (B,9) pose codes (see the module docstring)."""
    R, t_mm, K_crop = R.to(torch.float32), t_mm.to(torch.float32), K_crop.to(torch.float32)
    c = torch.as_tensor(centre_mm, dtype=torch.float32).expand(R.shape[0], 3)
    tc = (R @ c[:, :, None])[:, :, 0] + t_mm                                       # (B,3) centre in the camera
    uvw = (K_crop @ tc[:, :, None])[:, :, 0]
    uv = uvw[:, :2] / uvw[:, 2:3]
    f = 0.5 * (K_crop[:, 0, 0] + K_crop[:, 1, 1])
    log_z = torch.log(tc[:, 2] * size / (f * torch.as_tensor(diameter_mm, dtype=torch.float32)))
    trans = torch.cat([uv / size - 0.5, log_z[:, None]], dim=1)
    return torch.cat([R_to_sixd(R), TRANS_SCALE * trans], dim=1)


def decode_pose(code, centre_mm, K_crop, size: int, diameter_mm):
    """Inverse of `encode_pose`: (B,9) codes -> (R (B,3,3), t (B,3) mm of the model origin)."""
    code, K_crop = code.to(torch.float32), K_crop.to(torch.float32)
    R = sixd_to_R(code[:, :6])
    du, dv, log_z = (code[:, 6:] / TRANS_SCALE).unbind(1)
    f = 0.5 * (K_crop[:, 0, 0] + K_crop[:, 1, 1])
    z = torch.exp(log_z) * f * torch.as_tensor(diameter_mm, dtype=torch.float32) / size
    uv1 = torch.stack([(du + 0.5) * size, (dv + 0.5) * size, torch.ones_like(du)], dim=1)
    tc = z[:, None] * torch.linalg.solve(K_crop, uv1[:, :, None])[:, :, 0]
    c = torch.as_tensor(centre_mm, dtype=torch.float32).expand(code.shape[0], 3)
    return R, tc - (R @ c[:, :, None])[:, :, 0]


def time_embedding(s: torch.Tensor, dim: int = 64) -> torch.Tensor:
    """(N,) diffusion times -> (N, dim) sinusoidal features."""
    freqs = torch.exp(torch.linspace(0.0, math.log(1000.0), dim // 2))
    a = s[:, None] * freqs[None] * math.pi
    return torch.cat([a.sin(), a.cos()], dim=1)


class _ResMLP(nn.Module):
    def __init__(self, h: int):
        super().__init__()
        self.norm, self.fc1, self.fc2 = nn.LayerNorm(h), nn.Linear(h, h), nn.Linear(h, h)

    def forward(self, x):
        return x + self.fc2(F.silu(self.fc1(F.silu(self.norm(x)))))


class PoseDiffusion(nn.Module):
    """`forward(rgb)` -> (B, feat) crop features; `denoise(x_s, s, feat)` -> x0 estimates; `sample` runs DDIM."""

    def __init__(self, width: int = 32, feat: int = 256, hidden: int = 256, n_blocks: int = 3):
        super().__init__()
        w = width
        self.encoder = nn.Sequential(
            nn.Conv2d(3, w, 5, 2, 2, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True),          # /2
            BasicBlock(w, w), BasicBlock(w, 2 * w, stride=2), BasicBlock(2 * w, 4 * w, stride=2),     # /8
            BasicBlock(4 * w, 8 * w, stride=2), BasicBlock(8 * w, 8 * w),                            # /16
            nn.AdaptiveAvgPool2d(4))  # 4x4 cells keep where the object is in the crop (needed for du, dv)
        self.to_feat = nn.Sequential(nn.Flatten(), nn.Linear(16 * 8 * w, feat), nn.SiLU())
        self.inp = nn.Linear(CODE_DIM + 64 + feat, hidden)
        self.blocks = nn.Sequential(*[_ResMLP(hidden) for _ in range(n_blocks)])
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, CODE_DIM))

    def forward(self, rgb):
        """(B,3,S,S) crops -> (B, feat)."""
        return self.to_feat(self.encoder(normalize_rgb(rgb)))

    def denoise(self, x_s, s, feat):
        """x_s (N,9) noisy codes at times s (N,), feat (N, feat) -> (N,9) estimates of the clean code."""
        return self.out(self.blocks(self.inp(torch.cat([x_s, time_embedding(s), feat], dim=1))))

    @torch.no_grad()
    def sample(self, feat, n_chains: int = 8, n_steps: int = 10, generator: torch.Generator | None = None):
        """feat (B, feat) -> (B, n_chains, 9) codes by deterministic DDIM from x_1 ~ N(0, I)."""
        B = feat.shape[0]
        f = feat.repeat_interleave(n_chains, 0)
        x = torch.randn(B * n_chains, CODE_DIM, generator=generator)
        times = torch.linspace(1.0, 0.0, n_steps + 1)
        for s_now, s_next in zip(times[:-1], times[1:]):
            a_now, a_next = alpha_bar(s_now), alpha_bar(s_next)
            x0 = self.denoise(x, s_now.expand(len(x)), f)
            eps = (x - a_now.sqrt() * x0) / (1 - a_now).clamp_min(1e-8).sqrt()
            x = a_next.sqrt() * x0 + (1 - a_next).clamp_min(0).sqrt() * eps
        return x.reshape(B, n_chains, CODE_DIM)


def diffusion_loss(model: PoseDiffusion, batch: dict):
    """MSE between the denoiser's x0 estimate and the true code over the batch's N_DRAWS draws per image, and the
    mean rotation-part error (for the log). Uses batch["diff_u"] (B,D) uniform and batch["diff_eps"] (B,D,9) normal."""
    size = batch["rgb"].shape[-1]
    x0 = encode_pose(batch["R"], batch["t_mm"], batch["keypoints_mm"][:, -1], batch["K"], size, batch["diameter_mm"])
    feat = model(batch["rgb"])
    B, D = batch["diff_u"].shape
    s = S_MIN + (1 - S_MIN) * batch["diff_u"].to(torch.float32).reshape(-1)
    eps = batch["diff_eps"].to(torch.float32).reshape(B * D, CODE_DIM)
    x0r = x0.repeat_interleave(D, 0)
    a = alpha_bar(s)[:, None]
    x_s = a.sqrt() * x0r + (1 - a).sqrt() * eps
    pred = model.denoise(x_s, s, feat.repeat_interleave(D, 0))
    err = (pred.float() - x0r) ** 2
    return err.mean(), {"rot_mse": float(err[:, :6].mean().detach()), "trans_mse": float(err[:, 6:].mean().detach())}


@torch.no_grad()
def predict(model: PoseDiffusion, rgb, K_crop, centre_mm, diameter_mm, n_chains: int = 8, n_steps: int = 10,
            generator: torch.Generator | None = None):
    """(B,3,S,S) crops with their (B,3,3) crop K -> (R (B,3,3), t (B,3) mm, score (B,) = exp(-chain spread))."""
    codes = model.sample(model(rgb), n_chains, n_steps, generator)
    mean = codes.mean(1)
    spread = (codes - mean[:, None]).norm(dim=-1).mean(1)
    B = rgb.shape[0]
    R, t = decode_pose(mean, centre_mm, K_crop, rgb.shape[-1], torch.as_tensor(diameter_mm).expand(B))
    return R, t, torch.exp(-spread)
