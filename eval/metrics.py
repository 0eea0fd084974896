"""eval-pose's metrics by their eval name: the pose errors, the paper's correctness tests and the per-frame
outcomes are defined in core/metrics.py, below attack and render (which check the attack offset with them)."""
from __future__ import annotations

from posepoison.core.metrics import (ADD_DIAMETER_FRACTION, PEA_T_MM, PEA_R_DEG, PROJ_PX,
    PROJ_REFERENCE_WIDTH_PX, PROJ_RULES, METRIC_NAMES, ASR_COUNTS, transform_points_batch, add, adds, rotation_error_deg,
    translation_error_mm, proj_2d_error_px, add_threshold_mm, proj_threshold_px, add_correct, pea_correct,
    proj_correct, attack_success, frame_outcomes, concat_outcomes, summarize_outcomes, evaluate_poses)  # noqa: F401
