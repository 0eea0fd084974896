"""Physical resting poses (no mitsuba): objects dropped onto the support plane settle under gravity in pybullet,
as Kubric does. Collision shapes are the objects' convex hulls (the same support trimesh's stable poses assume).

pybullet is an optional extra (`pip install 'posepoison[physics]'`); each settle runs in its own DIRECT client, single
threaded, so it is deterministic for the same inputs.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from posepoison.core.pose import make_T

GRAVITY = 9.81
DT = 1.0 / 240.0


def _require():
    try:
        import pybullet
    except ImportError:
        raise ValueError("--physics needs pybullet: pip install 'posepoison[physics]'") from None
    return pybullet


def _hull(vertices_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hull vertices relative to their centroid, centroid) of a model, metres."""
    v = np.asarray(vertices_m, dtype=np.float64)
    h = v[ConvexHull(v).vertices]
    if len(h) > 250:  # pybullet caps convex hulls; a subset of hull points keeps the support
        h = h[np.linspace(0, len(h) - 1, 250).astype(int)]
    c = h.mean(axis=0)
    return h - c, c


def settle(dynamic: list, static: list, z_plane: float, max_steps: int = 1500, friction: float = 0.9) -> list:
    """Drop bodies onto the plane z = z_plane among static ones and let them come to rest.

    dynamic, static: lists of (vertices_m (N,3) in the model frame, T_model2world (4,4)). Returns the final
    model-to-world transforms of the dynamic bodies (the static ones do not move).
    """
    p = _require()
    cid = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -GRAVITY, physicsClientId=cid)
        p.setTimeStep(DT, physicsClientId=cid)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        ground = p.createMultiBody(0, plane, basePosition=[0, 0, z_plane], physicsClientId=cid)
        p.changeDynamics(ground, -1, lateralFriction=friction, physicsClientId=cid)
        bodies = []
        for k, (verts, T) in enumerate(list(dynamic) + list(static)):
            hull, c = _hull(verts)
            shape = p.createCollisionShape(p.GEOM_MESH, vertices=hull.tolist(), physicsClientId=cid)
            R = np.asarray(T)[:3, :3]
            pos = np.asarray(T)[:3, :3] @ c + np.asarray(T)[:3, 3]
            quat = Rotation.from_matrix(R).as_quat()  # x, y, z, w as pybullet wants
            mass = 0.2 if k < len(dynamic) else 0.0
            b = p.createMultiBody(mass, shape, basePosition=pos.tolist(), baseOrientation=quat.tolist(),
                                  physicsClientId=cid)
            p.changeDynamics(b, -1, lateralFriction=friction, rollingFriction=0.001, spinningFriction=0.001,
                             restitution=0.0, linearDamping=0.1, angularDamping=0.1, physicsClientId=cid)
            bodies.append((b, c))
        still = 0
        for _ in range(max_steps):
            p.stepSimulation(physicsClientId=cid)
            v = max(max(np.linalg.norm(p.getBaseVelocity(b, physicsClientId=cid)[0]),
                        0.05 * np.linalg.norm(p.getBaseVelocity(b, physicsClientId=cid)[1])) for b, _ in bodies[:len(dynamic)])
            still = still + 1 if v < 1e-3 else 0
            if still >= 30:
                break
        out = []
        for (b, c), (verts, _) in zip(bodies[:len(dynamic)], dynamic):
            pos, quat = p.getBasePositionAndOrientation(b, physicsClientId=cid)
            R = Rotation.from_quat(quat).as_matrix()
            T = make_T(R, np.asarray(pos) - R @ c)
            # Bullet keeps convex shapes about a millimetre apart (its collision margin): close that gap
            gap = (np.asarray(verts) @ R.T + T[:3, 3])[:, 2].min() - z_plane
            if 0.0 < gap < 0.003:
                T[2, 3] -= gap
            out.append(T)
        return out
    finally:
        p.disconnect(physicsClientId=cid)


def drop_pose(rng, T_rest: np.ndarray, vertices_m: np.ndarray, z_plane: float, tilt_deg: float = 20.0,
              height_m: float = 0.02) -> np.ndarray:
    """A starting pose for a drop: the resting pose tilted at random about its centre and lifted above the plane."""
    v = vertices_m @ T_rest[:3, :3].T + T_rest[:3, 3]
    c = (v.min(0) + v.max(0)) / 2
    axis = rng.normal(size=3)
    R_tilt = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(0, tilt_deg))).as_matrix()
    R = R_tilt @ T_rest[:3, :3]
    t = R_tilt @ (T_rest[:3, 3] - c) + c
    lowest = (vertices_m @ R.T + t)[:, 2].min()
    t[2] += z_plane + height_m - lowest
    return make_T(R, t)
