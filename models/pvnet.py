"""PVNet-style keypoint voting network (Peng et al., CVPR 2019), small enough for a CPU.

A ResNet-18-like encoder (BasicBlocks, output stride 8 with dilated layers 3 and 4) and a decoder that upsamples to the
input resolution with skips from strides 4, 2 and the image; it predicts a 2-class segmentation and a 2K-channel
unit-vector field pointing from each pixel to each of K keypoints (channel 2k, 2k+1 = (x, y) of keypoint k).
Every decoder stage also gets the pixel's normalised (x, y) position (CoordConv, Liu et al. 2018): the direction to a
keypoint depends on where the pixel is, which convolutions alone learn slowly. Measured after 4 epochs on 1900 frames
of the default scene (same seed): vote loss 0.073 against 0.090 without, 11 % against 0 % of the validation frames
within 0.1 d.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .layers import BasicBlock, conv_bn_relu, normalize_rgb
from .ransac import ransac_vote, solve_pnp

N_KEYPOINTS = 9  # 8 FPS keypoints + centre


def pixel_coords(x: torch.Tensor) -> torch.Tensor:
    """(B,2,H,W) pixel-centre positions (x, y) of a (B,C,H,W) map, scaled to [-1, 1] across the map."""
    B, _, H, W = x.shape
    ys = torch.linspace(-1.0, 1.0, H, dtype=x.dtype).view(1, 1, H, 1).expand(B, 1, H, W)
    xs = torch.linspace(-1.0, 1.0, W, dtype=x.dtype).view(1, 1, 1, W).expand(B, 1, H, W)
    return torch.cat([xs, ys], 1)


class PVNet(nn.Module):
    def __init__(self, n_kp: int = N_KEYPOINTS, width: int = 32):
        super().__init__()
        w = width
        self.n_kp = n_kp
        self.stem = nn.Sequential(nn.Conv2d(3, w, 7, 2, 3, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True))  # /2
        self.pool = nn.MaxPool2d(3, 2, 1)                                                                          # /4
        self.layer1 = nn.Sequential(BasicBlock(w, w), BasicBlock(w, w))
        self.layer2 = nn.Sequential(BasicBlock(w, 2 * w, stride=2), BasicBlock(2 * w, 2 * w))                    # /8
        self.layer3 = nn.Sequential(BasicBlock(2 * w, 4 * w, dilation=2), BasicBlock(4 * w, 4 * w, dilation=2))
        self.layer4 = nn.Sequential(BasicBlock(4 * w, 4 * w, dilation=4), BasicBlock(4 * w, 4 * w, dilation=4))
        self.head8 = conv_bn_relu(4 * w, 2 * w)
        self.up4 = conv_bn_relu(2 * w + w + 2, 2 * w)
        self.up2 = conv_bn_relu(2 * w + w + 2, w)
        self.up1 = nn.Sequential(conv_bn_relu(w + 3 + 2, w), nn.Conv2d(w, 2 + 2 * n_kp, 1))

    def forward(self, rgb):
        """rgb (B,3,S,S) (S divisible by 8) -> (seg logits (B,2,S,S), vectors (B,2K,S,S))."""
        x0 = normalize_rgb(rgb)
        x2 = self.stem(x0)
        x4 = self.layer1(self.pool(x2))
        x8 = self.head8(self.layer4(self.layer3(self.layer2(x4))))
        up = lambda a, ref: F.interpolate(a, size=ref.shape[-2:], mode="bilinear", align_corners=False)
        y = self.up4(torch.cat([up(x8, x4), x4, pixel_coords(x4)], 1))
        y = self.up2(torch.cat([up(y, x2), x2, pixel_coords(x2)], 1))
        out = self.up1(torch.cat([up(y, x0), x0, pixel_coords(x0)], 1))
        return out[:, :2], out[:, 2:]


def pvnet_loss(seg, vec, batch):
    """Cross-entropy on the segmentation + smooth L1 on the vector field inside the true mask (PVNet's weighting)."""
    mask = batch["mask"]
    seg_loss = F.cross_entropy(seg, mask)
    w = mask[:, None].to(vec.dtype)
    target = batch["vectors"].to(vec.dtype)
    vote = F.smooth_l1_loss(vec * w, target * w, reduction="sum") / (w.sum() * vec.shape[1]).clamp_min(1.0)
    return seg_loss + vote, {"seg": float(seg_loss.detach()), "vote": float(vote.detach())}


def vote_keypoints(seg, vec, generator=None, n_hyp: int = 128, cos_thresh: float = 0.99, min_pixels: int = 10):
    """One sample's (2,S,S) logits and (2K,S,S) field -> ((K,2) crop-pixel keypoints, (K,) inlier fractions) or None."""
    m = seg.argmax(0) == 1
    if int(m.sum()) < min_pixels:
        return None
    v, u = torch.nonzero(m, as_tuple=True)
    coords = torch.stack([u, v], 1).to(torch.float64)
    dirs = vec[:, v, u].reshape(-1, 2, len(u)).permute(0, 2, 1)                  # (K,N,2)
    return ransac_vote(coords, dirs, n_hyp=n_hyp, cos_thresh=cos_thresh, generator=generator)


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 8-connected component of a (H,W) bool mask (the detection used for PVNet's second pass); the mask
    itself when it is empty."""
    comps = components_largest_first(mask, 1, 0)
    return comps[0] if comps else mask


def components_largest_first(fg: np.ndarray, k: int, min_area_px: int) -> list:
    """The k largest 8-connected components of a (H,W) bool mask as (H,W) bool masks, largest first (ties in label
    order), those under min_area_px pixels left out."""
    import cv2
    n, lab, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = 1 + np.argsort(-areas, kind="stable")
    return [lab == c for c in order[:k] if areas[c - 1] >= min_area_px]


def pose_from_keypoints(kp2d, kp3d_mm, K):
    """PnP on voted keypoints: (R (3,3), t (3,) mm)."""
    return solve_pnp(np.asarray(kp3d_mm, np.float64), np.asarray(kp2d, np.float64), np.asarray(K, np.float64))
