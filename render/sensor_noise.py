"""Sensor realism beside the exact data (pure numpy): a structured-light depth noise model and RGB degradations.

Depth (Kinect-like; parameters from Nguyen, Izadi, Lovell, "Modeling Kinect Sensor Noise for Improved 3D
Reconstruction and Tracking", 3DIMPVT 2012, and Khoshelham & Elberink, Sensors 2012):
- axial noise sigma_z(z) = a + b (z - z0)^2 with a = 1.2 mm, b = 1.9 mm/m^2 (z in m), z0 = 0.4 m (Nguyen et al.);
  Nguyen's extra growth towards grazing angles, theta^2 / (pi/2 - theta)^2 * 0.0001 / 2 ... (m), is included;
- missing values where the surface is seen at grazing angles (above `max_angle_deg`, default 78 degrees)
  and along depth discontinuities (silhouette edges, jumps above `edge_jump_mm`, dilated by `edge_px`);
- quantisation of the disparity: z is rounded to steps dz = z^2 * q with q = 2.85e-3 / m (Khoshelham: the depth
  resolution is about 2.85 mm at 1 m and grows with z^2).
The exact depth/ stays exact; the noisy copy goes to depth_noisy/.
"""
from __future__ import annotations

from dataclasses import dataclass, asdict

import cv2
import numpy as np

from posepoison.core.colour import srgb_decode, srgb_encode, srgb_to_linear, srgb_u8
from posepoison.core.units import m_to_mm, mm_to_m


@dataclass(frozen=True)
class DepthNoiseConfig:
    sigma_a_mm: float = 1.2
    sigma_b_mm_per_m2: float = 1.9
    z0_m: float = 0.4
    angle_noise: bool = True
    max_angle_deg: float = 78.0
    edge_jump_mm: float = 20.0
    edge_px: int = 1
    quant_per_m: float = 2.85e-3

    def to_dict(self):
        return asdict(self)


@dataclass(frozen=True)
class RgbDegradeConfig:
    noise_sigma: float = 0.01        # Gaussian noise, fraction of full scale (sRGB)
    blur_sigma_px: tuple = (0.0, 0.8)
    jpeg_quality: tuple = (70, 95)
    exposure_stops: tuple = (-0.3, 0.3)
    # A camera's colour response as linear per-channel gains (R, G, B), e.g. measured by eval/colour_stats.py as
    # real / synthetic gains; each gain is scaled by uniform(1 - wb_jitter, 1 + wb_jitter) per frame. None: off.
    wb_gains: tuple | None = None
    wb_jitter: float = 0.0

    def __post_init__(self):
        if self.wb_gains is not None:
            g = tuple(float(x) for x in self.wb_gains)
            if len(g) != 3 or not all(np.isfinite(g)) or min(g) <= 0:
                raise ValueError(f"--rgb-gains needs three positive numbers R,G,B, got {self.wb_gains}")
            if not (np.isfinite(self.wb_jitter) and 0 <= self.wb_jitter < 1):
                raise ValueError(f"--rgb-gains-jitter must be in [0, 1), got {self.wb_jitter}")
            object.__setattr__(self, "wb_gains", g)

    def to_dict(self):
        d = asdict(self)
        if self.wb_gains is None:   # off: the settings (and their fingerprint) read as before gains existed
            del d["wb_gains"], d["wb_jitter"]
        return d


def white_balance_u8(rgb_u8: np.ndarray, gains_rgb) -> np.ndarray:
    """8-bit sRGB image (H, W, 3) with its linear channels multiplied by gains (R, G, B), clipped to [0, 1]."""
    return srgb_u8(srgb_to_linear(rgb_u8) * np.asarray(gains_rgb, dtype=np.float64))


def axial_sigma_mm(z_mm: np.ndarray, cfg: DepthNoiseConfig) -> np.ndarray:
    """Standard deviation of the axial noise at depth z (mm), Nguyen et al.'s quadratic model."""
    z_m = mm_to_m(z_mm)
    return cfg.sigma_a_mm + cfg.sigma_b_mm_per_m2 * (z_m - cfg.z0_m) ** 2


def normals_from_depth(depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H,W,3) unit normals in the camera frame from back-projected depth (central differences)."""
    H, W = depth_mm.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    X = (u - K[0, 2]) / K[0, 0] * depth_mm
    Y = (v - K[1, 2]) / K[1, 1] * depth_mm
    P = np.stack([X, Y, depth_mm], -1)
    du = np.gradient(P, axis=1)
    dv = np.gradient(P, axis=0)
    n = np.cross(du, dv)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def view_angle_deg(depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H,W) angle between the surface normal and the viewing ray, degrees."""
    H, W = depth_mm.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    n = normals_from_depth(depth_mm, K)
    return np.degrees(np.arccos(np.clip(np.abs((n * ray).sum(-1)), 0, 1)))


def noisy_depth(rng, depth_mm: np.ndarray, K: np.ndarray, cfg: DepthNoiseConfig) -> np.ndarray:
    """(H,W) noisy depth in mm (0 = missing) from the exact depth."""
    d = np.asarray(depth_mm, dtype=np.float64)
    valid = d > 0
    sigma = axial_sigma_mm(d, cfg)
    ang = view_angle_deg(np.where(valid, d, np.nan_to_num(d)), K)
    if cfg.angle_noise:
        th = np.radians(np.clip(ang, 0, 89.0))
        sigma = sigma + m_to_mm(0.0001) / 2 * th ** 2 / (np.pi / 2 - th) ** 2  # Nguyen's angular term (m -> mm)
    out = d + rng.normal(size=d.shape) * sigma
    step = m_to_mm(mm_to_m(d) ** 2 * cfg.quant_per_m)  # mm
    out = np.where(step > 0, np.round(out / np.maximum(step, 1e-9)) * step, out)
    missing = ~valid | (ang > cfg.max_angle_deg)
    jump = np.zeros_like(valid)
    dd = np.where(valid, d, 0.0)
    jump[:, 1:] |= np.abs(np.diff(dd, axis=1)) > cfg.edge_jump_mm
    jump[:, :-1] |= np.abs(np.diff(dd, axis=1)) > cfg.edge_jump_mm
    jump[1:, :] |= np.abs(np.diff(dd, axis=0)) > cfg.edge_jump_mm
    jump[:-1, :] |= np.abs(np.diff(dd, axis=0)) > cfg.edge_jump_mm
    if cfg.edge_px > 1:
        jump = cv2.dilate(jump.astype(np.uint8), np.ones((cfg.edge_px, cfg.edge_px), np.uint8)) > 0
    return np.where(missing | jump, 0.0, np.maximum(out, 0.0))


def degrade_rgb(rng, rgb_u8: np.ndarray, cfg: RgbDegradeConfig) -> tuple[np.ndarray, dict]:
    """Exposure jitter (and the camera's colour gains when set), slight blur, noise and JPEG compression of an 8-bit
    sRGB image; returns (image, what was done)."""
    img = rgb_u8.astype(np.float64) / 255.0
    stops = float(rng.uniform(*cfg.exposure_stops))
    lin = srgb_decode(img) * 2.0 ** stops
    gains = None
    if cfg.wb_gains is not None:   # drawn only when on, so frames without gains keep their random stream
        gains = np.asarray(cfg.wb_gains) * rng.uniform(1 - cfg.wb_jitter, 1 + cfg.wb_jitter, size=3)
        lin = lin * gains
    lin = np.clip(lin, 0, 1)
    img = srgb_encode(lin)
    sigma = float(rng.uniform(*cfg.blur_sigma_px))
    if sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    img = img + rng.normal(size=img.shape) * cfg.noise_sigma
    u8 = np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)
    q = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
    ok, buf = cv2.imencode(".jpg", u8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
    u8 = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
    done = {"exposure_stops": stops, "blur_sigma_px": sigma, "noise_sigma": cfg.noise_sigma, "jpeg_quality": q}
    if gains is not None:
        done["wb_gains"] = [float(x) for x in gains]
    return u8, done
