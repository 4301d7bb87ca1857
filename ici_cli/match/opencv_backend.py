"""The OpenCV backend: cv2.StereoSGBM (modes SGBM, HH, 3WAY, HH4) with the same outputs as ours.

SGBM returns fixed-point disparities ×16 with (minDisparity − 1)·16 for invalid pixels and no cost;
the score map is our census cost at the disparity it chose, so scores of both backends compare.
"""

from __future__ import annotations

import time

import numpy as np

from ici_cli.levels import as_uint8
from ici_cli.match import MatchParameters, MatchResult, register_backend
from ici_cli.match.costs import census_transform, grey
from ici_cli.match.refine import fill_holes, median_filter
from ici_cli.match.validity import BIT, Masks, invalidating, mask_reasons, range_reasons

MODES = {"sgbm": "STEREO_SGBM_MODE_SGBM", "hh": "STEREO_SGBM_MODE_HH", "3way": "STEREO_SGBM_MODE_SGBM_3WAY",
         "hh4": "STEREO_SGBM_MODE_HH4"}


def sgbm_matcher(params: MatchParameters, channels: int):
    """A cv2.StereoSGBM for the parameters: the disparity count rounded up to a multiple of 16."""
    import cv2

    if params.opencv_mode not in MODES:
        raise ValueError(f"unknown OpenCV mode {params.opencv_mode!r} (known: {', '.join(MODES)})")
    if params.disparity_step != 1:
        raise ValueError("the opencv backend matches whole-pixel disparities only (disparity step 1)")
    minimum = int(np.floor(params.min_disparity))
    count = int(np.ceil(params.max_disparity)) - minimum + 1
    count = 16 * int(np.ceil(count / 16))
    block = params.block_size
    return cv2.StereoSGBM_create(
        minDisparity=minimum, numDisparities=count, blockSize=block,
        P1=8 * channels * block * block, P2=32 * channels * block * block,
        disp12MaxDiff=int(round(params.lr_check)) if params.lr_check >= 0 else -1,
        uniquenessRatio=int(params.uniqueness), speckleWindowSize=params.speckle_size,
        speckleRange=max(1, int(round(params.speckle_range))), mode=getattr(cv2, MODES[params.opencv_mode]))


def decode_sgbm(raw: np.ndarray, min_disparity: int, max_disparity: float) -> tuple[np.ndarray, np.ndarray]:
    """Fixed point ×16 → float px, and the valid mask (invalid = (minDisparity − 1)·16 or beyond the range)."""
    disparity = raw.astype(np.float32) / 16.0
    valid = (raw > (min_disparity - 1) * 16) & (disparity <= max_disparity + 0.5)
    return np.where(valid, disparity, np.nan).astype(np.float32), valid


def census_score(reference: np.ndarray, other: np.ndarray, disparity: np.ndarray, window=(9, 7)) -> np.ndarray:
    """Our census cost (0..1) of each reference pixel at the given (rounded) disparity; 1 where invalid."""
    ref_bits = census_transform(grey(reference), window)
    other_bits = census_transform(grey(other), window)
    h, w = disparity.shape
    x = np.arange(w)[None, :] - np.round(np.nan_to_num(disparity, nan=1e9)).astype(np.int64)
    inside = (x >= 0) & (x < w)
    partner = other_bits[np.arange(h)[:, None], np.clip(x, 0, w - 1)]
    bits = window[0] * window[1] - 1
    score = np.bitwise_count(ref_bits ^ partner).astype(np.float32) / bits
    score[~inside] = 1.0
    return score


@register_backend("opencv")
def match_opencv(reference: np.ndarray, other: np.ndarray, params: MatchParameters,
                 masks: Masks | None = None) -> MatchResult:
    """cv2.StereoSGBM on the pair. ``masks``: OpenCV has no way to leave pixels out of its costs, so masked pixels
    are only invalidated afterwards (a masked reference pixel, a match on a masked pixel), then filled around."""
    import cv2

    timings = {}
    start = time.perf_counter()
    # grey levels already on the 8-bit scale (match_pair): no stretch, so P1/P2 mean what they do for 8 bits
    left = as_uint8(reference)
    right = as_uint8(other)
    matcher = sgbm_matcher(params, 3 if left.ndim == 3 else 1)
    if left.ndim == 3:
        left, right = cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR)
    raw = matcher.compute(left, right)
    timings["sgbm"] = time.perf_counter() - start
    start = time.perf_counter()
    disparity, valid = decode_sgbm(raw, matcher.getMinDisparity(), params.max_disparity)
    reasons = np.broadcast_to(range_reasons(disparity.shape[1], params.min_disparity, params.max_disparity, [1.0]),
                              disparity.shape).copy()
    reasons[~valid] |= BIT["rejected"]  # SGBM does not say which of its checks failed
    reasons |= mask_reasons(disparity, masks)
    valid &= ~invalidating(reasons)
    disparity = np.where(valid, disparity, np.nan).astype(np.float32)
    score = census_score(reference, other, disparity, tuple(params.census_window))
    confidence = np.where(valid, 1.0 - score, 0.0).astype(np.float32)
    if params.subpixel and params.refinement == "continuous":
        # SGBM's 1/16 px come from its own parabola, locked towards whole pixels like ours: the same
        # continuous refinement on the images
        from ici_cli.match.coarse_to_fine import refined_disparity

        disparity = refined_disparity(reference, [other], [1.0], fill_holes(disparity, valid), valid, params,
                                      from_coarse=False)
    elif params.fill:
        disparity = median_filter(fill_holes(disparity, valid), params.median)
    if masks is not None and masks.reference is not None:
        disparity = np.where(masks.reference, disparity, np.nan).astype(np.float32)
    timings["refine"] = time.perf_counter() - start
    return MatchResult(disparity, valid, score, confidence, validity=reasons,
                       timings_s={k: round(v, 4) for k, v in timings.items()})

