"""Optional denoising of path-traced linear RGB with Intel Open Image Denoise (the `pyoidn` binding, extra `denoise`).

OIDN's RT filter is fed the noisy linear radiance (hdr: values above 1 allowed) with first-hit albedo and shading
normals rendered in the same pass (mitsuba_adapter.MitsubaScene.render_rgb_aux); it returns linear RGB, which then
goes through the same sRGB encoding and optional degradation as an image that was not denoised. No Mitsuba here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DENOISERS = ("oidn",)
QUALITIES = ("fast", "balanced", "high")
INSTALL_FIX = "pip install 'posepoison[denoise]'"


@dataclass(frozen=True)
class DenoiseConfig:
    """Which denoiser runs on rgb/, at which quality; keep_noisy also writes the image before it to rgb_noisy/."""
    denoiser: str = "oidn"
    quality: str = "high"
    keep_noisy: bool = False

    def validate(self) -> None:
        if self.denoiser not in DENOISERS:
            raise ValueError(f"--denoise {self.denoiser!r} is not a denoiser here; choose from {', '.join(DENOISERS)}")
        if self.quality not in QUALITIES:
            raise ValueError(f"--denoise-quality {self.quality!r} is unknown; choose from {', '.join(QUALITIES)}")
        import_pyoidn()

    def record(self) -> dict:
        """The settings entry (manifest and fingerprint): denoiser, quality, keep_noisy and the OIDN version."""
        return {"denoiser": self.denoiser, "quality": self.quality, "keep_noisy": self.keep_noisy,
                "version": oidn_version()}


def import_pyoidn():
    """The pyoidn module, or ValueError naming the install command when it is missing."""
    try:
        import pyoidn
    except ImportError:
        raise ValueError(f"--denoise oidn needs Intel Open Image Denoise's Python binding, which is not installed; "
                         f"{INSTALL_FIX}, or render without --denoise") from None
    return pyoidn


def oidn_version() -> str:
    """The OIDN library version the binding ships (e.g. '2.5.1')."""
    return str(import_pyoidn().version.oidn_version)


class OidnDenoiser:
    """OIDN's RT filter on one CPU device, kept for the whole process (building it costs more than one image)."""

    def __init__(self, quality: str = "high", threads: int | None = None):
        oidn = import_pyoidn()
        self._oidn = oidn
        self.quality = {"fast": oidn.OIDN_QUALITY_FAST, "balanced": oidn.OIDN_QUALITY_BALANCED,
                        "high": oidn.OIDN_QUALITY_HIGH}[quality]
        self.device = oidn.Device()
        if threads:  # OIDN's default is every core; --threads bounds the renderer and the denoiser alike
            self.device.set_int("numThreads", int(threads))
        self.device.commit()
        self._check("device creation")
        self.filter = oidn.Filter(self.device, oidn.OIDN_FILTER_TYPE_RT)
        self._check("filter creation")

    def _check(self, what: str) -> None:
        err = self.device.get_error()
        if err:
            raise RuntimeError(f"OIDN {what} failed: {err}")

    def __call__(self, rgb_linear: np.ndarray, albedo: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Denoised (H,W,3) float32 linear RGB from noisy (H,W,3) linear RGB, albedo in [0,1] and world-space
        normals in [-1,1] (0 where the pixel saw no surface)."""
        F3 = self._oidn.OIDN_FORMAT_FLOAT3
        color = np.ascontiguousarray(rgb_linear, dtype=np.float32)
        if color.ndim != 3 or color.shape[2] != 3:
            raise ValueError(f"the denoiser takes (H,W,3) RGB, got shape {color.shape}")
        aux = [np.ascontiguousarray(np.asarray(x, dtype=np.float32)) for x in (albedo, normal)]
        for name, x in zip(("albedo", "normal"), aux):
            if x.shape != color.shape:
                raise ValueError(f"the {name} buffer has shape {x.shape}, the RGB {color.shape}; they must be equal")
        out = np.empty_like(color)
        f = self.filter
        f.set_image(self._oidn.OIDN_IMAGE_COLOR, color, F3)
        f.set_image(self._oidn.OIDN_IMAGE_ALBEDO, aux[0], F3)
        f.set_image(self._oidn.OIDN_IMAGE_NORMAL, aux[1], F3)
        f.set_image(self._oidn.OIDN_IMAGE_OUTPUT, out, F3)
        f.set_bool("hdr", True)
        f.set_quality(self.quality)
        f.commit()
        f.execute()
        self._check("denoising")
        return np.maximum(out, 0.0)  # radiance is never negative; the network may undershoot by a little


def make_denoiser(cfg: DenoiseConfig, threads: int | None = None):
    """The callable (rgb_linear, albedo, normal) -> rgb_linear for a DenoiseConfig."""
    cfg.validate()
    return OidnDenoiser(cfg.quality, threads)
