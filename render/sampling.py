"""Per-frame random scene parameters (camera, target pose, lights), pure numpy, no mitsuba.

Frame i of split s is fully determined by (seed, s, i): each draws from its own Generator made by `frame_rng`,
with separate streams for the scene and for the trigger, so poisoning a frame never changes another frame and an
unpoisoned frame is the same whatever the poison rate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, asdict

import numpy as np

from posepoison.core.pose import look_at_cv, make_T, rest_on_plane, rot_z

SPLIT_CODES = {"train": 0, "test_clean": 1, "test_triggered": 2}
STREAMS = {"scene": 0, "trigger": 1, "render": 2, "scenery": 3, "sensor": 4, "trigger_brightness": 5}
SAMPLERS = ("multijitter", "stratified", "independent", "ldsampler", "orthogonal")  # Mitsuba 3's, by plugin name


def frame_rng(seed: int, split: str, index: int, stream: str) -> np.random.Generator:
    """Independent Generator for one frame and one purpose."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), SPLIT_CODES[split], int(index), STREAMS[stream]]))


def render_seed(seed: int, split: str, index: int) -> int:
    """uint32 seed for Mitsuba's sampler for one frame."""
    return int(frame_rng(seed, split, index, "render").integers(0, 2**32 - 1))


def effective_spp(sampler: str, spp_requested: int) -> int:
    """Samples per pixel a Mitsuba 3 sampler really takes when asked for `spp_requested` (its set_sample_count).

    Each rounds up to the smallest pattern it can stratify: multijitter an r x ceil(n / r) grid with r = floor(sqrt n),
    stratified a square, ldsampler a square of a power of two (at least 4), orthogonal the square of a prime
    (its default strength 2); independent takes n as asked."""
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {sampler!r}; choose one of {', '.join(SAMPLERS)}")
    n = int(spp_requested)
    if n < 1:
        raise ValueError(f"spp must be at least 1, got {spp_requested}")
    if sampler == "multijitter":
        r = math.isqrt(n)
        return r * -(-n // r)
    if sampler == "stratified":
        return (math.isqrt(n - 1) + 1) ** 2
    if sampler == "ldsampler":
        r = 2
        while r * r < n:
            r *= 2
        return r * r
    if sampler == "orthogonal":
        p = max(2, math.isqrt(n - 1) + 1)
        while any(p % d == 0 for d in range(2, math.isqrt(p) + 1)):
            p += 1
        return p * p
    return n


@dataclass(frozen=True)
class ViewConfig:
    """Camera view shell around the target, in metres and degrees."""
    distance_m: tuple = (0.5, 0.9)
    elevation_deg: tuple = (15.0, 65.0)
    azimuth_deg: tuple = (0.0, 360.0)
    inplane_deg: tuple = (-15.0, 15.0)
    lookat_jitter_m: float = 0.03

    def validate(self) -> None:
        for name, (lo, hi) in (("distance-m", self.distance_m), ("elevation-deg", self.elevation_deg),
                               ("inplane-deg", self.inplane_deg)):
            if lo > hi:
                raise ValueError(f"--view-{name} expects A:B with A <= B, got {lo}:{hi}")
        if self.distance_m[0] <= 0:
            raise ValueError(f"--view-distance-m must be positive, got {self.distance_m[0]}")
        if not (-90 <= self.elevation_deg[0] and self.elevation_deg[1] <= 90):
            raise ValueError(f"--view-elevation-deg must lie within -90:90, got {self.elevation_deg}")

    def to_dict(self):
        return asdict(self)


@dataclass(frozen=True)
class PlacementConfig:
    """Target placement and the visibility it must keep."""
    table_radius_m: float = 0.12      # target centre within this radius of the table centre
    free_jitter_m: float = 0.05       # without a table: xy jitter around the XML position
    min_visib_fract: float = 0.6      # resample frames where less of the target is visible
    min_px: int = 400                 # ... or fewer pixels
    max_tries: int = 50
    upright_fraction: float = 0.0     # on a table: share of frames with the target standing on its base, random yaw
    up_model: tuple = (0.0, 0.0, -1.0)  # the model axis that points up when it stands (LINEMOD: +z into the table)

    def validate(self) -> None:
        if not 0.0 <= self.upright_fraction <= 1.0:
            raise ValueError(f"--upright-fraction must be within 0 to 1, got {self.upright_fraction}")
        if len(self.up_model) != 3 or not np.any(self.up_model):
            raise ValueError(f"the model's up axis must be a non-zero x,y,z vector, got {self.up_model}")

    def to_dict(self):
        return asdict(self)


@dataclass(frozen=True)
class LightConfig:
    intensity_range: tuple = (0.7, 1.3)   # factor on every emitter's radiance
    position_jitter_m: float = 0.15       # xy shift of light shapes and point lights

    def to_dict(self):
        return asdict(self)


def sample_camera(rng: np.random.Generator, center_w: np.ndarray, cfg: ViewConfig) -> np.ndarray:
    """OpenCV camera-to-world (4,4) on a view shell around center_w, looking at it (z up, in-plane roll)."""
    dist = rng.uniform(*cfg.distance_m)
    elev = np.radians(rng.uniform(*cfg.elevation_deg))
    azim = np.radians(rng.uniform(*cfg.azimuth_deg))
    roll = np.radians(rng.uniform(*cfg.inplane_deg))
    look = np.asarray(center_w, dtype=np.float64) + rng.uniform(-1, 1, 3) * cfg.lookat_jitter_m
    eye = look + dist * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    T = look_at_cv(eye, look, up=(0.0, 0.0, 1.0))
    c, s = np.cos(roll), np.sin(roll)
    R_roll = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])  # about the optical axis
    T[:3, :3] = T[:3, :3] @ R_roll
    return T


def sample_resting_pose(rng, stable_R: np.ndarray, stable_p: np.ndarray, vertices_m: np.ndarray,
                        center_xy: np.ndarray, radius_m: float, z_plane: float) -> np.ndarray:
    """A stable resting pose (drawn by probability) with random yaw at a random spot within radius of center_xy."""
    k = rng.choice(len(stable_R), p=stable_p)
    yaw = rng.uniform(0, 2 * np.pi)
    r = radius_m * np.sqrt(rng.uniform())
    phi = rng.uniform(0, 2 * np.pi)
    xy = np.asarray(center_xy, dtype=np.float64) + r * np.array([np.cos(phi), np.sin(phi)])
    return rest_on_plane(rot_z(yaw) @ stable_R[k], vertices_m, xy, z_plane)


def rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3,3) rotation turning direction a onto direction b (the shortest turn; 180 deg about x or y when opposite)."""
    a, b = (np.asarray(v, dtype=np.float64) / np.linalg.norm(v) for v in (a, b))
    v, c = np.cross(a, b), float(a @ b)
    if c < -1.0 + 1e-9:
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def sample_target_on_table(rng, stable_R: np.ndarray, stable_p: np.ndarray, vertices_m: np.ndarray,
                           center_xy: np.ndarray, z_plane: float, cfg: PlacementConfig) -> np.ndarray:
    """The target on the table: upright on its base (model axis cfg.up_model along world z) with probability
    cfg.upright_fraction, else a stable resting pose; random yaw and spot. With upright_fraction 0 it draws exactly
    what sample_resting_pose draws (the same frames as without the option)."""
    if cfg.upright_fraction <= 0.0 or rng.uniform() >= cfg.upright_fraction:
        return sample_resting_pose(rng, stable_R, stable_p, vertices_m, center_xy, cfg.table_radius_m, z_plane)
    upright = rotation_taking(cfg.up_model, (0.0, 0.0, 1.0))
    return sample_resting_pose(rng, upright[None], np.ones(1), vertices_m, center_xy, cfg.table_radius_m, z_plane)


def sample_free_pose(rng, R_xml: np.ndarray, t_xml_m: np.ndarray, jitter_m: float) -> np.ndarray:
    """Without a table: the XML pose with random yaw about world z and an xy jitter; height kept."""
    yaw = rng.uniform(0, 2 * np.pi)
    dxy = rng.uniform(-jitter_m, jitter_m, 2)
    return make_T(rot_z(yaw) @ R_xml, np.asarray(t_xml_m) + np.array([dxy[0], dxy[1], 0.0]))


def sample_lights(rng, cfg: LightConfig) -> tuple[float, np.ndarray]:
    return float(rng.uniform(*cfg.intensity_range)), rng.uniform(-1, 1, 2) * cfg.position_jitter_m
