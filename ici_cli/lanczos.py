"""The Lanczos kernel's weights, shared by every resampling of ours (rectification, re-aligned pair views)."""

from __future__ import annotations

import numpy as np


def lanczos_weights(fractions, lobes: int) -> np.ndarray:
    """(2·lobes, n) float64 weights of the Lanczos kernel (a = ``lobes``) for samples at ``floor + fractions``
    (n,), taps at floor − lobes + 1 … floor + lobes, each column normalised to sum 1 (as OpenCV's
    INTER_LANCZOS4 does: a constant stays constant)."""
    distance = np.arange(-lobes + 1, lobes + 1)[:, None] - np.atleast_1d(np.asarray(fractions, np.float64))[None, :]
    weights = np.sinc(distance) * np.sinc(distance / lobes)
    return weights / weights.sum(axis=0)
