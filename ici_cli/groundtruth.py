"""Checks of ground truth against the images it belongs to (used by ``ici inspect`` and the tests)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WarpError:
    """How well the other view, warped by the disparity, reproduces the reference (grey levels)."""

    median_abs: float
    p95_abs: float
    rms: float
    pixels: int


def sample_along_rows(image: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``image`` (H, W) at column positions ``x`` (H, W); NaN outside."""
    height, width = image.shape
    valid = np.isfinite(x) & (x >= 0) & (x <= width - 1)
    xs = np.where(valid, x, 0.0)
    x0 = np.clip(np.floor(xs).astype(np.int64), 0, width - 2)
    w = xs - x0
    rows = np.arange(height)[:, None]
    values = image[rows, x0] * (1 - w) + image[rows, x0 + 1] * w
    return np.where(valid, values, np.nan)


def warp_error(reference: np.ndarray, other: np.ndarray, disparity: np.ndarray, mask: np.ndarray | None = None,
               *, vertical: bool = False) -> WarpError:
    """Compare ``reference`` with ``other`` sampled at x − d (y − d for ``vertical`` pairs).

    Parameters
    ----------
    reference, other : ndarray, shape (H, W)
        Grey images of a rectified pair.
    disparity : ndarray, shape (H, W)
        Reference-view disparity in px (x_other = x_reference − d), NaN = unknown.
    mask : ndarray of bool, shape (H, W), optional
        Pixels to score (e.g. non-occluded); all finite-disparity pixels by default.
    """
    reference = np.asarray(reference, np.float64)
    other = np.asarray(other, np.float64)
    disparity = np.asarray(disparity, np.float64)
    if vertical:
        reference, other, disparity = reference.T, other.T, disparity.T
        mask = None if mask is None else np.asarray(mask).T
    if reference.shape != other.shape or reference.shape != disparity.shape:
        raise ValueError(f"shapes differ: {reference.shape}, {other.shape}, {disparity.shape}")
    columns = np.arange(reference.shape[1])[None, :] - disparity
    warped = sample_along_rows(other, columns)
    use = np.isfinite(warped) & (np.ones_like(warped, bool) if mask is None else np.asarray(mask, bool))
    diff = np.abs(warped[use] - reference[use])
    if diff.size == 0:
        return WarpError(float("nan"), float("nan"), float("nan"), 0)
    return WarpError(float(np.median(diff)), float(np.percentile(diff, 95)), float(np.sqrt(np.mean(diff**2))),
                     int(diff.size))
