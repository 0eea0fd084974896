"""The scene contract: reading a Mitsuba 3 XML scene into a plain description, without importing mitsuba.

Contract (see README): shapes with id `target` (required) and `trigger` (optional) are the objects of interest,
`table` (optional) is the support surface; everything else is scenery. A target/trigger `to_world` may hold a
uniform scale (the mesh's unit, e.g. 0.001 for mm) besides its rotation and translation. `<default>` parameters
can be overridden. Optional defaults read by posepoison: `cam_K` ("fx,fy,cx,cy", exact intrinsics),
`target_obj_id`, `trigger_obj_id`, `target_symmetric`.
"""
from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posepoison.core.camera import Intrinsics, parse_K_arg
from posepoison.core.pose import axis_angle_to_R, is_rotation, look_at_cv

ROLES = ("target", "trigger")
MESH_TYPES = ("obj", "ply")
CONVERTIBLE = (".gltf", ".glb", ".stl", ".off")  # loaded with trimesh and converted to PLY for Mitsuba


class SceneError(ValueError):
    """A scene file that breaks the contract; the message names the problem and the fix."""


@dataclass
class ObjectSpec:
    role: str                 # 'target' or 'trigger'
    obj_id: int               # BOP object id
    mesh_path: Path           # absolute path of the mesh file
    unit_scale: float         # mesh unit in metres (1.0 for m, 0.001 for mm)
    R_xml: np.ndarray         # (3,3) rotation given in the XML (model to world)
    t_xml_m: np.ndarray       # (3,) translation given in the XML, metres
    has_bsdf: bool            # the XML gives a material; else one is made from the mesh's own colours
    symmetric: bool = False


@dataclass
class SceneSpec:
    path: Path
    defaults: dict            # final <default> values after overrides
    objects: dict             # role -> ObjectSpec
    has_table: bool
    intrinsics: Intrinsics | None  # from the XML's sensor (or cam_K), None if absent
    root: ET.Element = field(repr=False)  # parsed XML with defaults applied (for the adapter)

    @property
    def target(self) -> ObjectSpec:
        return self.objects["target"]

    @property
    def trigger(self) -> ObjectSpec | None:
        return self.objects.get("trigger")


def parse_define(text: str) -> tuple[str, str]:
    """'-D name=value' to (name, value)."""
    if "=" not in text:
        raise SceneError(f"-D expects name=value, got {text!r}")
    k, v = text.split("=", 1)
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k.strip()):
        raise SceneError(f"-D parameter name {k!r} is not a valid name")
    return k.strip(), v


def load_scene_spec(path, overrides: dict | None = None) -> SceneSpec:
    """Parse and validate a scene XML. Raises SceneError with a clear message on any contract violation."""
    path = Path(path)
    if not path.exists():
        raise SceneError(f"scene file {path} does not exist")
    if path.is_dir():
        inside = sorted(q.name for q in path.glob("*.xml"))
        hint = f", e.g. {path / inside[0]}" if inside else ""
        raise SceneError(f"scene {path} is a directory, not a scene file; pass the scene XML file itself{hint}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise SceneError(f"scene file {path} is not well-formed XML ({e}); fix the XML syntax") from None
    except OSError as e:
        raise SceneError(f"scene file {path} could not be read ({e.strerror}); check that it is a readable file") from None
    if root.tag != "scene":
        raise SceneError(f"{path}: the root element is <{root.tag}>, expected <scene>")
    defaults = {d.get("name"): d.get("value") for d in root.findall("default")}
    for k, v in (overrides or {}).items():
        if k not in defaults:
            known = ", ".join(sorted(defaults)) or "none"
            raise SceneError(f"-D {k}: the scene {path.name} has no <default name=\"{k}\">; its parameters are: {known}")
        defaults[k] = str(v)
    for d in root.findall("default"):
        d.set("value", defaults[d.get("name")])
    _substitute(root, defaults, path)

    shapes = {s.get("id"): s for s in root.iter("shape") if s.get("id")}
    if "target" not in shapes:
        raise SceneError(f"{path}: no shape with id=\"target\"; mark the object of interest with <shape id=\"target\" ...>")
    objects = {}
    for role in ROLES:
        if role in shapes:
            objects[role] = _object_spec(role, shapes[role], path, defaults)
    if "trigger" in objects and objects["trigger"].obj_id == objects["target"].obj_id:
        raise SceneError(f"{path}: target and trigger have the same obj_id {objects['target'].obj_id}")
    return SceneSpec(path=path.resolve(), defaults=defaults, objects=objects, has_table="table" in shapes,
                     intrinsics=_intrinsics(root, defaults, path), root=root)


def _substitute(root: ET.Element, defaults: dict, path: Path) -> None:
    """Replace $name in attribute values by the defaults, as Mitsuba does."""
    pat = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)")
    for el in root.iter():
        for a, v in list(el.attrib.items()):
            if "$" in v:
                def rep(m):
                    if m.group(1) not in defaults:
                        raise SceneError(f"{path}: ${m.group(1)} is used but has no <default name=\"{m.group(1)}\">")
                    return defaults[m.group(1)]
                el.set(a, pat.sub(rep, v))


def _floats(text: str, n: int | None, what: str, path: Path) -> list[float]:
    try:
        vals = [float(x) for x in re.split(r"[,\s]+", text.strip()) if x]
    except ValueError:
        raise SceneError(f"{path}: {what} has a non-numeric value {text!r}") from None
    if n is not None and len(vals) != n:
        raise SceneError(f"{path}: {what} needs {n} numbers, got {text!r}")
    return vals


def _xyz(el: ET.Element, default: float, path: Path) -> np.ndarray:
    if el.get("value") is not None:
        v = _floats(el.get("value"), None, f"<{el.tag} value>", path)
        return np.array(v * 3 if len(v) == 1 else v[:3], dtype=np.float64)
    return np.array([float(el.get(a, default)) for a in "xyz"], dtype=np.float64)


def parse_transform(tr: ET.Element | None, path: Path) -> np.ndarray:
    """(4,4) matrix of a Mitsuba <transform>; operations apply in file order (later ones on the left)."""
    M = np.eye(4)
    if tr is None:
        return M
    for op in tr:
        A = np.eye(4)
        if op.tag == "translate":
            A[:3, 3] = _xyz(op, 0.0, path)
        elif op.tag == "scale":
            A[:3, :3] = np.diag(_xyz(op, 1.0, path))
        elif op.tag == "rotate":
            axis = _xyz(op, 0.0, path) if op.get("value") is not None else np.array([float(op.get(a, 0)) for a in "xyz"])
            n = np.linalg.norm(axis)
            if n == 0:
                raise SceneError(f"{path}: <rotate> needs a non-zero axis")
            A[:3, :3] = axis_angle_to_R(axis / n * math.radians(float(op.get("angle", 0))))
        elif op.tag == "matrix":
            A = np.array(_floats(op.get("value", ""), 16, "<matrix value>", path), dtype=np.float64).reshape(4, 4)
        elif op.tag == "lookat":
            o = _floats(op.get("origin"), 3, "lookat origin", path)
            t = _floats(op.get("target"), 3, "lookat target", path)
            up = _floats(op.get("up", "0,1,0"), 3, "lookat up", path)
            A = look_at_cv(o, t, up) @ np.diag([-1.0, -1.0, 1.0, 1.0])  # Mitsuba camera axes: x left, y up
        else:
            raise SceneError(f"{path}: unsupported transform operation <{op.tag}>")
        M = A @ M
    return M


def decompose_similarity(M: np.ndarray, what: str) -> tuple[float, np.ndarray, np.ndarray]:
    """(4,4) = [s R | t] to (s, R, t); raises SceneError for shear, non-uniform scale or a mirror."""
    A = M[:3, :3]
    det = np.linalg.det(A)
    if det <= 0:
        raise SceneError(f"{what}: to_world is mirrored or degenerate (determinant {det:.3g}); use a proper rotation")
    s = det ** (1.0 / 3.0)
    R = A / s
    if not is_rotation(R, tol=1e-5):
        raise SceneError(f"{what}: to_world has a non-uniform scale or shear; only a uniform unit scale is allowed")
    return float(s), R, M[:3, 3].copy()


def _object_spec(role: str, el: ET.Element, path: Path, defaults: dict) -> ObjectSpec:
    what = f"{path.name}: shape id=\"{role}\""
    stype = el.get("type")
    fn = next((s.get("value") for s in el.findall("string") if s.get("name") == "filename"), None)
    if stype not in MESH_TYPES or fn is None:
        raise SceneError(f"{what} must be a mesh (type=\"obj\" or \"ply\" with a filename), got type=\"{stype}\"")
    mesh = Path(fn)
    if not mesh.is_absolute():
        mesh = (path.parent / mesh)
    mesh = mesh.resolve()
    if not mesh.exists():
        raise SceneError(f"{what}: mesh file {mesh} does not exist; fix the filename or pass -D with the right path")
    if mesh.is_dir():
        raise SceneError(f"{what}: mesh {mesh} is a directory; point the filename (or -D) at the mesh file inside it")
    if mesh.suffix.lower() not in (".obj", ".ply") + CONVERTIBLE:
        raise SceneError(f"{what}: unsupported mesh format {mesh.suffix}; use PLY or OBJ (glTF/STL are converted)")
    s, R, t = decompose_similarity(parse_transform(el.find("transform[@name='to_world']"), path), what)
    obj_id = int(defaults.get(f"{role}_obj_id", 1 if role == "target" else 2))
    sym = str(defaults.get(f"{role}_symmetric", "false")).lower() in ("1", "true", "yes")
    return ObjectSpec(role=role, obj_id=obj_id, mesh_path=mesh, unit_scale=s, R_xml=R, t_xml_m=t,
                      has_bsdf=el.find("bsdf") is not None or el.find("ref") is not None, symmetric=sym)


def _intrinsics(root: ET.Element, defaults: dict, path: Path) -> Intrinsics | None:
    sensor = root.find("sensor")
    W, H = 640, 480
    if sensor is not None:
        film = sensor.find("film")
        if film is not None:
            for i in film.findall("integer"):
                if i.get("name") == "width":
                    W = int(i.get("value"))
                elif i.get("name") == "height":
                    H = int(i.get("value"))
    if defaults.get("cam_K"):
        what = f"{path.name}: <default name=\"cam_K\"> (or -D cam_K=...)"
        try:
            return Intrinsics(*parse_K_arg(defaults["cam_K"], what), W, H).check_in_image(what)
        except ValueError as e:
            raise SceneError(str(e)) from None
    if sensor is None:
        return None
    if sensor.get("type") != "perspective":
        raise SceneError(f"{path}: sensor type {sensor.get('type')!r} is not supported; use perspective or cam_K")
    vals = {f.get("name"): f.get("value") for f in sensor.findall("float")}
    strs = {f.get("name"): f.get("value") for f in sensor.findall("string")}
    if "fov" not in vals:
        raise SceneError(f"{path}: the perspective sensor needs <float name=\"fov\">")
    fov = float(vals["fov"])
    axis = strs.get("fov_axis", "x")
    if axis == "y":
        fy = H / (2 * math.tan(math.radians(fov) / 2))
        fx = fy
    elif axis == "x":
        fx = fy = W / (2 * math.tan(math.radians(fov) / 2))
    else:
        raise SceneError(f"{path}: fov_axis {axis!r} is not supported; use x or y")
    # Mitsuba's principal point offsets are fractions of the image size (see render/mitsuba_adapter.py)
    cx = (W - 1) / 2 - float(vals.get("principal_point_offset_x", 0.0)) * W
    cy = (H - 1) / 2 - float(vals.get("principal_point_offset_y", 0.0)) * H
    try:
        return Intrinsics(fx, fy, cx, cy, W, H).check_in_image(f"{path.name}: the sensor's principal_point_offset")
    except ValueError as e:
        raise SceneError(str(e)) from None
