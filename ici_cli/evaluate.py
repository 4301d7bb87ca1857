"""Disparity accuracy against ground truth: bad-T, mean and RMS error, density.

"Dense" scores count a pixel without an estimate (NaN) as an error; "valid only" scores leave it out.
Each is computed on a region: the pixels with ground truth inside the mask (e.g. Middlebury's
``nonocc``) and on all pixels with ground truth.
"""

from __future__ import annotations

import numpy as np

DEFAULT_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)


def region_scores(disparity: np.ndarray, truth: np.ndarray, region: np.ndarray,
                  thresholds=DEFAULT_THRESHOLDS) -> dict:
    """Scores on ``region`` (bool (H, W)); bad-T in percent, errors in px."""
    region = region & np.isfinite(truth)
    estimated = np.isfinite(disparity) & region
    n_region, n_estimated = int(region.sum()), int(estimated.sum())
    error = np.abs(np.where(estimated, disparity, 0) - np.where(region, truth, 0))
    out = {"pixels": n_region, "density_percent": 100.0 * n_estimated / max(n_region, 1)}
    for t in thresholds:
        wrong = (error > t) & estimated
        out[f"bad_{t:g}"] = {
            "dense_percent": 100.0 * (int(wrong.sum()) + n_region - n_estimated) / max(n_region, 1),
            "valid_only_percent": 100.0 * int(wrong.sum()) / max(n_estimated, 1),
        }
    values = error[estimated]
    out["mean_abs_px"] = float(values.mean()) if values.size else float("nan")
    out["rms_px"] = float(np.sqrt(np.mean(values**2))) if values.size else float("nan")
    out["mse_x100"] = 100.0 * float(np.mean(values**2)) if values.size else float("nan")
    return out


def scored_pixels(mask: np.ndarray) -> np.ndarray:
    """The pixels (H, W) bool an evaluation mask image (H, W) scores: its white ones, those at its largest
    value (255 in an 8-bit mask, 1 in a 0/1 mask).

    Middlebury's masks are three-level: MiddEval3 ``mask0nocc.png`` is 255 where the pixel is visible in both
    views, 128 where the other view does not see it and 0 without ground truth; v2's ``disc.png`` is 255 near
    depth discontinuities and 128 where occluded. Scoring every non-zero pixel took the occluded ones in too
    (Motorcycle: 360 593 pixels instead of the 319 078 non-occluded ones, bad-1 13.2 % instead of 7.9 %).
    Raises ValueError for a mask without a non-zero pixel.
    """
    mask = np.asarray(mask)
    top = mask.max(initial=0)
    if top <= 0:
        raise ValueError("the mask has no white pixel: nothing to score")
    return mask == top


def evaluate(disparity: np.ndarray, truth: np.ndarray, *, mask: np.ndarray | None = None,
             thresholds=DEFAULT_THRESHOLDS) -> dict:
    """Scores on the mask (when given) and on all pixels with ground truth.

    Parameters
    ----------
    disparity, truth : ndarray, shape (H, W), float
        Estimate and ground truth in px, NaN = none.
    mask : ndarray of bool, shape (H, W), optional
        The evaluation region, e.g. non-occluded pixels.
    """
    disparity = np.asarray(disparity, np.float64)
    truth = np.asarray(truth, np.float64)
    if disparity.shape != truth.shape:
        raise ValueError(f"disparity is {disparity.shape[1]}x{disparity.shape[0]} but the ground truth is "
                         f"{truth.shape[1]}x{truth.shape[0]}")
    scores = {"all": region_scores(disparity, truth, np.ones(truth.shape, bool), thresholds)}
    if mask is not None:
        if mask.shape != truth.shape:
            raise ValueError(f"mask is {mask.shape[1]}x{mask.shape[0]} but the ground truth is "
                             f"{truth.shape[1]}x{truth.shape[0]}")
        scores["mask"] = region_scores(disparity, truth, np.asarray(mask, bool), thresholds)
    return scores
