"""Pinhole intrinsics in the OpenCV convention: pixel (u, v) has its centre at integer coordinates,
x right, y down, z forward; K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels."""
from __future__ import annotations

from dataclasses import dataclass, asdict

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals):
            raise ValueError(f"intrinsics must be finite numbers, got fx,fy,cx,cy = {vals}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    def check_in_image(self, source: str) -> "Intrinsics":
        """self if the principal point lies inside the image ([-0.5, W-0.5] x [-0.5, H-0.5], pixel centres at
        integers); else ValueError naming `source`, where the values came from (e.g. "--K/--size").

        Not part of __post_init__: crop intrinsics (models/data.py) legitimately have it outside the crop."""
        W, H = self.size
        if -0.5 <= self.cx <= W - 0.5 and -0.5 <= self.cy <= H - 0.5:
            return self
        raise ValueError(f"{source}: the principal point (cx, cy) = ({self.cx:g}, {self.cy:g}) lies outside the "
                         f"{W}x{H} image, so the camera cannot look at the target; give -0.5 <= cx <= {W - 0.5:g} and "
                         f"-0.5 <= cy <= {H - 0.5:g} (about W/2 and H/2 for a centred camera) or an image size "
                         f"that holds it")

    @property
    def K(self) -> np.ndarray:
        """(3,3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        return int(self.width), int(self.height)

    def scaled(self, sx: float, sy: float) -> "Intrinsics":
        """Intrinsics of the image resized by (sx, sy), pixel centres kept at integer coordinates."""
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          int(round(self.width * sx)), int(round(self.height * sy)))

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_K(K, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @staticmethod
    def from_fov_x(fov_x_deg: float, width: int, height: int) -> "Intrinsics":
        """Square pixels, centred principal point, horizontal field of view in degrees."""
        fx = width / (2.0 * np.tan(np.radians(fov_x_deg) / 2.0))
        return Intrinsics(fx, fx, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))


_K_EXAMPLE = "give the focal lengths and principal point in pixels, e.g. 572.41,573.57,325.26,242.05"


def parse_K_arg(text: str, what: str = "--K") -> tuple[float, float, float, float]:
    """Parse 'fx,fy,cx,cy' (`what` names where it came from: --K, the scene's cam_K); raises ValueError."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 4:
        raise ValueError(f"{what} expects four comma-separated numbers fx,fy,cx,cy, got {text!r}; {_K_EXAMPLE}")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise ValueError(f"{what} expects numbers fx,fy,cx,cy, got {text!r}; {_K_EXAMPLE}") from None
    if not all(np.isfinite(vals)) or vals[0] <= 0 or vals[1] <= 0:
        raise ValueError(f"{what} needs finite values with fx > 0 and fy > 0, got {text!r}; {_K_EXAMPLE}")
    return vals


def parse_size_arg(text: str) -> tuple[int, int]:
    """Parse '--size WxH'."""
    try:
        w, h = (int(p) for p in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"--size expects WIDTHxHEIGHT such as 640x480, got {text!r}") from None
    if w <= 0 or h <= 0 or w > 16384 or h > 16384:
        raise ValueError(f"--size must be between 1x1 and 16384x16384, got {text!r}")
    return w, h


def pixel_grid(width: int, height: int):
    """(H*W,) integer pixel coordinates u, v in row-major order (v slow, u fast)."""
    v, u = np.mgrid[0:height, 0:width]
    return u.reshape(-1).astype(np.float64), v.reshape(-1).astype(np.float64)


def project(K, pts_cam) -> np.ndarray:
    """Project (N,3) camera-frame points (z > 0) to (N,2) pixel coordinates."""
    K = np.asarray(K, dtype=np.float64)
    p = np.asarray(pts_cam, dtype=np.float64) @ K.T
    return p[:, :2] / p[:, 2:3]


def backproject(K, u, v, z) -> np.ndarray:
    """Pixel coordinates u, v (N,) with depth z (N,) along the optical axis to (N,3) camera points (z's unit)."""
    K = np.asarray(K, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    x = (np.asarray(u, dtype=np.float64) - K[0, 2]) / K[0, 0] * z
    y = (np.asarray(v, dtype=np.float64) - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def depth_to_points(K, depth, mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a (H,W) depth map (0 = no reading) inside an optional mask.

    Returns ((N,3) points in the depth's unit, (N,2) integer pixel coordinates (u, v))."""
    depth = np.asarray(depth, dtype=np.float64)
    valid = depth > 0
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    v, u = np.nonzero(valid)
    return backproject(K, u, v, depth[v, u]), np.stack([u, v], axis=1)
