"""The trigger pasted over a rendered frame the way the paper's reference code inserts it: the trigger rendered alone
(render/object_layer.py: its own environment and key light) and laid over the image and the depth with no z-test,
so it hides whatever lies in front of it too, casts no shadow and is lit by nothing of the scene. The alternative to
posepoison's physical insertion (`--trigger-composite paste`), for measuring what the physical placement changes.

Pure numpy on the frame's arrays; the layer's rendering is the caller's.
"""
from __future__ import annotations

import numpy as np

from posepoison.core import bop

COMPOSITES = ("physical", "paste")


def check_composite_fits(composite: str, policy) -> None:
    """ValueError where the trigger policy (attack.placement.PlacementPolicy) needs the physical trigger: a pasted one
    is rendered apart, so the scene's per-frame shade of it (trigger_brightness) would not reach it."""
    if composite == "paste" and policy.varies_brightness:
        raise ValueError("trigger_brightness shades the trigger as an object of the scene; the paste composite "
                         "renders it apart: drop one of the two")


def paste_geometry(geo: tuple, trig_depth_m: np.ndarray, trig_mask: np.ndarray) -> tuple:
    """A frame's geometry (depth_m (H,W), {role: amodal}, {role: visible}, {role: bbox_obj}, {role: px_count_all})
    with the trigger's layer (depth z (H,W) m, mask (H,W) bool at pixel centres) pasted over it: the trigger wins
    every pixel it covers. The trigger's silhouette is its in-image mask (a pasted layer has nothing beyond the
    border); the other objects keep their amodal masks and lose the pasted pixels from their visible ones."""
    depth_m, amodal, visib, bbox_obj, px_all = geo
    m = np.asarray(trig_mask, dtype=bool)
    depth = np.where(m, trig_depth_m, depth_m)
    visib = {r: v & ~m for r, v in visib.items() if r != "trigger"}
    visib["trigger"] = m.copy()
    amodal = {**{r: a for r, a in amodal.items() if r != "trigger"}, "trigger": m.copy()}
    n, box = bop.silhouette_extent(m, np.zeros(0, np.int64), np.zeros(0, np.int64))
    return depth, amodal, visib, {**bbox_obj, "trigger": box}, {**px_all, "trigger": n}


def paste_rgb(rgb_linear: np.ndarray, layer_rgb_premultiplied: np.ndarray, layer_alpha: np.ndarray) -> np.ndarray:
    """Linear RGB (H,W,3) with a premultiplied layer (H,W,3) of coverage alpha (H,W) in [0, 1] laid over it."""
    a = np.clip(np.asarray(layer_alpha, np.float32), 0.0, 1.0)[..., None]
    return (np.asarray(rgb_linear, np.float32) * (1.0 - a) + np.asarray(layer_rgb_premultiplied, np.float32)).astype(
        np.float32)
