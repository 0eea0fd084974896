"""The one module that talks to Mitsuba: scene loading, in-place per-frame updates, path-traced RGB, and exact
per-pixel geometry (depth, object ids, amodal masks) from rays through pixel centres. Every camera-convention
conversion (OpenCV <-> Mitsuba) lives here too.

A scene is built once per process and then only updated (mesh buffers, camera, emitters), so drjit compiles
its kernels on the first frame only. Import this module after `posepoison.render.variant.select_variant()`.
"""
from __future__ import annotations

import copy
import math
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

import drjit as dr
import mitsuba as mi

from posepoison.core.camera import Intrinsics, pixel_grid
from posepoison.core.colour import srgb_to_linear, srgb_u8
from .meshes import convert_to_ply, linear_color_ply, ply_has_vertex_colors, read_mtl_texture
from posepoison.core.pose import transform_points
from .scene_spec import CONVERTIBLE, SceneSpec

# A hidden object shrinks to one zero-area triangle at this point: never hit, and outside the BVH's work (its full
# mesh collapsed to a point cost as much as drawing it: measured, distractor pool at 8 spp render 0.63 -> 1.0 s).
# Not a far-away point: that changed the scene's bounds and, through them, a few RGB pixels of later frames
# (measured: frames depended on render history).
HIDDEN_POINT_M = (0.0, 0.0, 0.0)
PEEL_EPS_M = 1e-5
MAX_PEEL_LAYERS = 64
MI_FROM_CV = np.diag([-1.0, -1.0, 1.0, 1.0])  # Mitsuba camera axes: x left, y up, z forward
AUX_AOVS = "albedo:albedo,nn:sh_normal"  # the channels of render_rgb_aux's second pass: albedo RGB, normal XYZ


def aligned_array(a, dtype=np.float32, align: int = 64) -> np.ndarray:
    """A flat `dtype` (4-byte: float32, uint32) copy of an array starting on a 64-byte boundary.

    drjit reads numpy memory in place and compiles loads for its alignment: an unaligned buffer gives a different
    kernel, so geometry casts recompiled about 6 kernels per frame (77 ms) depending on where numpy allocated."""
    a = np.asarray(a, dtype=dtype).reshape(-1)
    buf = np.empty(a.size + align // 4, dtype=dtype)
    off = (-buf.ctypes.data % align) // 4
    out = buf[off:off + a.size]
    out[:] = a
    return out


# ----------------------------------------------------------------------------------------- camera conventions
def cv_to_mitsuba_to_world(T_c2w_cv: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world (x right, y down, z forward) to Mitsuba's sensor to_world (x left, y up)."""
    return np.asarray(T_c2w_cv, dtype=np.float64) @ MI_FROM_CV


def mitsuba_to_cv_to_world(T_mi: np.ndarray) -> np.ndarray:
    return np.asarray(T_mi, dtype=np.float64) @ MI_FROM_CV


def perspective_params(intr: Intrinsics) -> dict:
    """Mitsuba `perspective` fov (x axis) and principal point offsets for square-pixel intrinsics."""
    if not math.isclose(intr.fx, intr.fy, rel_tol=1e-9):
        raise ValueError("Mitsuba's perspective sensor has square pixels only (fx == fy)")
    W, H = intr.size
    return {"fov": math.degrees(2 * math.atan(W / (2 * intr.fx))), "fov_axis": "x",
            "principal_point_offset_x": ((W - 1) / 2 - intr.cx) / W,
            "principal_point_offset_y": ((H - 1) / 2 - intr.cy) / H}


def _pinhole_class():
    """The PinholeK sensor class; defined after mi.set_variant, since Mitsuba classes exist per variant."""
    class PinholeK(mi.Sensor):
        """Pinhole sensor with independent fx, fy (exact for any K), posed by an OpenCV camera-to-world transform.

        Film sample position p in [0,1]^2 covers pixel (u, v) = p * (W, H) - 0.5 in OpenCV pixel coordinates.
        Camera and intrinsics are opaque drjit variables, so changing them never recompiles the kernel.
        """

        def __init__(self, props):
            mi.Sensor.__init__(self, props)
            self.set_camera(np.eye(4), (1.0, 1.0, 0.0, 0.0))

        def set_camera(self, T_c2w_cv, fxfycxcy):
            self.c2w = mi.Transform4f(mi.Matrix4f(np.asarray(T_c2w_cv, dtype=np.float32)))
            dr.make_opaque(self.c2w)
            self.k = mi.Vector4f(*[float(x) for x in fxfycxcy])
            dr.make_opaque(self.k)

        def sample_ray(self, time, sample1, sample2, sample3, active=True):
            W, H = self.film().size()
            u = sample2.x * W - 0.5
            v = sample2.y * H - 0.5
            d = self.c2w @ mi.Vector3f((u - self.k.z) / self.k.x, (v - self.k.w) / self.k.y, 1.0)
            wav, weight = self.sample_wavelengths(dr.zeros(mi.SurfaceInteraction3f), sample1, active)
            return mi.Ray3f(self.c2w @ mi.Point3f(0.0, 0.0, 0.0), dr.normalize(d), time, wav), weight

        def sample_ray_differential(self, time, sample1, sample2, sample3, active=True):
            ray, weight = self.sample_ray(time, sample1, sample2, sample3, active)
            return mi.RayDifferential3f(ray), weight

        def to_string(self):
            return "PinholeK[]"

    return PinholeK


_registered = set()


def _register():
    if mi.variant() not in _registered:
        cls = _pinhole_class()
        mi.register_sensor("posepoison_pinhole_k", lambda props: cls(props))
        _registered.add(mi.variant())


# ----------------------------------------------------------------------------------------- scene building
def _material_for(mesh_path: Path, cache_dir: Path) -> ET.Element:
    """A diffuse BSDF from the mesh's own colours: OBJ texture (MTL map_Kd) or Kd, PLY vertex colours, else grey."""
    b = ET.Element("bsdf", type="diffuse")
    suffix = mesh_path.suffix.lower()
    if suffix == ".obj":
        tex, kd = read_mtl_texture(mesh_path)
        if tex is not None:
            t = ET.SubElement(b, "texture", type="bitmap", name="reflectance")
            ET.SubElement(t, "string", name="filename", value=str(tex))
            return b
        if kd is not None:
            ET.SubElement(b, "rgb", name="reflectance", value=",".join(str(x) for x in kd))
            return b
    elif suffix == ".ply" and ply_has_vertex_colors(mesh_path):
        # build_scene_xml hands over a copy with linear float colours (see meshes.linear_color_ply)
        t = ET.SubElement(b, "texture", type="mesh_attribute", name="reflectance")
        ET.SubElement(t, "string", name="name", value="vertex_color")
        return b
    ET.SubElement(b, "rgb", name="reflectance", value="0.5,0.5,0.5")
    return b


def _prepare_mesh_shape(shape: ET.Element, mesh: Path, unit_scale: float, has_bsdf: bool, cache_dir: Path) -> None:
    """Point a shape element at a mesh Mitsuba can load, in its model frame (unit scale only), with a material."""
    if mesh.suffix.lower() in CONVERTIBLE:
        mesh = convert_to_ply(mesh, cache_dir)
    if not has_bsdf and mesh.suffix.lower() == ".ply" and ply_has_vertex_colors(mesh):
        mesh = linear_color_ply(mesh, cache_dir)
    shape.set("type", mesh.suffix.lower().lstrip("."))  # the file decides the loader (-D may swap formats)
    for s in shape.findall("string"):
        if s.get("name") == "filename":
            shape.remove(s)
    ET.SubElement(shape, "string", name="filename", value=str(mesh))
    for tr in shape.findall("transform"):
        shape.remove(tr)
    tr = ET.SubElement(shape, "transform", name="to_world")
    ET.SubElement(tr, "scale", value=repr(float(unit_scale)))
    if not has_bsdf:
        shape.append(_material_for(mesh, cache_dir))


def _write_exr(path: Path, rgb: np.ndarray) -> Path:
    from posepoison.core.bop import write_exr_rgb
    if not path.exists():
        write_exr_rgb(path, rgb)
    return path


def build_scene_xml(spec: SceneSpec, cache_dir: Path, rand=None, distractors=(), env_image=None) -> str:
    """XML for Mitsuba: objects of interest in their model frame (unit scale only), no sensor, a default integrator.

    With domain randomisation `rand` (render/randomize.py): scenery shapes get a textured principled BSDF, the
    environment becomes an envmap `dr_env` (env_image: (H,W,3) linear or a file path), `dr_light_K` area-light slots
    are added, and one hidden shape `distractor_K` per (mesh path, unit scale) in `distractors`.
    """
    root = copy.deepcopy(spec.root)
    for s in root.findall("sensor"):
        root.remove(s)
    if root.find("integrator") is None:
        integ = ET.Element("integrator", type="path")
        ET.SubElement(integ, "integer", name="max_depth", value="10")  # = 8 bounces in Cycles' counting
        root.insert(0, integ)
    for shape in root.iter("shape"):
        ob = spec.objects.get(shape.get("id"))
        if ob is not None:
            _prepare_mesh_shape(shape, ob.mesh_path, ob.unit_scale, ob.has_bsdf, cache_dir)
    if rand is None:
        return ET.tostring(root, encoding="unicode")
    from .randomize import RANDOMISED_SCENERY_PREFIXES
    if rand.textures:
        placeholder = _write_exr(cache_dir / "dr_texture_placeholder.exr", np.full((8, 8, 3), 0.5, np.float32))
        for shape in root.iter("shape"):
            sid = shape.get("id") or ""
            if sid.startswith(RANDOMISED_SCENERY_PREFIXES) and shape.find("emitter") is None:
                for old in shape.findall("bsdf") + shape.findall("ref"):
                    shape.remove(old)
                b = ET.SubElement(shape, "bsdf", type="principled")
                t = ET.SubElement(b, "texture", type="bitmap", name="base_color")
                ET.SubElement(t, "string", name="filename", value=str(placeholder))
                ET.SubElement(t, "boolean", name="raw", value="true")  # data set per frame is linear already
                ET.SubElement(b, "float", name="roughness", value="0.5")
                ET.SubElement(b, "float", name="specular", value="0.5")
    if rand.envmap:
        for em in root.findall("emitter"):
            if em.get("type") in ("constant", "envmap"):
                root.remove(em)
        if isinstance(env_image, (str, Path)):
            env_file = Path(env_image).resolve()
        else:
            import hashlib
            key = hashlib.sha256(np.ascontiguousarray(env_image).tobytes()).hexdigest()[:16]
            env_file = _write_exr(cache_dir / f"dr_env_{key}.exr", np.ascontiguousarray(env_image, np.float32))
        em = ET.SubElement(root, "emitter", type="envmap", id="dr_env")
        ET.SubElement(em, "string", name="filename", value=str(env_file))
        ET.SubElement(em, "float", name="scale", value="1.0")
    for k in range(rand.area_lights[1]):
        sh = ET.SubElement(root, "shape", type="rectangle", id=f"dr_light_{k}")
        em = ET.SubElement(sh, "emitter", type="area")
        ET.SubElement(em, "rgb", name="radiance", value="0.0")
    for k, (mesh, scale) in enumerate(distractors):
        sh = ET.SubElement(root, "shape", type="ply", id=f"distractor_{k}")
        _prepare_mesh_shape(sh, Path(mesh), scale, False, cache_dir)
    _share_distractor_bsdfs(root)
    return ET.tostring(root, encoding="unicode")


def _share_distractor_bsdfs(root: ET.Element) -> None:
    """Distractors with the same material (vertex colours, a plain colour) reference one BSDF: each BSDF in a scene
    costs every path vertex time, hit or not (measured: 24 distractor slots, 8 spp, render 0.72 -> 0.58 s with the
    pool's vertex-colour materials shared, 0.53 s without the pool); same pixels."""
    first = {}
    for sh in list(root.iter("shape")):
        b = sh.find("bsdf")
        if not (sh.get("id") or "").startswith("distractor_") or b is None:
            continue
        key = ET.tostring(b)
        if key not in first:
            first[key] = f"dr_bsdf_{len(first)}"
            shared = copy.deepcopy(b)
            shared.set("id", first[key])
            root.insert(list(root).index(sh), shared)
        sh.remove(b)
        ET.SubElement(sh, "ref", id=first[key])


class MitsubaScene:
    """A loaded scene updated in place per frame."""

    def __init__(self, spec: SceneSpec, variant: str, intr: Intrinsics, spp: int, cache_dir,
                 sampler: str = "multijitter", threads: int | None = None, alpha: bool = False,
                 rand=None, distractors=(), env_image=None):
        mi.set_variant(variant)
        self.alpha = alpha
        # Loading a scene with bitmaps or an envmap hung with a pool of one thread (measured, Mitsuba 3.9): load with
        # at least two, then use the requested count for rendering.
        n_render = int(threads) if threads else dr.thread_count()
        dr.set_thread_count(max(2, n_render))
        self.variant, self.intr, self.spp = variant, intr, int(spp)
        self.vectorized = not variant.startswith("scalar")
        cache_dir = Path(cache_dir)
        cache_dir.mkdir(parents=True, exist_ok=True)
        resolver = mi.file_resolver()
        if str(spec.path.parent) not in [str(p) for p in resolver]:
            resolver.prepend(str(spec.path.parent))
        try:
            self.scene = mi.load_string(build_scene_xml(spec, cache_dir, rand, distractors, env_image), optimize=False)
        except Exception as e:  # Mitsuba's own message names the element; keep it
            raise ValueError(f"Mitsuba could not load {spec.path}: {e}") from None
        dr.set_thread_count(n_render)
        self.params = mi.traverse(self.scene)
        self.roles = [r for r in ("target", "trigger") if r in spec.objects] + \
            [f"distractor_{k}" for k in range(len(distractors))]
        self.scenery_ids = sorted({k.split(".")[0] for k in self.params.keys() if k.endswith(".bsdf.base_color.data")})
        self.n_light_slots = sum(1 for s in self.scene.shapes() if s.id().startswith("dr_light_"))
        self.base_v, self.base_n = {}, {}
        for r in self.roles:
            self.base_v[r] = np.array(self.params[f"{r}.vertex_positions"], dtype=np.float64).reshape(-1, 3)
            key_n = f"{r}.vertex_normals"
            self.base_n[r] = (np.array(self.params[key_n], dtype=np.float64).reshape(-1, 3)
                              if key_n in self.params and dr.width(self.params[key_n]) > 0 else None)
        # a role's faces and other per-vertex buffers (uv, vertex colours) at full size, put back when it is shown
        self._full = {k: aligned_array(self.params[k], np.array(self.params[k]).dtype)
                      for r in self.roles for k in self._shape_buffer_keys(r)}
        self.shape_key = {}
        for s in self.scene.shapes():
            self.shape_key[s.id()] = self._ptr_key(s)
        self.table_bbox = None
        for s in self.scene.shapes():
            if s.id() == "table":
                bb = s.bbox()
                self.table_bbox = (np.array(bb.min, dtype=np.float64), np.array(bb.max, dtype=np.float64))
        self._hidden = set()   # roles whose vertices are collapsed (set_object_pose(role, None))
        self._rays_cam = None  # _image_rays_cam's cache
        self._init_lights()
        self._make_sensor(sampler)

    # ---- identification of shapes hit by rays
    def _ptr_key(self, shape):
        if self.vectorized:
            return int(np.array(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape)))[0])
        return shape.id()

    # ---- sensor
    def _make_sensor(self, sampler: str):
        W, H = self.intr.size
        film = {"type": "hdrfilm", "width": W, "height": H, "rfilter": {"type": "box"},
                "pixel_format": "rgba" if self.alpha else "rgb",
                "sample_border": False}
        smp = {"type": sampler, "sample_count": self.spp}
        square = math.isclose(self.intr.fx, self.intr.fy, rel_tol=1e-9)
        if not self.vectorized and square:
            self.sensor_kind = "perspective"
            self.sensor = mi.load_dict({"type": "perspective", "film": film, "sampler": smp,
                                        **perspective_params(self.intr)})
            self.sensor_params = mi.traverse(self.sensor)
        else:
            if not self.vectorized:
                warnings.warn("fx != fy in the scalar variant uses a Python sensor that is very slow; "
                              "install libLLVM 19 for llvm_ad_rgb", RuntimeWarning, stacklevel=3)
            _register()
            self.sensor_kind = "pinhole_k"
            self.sensor = mi.load_dict({"type": "posepoison_pinhole_k", "film": film, "sampler": smp})

    def set_camera(self, T_c2w_cv: np.ndarray) -> None:
        self.T_c2w = np.asarray(T_c2w_cv, dtype=np.float64)
        if self.sensor_kind == "perspective":
            self.sensor_params["to_world"] = mi.ScalarTransform4f(cv_to_mitsuba_to_world(self.T_c2w).tolist())
            self.sensor_params.update()
        else:
            i = self.intr
            self.sensor.set_camera(self.T_c2w, (i.fx, i.fy, i.cx, i.cy))

    # ---- objects
    def _shape_buffer_keys(self, role: str) -> list:
        """Parameter keys of a role's faces and per-vertex buffers other than positions and normals (non-empty)."""
        keep = lambda k: k == f"{role}.faces" or (k.startswith(f"{role}.vertex_") and k not in (
            f"{role}.vertex_positions", f"{role}.vertex_normals"))
        return [k for k in self.params.keys() if keep(k) and dr.width(self.params[k]) > 0]

    def mesh_buffer(self, role: str, name: str) -> np.ndarray | None:
        """A role's full-size flat buffer `name` ('faces', 'vertex_texcoords', 'vertex_color', ...), hidden or not;
        None when its mesh has none."""
        key = f"{role}.{name}"
        return self._full[key].copy() if key in self._full else None

    def set_object_pose(self, role: str, T_m2w: np.ndarray | None) -> None:
        """Place an object of interest (model frame to world, metres), or hide it with None: one zero-area triangle
        at HIDDEN_POINT_M (a no-op when it is hidden already: its buffers would be the same bytes, and a changed
        buffer makes update() rebuild the BVH)."""
        v0, n0 = self.base_v[role], self.base_n[role]
        if T_m2w is None and role in self._hidden:
            return
        was_hidden = role in self._hidden
        (self._hidden.add if T_m2w is None else self._hidden.discard)(role)
        keys = [k for k in self._full if k.startswith(f"{role}.")]
        if T_m2w is None:
            v = np.tile(np.array(HIDDEN_POINT_M), (3, 1))
            n = None if n0 is None else np.tile([0.0, 0.0, 1.0], (3, 1))
            for k in keys:  # faces -> one triangle; per-vertex buffers -> 3 vertices of zeros, same stride
                self._assign(k, aligned_array([0, 1, 2], np.uint32) if k.endswith(".faces") else
                             aligned_array(np.zeros(3 * (self._full[k].size // len(v0)))))
        else:
            v = transform_points(T_m2w, v0)
            n = None if n0 is None else n0 @ np.asarray(T_m2w)[:3, :3].T
            if was_hidden:
                for k in keys:
                    self._assign(k, self._full[k])
        self._set_buffer(f"{role}.vertex_positions", v)
        if n is not None:
            self._set_buffer(f"{role}.vertex_normals", n)

    def _set_buffer(self, key: str, values: np.ndarray) -> None:
        """Assign a flat float buffer parameter in the variant's own array type."""
        self._assign(key, aligned_array(values))

    def _assign(self, key: str, flat: np.ndarray) -> None:
        """params[key] = flat (an aligned numpy buffer) in the parameter's own array type, also where its length
        changes: SceneParameters' no-op check compares element-wise first, which raises on a length change in the
        scalar variant (Mitsuba 3.9.1), so that case marks the key dirty and sets it as __setitem__ would."""
        value = type(self.params[key])(flat)
        if dr.width(self.params[key]) == dr.width(value):
            self.params[key] = value
            return
        cur, value_type, node, _ = self.params.properties[key]
        self.params.set_dirty(key)
        if value_type is None:
            self.params.set_property(cur, value)
        else:
            self.params.set_property(cur, value_type, value)

    # ---- lights
    def _init_lights(self):
        self.light_values = {}
        for k in self.params.keys():
            if k.endswith(("radiance.value", "intensity.value", "irradiance.value")) and not k.startswith("dr_"):
                self.light_values[k] = np.array(self.params[k], dtype=np.float64)
        self.light_frames = {}
        emitter_shapes = {s.id() for s in self.scene.shapes() if s.is_emitter()}
        for k in self.params.keys():
            base = k.rsplit(".", 1)[0]
            if k.startswith("dr_"):
                continue
            if k.endswith(".to_world") and base in emitter_shapes:
                self.light_frames[k] = np.array(self.params[k].matrix, dtype=np.float64).reshape(4, 4)
            elif k.endswith(".position"):
                self.light_frames[k] = np.array(self.params[k], dtype=np.float64).reshape(-1)

    def set_lights(self, factor: float, shift_xy_m) -> None:
        for k, v in self.light_values.items():
            vals = [float(x) * factor for x in v.reshape(-1)]
            self.params[k] = type(self.params[k])(*vals) if len(vals) > 1 else vals[0]
        dx, dy = float(shift_xy_m[0]), float(shift_xy_m[1])
        for k, base in self.light_frames.items():
            if base.shape == (4, 4):
                M = base.copy()
                M[0, 3] += dx
                M[1, 3] += dy
                self.params[k] = mi.Transform4f(mi.Matrix4f(M.astype(np.float32)))
            else:
                self.params[k] = mi.Point3f(base[0] + dx, base[1] + dy, base[2])

    # ---- domain randomisation slots (see build_scene_xml)
    def set_scenery_material(self, shape_id: str, texture_linear: np.ndarray, roughness: float, specular: float):
        self.params[f"{shape_id}.bsdf.base_color.data"] = mi.TensorXf(np.ascontiguousarray(texture_linear, np.float32))
        self.params[f"{shape_id}.bsdf.roughness.value"] = float(roughness)
        self.params[f"{shape_id}.bsdf.specular"] = float(specular)

    def set_envmap(self, scale: float, to_world: np.ndarray):
        # opaque: as literals, a new scale or rotation per frame compiled the path tracer anew every frame (seconds)
        scale_f = mi.Float(float(scale))
        T = mi.Transform4f(mi.Matrix4f(np.asarray(to_world, np.float32)))
        dr.make_opaque(scale_f, T)
        self.params["dr_env.scale"] = scale_f
        self.params["dr_env.to_world"] = T

    def set_area_light(self, k: int, light: dict | None):
        """Switch light slot k off (None: no radiance, no light samples) or on at a pose with an RGB radiance."""
        key = f"dr_light_{k}"
        if light is None:
            self.params[f"{key}.emitter.radiance.value"] = mi.Color3f(0.0, 0.0, 0.0)
            self.params[f"{key}.emitter.sampling_weight"] = 0.0
            self.params[f"{key}.to_world"] = mi.Transform4f(mi.Matrix4f(
                np.diag([1e-6, 1e-6, 1e-6, 1.0]).astype(np.float32)))  # tiny, at the origin (see HIDDEN_POINT_M)
        else:
            self.params[f"{key}.emitter.radiance.value"] = mi.Color3f(*[float(x) for x in light["radiance"]])
            self.params[f"{key}.emitter.sampling_weight"] = 1.0
            self.params[f"{key}.to_world"] = mi.Transform4f(mi.Matrix4f(np.asarray(light["to_world"], np.float32)))

    def can_tint(self, role: str) -> bool:
        """Whether set_object_tint can colour `role`: its material reads vertex colours or a bitmap texture."""
        return any(k in self.params for k in (f"{role}.vertex_color", f"{role}.bsdf.reflectance.data"))

    def set_object_tint(self, role: str, tint) -> None:
        """Multiply an object's own colours (vertex colours or bitmap texture) by a per-channel RGB tint."""
        if not hasattr(self, "_tint_base"):
            self._tint_base = {}
        tint = np.asarray(tint, dtype=np.float64).reshape(3)
        for key in (f"{role}.vertex_color", f"{role}.bsdf.reflectance.data"):
            if key not in self.params:
                continue
            if key not in self._tint_base:
                self._tint_base[key] = self._full[key] if key in self._full else np.array(self.params[key])
            base = self._tint_base[key]
            if key.endswith("vertex_color"):  # a hidden role takes its colours when it is shown again
                self._full[key] = aligned_array(base.reshape(-1, 3) * tint)
                if role not in self._hidden:
                    self._set_buffer(key, self._full[key])
            elif base.dtype == np.uint8:  # an 8-bit bitmap holds sRGB values, decoded at lookup: tint them in linear
                new = srgb_u8(srgb_to_linear(base) * tint[: base.shape[-1]])
                self.params[key] = type(self.params[key])(new)
            else:
                new = np.clip(base.astype(np.float64) * tint[: base.shape[-1]], 0, np.inf).astype(base.dtype)
                self.params[key] = type(self.params[key])(new)
            return
        raise ValueError(f"colour jitter of the {role} needs vertex colours or a bitmap texture; its material has neither")

    def update(self) -> None:
        self.params.update()

    # ---- rendering
    def render_rgb(self, seed: int) -> np.ndarray:
        """(H,W,3) float32 linear RGB, path traced with the scene's integrator at self.spp."""
        img = mi.render(self.scene, sensor=self.sensor, spp=self.spp, seed=int(seed) & 0xFFFFFFFF)
        return np.array(img, dtype=np.float32)[..., :3]

    def render_rgba(self, seed: int) -> np.ndarray:
        """(H,W,4) float32: linear RGB and the anti-aliased coverage of scene geometry (needs alpha=True)."""
        if not self.alpha:
            raise ValueError("render_rgba needs a MitsubaScene built with alpha=True")
        img = mi.render(self.scene, sensor=self.sensor, spp=self.spp, seed=int(seed) & 0xFFFFFFFF)
        return np.array(img, dtype=np.float32)[..., :4]

    def _aux_integrator(self):
        """Mitsuba's `aov` integrator alone: first-hit albedo and world-space shading normals, box-filtered."""
        if getattr(self, "_aux", None) is None:
            self._aux = mi.load_dict({"type": "aov", "aovs": AUX_AOVS})
        return self._aux

    def render_rgb_aux(self, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Linear RGB (render_rgb's, bit for bit), albedo and world-space shading normal, each (H,W,3) float32, at
        self.spp (the denoiser's inputs; 0 albedo and normal where no surface was hit).

        The albedo and normals come from a second pass with the same sensor, sample count and seed, so from the same
        pixel sample positions: equal bit for bit to an `aov` integrator nesting the scene's (measured), at a fifth
        of the path tracing's cost instead of about as much again (the nested pass took twice render_rgb's time)."""
        rgb = self.render_rgb(seed)
        aux = mi.render(self.scene, sensor=self.sensor, integrator=self._aux_integrator(), spp=self.spp,
                        seed=int(seed) & 0xFFFFFFFF)
        aux = np.array(aux, dtype=np.float32)
        return rgb, aux[..., -6:-3], aux[..., -3:]

    # ---- exact geometry
    def cast(self, origins: np.ndarray, dirs: np.ndarray):
        """First hits of rays from origins ((N,3), or one (3,) for all) along unit directions (N,3):
        (t (N,) metres, hit key (N,) or -1)."""
        origins = np.asarray(origins, dtype=np.float64)
        if self.vectorized:
            col = lambda a, j: mi.Float(aligned_array(a[:, j]))
            o = (mi.Point3f(*[float(x) for x in origins]) if origins.ndim == 1 else
                 mi.Point3f(*[col(origins, j) for j in range(3)]))
            d = mi.Vector3f(*[col(dirs, j) for j in range(3)])
            pi = self.scene.ray_intersect_preliminary(mi.Ray3f(o, d), coherent=True)
            valid, shape, t = pi.is_valid(), dr.reinterpret_array(mi.UInt32, pi.shape), pi.t
            dr.eval(valid, shape, t)  # one kernel: read one by one, each read traced all the rays again (3x the time)
            valid = np.array(valid, dtype=bool)
            t = np.array(t, dtype=np.float64)
            key = np.array(shape, dtype=np.int64)
            key[~valid] = -1
            t[~valid] = np.inf
            return t, key
        origins = np.broadcast_to(origins, np.shape(dirs))
        t = np.full(len(origins), np.inf)
        key = np.full(len(origins), -1, dtype=object)
        for n in range(len(origins)):
            pi = self.scene.ray_intersect_preliminary(mi.Ray3f(mi.Point3f(*origins[n]), mi.Vector3f(*dirs[n])))
            if pi.is_valid():
                t[n], key[n] = pi.t, pi.shape.id()
        return t, key

    def _camera_rays(self, u: np.ndarray, v: np.ndarray):
        """Camera-frame directions K^-1 [u, v, 1] (N,3) through pixel centres (u, v) (N,) px and their norms (N,)."""
        d_cam = np.stack([(u - self.intr.cx) / self.intr.fx, (v - self.intr.cy) / self.intr.fy, np.ones_like(u)], 1)
        return d_cam, np.linalg.norm(d_cam, axis=1)

    def _pixel_rays_w(self, u: np.ndarray, v: np.ndarray):
        """Unit world directions (N,3) of the rays through pixel centres (u, v) (N,) px, also outside the image, and
        (N,) |K^-1 [u, v, 1]|, the ray length per unit of depth z."""
        d_cam, norm = self._camera_rays(u, v)
        return (d_cam / norm[:, None]) @ self.T_c2w[:3, :3].T, norm

    def _image_rays_cam(self):
        """Unit camera-frame directions (H*W,3) of the rays through every pixel centre and (H*W,) |K^-1 [u, v, 1]|,
        computed once per sensor (they depend on the intrinsics only)."""
        if self._rays_cam is None:
            W, H = self.intr.size
            u, v = pixel_grid(W, H)
            d_cam, norm = self._camera_rays(u, v)
            self._rays_cam = (d_cam / norm[:, None], norm)
        return self._rays_cam

    def geometry(self, roles_bbox: dict):
        """Exact per-pixel geometry at pixel centres for the current camera.

        roles_bbox: role -> BOP [x, y, w, h] pixel box where its amodal mask is searched (None: not in view).
        Returns (depth_z_m (H,W), {role: visible mask (H,W) bool} for every role of the scene,
        {role: amodal mask (H,W) bool} for the roles of roles_bbox).
        """
        W, H = self.intr.size
        d_cam, norm = self._image_rays_cam()
        d_w = d_cam @ self.T_c2w[:3, :3].T
        t, key = self.cast(self.T_c2w[:3, 3], d_w)
        depth = np.where(np.isfinite(t), t / norm, 0.0).reshape(H, W)
        visible = {r: (key == self.shape_key[r]).reshape(H, W) for r in self.roles}
        amodal = {}
        for r, box in roles_bbox.items():
            m = np.zeros(H * W, dtype=bool)
            if box is not None:
                m = self._peel(r, box, d_w, t, key)
            amodal[r] = m.reshape(H, W)
        return depth, visible, amodal

    def silhouette_outside(self, role: str, box) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (xs, ys) (N,) outside the image whose centre ray meets `role` at any depth: the part of its amodal
        silhouette the image border cuts off, searched inside box (BOP [x, y, w, h], None: not in view) clipped to
        bop_toolkit's canvas of three times the image (x in [-W, 2W), y in [-H, 2H); scripts/calc_gt_info.py)."""
        W, H = self.intr.size
        none = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
        if box is None:
            return none
        x0, y0 = max(int(box[0]), -W), max(int(box[1]), -H)
        x1, y1 = min(int(box[0] + box[2]), 2 * W - 1), min(int(box[1] + box[3]), 2 * H - 1)
        if x1 < x0 or y1 < y0:
            return none
        yy, xx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        outside = (xx < 0) | (xx >= W) | (yy < 0) | (yy >= H)
        xs, ys = xx[outside], yy[outside]
        if len(xs) == 0:
            return none
        d_w, _ = self._pixel_rays_w(xs.astype(np.float64), ys.astype(np.float64))
        t, key = self.cast(self.T_c2w[:3, 3], d_w)
        hit = self._peel_hits(role, d_w, t, key)
        return xs[hit], ys[hit]

    def _peel(self, role, box, d_w, t0, key0):
        """Amodal mask (H*W,) of `role`: rays inside box (BOP [x, y, w, h], last pixel x + w) that hit it at any
        depth, peeling through other surfaces."""
        W, H = self.intr.size
        x0, y0 = max(int(box[0]), 0), max(int(box[1]), 0)
        x1, y1 = min(int(box[0] + box[2]) + 1, W), min(int(box[1] + box[3]) + 1, H)
        m = np.zeros(H * W, dtype=bool)
        if x1 <= x0 or y1 <= y0:
            return m
        yy, xx = np.mgrid[y0:y1, x0:x1]
        idx = (yy * W + xx).reshape(-1)
        m[idx[self._peel_hits(role, d_w[idx], t0[idx], key0[idx])]] = True
        return m

    def _peel_hits(self, role, d_w, t0, key0) -> np.ndarray:
        """(N,) bool: camera rays of unit directions d_w (N,3) with first hits (t0 (N,) m, key0 (N,)) that meet
        `role` at any depth, casting again from just behind each hit of another surface."""
        target_key = self.shape_key[role]
        t_acc, k = t0.copy(), key0
        hit = k == target_key
        active = (k != target_key) & (k != -1)
        origin = self.T_c2w[:3, 3]
        for _ in range(MAX_PEEL_LAYERS):
            if not active.any():
                break
            ai = np.nonzero(active)[0]
            t_start = t_acc[ai] + PEEL_EPS_M
            o = origin + d_w[ai] * t_start[:, None]
            t, k = self.cast(o, d_w[ai])
            hit_target = k == target_key
            hit[ai[hit_target]] = True
            t_acc[ai] = t_start + t
            active[ai] = (~hit_target) & (k != -1)
        return hit
