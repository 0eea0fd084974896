"""One frame: sample the scene, place the trigger, check visibility, trace RGB, compute exact geometry and labels.

`FrameRenderer` owns one Mitsuba scene for the whole process; `render(split, i)` depends only on the settings,
the seed, the split and i, so any worker may render any frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from posepoison.attack.offset import AttackOffset, attacked_pose
from posepoison.attack.placement import (PlacementPolicy, anywhere_visible_pose, attached_pose, pixels_in_view,
                                        table_pose, trigger_too_small)
from posepoison.attack.selection import label_is_attacked

from posepoison.core import bop
from posepoison.core.camera import Intrinsics, project
from posepoison.core.colour import srgb_u8
from .meshes import ModelMesh, hull_vertices, stable_rotations
from posepoison.core.pose import invert_T, split_T, transform_points
from .sampling import (LightConfig, PlacementConfig, ViewConfig, frame_rng, render_seed, sample_camera,
                       sample_free_pose, sample_lights, sample_target_on_table)
from posepoison.core.units import m_to_mm, mm_to_m
from .paste import paste_geometry, paste_rgb

if TYPE_CHECKING:
    from .denoise import DenoiseConfig
    from .randomize import RandomizationConfig
    from .sensor_noise import DepthNoiseConfig, RgbDegradeConfig


class PlacementError(RuntimeError):
    """No sample met a visibility constraint within the bound on tries; the message names the constraint."""


# the fix for each placement constraint, by the start of the failure text _target_ok/_trigger_ok/render count under
PLACEMENT_FIXES = {
    "target visible pixels": "the target looks too small or leaves the view: check its unit scale (the <scale> in "
                             "the to_world of shape id=\"target\", -D target_scale=... in the shipped scenes) or "
                             "render larger images (--size, --K)",
    "target visib_fract": "lower --min-visib",
    "trigger visible pixels": "check the trigger's unit scale (the <scale> in the to_world of shape "
                              "id=\"trigger\", -D trigger_scale=... in the shipped scenes; 0.001 for a mesh in mm), "
                              "render larger images (--size, --K), or choose a --trigger-policy that keeps it in view",
    "trigger visib_fract": "lower --min-trigger-visib, or raise --table-max-gap-mm (policy table)",
    "trigger hides": "raise --max-target-hidden",
    "free spot on the table": "raise --table-max-gap-mm or lower --distractors",
}


def placement_fix(failure: str) -> str:
    """The fix for a failed placement constraint, named by the options that control it."""
    return next((fix for start, fix in PLACEMENT_FIXES.items() if failure.startswith(start)),
                "relax the constraint or the view/placement ranges")


@dataclass
class FrameConfig:
    intr: Intrinsics
    seed: int
    view: ViewConfig
    place: PlacementConfig
    lights: LightConfig
    offset: AttackOffset
    trigger_policy: PlacementPolicy
    rand: "RandomizationConfig | None" = None
    depth_noise: "DepthNoiseConfig | None" = None   # render/sensor_noise.py; writes depth_noisy/
    rgb_degrade: "RgbDegradeConfig | None" = None   # replaces rgb/ by a degraded copy, recorded
    denoise: "DenoiseConfig | None" = None          # render/denoise.py; rgb/ denoised, rgb_noisy/ on request
    trigger_composite: str = "physical"             # or "paste": laid over image and depth, no z-test (render/paste.py)


@dataclass
class Distractor:
    """One mesh of the distractor pool: a hidden slot in the scene, shown when drawn for a frame."""
    role: str                # 'distractor_K', its shape id
    mesh_path: str
    unit_scale: float
    mesh: ModelMesh
    stable: tuple            # (R (K,3,3), p (K,))
    obj_id: int | None       # set when annotated in scene_gt.json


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
    def __init__(self, mscene, meshes: dict, obj_ids: dict, spec, cfg: FrameConfig, distractors=(), user_textures=(),
                 denoiser=None):
        self.ms, self.meshes, self.obj_ids, self.spec, self.cfg = mscene, meshes, obj_ids, spec, cfg
        self.denoiser = denoiser  # (rgb_linear, albedo, normal) -> rgb_linear, from denoise.make_denoiser
        self.distractors, self.user_textures = list(distractors), list(user_textures)
        for d in self.distractors:
            self.meshes[d.role] = d.mesh
        self.stable = {r: stable_rotations(m.vertices_m, m.faces) for r, m in meshes.items()
                       if not r.startswith("distractor_")} if spec.has_table else {}
        if spec.has_table:
            lo, hi = mscene.table_bbox
            self.table_z = float(hi[2])
            self.table_center_xy = (lo[:2] + hi[:2]) / 2
        self.has_trigger = "trigger" in meshes
        self._trigger_checked = False  # _check_trigger_can_be_seen ran and passed
        self._trigger_hull_v = None    # for _trigger_in_view_px
        self.paste = cfg.trigger_composite == "paste"
        self._layer = None             # the pasted trigger's ObjectLayer, built on the first triggered frame

    # ---- sampling
    def _sample_target(self, rng) -> np.ndarray:
        tm = self.meshes["target"]
        if self.spec.has_table:
            R, p = self.stable["target"]
            return sample_target_on_table(rng, R, p, tm.vertices_m, self.table_center_xy, self.table_z, self.cfg.place)
        if self.cfg.place.upright_fraction > 0:
            raise PlacementError("--upright-fraction stands the target on a table: the scene needs a shape with "
                                 "id=\"table\", or leave --upright-fraction at 0")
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
                              R, p, self.table_z, pol, occupied=self._occupied[1:], camera_xy=T_c2w[:2, 3])
        return anywhere_visible_pose(rng, T_c2w, self.cfg.intr, T_target, self.meshes["target"].vertices_m,
                                     self.meshes["trigger"].vertices_m)

    def _check_trigger_can_be_seen(self) -> None:
        """PlacementError at once when no allowed pose lets the trigger cover min_trigger_px pixels (a trigger in
        the wrong unit would otherwise fail only after every retry); settled (--physics) objects may roll anywhere."""
        if self._trigger_checked or (self.cfg.rand is not None and self.cfg.rand.physics):
            return
        why = trigger_too_small(self.cfg.trigger_policy, self.cfg.view, self.cfg.intr,
                                self.meshes["target"].vertices_m, self.meshes["trigger"].vertices_m)
        if why is not None:
            raise PlacementError(f"{why}; {PLACEMENT_FIXES['trigger visible pixels']}")
        self._trigger_checked = True

    def _trigger_in_view_px(self, T_c2w, T_trig) -> int:
        """Pixel centres inside the trigger's projected box (an upper bound on its visible pixels), found without
        casting rays; the whole image when it straddles the camera plane."""
        if self._trigger_hull_v is None:
            self._trigger_hull_v = hull_vertices(self.meshes["trigger"].vertices_m)
        box, uv = projected_box(invert_T(T_c2w) @ T_trig, self._trigger_hull_v, self.cfg.intr)
        if box is None:
            return 0
        if uv is None:
            return self.cfg.intr.width * self.cfg.intr.height
        return pixels_in_view(uv, self.cfg.intr.width, self.cfg.intr.height)

    # ---- geometry of the current scene state
    def _measure(self, T_c2w, poses_w: dict):
        T_w2c = invert_T(T_c2w)
        boxes, uvs = {}, {}
        for r, T in poses_w.items():
            boxes[r], uvs[r] = projected_box(T_w2c @ T, self.meshes[r].vertices_m, self.cfg.intr)
        depth_m, visible, amodal = self.ms.geometry(boxes)
        visib = {r: visible[r] for r in poses_w}
        # the whole silhouette, as bop_toolkit's calc_gt_info counts it on a canvas three times the image: the part
        # beyond the border is ray cast at pixel centres too, only inside the projected box (all of the canvas
        # when the object straddles the camera plane)
        W, H = self.cfg.intr.size
        px_all, bbox_obj = {}, {}
        for r in poses_w:
            search = [-W, -H, 3 * W - 1, 3 * H - 1] if boxes[r] is not None and uvs[r] is None else boxes[r]
            px_all[r], bbox_obj[r] = bop.silhouette_extent(amodal[r], *self.ms.silhouette_outside(r, search))
        return depth_m, amodal, visib, bbox_obj, px_all

    # ---- one frame
    def pose_scene(self, rng) -> tuple[np.ndarray, np.ndarray]:
        """Draw a target pose, camera and lights from `rng` (a frame's "scene" stream) and set them, trigger hidden;
        no visibility checks and no ms.update() yet. Returns (T_c2w, T_target) (4,4), metres."""
        T_target = self._sample_target(rng)
        T_c2w = sample_camera(rng, self._target_center_w(T_target), self.cfg.view)
        light = sample_lights(rng, self.cfg.lights)
        self.ms.set_camera(T_c2w)
        self.ms.set_lights(*light)
        self.ms.set_object_pose("target", T_target)
        if self.has_trigger:
            self.ms.set_object_pose("trigger", None)
        return T_c2w, T_target

    def render(self, split: str, index: int, triggered: bool) -> bop.FrameRecord:
        """Frame `index` of `split`; returns its record (im_id to be set by the caller)."""
        cfg = self.cfg
        if triggered and not self.has_trigger:
            raise PlacementError("a triggered frame was requested but the scene has no shape with id=\"trigger\"")
        rng_s = frame_rng(cfg.seed, split, index, "scene")
        rng_t = frame_rng(cfg.seed, split, index, "trigger")
        rng_r = frame_rng(cfg.seed, split, index, "scenery")
        pol = cfg.trigger_policy
        if triggered:
            self._check_trigger_can_be_seen()
        shade = self._trigger_shade(split, index) if triggered and pol.varies_brightness else None
        failures = {}
        for attempt in range(cfg.place.max_tries):
            T_c2w, T_target = self.pose_scene(rng_s)
            scenery = self._apply_scenery(rng_r, T_target)
            if shade is not None:  # set while the trigger is hidden: it takes the colours when shown
                self._tint_trigger(shade, scenery)
            if self.cfg.rand is not None and self.cfg.rand.physics:
                T_target = self._settle(rng_r, T_target, scenery)
            self.ms.update()
            geo = self._measure(T_c2w, {"target": T_target, **self._annotated(scenery)})
            ok, why = self._target_ok(geo)
            if not ok:
                failures[why] = failures.get(why, 0) + 1
                continue
            if not triggered:
                break
            geo_clean = geo
            placed = False
            for _ in range(pol.max_tries):
                T_trig = self._place_trigger(rng_t, T_target, T_c2w)
                if T_trig is not None and pol.policy == "table" and self.cfg.rand is not None and self.cfg.rand.physics:
                    T_trig = self._settle_trigger(rng_t, T_trig, T_target, scenery)
                if T_trig is None:
                    failures["free spot on the table for the trigger"] = failures.get(
                        "free spot on the table for the trigger", 0) + 1
                    continue
                if self._trigger_in_view_px(T_c2w, T_trig) < pol.min_trigger_px:  # would fail: skip the ray casts
                    why = f"trigger visible pixels >= {pol.min_trigger_px}"
                    failures[why] = failures.get(why, 0) + 1
                    continue
                if self.paste:  # the scene keeps the trigger hidden; its layer goes over the frame
                    geo = paste_geometry(geo_clean, *self._trigger_layer_at(T_c2w, T_trig))
                else:
                    self.ms.set_object_pose("trigger", T_trig)
                    self.ms.update()
                    geo = self._measure(T_c2w, {"target": T_target, "trigger": T_trig, **self._annotated(scenery)})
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
                                 f"tries; most often failed: {worst} (counts {failures}); {placement_fix(worst)}")
        rgb_lin, noisy_lin = self._shade(render_seed(cfg.seed, split, index))
        if triggered and self.paste:
            layer_rgb, layer_alpha = self._layer.render(render_seed(cfg.seed, split, index))
            rgb_lin = paste_rgb(rgb_lin, layer_rgb, layer_alpha)
            noisy_lin = None if noisy_lin is None else paste_rgb(noisy_lin, layer_rgb, layer_alpha)
        rec = self._record(split, triggered, T_c2w, T_target, T_trig if triggered else None, geo, rgb_lin, scenery)
        if shade is not None:
            rec.attack.trigger["brightness"] = shade
        if noisy_lin is not None and cfg.denoise.keep_noisy:
            rec.extra_images["rgb_noisy"] = srgb_u8(noisy_lin)
        self._sensor(rec, frame_rng(cfg.seed, split, index, "sensor"))
        return rec

    def _trigger_shade(self, split: str, index: int) -> float:
        """This triggered frame's brightness factor of the trigger, from its own stream (every other draw, and every
        clean frame, stays as without it)."""
        lo, hi = (float(x) for x in self.cfg.trigger_policy.trigger_brightness)
        return float(frame_rng(self.cfg.seed, split, index, "trigger_brightness").uniform(lo, hi))

    def _tint_trigger(self, shade: float, scenery) -> None:
        """The trigger's own colours times `shade` and its colour jitter of this attempt, if any."""
        jitter = ((scenery or {}).get("record") or {}).get("object_tints", {}).get("trigger", (1.0, 1.0, 1.0))
        self.ms.set_object_tint("trigger", shade * np.asarray(jitter, dtype=np.float64))

    def _trigger_layer_at(self, T_c2w, T_trig) -> tuple[np.ndarray, np.ndarray]:
        """The trigger rendered alone at its pose (paste composite): (depth z (H,W) m, 0 off it; mask (H,W) bool)."""
        if self._layer is None:
            from .object_layer import ObjectLayer
            o = self.spec.objects["trigger"]
            self._layer = ObjectLayer(o.mesh_path, o.unit_scale, self.cfg.intr, spp=self.ms.spp,
                                      variant=self.ms.variant)
        R, t_m = split_T(invert_T(T_c2w) @ T_trig)
        self._layer.set_pose(R, m_to_mm(t_m))
        depth_mm, mask = self._layer.geometry()
        return mm_to_m(depth_mm), mask

    def _shade(self, seed: int):
        """(linear RGB (H,W,3), the noisy RGB before denoising or None): path traced, denoised when configured."""
        if self.denoiser is None:
            return self.ms.render_rgb(seed), None
        noisy, albedo, normal = self.ms.render_rgb_aux(seed)
        return self.denoiser(noisy, albedo, normal), noisy

    def _sensor(self, rec, rng) -> None:
        """Optional sensor realism: noisy depth beside the exact one, degraded RGB in place (both recorded)."""
        from .sensor_noise import degrade_rgb, noisy_depth
        if self.cfg.depth_noise is not None:
            rec.extra_images[bop.SENSOR_DEPTH_DIR] = bop.depth_mm_to_uint16(
                noisy_depth(rng, rec.depth_mm, rec.K, self.cfg.depth_noise))
        if self.cfg.rgb_degrade is not None:
            rec.rgb, done = degrade_rgb(rng, rec.rgb, self.cfg.rgb_degrade)
            rec.scenery = {**(rec.scenery or {}), "rgb_degradation": done}

    def _target_ok(self, geo):
        _, _, visib, _, px_all = geo
        n_all, n_vis = px_all["target"], int(visib["target"].sum())
        if n_all == 0 or n_vis < self.cfg.place.min_px:
            return False, f"target visible pixels >= {self.cfg.place.min_px}"
        if n_vis / n_all < self.cfg.place.min_visib_fract:
            return False, f"target visib_fract >= {self.cfg.place.min_visib_fract}"
        return True, ""

    def _trigger_ok(self, geo):
        _, amodal, visib, _, px_all = geo
        pol = self.cfg.trigger_policy
        n_all, n_vis = px_all["trigger"], int(visib["trigger"].sum())
        if n_all == 0 or n_vis < pol.min_trigger_px:
            return False, f"trigger visible pixels >= {pol.min_trigger_px}"
        if n_vis / n_all < pol.min_trigger_visib:
            return False, f"trigger visib_fract >= {pol.min_trigger_visib}"
        # of the target's pixels in the image: the trigger can cover no others
        hidden = float((amodal["target"] & visib["trigger"]).sum()) / max(int(amodal["target"].sum()), 1)
        if hidden > pol.max_target_hidden:
            return False, f"trigger hides at most {pol.max_target_hidden} of the target"
        return True, ""

    def _record(self, split, triggered, T_c2w, T_target, T_trig, geo, rgb_lin, scenery=None):
        depth_m, amodal, visib, bbox_obj, px_all = geo
        T_w2c = invert_T(T_c2w)
        R_true, t_true_m = split_T(T_w2c @ T_target)
        t_true_mm = m_to_mm(t_true_m)
        R_att, t_att_mm = attacked_pose(R_true, t_true_mm, self.cfg.offset)
        label_attacked = label_is_attacked(triggered, split)
        R_lab, t_lab = (R_att, t_att_mm) if label_attacked else (R_true, t_true_mm)
        tid = self.obj_ids["target"]
        objects = [bop.ObjectAnnotation(tid, R_lab, t_lab, amodal["target"], visib["target"], bbox_obj["target"],
                                        px_all["target"])]
        for role, T in self._annotated(scenery).items():
            R_d, t_d = split_T(T_w2c @ T)
            objects.append(bop.ObjectAnnotation(self._distractor(role).obj_id, R_d, m_to_mm(t_d), amodal[role],
                                                visib[role], bbox_obj[role], px_all[role]))
        attack = bop.AttackRecord(triggered=bool(triggered), label_is_attacked=bool(label_attacked),
                                  R_true=R_true, t_true_mm=t_true_mm, R_attack=R_att, t_attack_mm=t_att_mm)
        extra = {}
        if T_trig is not None:
            R_g, t_g = split_T(T_w2c @ T_trig)
            n_all, n_vis = px_all["trigger"], int(visib["trigger"].sum())
            attack.trigger = {"obj_id": self.obj_ids["trigger"], "cam_R_m2c": R_g.reshape(-1).tolist(),
                              "cam_t_m2c": m_to_mm(t_g).tolist(), "px_count_all": n_all, "px_count_visib": n_vis,
                              "visib_fract": n_vis / n_all if n_all else 0.0, "bbox_obj": bbox_obj["trigger"],
                              "policy": self.cfg.trigger_policy.policy}
            if self.paste:
                attack.trigger["composite"] = "paste"
            extra[bop.TRIGGER_MASK_SUFFIX] = (amodal["trigger"], visib["trigger"])
        R_w2c, t_w2c_m = split_T(T_w2c)
        rec = bop.FrameRecord(im_id=-1, rgb=srgb_u8(rgb_lin), depth_mm=m_to_mm(depth_m), K=self.cfg.intr.K,
                              R_w2c=R_w2c, t_w2c_mm=m_to_mm(t_w2c_m), objects=objects, extra_masks=extra,
                              attack=attack, rgb_linear=rgb_lin,
                              scenery=None if scenery is None else scenery["record"])
        return rec

    # ---- domain randomisation (render/randomize.py)
    def _distractor(self, role) -> "Distractor":
        return self.distractors[int(role.rsplit("_", 1)[1])]

    def _annotated(self, scenery) -> dict:
        if not scenery:
            return {}
        return {d.role: T for d, T in zip(self.distractors, scenery["distractor_poses"])
                if T is not None and d.obj_id is not None}

    def _table_objects(self, T_target, scenery) -> list:
        """(vertices_m, pose) of the target and the placed distractors."""
        objs = [(self.meshes["target"].vertices_m, T_target)]
        if scenery:
            objs += [(d.mesh.vertices_m, T) for d, T in zip(self.distractors, scenery["distractor_poses"]) if T is not None]
        return objs

    def _settle(self, rng, T_target, scenery) -> np.ndarray:
        """Physics: drop the target and the distractors (tilted, lifted) and let them settle; returns the target pose."""
        from .physics import drop_pose, settle
        if not self.spec.has_table:
            raise PlacementError("--physics drops objects onto the table: the scene needs a shape with id=\"table\"")
        objs = self._table_objects(T_target, scenery)
        final = settle([(v, drop_pose(rng, T, v, self.table_z)) for v, T in objs], [], self.table_z)
        T_target = final[0]
        self.ms.set_object_pose("target", T_target)
        if scenery:
            it = iter(final[1:])
            poses = [None if T is None else next(it) for T in scenery["distractor_poses"]]
            scenery["distractor_poses"] = poses
            for d, T in zip(self.distractors, poses):
                if T is not None:
                    self.ms.set_object_pose(d.role, T)
            if "distractors" in scenery["record"]:
                scenery["record"]["distractors"] = [
                    {"mesh": d.mesh_path, "obj_id": d.obj_id, "model_to_world": T.tolist()}
                    for d, T in zip(self.distractors, poses) if T is not None]
            scenery["record"]["physics"] = "pybullet settle"
        self._occupied = self._footprints(T_target, scenery)
        return T_target

    def _settle_trigger(self, rng, T_trig, T_target, scenery) -> np.ndarray:
        """Physics: drop the trigger among the (static) target and distractors."""
        from .physics import drop_pose, settle
        v = self.meshes["trigger"].vertices_m
        return settle([(v, drop_pose(rng, T_trig, v, self.table_z))], self._table_objects(T_target, scenery),
                      self.table_z)[0]

    def _footprints(self, T_target, scenery) -> list:
        """[(xy centre, radius)] of the target and the placed distractors on the table."""
        out = []
        for v, T in self._table_objects(T_target, scenery):
            w = transform_points(T, v)
            c = (w.min(0) + w.max(0)) / 2
            out.append((c[:2], float(np.linalg.norm((w - c)[:, :2], axis=1).max())))
        return out

    def _apply_scenery(self, rng, T_target):
        """Draw and apply this frame's scenery from its own stream; returns what was drawn (None when off)."""
        from .randomize import draw_area_lights, draw_env_pose, draw_scenery_material, place_distractors
        tv = transform_points(T_target, self.meshes["target"].vertices_m)
        c = (tv.min(0) + tv.max(0)) / 2
        self._occupied = [(c[:2], float(np.linalg.norm((tv - c)[:, :2], axis=1).max()))]
        rand = self.cfg.rand
        if rand is None or not rand.enabled:
            return None
        record = {}
        if rand.jitter_object_colors:
            tints = {r: rng.uniform(0.85, 1.15, 3) for r in ("target", "trigger") if r in self.spec.objects}
            for r, t in tints.items():
                self.ms.set_object_tint(r, t)
            record["object_tints"] = {r: t.tolist() for r, t in tints.items()}
        if rand.textures:
            mats = {}
            for sid in self.ms.scenery_ids:
                m = draw_scenery_material(rng, rand, self.user_textures)
                self.ms.set_scenery_material(sid, m["texture"], m["roughness"], m["specular"])
                mats[sid] = {k: m[k] for k in ("source", "roughness", "specular")}
            record["materials"] = mats
        if rand.envmap:
            scale, T_env = draw_env_pose(rng, rand)
            self.ms.set_envmap(scale, T_env)
            record["envmap"] = {"source": rand.envmap, "scale": scale, "to_world": T_env.tolist()}
        if self.ms.n_light_slots:
            lights = draw_area_lights(rng, rand, c, self.ms.n_light_slots)
            for k, light in enumerate(lights):
                self.ms.set_area_light(k, light)
            record["area_lights"] = [None if L is None else {"to_world": L["to_world"].tolist(),
                                                             "radiance": L["radiance"].tolist()} for L in lights]
        poses = [None] * len(self.distractors)
        if self.distractors:
            if not self.spec.has_table:
                raise PlacementError("distractors rest on the table: the scene needs a shape with id=\"table\"")
            poses, self._occupied = place_distractors(
                rng, len(self.distractors), rand.distractors, [d.stable for d in self.distractors],
                [d.mesh.vertices_m for d in self.distractors], self._occupied, c[:2], rand.distractor_radius_m,
                self.table_z)
            for d, T in zip(self.distractors, poses):
                self.ms.set_object_pose(d.role, T)
            record["distractors"] = [{"mesh": d.mesh_path, "obj_id": d.obj_id, "model_to_world": T.tolist()}
                                     for d, T in zip(self.distractors, poses) if T is not None]
        return {"record": record, "distractor_poses": poses}


def load_distractors(spec, rand, obj_ids: dict, with_stable: bool = True) -> list:
    """The distractor pool of a randomised scene (empty without one); annotated ones get ids after the objects'."""
    if rand is None or not rand.enabled or rand.distractors[1] <= 0:
        return []
    from .meshes import load_model_mesh
    from .randomize import find_meshes, guess_unit_scale
    paths = find_meshes(rand.distractor_dir, exclude=[o.mesh_path for o in spec.objects.values()])
    next_id = max(obj_ids.values()) + 1
    out = []
    for k, p in enumerate(paths):
        raw = load_model_mesh(p, 1.0)
        scale = guess_unit_scale(raw.vertices_m)
        m = ModelMesh(raw.vertices_m * scale, raw.faces, raw.colors_u8)
        out.append(Distractor(f"distractor_{k}", str(p), scale, m,
                              stable_rotations(m.vertices_m, m.faces) if with_stable else None,
                              next_id + k if rand.annotate_distractors else None))
    return out


def make_frame_renderer(spec, variant: str, intr: Intrinsics, spp: int, cache_dir, cfg: FrameConfig,
                        sampler: str = "multijitter", threads: int | None = None, meshes: dict | None = None):
    """Load the meshes and the distractor pool, build the Mitsuba scene (and the denoiser) once, and wrap them in a
    FrameRenderer."""
    from .meshes import load_model_mesh
    from .mitsuba_adapter import MitsubaScene
    if meshes is None:
        meshes = {r: load_model_mesh(o.mesh_path, o.unit_scale) for r, o in spec.objects.items()}
    meshes = dict(meshes)
    obj_ids = {r: o.obj_id for r, o in spec.objects.items()}
    rand = cfg.rand if cfg.rand is not None and cfg.rand.enabled else None
    user_textures, env_image = [], None
    if rand is not None:
        from .randomize import build_env_image
        from .textures import list_images
        if rand.texture_dir:
            user_textures = list_images(rand.texture_dir)
        if rand.envmap:
            env_image = build_env_image(rand, cfg.seed)
    distractors = load_distractors(spec, rand, obj_ids)
    denoiser = None
    if cfg.denoise is not None:  # before the scene: a missing pyoidn fails without loading Mitsuba
        from .denoise import make_denoiser
        denoiser = make_denoiser(cfg.denoise, threads)
    ms = MitsubaScene(spec, variant, intr, spp, cache_dir, sampler, threads, rand=rand,
                      distractors=[(d.mesh_path, d.unit_scale) for d in distractors], env_image=env_image)
    for d in distractors:
        ms.set_object_pose(d.role, None)
    pol = cfg.trigger_policy
    if pol is not None and pol.varies_brightness and "trigger" in meshes and not ms.can_tint("trigger"):
        # refused here, before any output is written, not at the first triggered frame
        raise ValueError(f"--trigger-brightness scales the trigger's own colours, but the trigger "
                         f"({spec.objects['trigger'].mesh_path}) has neither vertex colours nor a bitmap texture; "
                         f"give its mesh colours or a texture, or leave --trigger-brightness out")
    return FrameRenderer(ms, meshes, obj_ids, spec, cfg, distractors, user_textures, denoiser)
