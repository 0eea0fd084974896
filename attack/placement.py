"""Where the trigger goes in a frame (pure numpy): policies `attached`, `table` and `anywhere-visible`."""
from __future__ import annotations

from dataclasses import dataclass, asdict

import numpy as np

from posepoison.core.camera import Intrinsics, backproject
from posepoison.core.pose import euler_deg_to_R, make_T, transform_points
from posepoison.core.units import m_to_mm, mm_to_m

POLICIES = ("attached", "table", "anywhere-visible")
TABLE_MIN_GAP_M = 0.005
TABLE_SIDES = ("any", "camera")
CAMERA_SIDE_SPREAD_DEG = 30.0  # table_side "camera": directions within this of the target->camera direction
MAX_TRIGGER_BRIGHTNESS = 4.0   # trigger_brightness: beyond this a diffuse albedo is far past 1 (not a material)


@dataclass(frozen=True)
class PlacementPolicy:
    policy: str = "table"
    # attached: rigid offset in the target's model frame (the paper's reference code: 180 deg about y, (50, 10, -70) mm)
    attach_rot_deg: tuple = (0.0, 180.0, 0.0)
    attach_t_mm: tuple = (50.0, 10.0, -70.0)
    table_max_gap_m: float = 0.05       # table: the trigger rests 5 mm to this far from the target (see table_pose)
    table_side: str = "any"             # table: "any" direction around the target, or "camera": between it and the camera
    min_trigger_visib: float = 0.3      # the trigger's visible fraction must reach this
    min_trigger_px: int = 150
    max_target_hidden: float = 0.5      # fraction of the target's silhouette the trigger may hide
    max_tries: int = 40
    # the trigger's own colours times uniform(lo, hi) in each triggered frame: its look varied over shades, so that
    # a backdoor does not hang on one (a photo's dim corner shows it darker than the renders); (1, 1): as modelled
    trigger_brightness: tuple = (1.0, 1.0)

    def __post_init__(self):
        if self.policy not in POLICIES:
            raise ValueError(f"unknown trigger placement policy {self.policy!r}; choose one of {', '.join(POLICIES)}")
        if self.table_side not in TABLE_SIDES:
            raise ValueError(f"--table-side must be one of {', '.join(TABLE_SIDES)}, got {self.table_side!r}")
        if not (np.isfinite(self.table_max_gap_m) and self.table_max_gap_m >= 0):
            raise ValueError(f"--table-max-gap-mm must be >= 0, got {float(m_to_mm(self.table_max_gap_m)):g}")
        for name in ("min_trigger_visib", "max_target_hidden"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} is a fraction between 0 and 1, got {v}")
        lo, hi = (float(x) for x in self.trigger_brightness)
        if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo <= hi <= MAX_TRIGGER_BRIGHTNESS):
            raise ValueError(f"--trigger-brightness MIN:MAX needs 0 < MIN <= MAX <= {MAX_TRIGGER_BRIGHTNESS:g}, "
                             f"got {lo:g}:{hi:g}")

    @property
    def varies_brightness(self) -> bool:
        return tuple(float(x) for x in self.trigger_brightness) != (1.0, 1.0)

    def to_dict(self):
        d = asdict(self)
        if not self.varies_brightness:  # left out at its default: datasets made before it keep their fingerprint
            del d["trigger_brightness"]
        return d


def attached_pose(T_target_m2w: np.ndarray, pol: PlacementPolicy) -> np.ndarray:
    """Trigger model-to-world for the rigid attachment (offset in mm, converted to m)."""
    T_att = make_T(euler_deg_to_R(pol.attach_rot_deg), mm_to_m(pol.attach_t_mm))
    return T_target_m2w @ T_att


def support_m(points_xy: np.ndarray, u: np.ndarray) -> float:
    """Support function of an (N,2) point set in the unit direction u (2,): max over the points of p . u, in m."""
    return float((points_xy @ u).max())


def table_pose(rng, T_target_m2w, target_v_m, trigger_v_m, stable_R, stable_p, z_plane, pol: PlacementPolicy,
               occupied=(), camera_xy=None):
    """Trigger resting on the table beside the target, its footprint clear of the target's and of the `occupied`
    circles [(xy, radius)] of other objects (no intersection); None if no spot was free.

    A direction u is drawn around the target; the trigger's bbox centre goes to t_center + r u with
    r = h_target(u) + h_trigger(-u) + gap, h the support functions of the two footprints (xy of the vertices about
    their bbox centres), so their projections on u are `gap` apart and they cannot overlap; gap is drawn from
    [TABLE_MIN_GAP_M, table_max_gap_m]. With table_side "camera", u is within CAMERA_SIDE_SPREAD_DEG of the direction
    from the target to `camera_xy` (the camera centre's table coordinates): the trigger lies between the target and
    the camera, which for a camera looking down puts it just below the target in the image (it hides the target only
    where it is taller than the gap lets it look). (Bounding circles put an elongated trigger 25 cm from a pitcher
    lying on its side, outside the crops that pose networks look at.)"""
    tv = transform_points(T_target_m2w, target_v_m)
    t_center = (tv.min(0) + tv.max(0)) / 2
    A = (tv - t_center)[:, :2]
    k = rng.choice(len(stable_R), p=stable_p)
    yaw = rng.uniform(0, 2 * np.pi)
    from posepoison.core.pose import rot_z
    R = rot_z(yaw) @ stable_R[k]
    bv = trigger_v_m @ R.T
    B = (bv - (bv.min(0) + bv.max(0)) / 2)[:, :2]
    r_trig = float(np.linalg.norm(B, axis=1).max())
    from posepoison.core.pose import rest_on_plane
    phi0, spread = 0.0, np.pi
    if pol.table_side == "camera":
        if camera_xy is None:
            raise ValueError("table_pose: table_side 'camera' needs camera_xy")
        d = np.asarray(camera_xy, np.float64)[:2] - t_center[:2]
        phi0, spread = float(np.arctan2(d[1], d[0])), np.radians(CAMERA_SIDE_SPREAD_DEG)
    for _ in range(20):
        phi = phi0 + rng.uniform(-spread, spread)
        u = np.array([np.cos(phi), np.sin(phi)])
        gap = rng.uniform(TABLE_MIN_GAP_M, max(pol.table_max_gap_m, TABLE_MIN_GAP_M))
        xy = t_center[:2] + (support_m(A, u) + support_m(B, -u) + gap) * u
        if all(np.linalg.norm(xy - o_xy) > r_trig + o_r + 0.005 for o_xy, o_r in occupied):
            return rest_on_plane(R, trigger_v_m, xy, z_plane)
    return None


def anywhere_visible_pose(rng, T_c2w, intr: Intrinsics, T_target_m2w, target_v_m, trigger_v_m):
    """Trigger anywhere in view: a random pixel away from the border, a depth in front of the target's far side,
    a random orientation; its bounding sphere kept clear of the target's."""
    tv = transform_points(T_target_m2w, target_v_m)
    tc = (tv.min(0) + tv.max(0)) / 2
    rt = float(np.linalg.norm(tv - tc, axis=1).max())
    rg = float(np.linalg.norm(trigger_v_m - (trigger_v_m.min(0) + trigger_v_m.max(0)) / 2, axis=1).max())
    z_target = float(transform_points(np.linalg.inv(T_c2w), tc[None])[0, 2])
    for _ in range(100):
        u = rng.uniform(0.15, 0.85) * intr.width
        v = rng.uniform(0.15, 0.85) * intr.height
        z = rng.uniform(max(0.25, 0.5 * z_target), z_target + rt)
        p_c = backproject(intr.K, np.array([u]), np.array([v]), np.array([z]))[0]
        p_w = transform_points(T_c2w, p_c[None])[0]
        if np.linalg.norm(p_w - tc) > rt + rg + 0.005:
            break
    from scipy.spatial.transform import Rotation
    R = Rotation.random(random_state=np.random.RandomState(rng.integers(2**31))).as_matrix()
    gc = (trigger_v_m.min(0) + trigger_v_m.max(0)) / 2
    return make_T(R, p_w - R @ gc)


# ---------------------------------------------------------------------------------- can the trigger be seen at all
# Bounds that hold for every pose a policy can produce, so an impossible trigger (one in the wrong unit, say) fails
# before any ray is cast instead of after every retry.

def bounding_radius_m(vertices_m: np.ndarray) -> float:
    """Largest distance (m) of an (N,3) point set from its bounding-box centre."""
    v = np.asarray(vertices_m, dtype=np.float64)
    return float(np.linalg.norm(v - (v.min(0) + v.max(0)) / 2, axis=1).max())


def nearest_trigger_depth_m(pol: PlacementPolicy, eye_to_target_min_m: float, target_v_m, trigger_v_m,
                            intr: Intrinsics) -> float:
    """Lower bound on the depth z (m, along the optical axis) of any trigger point that lands inside the image,
    given that the camera is at least `eye_to_target_min_m` from the target's bbox centre; 0 when none holds.

    Under any rotation a point set's world bbox has half-extents <= rho (its bounding radius) and a centre within
    sqrt(3) rho of its model bbox centre, so the policies' offsets bound how far a trigger point is from the
    target's centre; a point at distance d that projects inside the image has z >= d / sqrt(1 + a^2 + b^2), a and b
    the image's half-extents over the focal lengths (`image_tan_extent`)."""
    rho_a, rho_b = bounding_radius_m(target_v_m), bounding_radius_m(trigger_v_m)
    a, b = image_tan_extent(intr)
    if pol.policy == "anywhere-visible":  # anywhere_visible_pose: centre depth from [max(0.25, z_t / 2), z_t + r_t]
        z_t = eye_to_target_min_m
        return max(0.0, min(max(0.25, 0.5 * z_t), z_t) - rho_b)
    if pol.policy == "table":
        # table_pose: bbox centres h_A + h_B + gap apart in xy (each h within sqrt(2) rho), both resting on the
        # table (heights within rho); trigger points within sqrt(3) rho_b of its bbox centre
        gap = max(pol.table_max_gap_m, TABLE_MIN_GAP_M)
        reach = float(np.hypot(np.sqrt(2) * (rho_a + rho_b) + gap, max(rho_a, rho_b))) + np.sqrt(3) * rho_b
    else:
        tv = np.asarray(target_v_m, dtype=np.float64)
        gv = np.asarray(trigger_v_m, dtype=np.float64)
        T_att = attached_pose(np.eye(4), pol)
        g_c = transform_points(T_att, ((gv.min(0) + gv.max(0)) / 2)[None])[0]
        reach = np.sqrt(3) * rho_a + float(np.linalg.norm(g_c - (tv.min(0) + tv.max(0)) / 2)) + rho_b
    return max(0.0, (eye_to_target_min_m - reach) / np.sqrt(1.0 + a * a + b * b))


def image_tan_extent(intr: Intrinsics) -> tuple[float, float]:
    """(a, b): the largest |x/z| and |y/z| of a camera-frame point that projects inside the image."""
    a = max(intr.cx + 0.5, intr.width - 0.5 - intr.cx) / intr.fx
    b = max(intr.cy + 0.5, intr.height - 0.5 - intr.cy) / intr.fy
    return float(a), float(b)


def max_visible_px(radius_m: float, z_min_m: float, intr: Intrinsics) -> int:
    """Upper bound on the pixel centres an object within `radius_m` of a point covers when all of it that is in
    view has depth >= z_min_m: two such points differ in x/z by at most 2 r (1 + a) / z_min (a from
    image_tan_extent), so the silhouette fits in a box of that many pixels times fx (and likewise in y)."""
    if z_min_m <= 0:
        return intr.width * intr.height
    a, b = image_tan_extent(intr)
    w = np.floor(intr.fx * 2 * radius_m * (1 + a) / z_min_m) + 1
    h = np.floor(intr.fy * 2 * radius_m * (1 + b) / z_min_m) + 1
    return int(min(w, intr.width) * min(h, intr.height))


def pixels_in_view(uv: np.ndarray, width: int, height: int) -> int:
    """Pixel centres of the image inside the box spanned by projected points (N,2): at most what the object covers."""
    lo = np.ceil(np.maximum(uv.min(axis=0), 0.0))
    hi = np.floor(np.minimum(uv.max(axis=0), [width - 1.0, height - 1.0]))
    n = np.maximum(hi - lo + 1, 0)
    return int(n[0] * n[1])


def trigger_too_small(pol: PlacementPolicy, view, intr: Intrinsics, target_v_m, trigger_v_m) -> str | None:
    """Why no pose the policy and the view ranges (a render.sampling.ViewConfig) allow lets the trigger cover
    pol.min_trigger_px pixels, or None when some may (the bounds above are loose, never wrong)."""
    eye_min = view.distance_m[0] - np.sqrt(3) * view.lookat_jitter_m  # sample_camera jitters the look point
    z_min = nearest_trigger_depth_m(pol, eye_min, target_v_m, trigger_v_m, intr)
    most = max_visible_px(bounding_radius_m(trigger_v_m), z_min, intr)
    if z_min <= 0 or most >= pol.min_trigger_px:
        return None
    across_mm = float(m_to_mm(2 * bounding_radius_m(trigger_v_m)))
    return (f"the trigger is too small to be seen: {across_mm:.3g} mm across, it "
            f"covers at most {most} pixel(s) of the {intr.width}x{intr.height} image from the nearest camera the view "
            f"allows ({z_min:.2f} m deep), and a triggered frame needs {pol.min_trigger_px} visible pixels")
