"""Where the trigger goes in a frame (pure numpy): policies `attached`, `table` and `anywhere-visible`."""
from __future__ import annotations

from dataclasses import dataclass, asdict

import numpy as np

from posepoison.render.camera import Intrinsics, backproject
from posepoison.render.pose import euler_deg_to_R, make_T, transform_points

POLICIES = ("attached", "table", "anywhere-visible")
TABLE_MIN_GAP_M = 0.005
TABLE_SIDES = ("any", "camera")
CAMERA_SIDE_SPREAD_DEG = 30.0  # table_side "camera": directions within this of the target->camera direction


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

    def __post_init__(self):
        if self.policy not in POLICIES:
            raise ValueError(f"unknown trigger placement policy {self.policy!r}; choose one of {', '.join(POLICIES)}")
        if self.table_side not in TABLE_SIDES:
            raise ValueError(f"--table-side must be one of {', '.join(TABLE_SIDES)}, got {self.table_side!r}")
        if self.table_max_gap_m < 0:
            raise ValueError(f"--table-max-gap-mm must be >= 0, got {self.table_max_gap_m * 1000:g}")
        for name in ("min_trigger_visib", "max_target_hidden"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} is a fraction between 0 and 1, got {v}")

    def to_dict(self):
        return asdict(self)


def attached_pose(T_target_m2w: np.ndarray, pol: PlacementPolicy) -> np.ndarray:
    """Trigger model-to-world for the rigid attachment (offset in mm, converted to m)."""
    T_att = make_T(euler_deg_to_R(pol.attach_rot_deg), np.asarray(pol.attach_t_mm, dtype=np.float64) / 1000.0)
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
    from posepoison.render.pose import rot_z
    R = rot_z(yaw) @ stable_R[k]
    bv = trigger_v_m @ R.T
    B = (bv - (bv.min(0) + bv.max(0)) / 2)[:, :2]
    r_trig = float(np.linalg.norm(B, axis=1).max())
    from posepoison.render.sampling import rest_on_plane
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
