"""The all-in-focus texture of a light-field stack: per pixel the median of every view at the matched
correspondence, so gloss or a shadow that only some views see is voted out (Blaschitz et al., AIT ICI, "refined 2D
texture images: all-in-focus, gloss / shadow suppression")."""

from __future__ import annotations

import functools

import numpy as np


def all_in_focus(stack: np.ndarray, disparity: np.ndarray, baselines, reference: int, *,
                 vertical: bool = True) -> np.ndarray:
    """Median over the views of each view sampled at its correspondence with the reference pixel.

    Parameters
    ----------
    stack : ndarray, shape (L, H, W)
        The rectified views (grey).
    disparity : ndarray, shape (H, W)
        The reference view's disparity per unit baseline (NaN = none: the reference value is used).
    baselines : sequence of float, length L
        Each view's baseline relative to the reference (the reference's is 0).
    vertical : bool
        Views are displaced along rows (a rectified line-scan stack: the trigger axis), else along columns.
        View i shows reference pixel p at p − d·b_i along that axis (the matcher's convention).
    """
    stack = np.asarray(stack)
    views, height, width = stack.shape
    if disparity.shape != (height, width):
        raise ValueError(f"disparity is {disparity.shape} but the views are {(height, width)}")
    if len(baselines) != views:
        raise ValueError(f"{len(baselines)} baselines for {views} views")
    import cv2

    limit = height if vertical else width
    out = np.empty((height, width), np.float32)
    # blocks of output rows (their samples may lie in any row of a view): a block's samples and median stay a few
    # MB, where the whole of a 20 000-trigger capture took 2.5 GB and 28 s; the values are those of one piece
    step = max(1, CHUNK_PIXELS // max(width, 1))
    widest = max(abs(float(b)) for b in baselines)
    rows_all = np.arange(height, dtype=np.float64)[:, None]
    columns = np.arange(width, dtype=np.float64)[None, :]

    def block(r0):
        r1 = min(height, r0 + step)
        d = np.where(np.isfinite(disparity[r0:r1]), disparity[r0:r1], 0.0).astype(np.float64)
        # the band of view rows this block's samples reach (its own rows for displacements along columns)
        reach = int(np.ceil(float(np.max(np.abs(d), initial=0.0)) * widest)) + 1 if vertical else 0
        a, z = max(0, r0 - reach), min(height, r1 + reach)
        samples = np.empty((views, r1 - r0, width), np.float32)
        for i, b in enumerate(baselines):
            if i == reference:
                samples[i] = stack[reference, r0:r1]
                continue
            # each sample's place in the whole view, in float32 (what OpenCV's bilinear remap takes), then in
            # the band: a float32 less a whole number of rows is exact, so a sample's value does not depend
            # on the block it falls in
            along = ((rows_all[r0:r1] if vertical else columns) - d * b).astype(np.float32)
            outside = (along < 0) | (along > limit - 1)  # the view does not see that pixel
            if vertical:
                map_x, map_y = np.broadcast_to(columns.astype(np.float32), along.shape), along - np.float32(a)
            else:
                map_x, map_y = along, np.broadcast_to((rows_all[r0:r1] - a).astype(np.float32), along.shape)
            value = cv2.remap(stack[i, a:z].astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
            value[outside] = np.nan
            samples[i] = value
        out[r0:r1] = median_of_views(samples)

    # blocks in threads (OpenCV's remap and NumPy's element-wise work release the GIL): each writes its own rows,
    # so the texture is the same for any number of threads
    from concurrent.futures import ThreadPoolExecutor

    from ici_cli.threads import worker_threads

    with ThreadPoolExecutor(max_workers=worker_threads()) as pool:
        list(pool.map(block, range(0, height, step)))
    return out


def median_of_views(samples: np.ndarray) -> np.ndarray:
    """The median over axis 0 of float32 samples, NaN ignored (at least one finite per pixel), as np.nanmedian
    gives it: sorted with NaN as +inf, the mean of the middle two of each pixel's k finite values. 2.5× faster
    than np.nanmedian, which takes masked arrays for any NaN (60 % of a 20 000-trigger texture's 5.6 s).

    Up to NETWORK_VIEWS views the values are sorted by a sorting network (element-wise minima and maxima of
    whole images, the same order as a sort): 9 views 1.6× faster than NumPy's sort along the views, which sorts
    each pixel's few values apart; beyond, the network's comparators outgrow the sort."""
    ordered = np.where(np.isnan(samples), np.float32(np.inf), samples)
    if len(ordered) <= NETWORK_VIEWS:
        low_of_pair = np.empty_like(ordered[0])
        for a, b in sorting_network(len(ordered)):
            np.minimum(ordered[a], ordered[b], out=low_of_pair)
            np.maximum(ordered[a], ordered[b], out=ordered[b])
            ordered[a] = low_of_pair
    else:
        ordered.sort(axis=0)
    k = np.count_nonzero(np.isfinite(ordered), axis=0)
    low = np.take_along_axis(ordered, ((k - 1) // 2)[None], 0)[0]
    high = np.take_along_axis(ordered, (k // 2)[None], 0)[0]
    return (low + high) * np.float32(0.5)


#: up to this many views :func:`median_of_views` sorts by a network (16 views: 63 comparators, as fast as a sort)
NETWORK_VIEWS = 16


@functools.lru_cache(maxsize=None)
def sorting_network(n: int) -> tuple[tuple[int, int], ...]:
    """Comparators (i, j), i < j, that sort n values when each puts the smaller of positions i and j at i:
    Batcher's odd-even merge sort for the next power of two, without the comparators that reach past n (those
    positions would hold +inf, which no comparator moves)."""
    size = 1
    while size < n:
        size *= 2
    pairs = []
    merged = 1  # the length of the sorted runs being merged
    while merged < size:
        gap = merged
        while gap >= 1:
            for start in range(gap % merged, size - gap, 2 * gap):
                for i in range(min(gap, size - start - gap)):
                    # only within one pair of runs being merged
                    if (start + i) // (2 * merged) == (start + i + gap) // (2 * merged):
                        pairs.append((start + i, start + i + gap))
            gap //= 2
        merged *= 2
    return tuple((i, j) for i, j in pairs if j < n)


#: output pixels per block of :func:`all_in_focus`
CHUNK_PIXELS = 1 << 18
