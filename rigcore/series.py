"""Index helpers for sampled series, shared by the report's figures and the path designer."""

from __future__ import annotations

import numpy as np


def true_runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Maximal runs of True: their first and last indices (inclusive), as two arrays."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1


def every_nth(n: int, step: int) -> np.ndarray:
    """Indices ``0, step, 2 step, ...`` of ``n >= 1`` samples, and always the last one."""
    idx = np.arange(0, n, max(1, step))
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx
