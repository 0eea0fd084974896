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
