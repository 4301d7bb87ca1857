"""Coarse-to-fine multi-view matching, the design of the AIT Inline Computational Imaging chain (Blaschitz
et al.): discrete multi-view matching with depth regularisation on a coarse label grid, then a continuous
refinement of every pixel around its coarse label.

* **Coarse:** labels one pixel of the widest view's shift apart. Each view's census is computed once and
  shifted by whole pixels (the nearest whole shift for narrower views), so no image is resampled per
  label; SGM regularises the coarse volume. Its cost and time do not depend on the precision asked.
* **Fine:** Gauss–Newton (Lucas–Kanade) on the multi-view photometric residual of locally normalised
  images (zero mean, unit contrast in a Gaussian window, so a gain or offset between views cancels; a
  narrower window next to the start's depth edges), summed over a Gaussian window, with the views on each
  side of the reference kept apart: where one side fits much worse (an occlusion, a highlight) only the
  other side's views are used. Every view's linearised residual is weighted by its baseline², so a wide
  view pins the disparity finer. The slope in the linearisation is the mean of the reference's and the
  side's views' slopes (a template gradient, as in inverse-compositional Lucas–Kanade), not each view's
  own: a noisy slope squared inflates the normal equations' J·J and shortens every step (errors in
  variables), which left each pixel short of its match, biased towards its whole-pixel start. The views
  are sampled by cubic B-spline interpolation, and each pixel next to a depth edge of the start keeps the
  iterate (the start included) that fits best right at the pixel, since the window straddles the edge there.

Disparities are in px of the unit baseline: view k sees the reference pixel x at x − d·b_k (same row).
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ici_cli import progress
from ici_cli.match import MatchParameters
from ici_cli.threads import worker_threads

#: local contrast floor of the normalised images, grey levels: below it noise is not amplified
CONTRAST_FLOOR = 2.0
#: σ (px) of the window in which each iterate's fit is judged (the best iterate is kept next to depth edges)
FIT_SIGMA = 1.0
#: the best iterate is kept within this many refinement windows' σ of a depth edge of the start; elsewhere the
#: last Gauss-Newton iterate. Judged everywhere, the choice between iterates whose fits differ by noise alone
#: sent low-contrast pixels back to the coarse start: HCI antinous BadPix(0.07) 6.33 / 6.26 % (row / column)
#: with the choice everywhere, 5.98 / 5.87 % within 1σ of the edges, 6.09 / 5.99 % within 3σ, the pixels at
#: the edges as before (2.82 / 2.87 % against 2.81 / 2.87 %)
SELECT_BAND = 1.0
#: a pair's refinement stays within this many labels of the discrete result
PAIR_CHANGE = 0.5
#: rows or columns (along the strips) per tile of the weighted median after the refinement, at most the
#: strips' overlap less the filter's radius, so that every kept pixel's tile lies inside its strip (its bins,
#: 256 per tile, are then the same in a strip as in the whole image)
DENOISE_TILE = 40
#: ``search="auto"`` searches coarse to fine from this many views (besides the reference), on both sides of it
AUTO_MIN_VIEWS = 4
#: a side of the views is used alone where its mean residual is below this fraction of the other side's
SIDE_RATIO = 0.5
#: σ (px) of the normalisation next to a depth edge of the start (neighbours more than one px of the widest
#: view's shift apart), instead of the refinement's normalise_sigma, and the σ (px) its weight fades over
EDGE_NORMALISE_SIGMA = 1.0
EDGE_FADE_SIGMA = 1.5


def coarse_parameters(params: MatchParameters, baselines: list[float]) -> MatchParameters:
    """The coarse search's parameters: labels one px of the widest view apart, covering the asked range
    with one label to spare on each side; P1/P2 as given (they are per label step)."""
    step = 1.0 / max(abs(b) for b in baselines)
    low = (np.floor(params.min_disparity / step) - 1) * step
    high = (np.ceil(params.max_disparity / step) + 1) * step
    return dataclasses.replace(params, min_disparity=float(low), max_disparity=float(high), disparity_step=step,
                               median=3, denoise="none", fill=True)


def uses_coarse_to_fine(params: MatchParameters, baselines: list[float]) -> bool:
    """Whether ``params.search`` asks for the coarse-to-fine search for these views."""
    if params.search not in ("auto", "full", "coarse-to-fine"):
        raise ValueError(f"unknown search {params.search!r} (known: auto, full, coarse-to-fine)")
    if params.search == "auto":
        # worth it where the labels are finer than the coarse grid (sub-pixel light-field and line-scan labels)
        # and the views are enough for the per-pixel refinement to beat SGM over the fine labels: with fewer
        # than AUTO_MIN_VIEWS, or all on one side of the reference, it is noisier (HCI antinous, BadPix(0.07)
        # against the full search: one view 24 % vs 18 %, two views on one side 23 vs 17, eight 7.5 vs 8.4)
        finer = params.disparity_step < 1.0 / max(abs(b) for b in baselines) - 1e-12
        both_sides = min(baselines) < 0 < max(baselines)
        return finer and both_sides and len(baselines) >= AUTO_MIN_VIEWS
    return params.search == "coarse-to-fine"


def edge_aware_normalised(reference: np.ndarray, others: list[np.ndarray], baselines: list[float],
                          start: np.ndarray, sigma: float, *,
                          edges: np.ndarray | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """The images :func:`normalised` over σ ``sigma`` px, and over EDGE_NORMALISE_SIGMA within 3σ of a depth
    edge of the ``start`` disparity (H, W), blended smoothly. ``edges``: :func:`depth_edges` of ``start`` where
    the caller has them already.

    Next to a depth edge the normalisation window of each view holds a different mix of the two surfaces (the
    near one shifts further), so the normalised views disagree there even at the right disparity, and the
    refinement pulled the stage next to a coin up by 100–200 µm within 0.25 mm of its edge (σ 3 px). A narrow
    window there keeps the views comparable (+40 µm), while the wide one elsewhere keeps the noise down. Each
    view takes the blend weight of the reference pixel it sees, x + d·b at its own x (the start's disparity
    at x: the weight is smooth and the edge band wider than the shift).
    """
    import cv2

    h, w = start.shape
    d = np.asarray(start, np.float32)
    widest = max(abs(b) for b in baselines)
    jump = depth_edges(d, baselines) if edges is None else edges
    if not jump.any():
        return normalised(reference, sigma), [normalised(o, sigma) for o in others]
    radius = int(np.ceil(3 * sigma))
    band = cv2.dilate(jump.astype(np.uint8), np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
    weight = cv2.GaussianBlur(band.astype(np.float32), (0, 0), EDGE_FADE_SIGMA, borderType=cv2.BORDER_REFLECT)

    # the narrow normalisation only where some view's weight is above zero: columns of the band's support,
    # spread by the widest shift (a view takes the weight of the reference pixel it sees), each run of them
    # normalised with a margin that holds both of the narrow window's blurs, so its values are those of
    # the whole image (a line-scan strip's depth edges lie in a few runs of its thousands of triggers)
    reach = int(np.ceil(float(np.max(np.abs(d))) * widest)) + 1
    needed = cv2.dilate((weight.max(axis=0) > 0).astype(np.uint8)[None, :], np.ones((1, 2 * reach + 1), np.uint8))[0]
    runs = _runs(needed.astype(bool), gap=4 * NARROW_MARGIN)
    columns = np.arange(w, dtype=np.float32)[None, :]

    def blend(image, near_edge):
        wide = normalised(image, sigma)
        for c0, c1 in runs:
            a, b = max(0, c0 - NARROW_MARGIN), min(w, c1 + NARROW_MARGIN)
            narrow = normalised(image[:, a:b], EDGE_NORMALISE_SIGMA)[:, c0 - a: c1 - a]
            part = wide[:, c0:c1]
            part += near_edge(c0, c1) * (narrow - part)
        return wide

    def view_weight(b):
        def near_edge(c0, c1):
            seen = np.clip(np.round(columns[:, c0:c1] + d[:, c0:c1] * np.float32(b)), 0, w - 1).astype(np.int64)
            return np.take_along_axis(weight, seen, axis=1)
        return near_edge

    views = [blend(other, view_weight(b)) for other, b in zip(others, baselines)]
    return blend(reference, lambda c0, c1: weight[:, c0:c1]), views


#: columns of context on each side of a run normalised over EDGE_NORMALISE_SIGMA: both of its blurs' support
#: (OpenCV's float Gaussian kernel has a radius of 4σ), so the run's values are those of the whole image
NARROW_MARGIN = 2 * int(np.ceil(4 * EDGE_NORMALISE_SIGMA)) + 2


def depth_edges(disparity: np.ndarray, baselines: list[float]) -> np.ndarray:
    """Pixels (H, W) bool on either side of a jump of ``disparity`` between neighbours (along either axis) by
    more than one px of the widest view's shift: the depth edges of a coarse start."""
    d = np.asarray(disparity, np.float32)
    limit = 1.0 / max(abs(b) for b in baselines)
    jump = np.zeros(d.shape, bool)
    across = np.abs(np.diff(d, axis=1)) > limit
    along = np.abs(np.diff(d, axis=0)) > limit
    jump[:, :-1] |= across
    jump[:, 1:] |= across
    jump[:-1, :] |= along
    jump[1:, :] |= along
    return jump


def _runs(mask: np.ndarray, gap: int) -> list[tuple[int, int]]:
    """[start, stop) of the runs of True in a 1-D ``mask``, runs less than ``gap`` apart merged."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    runs: list[tuple[int, int]] = []
    for start, stop in zip(edges[::2], edges[1::2]):
        if runs and start - runs[-1][1] < gap:
            runs[-1] = (runs[-1][0], int(stop))
        else:
            runs.append((int(start), int(stop)))
    return runs


def normalised(image: np.ndarray, sigma: float, *, along_rows: bool = False,
               textured: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Zero-mean, unit-contrast grey image in a Gaussian window of ``sigma`` px (float32, same shape).

    ``along_rows``: the window along each row alone (rows picked out of an image, each on its own);
    ``textured``: also return where the image has contrast of its own above the floor (H, W) bool (blank
    parts, no data, have none)."""
    import cv2

    from ici_cli.match.costs import grey

    window = (0, 1) if along_rows else (0, 0)  # a kernel one row high, or σ both ways
    g = grey(image)
    centred = g - cv2.GaussianBlur(g, window, sigma, borderType=cv2.BORDER_REFLECT)
    contrast = cv2.GaussianBlur(centred * centred, window, sigma, borderType=cv2.BORDER_REFLECT)
    floor = np.float32(CONTRAST_FLOOR ** 2)
    has_contrast = contrast > floor if textured else None
    contrast += floor  # in place: these are whole strips of megapixels
    np.sqrt(contrast, out=contrast)
    centred /= contrast
    return (centred, has_contrast) if textured else centred


#: the cubic B-spline's interpolation prefilter, √3·z^|k| with z = √3 − 2, truncated where |z|^k < 1e-4
_POLE = np.sqrt(3.0) - 2.0
_PREFILTER = (np.sqrt(3.0) * _POLE ** np.abs(np.arange(-7, 8))).astype(np.float32)


def _spline_rows(image: np.ndarray) -> np.ndarray:
    """The cubic B-spline of every row (so that it interpolates the samples) as the four polynomial
    coefficients a0…a3 of each interval [x, x + 1): value(x + t) = a0 + a1·t + a2·t² + a3·t³, (H, W, 4).

    One column is replicated on the left and two on the right before the intervals are formed (W + 3 − 3 = W
    intervals per row, one per pixel), and the four coefficients of an interval lie side by side: sampling is
    then one look-up of four values and a Horner step, instead of four taps weighted by four cubics.
    """
    import cv2

    coefficients = _spline_coefficients(image)
    # the uniform cubic B-spline's basis matrix applied to the taps x − 1 … x + 2, each row of it one 4-tap
    # filter (OpenCV's, in one pass each instead of NumPy's temporaries; replicated edges)
    return cv2.merge([cv2.filter2D(coefficients, -1, tap[None, :], anchor=(1, 0), borderType=cv2.BORDER_REPLICATE)
                      for tap in _BASIS])


#: the four polynomial coefficients of an interval from the spline coefficients at x − 1, x, x + 1, x + 2
_BASIS = np.array([[1, 4, 1, 0], [-3, 0, 3, 0], [3, -6, 3, 0], [-1, 3, -3, 1]], np.float32) / np.float32(6)


def _spline_sample(spline: np.ndarray, rows: np.ndarray, x: np.ndarray, width: int, *, slopes: bool = True):
    """Values and x-derivatives (None unless ``slopes``) of an image (``_spline_rows``, (H, W, 4)) at columns
    ``x`` (H, W) of each row; ``rows`` (H, W) float32: each pixel's row index, 0 … H − 1.

    Cubic B-spline interpolation: its error on textured images is a fraction of a cubic convolution's
    (Keys or OpenCV's remap), whose fraction-dependent blur would pull sub-pixel shifts towards whole
    pixels. Columns outside 0..W−1 take the nearest edge's interval (extrapolated)."""
    import cv2

    x0 = np.floor(x)
    np.clip(x0, 0, width - 1, out=x0)
    t = x - x0
    # the four coefficients of each pixel's interval gathered by OpenCV's nearest-neighbour remap at whole
    # columns (exact), a quarter of the time of four NumPy takes and their flat indices
    a0, a1, a2, a3 = cv2.split(cv2.remap(spline, x0, rows, cv2.INTER_NEAREST))
    value = a3 * t
    value += a2
    value *= t
    value += a1
    value *= t
    value += a0
    if not slopes:
        return value, None
    slope = a3 * (3.0 * t)
    slope += 2.0 * a2
    slope *= t
    slope += a1
    return value, slope


def _spline_coefficients(image: np.ndarray) -> np.ndarray:
    """The cubic B-spline coefficients of every row (the interpolation prefilter, reflected edges)."""
    import cv2

    return cv2.filter2D(np.ascontiguousarray(image, np.float32), -1, _PREFILTER[None, :],
                        borderType=cv2.BORDER_REFLECT)


def _spline_slope(image: np.ndarray) -> np.ndarray:
    """x-derivative (H, W) of each row's interpolating cubic B-spline (``_spline_rows``) at its samples."""
    import cv2

    # (c[x + 1] − c[x − 1]) / 2: the a1 row of _BASIS, with the same replicated edges
    return cv2.filter2D(_spline_coefficients(image), -1, _BASIS[1][None, :], anchor=(1, 0),
                        borderType=cv2.BORDER_REPLICATE)


#: pixels per tile of the refinement (each tile in one thread, its windows summed over the whole tile), and the
#: widest tile in columns
TILE_PIXELS = 1 << 17
TILE_COLUMNS = 1 << 13
#: pixels per block of rows in which a tile's views are sampled and summed: the dozen float32 temporaries of a
#: view's samples then stay near the core (a tile at once is 2.2× slower, bound by the shared cache), and the two
#: dozen NumPy and OpenCV calls per view and block cost little against their work (a 2500-trigger strip's
#: refinement 0.51 s with blocks of 16k pixels, 0.47–0.48 s with 32k or 48k, 0.57 s with 8k; the same result)
BLOCK_PIXELS = 1 << 15


def refine(reference: np.ndarray, others: list[np.ndarray], baselines: list[float], disparity: np.ndarray,
           *, low: float, high: float, iterations: int = 2, window_sigma: float = 2.0,
           normalise_sigma: float = 3.0, occlusion: str = "sides", max_change: float | None = None,
           reliability: list[float] | None = None) -> np.ndarray:
    """Continuous refinement of ``disparity`` (H, W) px by Gauss–Newton on the views' residuals.

    Parameters
    ----------
    reference, others : ndarray, shape (H, W) or (H, W, 3)
        Grey levels on the 8-bit scale; view k sees the reference pixel x at x − d·baselines[k].
    disparity : ndarray, shape (H, W)
        Start (the coarse result, finite everywhere).
    low, high : float
        The disparity range (px): refined values are kept inside it.
    max_change : float, optional
        Refined values stay within this many px of the start (a pair's discrete match is right to half a
        label where it is right at all; the refinement only moves it inside that).
    iterations, window_sigma, normalise_sigma
        Gauss–Newton steps; σ (px) of the window the residuals are summed over and of the normalisation.
    occlusion : {"sides", "none"}
        "sides": where the views on one side of the reference fit much worse, use the other side's alone.
    reliability : list of float, optional
        Each view's weight (:func:`view_weights`); measured here at the start where not given.

    Returns
    -------
    disparity : ndarray (H, W) float32

    The image is refined in tiles of columns with a margin that holds the largest shift and the windows'
    support, each tile in one thread: the result is the same for any number of threads and tile order.
    """
    import cv2

    h, w = disparity.shape
    # where each pixel chooses between the iterates: near the start's depth edges (SELECT_BAND)
    edges = depth_edges(disparity, baselines)
    radius = int(np.ceil(SELECT_BAND * window_sigma))
    select = cv2.dilate(edges.astype(np.uint8), np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)).astype(bool)
    weights = view_weights(reference, others, baselines, disparity) if reliability is None else reliability
    # normalised once over the whole image (each tile then sees the same values as without tiles)
    reference, others = edge_aware_normalised(reference, others, baselines, disparity, normalise_sigma, edges=edges)
    sides = [[k for k, b in enumerate(baselines) if b < 0], [k for k, b in enumerate(baselines) if b > 0]]
    if occlusion != "sides" or not (sides[0] and sides[1]):
        sides = [list(range(len(baselines)))]
    widest = max(abs(b) for b in baselines)
    # a tile's margin holds the largest shift, the spline's taps and prefilter and the window's support
    margin = (int(np.ceil(max(abs(low), abs(high)) * widest)) + 3 + _PREFILTER.size // 2
              + int(np.ceil(3 * window_sigma)))
    # at most TILE_COLUMNS wide: OpenCV's remap, which samples the views, takes images under 32767 px a side (a
    # stack only a few rows high would otherwise make one tile of all its columns)
    width = min(max(64, TILE_PIXELS // max(h, 1)), TILE_COLUMNS)
    tiles = [(x0, min(x0 + width, w)) for x0 in range(0, w, width)]
    out = np.empty((h, w), np.float32)

    def run(tile):
        x0, x1 = tile
        a, b = max(0, x0 - margin), min(w, x1 + margin)
        d = _refine_tile(reference[:, a:b], [o[:, a:b] for o in others], baselines, disparity[:, a:b],
                            sides=sides, first_column=a, image_width=w, low=low, high=high, iterations=iterations,
                            window_sigma=window_sigma, max_change=max_change, select=select[:, a:b],
                            weights=weights)
        out[:, x0:x1] = d[:, x0 - a: x1 - a]

    with ThreadPoolExecutor(max_workers=worker_threads()) as pool:
        list(progress.steps(pool.map(run, tiles), what="refining", unit="tile", total=len(tiles)))
    return out


#: views whose residual at the start is within this factor of the cleanest view's count fully; a noisier view
#: (another camera's sensor, defocus, a lens out of adjustment) less (:func:`view_weights`). Clean
#: views differ by the scene alone: the sample's end views 1.5× its middle ones (they look at the parts from
#: further aside), antinous's 1.2×; one view with sensor noise of σ 10 grey levels 5.5×
VIEW_NOISE_TOLERANCE = 2.0


def view_weights(reference: np.ndarray, others: list[np.ndarray], baselines: list[float], start: np.ndarray,
                 normalise_sigma: float = 3.0) -> list[float]:
    """Each view's weight in the matching: 1 for views about as clean as the cleanest, less for a view whose
    residual against the reference at the ``start`` disparity (H, W) px is larger: the median |residual| of
    the views normalised along their rows (σ ``normalise_sigma`` px), on ~100k pixels of evenly spaced rows
    (a spread needs no more; the whole strip's normalisation took a tenth of its match), away from the start's
    depth edges and from a view's own blank part (no data there says nothing of its noise).

    Summed with equal weights, one noisy view of nine pulled the estimate towards its noise: on HCI antinous
    with one end view given sensor noise of σ 10 grey levels, BadPix(0.07) went 5.98 → 10.81 %. A view within
    VIEW_NOISE_TOLERANCE of the cleanest counts fully (clean views differ by the scene alone, and their results
    stay those of equal weights bit for bit); beyond it the weight falls as (tolerance × cleanest / its own)⁴.
    With the square (the inverse variance of the residual) a view with 5× the residual still counted 0.14: the
    sample's per-pixel height noise on the steps 16 µm RMS (equal weights 20.5, the clean capture 7.6) and
    antinous 7.01 %; with the fourth power 10 µm and 6.65 % (its 8 clean views alone: 6.61 %)."""
    import cv2

    if len(others) < 2:  # a view is as clean as the cleanest of one
        return [1.0] * len(others)
    start = np.nan_to_num(np.asarray(start, np.float32))
    h, w = start.shape
    rows = np.arange(0, h, max(1, int(round(h * w / 1e5))))
    d = start[rows]
    keep = ~depth_edges(d, baselines)
    ys, xs = np.mgrid[0:rows.size, 0:w].astype(np.float32)
    ref = normalised(reference[rows], normalise_sigma, along_rows=True)
    spreads = []
    for other, b in zip(others, baselines):
        view, textured = normalised(other[rows], normalise_sigma, along_rows=True, textured=True)
        x = xs - d * np.float32(b)
        seen = keep & (x >= 2) & (x <= w - 3) & _remap_rows(textured.astype(np.uint8), x, ys,
                                                            cv2.INTER_NEAREST).astype(bool)
        sample = _remap_rows(view, x, ys, cv2.INTER_CUBIC)
        spreads.append(float(np.median(np.abs(sample - ref)[seen])) if seen.sum() > 100 else np.nan)
    finite = [s for s in spreads if np.isfinite(s) and s > 0]
    if not finite:
        return [1.0] * len(others)
    cleanest = min(finite)
    return [1.0 if not np.isfinite(s) or s <= VIEW_NOISE_TOLERANCE * cleanest
            else float((VIEW_NOISE_TOLERANCE * cleanest / s) ** 4) for s in spreads]


#: output columns per call of OpenCV's remap in :func:`_remap_rows` (it takes images under 32767 px a side)
REMAP_COLUMNS = 1 << 14


def _remap_rows(image: np.ndarray, x: np.ndarray, rows: np.ndarray, interpolation: int) -> np.ndarray:
    """OpenCV's remap of ``image`` (R, W) at columns ``x`` (R, M) of rows ``rows`` (R, M; each output row reads
    one row of the image), edges replicated, in pieces of REMAP_COLUMNS output columns, each from the image's
    columns its samples and their taps reach: the same values as one remap, for rows of any length."""
    import cv2

    width = image.shape[1]
    if x.shape[1] <= REMAP_COLUMNS and width < 32767:
        return cv2.remap(image, x, rows, interpolation, borderMode=cv2.BORDER_REPLICATE)
    out = np.empty(x.shape, image.dtype)
    for c0 in range(0, x.shape[1], REMAP_COLUMNS):
        part = x[:, c0: c0 + REMAP_COLUMNS]
        # a cubic's taps reach floor(x) − 1 … floor(x) + 2; the piece's own edges are the image's where it has them
        lo = int(np.clip(np.floor(part.min()) - 3, 0, width - 1))
        hi = int(np.clip(np.ceil(part.max()) + 4, lo + 1, width))
        out[:, c0: c0 + part.shape[1]] = cv2.remap(np.ascontiguousarray(image[:, lo:hi]), part - np.float32(lo),
                                                    rows[:, c0: c0 + part.shape[1]], interpolation,
                                                    borderMode=cv2.BORDER_REPLICATE)
    return out


def _refine_tile(reference, others, baselines, disparity, *, sides, first_column, image_width, low, high,
                 iterations, window_sigma, max_change, select, weights):
    """:func:`refine` on a tile of columns ``first_column`` … of an image ``image_width`` wide
    (``reference`` and ``others`` already normalised); ``select`` (H, W) bool: the pixels that keep their best
    fitting iterate (elsewhere the last one)."""
    import cv2

    h, w = disparity.shape
    ref = reference
    splines = [_spline_rows(o) for o in others]
    # a view whose every possible sample lies inside the image needs no mask (most tiles of a long capture)
    reach = [(first_column - max(low * b, high * b), first_column + w - 1 - min(low * b, high * b))
             for b in baselines]
    whole = [lo >= 0 and hi <= image_width - 1 for lo, hi in reach]
    local = np.arange(w, dtype=np.float32)[None, :]
    d = np.ascontiguousarray(disparity, np.float32).copy()
    if max_change is not None:
        low = np.maximum(d - np.float32(max_change), np.float32(low))
        high = np.minimum(d + np.float32(max_change), np.float32(high))
    widest = max(abs(b) for b in baselines)
    side_of = {k: i for i, side in enumerate(sides) for k in side}

    def blur(a, sigma=window_sigma):
        return cv2.GaussianBlur(a, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)

    # the views seen at each pixel, summed over a window: where every view sees its every sample (most tiles
    # of a long capture) the count is the same everywhere and its window sum is the count itself
    def counted(n, sigma=window_sigma):
        return np.maximum(n if all(whole) else blur(n, sigma), np.float32(1e-3))

    best = d.copy()
    best_fit = None
    reference_slope = _spline_slope(ref)
    rows = max(1, BLOCK_PIXELS // max(w, 1))
    blocks = [slice(r0, min(h, r0 + rows)) for r0 in range(0, h, rows)]
    # each pixel's row within its block, where the views' splines are sampled
    row_index = np.repeat(np.arange(min(rows, h), dtype=np.float32)[:, None], w, axis=1)
    # the last pass only judges the fits of the pixels that choose, so it samples only the blocks of rows that
    # hold one of them or lie within the fit window's support (4σ in OpenCV) of one
    reach_rows = int(np.ceil(4 * FIT_SIGMA)) + 1
    chosen_rows = cv2.dilate(select.any(axis=1).astype(np.uint8)[:, None],
                             np.ones((2 * reach_rows + 1, 1), np.uint8))[:, 0].astype(bool)
    judged = [bool(chosen_rows[block].any()) for block in blocks]
    judge = any(judged)
    # the views that see their every sample count the same at every pixel: their Σ b² and count start the sums
    constant = [(np.float32(sum(weights[k] * baselines[k] ** 2 for k in side if whole[k])),
                 np.float32(sum(weights[k] for k in side if whole[k]))) for side in sides]
    for iteration in range(iterations + 1 if judge else iterations):
        last = iteration == iterations  # the last pass only judges the fit: no derivatives
        # per side: Σ b²·seen, Σ b·r, Σ r², views seen, Σ slopes (the views' slopes at their samples)
        totals = [[np.full((h, w), b2_sum, np.float32), np.zeros((h, w), np.float32), np.zeros((h, w), np.float32),
                   np.full((h, w), seen, np.float32), np.zeros((h, w), np.float32)] for b2_sum, seen in constant]
        for block, needed in zip(blocks, judged):
            if last and not needed:
                continue
            for k, b in enumerate(baselines):
                x = local - d[block] * np.float32(b)  # the view's column, in this tile
                value, slope = _spline_sample(splines[k][block], row_index[: block.stop - block.start], x, w,
                                              slopes=not last)
                r = value
                r -= ref[block]
                bb, br, rr, n, slopes = (total[block] for total in totals[side_of[k]])
                # the view's weight (view_weights), applied only where it is not 1 (the weights of clean views)
                wk = np.float32(weights[k])
                if not whole[k]:
                    x += np.float32(first_column)  # … in the image: the view sees nothing outside it
                    inside = ((x >= 0) & (x <= image_width - 1)).astype(np.float32)
                    r *= inside
                    if wk != 1:
                        inside *= wk  # now the weight where the view sees, 0 elsewhere
                    n += inside
                rr += r * r if wk == 1 else wk * (r * r)
                if last:
                    continue
                # J = ∂r/∂d = −b · g with g the template slope (below): J·J = b²·g², J·r = −g·b·r
                if whole[k]:
                    slopes += slope if wk == 1 else wk * slope
                else:
                    bb += np.float32(b * b) * inside
                    slopes += slope * inside
                br += np.float32(b * wk) * r
        if not last:
            for bb, br, _, n, slopes in totals:
                template = slopes
                template += reference_slope
                template /= n + 1.0
                bb *= template * template  # now Σ J·J
                br *= -template  # now Σ J·r
        # how well the disparity fits right at each pixel (a window of σ 1 px; the better side where one
        # side is occluded): the window of the Gauss-Newton steps straddles depth edges and pulls the pixels
        # next to them towards the other surface, where the start (the regularised coarse match) fits better
        if judge:
            fits = [blur(rr, FIT_SIGMA) / counted(n, FIT_SIGMA) for _, _, rr, n, _ in totals]
            fit = np.minimum.reduce(fits) if len(fits) > 1 else fits[0]
            if best_fit is None:
                best_fit = fit
            else:
                better = fit < best_fit
                best[better] = d[better]
                best_fit = np.where(better, fit, best_fit)
        if last:
            break
        sums = [(blur(jj), blur(jr), blur(rr) / counted(n)) for jj, jr, rr, n, _ in totals]
        jj, jr, _ = sums[0]
        if len(sums) == 2:
            (jj1, jr1, rr1), (jj2, jr2, rr2) = sums
            only1, only2 = rr1 < SIDE_RATIO * rr2, rr2 < SIDE_RATIO * rr1
            jj = np.where(only1, jj1, np.where(only2, jj2, jj1 + jj2))
            jr = np.where(only1, jr1, np.where(only2, jr2, jr1 + jr2))
        # a Gauss-Newton step, damped where the window has no gradient along the shifts and limited to
        # half a pixel of the widest view per step (the linearisation holds about that far)
        step = -jr / (jj + 1e-3 * widest * widest)
        d += np.clip(step, -0.5 / widest, 0.5 / widest)
        np.clip(d, low, high, out=d)
    return np.where(select, best, d) if judge else d


def refined_disparity(reference: np.ndarray, others: list[np.ndarray], baselines: list[float], start: np.ndarray,
                      valid: np.ndarray, params: MatchParameters, *, from_coarse: bool, axis: int = 1,
                      origin: int = 0, reliability: list[float] | None = None) -> np.ndarray:
    """A discrete result (filled ``start``, its ``valid`` mask) refined by :func:`refine`, then the final
    filters of ``params`` (median, weighted median; NaN where invalid unless ``params.fill``).

    ``from_coarse``: the start is the coarse search's (labels one px of the widest view apart), free to move
    anywhere; otherwise it is a pair's search over ``params``' own labels and stays within half of one.
    ``axis``, ``origin``: the images are a strip cut along that axis of a larger image, starting at ``origin``
    there (the weighted median's tiles lie at the same places in either)."""
    from ici_cli.match.costs import grey
    from ici_cli.match.refine import median_filter, weighted_median

    if not np.isfinite(start).all():  # nothing valid to fill from: start in the middle of the range
        start = np.nan_to_num(start, nan=0.5 * (params.min_disparity + params.max_disparity))
    disparity = refine(reference, others, baselines, start, low=params.min_disparity, high=params.max_disparity,
                          iterations=params.refine_iterations, window_sigma=params.refine_window,
                          occlusion=params.occlusion,
                          max_change=None if from_coarse else PAIR_CHANGE * params.disparity_step,
                          reliability=reliability)
    disparity = median_filter(disparity, params.median)
    # in tiles at fixed places of the whole image: OpenCV's filter bins each call's values, so one call per
    # strip put a strip's heights 2 µm (median) off the whole capture's
    if params.denoise == "weighted_median":
        disparity = weighted_median(disparity, grey(reference), radius=params.denoise_radius,
                                    tile=max(8, min(DENOISE_TILE, params.strip_overlap - params.denoise_radius)),
                                    axis=axis, origin=origin)
    if not params.fill:
        disparity = np.where(valid, disparity, np.nan)
    return disparity.astype(np.float32)
