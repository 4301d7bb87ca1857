"""Stereo and multi-view matching: cost → semi-global aggregation → disparity, behind one registry.

Conventions: the reference is the left image; a label j stands for disparity d_j = d_min + j·step px
with x_other = x_reference − d_j. Outputs are (H, W) maps: disparity in px (float32, NaN = invalid),
``valid`` (passed the checks before hole filling), ``score`` (our matching cost at the chosen
disparity, 0 = perfect match … 1 = no evidence) and ``confidence`` (0..1, 0 where invalid).
A vertical pair is matched by transposing both images (``transpose=True``), see docs/matching.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from ici_cli.levels import GreyLevels, grey_levels, on_8bit_scale
from ici_cli.match.validity import Masks

GIB = 1 << 30


@dataclass(frozen=True)
class MatchParameters:
    """Every option of the matcher (px for disparities, cost units 0..127 for P1/P2)."""

    min_disparity: float = 0.0
    max_disparity: float = 63.0  # inclusive
    disparity_step: float = 1.0
    # defaults: one set tuned on Middlebury v2 for all scenes (docs/benchmarks.md)
    cost: str = "auto"  # ad_census where the views agree on grey levels, census where they do not (concrete_cost)
    census_window: tuple[int, int] = (9, 7)
    cost_window: int = 1  # box-average the costs over this odd window before SGM (1 = off)
    paths: int = 8
    p1: int = 50
    p2: int = 120
    p2_gamma: float = 40.0  # grey levels; 0 = constant P2
    subpixel: bool = True
    # pairs: "parabola" = the parabola through the aggregated costs; "continuous" = its result refined by
    # Gauss-Newton on the images (ici_cli.match.coarse_to_fine.refine): no pixel locking (bias 0.02 px instead
    # of 0.2), but 0.1-1.2 points more bad-1 on Middlebury, where it shifts borderline pixels at depth edges
    # and in weak texture; so it is the option, not the default
    refinement: str = "parabola"
    lr_check: float = 1.0  # max left-right difference in labels; negative = off
    uniqueness: float = 0.0  # % the second best must exceed the best by; 0 = off
    speckle_size: int = 100
    speckle_range: float = 2.0  # px
    median: int = 5
    # "weighted_median": edge-aware denoising guided by the reference image. After a coarse-to-fine search it
    # removes the refinement's per-pixel noise (HCI antinous, 9 views: 6.33 → 5.63 % row, 6.26 → 5.76 % column,
    # radius 6; the simulated rigs' coins 0.58 → 0.34 % mean error) but snaps slanted surfaces towards
    # fronto-parallel (a slanted plane's mean error 0.005 → 0.010 px), so it is not the default
    denoise: str = "none"
    denoise_radius: int = 7
    fill: bool = True
    occlusion: str = "sides"  # multi-view: "sides" = use one side's views where the other is occluded
    occlusion_margin: int = 8  # cost units a side must beat the mean of all views by to be used alone
    subpixel_census: bool = True  # sub-pixel labels: census of the resampled image (False: nearest whole shift)
    # resample each view at this many sub-pixel phases and interpolate the costs between them (0 = resample
    # every fractional shift exactly, the default: with labels much finer than 1/phases px the piecewise-linear
    # costs bias the sub-pixel fit, 10 µm on the ICI sweep's 25 µm labels; 16 halves the time at 50 µm labels)
    shift_phases: int = 0
    # multi-view: "coarse-to-fine" = SGM on labels one px of the widest view apart, then a continuous
    # refinement (ici_cli.match.coarse_to_fine); "full" = every label of the range searched; "auto" = the
    # former where the labels are finer than its grid
    search: str = "auto"
    refine_iterations: int = 2  # coarse-to-fine: Gauss-Newton steps of the refinement
    refine_window: float = 2.0  # coarse-to-fine: σ (px) of the window the refinement sums residuals over
    baseline_weight: float = 1.0  # multi-view: weight each view's cost by |baseline|**this (0 = plain mean)
    max_memory: int = 2 * GIB  # bytes for the volumes; larger images run in overlapping strips
    strip_overlap: int = 48  # rows of context above and below each strip
    # no strip longer than this many rows (triggers of a transposed line-scan stack; 0 = as the memory allows):
    # the strips are tasks that several processes match at once, and they do not depend on how many there are;
    # 2500: a worker's first strip, whose fresh memory is slow to touch, is half that of 5000 and more strips
    # reuse its arrays (20 000 triggers: 8.1-8.6 s against 9.4-9.7 s, 3.7 % of the work in overlaps)
    strip_length: int = 2500
    workers: int = 0  # processes that match the strips (0 = one per core, 1 inside a pinned worker)
    opencv_mode: str = "hh"  # opencv backend: sgbm, hh, 3way, hh4
    block_size: int = 5  # opencv backend
    # significant bits of the stored grey values (8..16), 0 = from the images (ici_cli.levels): every
    # grey-level constant above assumes 0..255, so deeper images are put on that scale first
    bit_depth: int = 0
    # pairs: measure how far the views' rows are apart at the first match (a rectification is never exact) and,
    # from 0.15 px, match again with the other view moved by that much (ici_cli.match.alignment); several
    # views: measure each one's offset, and report it only (a line-scan stack's drift is its calibration's)
    align_rows: bool = True

    @property
    def labels(self) -> np.ndarray:
        """Disparities (px) of the labels, shape (D,)."""
        count = int(np.floor((self.max_disparity - self.min_disparity) / self.disparity_step + 1e-9)) + 1
        return self.min_disparity + self.disparity_step * np.arange(count)


@dataclass
class MatchResult:
    """Maps of the reference image, each (H, W)."""

    disparity: np.ndarray
    valid: np.ndarray
    score: np.ndarray
    confidence: np.ndarray
    validity: np.ndarray | None = None  # uint16 code per pixel, why it is (in)valid (ici_cli.match.validity)
    timings_s: dict = field(default_factory=dict)
    strips: int = 1
    grey_levels: GreyLevels | None = None  # how the inputs' values were put on the 8-bit scale
    cost: str = ""  # the matching cost used (what cost="auto" chose)
    # px across the epipolar lines (ici_cli.match.alignment): the other view was moved by row_offset_px before
    # the match (0.0: not moved); row_offset_measured_px is what the first match measured (None: not measured)
    row_offset_px: float | None = None
    row_offset_measured_px: float | None = None
    # multi-view: each view's offset across the epipolar lines and its slope against the baselines (measured only)
    view_drift: object = None  # ici_cli.match.alignment.ViewDrift
    # pairs with cost="auto": how the other view's grey levels relate to the reference's at the matched pixels
    # and whether it was matched again corrected (ici_cli.match.radiometry.GreyLevelFit)
    radiometry: object = None
    # multi-view, coarse to fine: each view's weight (1: as clean as the others; the lowest over the strips)
    view_weights: list | None = None


#: grey levels (8-bit scale): views whose grey-level quantiles differ by more than this do not share their
#: radiometry (another exposure, gain, tone curve, vignetting or lighting). Same-camera pairs stay within 6
#: (Middlebury v2: 1.0–5.8, Motorcycle im0/im1 6.0); another exposure or lighting gives 58–62, each change of the
#: radiometric sweep 13 or more (docs/benchmarks.md).
RADIOMETRY_TOLERANCE = 8.0


def radiometric_difference(reference: np.ndarray, others: list[np.ndarray]) -> float:
    """The largest difference, in grey levels of the 8-bit scale, between the 5 %, 10 % … 95 % quantiles of the
    reference's grey levels and those of any other view, over the pixels where both have data (not 0): 0 for
    views with the same radiometry whatever the scene's parallax (a shift hardly changes a histogram), large for
    another exposure, gain, tone curve, vignetting or lighting.

    0 is "no data" in a rectified stack — a view's triggers before the capture began, up to 30 % of a short
    capture's outer views, where the reference sees other parts of the scene — and clipped black elsewhere:
    neither says anything about the radiometry.
    """
    from ici_cli.match.costs import grey

    quantiles = np.linspace(0.05, 0.95, 19)
    # every k-th row and column, at most ~1 Mpx: the same quantiles to a fraction of a grey level, and a
    # 20 000-trigger stack's nine views cost 0.1 s instead of 0.6 (k rounded up: 8.4 Mpx took every 2nd, 2.1 Mpx)
    k = max(1, int(np.ceil(np.sqrt(reference.shape[0] * reference.shape[1] / 1e6))))

    def sampled(image):
        part = image[::k, ::k]
        if part.dtype == np.uint8 and part.ndim == 2:  # already its grey levels: no float copy rounded back
            return part
        return np.clip(np.round(grey(part)), 0, 255).astype(np.uint8)

    def levels(values):
        cumulative = np.cumsum(np.bincount(values, minlength=256)) / values.size
        return np.interp(quantiles, cumulative, np.arange(256))

    ref = sampled(reference)
    largest = 0.0
    for other in others:
        g = sampled(other)
        both = (ref > 0) & (g > 0)
        if both.sum() < 100:
            continue
        largest = max(largest, float(np.max(np.abs(levels(g[both]) - levels(ref[both])))))
    return largest


def concrete_cost(params: "MatchParameters", reference: np.ndarray, others: list[np.ndarray]) -> "MatchParameters":
    """``params`` with ``cost="auto"`` replaced by the cost these images need (images on the 8-bit scale).

    AD-census adds the absolute difference of grey levels to census and is the more accurate where the views
    agree on grey levels (Middlebury v2: Tsukuba 3.1 against 4.7 % bad-1); census compares only their order,
    so it is unchanged by any monotone change between the views (Hirschmüller and Scharstein 2009 found it
    the most robust cost under radiometric differences; here AD-census moved by up to 19 points of bad-1
    under a change of one view, census by under 1 where nothing saturates). So: AD-census where the views'
    :func:`radiometric_difference` is within RADIOMETRY_TOLERANCE, census otherwise.
    """
    if params.cost != "auto":
        return params
    same = radiometric_difference(reference, others) <= RADIOMETRY_TOLERANCE
    return replace(params, cost="ad_census" if same else "census")


def views_cost(params: "MatchParameters", reference: np.ndarray, others: list[np.ndarray],
               baselines: list[float]) -> "MatchParameters":
    """:func:`concrete_cost` for several views: census for a coarse-to-fine search, whatever the histograms say.

    There the cost only has to find the basin of each pixel on the coarse grid; the refinement that follows
    compares the views locally normalised, so a gain or offset between them does not reach it. AD-census's
    absolute difference gained nothing there and is what a view's own lighting breaks without moving its
    histogram: on HCI antinous's centre row (9 views) census gives BadPix(0.07) 5.88 % against AD-census's
    5.98, the column 5.49 against 5.87, the line-scan sample's steps 0.8 against 1.1 µm RMS, and with each view
    of the row under its own ±10 % lighting gradient census 6.17 %, AD-census 7.38 (docs/benchmarks.md).
    """
    from ici_cli.match.coarse_to_fine import uses_coarse_to_fine

    if params.cost == "auto" and uses_coarse_to_fine(params, baselines):
        return replace(params, cost="census")
    return concrete_cost(params, reference, others)


#: the maps of a MatchResult, in its field order
MAPS = ("disparity", "valid", "score", "confidence", "validity")

#: name -> function(reference, other, params, masks=None) -> MatchResult
BACKENDS: dict[str, Callable] = {}


def register_backend(name: str):
    def decorate(function: Callable) -> Callable:
        BACKENDS[name] = function
        return function

    return decorate


def check_pair(reference: np.ndarray, other: np.ndarray, params: MatchParameters) -> None:
    """Raise ValueError (one line) for inputs no matcher can use."""
    for name, image in (("reference", reference), ("other", other)):
        if image.size == 0:
            raise ValueError(f"the {name} image is empty")
        if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
            raise ValueError(f"the {name} image must be (H, W) grey or (H, W, 3) colour, got shape {image.shape}")
        if np.issubdtype(image.dtype, np.floating) and not np.all(np.isfinite(image)):
            raise ValueError(f"the {name} image contains NaN or infinity")
    if reference.shape[:2] != other.shape[:2]:
        raise ValueError(f"image sizes differ: {reference.shape[1]}x{reference.shape[0]} and "
                         f"{other.shape[1]}x{other.shape[0]}")
    if params.max_disparity < params.min_disparity:
        raise ValueError(f"max disparity {params.max_disparity} is below min disparity {params.min_disparity}")
    if params.disparity_step <= 0:
        raise ValueError(f"disparity step must be positive, got {params.disparity_step}")
    width = reference.shape[1]
    if max(abs(params.min_disparity), abs(params.max_disparity)) >= width:
        raise ValueError(f"disparity range {params.min_disparity:g}..{params.max_disparity:g} is wider than "
                         f"the image ({width} px)")


def match_pair(reference: np.ndarray, other: np.ndarray, params: MatchParameters = MatchParameters(), *,
               backend: str = "numpy", transpose: bool = False, masks: Masks | None = None) -> MatchResult:
    """Match a rectified pair; ``transpose`` matches a vertical pair (other camera below the reference).

    ``masks``: where each image has data (ici_cli.match.validity.Masks, in the images' orientation).
    Returns maps in the orientation of the input images, with the validity code of every pixel.
    """
    load_backends()
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r} (known: {', '.join(sorted(BACKENDS))})")
    if transpose:
        reference, other = transpose_image(reference), transpose_image(other)
        masks = masks.transposed() if masks is not None else None
    check_pair(reference, other, params)
    reference, other = _same_channels(reference, other)
    levels = grey_levels([reference, other], bits=params.bit_depth)
    reference, other = on_8bit_scale(reference, levels), on_8bit_scale(other, levels)
    chosen = params.cost == "auto"
    params = concrete_cost(params, reference, [other])
    start = time.perf_counter()
    result = _matched(BACKENDS[backend], reference, other, params, masks)
    seen, seen_masks = other, masks  # the other view (and masks) as the match saw them
    if params.align_rows:
        result, seen, seen_masks = _aligned(BACKENDS[backend], reference, other, params, masks, result)
    if chosen and backend == "numpy":
        result, params = _with_grey_levels_fitted(BACKENDS[backend], reference, seen, params, seen_masks, result)
    result.validity = _codes(reference, result, params)
    result.timings_s["match"] = round(time.perf_counter() - start, 4)
    result.grey_levels, result.cost = levels, params.cost if backend == "numpy" else ""
    return _transposed_back(result) if transpose else result


def _same_channels(reference: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A grey view and a colour view (a monochrome camera beside a colour one): the colour view as its luma,
    so that both are compared on the same grey levels."""
    from ici_cli.match.costs import grey

    def luma(image):  # in the image's own type and scale (its bit depth is read from it)
        value = grey(image)
        return value if np.issubdtype(image.dtype, np.floating) else np.rint(value).astype(image.dtype)

    if reference.ndim == other.ndim:
        return reference, other
    return (luma(reference), other) if reference.ndim == 3 else (reference, luma(other))


def _matched(matcher: Callable, reference: np.ndarray, other: np.ndarray, params: MatchParameters,
             masks: Masks | None) -> MatchResult:
    """One backend's match of a pair, its pixels whose match lands on the other view's masked data invalid."""
    result = matcher(reference, other, params, masks=masks)
    if masks is not None and masks.other is not None:
        # the final filters move a few pixels next to a masked band by a pixel: their match is checked again
        from ici_cli.match.validity import BIT, mask_reasons

        lands = (mask_reasons(result.disparity, Masks(None, masks.other)) != 0) & result.valid
        result.valid = result.valid & ~lands
        result.validity = result.validity | np.where(lands, np.uint16(BIT["masked_other"]), np.uint16(0))
        result.confidence = np.where(lands, np.float32(0), result.confidence)
    return result


#: re-alignments of a pair at most: a pair far off matches poorly at first, and its first measure falls short
#: (a pair moved by 1 px: 0.5–1.0 px measured); after the first the view is resampled anyway, so the later
#: rounds follow the offset down to REALIGNMENT_TOLERANCE px
ALIGNMENT_ROUNDS = 3
REALIGNMENT_TOLERANCE = 0.05


def _aligned(matcher: Callable, reference: np.ndarray, other: np.ndarray, params: MatchParameters,
             masks: Masks | None, result: MatchResult) -> tuple[MatchResult, np.ndarray, Masks | None]:
    """(``result``, ``other``, ``masks``), or the pair matched again with the other view moved across the rows
    by the offset its match measures (ici_cli.match.alignment), while that offset is above
    ROW_OFFSET_TOLERANCE, with the moved view and masks the match saw.

    A re-match is kept only where its matched pixels cost less on average than before, on the pixels both
    matched (the same cost function, so the two are comparable): a measure misled by a poor match cannot make
    the result worse.
    ``result.row_offset_px`` is the offset applied (0.0 where none) and ``row_offset_measured_px`` the
    first measure.
    """
    from ici_cli.match.alignment import ROW_OFFSET_TOLERANCE, resample_mask_rows, resample_rows, row_offset

    start = time.perf_counter()
    applied, measured, current = 0.0, None, other  # current: the other view moved by what is applied
    current_masks = masks
    before = None  # (applied, residual) of the round before
    for _ in range(ALIGNMENT_ROUNDS):
        offset = row_offset(reference, current, result.disparity, result.valid, window=tuple(params.census_window))
        if offset is None:
            break
        residual = offset.offset_px
        measured = residual if measured is None else measured
        if abs(residual) < (REALIGNMENT_TOLERANCE if applied else ROW_OFFSET_TOLERANCE):
            break
        trial = applied + residual
        if before is not None and before[1] != residual:
            # a match made at the wrong offset leans towards it, so each measure falls short by a share that
            # stays about the same: the secant through the last two rounds finds where the residual is zero
            # (a chessboard pair moved by 0.6 px: measures 0.27, 0.13, 0.06 one after the other)
            slope = (residual - before[1]) / (applied - before[0])
            if -1.0 <= slope <= -0.2:
                trial = applied - residual / slope
        moved = Masks(masks.reference, resample_mask_rows(masks.other, trial)) if masks is not None else None
        view = resample_rows(other, trial)
        again = _matched(matcher, reference, view, params, moved)
        if not _costs_less(again, result):
            break
        before = (applied, residual)
        result, applied, current, current_masks = again, trial, view, moved
    result.timings_s["row_alignment"] = round(time.perf_counter() - start, 4)
    result.row_offset_px = round(applied, 3)
    result.row_offset_measured_px = None if measured is None else round(measured, 3)
    return result, current, current_masks


def _with_grey_levels_fitted(matcher: Callable, reference: np.ndarray, other: np.ndarray, params: MatchParameters,
                             masks: Masks | None, result: MatchResult) -> tuple[MatchResult, MatchParameters]:
    # ``other`` and ``masks``: as ``result``'s match saw them (moved across the rows where it was re-aligned)
    """(``result``, ``params``), or the pair matched again with AD-census and the other view's grey levels
    corrected by a smooth local gain and offset fitted at the pixels ``result`` paired, where that fit explains
    the views' difference (ici_cli.match.radiometry). ``result.radiometry`` records the fit."""
    from ici_cli.match.radiometry import fit_grey_levels

    start = time.perf_counter()
    fitted = fit_grey_levels(reference, other, result.disparity, result.valid)
    if fitted is None:
        return result, params
    fit, corrected = fitted
    if fit.worth_a_second_match:
        # the corrected views share their grey levels: AD-census, whichever cost the histograms chose
        params = replace(params, cost="ad_census")
        again = _matched(matcher, reference, corrected, params, masks)
        again.row_offset_px, again.row_offset_measured_px = result.row_offset_px, result.row_offset_measured_px
        again.timings_s = {**result.timings_s, **{f"corrected {k}": v for k, v in again.timings_s.items()}}
        result, fit = again, replace(fit, corrected=True)
    result.radiometry = fit
    result.timings_s["grey_level_fit"] = round(time.perf_counter() - start, 4)
    return result, params


def _costs_less(again: MatchResult, result: MatchResult) -> bool:
    """Whether ``again`` matches at a lower mean cost (score, 0..1) than ``result`` on the pixels valid in both.

    On the same pixels: a better-aligned match passes more pixels through its checks, and the ones it gains are
    the harder ones, so its mean over its own valid pixels rose while it fitted better (the chessboard pair of
    OpenCV's set moved by 0.6 px, AD-census: 33 % → 36 % valid, mean cost 0.2799 → 0.2815, on the common pixels
    0.2799 → 0.2740), and the re-alignment was refused."""
    both = again.valid & result.valid
    if not both.any():
        return False
    return float(np.mean(again.score[both])) < float(np.mean(result.score[both]))


def _codes(reference: np.ndarray, result: MatchResult, params: MatchParameters) -> np.ndarray:
    """The backend's reasons completed into every pixel's validity code (border, low texture, filled)."""
    from ici_cli.match.costs import grey
    from ici_cli.match.validity import validity_codes

    reasons = result.validity if result.validity is not None else np.zeros(result.valid.shape, np.uint16)
    return validity_codes(grey(reference), result.disparity, result.valid, reasons, tuple(params.census_window))


def match_views(reference: np.ndarray, others: list[np.ndarray], baselines: list[float],
                params: MatchParameters = MatchParameters(), *, transpose: bool = False) -> MatchResult:
    """Match a reference view against several views along one axis (NumPy backend).

    ``baselines`` are each view's baseline relative to the unit in which the disparity range is given
    (view k sees the reference pixel x at x − d·b_k); the cost of a disparity is the mean of the
    per-view costs at disparity × baseline (fractional shifts interpolated), then SGM on the mean.
    ``transpose`` handles views stacked vertically (a light-field column).
    """
    from ici_cli.match.numpy_backend import match_views_numpy

    if len(others) != len(baselines) or not others:
        raise ValueError(f"need one baseline per view: {len(others)} views, {len(baselines)} baselines")
    if any(b == 0 for b in baselines):
        raise ValueError("a view with baseline 0 is the reference itself; leave it out")
    for other in others:  # (the checks see the problem's orientation: views, no copies)
        check_pair(*((np.swapaxes(reference, 0, 1), np.swapaxes(other, 0, 1)) if transpose else (reference, other)),
                   params)
    width = reference.shape[0 if transpose else 1]
    limit = max(abs(params.min_disparity), abs(params.max_disparity)) * max(abs(b) for b in baselines)
    if limit >= width:
        raise ValueError(f"disparity range × baseline reaches {limit:g} px, wider than the image ({width} px)")
    levels = grey_levels([reference, *others], bits=params.bit_depth)
    reference, others = on_8bit_scale(reference, levels), [on_8bit_scale(o, levels) for o in others]
    params = views_cost(params, reference, others, baselines)
    start = time.perf_counter()
    # a transposed stack is long along x (the triggers): its strips are cut across x, each transposed in its
    # worker (the images' rows), and the maps and their validity codes come back in the images' orientation
    result = match_views_numpy(reference, list(others), [float(b) for b in baselines], params, transposed=transpose,
                               codes=True)
    if params.align_rows:
        result.view_drift = _view_drift(reference, others, baselines, result, params, transpose)
    result.timings_s["match"] = round(time.perf_counter() - start, 4)
    result.grey_levels, result.cost = levels, params.cost
    return result


def _view_drift(reference, others, baselines, result: MatchResult, params: MatchParameters, transpose: bool):
    """The views' offsets across the epipolar lines (ici_cli.match.alignment.view_drift), measured on the middle
    DRIFT_SPAN rows of the images, the triggers of a line-scan stack in either orientation (cut before a vertical
    stack is transposed: a long capture is never copied whole, and a drift of the transport is the same all
    along it)."""
    from ici_cli.match.alignment import DRIFT_SPAN, view_drift

    start = time.perf_counter()
    a = max(0, (reference.shape[0] - DRIFT_SPAN) // 2)
    part = np.s_[a: a + DRIFT_SPAN]

    def problem(image):
        image = image[part]
        return transpose_image(image) if transpose else np.ascontiguousarray(image)

    drift = view_drift(problem(reference), [problem(o) for o in others], list(baselines), problem(result.disparity),
                       problem(result.valid), window=tuple(params.census_window))
    result.timings_s["view_drift"] = round(time.perf_counter() - start, 4)
    return drift


def _transposed_back(result: MatchResult) -> MatchResult:
    """Maps of a transposed (vertical) problem, returned to the orientation of the input images."""
    for name in MAPS:
        if getattr(result, name) is not None:
            setattr(result, name, transpose_image(getattr(result, name)))
    return result


def transpose_image(image: np.ndarray | None) -> np.ndarray | None:
    """``image`` (H, W[, C]) as a contiguous (W, H[, C]) array (OpenCV's cache-blocked transpose where it can,
    3× NumPy's strided copy); None stays None."""
    import cv2

    if image is None:
        return None
    if image.ndim == 2 and image.dtype in (np.uint8, np.uint16, np.float32):
        return cv2.transpose(np.ascontiguousarray(image))
    if image.dtype == bool:
        return transpose_image(image.view(np.uint8)).view(bool)
    return np.ascontiguousarray(np.swapaxes(image, 0, 1))


def load_backends() -> dict[str, Callable]:
    from ici_cli.match import numpy_backend, opencv_backend  # noqa: F401  (they register themselves)

    return BACKENDS
