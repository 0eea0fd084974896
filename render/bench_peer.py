"""`render-poison bench-peer SCENE.xml`: posepoison's whole frame pipeline against Blender Cycles on the same scene,
at equal error against each renderer's own converged reference, with and without each one's OIDN denoiser.

The scene goes to Blender as Mitsuba loads it: the target's vertices, normals, UVs and faces as the adapter's scene
holds them, the materials build_scene_xml gives each shape (diffuse with texture, vertex colours or RGB; roughplastic
as a Principled dielectric), rectangle area lights as one-sided emissive meshes of the same radiance, the constant
environment as the world colour; per frame the same camera (K, OpenCV pose), target pose and light factor and shift
(render/bench.py pose_frame). Cycles runs in a child process (`python -m posepoison.render.bench_peer cycles DIR`)
with bpy only, so Blender's libraries never meet Mitsuba's: box filter 1 px wide, max bounces = max_depth - 2, no
clamping, glossy filter or light threshold, no adaptive sampling, persistent data, CPU, --threads threads, Standard
view transform, linear float EXR read back.

Numbers only, no assertions (like render/bench.py): RMSE is relative (over all pixels and channels of linear RGB,
divided by the reference's mean), times are per frame after a warm-up frame per sample count.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

INSTALL_FIX = "pip install 'posepoison[peer]'"
EXIT_BAD_INPUT = 2
CV_TO_BLENDER_CAM = np.diag([1.0, -1.0, -1.0, 1.0])  # Blender camera axes: x right, y up, looking along -z
RECTANGLE_V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)  # Mitsuba's rectangle
RECTANGLE_F = np.array([[0, 1, 2], [0, 2, 3]], np.int64)                              # normal +z
UNBOUNDED_DEPTH = 1024  # Blender's cap for Mitsuba's max_depth -1


def bpy_available() -> bool:
    """Whether Blender's Python module can be imported (without importing it: it is large and brings its own libs)."""
    try:
        return importlib.util.find_spec("bpy") is not None
    except (ImportError, ValueError):  # a module blocked in sys.modules has no spec
        return False


def missing_bpy_message() -> str:
    return (f"render-poison bench-peer: error: Blender's Python module bpy is not installed; {INSTALL_FIX} "
            f"(Blender {pinned_bpy()} from PyPI, for Python 3.11), then run the command again")


def pinned_bpy() -> str:
    """The bpy version the peer extra pins, read from the installed metadata (or 'bpy' when not installed)."""
    import importlib.metadata as md
    try:
        reqs = md.requires("posepoison") or []
    except md.PackageNotFoundError:
        return "bpy"
    pin = next((r.split(";")[0].strip() for r in reqs if r.startswith("bpy")), "bpy")
    return pin.replace("bpy==", "")


# ----------------------------------------------------------------------------------------- scene description
def _floats(text: str) -> list[float]:
    """'0.55, 0.42, 0.30' or '18' as floats; one value stands for all three channels."""
    v = [float(x) for x in re.split(r"[,\s]+", text.strip()) if x]
    return v * 3 if len(v) == 1 else v


def _named(el: ET.Element, name: str):
    return next((c for c in el if c.get("name") == name), None)


def material_desc(bsdf: ET.Element | None, refs: dict) -> dict:
    """The material of a Mitsuba <bsdf> as Blender will build it: {'kind': 'diffuse'|'plastic', ...}; ValueError for
    a BSDF this bench does not translate."""
    if bsdf is None:
        return {"kind": "diffuse", "rgb": [0.5, 0.5, 0.5]}  # Mitsuba's default BSDF
    if bsdf.tag == "ref":
        return material_desc(refs[bsdf.get("id")], refs)
    kind = bsdf.get("type")
    if kind == "diffuse":
        refl = _named(bsdf, "reflectance")
        if refl is None:
            return {"kind": "diffuse", "rgb": [0.5, 0.5, 0.5]}
        if refl.tag in ("rgb", "float"):
            return {"kind": "diffuse", "rgb": _floats(refl.get("value"))}
        if refl.tag == "texture" and refl.get("type") == "bitmap":
            raw = _named(refl, "raw")
            return {"kind": "diffuse", "texture": _named(refl, "filename").get("value"),
                    "raw": raw is not None and raw.get("value") == "true"}
        if refl.tag == "texture" and refl.get("type") == "mesh_attribute":
            return {"kind": "diffuse", "attribute": _named(refl, "name").get("value")}
    if kind == "roughplastic":
        d, a, ior = _named(bsdf, "diffuse_reflectance"), _named(bsdf, "alpha"), _named(bsdf, "int_ior")
        dist = _named(bsdf, "distribution")
        return {"kind": "plastic", "rgb": _floats(d.get("value")) if d is not None else [0.5] * 3,
                "alpha": float(a.get("value")) if a is not None else 0.1,
                "ior": float(ior.get("value")) if ior is not None else 1.49,
                "distribution": dist.get("value") if dist is not None else "beckmann"}
    raise ValueError(f"bench-peer does not translate the Mitsuba BSDF {ET.tostring(bsdf, 'unicode')[:120]!r} to "
                     f"Blender; give the shape a diffuse or roughplastic BSDF, or extend render/bench_peer.py")


def scene_desc(ms, xml_text: str, scene_path) -> tuple[dict, dict]:
    """(JSON-able description, {name: array}) of the Mitsuba scene `ms` (a MitsubaScene) built from `xml_text`
    (build_scene_xml's output) for Blender: meshes in their model frame (objects of interest) or world frame
    (rectangles, with to_world), materials, emitters, integrator depth. Raises ValueError for what it cannot
    translate, naming it."""
    from .scene_spec import parse_transform
    root = ET.fromstring(xml_text)
    refs = {b.get("id"): b for b in root.findall("bsdf") if b.get("id")}
    integ = root.find("integrator")
    if integ is None or integ.get("type") != "path":
        raise ValueError("bench-peer compares path tracers: the scene's integrator must be type=\"path\"")
    depth_el = _named(integ, "max_depth")
    max_depth = int(depth_el.get("value")) if depth_el is not None else -1
    shapes, arrays = [], {}
    for k, sh in enumerate(root.findall("shape")):
        sid = sh.get("id") or f"shape_{k}"
        bsdf = next((c for c in sh if c.tag in ("bsdf", "ref")), None)
        em = sh.find("emitter")
        d = {"name": sid, "material": material_desc(bsdf, refs)}
        if em is not None:
            if em.get("type") != "area":
                raise ValueError(f"shape {sid}: emitter type {em.get('type')!r} is not translated; use an area light")
            d["radiance"] = _floats(_named(em, "radiance").get("value"))
        if sid in ms.roles:
            faces = ms.mesh_buffer(sid, "faces").astype(np.int64).reshape(-1, 3)  # full size, hidden or not
            arrays[f"{sid}.v"], arrays[f"{sid}.f"] = ms.base_v[sid], faces
            if ms.base_n[sid] is not None:
                arrays[f"{sid}.n"] = ms.base_n[sid]
            uv = ms.mesh_buffer(sid, "vertex_texcoords")
            if uv is not None:
                arrays[f"{sid}.uv"] = uv.astype(np.float64).reshape(-1, 2)
            attr = d["material"].get("attribute")
            if attr is not None:
                arrays[f"{sid}.color"] = ms.mesh_buffer(sid, attr).astype(np.float64).reshape(-1, 3)
            d.update(posed=True, to_world=np.eye(4).tolist())
        elif sh.get("type") == "rectangle":
            arrays[f"{sid}.v"], arrays[f"{sid}.f"] = RECTANGLE_V, RECTANGLE_F
            d.update(posed=False, to_world=parse_transform(_named(sh, "to_world"), Path(scene_path)).tolist())
        else:
            raise ValueError(f"bench-peer translates rectangles and the objects of interest to Blender; shape "
                             f"{sid} of type {sh.get('type')!r} is not supported")
        shapes.append(d)
    env = None
    for em in root.findall("emitter"):
        if em.get("type") != "constant":
            raise ValueError(f"emitter type {em.get('type')!r} is not translated to Blender; use a constant "
                             f"environment or rectangle area lights")
        env = _floats(_named(em, "radiance").get("value"))
    return {"shapes": shapes, "env_radiance": env, "max_depth": max_depth}, arrays


def record_lights(ms) -> list:
    """Make `ms.set_lights` also append its (factor, shift_xy_m) to the returned list, so Cycles gets the very
    lights FrameRenderer.pose_scene drew (the factor scales every emitter, the shift moves light shapes in x, y)."""
    calls = []
    inner = ms.set_lights

    def set_lights(factor, shift_xy_m):
        calls.append((float(factor), [float(x) for x in shift_xy_m]))
        inner(factor, shift_xy_m)
    ms.set_lights = set_lights
    return calls


# ----------------------------------------------------------------------------------------- Blender (child process)
def blender_camera_params(fx: float, fy: float, cx: float, cy: float, W: int, H: int,
                          sensor_width_mm: float = 36.0) -> dict:
    """Blender camera and render settings reproducing OpenCV intrinsics (px; pixel centres at integers, so the image
    spans -0.5 .. W-0.5): horizontal sensor fit, lens from fx, pixel aspect fy/fx, lens shift in units of the width."""
    ycor = fx / fy  # Blender: a pixel's height over its width, aspect_y / aspect_x
    return {"sensor_fit": "HORIZONTAL", "sensor_width": sensor_width_mm, "lens": fx * sensor_width_mm / W,
            "shift_x": ((W - 1) / 2 - cx) / W, "shift_y": (cy - (H - 1) / 2) * ycor / W,
            "pixel_aspect_x": max(1.0, 1.0 / ycor), "pixel_aspect_y": max(1.0, ycor)}


def _bl_mesh(bpy, name: str, arrays: dict):
    """A Blender mesh from (N,3) vertices, (F,3) faces, optional (N,3) normals, (N,2) Mitsuba UVs, (N,3) colours."""
    v, f = arrays[f"{name}.v"], arrays[f"{name}.f"]
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(v))
    me.vertices.foreach_set("co", np.ascontiguousarray(v, np.float32).ravel())
    me.loops.add(f.size)
    me.loops.foreach_set("vertex_index", np.ascontiguousarray(f, np.int32).ravel())
    me.polygons.add(len(f))
    me.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
    me.update(calc_edges=True)
    loops = f.ravel()
    if f"{name}.uv" in arrays:
        uv = arrays[f"{name}.uv"][loops].copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # Mitsuba flips OBJ's v on load (flip_tex_coords); Blender keeps v up
        me.uv_layers.new(name="UVMap").data.foreach_set("uv", np.ascontiguousarray(uv, np.float32).ravel())
    if f"{name}.color" in arrays:
        rgba = np.concatenate([arrays[f"{name}.color"], np.ones((len(v), 1))], 1)
        me.color_attributes.new("vertex_color", "FLOAT_COLOR", "POINT").data.foreach_set(
            "color", np.ascontiguousarray(rgba, np.float32).ravel())
    if f"{name}.n" in arrays:
        me.shade_smooth()
        me.normals_split_custom_set_from_vertices(np.ascontiguousarray(arrays[f"{name}.n"], np.float32))
    me.validate()
    return me


def _bl_material(bpy, name: str, m: dict, radiance):
    """A Cycles material for a material_desc (and, with `radiance`, a one-sided emitter of that radiance in front of
    it, like Mitsuba's area emitter); returns (material, emission node or None)."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    if m["kind"] == "diffuse":
        bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
        bsdf.inputs["Roughness"].default_value = 0.0  # Lambert, as Mitsuba's diffuse
        colour = bsdf.inputs["Color"]
    else:
        # Cycles' Principled has no Beckmann (Mitsuba's roughplastic default) and layers differently: the table
        # reflects about 8 % more here (measured against a diffuse table, which matches within 0.5 %)
        bsdf = nt.nodes.new("ShaderNodeBsdfPrincipled")
        bsdf.distribution = "GGX"
        bsdf.inputs["Roughness"].default_value = float(np.sqrt(m["alpha"]))  # Blender's roughness is sqrt(alpha)
        bsdf.inputs["IOR"].default_value = m["ior"]
        colour = bsdf.inputs["Base Color"]
    if "texture" in m:
        tex = nt.nodes.new("ShaderNodeTexImage")
        tex.image = bpy.data.images.load(m["texture"])
        tex.image.colorspace_settings.name = "Non-Color" if m["raw"] else "sRGB"
        tex.interpolation = "Linear"  # Mitsuba's bitmap: bilinear
        nt.links.new(tex.outputs["Color"], colour)
    elif "attribute" in m:
        attr = nt.nodes.new("ShaderNodeAttribute")
        attr.attribute_name = "vertex_color"
        nt.links.new(attr.outputs["Color"], colour)
    else:
        colour.default_value = (*m["rgb"][:3], 1.0)
    emission = None
    shader = bsdf.outputs[0]
    if radiance is not None:
        emission = nt.nodes.new("ShaderNodeEmission")
        emission.inputs["Color"].default_value = (*radiance[:3], 1.0)
        add = nt.nodes.new("ShaderNodeAddShader")
        nt.links.new(emission.outputs[0], add.inputs[0])
        nt.links.new(bsdf.outputs[0], add.inputs[1])
        black = nt.nodes.new("ShaderNodeEmission")
        black.inputs["Strength"].default_value = 0.0
        geo = nt.nodes.new("ShaderNodeNewGeometry")
        mix = nt.nodes.new("ShaderNodeMixShader")
        nt.links.new(geo.outputs["Backfacing"], mix.inputs[0])
        nt.links.new(add.outputs[0], mix.inputs[1])
        nt.links.new(black.outputs[0], mix.inputs[2])
        shader = mix.outputs[0]
        mat.cycles.emission_sampling = "FRONT"
    nt.links.new(shader, out.inputs["Surface"])
    return mat, emission


def cycles_bounces(max_depth: int) -> int:
    """Cycles' max bounces for Mitsuba's path max_depth (2 = direct light only = 0 bounces; -1 = unbounded)."""
    return UNBOUNDED_DEPTH if max_depth < 0 else max(max_depth - 2, 0)


class CyclesScene:
    """The Blender scene of a scene_desc, set per frame; renders linear RGB with Cycles (optionally OIDN)."""

    def __init__(self, desc: dict, arrays: dict, intr: dict, threads: int | None, light_tree: bool = True,
                 alpha: bool = False, prefilter: str = "ACCURATE"):
        import bpy
        self.bpy = bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        sc = self.scene = bpy.context.scene
        W, H = intr["width"], intr["height"]
        r = sc.render
        r.engine = "CYCLES"
        r.resolution_x, r.resolution_y, r.resolution_percentage = W, H, 100
        r.use_persistent_data = True
        r.threads_mode = "FIXED" if threads else "AUTO"
        if threads:
            r.threads = int(threads)
        r.use_compositing = r.use_sequencer = False
        r.film_transparent = alpha  # alpha: the coverage of scene geometry, for the camera check
        r.image_settings.file_format = "OPEN_EXR"
        r.image_settings.color_mode = "RGBA" if alpha else "RGB"
        r.image_settings.color_depth = "32"
        sc.view_settings.view_transform = "Standard"
        sc.view_settings.look = "None"
        sc.view_settings.exposure, sc.view_settings.gamma = 0.0, 1.0
        cy = sc.cycles
        cy.device = "CPU"
        cy.use_adaptive_sampling = False
        bounces = cycles_bounces(desc["max_depth"])
        cy.max_bounces = cy.diffuse_bounces = cy.glossy_bounces = cy.transmission_bounces = bounces
        cy.transparent_max_bounces = bounces
        cy.volume_bounces = 0
        cy.sample_clamp_direct = cy.sample_clamp_indirect = 0.0  # Mitsuba clamps nothing
        cy.blur_glossy = 0.0
        cy.light_sampling_threshold = 0.0
        cy.caustics_reflective = cy.caustics_refractive = True
        cy.use_light_tree = bool(light_tree)
        cy.pixel_filter_type = "BOX"
        cy.filter_width = 1.0  # Mitsuba's box filter: radius 0.5 px
        cy.denoiser = "OPENIMAGEDENOISE"
        cy.denoising_input_passes = "RGB_ALBEDO_NORMAL"
        cy.denoising_prefilter = prefilter  # Blender's default ACCURATE denoises the albedo and normal first
        cy.denoising_quality = "HIGH"
        cy.denoising_use_gpu = False
        cy.use_denoising = False
        world = bpy.data.worlds.new("world")
        world.use_nodes = True
        self.background = world.node_tree.nodes["Background"]
        env = desc["env_radiance"] or [0.0, 0.0, 0.0]
        self.background.inputs["Color"].default_value = (*env[:3], 1.0)
        sc.world = world
        cam_data = bpy.data.cameras.new("camera")
        p = blender_camera_params(intr["fx"], intr["fy"], intr["cx"], intr["cy"], W, H)
        cam_data.sensor_fit, cam_data.sensor_width, cam_data.lens = p["sensor_fit"], p["sensor_width"], p["lens"]
        cam_data.shift_x, cam_data.shift_y = p["shift_x"], p["shift_y"]
        cam_data.clip_start, cam_data.clip_end = 1e-3, 1e3
        r.pixel_aspect_x, r.pixel_aspect_y = p["pixel_aspect_x"], p["pixel_aspect_y"]
        self.camera = bpy.data.objects.new("camera", cam_data)
        sc.collection.objects.link(self.camera)
        sc.camera = self.camera
        self.objects, self.lights = {}, []
        for d in desc["shapes"]:
            mat, emission = _bl_material(bpy, d["name"], d["material"], d.get("radiance"))
            me = _bl_mesh(bpy, d["name"], arrays)
            me.materials.append(mat)
            ob = bpy.data.objects.new(d["name"], me)
            sc.collection.objects.link(ob)
            M = np.array(d["to_world"], np.float64)
            ob.matrix_world = self._matrix(M)
            self.objects[d["name"]] = ob
            if emission is not None:
                self.lights.append((ob, emission, np.array(d["radiance"], np.float64), M))

    def _matrix(self, M):
        from mathutils import Matrix
        return Matrix(np.asarray(M, np.float64).tolist())

    def set_frame(self, T_c2w_cv, poses: dict, light_factor: float, light_shift_xy_m) -> None:
        """Camera (OpenCV camera-to-world, m), objects of interest (role -> model-to-world, m; absent: hidden) and
        the light factor and shift of FrameRenderer.pose_scene."""
        self.camera.matrix_world = self._matrix(np.asarray(T_c2w_cv) @ CV_TO_BLENDER_CAM)
        for name, ob in self.objects.items():
            if name in poses:
                ob.matrix_world = self._matrix(poses[name])
                ob.hide_render = False
            elif name in ("target", "trigger") or name.startswith("distractor_"):
                ob.hide_render = True
        self.background.inputs["Strength"].default_value = float(light_factor)
        for ob, emission, radiance, M in self.lights:
            emission.inputs["Strength"].default_value = float(light_factor)
            M = M.copy()
            M[:2, 3] += np.asarray(light_shift_xy_m, np.float64)[:2]
            ob.matrix_world = self._matrix(M)

    def render(self, spp: int, seed: int, denoise: bool, path: Path) -> tuple[float, float]:
        """Render at `spp` (OIDN with albedo and normal when `denoise`) and write the linear EXR to `path`; returns
        (wall, CPU) seconds of the render call alone (this process's CPU time: all of Cycles' threads)."""
        cy = self.scene.cycles
        cy.samples, cy.seed, cy.use_denoising = int(spp), int(seed), bool(denoise)
        t0 = np.array([time.perf_counter(), time.process_time()])
        self.bpy.ops.render.render(write_still=False)
        dt = np.array([time.perf_counter(), time.process_time()]) - t0
        self.bpy.data.images["Render Result"].save_render(filepath=str(path))
        return float(dt[0]), float(dt[1])


def read_exr(path) -> np.ndarray:
    """(H,W,3) linear RGB or (H,W,4) RGBA float32 of an EXR holding R, G, B (and A) channels."""
    import OpenEXR
    ch = OpenEXR.File(str(path)).channels()
    for name in ("RGBA", "RGB"):
        if name in ch:
            return np.asarray(ch[name].pixels, np.float32)
    return np.stack([np.asarray(ch[c].pixels, np.float32) for c in "RGBA" if c in ch], -1)


def cycles_child(job_dir: Path) -> int:
    """The child process: read job.json and arrays.npz from job_dir, render every listed render, write
    images.npz (name -> (H,W,3) float32) and times.json (name -> [wall, CPU] s)."""
    job = json.loads((job_dir / "job.json").read_text())
    with np.load(job_dir / "arrays.npz") as z:
        arrays = {k: z[k] for k in z.files}
    cs = CyclesScene(job["scene"], arrays, job["intrinsics"], job["threads"], job["light_tree"], job["alpha"],
                     job["prefilter"])
    images, times = {}, {}
    frames = job["frames"]
    for r in job["renders"]:
        f = frames[r["frame"]]
        cs.set_frame(np.array(f["T_c2w"]), {k: np.array(v) for k, v in f["poses"].items()}, f["light_factor"],
                     f["light_shift"])
        exr = job_dir / "render.exr"
        t = cs.render(r["spp"], r["seed"], r["denoise"], exr)
        images[r["name"]] = read_exr(exr)
        times[r["name"]] = t
        print(f"cycles {r['name']}: {t[0]:.2f} s wall, {t[1]:.2f} s CPU", flush=True)  # progress, to the parent
    np.savez(job_dir / "images.npz", **images)
    (job_dir / "times.json").write_text(json.dumps(times))
    (job_dir / "blender.json").write_text(json.dumps({"version": cs.bpy.app.version_string,
                                                      "build_hash": cs.bpy.app.build_hash.decode()}))
    return 0


def run_cycles(job_dir: Path, scene: dict, arrays: dict, intr: dict, frames: list, renders: list,
               threads: int | None, light_tree: bool = True, progress: bool = False, alpha: bool = False,
               prefilter: str = "ACCURATE"):
    """Render `renders` ([{name, frame, spp, seed, denoise}]) of `frames` ([{T_c2w, poses, light_factor,
    light_shift}]) with Cycles in a child process; returns ({name: (H,W,3) linear RGB, or (H,W,4) with `alpha`},
    {name: (wall, CPU) s}, blender info). RuntimeError with the child's output when it fails."""
    job_dir = Path(job_dir)
    job_dir.mkdir(parents=True, exist_ok=True)
    np.savez(job_dir / "arrays.npz", **arrays)
    (job_dir / "job.json").write_text(json.dumps({"scene": scene, "intrinsics": intr, "frames": frames,
                               "renders": renders, "threads": threads, "light_tree": light_tree,
                                                  "prefilter": prefilter, "alpha": alpha}))
    # bpy 4.4 prints a NumPy 2 import warning (its audio module) on stderr: kept out of sight unless the child fails
    with open(job_dir / "stderr.txt", "w+") as err:
        p = subprocess.Popen([sys.executable, "-m", "posepoison.render.bench_peer", "cycles", str(job_dir)],
                             stdout=subprocess.PIPE, stderr=err, text=True)
        for line in p.stdout:  # Cycles' own status lines too; only ours are relayed
            if progress and line.startswith("cycles "):
                print(line.rstrip(), file=sys.stderr, flush=True)
        if p.wait() != 0:
            err.seek(0)
            raise RuntimeError(f"the Cycles process failed (exit {p.returncode}):\n{err.read()[-4000:]}")
    with np.load(job_dir / "images.npz") as z:
        images = {k: z[k] for k in z.files}
    times = {k: tuple(v) for k, v in json.loads((job_dir / "times.json").read_text()).items()}
    return images, times, json.loads((job_dir / "blender.json").read_text())


def frame_for_cycles(T_c2w, poses: dict, light) -> dict:
    """One frame of run_cycles' list: OpenCV camera-to-world, role -> model-to-world (m), (factor, shift)."""
    return {"T_c2w": np.asarray(T_c2w).tolist(), "poses": {k: np.asarray(v).tolist() for k, v in poses.items()},
            "light_factor": light[0], "light_shift": list(light[1])}


def peer_inputs(fr) -> tuple[dict, dict, dict]:
    """(scene description, arrays, intrinsics dict) of FrameRenderer `fr`'s Mitsuba scene for run_cycles."""
    from .cache import cache_root
    from .mitsuba_adapter import build_scene_xml
    xml = build_scene_xml(fr.spec, cache_root())
    desc, arrays = scene_desc(fr.ms, xml, fr.spec.path)
    i = fr.cfg.intr
    return desc, arrays, {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "width": i.width, "height": i.height}


# ----------------------------------------------------------------------------------------- the benchmark
def machine_line() -> str:
    """CPU model, logical cores, OS."""
    from .bench import cpu_model
    return f"{cpu_model()}, {os.cpu_count()} logical cores, {platform.system()} {platform.release()}"


def curve_at(spp: np.ndarray, rmse_rel: np.ndarray, seconds: np.ndarray, target: float) -> tuple[float, float, bool]:
    """(spp, seconds, extrapolated) at which a renderer's measured (spp, RMSE, time) rows reach `target` RMSE:
    render/bench.py's equal_error_spp and plain_seconds; extrapolated when target lies outside the rows' RMSE."""
    from .bench import equal_error_spp, plain_seconds
    n = equal_error_spp(spp, rmse_rel, target)
    outside = not (rmse_rel.min() <= target <= rmse_rel.max())
    return n, plain_seconds(spp, seconds, n), outside


def monotone(rmse_rel: np.ndarray) -> np.ndarray:
    """RMSE made non-increasing in spp (running minimum), so that interpolating spp at an RMSE is well defined when
    a denoised curve flattens out and wobbles."""
    return np.minimum.accumulate(np.asarray(rmse_rel, np.float64))


def side_by_side(path: Path, ref_mi: np.ndarray, ref_cy: np.ndarray) -> None:
    """PNG: Mitsuba's reference | Cycles' reference | |difference| x 4 (sRGB)."""
    import cv2
    from posepoison.core import bop
    from posepoison.core.colour import srgb_u8
    diff = np.abs(ref_mi - ref_cy) * 4.0
    row = np.concatenate([srgb_u8(ref_mi), srgb_u8(ref_cy), srgb_u8(diff)], 1)
    ok, buf = cv2.imencode(".png", row[..., ::-1])
    bop.write_bytes_atomic(path, buf.tobytes())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="render-poison bench-peer", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", nargs="?", default="scenes/ycb_banana.xml", help="scene XML (default %(default)s)")
    p.add_argument("--frames", type=int, default=3, help="train frames (their views and lights) to average over")
    p.add_argument("--size", default="320x240", help="image size WxH (default %(default)s)")
    p.add_argument("--spp", default="1,2,4,8,16,32,64", help="comma-separated samples per pixel to time, both renderers")
    p.add_argument("--ref-spp", type=int, default=1024, help="samples per pixel of each renderer's reference")
    p.add_argument("--clock", default="cpu", choices=("wall", "cpu"),
                   help="time the ratios use: wall, or each process's CPU time (on a shared machine, --threads 1)")
    p.add_argument("--light-tree", default="on", choices=("on", "off"), help="Cycles' light tree (default on)")
    p.add_argument("--cycles-prefilter", default="accurate", choices=("none", "fast", "accurate"),
                   help="how Cycles' OIDN treats its albedo and normal passes (default: Blender's, accurate; "
                        "posepoison's OIDN takes them as they are, noisy, as fast does)")
    p.add_argument("--out", default=None,
                   help="folder for the side-by-side PNG, the references and the JSON of every row (default: a new "
                        "temporary folder)")
    p.add_argument("--variant", default=None, help="Mitsuba variant (default: posepoison's choice)")
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="CPU threads inside one process: Mitsuba's, OIDN's and Cycles' render threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress lines (the tables still print)")
    p.add_argument("-D", dest="defines", action="append", default=[], help="scene parameter name=value")
    return p


def time_posepoison(fr, s, spps, frames: int, denoiser, writer, refs, now) -> list:
    """posepoison's whole frame pipeline (pose, geometry, render [+ albedo/normal pass + OIDN], record, encode and
    write the BOP frame) per spp: [(spp, (wall, CPU) s per frame, relative RMSE against refs)]."""
    from .bench import pose_frame, rmse
    from .sampling import render_seed
    fr.denoiser = denoiser
    rows = []
    for spp in spps:
        fr.ms.spp = spp
        pose_frame(fr, s, 0)
        fr._shade(1)  # kernels for this sample count compiled outside the timings
        secs, errs = [], []
        for i in range(frames):
            t = now()
            T_c2w, T_target = pose_frame(fr, s, i)
            geo = fr._measure(T_c2w, {"target": T_target})
            rgb, _ = fr._shade(render_seed(s.seed, "train", i))
            rec = fr._record("train", False, T_c2w, T_target, None, geo, rgb)
            rec.im_id = i
            writer.write_frame(rec)
            secs.append(now() - t)
            errs.append(rmse(rgb, refs[i]) / float(np.mean(refs[i])))
        rows.append((spp, np.mean(secs, axis=0), float(np.mean(errs))))
    fr.denoiser = None
    return rows


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    if not bpy_available():
        print(missing_bpy_message(), file=sys.stderr)
        return EXIT_BAD_INPUT
    from posepoison.core import bop
    from posepoison.core.camera import parse_size_arg
    from .bench import pose_frame, rmse
    from .dataset_job import Job, RenderSettings
    from .denoise import OidnDenoiser, oidn_version
    from .sampling import render_seed
    from .cli import defines_from_args
    from .scene_spec import SceneError
    say = (lambda *x: None) if a.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    try:
        spps = sorted({int(x) for x in a.spp.split(",") if x.strip()})
        if not spps or spps[0] < 1 or a.ref_spp <= spps[-1] or a.frames < 1:
            raise ValueError(f"--spp needs counts >= 1 below --ref-spp ({a.ref_spp}) and --frames >= 1")
        out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="pp-bench-peer-"))
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out} is a file; give a folder")
        out.mkdir(parents=True, exist_ok=True)
        s = RenderSettings(scene=a.scene, out=str(out / "dataset"), spp=spps[0], size=parse_size_arg(a.size),
                           variant=a.variant, threads=a.threads, defines=defines_from_args(a.defines, a.scene))
        job = Job(s)
        fr = job.renderer
        lights = record_lights(fr.ms)
        desc, arrays, intr = peer_inputs(fr)
    except (SceneError, ValueError, FileNotFoundError) as e:
        print(f"render-poison bench-peer: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    import drjit
    import mitsuba
    ms = fr.ms
    now = lambda: np.array([time.perf_counter(), time.process_time()])  # (wall, CPU) seconds
    try:
        oidn = OidnDenoiser("high", a.threads)
        oidn_v = oidn_version()
    except ValueError:
        oidn, oidn_v = None, "not installed (posepoison's denoised rows skipped; pip install 'posepoison[denoise]')"
    # the frames: first-try views of the train split, their lights recorded for Cycles
    frames, refs_mi = [], []
    ms.spp = a.ref_spp
    t0 = now()
    for i in range(a.frames):
        lights.clear()
        T_c2w, T_target = pose_frame(fr, s, i)
        frames.append(frame_for_cycles(T_c2w, {"target": T_target}, lights[-1]))
        refs_mi.append(ms.render_rgb(render_seed(s.seed, "test_clean", i)))  # samples independent of the timed ones
    t_ref_mi = now() - t0
    say(f"Mitsuba references: {t_ref_mi[0]:.0f} s wall, {t_ref_mi[1]:.0f} s CPU")
    writer = bop.SceneWriter(str(out / "dataset" / "train" / "000000"))
    rows_mi = {"plain": time_posepoison(fr, s, spps, a.frames, None, writer, refs_mi, now)}
    if oidn is not None:
        rows_mi["oidn"] = time_posepoison(fr, s, spps, a.frames, oidn, writer, refs_mi, now)
    say("posepoison timed; Cycles rendering")
    renders = [{"name": f"ref_{i}", "frame": i, "spp": a.ref_spp, "seed": 1_000_003 + i, "denoise": False}
               for i in range(a.frames)]
    for dn in (False, True):
        for spp in spps:
            renders.append({"name": f"warm_{spp}_{int(dn)}", "frame": 0, "spp": spp, "seed": 7, "denoise": dn})
            renders += [{"name": f"{spp}_{int(dn)}_{i}", "frame": i, "spp": spp, "seed": i, "denoise": dn}
                        for i in range(a.frames)]
    try:
        imgs, times, blender = run_cycles(out / "cycles", desc, arrays, intr, frames, renders, a.threads,
                                          a.light_tree == "on", progress=not a.quiet,
                                          prefilter=a.cycles_prefilter.upper())
    except RuntimeError as e:
        print(f"render-poison bench-peer: error: {e}", file=sys.stderr)
        return 1
    refs_cy = [imgs[f"ref_{i}"] for i in range(a.frames)]
    rows_cy = {}
    for dn, name in ((False, "plain"), (True, "oidn")):
        rows_cy[name] = [(spp, np.mean([times[f"{spp}_{int(dn)}_{i}"] for i in range(a.frames)], axis=0),
                          float(np.mean([rmse(imgs[f"{spp}_{int(dn)}_{i}"], refs_cy[i]) / float(np.mean(refs_cy[i]))
                                         for i in range(a.frames)])))
                         for spp in spps]
    # ---- report
    k = 0 if a.clock == "wall" else 1
    W, H = job.intr.size
    print(f"machine: {machine_line()}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"versions: posepoison {_version('posepoison')}, mitsuba {mitsuba.__version__}, drjit {drjit.__version__} "
          f"(variant {job.variant}), Blender/bpy {blender['version']} ({blender['build_hash']}), OIDN {oidn_v} "
          f"(pyoidn) / Cycles' built-in OIDN")
    print(f"scene {a.scene}: {W}x{H}, {a.frames} train views, threads {a.threads}, references {a.ref_spp} spp each "
          f"(independent seeds), Cycles light tree {a.light_tree}, OIDN prefilter {a.cycles_prefilter}, max bounces {cycles_bounces(desc['max_depth'])}; ratios by "
          f"{a.clock} time")
    rel = [rmse(refs_cy[i], refs_mi[i]) / float(np.mean(refs_mi[i])) for i in range(a.frames)]
    means = [float(np.mean(refs_cy[i]) / np.mean(refs_mi[i])) for i in range(a.frames)]
    floor = [rows_mi["plain"][-1][2] * np.sqrt(spps[-1] / a.ref_spp), rows_cy["plain"][-1][2] * np.sqrt(spps[-1] / a.ref_spp)]
    # what the references' own noise does not explain: the renderers' systematic difference
    systematic = float(np.sqrt(max(np.mean(np.square(rel)) - floor[0] ** 2 - floor[1] ** 2, 0.0)))
    print(f"reference match: RMSE(Cycles ref, Mitsuba ref) / mean = {', '.join(f'{x:.4f}' for x in rel)} per frame; "
          f"mean brightness Cycles / Mitsuba = {', '.join(f'{x:.4f}' for x in means)}; each reference's own noise "
          f"about {floor[0]:.4f} (Mitsuba) and {floor[1]:.4f} (Cycles), so {systematic:.4f} is systematic")
    verdict = ("the scenes match to the references' noise" if systematic < 0.01 else
               f"WARNING: the references differ by {100 * systematic:.1f} % beyond their noise: the renderers do not "
               f"see quite the same scene (materials), so read the ratios below with that in mind")
    print(f"  {verdict}; side by side (Mitsuba | Cycles | |diff| x 4): {out / 'references.png'}")
    side_by_side(out / "references.png", np.concatenate(refs_mi, 0), np.concatenate(refs_cy, 0))
    print(f"\n{'renderer':28s} {'spp':>5s} {'wall ms':>9s} {'CPU ms':>9s} {'RMSE/mean':>10s}")
    table = {"posepoison whole pipeline": rows_mi["plain"], "posepoison + OIDN": rows_mi.get("oidn", []),
             "Cycles": rows_cy["plain"], "Cycles + OIDN": rows_cy["oidn"]}
    for name, rows in table.items():
        for spp, t, e in rows:
            print(f"{name:28s} {spp:5d} {t[0] * 1000:9.1f} {t[1] * 1000:9.1f} {e:10.5f}")
    ratios = {}
    pairs = [("plain vs plain", "Cycles", "posepoison whole pipeline"),
             ("OIDN vs OIDN", "Cycles + OIDN", "posepoison + OIDN"),
             ("Cycles+OIDN vs posepoison plain", "Cycles + OIDN", "posepoison whole pipeline"),
             ("Cycles+OIDN vs posepoison+OIDN", "Cycles + OIDN", "posepoison + OIDN")]
    print(f"\ntime ratio Cycles / posepoison at equal RMSE (at each posepoison row's RMSE; * = Cycles' rows "
          f"do not reach it and its time is extrapolated)")
    for label, num, den in pairs:
        if not table[den]:
            continue
        sp_c = np.array([r[0] for r in table[num]], float)
        e_c = monotone([r[2] for r in table[num]])
        t_c = np.array([r[1][k] for r in table[num]])
        cells, inside = [], []
        for spp, t, e in table[den]:
            n, sec, extra = curve_at(sp_c, e_c, t_c, e)
            ratio = sec / t[k]
            cells.append(f"{spp}spp {ratio:.2f}x{'*' if extra else ''}")
            if not extra:
                inside.append(ratio)
        ratios[label] = inside
        summary = f"median {np.median(inside):.2f}x, range {min(inside):.2f}-{max(inside):.2f}x" if inside else "none in range"
        print(f"  {label:33s} {summary}: {'; '.join(cells)}")
    print(f"targets (issue 17): plain >= 8x: median {_med(ratios.get('plain vs plain'))}; Cycles+OIDN >= 4x "
          f"slower than posepoison's best at equal error: median {_med(ratios.get('Cycles+OIDN vs posepoison plain'))}"
          f" (plain), {_med(ratios.get('Cycles+OIDN vs posepoison+OIDN'))} (denoised)")
    bop.write_json_atomic(out / "bench_peer.json", {
        "machine": machine_line(), "blender": blender, "oidn": oidn_v, "clock": a.clock,
        "rows": {n: [[r[0], list(map(float, r[1])), r[2]] for r in rows] for n, rows in table.items()},
        "reference_rmse_rel": rel, "reference_systematic_rel": systematic, "ratios_in_range": ratios})
    return 0


def _med(xs) -> str:
    return f"{np.median(xs):.2f}x" if xs else "n/a"


def _version(name: str) -> str:
    import importlib.metadata as md
    try:
        return md.version(name)
    except md.PackageNotFoundError:
        return "?"


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "cycles":
        sys.exit(cycles_child(Path(sys.argv[2])))
    sys.exit(main(sys.argv[1:]))
