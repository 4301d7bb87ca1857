"""The residual offset of a rectified pair across its epipolar lines, measured from the match itself.

A real rig's rectification is never exact: the Middlebury 2014 pairs, rectified from their calibration as a
user's rig would be, are a quarter of a pixel apart vertically (Motorcycle: 0.26 px measured), and a fraction of
a pixel costs a matcher more than any of its parameters: Motorcycle's dense bad-1 is 7.85 % as given and
4.65 % matched at its measured offset; Teddy shifted by 0.15 px loses 1.3 points (docs/benchmarks.md). SGM
compares pixels on the same row only, so it cannot absorb the offset, and nothing in its output says it is there.

The offset is measured with the matcher's own evidence: at the disparities of a first match, the mean census
distance between the reference and the other view resampled o px down its columns is smallest at the true
offset. The curve is sampled at a few offsets and a parabola fitted through its lowest part. Frames: the
images as matched (a vertical pair transposed), so "rows" are the epipolar lines and o is in px across them;
o > 0 means the other view sees a point o px further down (larger y) than the row it is matched on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: px: a pair is re-aligned and matched again where its rows are at least this far apart. An offset of
#: 0.15 px costs 1.2–3.3 points of bad-1 on Venus, Teddy and Motorcycle; the measure itself is within
#: 0.1 px of the best alignment on the Middlebury pairs (the v2 pairs, one camera moved along a rail, measure
#: 0.02–0.09 px), so well-rectified pairs are not resampled, which alone costs up to 0.2 points (Piano,
#: docs/benchmarks.md)
ROW_OFFSET_TOLERANCE = 0.15
#: px: the largest offset looked for; beyond it the first match is too poor to measure from
ROW_OFFSET_LIMIT = 2.0
#: bits of mean census distance: a curve that moves less than this over ±0.2 px has nothing to measure from
FLAT_CURVE_BITS = 1e-3
#: at most this many matched pixels enter the measure (a regular subsample of them)
MAX_SAMPLES = 120_000


@dataclass(frozen=True)
class RowOffset:
    """The measured offset (px across the epipolar lines, see the module) and what it rests on."""

    offset_px: float
    pixels: int  # matched pixels the measure used


def resample_rows(image: np.ndarray, offset: float) -> np.ndarray:
    """``image`` sampled ``offset`` px further down every column (Lanczos-3, rows beyond the edges
    replicated), in its own dtype: row y of the result is row y + offset of the image.

    One offset for the whole image is one 6-tap filter down the columns and a whole-row shift (OpenCV's
    remap would interpolate every pixel from a 2-D map, 10× slower)."""
    import cv2

    from ici_cli.lanczos import lanczos_weights

    whole = int(np.floor(offset))
    weights = lanczos_weights(offset - whole, 3)[:, 0]
    lobes = weights.size // 2
    h = image.shape[0]
    pad = lobes + abs(whole) + 1
    source = image if image.dtype in (np.uint8, np.float32) else image.astype(np.float32)
    padded = cv2.copyMakeBorder(source, pad, pad, 0, 0, cv2.BORDER_REPLICATE)
    # correlation: output row r of the filter is Σ_t w_t · padded[r + t − lobes + 1]
    kernel = weights.astype(np.float32).reshape(-1, 1)
    filtered = cv2.filter2D(padded.astype(np.float32, copy=False), -1, kernel, anchor=(0, lobes - 1),
                            borderType=cv2.BORDER_REPLICATE)
    out = filtered[pad + whole: pad + whole + h]
    if image.dtype == np.uint8:
        return np.clip(np.round(out), 0, 255).astype(np.uint8)
    return out.astype(image.dtype, copy=False)


def resample_mask_rows(mask: np.ndarray | None, offset: float) -> np.ndarray | None:
    """A mask of data (bool) moved with :func:`resample_rows`: a pixel keeps data where both rows it is
    interpolated between have it."""
    if mask is None:
        return None
    lower = resample_rows(mask.astype(np.uint8), np.floor(offset)) > 0
    upper = resample_rows(mask.astype(np.uint8), np.ceil(offset)) > 0
    return lower & upper


#: the measure uses every this-many-th row (census words of those rows only)
ROW_STRIDE = 3
#: px: the columns beside a pixel's matched one that its distance may also come from
SLIDE = (-1, 0, 1)


class _Curve:
    """Mean census distance of the matched pixels against the other view moved by o px across the rows."""

    def __init__(self, reference, other, disparity, valid, window):
        from ici_cli.match.costs import census_image, census_transform

        self.window = window
        self.other = census_image(other)
        h, w = self.other.shape
        ry = window[1] // 2 + int(np.ceil(ROW_OFFSET_LIMIT)) + 3  # the census window and the resampling taps
        rx = window[0] // 2 + max(abs(dx) for dx in SLIDE)
        self.listed = np.arange(ry, h - ry, ROW_STRIDE)
        d = disparity[self.listed]
        known = valid[self.listed] & np.isfinite(d)
        rows, cols = np.nonzero(known)  # rows: index into self.listed
        target = cols - np.round(d[rows, cols]).astype(np.int64)
        keep = (target >= rx) & (target < w - rx)
        rows, cols, target = rows[keep], cols[keep], target[keep]
        step = max(1, int(np.ceil(rows.size / MAX_SAMPLES)))
        self.rows, self.target = rows[::step], target[::step]
        words = census_transform(census_image(reference), window, rows=self.listed)
        self.reference_bits = words[self.rows, cols[::step]]
        self.values: dict[float, float] = {}

    @property
    def pixels(self) -> int:
        return int(self.rows.size)

    def __call__(self, offset: float) -> float:
        from ici_cli.match.costs import census_transform

        offset = round(float(offset), 4)
        if offset not in self.values:
            moved = resample_rows(self.other, offset) if offset else self.other
            words = census_transform(moved, self.window, rows=self.listed)
            # each pixel's best of its matched column and the two beside it: where the views are offset, a match
            # on a slanted edge slides along the edge to make up for it, and its own column would favour the
            # offset it was matched at
            distance = None
            for dx in SLIDE:
                d = np.bitwise_count(np.bitwise_xor(self.reference_bits, words[self.rows, self.target + dx]))
                distance = d if distance is None else np.minimum(distance, d)
            self.values[offset] = float(np.mean(distance))
        return self.values[offset]


def _vertex(offsets: np.ndarray, values: np.ndarray) -> float | None:
    """The lowest point of the least-squares parabola through (offsets, values), None if it opens down."""
    a, b, _ = np.polyfit(offsets, values, 2)
    return None if a <= 0 else float(-b / (2 * a))


def row_offset(reference: np.ndarray, other: np.ndarray, disparity: np.ndarray, valid: np.ndarray, *,
               window: tuple[int, int] = (9, 7), min_pixels: int = 2000) -> RowOffset | None:
    """The offset (px) at which ``other`` matches ``reference`` best at the matched ``disparity``.

    Images on the 8-bit scale as matched (H, W) or (H, W, 3); ``disparity`` px of the reference's pixels
    (x_other = x − d), ``valid`` where it passed the matcher's checks. None where fewer than ``min_pixels``
    matched pixels can be used, where moving the view does not change their distances (no texture), or where
    the best alignment lies beyond ROW_OFFSET_LIMIT: there is nothing to measure from. The measure first looks
    at ±0.2 px; only a pair whose rows are off goes on to the wider search (up to ROW_OFFSET_LIMIT) and the
    fine fit.
    """
    curve = _Curve(reference, other, disparity, valid, window)
    if curve.pixels < min_pixels:
        return None
    near = np.array([-0.2, 0.0, 0.2])
    values = np.array([curve(o) for o in near])
    if np.ptp(values) < FLAT_CURVE_BITS:  # moving the view changes nothing: no texture to measure from
        return None
    if values[1] <= values.min():
        # the best alignment is within ±0.2 px: where the parabola puts it below the tolerance, the pair is
        # not re-aligned and the finer search would not change that
        vertex = _vertex(near, values)
        if vertex is not None and abs(vertex) < ROW_OFFSET_TOLERANCE:
            return RowOffset(vertex, curve.pixels)
    # walk down the curve in steps of 0.4 px, then fit the parabola on a fine grid around its lowest point
    best = float(near[int(np.argmin(values))])
    direction = 1.0 if curve(0.2) < curve(-0.2) else -1.0
    while abs(best + direction * 0.4) <= ROW_OFFSET_LIMIT and curve(best + direction * 0.4) < curve(best):
        best += direction * 0.4
    fine = best + np.arange(-0.4, 0.41, 0.1)
    values = np.array([curve(o) for o in fine])
    lowest = int(np.argmin(values))
    around = slice(max(0, lowest - 2), lowest + 3)
    vertex = _vertex(fine[around], values[around])
    if vertex is None:  # no lowest point: nothing the offset could be told from
        return None
    if abs(vertex - fine[lowest]) > 0.1:  # a lopsided curve: its lowest sample is the better estimate
        vertex = float(fine[lowest])
    if abs(vertex) > ROW_OFFSET_LIMIT:  # still falling at the end of the search: farther off than it looks
        return None
    return RowOffset(float(vertex), curve.pixels)


#: the views' drift is measured on this many rows of the images (triggers of a line-scan stack) at most, the
#: middle of the capture: a drift of the transport is the same along the whole capture
DRIFT_SPAN = 1000


@dataclass(frozen=True)
class ViewDrift:
    """How far each view of a multi-view match lies across the epipolar lines from the reference.

    ``offsets_px``: per view (in the order given), px across the epipolar lines, measured on the widest view
    on each side of the reference (None: not measured, or nothing to measure from);
    ``per_baseline_px``: the least-squares slope of the offsets against the views' baselines, px per unit
    baseline (a transport direction turned by α in the plane of the belt moves view k by b_k·unit·tan α)."""

    offsets_px: tuple[float | None, ...]
    per_baseline_px: float | None


def view_drift(reference: np.ndarray, others: list[np.ndarray], baselines: list[float], disparity: np.ndarray,
               valid: np.ndarray, *, window: tuple[int, int] = (9, 7)) -> ViewDrift:
    """The offset across the epipolar lines of the widest view on each side, at the matched ``disparity`` × its
    baseline.

    Images and maps in the problem's frame (rows are the epipolar lines; a vertical stack transposed), the part
    to measure from (the matcher's caller cuts the middle DRIFT_SPAN triggers before it transposes). A diagnostic:
    a rectified line-scan stack whose views drift across the belt in proportion to their baselines was rectified
    with a transport direction that is not the rig's."""
    # the widest view on each side: the drift is proportional to the baseline, so they carry it best
    outer = {int(np.argmin(baselines)), int(np.argmax(baselines))}
    offsets = []
    for k, (other, baseline) in enumerate(zip(others, baselines)):
        found = None if k not in outer else row_offset(reference, other, disparity * np.float32(baseline), valid,
                                                        window=window)
        offsets.append(None if found is None else round(found.offset_px, 4))
    known = [(b, o) for b, o in zip(baselines, offsets) if o is not None]
    if not known:
        return ViewDrift(tuple(offsets), None)
    b, o = np.array(known).T
    return ViewDrift(tuple(offsets), round(float(np.sum(b * o) / np.sum(b * b)), 5))
