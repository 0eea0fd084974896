"""One object rendered alone in a camera's frame: path-traced RGB with anti-aliased coverage, and exact depth and
mask at pixel centres. Used to insert a trigger into real photographs and to audit labels against observed depth.

The camera sits at the world origin in the OpenCV convention, so an object's world pose is its model-to-camera pose.
Lighting: a constant environment plus a directional key light from above the camera.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from .bop import write_bytes_atomic
from .camera import Intrinsics
from .frame import projected_box
from .meshes import load_model_mesh
from .pose import make_T
from .scene_spec import load_scene_spec
from .units import mm_to_m

_XML = """<scene version="3.0.0">
    <integrator type="path"><integer name="max_depth" value="6"/><boolean name="hide_emitters" value="true"/></integrator>
    <shape type="{kind}" id="target">
        <string name="filename" value="{mesh}"/>
        <transform name="to_world"><scale value="{scale!r}"/></transform>
    </shape>
    <emitter type="constant"><rgb name="radiance" value="{env!r}"/></emitter>
    <emitter type="directional">
        <vector name="direction" value="0.3, 1.0, 0.6"/>
        <rgb name="irradiance" value="{key!r}"/>
    </emitter>
</scene>
"""


def layer_xml_name(mesh_path, unit_scale: float, env_radiance: float, key_irradiance: float) -> str:
    """Cache file name of an object layer's scene XML: named by its content, equal in every process (a str's
    hash() is salted per process)."""
    key = repr((str(mesh_path), float(unit_scale), float(env_radiance), float(key_irradiance)))
    return f"object_layer_{hashlib.sha256(key.encode()).hexdigest()[:16]}.xml"


class ObjectLayer:
    """A mesh (file, unit scale to metres) ready to be rendered at any model-to-camera pose with given intrinsics."""

    def __init__(self, mesh_path, unit_scale: float, intr: Intrinsics, spp: int = 32, variant: str | None = None,
                 env_radiance: float = 0.6, key_irradiance: float = 2.0, cache_dir=None, threads: int | None = None):
        from .variant import select_variant
        self.variant, _ = select_variant(variant)
        from .mitsuba_adapter import MitsubaScene
        cache = Path(cache_dir or os.environ.get("POSEPOISON_CACHE", Path.home() / ".cache" / "posepoison"))
        mesh_path = Path(mesh_path).resolve()
        xml = cache / layer_xml_name(mesh_path, unit_scale, env_radiance, key_irradiance)
        kind = "obj" if mesh_path.suffix.lower() == ".obj" else "ply"
        write_bytes_atomic(xml, _XML.format(kind=kind, mesh=mesh_path, scale=float(unit_scale),
                                            env=float(env_radiance), key=float(key_irradiance)).encode())
        self.spec = load_scene_spec(xml)
        self.mesh = load_model_mesh(mesh_path, unit_scale)
        self.intr = intr
        self.ms = MitsubaScene(self.spec, self.variant, intr, spp, cache, threads=threads, alpha=True)
        self.ms.set_camera(np.eye(4))

    def set_pose(self, R_m2c, t_m2c_mm) -> None:
        """Place the object at a model-to-camera pose (t in mm)."""
        self.T_m2c = make_T(R_m2c, mm_to_m(t_m2c_mm))
        self.ms.set_object_pose("target", self.T_m2c)
        self.ms.update()

    def geometry(self) -> tuple[np.ndarray, np.ndarray]:
        """(depth z in mm (H,W), 0 off the object; mask (H,W) bool) at pixel centres for the current pose."""
        box, _ = projected_box(self.T_m2c, self.mesh.vertices_m, self.intr)
        depth_m, first, _ = self.ms.geometry({})
        mask = first == "target"
        if box is None:
            mask[:] = False
        return np.where(mask, depth_m * 1000.0, 0.0), mask

    def render(self, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(linear RGB (H,W,3) premultiplied by coverage, coverage alpha (H,W) in [0, 1])."""
        rgba = self.ms.render_rgba(seed)
        return rgba[..., :3], np.clip(rgba[..., 3], 0.0, 1.0)
