"""The libLLVM a manifest records is the one drjit loaded, whether drjit was imported before the variant was chosen."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from posepoison.render.variant import candidate_libllvms

# prints (variant, recorded libllvm, libLLVM files mapped once drjit's LLVM backend is up), read from /proc directly
_CHILD = """
import json
{first}
from posepoison.render.variant import select_variant
variant, lib = select_variant(None)
import drjit as dr
assert dr.has_backend(dr.JitBackend.LLVM)
maps = sorted({{l.split(maxsplit=5)[5].strip() for l in open('/proc/self/maps')
                if len(l.split(maxsplit=5)) == 6 and '/libLLVM' in l}})
print(json.dumps([variant, lib, maps]))
"""


def _recorded(drjit_first: bool, env: dict) -> tuple[str, str, list]:
    code = _CHILD.format(first="import drjit" if drjit_first else "")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return tuple(json.loads(r.stdout.strip().splitlines()[-1]))


@pytest.mark.skipif(not sys.platform.startswith("linux") or not candidate_libllvms(), reason="needs Linux and libLLVM")
def test_recorded_libllvm_is_the_loaded_one_in_either_import_order():
    # the verdict of an earlier probe, if any, is kept (it saves a probe); drjit gets no DRJIT_LIBLLVM_PATH, as when
    # a script imports mitsuba before posepoison
    env = {k: v for k, v in os.environ.items() if k != "DRJIT_LIBLLVM_PATH"}
    late = _recorded(False, env)
    early = _recorded(True, env)
    for variant, lib, maps in (late, early):
        assert variant.startswith("llvm") and maps == [lib] and os.path.isfile(lib)
    assert early[1] == late[1]


_CHOICE = """
import json
from posepoison.render.variant import select_variant
try:
    print(json.dumps(select_variant({requested!r})[0]))
except ValueError as e:
    print(json.dumps("error: " + str(e)))
"""


def _choice(requested, **env) -> str:
    r = subprocess.run([sys.executable, "-c", _CHOICE.format(requested=requested)], capture_output=True, text=True,
                       timeout=300, env={**os.environ, **env})
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_default_variant_prefers_a_working_cuda_device_unless_opted_out():
    # the probe's verdict comes through the environment, so both cases run on any machine
    assert _choice(None, POSEPOISON_CUDA_VERIFIED="1") == "cuda_ad_rgb"
    assert _choice(None, POSEPOISON_CUDA_VERIFIED="1", POSEPOISON_NO_CUDA="1") != "cuda_ad_rgb"
    assert _choice(None, POSEPOISON_CUDA_VERIFIED="0") != "cuda_ad_rgb"


def test_cuda_variant_without_a_device_is_refused_with_the_fix():
    from posepoison.render.variant import cuda_works
    if cuda_works():
        pytest.skip("this machine has a working CUDA device")
    msg = _choice("cuda_ad_rgb", POSEPOISON_CUDA_VERIFIED="0")
    assert msg.startswith("error: variant cuda_ad_rgb needs a CUDA device") and "--variant llvm_ad_rgb" in msg


def test_cuda_geometry_equals_llvm_geometry(tmp_path):
    """Where a CUDA device works: the exact depth and masks of the GPU variant are those of the CPU one."""
    from posepoison.render.variant import cuda_works
    if not cuda_works():
        pytest.skip("needs a working CUDA device")
    import cv2
    import numpy as np
    from helpers import render
    for v in ("cuda_ad_rgb", "llvm_ad_rgb"):
        render(tmp_path / v, frames=2, test_frames=0, splits=("train",), spp=4, size=(160, 120), seed=4, variant=v)
    for sub in ("depth", "mask", "mask_visib"):
        for p in sorted((tmp_path / "llvm_ad_rgb" / "train" / "000000" / sub).glob("*.png")):
            a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(np.int64)
            b = cv2.imread(str(tmp_path / "cuda_ad_rgb" / p.relative_to(tmp_path / "llvm_ad_rgb")),
                           cv2.IMREAD_UNCHANGED).astype(np.int64)
            if sub == "depth":  # 0.1 mm steps: ray-triangle arithmetic may differ in the last float bits
                both = (a > 0) & (b > 0)
                assert (a > 0).sum() == (b > 0).sum() and np.abs(a - b)[both].max() <= 1
            else:
                assert (a != b).sum() <= max(2, a.size // 5000), p.name
