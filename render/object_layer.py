"""One object rendered alone in a camera's frame: path-traced RGB with anti-aliased coverage, and exact depth and
mask at pixel centres. Used to insert a trigger into real photographs and to audit labels against observed depth.

The camera sits at the world origin in the OpenCV convention, so an object's world pose is its model-to-camera pose.
Lighting: a constant environment plus a directional key light from above the camera.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from posepoison.core.bop import write_bytes_atomic
from posepoison.core.camera import Intrinsics
from .cache import cache_root
from .frame import projected_box
from .meshes import load_model_mesh
from posepoison.core.pose import make_T
from .scene_spec import load_scene_spec
from posepoison.core.units import m_to_mm, mm_to_m

KEY_DIRECTION_CAM = (0.3, 1.0, 0.6)  # the key light travels this way (camera frame): from above, behind the camera
# The layers' scenes: a path tracer, the object(s), a constant environment and a directional key light.
_INTEGRATOR = """    <integrator type="path"><integer name="max_depth" value="6"/><boolean name="hide_emitters" value="true"/></integrator>
"""
_MESH = """    <shape type="{kind}" id="ROLE">
        <string name="filename" value="{mesh}"/>
        <transform name="to_world"><scale value="{scale!r}"/></transform>
    </shape>
"""
_LIGHTS = """    <emitter type="constant"><rgb name="radiance" value="{env!r}"/></emitter>
    <emitter type="directional">
        <vector name="direction" value="{key_dir}"/>
        <rgb name="irradiance" value="{key!r}"/>
    </emitter>
"""
_XML = '<scene version="3.0.0">\n' + _INTEGRATOR + _MESH.replace("ROLE", "target") + _LIGHTS + "</scene>\n"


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
        cache = Path(cache_dir or cache_root())
        mesh_path = Path(mesh_path).resolve()
        xml = cache / layer_xml_name(mesh_path, unit_scale, env_radiance, key_irradiance)
        kind = "obj" if mesh_path.suffix.lower() == ".obj" else "ply"
        write_bytes_atomic(xml, _XML.format(kind=kind, mesh=mesh_path, scale=float(unit_scale),
                                            env=float(env_radiance), key=float(key_irradiance),
                                            key_dir=", ".join(map(str, KEY_DIRECTION_CAM))).encode())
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
        depth_m, visible, _ = self.ms.geometry({})
        mask = visible["target"]
        if box is None:
            mask[:] = False
        return np.where(mask, m_to_mm(depth_m), 0.0), mask

    def render(self, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(linear RGB (H,W,3) premultiplied by coverage, coverage alpha (H,W) in [0, 1])."""
        rgba = self.ms.render_rgba(seed)
        return rgba[..., :3], np.clip(rgba[..., 3], 0.0, 1.0)


# ----------------------------------------------------------------------------------------- contact shadows
_SHADOW_XML = ('<scene version="3.0.0">\n' + _INTEGRATOR
               + '    <shape type="ply" id="target"><string name="filename" value="{plane}"/></shape>\n'
               + _MESH.replace("ROLE", "trigger") + _LIGHTS + "</scene>\n")
PLANE_HALF_M = 1.5                    # the support plane is drawn as a square this far out from its origin
SHADOW_SCALE = 0.5                    # the shadow is rendered at this fraction of the image size


def _plane_quad_ply(cache: Path) -> Path:
    """A grey square (half-size PLANE_HALF_M, z = 0, normal +z by its winding) as a PLY in the cache."""
    from posepoison.core.bop import ply_bytes
    h = PLANE_HALF_M
    data = ply_bytes(np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]]), np.array([[0, 1, 2], [0, 2, 3]]))
    path = cache / f"support_plane_{hashlib.sha256(data).hexdigest()[:16]}.ply"
    if not path.exists():
        write_bytes_atomic(path, data)
    return path


class ShadowLayer:
    """A support plane (grey, diffuse) and a trigger mesh under ObjectLayer's lights, for differential rendering:
    the plane rendered with and without the trigger; their ratio is the trigger's shadow (and its occlusion of the
    sky) on the plane. Rendered at SHADOW_SCALE of the image size (shadows are smooth) and resized to it. The plane
    is the scene's `target` shape (the scene contract's required object)."""

    def __init__(self, mesh_path, unit_scale: float, intr: Intrinsics, spp: int = 32, variant: str | None = None,
                 env_radiance: float = 0.6, key_irradiance: float = 2.0, cache_dir=None, threads: int | None = None):
        from .variant import select_variant
        self.variant, _ = select_variant(variant)
        from .mitsuba_adapter import MitsubaScene
        cache = Path(cache_dir or cache_root())
        cache.mkdir(parents=True, exist_ok=True)
        mesh_path = Path(mesh_path).resolve()
        text = _SHADOW_XML.format(plane=_plane_quad_ply(cache), kind="obj" if mesh_path.suffix.lower() == ".obj"
                                  else "ply", mesh=mesh_path, scale=float(unit_scale), env=float(env_radiance),
                                  key=float(key_irradiance), key_dir=", ".join(map(str, KEY_DIRECTION_CAM)))
        xml = cache / f"shadow_layer_{hashlib.sha256(text.encode()).hexdigest()[:16]}.xml"
        write_bytes_atomic(xml, text.encode())
        self.intr = intr
        small = intr.scaled(SHADOW_SCALE, SHADOW_SCALE)
        self.ms = MitsubaScene(load_scene_spec(xml), self.variant, small, spp, cache, threads=threads, alpha=True)
        self.ms.set_camera(np.eye(4))

    def ratio(self, T_plane2c_m: np.ndarray, T_trigger2c_m: np.ndarray, seed: int = 0) -> np.ndarray:
        """(H,W) linear luminance of the plane with the trigger over without it, slightly blurred; 1 where the plane
        is not seen, and where the trigger itself is seen the smallest ratio within 2 (small) pixels. The same seed
        for both renders: the sample noise cancels where the trigger changes nothing."""
        import cv2
        self.ms.set_object_pose("target", T_plane2c_m)
        lum = []
        for T in (T_trigger2c_m, None):
            self.ms.set_object_pose("trigger", T)
            self.ms.update()
            if T is not None:
                _, visible, _ = self.ms.geometry({})
                on_trigger = visible["trigger"]
            lum.append(self.ms.render_rgb(seed).astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722]))
        with_t, without = lum
        r = np.where(without > 1e-6, with_t / np.maximum(without, 1e-6), 1.0)
        near_min = cv2.erode(np.where(on_trigger, 1.0, r).astype(np.float32), np.ones((5, 5), np.uint8))
        r = np.where(on_trigger, near_min, r).astype(np.float32)
        r = np.where(r == 1.0, r, cv2.GaussianBlur(r, (5, 5), 1.0))  # the sample noise of a low spp; 1 stays 1
        return cv2.resize(r, self.intr.size, interpolation=cv2.INTER_LINEAR).astype(np.float64)
