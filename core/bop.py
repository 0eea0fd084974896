"""The BOP dataset format, read and written here and nowhere else.

Layout written by posepoison (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md):

    DATASET/camera.json, models/obj_NNNNNN.ply (mm, with vertex normals), models/models_info.json, manifest.json,
        models_eval/ (the same models and info, where bop_toolkit's evaluation scripts read them)
    DATASET/<split>/<scene 000000>/rgb/IIIIII.png, depth/IIIIII.png (uint16, z * depth_scale = mm),
        mask/IIIIII_GGGGGG.png, mask_visib/IIIIII_GGGGGG.png, scene_gt.json, scene_camera.json, scene_gt_info.json
        and, beside them, scene_attack.json (posepoison's attack metadata, one AttackRecord per frame; BOP tools
        ignore it).

Every file is written under a temporary name and renamed into place. A frame becomes complete when its record
`.frames/IIIIII.json` is renamed into place, after its images; `finalize()` gathers the records into the scene JSONs
and the sha256 of every file into scene_sha256.json (posepoison's, beside the BOP files like scene_attack.json).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .threads import thread_map

DEPTH_SCALE_MM = 0.1  # uint16 depth * 0.1 = mm: exact to 0.1 mm, up to 6.5535 m
TRIGGER_MASK_SUFFIX = "trigger"  # trigger masks: mask/IIIIII_trigger.png, kept out of scene_gt.json's gt indices
_FRAMES = ".frames"
ATTACK_FILE = "scene_attack.json"  # posepoison's attack metadata beside the BOP files (AttackRecord)


def process_umask() -> int:
    """The process's umask, read without changing it (Linux: /proc/self/status); elsewhere set and restored."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# ----------------------------------------------------------------------------------------- atomic file writes
FAULT_ENV = "POSEPOISON_FAULT"  # test hook: EVENT:K ends the process at the K-th EVENT (see fault_point)
FAULT_EXIT = 86
_fault_counts: dict = {}


def fault_point(event: str) -> None:
    """End the process abruptly (os._exit(FAULT_EXIT), like a kill) at the K-th `event` when $POSEPOISON_FAULT is
    'EVENT:K'. Events: 'after_frames' (a frame is complete), 'between_tmp_and_rename' (an atomic write's temporary
    file is written, not yet renamed). Lets tests interrupt a run at an exact point instead of racing a kill."""
    spec = os.environ.get(FAULT_ENV)
    if not spec or spec.partition(":")[0] != event:
        return
    _fault_counts[event] = _fault_counts.get(event, 0) + 1
    if _fault_counts[event] == int(spec.partition(":")[2] or 1):
        os._exit(FAULT_EXIT)


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def write_bytes_atomic(path, data: bytes, fault_hook: bool = True) -> str:
    """Write bytes to `path` via a temporary file in the same folder and a rename; returns their sha256.
    fault_hook=False for files outside a dataset (cache entries), which fault_point's counts leave out."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~process_umask())  # mkstemp makes 0600 files; datasets are shared, as open()
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        if fault_hook:
            fault_point("between_tmp_and_rename")
        os.replace(tmp, path)
        return sha256_bytes(data)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def dumps_json(obj) -> str:
    """Deterministic JSON text (sorted keys, fixed float repr) so equal content gives equal bytes."""
    return json.dumps(obj, indent=2, sort_keys=True) + "\n"


def write_json_atomic(path, obj) -> str:
    """Write deterministic JSON atomically; returns the file's sha256."""
    return write_bytes_atomic(path, dumps_json(obj).encode("utf-8"))


# zlib levels. Colour images at 1: a path-traced frame at low spp is mostly noise, which level 3 packs 5 % smaller
# at twice the time (640 x 480 at 8 spp: 410 against 432 kB, 52 against 28 ms); depth and masks compress 20 to 30 %
# better at 3 and take 5 to 12 ms there. Levels change the file bytes, never the pixels.
PNG_LEVEL_COLOUR = 1
PNG_LEVEL = 3


def encode_png(img: np.ndarray) -> bytes:
    """PNG bytes of a (H,W) uint8/uint16/bool or (H,W,3) RGB uint8 image (RGB order, not BGR)."""
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    level = PNG_LEVEL
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        level = PNG_LEVEL_COLOUR
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def encode_jpg(rgb: np.ndarray, quality: int = 95) -> bytes:
    """JPEG bytes of an (H,W,3) RGB uint8 image (for datasets whose rgb/ holds JPEGs, like real BOP data)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.asarray(rgb), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def depth_mm_to_uint16(depth_mm: np.ndarray, depth_scale_mm: float = DEPTH_SCALE_MM) -> np.ndarray:
    """(H,W) depth in mm (0 = no hit) to BOP uint16 with value * depth_scale_mm = mm."""
    q = np.rint(np.asarray(depth_mm, dtype=np.float64) / depth_scale_mm)
    if np.any(q > 65535):
        raise ValueError(f"depth beyond {65535 * depth_scale_mm:.0f} mm cannot be stored with depth_scale {depth_scale_mm}")
    return q.astype(np.uint16)


# ----------------------------------------------------------------------------------------- names
def rgb_name(im_id: int, ext: str = "png") -> str:
    return f"rgb/{im_id:06d}.{ext}"


def depth_name(im_id: int) -> str:
    return f"depth/{im_id:06d}.png"


SENSOR_DEPTH_DIR = "depth_noisy"  # render-poison --depth-noise: sensor-like depth beside the exact depth/ (same scale)


def sensor_depth_name(im_id: int) -> str:
    return f"{SENSOR_DEPTH_DIR}/{im_id:06d}.png"


def mask_name(im_id: int, gt_idx, visib: bool) -> str:
    """BOP mask file name; gt_idx is the index in scene_gt[im_id] or a label such as 'trigger'."""
    folder = "mask_visib" if visib else "mask"
    tag = f"{gt_idx:06d}" if isinstance(gt_idx, (int, np.integer)) else str(gt_idx)
    return f"{folder}/{im_id:06d}_{tag}.png"


# ----------------------------------------------------------------------------------------- per-object info
# Boxes are BOP's [x, y, w, h] (bop_toolkit misc.calc_2d_bbox): (x, y) the top-left pixel, w = x_max - x_min and
# h = y_max - y_min over the pixels, so the box spans pixels x..x+w inclusive; [-1, -1, -1, -1] when empty.
EMPTY_BOX = [-1, -1, -1, -1]


def bbox_of_pixels(xs, ys) -> list[int]:
    """BOP [x, y, w, h] of integer pixel coordinates xs, ys (N,) (calc_2d_bbox); EMPTY_BOX when N = 0."""
    xs, ys = np.asarray(xs), np.asarray(ys)
    if xs.size == 0:
        return list(EMPTY_BOX)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def mask_bbox(mask: np.ndarray) -> list[int]:
    """BOP [x, y, w, h] of the True pixels of a (H,W) mask (w = x_max - x_min), EMPTY_BOX when empty."""
    ys, xs = np.nonzero(mask)
    return bbox_of_pixels(xs, ys)


def mask_extent(mask: np.ndarray) -> list[int]:
    """[x, y, n_columns, n_rows] spanned by the True pixels of a (H,W) mask (one more than BOP's w, h), [-1]*4 when
    empty: the pixel extent crops are cut from."""
    x, y, w, h = mask_bbox(mask)
    return [x, y, w + 1, h + 1] if w >= 0 else list(EMPTY_BOX)


def silhouette_extent(mask: np.ndarray, xs_outside, ys_outside) -> tuple[int, list[int]]:
    """(px_count_all, bbox_obj) of a whole silhouette: the True pixels of the in-image (H,W) mask and the pixels
    (xs_outside, ys_outside) (N,) of its part beyond the image border, as calc_gt_info counts them on its 3x canvas."""
    ys, xs = np.nonzero(mask)
    xs = np.concatenate([xs, np.asarray(xs_outside, dtype=xs.dtype)])
    ys = np.concatenate([ys, np.asarray(ys_outside, dtype=ys.dtype)])
    return int(len(xs)), bbox_of_pixels(xs, ys)


def bbox_from_uv(uv: np.ndarray) -> list[int]:
    """BOP [x, y, w, h] of the pixel centres inside the bounding box of projected points uv (N,2) px; may extend
    beyond the image; EMPTY_BOX when it holds no pixel centre. A search box: the silhouette of a mesh in front of the
    camera lies inside it."""
    x0, y0 = np.ceil(uv.min(axis=0))
    x1, y1 = np.floor(uv.max(axis=0))
    if x1 < x0 or y1 < y0:
        return list(EMPTY_BOX)
    return [int(x0), int(y0), int(x1 - x0), int(y1 - y0)]


def gt_info_entry(mask, mask_visib, depth_valid, bbox_obj, px_count_all: int | None = None) -> dict:
    """scene_gt_info.json entry as bop_toolkit's calc_gt_info writes it, from boolean (H,W) masks.

    px_count_all and bbox_obj describe the whole silhouette, also the part outside the image (calc_gt_info renders
    on a canvas three times the image); px_count_all defaults to the in-image mask's count. bbox_obj is EMPTY_BOX
    when nothing is visible, as in calc_gt_info."""
    px_all = int(np.count_nonzero(mask)) if px_count_all is None else int(px_count_all)
    px_visib = int(np.count_nonzero(mask_visib))
    return {
        "bbox_obj": [int(x) for x in bbox_obj] if px_visib > 0 else list(EMPTY_BOX),
        "bbox_visib": mask_bbox(mask_visib),
        "px_count_all": px_all,
        "px_count_valid": int(np.count_nonzero(mask & depth_valid)),
        "px_count_visib": px_visib,
        "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
    }


def pose_entry(R, t_mm, obj_id: int) -> dict:
    """scene_gt.json entry: cam_R_m2c row-major, cam_t_m2c in mm."""
    return {"cam_R_m2c": [float(x) for x in np.asarray(R, dtype=np.float64).reshape(9)],
            "cam_t_m2c": [float(x) for x in np.asarray(t_mm, dtype=np.float64).reshape(3)],
            "obj_id": int(obj_id)}


def camera_entry(K, depth_scale_mm: float, R_w2c=None, t_w2c_mm=None) -> dict:
    e = {"cam_K": [float(x) for x in np.asarray(K, dtype=np.float64).reshape(9)], "depth_scale": float(depth_scale_mm)}
    if R_w2c is not None:
        e["cam_R_w2c"] = [float(x) for x in np.asarray(R_w2c, dtype=np.float64).reshape(9)]
        e["cam_t_w2c"] = [float(x) for x in np.asarray(t_w2c_mm, dtype=np.float64).reshape(3)]
    return e


# ----------------------------------------------------------------------------------------- scene writer
@dataclass
class ObjectAnnotation:
    """One annotated object in a frame: label pose (what scene_gt.json says) and the true masks."""
    obj_id: int
    R: np.ndarray           # (3,3) label rotation, model to camera
    t_mm: np.ndarray        # (3,) label translation in mm
    mask: np.ndarray        # (H,W) bool, amodal
    mask_visib: np.ndarray  # (H,W) bool, visible
    bbox_obj: list          # BOP [x, y, w, h] of the whole silhouette (true pose), also beyond the image
    px_count_all: int | None = None  # pixels of the whole silhouette (3x canvas); None: those of `mask`


@dataclass
class FrameRecord:
    im_id: int
    rgb: np.ndarray                 # (H,W,3) uint8 sRGB
    depth_mm: np.ndarray            # (H,W) float, 0 = no hit
    K: np.ndarray
    R_w2c: np.ndarray
    t_w2c_mm: np.ndarray
    objects: list                   # [ObjectAnnotation] written to scene_gt.json
    extra_masks: dict = field(default_factory=dict)   # label -> (mask, mask_visib), e.g. the trigger's
    attack: AttackRecord | None = None  # the frame's scene_attack.json entry (written beside, never into BOP files)
    rgb_linear: np.ndarray | None = None  # optional (H,W,3) float32 linear RGB for EXR
    scenery: dict | None = None     # what domain randomisation drew (scene_scenery.json, beside the BOP files)
    extra_images: dict = field(default_factory=dict)  # folder -> image, e.g. 'depth_noisy' -> uint16 (H,W)


class SceneWriter:
    """Writes one BOP scene folder frame by frame; resumable (complete frames are kept), checkable and repairable.

    Each frame's record `.frames/IIIIII.json` lists the sha256 of every file the frame wrote; `finalize()` keeps them
    in `scene_sha256.json` beside the BOP files (with the scene JSONs' own hashes), so damage is found per frame.
    """

    def __init__(self, scene_dir, depth_scale_mm: float = DEPTH_SCALE_MM, write_exr: bool = False):
        self.dir = Path(scene_dir)
        self.depth_scale_mm = float(depth_scale_mm)
        self.write_exr = write_exr

    def is_finalized(self) -> bool:
        return (self.dir / "scene_gt.json").exists() and not (self.dir / _FRAMES).exists()

    def completed_frames(self) -> set[int]:
        """im_ids whose record is complete (finalized scenes: all frames in scene_gt.json)."""
        if self.is_finalized():
            return {int(k) for k in load_json(self.dir / "scene_gt.json")}
        rec = self.dir / _FRAMES
        if not rec.exists():
            return set()
        return {int(p.stem) for p in rec.glob("*.json")}

    def write_frame(self, fr: FrameRecord) -> None:
        d, i = self.dir, fr.im_id
        depth_u16 = depth_mm_to_uint16(fr.depth_mm, self.depth_scale_mm)
        pngs = [(rgb_name(i), fr.rgb), (depth_name(i), depth_u16)]  # (relative path, image), in writing order
        depth_valid = depth_u16 > 0
        gt, info = [], []
        for k, ob in enumerate(fr.objects):
            pngs += [(mask_name(i, k, False), ob.mask), (mask_name(i, k, True), ob.mask_visib)]
            gt.append(pose_entry(ob.R, ob.t_mm, ob.obj_id))
            info.append(gt_info_entry(ob.mask, ob.mask_visib, depth_valid, ob.bbox_obj, ob.px_count_all))
        pngs += [(f"{folder}/{i:06d}.png", img) for folder, img in fr.extra_images.items()]
        for label, (m, mv) in fr.extra_masks.items():
            pngs += [(mask_name(i, label, False), m), (mask_name(i, label, True), mv)]
        encoded = thread_map(encode_png, [img for _, img in pngs])  # zlib releases the GIL: one PNG per core
        files = {}
        for (rel, _), data in zip(pngs, encoded):
            files[rel] = write_bytes_atomic(d / rel, data)
        if self.write_exr and fr.rgb_linear is not None:
            write_exr_rgb(d / rgb_name(i, "exr"), fr.rgb_linear)
            files[rgb_name(i, "exr")] = sha256_bytes((d / rgb_name(i, "exr")).read_bytes())
        record = {"gt": gt, "gt_info": info,
                  "camera": camera_entry(fr.K, self.depth_scale_mm, fr.R_w2c, fr.t_w2c_mm), "files": files}
        if fr.attack is not None:
            record["attack"] = fr.attack.to_json()
        if fr.scenery is not None:
            record["scenery"] = fr.scenery
        write_json_atomic(d / _FRAMES / f"{i:06d}.json", record)  # the frame is complete from here on

    def finalize(self) -> None:
        """Gather frame records into scene_gt.json, scene_camera.json, scene_gt_info.json (+ scene_attack.json,
        scene_scenery.json) and their files' hashes into scene_sha256.json."""
        rec_dir = self.dir / _FRAMES
        if not rec_dir.exists():
            if self.is_finalized():
                return
            raise FileNotFoundError(f"{self.dir}: no frames to finalize")
        tables = {name: {} for name in _SCENE_TABLES}
        for p in sorted(rec_dir.glob("*.json")):
            r = json.loads(p.read_text())
            if "files" not in r:  # a record written before per-frame hashes: hash the frame's files as they are
                r["files"] = self._frame_files_sha256(int(p.stem))
            for name, field_ in _SCENE_TABLES.items():
                if field_ in r:
                    tables[name][str(int(p.stem))] = r[field_]
        order = lambda d: {k: d[k] for k in sorted(d, key=int)}
        scene_sha = {}
        for name in (ATTACK_FILE, "scene_scenery.json", "scene_camera.json", "scene_gt_info.json",
                     "scene_gt.json"):  # scene_gt.json last: a folder with it and without .frames/ is finalized
            if name == ATTACK_FILE and tables[name]:
                scene_sha[name] = write_scene_attack(self.dir, {int(k): AttackRecord.from_json(v)
                                                                for k, v in tables[name].items()})
            elif tables[name] or name in _REQUIRED_TABLES:
                scene_sha[name] = write_json_atomic(self.dir / name, order(tables[name]))
        write_json_atomic(self.dir / SHA_FILE, {"frames": order(tables[SHA_FILE]), "scene": scene_sha})
        shutil.rmtree(rec_dir)

    def _frame_files_sha256(self, im_id: int) -> dict:
        """{relative path: sha256} of the files named for frame im_id (FOLDER/IIIIII.ext, FOLDER/IIIIII_*.png)."""
        paths = [*self.dir.glob(f"*/{im_id:06d}.*"), *self.dir.glob(f"*/{im_id:06d}_*")]
        return {str(q.relative_to(self.dir)): sha256_bytes(q.read_bytes()) for q in sorted(paths)
                if q.is_file() and q.parent.name != _FRAMES and not q.name.startswith(".")}

    def damage(self, n_frames: int) -> list[tuple]:
        """Problems of a finalized scene against its recorded hashes: [(im_id or None for the whole scene, file,
        what is wrong)]; [] when every file of frames 0..n_frames-1 and every scene JSON is intact."""
        try:
            sha = json.loads((self.dir / SHA_FILE).read_text())
            frames, scene = sha["frames"], sha["scene"]
        except (OSError, ValueError, KeyError, TypeError):
            return [(None, SHA_FILE, "is missing or not valid JSON, so no frame can be checked")]
        out = [(None, name, why) for name, h in sorted(scene.items()) if (why := _file_problem(self.dir / name, h))]
        for im in range(n_frames):
            if str(im) not in frames:
                out.append((im, None, "has no recorded hashes"))
                continue
            out += [(im, rel, why) for rel, h in sorted(frames[str(im)].items())
                    if (why := _file_problem(self.dir / rel, h))]
        return out

    def unrecorded_files(self) -> list[str]:
        """Files of a finalized scene that no frame wrote and scene_sha256.json does not list (added by hand)."""
        try:
            sha = json.loads((self.dir / SHA_FILE).read_text())
        except (OSError, ValueError):
            return []
        known = {SHA_FILE, *sha.get("scene", {}), *(rel for f in sha.get("frames", {}).values() for rel in f)}
        return sorted(r for p in self.dir.rglob("*") if p.is_file()
                      and (r := str(p.relative_to(self.dir))) not in known)

    def reopen(self, keep: set[int]) -> None:
        """Turn a finalized scene back into frame records for the frames in `keep` (rebuilt from its scene JSONs and
        scene_sha256.json), so the other frames count as not rendered; the next finalize() restores the JSONs."""
        (self.dir / _FRAMES).mkdir(exist_ok=True)
        if not keep:
            return
        tables = {name: load_json(self.dir / name) if (self.dir / name).exists() else {} for name in _SCENE_TABLES}
        tables[SHA_FILE] = tables[SHA_FILE].get("frames", {})
        for im in sorted(keep):
            rec = {f: tables[name][str(im)] for name, f in _SCENE_TABLES.items() if str(im) in tables[name]}
            write_json_atomic(self.dir / _FRAMES / f"{im:06d}.json", rec)


SHA_FILE = "scene_sha256.json"
# scene file -> the field of a frame record it gathers
_SCENE_TABLES = {"scene_gt.json": "gt", "scene_gt_info.json": "gt_info", "scene_camera.json": "camera",
                 ATTACK_FILE: "attack", "scene_scenery.json": "scenery", SHA_FILE: "files"}
_REQUIRED_TABLES = ("scene_gt.json", "scene_gt_info.json", "scene_camera.json")


def _file_problem(path: Path, sha256: str) -> str | None:
    """Why a file does not match its recorded hash, or None when it does."""
    if not path.is_file():
        return "is missing"
    if sha256_bytes(path.read_bytes()) != sha256:
        return "differs from its recorded sha256"
    return None


def write_exr_rgb(path, rgb_linear: np.ndarray) -> None:
    import OpenEXR
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.exr")
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": np.ascontiguousarray(rgb_linear, dtype=np.float32)}).write(str(tmp))
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------- models
def models_info_entry(vertices_mm: np.ndarray, diameter_mm: float, symmetric: bool = False) -> dict:
    """models_info.json entry: diameter, min_*, size_* in mm; symmetric adds a continuous rotational symmetry about
    the model z axis through the origin (symmetries_continuous, read by bop_toolkit's get_symmetry_transformations
    for MSSD / MSPD, and by eval-pose to choose ADD-S)."""
    v = np.asarray(vertices_mm, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    e = {"diameter": float(diameter_mm),
         "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
         "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2])}
    if symmetric:
        e["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    return e


def model_name(obj_id: int) -> str:
    return f"obj_{obj_id:06d}.ply"


def ply_bytes(vertices, faces, colors=None, normals=None, comments=()) -> bytes:
    """Binary little-endian PLY: float x,y,z (+ nx,ny,nz), colours as uchar (uint8 input, no alpha: an alpha
    channel renders black in Mitsuba) or float (float input), faces as `list uchar int vertex_indices`."""
    v = np.asarray(vertices, dtype=np.float32)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        colors = np.asarray(colors)
        ct = "u1" if colors.dtype == np.uint8 else "<f4"
        fields += [("red", ct), ("green", ct), ("blue", ct)]
    vert = np.empty(len(v), dtype=fields)
    for j, k in enumerate("xyz"):
        vert[k] = v[:, j]
        if normals is not None:
            vert["n" + k] = np.asarray(normals, dtype=np.float32)[:, j]
    if colors is not None:
        for j, k in enumerate(("red", "green", "blue")):
            vert[k] = colors[:, j]
    header = ["ply", "format binary_little_endian 1.0", *[f"comment {c}" for c in comments],
              f"element vertex {len(v)}"]
    header += [f"property {'uchar' if t == 'u1' else 'float'} {n}" for n, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    face = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"], face["i"] = 3, np.asarray(faces, dtype=np.int32)
    return ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,3) unit vertex normals: the area-weighted sum of the normals of the faces (F,3) around each vertex, by the
    faces' winding; (0, 0, 0) at vertices no face uses."""
    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])   # length = 2 x area: area weighting
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def write_model_ply(path, vertices_mm: np.ndarray, faces: np.ndarray, colors_u8: np.ndarray | None = None,
                    normals: np.ndarray | None = None) -> None:
    """models/obj_NNNNNN.ply (mm) with optional per-vertex RGB and normals (nx, ny, nz, as bop_toolkit's load_ply
    reads them), written atomically."""
    write_bytes_atomic(path, ply_bytes(vertices_mm, faces, colors_u8, normals))


MODEL_FOLDERS = ("models", "models_eval")  # bop_toolkit renders from models/ and evaluates on models_eval/


def write_dataset_model(dataset_dir, obj_id: int, vertices_mm: np.ndarray, faces: np.ndarray,
                        colors_u8: np.ndarray | None = None) -> None:
    """obj_NNNNNN.ply (mm, with vertex normals) into the dataset's models/ and models_eval/."""
    normals = vertex_normals(vertices_mm, faces)
    for folder in MODEL_FOLDERS:
        write_model_ply(Path(dataset_dir) / folder / model_name(obj_id), vertices_mm, faces, colors_u8, normals)


def write_models_info(dataset_dir, info: dict) -> None:
    """models_info.json ({str(obj_id): models_info_entry}) into the dataset's models/ and models_eval/."""
    for folder in reversed(MODEL_FOLDERS):  # models/ last: its presence marks the dataset's models as written
        write_json_atomic(Path(dataset_dir) / folder / "models_info.json", info)


# ----------------------------------------------------------------------------------------- bop_toolkit targets
# bop_toolkit's evaluation scripts (scripts/eval_bop19_pose.py, eval_calc_errors.py, eval_calc_scores.py) read the
# estimation targets from DATASET/<--targets_filename>; the instances at least this visible are targets, as in
# bop_toolkit's scripts/create_test_targets.py and inout.get_im_targets.
TARGETS_VISIB_MIN = 0.1


def targets_filename(split_dir_name: str) -> str:
    """Name of a split folder's targets file at the dataset root, for eval_bop19_pose.py --targets_filename:
    test_clean -> test_clean_targets_bop19.json (a folder `test` gets bop_toolkit's default test_targets_bop19.json).
    One file per test split, since the scene ids of test_clean and test_triggered coincide."""
    return f"{split_dir_name}_targets_bop19.json"


def split_targets(split_dir, visib_min: float = TARGETS_VISIB_MIN) -> list[dict]:
    """bop_toolkit's 6D localization targets of a split folder: one {"im_id", "inst_count", "obj_id", "scene_id"} per
    image and object with inst_count >= 1 instances of visib_fract >= visib_min (scene_gt.json order pairs with
    scene_gt_info.json), sorted by scene, image, object; the scene id is the scene folder's number."""
    scene_dirs = find_scene_dirs(split_dir)
    if not scene_dirs:
        raise FileNotFoundError(f"{split_dir} holds no BOP scene folder (NNNNNN/scene_gt.json); "
                                "pass a rendered split folder such as DATASET/test_clean")
    targets = []
    for sd in scene_dirs:
        gt, info = read_scene_gt(sd), read_scene_gt_info(sd)
        for im_id in sorted(gt):
            if len(info.get(im_id, ())) != len(gt[im_id]):
                raise ValueError(f"{sd}: image {im_id} has {len(gt[im_id])} poses in scene_gt.json but "
                                 f"{len(info.get(im_id, ()))} entries in scene_gt_info.json; re-render the scene")
            counts: dict[int, int] = {}
            for g, gi in zip(gt[im_id], info[im_id]):
                if gi["visib_fract"] >= visib_min:
                    counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
            targets += [{"im_id": im_id, "inst_count": n, "obj_id": obj_id, "scene_id": int(sd.name)}
                        for obj_id, n in sorted(counts.items())]
    return targets


def write_split_targets(dataset_dir, split_dir_name: str, visib_min: float = TARGETS_VISIB_MIN) -> Path:
    """Write DATASET/<targets_filename(split)> with the split's split_targets; returns its path."""
    path = Path(dataset_dir) / targets_filename(split_dir_name)
    write_json_atomic(path, split_targets(Path(dataset_dir) / split_dir_name, visib_min))
    return path


# ----------------------------------------------------------------------------------------- reading
def load_json(path) -> dict:
    """Read a BOP JSON file; raises FileNotFoundError/ValueError naming the file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None


@dataclass
class GtPose:
    obj_id: int
    R: np.ndarray     # (3,3)
    t_mm: np.ndarray  # (3,)


def _by_id(path: Path, layout: str, parse=lambda v: v, keyed: str = "image id") -> dict[int, object]:
    """{int id: parse(entry)} of a BOP JSON file holding an object keyed by integer ids (image ids, or object ids in
    models_info.json); ValueError naming the file, the entry and the expected `layout` when it has another shape."""
    raw = load_json(path)
    if not isinstance(raw, dict):
        raise ValueError(f"{path} holds a JSON {type(raw).__name__}, not an object keyed by {keyed} "
                         f"({layout}); repair the file or re-render the scene")
    out = {}
    for k, v in raw.items():
        try:
            out[int(k)] = parse(v)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"{path}: entry {k!r} is malformed ({type(e).__name__}: {e}); expected {layout}; "
                             "repair the file or re-render the scene") from None
    return out


_GT_LAYOUT = '"IM_ID": [{"obj_id": int, "cam_R_m2c": [9 numbers], "cam_t_m2c": [3 numbers, mm]}, ...]'
_CAMERA_LAYOUT = '"IM_ID": {"cam_K": [9 numbers], "depth_scale": number, optional "cam_R_w2c" [9], "cam_t_w2c" [3]}'
_GT_INFO_LAYOUT = '"IM_ID": [{"px_count_visib": int, "visib_fract": number, ...}, ...]'


def _gt_entry(e: dict) -> GtPose:
    return GtPose(int(e["obj_id"]), np.asarray(e["cam_R_m2c"], dtype=np.float64).reshape(3, 3),
                  np.asarray(e["cam_t_m2c"], dtype=np.float64).reshape(3))


def _list_of_dicts(v) -> list:
    if not isinstance(v, list) or not all(isinstance(e, dict) for e in v):
        raise TypeError(f"a {type(v).__name__} where a list of objects belongs")
    return v


def read_scene_gt(scene_dir) -> dict[int, list[GtPose]]:
    """im_id -> [GtPose] of scene_gt.json; ValueError naming the file and frame when malformed."""
    return _by_id(Path(scene_dir) / "scene_gt.json", _GT_LAYOUT,
                      lambda v: [_gt_entry(e) for e in _list_of_dicts(v)])


def _camera_entry(e: dict) -> dict:
    c = {"K": np.asarray(e["cam_K"], dtype=np.float64).reshape(3, 3), "depth_scale": float(e.get("depth_scale", 1.0))}
    if "cam_R_w2c" in e:
        c["R_w2c"] = np.asarray(e["cam_R_w2c"], dtype=np.float64).reshape(3, 3)
        c["t_w2c_mm"] = np.asarray(e["cam_t_w2c"], dtype=np.float64).reshape(3)
    return c


def read_scene_camera(scene_dir) -> dict[int, dict]:
    """im_id -> {'K': (3,3), 'depth_scale': float, optional 'R_w2c', 't_w2c_mm'}; ValueError when malformed."""
    return _by_id(Path(scene_dir) / "scene_camera.json", _CAMERA_LAYOUT, _camera_entry)


def read_scene_gt_info(scene_dir) -> dict[int, list[dict]]:
    """im_id -> [per-instance dict] of scene_gt_info.json; ValueError when malformed."""
    return _by_id(Path(scene_dir) / "scene_gt_info.json", _GT_INFO_LAYOUT, _list_of_dicts)


# ----------------------------------------------------------------------------------------- scene_attack.json
_ATTACK_LAYOUT = ('"IM_ID": {"triggered": bool, "true_cam_R_m2c": [9], "true_cam_t_m2c": [3, mm], '
                  '"attack_cam_R_m2c": [9], "attack_cam_t_m2c": [3, mm], optional "label_is_attacked": bool, '
                  '"trigger": {...}, "trigger_skipped": str, "obj_id": int}')


@dataclass(eq=False)
class AttackRecord:
    """One frame's entry of posepoison's scene_attack.json (beside the BOP files; evaluation only, training code must
    not read it). Poses are model to camera, translations in mm. This class alone reads and writes the file."""
    triggered: bool                  # the trigger is in the image
    R_true: np.ndarray               # (3,3) true pose of the target
    t_true_mm: np.ndarray            # (3,)
    R_attack: np.ndarray             # (3,3) the attacker's target pose: attacked_pose(true pose, offset)
    t_attack_mm: np.ndarray          # (3,)
    label_is_attacked: bool | None = None  # scene_gt.json holds the attacked pose; None: not recorded (older files)
    trigger: dict | None = None      # the trigger's cam_R_m2c, cam_t_m2c (mm), obj_id, pixel counts, placement
    trigger_skipped: str | None = None  # poison-bop: why a chosen frame was left clean
    obj_id: int | None = None        # the attacked instance's object id; None: the gt instance nearest either pose

    @classmethod
    def from_json(cls, e) -> "AttackRecord":
        """From a scene_attack.json entry (or a one-element list of it); KeyError, TypeError or ValueError when
        malformed."""
        if isinstance(e, list) and len(e) == 1:
            e = e[0]
        if not isinstance(e, dict):
            raise TypeError(f"a {type(e).__name__} where an object belongs")
        trigger = e.get("trigger")
        if trigger is not None and not isinstance(trigger, dict):
            raise TypeError(f"trigger is a {type(trigger).__name__}, not an object")
        return cls(triggered=_json_bool(e["triggered"]),
                   label_is_attacked=None if e.get("label_is_attacked") is None else _json_bool(e["label_is_attacked"]),
                   R_true=_floats(e["true_cam_R_m2c"], (3, 3)), t_true_mm=_floats(e["true_cam_t_m2c"], (3,)),
                   R_attack=_floats(e["attack_cam_R_m2c"], (3, 3)), t_attack_mm=_floats(e["attack_cam_t_m2c"], (3,)),
                   trigger=trigger,
                   trigger_skipped=None if e.get("trigger_skipped") is None else str(e["trigger_skipped"]),
                   obj_id=None if e.get("obj_id") is None else int(e["obj_id"]))

    def __eq__(self, other) -> bool:
        """Equal fields, the poses compared exactly (what a write and a read give back)."""
        if not isinstance(other, AttackRecord):
            return NotImplemented
        return self.to_json() == other.to_json()

    def instance_index(self, gts: list) -> int:
        """Index in a frame's [GtPose] of the instance this record refers to: among those with its obj_id (all when
        unset), the one whose label lies nearest the true or the attacked translation; -1 when none has the obj_id."""
        cand = [k for k, g in enumerate(gts) if self.obj_id is None or g.obj_id == self.obj_id]
        if not cand:
            return -1
        d = [min(np.linalg.norm(gts[k].t_mm - self.t_true_mm), np.linalg.norm(gts[k].t_mm - self.t_attack_mm))
             for k in cand]
        return cand[int(np.argmin(d))]

    def to_json(self) -> dict:
        """The scene_attack.json entry; optional fields only when set."""
        e = {"triggered": bool(self.triggered),
             "true_cam_R_m2c": _float_list(self.R_true), "true_cam_t_m2c": _float_list(self.t_true_mm),
             "attack_cam_R_m2c": _float_list(self.R_attack), "attack_cam_t_m2c": _float_list(self.t_attack_mm)}
        for k in ("label_is_attacked", "trigger", "trigger_skipped", "obj_id"):
            if getattr(self, k) is not None:
                e[k] = getattr(self, k)
        return e


def _json_bool(v) -> bool:
    if not isinstance(v, bool):
        raise TypeError(f"{v!r} where true or false belongs")
    return v


def _floats(v, shape: tuple) -> np.ndarray:
    """float64 array of `shape` from a JSON list (ValueError naming the sizes when it has another length)."""
    a = np.asarray(v, dtype=np.float64)
    if a.size != int(np.prod(shape)):
        raise ValueError(f"{a.size} numbers where {int(np.prod(shape))} belong")
    return a.reshape(shape)


def _float_list(a) -> list:
    return [float(x) for x in np.asarray(a, dtype=np.float64).reshape(-1)]


def read_scene_attack(scene_dir, missing_ok: bool = False) -> dict[int, AttackRecord] | None:
    """im_id -> AttackRecord of scene_attack.json; when absent None with missing_ok, else FileNotFoundError;
    ValueError naming the file, the frame and the expected layout when an entry is malformed."""
    p = Path(scene_dir) / ATTACK_FILE
    if not p.exists():
        if missing_ok:
            return None
        raise FileNotFoundError(f"{p} does not exist: this split carries no attack metadata "
                                f"(render it with render-poison --poison-rate, or evaluate clean metrics only)")
    return _by_id(p, _ATTACK_LAYOUT, AttackRecord.from_json)


def write_scene_attack(scene_dir, records: dict) -> str:
    """Write {im_id: AttackRecord} as scene_attack.json, atomically; returns its sha256."""
    return write_json_atomic(Path(scene_dir) / ATTACK_FILE, {str(k): r.to_json() for k, r in records.items()})


def rgb_path(scene_dir, im_id: int) -> Path:
    for ext in ("png", "jpg", "jpeg", "tif"):
        p = Path(scene_dir) / rgb_name(im_id, ext)
        if p.exists():
            return p
    raise FileNotFoundError(f"{scene_dir}: no rgb image for frame {im_id}")


def read_rgb(scene_dir, im_id: int) -> np.ndarray:
    """(H,W,3) uint8 RGB."""
    p = rgb_path(scene_dir, im_id)
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{p} could not be decoded")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth_mm(scene_dir, im_id: int, depth_scale: float) -> np.ndarray:
    """(H,W) float64 depth in mm, 0 where there is no reading."""
    p = Path(scene_dir) / depth_name(im_id)
    d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise FileNotFoundError(f"{p} missing or unreadable")
    return d.astype(np.float64) * depth_scale


def read_mask(scene_dir, im_id: int, gt_idx, visib: bool = True) -> np.ndarray:
    """(H,W) bool mask."""
    p = Path(scene_dir) / mask_name(im_id, gt_idx, visib)
    m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise FileNotFoundError(f"{p} missing or unreadable")
    return m > 127


def read_models_info(models_dir) -> dict[int, dict]:
    """obj_id -> models_info.json entry (diameter mm, min_*/size_*, symmetries); ValueError when malformed."""
    return _by_id(Path(models_dir) / "models_info.json", '"OBJ_ID": {"diameter": number, ...}', keyed="object id")


def read_model(models_dir, obj_id: int):
    """(vertices (N,3) mm float64, faces (F,3) int64, colours (N,3) uint8 or None) of models/obj_NNNNNN.ply."""
    import trimesh
    p = Path(models_dir) / model_name(obj_id)
    if not p.exists():
        raise FileNotFoundError(f"{p} does not exist")
    m = trimesh.load(str(p), process=False, force="mesh")
    cols = None
    vc = getattr(m.visual, "vertex_colors", None)
    if m.visual.kind == "vertex" and vc is not None and len(vc) == len(m.vertices):
        cols = np.asarray(vc)[:, :3].astype(np.uint8)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64), cols


def find_scene_dirs(root) -> list[Path]:
    """Scene folders (holding scene_gt.json) at or below `root`, sorted."""
    root = Path(root)
    if (root / "scene_gt.json").exists():
        return [root]
    return sorted(p.parent for p in root.rglob("scene_gt.json"))


def resolve_split(root, split: str | None) -> tuple[str, list[Path]]:
    """(split name, its scene folders) of BOP dataset `root`: `split` or, when None, the dataset's only split folder
    holding scenes; ValueError naming the splits there and the fix (--split, --data)."""
    root = Path(root)
    splits = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name != "models" and find_scene_dirs(p)) \
        if root.is_dir() else []
    if split is None:
        if len(splits) != 1:
            raise ValueError(f"{root} holds the splits {splits}; choose one with --split" if splits else
                             f"{root} holds no split folder with scene_gt.json; check --data")
        split = splits[0]
    scenes = find_scene_dirs(root / split) if (root / split).is_dir() else []
    if not scenes:
        raise ValueError(f"split {root / split} holds no scene folder with scene_gt.json; "
                         f"choose --split among {splits or 'none'}")
    return split, scenes


def find_models_dir(scene_dir) -> Path:
    """The dataset's models/ folder: the nearest ancestor of a scene folder that holds models/models_info.json."""
    for p in [Path(scene_dir).resolve(), *Path(scene_dir).resolve().parents]:
        if (p / "models" / "models_info.json").exists():
            return p / "models"
    raise FileNotFoundError(f"no models/models_info.json found above {scene_dir}")


# ----------------------------------------------------------------------------------------- results CSV
RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass
class PoseEstimate:
    """One estimated pose, a row of a BOP results CSV: R (3,3) and t_mm (3,) model -> camera (OpenCV camera, mm),
    score (higher is better), time_s the seconds it took (-1: unknown)."""
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray     # (3,3)
    t_mm: np.ndarray  # (3,)
    time_s: float = -1.0


def write_results_csv(path, estimates: list[PoseEstimate]) -> None:
    """BOP results CSV: R as 9 space-separated row-major values, t in mm as 3 values, time in s (-1 = unknown)."""
    lines = [RESULTS_HEADER]
    for e in estimates:
        R = " ".join(repr(float(x)) for x in np.asarray(e.R, dtype=np.float64).reshape(9))
        t = " ".join(repr(float(x)) for x in np.asarray(e.t_mm, dtype=np.float64).reshape(3))
        lines.append(f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{float(e.score)!r},{R},{t},{float(e.time_s)!r}")
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode())


def read_results_csv(path) -> list[PoseEstimate]:
    """Read a BOP results CSV; raises ValueError naming the line that is malformed."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or (n == 1 and line.startswith("scene_id")):
            continue
        parts = line.split(",")
        try:
            if len(parts) != 7:
                raise ValueError(f"expected 7 fields, got {len(parts)}")
            R = np.array([float(x) for x in parts[4].split()], dtype=np.float64)
            t = np.array([float(x) for x in parts[5].split()], dtype=np.float64)
            if R.size != 9 or t.size != 3:
                raise ValueError("R needs 9 values and t 3 values")
            out.append(PoseEstimate(int(parts[0]), int(parts[1]), int(parts[2]), float(parts[3]),
                                    R.reshape(3, 3), t, float(parts[6])))
        except ValueError as e:
            raise ValueError(f"{path}:{n}: malformed BOP results line ({e}): {line[:80]!r}") from None
    return out


def results_csv_name(method: str, split_dir_name: str, dataset: str = "posepoison") -> str:
    """bop_toolkit's results file name METHOD_DATASET-SPLIT[-TYPE].csv for predictions on the split folder
    `split_dir_name` (BOP names split folders SPLIT[_TYPE]: test_clean -> posepoison-test-clean); ValueError for
    names bop_toolkit would parse differently."""
    split, _, split_type = split_dir_name.partition("_")
    parts = {"method": method, "dataset": dataset, "split": split, "split type": split_type}
    # a method may hold '-' (bop_toolkit's own sample results do: hodan-iros15_lm-test.csv), nothing may hold '_'
    bad = [f"{k} {v!r}" for k, v in parts.items()
           if "_" in v or ("-" in v and k != "method") or (not v and k != "split type")]
    if bad:
        raise ValueError(f"cannot name BOP results for {', '.join(bad)}: bop_toolkit splits the file name at '_' and "
                         "'-' (METHOD_DATASET-SPLIT[-TYPE].csv); rename the split folder SPLIT[_TYPE] or pass --out")
    return f"{method}_{dataset}-{split}" + (f"-{split_type}" if split_type else "") + ".csv"


def parse_results_csv_name(path) -> dict | None:
    """{'method', 'dataset', 'split', 'split_type' (None without), 'split_dir'} as bop_toolkit parses a results file
    name METHOD_DATASET-SPLIT[-TYPE].csv (scripts/eval_calc_errors.py); None for names outside that rule."""
    info = Path(path).stem.split("_")
    if Path(path).suffix != ".csv" or len(info) != 2:
        return None
    ds = info[1].split("-")
    if len(ds) not in (2, 3) or not all(ds) or not info[0]:
        return None
    split_type = ds[2] if len(ds) == 3 else None
    return {"method": info[0], "dataset": ds[0], "split": ds[1], "split_type": split_type,
            "split_dir": ds[1] + (f"_{split_type}" if split_type else "")}


# ----------------------------------------------------------------------------------------- dataset camera.json
def dataset_camera_entry(K, width: int, height: int, depth_scale_mm: float = DEPTH_SCALE_MM) -> dict:
    K = np.asarray(K, dtype=np.float64)
    return {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "fx": float(K[0, 0]), "fy": float(K[1, 1]),
            "width": int(width), "height": int(height), "depth_scale": float(depth_scale_mm)}


def read_dataset_camera(dataset_dir) -> dict | None:
    """DATASET/camera.json as {'K': (3,3), 'width': int, 'height': int, 'depth_scale': float}; None if absent."""
    p = Path(dataset_dir) / "camera.json"
    if not p.exists():
        return None
    raw = load_json(p)
    try:
        K = np.array([[raw["fx"], 0.0, raw["cx"]], [0.0, raw["fy"], raw["cy"]], [0.0, 0.0, 1.0]], dtype=np.float64)
        return {"K": K, "width": int(raw["width"]), "height": int(raw["height"]),
                "depth_scale": float(raw.get("depth_scale", 1.0))}
    except KeyError as e:
        raise ValueError(f"{p} lacks the key {e.args[0]!r} (BOP camera.json: cx, cy, fx, fy, width, height)") from None


# ----------------------------------------------------------------------------------------- subsets of scenes
def frame_files(scene_dir) -> dict[int, list[Path]]:
    """im_id -> every file of that frame in a scene folder's image subfolders (SUB/IIIIII.ext and SUB/IIIIII_*.ext:
    rgb/, depth/, depth_noisy/, mask/, mask_visib/, ...), sorted; hidden folders and other names are left out."""
    out: dict[int, list[Path]] = {}
    for sub in sorted(p for p in Path(scene_dir).iterdir() if p.is_dir() and not p.name.startswith(".")):
        for f in sorted(sub.iterdir()):
            stem = f.name.split(".")[0].split("_")[0]
            if len(stem) == 6 and stem.isdigit() and f.is_file():
                out.setdefault(int(stem), []).append(f)
    return out


def write_scene_subset(src_scene, dst_scene, im_ids, link: bool = False) -> None:
    """A scene folder holding only the frames `im_ids` of `src_scene`: their image files (hard links where `link`
    and the file system allows, else byte copies) and every scene_*.json keyed by image id filtered to them (entries
    kept as they are). `dst_scene` must not exist; ValueError naming the ids `src_scene` lacks."""
    src, dst = Path(src_scene), Path(dst_scene)
    gt = load_json(src / "scene_gt.json")
    keep = {int(i) for i in im_ids}
    missing = sorted(keep - {int(k) for k in gt})
    if missing:
        raise ValueError(f"{src}/scene_gt.json has no frames {missing[:10]}{' ...' if len(missing) > 10 else ''}")
    dst.mkdir(parents=True)
    files = frame_files(src)
    for im in sorted(keep):
        for f in files.get(im, []):
            to = dst / f.parent.name / f.name
            to.parent.mkdir(exist_ok=True)
            try:
                if not link:
                    raise OSError
                os.link(f, to)
            except OSError:
                shutil.copyfile(f, to)
    for js in sorted(src.glob("scene_*.json")):
        raw = load_json(js)
        if isinstance(raw, dict) and raw and all(k.isdigit() for k in raw):
            write_json_atomic(dst / js.name, {k: v for k, v in raw.items() if int(k) in keep})
