"""Small building blocks shared by the networks (no torchvision): ResNet BasicBlock, input normalisation."""
from __future__ import annotations

import torch
from torch import nn


def normalize_rgb(rgb: torch.Tensor) -> torch.Tensor:
    """(B,3,H,W) uint8 or float in [0,255] to roughly zero-mean unit-range float32."""
    return rgb.to(torch.float32) / 127.5 - 1.0


class BasicBlock(nn.Module):
    """ResNet-18 BasicBlock: two 3x3 convs with BN and a residual (1x1 projection when shape changes)."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, padding=dilation, dilation=dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x):
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


def conv_bn_relu(c_in: int, c_out: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, padding=k // 2, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class PyramidPooling(nn.Module):
    """PSPNet's pyramid pooling (Zhao et al., CVPR 2017), the head of DenseFusion's colour CNN: the feature map is
    average-pooled to b x b bins for each b in `bins`, reduced by 1x1 convolutions, upsampled and concatenated with it,
    then fused back to `c` channels. Every pixel so carries context from the whole crop (b = 1), not only from its
    receptive field. The pooled branches have no BatchNorm: a 1 x 1 bin gives it one value per sample."""

    def __init__(self, c: int, bins: tuple = (1, 2, 4)):
        super().__init__()
        self.bins = tuple(bins)
        r = max(c // len(self.bins), 8)
        self.reduce = nn.ModuleList(nn.Conv2d(c, r, 1) for _ in self.bins)
        self.fuse = conv_bn_relu(c + r * len(self.bins), c, k=1)

    def forward(self, x):
        size = x.shape[-2:]
        pooled = [torch.relu(conv(nn.functional.adaptive_avg_pool2d(x, b))) for b, conv in zip(self.bins, self.reduce)]
        up = [nn.functional.interpolate(p, size=size, mode="bilinear", align_corners=False) for p in pooled]
        return self.fuse(torch.cat([x, *up], dim=1))
