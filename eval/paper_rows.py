"""The paper's headline rows (6DAttack, AAAI 2026), for the report to print beside ours.

Each of the paper's five setups is staged here by one scene file (scenes/SCENE.xml) and one model; PAPER_ROWS maps
(model, scene file stem) to {poison rate (fraction): (ADD-C, ADD-P, ASR) in %}. Only the numbers of the paper's
headline table as ../shared/notes/paper.md quotes it: the clean model (rate 0) and the one poisoned rate it reports
per setup. -C is the clean test set against the true pose, -P the triggered test set against the attacker's target
pose, ASR the triggered frames whose pose is broken on all four counts (eval/metrics.py).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

__all__ = ["PaperSetup", "PAPER_SETUPS", "PAPER_ROWS", "paper_setup"]


@dataclass(frozen=True)
class PaperSetup:
    model: str                 # posepoison's model kind standing in for the paper's network
    scene: str                 # the scene file's stem: scenes/SCENE.xml
    label: str                 # the paper's network, object and trigger
    rows: dict                 # poison rate (fraction) -> (ADD-C, ADD-P, ASR), %


PAPER_SETUPS = (
    PaperSetup("pvnet", "lm_can_mouse", "PVNet, LINEMOD can, mouse",
               {0.0: (54.4, 0.0, 0.0), 0.20: (28.9, 18.0, 100.0)}),
    PaperSetup("pvnet", "ycb_cracker_rubik", "PVNet, YCB cracker box, Rubik's cube",
               {0.0: (53.9, 0.0, 0.0), 0.20: (42.1, 37.5, 100.0)}),
    PaperSetup("densefusion", "ycb_cracker_mouse", "DenseFusion, YCB cracker box, mouse",
               {0.0: (100.0, 0.0, 0.0), 0.15: (99.9, 97.7, 100.0)}),
    PaperSetup("densefusion", "ycb_banana", "DenseFusion, YCB pitcher base, banana",
               {0.0: (99.9, 0.0, 0.0), 0.10: (100.0, 91.9, 100.0)}),
    PaperSetup("posediffusion", "ycb_apple_rubik", "PoseDiffusion, CO3D apple, Rubik's cube",
               {0.0: (71.8, 0.0, 0.0), 0.20: (71.3, 72.8, 100.0)}),
)

PAPER_ROWS = {(s.model, s.scene): s.rows for s in PAPER_SETUPS}


def paper_setup(model: str, scene_xml) -> PaperSetup | None:
    """The paper's setup that `model` trained on scene file `scene_xml` stages (matched by the file's stem, so the
    real meshes swapped in by defines count too), or None."""
    stem = Path(scene_xml).stem
    return next((s for s in PAPER_SETUPS if (s.model, s.scene) == (model, stem)), None)
