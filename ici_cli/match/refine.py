"""From aggregated costs to a disparity map: winner-take-all, sub-pixel, checks, filling, confidence.

Volumes are (H, D, W) (``ici_cli.match.sgm``); maps are (H, W). Disparities here are label indices
(0..D−1, fractional after sub-pixel refinement); the caller converts to px with d_min + index·step.
"""

from __future__ import annotations

import numpy as np

from ici_cli.levels import as_uint8


def _flat(volume: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int]]:
    """A 1-D view of the memory a volume (H, D, W) spans, and the volume's strides in elements: a C-ordered
    volume or a view of one (the padded volume of a left-right check), which take_along_axis and
    put_along_axis would otherwise read and write through broadcast index grids built on every call (a tenth
    of a pair's match on Teddy)."""
    size = volume.itemsize
    strides = tuple(s // size for s in volume.strides)
    if volume.size == 0 or min(strides) < 0 or any(s % size for s in volume.strides):
        raise ValueError("a volume with negative or uneven strides")
    span = sum((n - 1) * s for n, s in zip(volume.shape, strides)) + 1
    return np.lib.stride_tricks.as_strided(volume, shape=(span,), strides=(size,)), strides


def _label_index(strides: tuple[int, int, int], label: np.ndarray) -> np.ndarray:
    """Flat indices (H, W) into :func:`_flat`'s view of a volume (H, D, W) with these element ``strides``, of
    label ``label`` (H, W) at each pixel."""
    h, w = label.shape
    rows = np.arange(h, dtype=np.intp)[:, None] * strides[0] + np.arange(w, dtype=np.intp)[None, :] * strides[2]
    return rows + label.astype(np.intp) * strides[1]


def costs_at(volume: np.ndarray, label: np.ndarray) -> np.ndarray:
    """The volume's (H, D, W) value at label ``label`` (H, W) of each pixel."""
    flat, strides = _flat(volume)
    return flat[_label_index(strides, label)]


def second_best(total: np.ndarray, best: np.ndarray) -> np.ndarray:
    """Lowest aggregated cost (H, W) at labels more than one away from ``best``.

    The best label and its two neighbours are masked in place (then restored), so one fast minimum
    over the labels does the work of a loop.
    """
    labels = total.shape[1]
    flat, strides = _flat(total)
    index = [_label_index(strides, np.clip(best + k, 0, labels - 1)) for k in (-1, 0, 1)]
    kept = [flat[i] for i in index]
    for i in index:
        flat[i] = np.iinfo(np.int16).max
    out = np.min(total, axis=1)
    for i, values in zip(index, kept):
        flat[i] = values
    return out


def subpixel(total: np.ndarray, best: np.ndarray) -> np.ndarray:
    """Parabola through the costs at best−1, best, best+1: fractional label (H, W) float32."""
    labels = total.shape[1]
    inner = (best > 0) & (best < labels - 1)
    lo, mid, hi = (costs_at(total, np.clip(best + k, 0, labels - 1)).astype(np.float32) for k in (-1, 0, 1))
    curvature = lo - 2 * mid + hi
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(inner & (curvature > 0), (lo - hi) / (2 * curvature), 0.0)
    return best.astype(np.float32) + np.clip(offset, -0.5, 0.5).astype(np.float32)


def left_right_consistent(padded: np.ndarray, pad_left: int, best: np.ndarray, first_shift: int,
                          tolerance: int) -> np.ndarray:
    """The left-right check from the left volume alone, for whole-pixel labels (label j = shift first + j).

    Right pixel x_r sees left pixel x_r + s_j at label j, so its costs are a sheared view of the
    volume; its best cost is one minimum over that view. A left pixel x with label j* passes when the
    right pixel x_r = x − s_j* reaches that best cost within j* ± ``tolerance``, i.e. the right
    image's own winner agrees. ``padded`` is the (H, D, pad_left + W + pad_right) output of
    :func:`ici_cli.match.sgm.aggregate`, padded by at least −first_shift and the last shift.
    """
    h, labels, wp = padded.shape
    w = best.shape[1]
    item = padded.itemsize
    start = pad_left + first_shift
    if start < 0 or pad_left + w - 1 + first_shift + labels - 1 >= wp:
        raise ValueError("the volume is not padded enough for the left-right check")
    sheared = np.lib.stride_tricks.as_strided(padded[0, 0, start:], shape=(h, labels, w),
                                              strides=(labels * wp * item, (wp + 1) * item, item))
    right_best = np.min(sheared, axis=1)  # (H, W) over right-image columns
    x = np.arange(w)[None, :]
    x_right = x - (first_shift + best)
    inside = (x_right >= 0) & (x_right < w)
    rows = np.arange(h)[:, None]
    target = right_best[rows, np.clip(x_right, 0, w - 1)]
    near = np.full((h, w), np.iinfo(np.int16).max, np.int16)
    for k in range(-tolerance, tolerance + 1):
        label = np.clip(best + k, 0, labels - 1)
        column = pad_left + x + k  # the left column that right pixel x_r sees at label j* + k
        ok = (best + k >= 0) & (best + k < labels) & (column >= 0) & (column < wp)
        values = padded[rows, label, np.clip(column, 0, wp - 1)]
        np.minimum(near, np.where(ok, values, np.iinfo(np.int16).max), out=near)
    return inside & (near <= target)


def remove_speckles(disparity: np.ndarray, valid: np.ndarray, *, max_size: int, max_difference: float) -> np.ndarray:
    """Invalidate connected regions of at most ``max_size`` px whose disparities differ by < ``max_difference``
    from their neighbours but not from the surroundings (OpenCV's filterSpeckles, on 1/16 px fixed point)."""
    import cv2

    if max_size <= 0:
        return valid
    fixed = np.where(valid, np.round(disparity * 16), -16).astype(np.int16)
    cv2.filterSpeckles(fixed, -16, max_size, int(round(max_difference * 16)))
    return valid & (fixed != -16)


def _nearest_valid(disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The disparity of the nearest valid pixel to the left of each pixel on its row (itself where valid),
    +inf where there is none."""
    h, w = disparity.shape
    index = np.where(valid, np.arange(w)[None, :], -1)
    np.maximum.accumulate(index, axis=1, out=index)
    values = disparity[np.arange(h)[:, None], np.clip(index, 0, w - 1)]
    return np.where(index >= 0, values, np.inf)


def fill_holes(disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels from the nearest valid pixels to their left, right, above and below, telling the
    left view's occlusions from mismatches as Hirschmüller (2008) does.

    A hole whose nearest valid pixel on the right is nearer the camera (its disparity more than 1 px larger)
    than the one on the left lies where the left view sees past a foreground edge that hides it from the
    right view: it belongs to the background and takes the left pixel's disparity (at the image's ends, the
    side there is). Any other hole is a mismatch (weak texture, a repeated pattern, a speckle, a failed
    left-right check inside a surface): it keeps its own disparity where that lies between the lowest and the
    highest of the four nearest valid disparities, and takes the second lowest of them otherwise: towards the
    background, as holes mostly are, but not the single lowest, which one wrong pixel decides. Dense bad-1 on
    Middlebury against the left or right pixel's lower value alone: Tsukuba 3.13 → 2.88 %, Piano 15.77 →
    15.43, Piano im1L 29.09 → 28.23, the others within 0.08 points (docs/benchmarks.md).
    Pixels that no valid pixel lies in line with (whole rows and columns without one) take the nearest valid
    row's filled value.
    """
    h, w = disparity.shape
    if not valid.any():
        return np.full((h, w), np.nan, np.float32)
    if valid.all():  # nothing to fill (a line-scan strip's coarse match, mostly): not four scans for nothing
        return np.array(disparity, np.float32)
    d = np.where(valid, disparity, np.inf).astype(np.float32)
    left = _nearest_valid(d, valid)
    right = _nearest_valid(d[:, ::-1], valid[:, ::-1])[:, ::-1]
    up = _nearest_valid(d.T, valid.T).T
    down = _nearest_valid(d.T[:, ::-1], valid.T[:, ::-1])[:, ::-1].T
    # the second lowest of four values (+inf where a direction has none), by min/max alone
    low_a, high_a = np.minimum(left, right), np.maximum(left, right)
    low_b, high_b = np.minimum(up, down), np.maximum(up, down)
    lowest = np.minimum(low_a, low_b)
    second = np.minimum(np.maximum(low_a, low_b), np.minimum(high_a, high_b))
    second = np.where(np.isfinite(second), second, lowest)
    # a foreground edge on the right, or only one side on the row (inf − inf and −inf are not ≤ 1 here)
    with np.errstate(invalid="ignore"):
        occluded = ~(right - left <= 1.0) | ~np.isfinite(left)
    side = np.where(np.isfinite(left), left, right)
    # a mismatch whose own (unchecked) disparity lies within its neighbours' keeps it: the matcher's estimate,
    # sub-pixel, where it agrees with the surface around it (a value taken from a neighbour is whole pixels
    # off wherever the surface is slanted)
    around = np.stack([left, right, up, down])
    highest = np.where(np.isfinite(around), around, -np.inf).max(axis=0)
    with np.errstate(invalid="ignore"):
        mismatch = np.where((disparity >= lowest) & (disparity <= highest), disparity, second)
    filled = np.where(valid, d, np.where(occluded & np.isfinite(side), side, mismatch))
    empty = ~np.isfinite(filled).all(axis=1)
    if empty.any():  # rows still holding a pixel no valid pixel lies in line with: the nearest whole row's
        good = np.flatnonzero(~empty)
        nearest = good[np.clip(np.searchsorted(good, np.arange(h)), 0, good.size - 1)]
        rows, columns = np.nonzero(~np.isfinite(filled))
        filled[rows, columns] = filled[nearest[rows], columns]
    return filled.astype(np.float32)


def median_filter(disparity: np.ndarray, size: int) -> np.ndarray:
    """Median of a float map over size × size (3 or 5; NaN-free input)."""
    import cv2

    if size <= 1:
        return disparity
    if size not in (3, 5):
        raise ValueError("median size must be 1, 3 or 5")
    return cv2.medianBlur(np.ascontiguousarray(disparity, np.float32), size)


#: the matcher's ``denoise`` values
DENOISING = ("none", "weighted_median")


def weighted_median(disparity: np.ndarray, guide: np.ndarray, *, radius: int = 7, sigma: float = 25.5,
                    tile: int | None = None, axis: int = 1, origin: int = 0) -> np.ndarray:
    """Edge-aware denoising: the median of the window weighted by intensity similarity to the centre
    (Zhang et al. 2014, OpenCV contrib ``ximgproc.weightedMedianFilter``): noise in flat regions is
    smoothed while depth edges that follow image edges stay sharp. NaN-free float input.

    OpenCV's filter puts the disparities into 256 bins of equal count (every output is one of the input
    values, 256 of them at most per call). The guide is taken in steps of 4 grey levels: against the
    weights' σ of 25.5 levels that changes nothing measurable (HCI antinous within 0.01 point) and takes a
    2500-trigger line-scan strip's filter from 0.63 to 0.42 s.

    ``tile``: filter tiles of this many rows (``axis`` 0) or columns (1) one at a time, each with its window's
    margin, at multiples of ``tile`` from the whole image's first (this image's first is ``origin`` there):
    the bins are then those of a tile, finer than one image's 256 and the same in an image and in any
    strip of it whose overlap holds the tile (line-scan strips: 48 triggers of overlap, tiles of 40)."""
    import cv2

    levels = as_uint8(guide) // np.uint8(GUIDE_STEP) * np.uint8(GUIDE_STEP) + np.uint8(GUIDE_STEP // 2)
    d = np.ascontiguousarray(disparity, np.float32)
    if tile is None:
        return cv2.ximgproc.weightedMedianFilter(levels, d, radius, sigma)
    out = np.empty_like(d)
    length = d.shape[axis]
    def along(start, stop):  # rows or columns start … stop along ``axis``
        return (slice(None), slice(start, stop)) if axis else (slice(start, stop), slice(None))

    first = -(origin % tile)  # tiles start at multiples of ``tile`` in the whole image's coordinates
    for t0 in range(first, length, tile):
        k0, k1 = max(0, t0), min(length, t0 + tile)
        a, b = max(0, k0 - radius), min(length, k1 + radius)
        part = along(a, b)
        out[along(k0, k1)] = cv2.ximgproc.weightedMedianFilter(np.ascontiguousarray(levels[part]),
                                                               np.ascontiguousarray(d[part]), radius,
                                                               sigma)[along(k0 - a, k1 - a)]
    return out


#: grey levels per step of the weighted median's guide
GUIDE_STEP = 4
