"""posepoison's core, below every other package: poses and frames (pose), the pinhole camera (camera), mm/m
(units), sRGB (colour), pose errors and correctness tests (metrics), package versions (versions), and the BOP format
(bop: atomic I/O, reader/writer, results CSV, AttackRecord for scene_attack.json).

Imports run one way: core <- attack <- render <- models <- eval <- the posepoison API. The core imports none of them,
and neither mitsuba nor torch.
"""
