"""The NumPy backend: census or AD-census costs, SGM over 4/8/16 paths, checks and hole filling.

Images whose volumes exceed ``max_memory`` are matched in horizontal strips with ``strip_overlap``
rows of context on each side; rows are taken from the strip in whose interior they lie.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import logging
import time

import numpy as np

from ici_cli import progress
from ici_cli.match import MAPS, MatchParameters, MatchResult, register_backend, transpose_image
from ici_cli.match.costs import COST_MAX, COSTS, grey
from ici_cli.match.refine import (
    DENOISING,
    costs_at,
    fill_holes,
    left_right_consistent,
    median_filter,
    remove_speckles,
    second_best,
    subpixel,
    weighted_median,
)
from ici_cli.match.sgm import SgmPenalties, aggregate
from ici_cli.match.validity import BIT, Masks, invalidating, mask_costs, mask_reasons, range_reasons

log = logging.getLogger(__name__)

#: volume cells per block of rows of the coarse cost (its sums, 2 bytes a cell per side, stay near the core), and
#: pixels per band of rows whose census words it computes at a time (with the window's context rows): a
#: 2500-trigger strip's coarse volume 0.276 s with 2^18 of each, 0.241–0.244 s with 2^19 (fewer calls and context
#: rows; a band's words, 8 bytes per pixel and image, then lie in the shared cache), 0.234 s with 2^20
VOLUME_BLOCK_CELLS = 1 << 19
CENSUS_BAND_PIXELS = 1 << 19
#: bytes per volume cell while matching: costs (1) + sum (2) + column sums (2), see sgm.aggregate
BYTES_PER_CELL = 5


def cost_volume(reference: np.ndarray, other: np.ndarray, params: MatchParameters, *,
                baseline: float = 1.0, cache: dict | None = None, whole_shifts: bool = False) -> np.ndarray:
    """The (H, D, W) uint8 cost volume of the pair for the parameters' labels × ``baseline``.

    ``whole_shifts``: every shift rounded to the nearest whole pixel (the coarse search: each view's
    census once, no resampling).

    Shifts are grouped by their fractional part f: the other image is resampled once at x − f
    (linear interpolation) and every shift of the group is then a whole-pixel shift of that image.
    With labels on a regular sub-pixel grid (say 0.05 px) and whole-number baselines there are at most
    1/step groups, so sub-pixel light-field matching costs a few resamplings, not one per label.
    """
    from ici_cli.match.costs import shift_columns

    if params.cost not in COSTS:
        raise ValueError(f"unknown cost {params.cost!r} (known: {', '.join(sorted(COSTS))})")
    if params.denoise not in DENOISING:
        raise ValueError(f"unknown denoising {params.denoise!r} (known: {', '.join(DENOISING)})")
    cost = COSTS[params.cost]
    window = tuple(params.census_window)
    shifts = params.labels * baseline
    if whole_shifts:
        shifts = np.round(shifts)
    h, w = reference.shape[:2]
    volume = np.empty((h, shifts.size, w), np.uint8)
    cache = {} if cache is None else cache  # the reference's census is shared by every group below
    whole = np.floor(shifts + 1e-9)
    fractions = np.round(shifts - whole, 6)
    groups = [(float(fraction), np.flatnonzero(fractions == fraction)) for fraction in np.unique(fractions)]
    # phases pay two cost planes per label: worth it only where they save more than half the resamplings
    if params.shift_phases > 0 and len(groups) > 2 * params.shift_phases:
        _phase_volume(reference, other, shifts, params.shift_phases, cost, window, cache, volume)
    elif len(groups) == 1:  # whole-pixel labels: fill the volume directly
        fraction, _ = groups[0]
        shifted = other if fraction == 0 else shift_columns(np.asarray(other, np.float32), fraction)[0]
        cost(reference, shifted, whole.astype(np.int64), window=window, out=volume.transpose(0, 2, 1), cache=cache)
    else:
        # compute the reference's features once, then the groups two at a time: each resamples the other
        # image and census-transforms it, OpenCV kernels that release the GIL
        first_fraction, first_group = groups[0]

        extra = {}
        if not params.subpixel_census and params.cost == "ad_census":
            # census from the nearest whole shift of the image as recorded: one census per view, not per group
            from ici_cli.match.costs import census_transform

            extra["census_other"] = census_transform(grey(other), window)

        def fill(item):
            fraction, group = item
            shifted = other if fraction == 0 else shift_columns(np.asarray(other, np.float32), fraction)[0]
            planes = np.empty((h, w, group.size), np.uint8)
            options = dict(extra)
            if extra:
                options["census_shifts"] = (whole[group] + (1 if fraction >= 0.5 else 0)).astype(np.int64)
            cost(reference, shifted, whole[group].astype(np.int64), window=window, out=planes, cache=cache, **options)
            volume[:, group, :] = planes.transpose(0, 2, 1)

        fill(groups[0])
        from concurrent.futures import ThreadPoolExecutor

        from ici_cli.threads import worker_threads

        with ThreadPoolExecutor(max_workers=worker_threads()) as pool:
            list(pool.map(fill, groups[1:]))
    if params.cost_window > 1:
        box_filter_labels(volume, params.cost_window)
    return volume


def _phase_volume(reference, other, shifts, phases, cost, window, cache, volume) -> None:
    """Fill ``volume`` (H, D, W) with costs at fractional ``shifts`` from ``phases`` resamplings of ``other``.

    Shift s lies between the phase samples ⌊s·P⌋/P and ⌈s·P⌉/P; its cost is their linear interpolation
    (weights in 1/256). So each view is resampled and census-transformed P times instead of once per label:
    with uneven baselines every label of every view has its own fraction, and that census is the cost.
    """
    from concurrent.futures import ThreadPoolExecutor

    from ici_cli.match.costs import shift_columns
    from ici_cli.threads import worker_threads

    position = shifts * phases
    low = np.floor(position + 1e-9).astype(np.int64)
    upper = np.round(256 * (position - low)).astype(np.int64)  # weight of the upper sample, 0..256
    uses: dict[int, list[tuple[int, int, int]]] = {}  # phase -> [(label, whole shift, weight)]
    for label, (index, up) in enumerate(zip(low, upper)):
        for sample, weight in ((index, 256 - up), (index + 1, up)):
            if weight > 0:
                uses.setdefault(int(sample % phases), []).append((label, int(sample // phases), int(weight)))
    h, _, w = volume.shape
    total = np.zeros(volume.shape, np.uint16)  # ≤ 127 · 256: fits

    def planes(phase):
        wholes = np.array(sorted({whole for _, whole, _ in uses[phase]}), np.int64)
        shifted = other if phase == 0 else shift_columns(np.asarray(other, np.float32), phase / phases)[0]
        out = np.empty((h, w, wholes.size), np.uint8)
        cost(reference, shifted, wholes, window=window, out=out, cache=cache)
        return phase, {int(v): k for k, v in enumerate(wholes)}, out

    with ThreadPoolExecutor(max_workers=worker_threads()) as pool:
        for phase, where, out in pool.map(planes, sorted(uses)):
            for label, whole, weight in uses[phase]:
                total[:, label, :] += out[:, :, where[whole]].astype(np.uint16) * np.uint16(weight)
    volume[:] = ((total + 128) >> 8).astype(np.uint8)


def box_filter_labels(volume: np.ndarray, size: int) -> None:
    """Average every label plane of an (H, D, W) uint8 volume over size × size, in place."""
    import cv2

    plane = np.empty((volume.shape[0], volume.shape[2]), np.uint8)
    for j in range(volume.shape[1]):
        np.copyto(plane, volume[:, j, :])
        volume[:, j, :] = cv2.blur(plane, (size, size), borderType=cv2.BORDER_REPLICATE)


def disparities_from_volume(costs: np.ndarray, reference_grey: np.ndarray, params: MatchParameters,
                            timings: dict, *, left_right: bool = True, baselines: tuple[float, ...] = (1.0,),
                            masks: Masks | None = None) -> MatchResult:
    """Aggregate a cost volume and turn it into the result maps.

    ``left_right`` enables the left-right check (a two-view volume whose other view is the right image).
    ``baselines`` (the views', for the range bits of the validity) and ``masks`` (a pair's input masks: masked
    pixels are invalid, and a masked reference pixel stays without disparity after filling).
    Sets ``validity`` to the reasons found here (ici_cli.match.validity).
    """
    labels = params.labels
    # the left-right check reads the right image's costs as a sheared view of the volume: pad it so the
    # view stays inside. It needs whole-pixel labels (step 1, integer d_min); otherwise it is skipped.
    lr_check = (left_right and params.lr_check >= 0 and params.disparity_step == 1
                and float(params.min_disparity).is_integer())
    first = int(params.min_disparity) if lr_check else 0
    pad = (max(0, -first), max(0, first + labels.size)) if lr_check else (0, 0)
    start = time.perf_counter()
    aggregated = aggregate(costs, paths=params.paths, penalties=SgmPenalties(params.p1, params.p2, params.p2_gamma),
                           image=reference_grey, pad=pad)
    total, best, best_cost = aggregated.total, aggregated.best, aggregated.best_cost
    timings["aggregate"] = timings.get("aggregate", 0.0) + time.perf_counter() - start
    start = time.perf_counter()
    index = subpixel(total, best) if params.subpixel else best.astype(np.float32)
    reasons = np.broadcast_to(range_reasons(best.shape[1], params.min_disparity, params.max_disparity,
                                            list(baselines)), best.shape).copy()
    runner_up = second_best(total, best)
    if params.uniqueness > 0:
        unique = runner_up.astype(np.int32) * 100 > best_cost.astype(np.int32) * (100 + params.uniqueness)
        reasons[~unique] |= BIT["mismatch"]
    if lr_check:
        consistent = left_right_consistent(aggregated.padded, pad[0], best, first, int(np.ceil(params.lr_check)))
        reasons[~consistent] |= BIT["occluded"]
    del total, aggregated
    disparity = (params.min_disparity + params.disparity_step * index).astype(np.float32)
    reasons |= mask_reasons(disparity, masks)
    valid = ~invalidating(reasons)
    checked = valid
    valid = remove_speckles(disparity, valid, max_size=params.speckle_size, max_difference=params.speckle_range)
    reasons[checked & ~valid] |= BIT["speckle"]
    confidence = np.clip(1.0 - best_cost.astype(np.float32) / np.maximum(runner_up, 1).astype(np.float32), 0, 1)
    confidence[~valid] = 0.0
    score = costs_at(costs, best).astype(np.float32) / COST_MAX
    if params.fill:
        disparity = fill_holes(disparity, valid)
        if np.isfinite(disparity).all():
            disparity = median_filter(disparity, params.median)
            if params.denoise == "weighted_median":
                disparity = weighted_median(disparity, reference_grey, radius=params.denoise_radius)
    else:
        # the median runs on the filled map, so no invalid value leaks into a valid pixel's neighbourhood
        filled = fill_holes(disparity, valid)
        if params.median > 1 and np.isfinite(filled).all():
            disparity = median_filter(filled, params.median)
        disparity = np.where(valid, disparity, np.nan)
    if masks is not None and masks.reference is not None:
        disparity = np.where(masks.reference, disparity, np.nan)  # no data, no disparity, even filled
    timings["refine"] = timings.get("refine", 0.0) + time.perf_counter() - start
    return MatchResult(disparity.astype(np.float32), valid, score, confidence.astype(np.float32), validity=reasons)


def strip_rows(height: int, width: int, n_labels: int, params: MatchParameters, *,
               extra_per_px: int = 0) -> list[tuple[int, int, int, int]]:
    """(start, stop, keep_start, keep_stop) rows of each strip so that one strip's volumes fit.

    ``extra_per_px``: bytes per pixel needed besides the volumes (the continuous refinement's images)."""
    per_row = width * (n_labels * BYTES_PER_CELL + 64 + extra_per_px)  # volumes + census bits and maps
    rows = int(params.max_memory // per_row)
    if params.strip_length > 0:  # strips as tasks: none longer than this, whatever the budget allows
        rows = min(rows, params.strip_length + 2 * params.strip_overlap)
    if rows >= height:
        return [(0, height, 0, height)]
    overlap = params.strip_overlap
    interior = rows - 2 * overlap
    if interior < 16:
        raise ValueError(f"--max-memory {params.max_memory} bytes is too small for rows of {width} px × "
                         f"{n_labels} labels (needs at least {(16 + 2 * overlap) * per_row} bytes)")
    strips = []
    for keep_start in range(0, height, interior):
        keep_stop = min(keep_start + interior, height)
        strips.append((max(0, keep_start - overlap), min(height, keep_stop + overlap), keep_start, keep_stop))
    return strips


def _mean_volume(reference, others, baselines, params, cache, whole_shifts=False, reliability=None) -> np.ndarray:
    """Mean of the views' cost volumes, weighted by |baseline|**params.baseline_weight (and by each view's
    ``reliability``, where given).

    Weights are quantised to 1/16 of the largest so the sum stays in uint16 integer arithmetic
    (127 · 16 per view): a float volume per view would cost four bytes per cell.
    """
    steps = _weight_steps(baselines, params.baseline_weight, reliability)
    total = None
    for other, baseline, weight in progress.steps(zip(others, baselines, steps), what="matching costs", unit="view",
                                                  total=len(others)):
        volume = cost_volume(reference, other, params, baseline=baseline, cache=cache, whole_shifts=whole_shifts)
        if total is None:
            total = volume.astype(np.uint16) * weight
        else:
            total += volume * weight
        del volume
    half = int(steps.sum()) // 2
    return ((total + half) // int(steps.sum())).astype(np.uint8)


def _weight_steps(baselines, power: float, reliability=None) -> np.ndarray:
    """Each view's weight |baseline|**power (times its ``reliability``, :func:`ici_cli.match.coarse_to_fine.
    view_weights`, where given) in 1/16 of the largest (at least 1/16), as uint16 integers."""
    weights = np.abs(np.asarray(baselines, np.float64)) ** power
    if reliability is not None:
        weights = weights * np.asarray(reliability, np.float64)
    return np.maximum(np.round(16 * weights / weights.max()), 1).astype(np.uint16)


def _sides(baselines) -> tuple[list[int], list[int]]:
    """Indices of the views on the negative and on the positive side of the reference."""
    return [i for i, b in enumerate(baselines) if b < 0], [i for i, b in enumerate(baselines) if b > 0]


def _both_sides(left: np.ndarray, right: np.ndarray, n_left: int, n_right: int, margin: int) -> np.ndarray:
    """The mean of all views from the two sides' means, capped by the better side's mean + ``margin``
    (uint8, ``left`` is overwritten)."""
    both = ((left.astype(np.uint16) * n_left + right.astype(np.uint16) * n_right)
            // (n_left + n_right)).astype(np.uint8)
    np.minimum(left, right, out=left)
    side = np.minimum(left, np.uint8(255 - margin)) + np.uint8(margin)
    np.minimum(both, side, out=both)
    return both


def multi_view_volume(reference: np.ndarray, others: list[np.ndarray], baselines: list[float],
                      params: MatchParameters, *, whole_shifts: bool = False,
                      reliability: list[float] | None = None) -> np.ndarray:
    """Mean over the views of each view's cost at disparity × its baseline, (H, D, W) uint8.

    With views on both sides of the reference and ``params.occlusion == "sides"``, the cost is the
    lower of the two sides' means: a point hidden from the views on one side is usually seen from the
    other, and the side that sees it gives the honest cost.
    """
    if whole_shifts and params.cost in ("census", "ad_census") and params.cost_window == 1:
        return _whole_shift_volume(reference, others, baselines, params, reliability)
    negative, positive = _sides(baselines)
    if reliability is None:
        reliability = [1.0] * len(others)
    cache: dict = {}
    if params.occlusion == "sides" and negative and positive:
        left = _mean_volume(reference, [others[i] for i in negative], [baselines[i] for i in negative], params, cache,
                            whole_shifts, [reliability[i] for i in negative])
        right = _mean_volume(reference, [others[i] for i in positive], [baselines[i] for i in positive], params,
                             cache, whole_shifts, [reliability[i] for i in positive])
        return _both_sides(left, right, len(negative), len(positive), params.occlusion_margin)
    return _mean_volume(reference, others, baselines, params, cache, whole_shifts, reliability)


def _whole_shift_volume(reference, others, baselines, params, reliability=None) -> np.ndarray:
    """:func:`multi_view_volume` with every shift rounded to a whole pixel (the coarse search), bit for bit,
    computed a band of rows at a time.

    A band's census words, cost planes, sums and means stay in the cache instead of passing through a census
    image and a volume per view and a sum per side in memory (on a 421 × 5000 strip of nine views, 150 MB of
    census words alone, and on this kind of virtual machine the first touch of fresh memory costs more than
    the arithmetic), and a view's cost is computed once per distinct whole shift (a view a quarter as wide
    as the widest sees 9 coarse labels at 3 whole shifts) and added to each label it serves.
    """
    from ici_cli.levels import as_uint8
    from ici_cli.match.costs import PairCost, _scratch, census_image, census_transform, cost_tables, in_two_threads

    window = tuple(params.census_window)
    bits = window[0] * window[1] - 1
    h, w = reference.shape[:2]
    labels = params.labels
    tables = cost_tables(params.cost, window)
    images = [reference, *others]
    eight = [as_uint8(image) for image in images] if params.cost == "ad_census" else None
    negative, positive = _sides(baselines)
    groups = [negative, positive] if params.occlusion == "sides" and negative and positive else \
        [list(range(len(others)))]
    # per group: its views with their weights and, per distinct whole shift, the labels it serves
    plans = []
    for group in groups:
        steps = _weight_steps([baselines[k] for k in group], params.baseline_weight,
                              None if reliability is None else [reliability[k] for k in group])
        views = []
        for k, weight in zip(group, steps):
            shifts = np.round(labels * baselines[k]).astype(np.int64)
            views.append((k, np.uint16(weight), [(int(u), np.flatnonzero(shifts == u)) for u in np.unique(shifts)]))
        plans.append((views, int(steps.sum())))
    volume = np.empty((h, labels.size, w), np.uint8)
    block_rows = min(h, max(1, VOLUME_BLOCK_CELLS // (w * labels.size)))
    band_rows = min(h, max(block_rows, CENSUS_BAND_PIXELS // max(w, 1)))
    bands = [(y, min(h, y + band_rows)) for y in range(0, h, band_rows)]
    margin = window[1] // 2  # rows of context of a band's census (the window's half height)
    shown = progress.bar(len(bands), what="matching costs", unit="band")

    def fill(part):
        scratch = _scratch(h, w, rows=block_rows)
        plane = np.empty_like(scratch[1])
        weighted = np.empty(plane.shape, np.uint16)
        totals = [np.empty((labels.size,) + plane.shape, np.uint16) for _ in plans]
        for y0, y1 in part:
            # the band's census from its rows and the window's context (replicated only at the image's edges,
            # so the words are those of the whole image)
            a, b = max(0, y0 - margin), min(h, y1 + margin)
            words = [census_transform(census_image(image[a:b]), window)[y0 - a: y1 - a] for image in images]
            pairs = [PairCost(words[0], words[k + 1], *tables, *((eight[0][y0:y1], eight[k + 1][y0:y1]) if eight
                                                                 else ()), bits=bits) for k in range(len(others))]
            for r0 in range(0, y1 - y0, block_rows):
                rows = slice(r0, min(y1 - y0, r0 + block_rows))
                n = rows.stop - rows.start
                means = []
                for (views, weight_sum), total in zip(plans, totals):
                    total = total[:, :n]
                    total[:] = 0
                    for k, weight, served in views:
                        for shift, js in served:
                            cost = pairs[k].plane(rows, shift, plane[:n], scratch)
                            np.multiply(cost, weight, out=weighted[:n])
                            for j in js:
                                total[j] += weighted[:n]
                    total += np.uint16(weight_sum // 2)
                    total //= np.uint16(weight_sum)
                    means.append(total.astype(np.uint8))
                if len(means) == 2:
                    mean = _both_sides(means[0], means[1], len(groups[0]), len(groups[1]), params.occlusion_margin)
                else:
                    mean = means[0]
                volume[y0 + rows.start: y0 + rows.stop] = mean.transpose(1, 0, 2)
            shown.update()

    in_two_threads(fill, bands)
    shown.close()
    return volume


@register_backend("numpy")
def match_numpy(reference: np.ndarray, other: np.ndarray, params: MatchParameters,
                masks: Masks | None = None) -> MatchResult:
    # ``params.cost`` is concrete here: match_pair chose it for "auto"
    return match_views_numpy(reference, [other], [1.0], params, masks=masks)


def strip_workers(params: MatchParameters, n_strips: int) -> int:
    """Processes to match ``n_strips`` strips in: ``params.workers``, or with 0 the machine's cores (1 inside a
    worker already pinned to one core, ICI_THREADS=1); never more than there are strips."""
    import os

    workers = params.workers
    if workers == 0:
        workers = 1 if os.environ.get("ICI_THREADS") == "1" else (os.cpu_count() or 1)
    return max(1, min(workers, n_strips))


def _strip_worker() -> None:
    """Set-up of a strip worker process: one thread, and every freed array kept for the next strip's (the same
    sizes strip after strip), large ones included (``ici_cli.threads.keep_freed_memory``)."""
    from ici_cli.threads import keep_freed_memory, pin_one_thread

    pin_one_thread()
    keep_freed_memory(large_arrays=True)


_STRIP_POOLS: dict = {}

#: who matches the strips of a match that has several: None, this process's own pool of strip workers (or this
#: process alone, with one worker); else a function (strip function, tasks) -> the strips' results in the tasks'
#: order, e.g. a Dask cluster's workers (``strips_run_by``)
_STRIP_RUNNER: contextvars.ContextVar = contextvars.ContextVar("strip_runner", default=None)


@contextlib.contextmanager
def strips_run_by(runner):
    """Within this block, the strips of every match in this thread that has more than one are handed to
    ``runner(function, tasks)``, which returns (or yields) ``function(task)`` for every task in order. ``tasks`` is
    an iterator that cuts each task's strip of the images as it is taken: take them as they are sent off. The
    result is the same bit for bit as matched here."""
    token = _STRIP_RUNNER.set(runner)
    try:
        yield
    finally:
        _STRIP_RUNNER.reset(token)


def strip_pool(workers: int):
    """The pool of ``workers`` strip worker processes, started on first use and kept for the process's later
    matches: a batch (``ici run``, ``--watch``) matches capture after capture, and a fresh pool costs each of them
    the workers' start-up and their first strip's cold memory (a 2500-trigger strip 1.2 s warm, about twice that
    in a fresh process). A one-shot command starts it once either way; its workers exit with it."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    pool = _STRIP_POOLS.get(workers)
    if pool is None:
        if not _STRIP_POOLS:
            import atexit

            # shut down while the interpreter's modules are still there (a pool collected at teardown reports
            # an AttributeError from its weakref callback)
            atexit.register(_close_strip_pools)
        # spawn: fresh interpreters, pinned to one thread before NumPy and OpenCV start their thread pools
        pool = _STRIP_POOLS[workers] = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                                           initializer=_strip_worker)
    return pool


def _close_strip_pools() -> None:
    while _STRIP_POOLS:
        _STRIP_POOLS.popitem()[1].shutdown(wait=True, cancel_futures=True)


@dataclasses.dataclass
class StripTask:
    """One strip of a match, as a worker process receives it.

    ``start``/``stop``: the strip's rows (or columns, ``axis`` 1) of the problem, context included;
    ``keep_start``/``keep_stop``: the ones it decides. The images are either the strip's parts (``reference``,
    ``others``, ``masks``) or, with ``images_block``, the whole images in shared memory, which the worker cuts;
    with ``maps_block`` the worker writes its maps into the whole maps there and returns none.
    A transposed problem's strip of columns is a block of the images' rows, transposed by the worker (and its
    maps back), so that the parent never copies the whole stack or its maps for a transposition."""

    start: int
    stop: int
    keep_start: int
    keep_stop: int
    axis: int
    transposed: bool
    baselines: list
    params: MatchParameters
    search: MatchParameters
    pair: bool
    fine: bool
    continuous: bool
    codes: dict | None
    reference: np.ndarray | None = None
    others: list | None = None
    masks: Masks | None = None
    images_block: object = None  # ici_cli.match.shared.SharedBlock
    maps_block: object = None


def _cut(image: np.ndarray | None, task: StripTask) -> np.ndarray | None:
    """The task's strip of a whole image (a block of rows needs no copy)."""
    if image is None:
        return None
    if task.transposed or not task.axis:
        return image[task.start:task.stop]
    return np.ascontiguousarray(image[:, task.start:task.stop])


def _give_parts(task: StripTask, reference, others, masks: Masks | None) -> None:
    """Hand the task its strip of every image (and mask)."""
    task.reference, task.others = _cut(reference, task), [_cut(o, task) for o in others]
    task.masks = None if masks is None else Masks(_cut(masks.reference, task), _cut(masks.other, task))


def _strip_images(task: StripTask) -> tuple[np.ndarray, list[np.ndarray], Masks | None]:
    if task.images_block is None:
        return task.reference, task.others, task.masks
    from ici_cli.match.shared import attach_block

    views = attach_block(task.images_block)
    others = [_cut(views[f"other{i}"], task) for i in range(len(task.baselines))]
    masks = None
    if "mask_reference" in views or "mask_other" in views:
        masks = Masks(_cut(views.get("mask_reference"), task), _cut(views.get("mask_other"), task))
    return _cut(views["reference"], task), others, masks


def _match_strip(task: StripTask) -> tuple[MatchResult | None, dict]:
    """Match one strip: its maps inside ``keep`` (None when written to the shared maps) and its timings (s)."""
    from ici_cli.match.coarse_to_fine import refined_disparity, view_weights

    reference_part, others_part, masks_part = _strip_images(task)
    params, search, pair = task.params, task.search, task.pair
    if task.transposed:
        reference_part, others_part = transpose_image(reference_part), [transpose_image(o) for o in others_part]
        if masks_part is not None:
            masks_part = Masks(transpose_image(masks_part.reference), transpose_image(masks_part.other))
    timings: dict = {}

    def discrete(reliability=None):  # the costs (views weighted by ``reliability``) and their disparities
        t = time.perf_counter()
        if pair:
            costs = cost_volume(reference_part, others_part[0], params)
            if masks_part is not None:
                mask_costs(costs, params.labels, masks_part, COST_MAX)
        else:
            costs = multi_view_volume(reference_part, others_part, task.baselines, search, whole_shifts=task.fine,
                                      reliability=reliability)
        timings["cost"] = timings.get("cost", 0.0) + time.perf_counter() - t
        return disparities_from_volume(costs, grey(reference_part), search, timings, left_right=pair,
                                       baselines=tuple(task.baselines), masks=masks_part)

    result = discrete()
    reliability = None
    if task.fine:
        # a view much noisier than the others (another sensor, defocus) is judged at the coarse match and,
        # where one is, the coarse match is made again with it weighted down
        t = time.perf_counter()
        reliability = view_weights(reference_part, others_part, task.baselines, result.disparity)
        timings["view_weights"] = time.perf_counter() - t
        if min(reliability) < 1:
            result = discrete(reliability)
        for k, weight in enumerate(reliability):
            timings[f"{WEIGHT_KEY}{k}"] = weight
    if task.fine or task.continuous:
        t = time.perf_counter()
        result.disparity = refined_disparity(reference_part, others_part, task.baselines, result.disparity,
                                             result.valid, params, from_coarse=task.fine, axis=task.axis,
                                             origin=task.start, reliability=reliability)
        if masks_part is not None and masks_part.reference is not None:
            result.disparity[~masks_part.reference] = np.nan
        timings["refine_continuous"] = time.perf_counter() - t

    if task.codes is not None:  # the validity codes of the whole image, computed where its strip lies in it
        from ici_cli.match.validity import validity_codes

        result.validity = validity_codes(grey(reference_part), result.disparity, result.valid, result.validity,
                                         task.codes["census_window"], edges=task.codes["edges"])

    first, last = task.keep_start - task.start, task.keep_stop - task.start

    def keep(image):
        image = image[:, first:last] if task.axis else image[first:last]
        return transpose_image(image) if task.transposed else image

    if task.maps_block is None:
        return MatchResult(*(keep(getattr(result, name)) for name in MAPS)), timings
    from ici_cli.match.shared import attach_block

    maps = attach_block(task.maps_block)
    for name in MAPS:
        target = maps[name]
        target = target[task.keep_start:task.keep_stop] if task.transposed or not task.axis else \
            target[:, task.keep_start:task.keep_stop]
        np.copyto(target, keep(getattr(result, name)), casting="no")  # the maps' dtypes are MAP_DTYPES
    return None, timings


#: a strip's timings also carry each view's weight under this key + the view's index: the lowest over the strips
#: is kept (the other keys are seconds, summed)
WEIGHT_KEY = "weight of view "


def _add_timings(timings: dict, part: dict) -> None:
    for key, value in part.items():
        if key.startswith(WEIGHT_KEY):
            timings[key] = min(timings.get(key, 1.0), value)
        else:
            timings[key] = timings.get(key, 0.0) + value


def _stitched(done, axis: int, length: int, timings: dict) -> MatchResult:
    """The maps of the strips as they arrive, (part, timings) in order, copied into maps ``length`` long along
    ``axis``: the whole maps are allocated when the first strip arrives and filled while the workers match the
    others (their fresh memory is slow to touch on this kind of virtual machine; a concatenation at the end
    took 1.1 s of the parent's time at 20 000 triggers)."""
    out, offset = None, 0
    for part, part_timings in done:
        _add_timings(timings, part_timings)
        size = part.disparity.shape[axis]
        if out is None:
            if size == length:  # one strip: its maps are the result
                return part
            out = MatchResult(*(None if getattr(part, name) is None else np.empty(
                getattr(part, name).shape[:axis] + (length,) + getattr(part, name).shape[axis + 1:],
                getattr(part, name).dtype) for name in MAPS))
        for name in MAPS:
            if getattr(part, name) is not None:
                target = getattr(out, name)
                (target[offset: offset + size] if axis == 0 else target[:, offset: offset + size])[...] = \
                    getattr(part, name)
        offset += size
    if offset != length:
        raise RuntimeError(f"the strips hold {offset} of {length} rows")
    return out


#: the maps' pixel types, which the strips written to shared maps must have
MAP_DTYPES = {"disparity": np.float32, "valid": np.bool_, "score": np.float32, "confidence": np.float32,
              "validity": np.uint16}


def _shared_blocks(reference, others, masks, tasks: list[StripTask]):
    """Put the whole images and the whole maps in shared memory and point the tasks at them; the two blocks and
    the maps (views of the second)."""
    from ici_cli.match import shared

    specs = {"reference": (reference.shape, reference.dtype)}
    specs.update({f"other{i}": (o.shape, o.dtype) for i, o in enumerate(others)})
    if masks is not None:
        specs.update({f"mask_{side}": (m.shape, m.dtype) for side, m in (("reference", masks.reference),
                                                                          ("other", masks.other)) if m is not None})
    images_block, images = shared.create_block(specs, "images")
    try:
        np.copyto(images["reference"], reference)
        for i, other in enumerate(others):
            np.copyto(images[f"other{i}"], other)
        for side in ("reference", "other"):
            if f"mask_{side}" in images:
                np.copyto(images[f"mask_{side}"], getattr(masks, side))
        maps_block, maps = shared.create_block({name: (reference.shape[:2], MAP_DTYPES[name]) for name in MAPS},
                                               "maps")
    except BaseException:
        shared.remove_block(images_block)
        raise
    for task in tasks:
        task.images_block, task.maps_block = images_block, maps_block
    del images
    return images_block, maps_block, MatchResult(*(maps[name] for name in MAPS))


def match_views_numpy(reference: np.ndarray, others: list[np.ndarray], baselines: list[float],
                      params: MatchParameters, *, strips_along: str = "rows", masks: Masks | None = None,
                      transposed: bool = False, codes: bool = False) -> MatchResult:
    """Match the reference against one or more views with baselines relative to the pair's unit.

    ``masks`` (a pair only): pixels without data, never matched (ici_cli.match.validity).

    Images larger than the memory budget are matched in overlapping strips of rows, or of columns with
    ``strips_along="columns"``: a transposed line-scan stack is a few hundred rows by tens of thousands of
    columns, and strips of its rows would be all overlap.

    ``transposed``: the problem is the transpose of the images as given (a vertical stack), matched in strips of
    the problem's columns (``strips_along`` is then "columns"); every strip is transposed in its worker and the
    maps come back in the images' orientation. ``codes``: the maps' ``validity`` holds every pixel's validity
    code (``ici_cli.match.validity.validity_codes``), computed in the strips, instead of the matcher's reasons.
    """
    from ici_cli.match.coarse_to_fine import coarse_parameters, uses_coarse_to_fine

    if transposed:
        strips_along = "columns"
    axis = 1 if strips_along == "columns" else 0
    height, width = reference.shape[:2][::-1] if transposed else reference.shape[:2]
    length, across = (width, height) if axis else (height, width)
    pair = len(others) == 1 and baselines[0] == 1.0
    fine = not pair and uses_coarse_to_fine(params, baselines)
    # a pair's whole-pixel SGM result refined continuously on the images (no pixel locking); the final
    # median then runs once, after the refinement
    continuous = pair and params.subpixel and params.refinement == "continuous"
    if params.refinement not in ("continuous", "parabola"):
        raise ValueError(f"unknown refinement {params.refinement!r} (known: continuous, parabola)")
    if fine:
        search = coarse_parameters(params, baselines)
    elif continuous:
        search = dataclasses.replace(params, median=3, denoise="none", fill=True)
    else:
        search = params
    # the refinement holds every view's float32 grey levels for the strip; its own maps are per cache-sized tile
    strips = strip_rows(length, across, search.labels.size, params,
                        extra_per_px=(8 * len(others) + 64) if fine else 0)

    # which sides of a strip are the image's own edges (the others are cuts inside it)
    def edges(start, stop):
        return (True, True, start == 0, stop == length) if axis else (start == 0, stop == length, True, True)

    tasks = [StripTask(start, stop, keep_start, keep_stop, axis, transposed, list(baselines), params, search, pair,
                       fine, continuous, {"census_window": tuple(params.census_window), "edges": edges(start, stop)}
                       if codes else None) for start, stop, keep_start, keep_stop in strips]
    timings: dict = {}
    workers = strip_workers(params, len(strips))
    runner = _STRIP_RUNNER.get()
    if runner is not None and len(strips) > 1:
        def with_parts():  # each strip cut as the runner takes it, as where they run here
            for task in tasks:
                _give_parts(task, reference, others, masks)
                yield task

        out = _stitched(runner(_match_strip, with_parts()), 0 if transposed else axis, length, timings)
    elif workers > 1:
        from ici_cli.match import shared

        # each strip is a task for a process of its own (one thread each): NumPy's many small passes gain 1.25×
        # from a second thread but nearly 2× from a second process; the strips are the same for any number of
        # workers, so is the result (tested bit for bit)
        pool = strip_pool(workers)
        blocks = (None, None)
        try:
            if shared.available():
                try:
                    *blocks, out = _shared_blocks(reference, others, masks, tasks)
                except OSError as error:  # /dev/shm full or too small: the pipes carry the strips
                    log.info("matching strips without shared memory (%s)", error)
            if blocks[1] is None:
                for task in tasks:  # each task carries its parts of the images through the pool's pipe
                    _give_parts(task, reference, others, masks)
            done = progress.steps(pool.map(_match_strip, tasks), what="matching strips", unit="strip",
                                  total=len(strips))
            if blocks[1] is None:
                out = _stitched(done, 0 if transposed else axis, length, timings)
            else:
                for _, part_timings in done:
                    _add_timings(timings, part_timings)
        except BaseException:  # a worker that died, or an interrupt: no strip of this match runs on
            _STRIP_POOLS.pop(workers, None)
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        finally:
            for block in blocks:
                shared.remove_block(block)
    else:
        def serial(task):  # cut one strip at a time where they run here, and let it go once matched
            _give_parts(task, reference, others, masks)
            try:
                return _match_strip(task)
            finally:
                task.reference = task.others = task.masks = None

        out = _stitched(map(serial, tasks), 0 if transposed else axis, length, timings)
    weights = [timings.pop(f"{WEIGHT_KEY}{k}") for k in range(len(baselines)) if f"{WEIGHT_KEY}{k}" in timings]
    out.view_weights = weights if len(weights) == len(baselines) else None
    out.timings_s = {k: round(v, 4) for k, v in timings.items()}
    out.strips = len(strips)
    return out
