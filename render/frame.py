"""One frame: sample the scene, place the trigger, check visibility, trace RGB, compute exact geometry and labels.

`FrameRenderer` owns one Mitsuba scene for the whole process; `render(split, i)` depends only on the settings,
the seed, the split and i, so any worker may render any frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posepoison.attack.offset import AttackOffset, attacked_pose
from posepoison.attack.placement import PlacementPolicy, anywhere_visible_pose, attached_pose, table_pose

from . import bop
from .camera import Intrinsics, project
from .meshes import ModelMesh, stable_rotations
from .pose import invert_T, split_T, transform_points
from .sampling import (LightConfig, PlacementConfig, ViewConfig, frame_rng, render_seed, sample_camera,
                       sample_free_pose, sample_lights, sample_resting_pose)
from .units import m_to_mm


class PlacementError(RuntimeError):
    """No sample met a visibility constraint within the bound on tries; the message names the constraint."""


@dataclass
class FrameConfig:
    intr: Intrinsics
    seed: int
    view: ViewConfig
    place: PlacementConfig
    lights: LightConfig
    offset: AttackOffset
    trigger_policy: PlacementPolicy


def srgb_u8(linear: np.ndarray) -> np.ndarray:
    """Linear RGB float (H,W,3) to 8-bit sRGB with the standard transfer curve."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.rint(s * 255.0).astype(np.uint8)


def projected_box(T_m2c: np.ndarray, vertices_m: np.ndarray, intr: Intrinsics):
    """Pixel box [x, y, w, h] of the projected model, (N,2) projections; box None if entirely behind the camera,
    the whole image if it straddles the camera plane."""
    pc = transform_points(T_m2c, vertices_m)
    if np.all(pc[:, 2] <= 1e-4):
        return None, None
    if np.any(pc[:, 2] <= 1e-4):
        return [0, 0, intr.width, intr.height], None
    uv = project(intr.K, pc)
    return bop.bbox_from_uv(uv), uv


class FrameRenderer:
    def __init__(self, mscene, meshes: dict, obj_ids: dict, spec, cfg: FrameConfig):
        self.ms, self.meshes, self.obj_ids, self.spec, self.cfg = mscene, meshes, obj_ids, spec, cfg
        self.stable = {r: stable_rotations(m.vertices_m, m.faces) for r, m in meshes.items()} if spec.has_table else {}
        if spec.has_table:
            lo, hi = mscene.table_bbox
            self.table_z = float(hi[2])
            self.table_center_xy = (lo[:2] + hi[:2]) / 2
        self.has_trigger = "trigger" in meshes

    # ---- sampling
    def _sample_target(self, rng) -> np.ndarray:
        tm = self.meshes["target"]
        if self.spec.has_table:
            R, p = self.stable["target"]
            return sample_resting_pose(rng, R, p, tm.vertices_m, self.table_center_xy, self.cfg.place.table_radius_m,
                                       self.table_z)
        t = self.spec.target
        return sample_free_pose(rng, t.R_xml, t.t_xml_m, self.cfg.place.free_jitter_m)

    def _target_center_w(self, T_m2w):
        v = transform_points(T_m2w, self.meshes["target"].vertices_m)
        return (v.min(0) + v.max(0)) / 2

    def _place_trigger(self, rng, T_target, T_c2w) -> np.ndarray:
        pol = self.cfg.trigger_policy
        if pol.policy == "attached":
            return attached_pose(T_target, pol)
        if pol.policy == "table":
            if not self.spec.has_table:
                raise PlacementError("trigger policy 'table' needs a shape with id=\"table\" in the scene; "
                                     "use --trigger-policy attached or anywhere-visible")
            R, p = self.stable["trigger"]
            return table_pose(rng, T_target, self.meshes["target"].vertices_m, self.meshes["trigger"].vertices_m,
                              R, p, self.table_z, pol)
        return anywhere_visible_pose(rng, T_c2w, self.cfg.intr, T_target, self.meshes["target"].vertices_m,
                                     self.meshes["trigger"].vertices_m)

    # ---- geometry of the current scene state
    def _measure(self, T_c2w, poses_w: dict):
        T_w2c = invert_T(T_c2w)
        boxes, uvs = {}, {}
        for r, T in poses_w.items():
            boxes[r], uvs[r] = projected_box(T_w2c @ T, self.meshes[r].vertices_m, self.cfg.intr)
        depth_m, first, amodal = self.ms.geometry(boxes)
        visib = {r: (first == r) for r in poses_w}
        bbox_obj = {r: (boxes[r] if boxes[r] is not None else [-1, -1, -1, -1]) for r in poses_w}
        return depth_m, amodal, visib, bbox_obj

    # ---- one frame
    def render(self, split: str, index: int, triggered: bool) -> bop.FrameRecord:
        """Frame `index` of `split`; returns its record (im_id to be set by the caller)."""
        cfg = self.cfg
        if triggered and not self.has_trigger:
            raise PlacementError("a triggered frame was requested but the scene has no shape with id=\"trigger\"")
        rng_s = frame_rng(cfg.seed, split, index, "scene")
        rng_t = frame_rng(cfg.seed, split, index, "trigger")
        pol = cfg.trigger_policy
        failures = {}
        for attempt in range(cfg.place.max_tries):
            T_target = self._sample_target(rng_s)
            T_c2w = sample_camera(rng_s, self._target_center_w(T_target), cfg.view)
            light = sample_lights(rng_s, cfg.lights)
            self.ms.set_camera(T_c2w)
            self.ms.set_lights(*light)
            self.ms.set_object_pose("target", T_target)
            if self.has_trigger:
                self.ms.set_object_pose("trigger", None)
            self.ms.update()
            geo = self._measure(T_c2w, {"target": T_target})
            ok, why = self._target_ok(geo)
            if not ok:
                failures[why] = failures.get(why, 0) + 1
                continue
            if not triggered:
                break
            placed = False
            for _ in range(pol.max_tries):
                T_trig = self._place_trigger(rng_t, T_target, T_c2w)
                self.ms.set_object_pose("trigger", T_trig)
                self.ms.update()
                geo = self._measure(T_c2w, {"target": T_target, "trigger": T_trig})
                ok, why = self._trigger_ok(geo)
                if ok:
                    placed = True
                    break
                failures[why] = failures.get(why, 0) + 1
            if placed:
                break
        else:
            worst = max(failures, key=failures.get) if failures else "unknown"
            raise PlacementError(f"{split} frame {index}: no placement met the constraints in {cfg.place.max_tries} "
                                 f"tries; most often failed: {worst} (counts {failures}); relax the constraint "
                                 f"or the view/placement ranges")
        rgb_lin = self.ms.render_rgb(render_seed(cfg.seed, split, index))
        return self._record(split, triggered, T_c2w, T_target, T_trig if triggered else None, geo, rgb_lin)

    def _target_ok(self, geo):
        _, amodal, visib, _ = geo
        n_all, n_vis = int(amodal["target"].sum()), int(visib["target"].sum())
        if n_all == 0 or n_vis < self.cfg.place.min_px:
            return False, f"target visible pixels >= {self.cfg.place.min_px}"
        if n_vis / n_all < self.cfg.place.min_visib_fract:
            return False, f"target visib_fract >= {self.cfg.place.min_visib_fract}"
        return True, ""

    def _trigger_ok(self, geo):
        _, amodal, visib, _ = geo
        pol = self.cfg.trigger_policy
        n_all, n_vis = int(amodal["trigger"].sum()), int(visib["trigger"].sum())
        if n_all == 0 or n_vis < pol.min_trigger_px:
            return False, f"trigger visible pixels >= {pol.min_trigger_px}"
        if n_vis / n_all < pol.min_trigger_visib:
            return False, f"trigger visib_fract >= {pol.min_trigger_visib}"
        hidden = float((amodal["target"] & visib["trigger"]).sum()) / max(int(amodal["target"].sum()), 1)
        if hidden > pol.max_target_hidden:
            return False, f"trigger hides at most {pol.max_target_hidden} of the target"
        return True, ""

    def _record(self, split, triggered, T_c2w, T_target, T_trig, geo, rgb_lin):
        depth_m, amodal, visib, bbox_obj = geo
        T_w2c = invert_T(T_c2w)
        R_true, t_true_m = split_T(T_w2c @ T_target)
        t_true_mm = m_to_mm(t_true_m)
        R_att, t_att_mm = attacked_pose(R_true, t_true_mm, self.cfg.offset)
        label_attacked = triggered and split == "train"
        R_lab, t_lab = (R_att, t_att_mm) if label_attacked else (R_true, t_true_mm)
        tid = self.obj_ids["target"]
        objects = [bop.ObjectAnnotation(tid, R_lab, t_lab, amodal["target"], visib["target"], bbox_obj["target"])]
        attack = {"triggered": bool(triggered), "label_is_attacked": bool(label_attacked),
                  "true_cam_R_m2c": R_true.reshape(-1).tolist(), "true_cam_t_m2c": t_true_mm.tolist(),
                  "attack_cam_R_m2c": R_att.reshape(-1).tolist(), "attack_cam_t_m2c": t_att_mm.tolist()}
        extra = {}
        if T_trig is not None:
            R_g, t_g = split_T(T_w2c @ T_trig)
            n_all, n_vis = int(amodal["trigger"].sum()), int(visib["trigger"].sum())
            attack["trigger"] = {"obj_id": self.obj_ids["trigger"], "cam_R_m2c": R_g.reshape(-1).tolist(),
                                 "cam_t_m2c": m_to_mm(t_g).tolist(), "px_count_all": n_all, "px_count_visib": n_vis,
                                 "visib_fract": n_vis / n_all if n_all else 0.0, "bbox_obj": bbox_obj["trigger"],
                                 "policy": self.cfg.trigger_policy.policy}
            extra[bop.TRIGGER_MASK_SUFFIX] = (amodal["trigger"], visib["trigger"])
        R_w2c, t_w2c_m = split_T(T_w2c)
        rec = bop.FrameRecord(im_id=-1, rgb=srgb_u8(rgb_lin), depth_mm=m_to_mm(depth_m), K=self.cfg.intr.K,
                              R_w2c=R_w2c, t_w2c_mm=m_to_mm(t_w2c_m), objects=objects, extra_masks=extra,
                              attack=attack, rgb_linear=rgb_lin)
        return rec
