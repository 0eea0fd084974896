"""Choosing the Mitsuba variant and the libLLVM behind it, before drjit is first imported.

drjit's LLVM backend reads DRJIT_LIBLLVM_PATH once, at import. Debian's libLLVM 15 aborts the process inside drjit
and 14 leaves the backend inactive; 19 works (../shared/notes/mitsuba-cpu.md). A crash cannot be caught, so a
candidate is tried in a child process once, and the verdict passed to child processes through the environment.
"""
from __future__ import annotations

import glob
import os
import re
import subprocess
import sys
import warnings

FAST_VARIANT = "llvm_ad_rgb"
FALLBACK_VARIANT = "scalar_rgb"
KNOWN_VARIANTS = ("llvm_ad_rgb", "llvm_rgb", "scalar_rgb", "scalar_spectral", "llvm_ad_spectral", "scalar_mono", "llvm_mono")
BAD_LLVM_MAJORS = {14, 15}  # measured to crash or stay inactive with drjit 1.5
_VERIFIED_ENV = "POSEPOISON_LLVM_VERIFIED"
_SEARCH_GLOBS = ("/usr/lib/x86_64-linux-gnu/libLLVM*.so*", "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
                 "/usr/lib/llvm-*/lib/libLLVM*.so*", "/usr/local/lib/libLLVM*.so*", "/usr/lib64/libLLVM*.so*",
                 "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib", "/usr/local/opt/llvm/lib/libLLVM*.dylib")
INSTALL_HINT = "install libLLVM 19 for the fast llvm_ad_rgb variant (Debian/Ubuntu: apt-get install libllvm19)"


def llvm_major(path: str) -> int | None:
    """LLVM major version from a library file name such as libLLVM-19.so or libLLVM.so.19.1."""
    m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", os.path.basename(path))
    return int(m.group(1)) if m else None


def candidate_libllvms() -> list[str]:
    """libLLVM files on this machine, most preferred first: 19 (verified), then newer, then older; never 14/15."""
    found = {}
    for pattern in _SEARCH_GLOBS:
        for p in glob.glob(pattern):
            major = llvm_major(p)
            if major is None or major in BAD_LLVM_MAJORS or major < 16:
                continue
            real = os.path.realpath(p)
            found.setdefault(real, (major, p))
    rank = lambda mp: (0 if mp[0] == 19 else 1, -mp[0] if mp[0] > 19 else mp[0])
    return [p for _, p in sorted(found.values(), key=rank)]


_PROBE = ("import drjit as dr, mitsuba as mi; mi.set_variant('llvm_ad_rgb');"
          "x = dr.llvm.Float([1.0, 2.0]); y = dr.minimum(x, 1.5) + dr.maximum(x, 1.2);"
          "assert abs(float(dr.sum(y)[0]) - 5.7) < 1e-5")


def probe_libllvm(path: str, timeout_s: float = 120.0) -> bool:
    """True if drjit's LLVM backend runs a small kernel with this library (tested in a child process)."""
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=path)
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return False
    return r.returncode == 0


def select_variant(requested: str | None = None) -> tuple[str, str | None]:
    """Set DRJIT_LIBLLVM_PATH and return (variant, real path of the libLLVM drjit loads, or None). Call before
    importing drjit/mitsuba: imported earlier, drjit keeps the libLLVM it found itself (and that one is returned).

    `requested` None means: llvm_ad_rgb when a working libLLVM exists, else scalar_rgb with a one-line warning.
    Raises ValueError for an unknown variant or an llvm variant without a working libLLVM.
    """
    if requested is not None and requested not in KNOWN_VARIANTS:
        raise ValueError(f"unknown variant {requested!r}; choose one of {', '.join(KNOWN_VARIANTS)}")
    wants_llvm = requested is None or requested.startswith("llvm")
    if not wants_llvm:
        return requested, None
    lib = _working_libllvm()
    if lib is None:
        if requested is not None:
            raise ValueError(f"variant {requested} needs a working libLLVM and none was found: {INSTALL_HINT}, "
                             f"or pass --variant scalar_rgb")
        warnings.warn(f"no working libLLVM found; rendering with the slow scalar_rgb variant: {INSTALL_HINT}",
                      RuntimeWarning, stacklevel=2)
        return FALLBACK_VARIANT, None
    return (requested or FAST_VARIANT), lib


def loaded_libllvm() -> str | None:
    """Real path of the libLLVM mapped into this process (Linux /proc/self/maps); None if none is or no such file."""
    try:
        with open("/proc/self/maps") as f:
            paths = {fields[5].strip() for fields in (line.split(maxsplit=5) for line in f) if len(fields) == 6}
    except OSError:
        return None
    libs = sorted(p for p in paths if p.startswith("/") and llvm_major(p) is not None)
    return libs[0] if libs else None


def _working_libllvm() -> str | None:
    """Real path of the libLLVM drjit runs (or will load) with; None when the LLVM backend cannot run."""
    if "drjit" in sys.modules:  # too late to choose: record what the running drjit loaded
        dr = sys.modules["drjit"]
        if not dr.has_backend(dr.JitBackend.LLVM):
            return None
        chosen = os.environ.get("DRJIT_LIBLLVM_PATH")
        return loaded_libllvm() or (os.path.realpath(chosen) if chosen else "(chosen by drjit)")
    verified = os.environ.get(_VERIFIED_ENV)
    if verified and os.path.exists(verified):
        os.environ["DRJIT_LIBLLVM_PATH"] = verified
        return os.path.realpath(verified)
    user = os.environ.get("DRJIT_LIBLLVM_PATH")
    cands = ([user] if user and os.path.exists(user) else []) + candidate_libllvms()
    for path in cands:
        if probe_libllvm(path):
            os.environ["DRJIT_LIBLLVM_PATH"] = path
            os.environ[_VERIFIED_ENV] = path
            return os.path.realpath(path)  # the file drjit maps (and /proc/self/maps shows) when it loads `path`
    return None
