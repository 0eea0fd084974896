"""The versions of the packages that decide a dataset's bytes, recorded in every manifest posepoison writes."""
from __future__ import annotations

import platform

PACKAGES = ("posepoison", "mitsuba", "drjit", "numpy", "trimesh", "opencv-python-headless", "OpenEXR", "scipy")


def package_versions() -> dict:
    """{'python': version, package: installed version or None} for PACKAGES."""
    import importlib.metadata as md
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    return out
