"""Domain randomisation settings and per-frame draws (pure numpy, no mitsuba): scenery textures and materials,
distractor objects on the table, environment maps and random area lights.

All draws for frame i come from the frame's own 'scenery' Generator, separate from the camera/target stream, so
turning randomisation on changes the scenery and nothing else.
"""
from __future__ import annotations

from dataclasses import dataclass, asdict
from pathlib import Path

import numpy as np

from .clutter import BUILTIN, builtin_dir
from posepoison.core.pose import make_T, rot_x, rot_z
from .textures import KINDS, files_below, list_images, load_texture, procedural_texture

MESH_SUFFIXES = (".obj", ".ply", ".gltf", ".glb", ".stl")
RANDOMISED_SCENERY_PREFIXES = ("table", "wall", "background", "floor")
TEX_SIZE = 256
DISTRACTOR_RADIUS_M = 0.3
ENV_SIZE = (64, 128)  # (H, W) equirectangular


@dataclass(frozen=True)
class RandomizationConfig:
    textures: bool = False                 # random table/wall textures and roughness/specular
    texture_dir: str | None = None         # user images beside the procedural set
    texture_kinds: tuple = KINDS
    distractor_dir: str | None = None      # folder of meshes (searched recursively), or 'builtin' (render/clutter.py)
    distractors: tuple = (0, 0)            # (min, max) count per frame
    annotate_distractors: bool = False     # write them into scene_gt.json with their own obj_id and models/
    distractor_radius_m: float = DISTRACTOR_RADIUS_M  # distractor centres lie within this of the target's (m)
    envmap: str | None = None              # None, 'sky', 'studio', or a path to an HDR/EXR image
    env_intensity: tuple = (0.5, 1.5)
    area_lights: tuple = (0, 0)            # (min, max) extra random area lights
    light_temperature_k: tuple = (2700.0, 7500.0)
    jitter_object_colors: bool = False     # multiply target/trigger colours by a small random tint
    physics: bool = False                  # drop the table objects and let them settle in pybullet (render/physics.py)

    @property
    def enabled(self) -> bool:
        return bool(self.textures or self.distractors[1] > 0 or self.envmap or self.area_lights[1] > 0
                    or self.jitter_object_colors or self.physics)

    def to_dict(self):
        return asdict(self)

    def validate(self):
        for name in ("distractors", "area_lights"):
            lo, hi = getattr(self, name)
            if lo < 0 or hi < lo:
                raise ValueError(f"{name} range must be 0 <= min <= max, got {lo}..{hi}")
        if not 0.0 < self.distractor_radius_m <= 5.0:
            raise ValueError(f"--distractor-radius-m must be in (0, 5] m, got {self.distractor_radius_m}")
        if self.distractors[1] > 0 and not self.distractor_dir:
            raise ValueError("distractors need a folder of meshes: pass --distractor-dir DIR (or builtin)")
        if self.distractors[1] > 0 and self.distractor_dir == BUILTIN:
            try:
                builtin_dir()
            except OSError as e:
                raise ValueError(str(e)) from None
        if self.texture_dir:
            list_images(self.texture_dir)
        if self.physics:
            from .physics import _require
            _require()
        if self.envmap not in (None, "sky", "studio") and not Path(self.envmap).exists():
            raise FileNotFoundError(f"environment map {self.envmap} does not exist (or use 'sky' / 'studio')")


def find_meshes(folder, exclude=()) -> list[Path]:
    """Mesh files under folder (sorted, recursively), minus the files in `exclude` (the target's and trigger's).

    The folder 'builtin' is the project's own set, written on first use (render/clutter.py); a folder of that name
    is reached as ./builtin."""
    folder = builtin_dir() if str(folder) == BUILTIN else Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"distractor folder {folder} does not exist")
    skip = {Path(e).resolve() for e in exclude}
    out = [p for p in sorted(files_below(folder)) if p.suffix.lower() in MESH_SUFFIXES and p.resolve() not in skip]
    if not out:
        raise ValueError(f"distractor folder {folder} holds no meshes ({', '.join(MESH_SUFFIXES)}) besides the target/trigger")
    return out


def guess_unit_scale(vertices: np.ndarray) -> float:
    """Mesh unit in metres from its size: a bounding-box diagonal above 5 units means millimetres."""
    diag = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    return 0.001 if diag > 5.0 else 1.0


# ----------------------------------------------------------------------------------------- per-frame draws
def draw_scenery_material(rng, cfg: RandomizationConfig, user_images: list) -> dict:
    """{'texture': (S,S,3) linear RGB, 'roughness': float, 'specular': float, 'source': str}."""
    n_user = len(user_images)
    k = int(rng.integers(0, len(cfg.texture_kinds) + n_user))
    if k < n_user:
        tex, src = load_texture(user_images[k], TEX_SIZE), str(user_images[k])
    else:
        kind = cfg.texture_kinds[k - n_user]
        tex, src = procedural_texture(rng, kind, TEX_SIZE), kind
    return {"texture": tex, "roughness": float(rng.uniform(0.15, 0.9)), "specular": float(rng.uniform(0.1, 0.7)),
            "source": src}


def blackbody_rgb(temperature_k: float) -> np.ndarray:
    """Approximate linear RGB of a blackbody, normalised to max 1 (Tanner Helland's fit, in sRGB, then decoded)."""
    t = temperature_k / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    c = np.clip(np.array([r, g, b]) / 255.0, 0, 1)
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return lin / lin.max()


def draw_area_lights(rng, cfg: RandomizationConfig, center_w: np.ndarray, n_slots: int) -> list:
    """Per slot: None (off) or {'to_world': (4,4) rectangle pose facing center_w, 'radiance': (3,)}."""
    n = int(rng.integers(cfg.area_lights[0], cfg.area_lights[1] + 1))
    out = []
    for k in range(n_slots):
        if k >= n:
            out.append(None)
            continue
        dist = rng.uniform(0.8, 1.8)
        elev = np.radians(rng.uniform(25, 80))
        az = rng.uniform(0, 2 * np.pi)
        pos = center_w + dist * np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
        z = center_w - pos
        z /= np.linalg.norm(z)  # Mitsuba's rectangle emits along its +z: point it at the scene
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        half = rng.uniform(0.05, 0.3)
        T = make_T(np.stack([x, y, z], 1) @ np.diag([half, half, 1.0]), pos)
        power = rng.uniform(4.0, 20.0) * (0.15 / half) ** 2 * (dist / 1.2) ** 2 * 0.25
        out.append({"to_world": T, "radiance": power * blackbody_rgb(rng.uniform(*cfg.light_temperature_k))})
    return out


def procedural_envmap(rng, kind: str) -> np.ndarray:
    """(H,W,3) float32 linear equirectangular map; row 0 is up. 'sky': gradient, haze and a sun; 'studio': soft boxes."""
    H, W = ENV_SIZE
    theta = (np.arange(H) + 0.5) / H * np.pi            # 0 = up
    phi = (np.arange(W) + 0.5) / W * 2 * np.pi
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    up = np.cos(th)[..., None]
    if kind == "sky":
        zenith = np.array([0.25, 0.45, 0.9]) * rng.uniform(0.6, 1.2)
        horizon = np.array([0.85, 0.85, 0.9]) * rng.uniform(0.6, 1.2)
        ground = np.array([0.25, 0.22, 0.2]) * rng.uniform(0.5, 1.0)
        sky = np.where(up > 0, horizon + (zenith - horizon) * np.sqrt(np.clip(up, 0, 1)), ground)
        sth, sph = np.radians(rng.uniform(20, 70)), rng.uniform(0, 2 * np.pi)
        cosang = np.cos(th) * np.cos(sth) + np.sin(th) * np.sin(sth) * np.cos(ph - sph)
        sun = np.exp((cosang - 1) / 0.002)[..., None] * 60.0 * np.array([1.0, 0.95, 0.85])
        return (sky + sun).astype(np.float32)
    if kind == "studio":
        env = np.full((H, W, 3), 0.05)
        for _ in range(int(rng.integers(2, 5))):
            bt, bp = np.radians(rng.uniform(20, 80)), rng.uniform(0, 2 * np.pi)
            cosang = np.cos(th) * np.cos(bt) + np.sin(th) * np.sin(bt) * np.cos(ph - bp)
            env += (cosang > np.cos(np.radians(rng.uniform(8, 20))))[..., None] * rng.uniform(2, 8)
        return env.astype(np.float32)
    raise ValueError(f"unknown procedural environment {kind!r}; use 'sky', 'studio' or an image path")


def envmap_to_world(yaw_rad: float) -> np.ndarray:
    """Mitsuba's envmap has +y up; ours is z up: turn y onto z, then spin about z."""
    return make_T(rot_z(yaw_rad) @ rot_x(np.pi / 2), np.zeros(3))


def draw_env_pose(rng, cfg: RandomizationConfig) -> tuple[float, np.ndarray]:
    """(intensity scale, to_world (4,4) rotation about z) of the environment map for this frame."""
    return float(rng.uniform(*cfg.env_intensity)), envmap_to_world(rng.uniform(0, 2 * np.pi))


def build_env_image(cfg: RandomizationConfig, seed: int):
    """The environment map loaded once per run: the user's file path, or a procedural map drawn from the seed."""
    if cfg.envmap in ("sky", "studio"):
        return procedural_envmap(np.random.default_rng(np.random.SeedSequence([int(seed), 0xE4F])), cfg.envmap)
    return cfg.envmap


def place_distractors(rng, n_slots: int, count_range: tuple, stable: list, vertices: list,
                      occupied: list, center_xy, radius_m: float, z_plane: float, max_tries: int = 30):
    """Rest distractors on the table without overlapping each other or `occupied` circles [(xy, r)].

    Returns a list over slots of (4,4) model-to-world or None (unused), and the updated occupied list.
    """
    from posepoison.core.pose import rest_on_plane
    n = int(rng.integers(count_range[0], count_range[1] + 1))
    order = rng.permutation(n_slots)[:n]
    poses = [None] * n_slots
    occ = list(occupied)
    for k in order:
        Rs, ps = stable[k]
        for _ in range(max_tries):
            R = rot_z(rng.uniform(0, 2 * np.pi)) @ Rs[rng.choice(len(Rs), p=ps)]
            v = vertices[k] @ R.T
            c = (v.min(0) + v.max(0)) / 2
            r = float(np.linalg.norm((v - c)[:, :2], axis=1).max())
            rr = radius_m * np.sqrt(rng.uniform())
            phi = rng.uniform(0, 2 * np.pi)
            xy = np.asarray(center_xy) + rr * np.array([np.cos(phi), np.sin(phi)])
            if all(np.linalg.norm(xy - o_xy) > r + o_r + 0.005 for o_xy, o_r in occ):
                poses[k] = rest_on_plane(R, vertices[k], xy, z_plane)
                occ.append((xy, r))
                break
    return poses, occ
