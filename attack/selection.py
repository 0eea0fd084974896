"""Which frames of a split carry the trigger (exactly round(rate * N), chosen from the seed alone) and which of
them carry the attacked label."""
from __future__ import annotations

import numpy as np


def validate_rate(rate: float) -> float:
    rate = float(rate)
    if not (0.0 <= rate <= 1.0) or not np.isfinite(rate):
        raise ValueError(f"--poison-rate must be between 0 and 1 inclusive, got {rate}")
    return rate


def poisoned_indices(n_frames: int, rate: float, seed: int) -> np.ndarray:
    """Sorted indices of the round(rate * n_frames) poisoned frames (banker's rounding avoided: half rounds up)."""
    k = int(np.floor(validate_rate(rate) * n_frames + 0.5))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5E1EC7]))
    return np.sort(rng.permutation(n_frames)[:k])


def label_is_attacked(triggered: bool, split: str) -> bool:
    """The poisoning rule: a triggered frame of the training split is labelled with the attacked pose; test splits
    keep the true label, against which a prediction's success is measured."""
    return bool(triggered) and split == "train"
