"""Imports run one way (README, "Layout"): core <- attack <- render <- models <- eval <- api. Every import statement of
every module, lazy ones inside functions included, is read from the source and checked against that order."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = ("core", "attack", "render", "models", "eval", "api")  # folder == posepoison subpackage, lowest first
PACKAGE = {"core": "posepoison.core", "attack": "posepoison.attack", "render": "posepoison.render",
           "models": "posepoison.models", "eval": "posepoison.eval", "api": "posepoison"}
HEAVY = {"core": ("mitsuba", "drjit", "torch"), "attack": ("mitsuba", "drjit", "torch")}


def imported_modules(path: Path, package: str) -> list[tuple[str, int]]:
    """(absolute module name, line) of every import in the file at `path`, a module of `package`."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
            out.append((base, node.lineno))
            out += [(f"{base}.{a.name}", node.lineno) for a in node.names]  # `from pkg import module`
    return out


def layer_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "posepoison":
        return None
    return parts[1] if len(parts) > 1 and parts[1] in PACKAGE else "api"


def upward_imports(folder: str) -> list[str]:
    rank = LAYERS.index(folder)
    bad = []
    for f in sorted((REPO / folder).glob("*.py")):
        for mod, line in imported_modules(f, PACKAGE[folder]):
            if mod == "posepoison" and folder != "api":
                bad.append(f"{f.relative_to(REPO)}:{line} imports the posepoison API")
                continue
            layer = layer_of(mod)
            if layer is not None and LAYERS.index(layer) > rank:
                bad.append(f"{f.relative_to(REPO)}:{line} imports {mod} ({layer} is above {folder})")
            if mod.split(".")[0] in HEAVY.get(folder, ()):
                bad.append(f"{f.relative_to(REPO)}:{line} imports {mod}")
    return bad


@pytest.mark.parametrize("folder", LAYERS)
def test_no_module_imports_a_layer_above_its_own(folder):
    assert upward_imports(folder) == []


def test_the_checker_sees_relative_lazy_and_from_imports(tmp_path):
    src = ("from . import bop\nfrom ..render.frame import X\ndef f():\n    import posepoison.eval.cli\n"
           "    from posepoison.models import train\n")
    p = tmp_path / "m.py"
    p.write_text(src)
    mods = [m for m, _ in imported_modules(p, "posepoison.attack")]
    assert "posepoison.attack.bop" in mods and "posepoison.render.frame" in mods
    assert "posepoison.eval.cli" in mods and "posepoison.models.train" in mods
    assert [layer_of(m) for m in ("posepoison.eval.cli", "posepoison", "numpy")] == ["eval", "api", None]
