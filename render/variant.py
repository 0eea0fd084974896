"""Choosing the Mitsuba variant and the libLLVM behind it, before drjit is first imported.

The default is cuda_ad_rgb where a CUDA device works (probed once in a child process, only where a CUDA driver library
exists; POSEPOISON_NO_CUDA=1 opts out), else llvm_ad_rgb, else scalar_rgb.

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
GPU_VARIANT = "cuda_ad_rgb"
FALLBACK_VARIANT = "scalar_rgb"
KNOWN_VARIANTS = ("llvm_ad_rgb", "llvm_rgb", "scalar_rgb", "scalar_spectral", "llvm_ad_spectral", "scalar_mono", "llvm_mono",
                  "cuda_ad_rgb")
_CUDA_ENV = "POSEPOISON_CUDA_VERIFIED"  # "1"/"0": the probe's verdict, inherited by child processes
NO_CUDA_ENV = "POSEPOISON_NO_CUDA"      # "1": never choose the CUDA variant by default
_CUDA_LIBS = ("/usr/lib/x86_64-linux-gnu/libcuda.so*", "/usr/lib/aarch64-linux-gnu/libcuda.so*", "/usr/lib64/libcuda.so*",
              "/usr/local/cuda/lib64/stubs/libcuda.so*", "/usr/lib/wsl/lib/libcuda.so*")
_CUDA_PROBE = ("import drjit as dr, mitsuba as mi; mi.set_variant('cuda_ad_rgb');"
               "x = dr.cuda.Float([1.0, 2.0]); y = dr.minimum(x, 1.5) + dr.maximum(x, 1.2);"
               "assert abs(float(dr.sum(y)[0]) - 5.7) < 1e-5")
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


def _probe(code: str, env: dict, timeout_s: float) -> bool:
    """True if `code` runs to its end in a child Python (a crashing backend cannot take this process down)."""
    try:
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return False
    return r.returncode == 0


def probe_libllvm(path: str, timeout_s: float = 120.0) -> bool:
    """True if drjit's LLVM backend runs a small kernel with this library (tested in a child process)."""
    return _probe(_PROBE, dict(os.environ, DRJIT_LIBLLVM_PATH=path), timeout_s)


def cuda_driver_present() -> bool:
    """Whether a CUDA driver library (libcuda) is installed: cheap, and without one no CUDA probe is run."""
    return any(glob.glob(p) for p in _CUDA_LIBS)


def cuda_works(timeout_s: float = 180.0) -> bool:
    """True if drjit's CUDA backend runs a small kernel here (probed once per process tree, in a child process)."""
    if "drjit" in sys.modules:
        dr = sys.modules["drjit"]
        return bool(dr.has_backend(dr.JitBackend.CUDA))
    verdict = os.environ.get(_CUDA_ENV)
    if verdict in ("0", "1"):
        return verdict == "1"
    ok = cuda_driver_present() and _probe(_CUDA_PROBE, dict(os.environ), timeout_s)
    os.environ[_CUDA_ENV] = "1" if ok else "0"
    return ok


def select_variant(requested: str | None = None) -> tuple[str, str | None]:
    """Set DRJIT_LIBLLVM_PATH and return (variant, real path of the libLLVM drjit loads, or None). Call before
    importing drjit/mitsuba: imported earlier, drjit keeps the libLLVM it found itself (and that one is returned).

    `requested` None means: cuda_ad_rgb where a CUDA device works (unless $POSEPOISON_NO_CUDA=1), else llvm_ad_rgb
    when a working libLLVM exists, else scalar_rgb with a one-line warning.
    Raises ValueError for an unknown variant, a CUDA variant without a working device or an llvm variant without a
    working libLLVM.
    """
    if requested is not None and requested not in KNOWN_VARIANTS:
        raise ValueError(f"unknown variant {requested!r}; choose one of {', '.join(KNOWN_VARIANTS)}")
    if requested is not None and requested.startswith("cuda"):
        if not cuda_works():
            raise ValueError(f"variant {requested} needs a CUDA device and driver, and none works on this machine; "
                             f"use --variant {FAST_VARIANT} (the default chooses it here)")
        return requested, None
    if requested is None and os.environ.get(NO_CUDA_ENV) != "1" and cuda_works():
        return GPU_VARIANT, None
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
