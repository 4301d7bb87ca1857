"""Matching costs: census (Hamming distance of census transforms) and AD-census, as cost volumes.

A cost volume has shape (H, W, D), dtype uint8, with D disparity labels d_j = d_min + j·step of the
reference (left) image: the cost of pixel (y, x) at label j compares the reference at x with the
other image at x − d_j. Costs are scaled to 0..COST_MAX; pixels whose match falls outside the other
image get COST_MAX (no evidence), so that aggregation carries them through from their neighbours.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

COST_MAX = 127  # keeps SGM's per-path costs (cost + P2) inside uint8/int16 arithmetic with room

#: name -> function(reference, other, labels, window) -> (H, W, D) uint8
COSTS: dict[str, Callable] = {}


def register_cost(name: str):
    def decorate(function):
        COSTS[name] = function
        return function

    return decorate


def in_two_threads(function, items) -> list:
    """Run ``function(part)`` over two halves of ``items`` in two threads (OpenCV and NumPy's bitwise
    kernels release the GIL), returning the results in order. The cost loops are per label and
    independent, so this is where the machine's second core helps."""
    from concurrent.futures import ThreadPoolExecutor

    items = list(items)
    if len(items) < 2:
        return [function(items)]
    half = (len(items) + 1) // 2
    with ThreadPoolExecutor(max_workers=2) as pool:
        return list(pool.map(function, (items[:half], items[half:])))


def census_pair(reference: np.ndarray, other: np.ndarray, window: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Census transforms of both images, one per thread."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=2) as pool:
        a, b = pool.map(lambda image: census_transform(image, window), (reference, other))
    return a, b


def census_transform(image: np.ndarray, window: tuple[int, int] = (9, 7)) -> np.ndarray:
    """Census bits of every pixel, packed into uint64, shape (H, W).

    Bit k is set when neighbour k of the ``window`` (width, height; odd, at most 64 pixels
    besides the centre) is darker than the centre. Borders are replicated. The bits are gathered a
    byte at a time in uint8 planes (8× less memory traffic than shifting uint64s), then viewed as one
    uint64 per pixel.
    """
    width, height = window
    if width % 2 == 0 or height % 2 == 0 or width * height - 1 > 64:
        raise ValueError(f"census window must be odd and hold at most 65 pixels, got {width}x{height}")
    image = np.asarray(image, np.float32)
    rx, ry = width // 2, height // 2
    padded = np.pad(image, ((ry, ry), (rx, rx)), mode="edge")
    h, w = image.shape
    packed = np.zeros((h, w, 8), np.uint8)
    darker = np.empty((h, w), bool)
    bit = 0
    for dy in range(-ry, ry + 1):
        for dx in range(-rx, rx + 1):
            if dx == 0 and dy == 0:
                continue
            np.less(padded[ry + dy: ry + dy + h, rx + dx: rx + dx + w], image, out=darker)
            byte = packed[:, :, bit // 8]
            byte |= darker.view(np.uint8) << np.uint8(bit % 8)
            bit += 1
    return packed.view("<u8")[:, :, 0]


def shift_columns(image: np.ndarray, shift: float) -> tuple[np.ndarray, np.ndarray]:
    """``image`` sampled at x − shift (linear interpolation), and the mask of columns inside the image.

    Integer shifts are exact copies; fractional ones interpolate between the two neighbours.
    """
    h, w = image.shape[:2]
    x = np.arange(w) - shift
    inside = (x >= 0) & (x <= w - 1)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, w - 1)
    x1 = np.clip(x0 + 1, 0, w - 1)
    frac = (x - np.floor(x)).astype(np.float32)
    if np.all(frac == 0):
        return image[:, x0], inside
    frac = frac.reshape((1, w) + (1,) * (image.ndim - 2))
    return image[:, x0] * (1 - frac) + image[:, x1] * frac, inside


def _labels_are_integer(labels: np.ndarray) -> bool:
    return bool(np.all(labels == np.round(labels)))


def census_volume(reference: np.ndarray, other: np.ndarray, labels: np.ndarray, *,
                  window: tuple[int, int] = (9, 7), baseline: float = 1.0,
                  out: np.ndarray | None = None) -> np.ndarray:
    """Census cost volume (H, W, D) uint8 of the pair for disparity ``labels`` × ``baseline``.

    The Hamming distance is scaled from 0..bits to 0..COST_MAX. For fractional shifts the other
    image is interpolated before its census transform (so census sees a consistent patch).
    """
    reference = np.asarray(reference, np.float32)
    other = np.asarray(other, np.float32)
    h, w = reference.shape
    bits = window[0] * window[1] - 1
    lut = np.round(np.arange(bits + 1) * (COST_MAX / bits)).astype(np.uint8)
    volume = np.empty((h, w, labels.size), np.uint8) if out is None else out
    shifts = np.asarray(labels, np.float64) * baseline
    integer = _labels_are_integer(shifts)
    if integer:
        ref_bits, other_bits = census_pair(reference, other, window)
    else:
        ref_bits = census_transform(reference, window)

    def fill(part):
        for j in part:
            shift = shifts[j]
            slice_ = volume[:, :, j]
            if integer:
                s = int(round(shift))
                slice_[:] = COST_MAX
                if s >= 0:
                    if s < w:
                        slice_[:, s:] = lut[np.bitwise_count(ref_bits[:, s:] ^ other_bits[:, : w - s])]
                elif -s < w:
                    slice_[:, : w + s] = lut[np.bitwise_count(ref_bits[:, : w + s] ^ other_bits[:, -s:])]
            else:
                shifted, inside = shift_columns(other, shift)
                cost = lut[np.bitwise_count(ref_bits ^ census_transform(shifted, window))]
                cost[:, ~inside] = COST_MAX
                slice_[:] = cost

    in_two_threads(fill, range(shifts.size))
    return volume


@register_cost("census")
def census_cost(reference, other, labels, *, window=(9, 7), baseline=1.0, out=None, **_):
    return census_volume(_grey(reference), _grey(other), labels, window=window, baseline=baseline, out=out)


@register_cost("ad_census")
def ad_census_cost(reference, other, labels, *, window=(9, 7), baseline=1.0, out=None,
                   lambda_census: float = 30.0, lambda_ad: float = 10.0, **_):
    """AD-census (Mei et al., 2011): ρ(census, λc) + ρ(mean |ΔI| over colour, λAD), ρ(c, λ) = 1 − e^(−c/λ).

    Each robust term is a 256-entry lookup table scaled to half of COST_MAX, so a label costs an XOR,
    a popcount, an absolute difference and two table lookups (OpenCV's SIMD kernels for the 8-bit
    steps). Whole-pixel shifts slice the images; fractional ones interpolate the other image first.
    """
    import cv2

    grey_ref, grey_other = _grey(reference), _grey(other)
    h, w = grey_ref.shape
    bits = window[0] * window[1] - 1
    half = COST_MAX / 2
    census_lut = np.zeros(256, np.uint8)
    census_lut[: bits + 1] = np.round((1 - np.exp(-np.arange(bits + 1) / lambda_census)) * half)
    ad_lut = np.round((1 - np.exp(-np.arange(256) / lambda_ad)) * half).astype(np.uint8)
    channels = 1 if np.ndim(reference) == 2 else np.shape(reference)[2]
    mean = np.full((1, channels), 1.0 / channels, np.float32)  # cv2.transform: mean over colour

    def ad_of(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        diff = cv2.absdiff(a, b)
        return diff if channels == 1 else cv2.transform(diff, mean)

    def to_uint8(image):
        return np.clip(np.round(np.asarray(image, np.float32)), 0, 255).astype(np.uint8)

    ref8 = to_uint8(reference)
    volume = np.empty((h, w, labels.size), np.uint8) if out is None else out
    shifts = np.asarray(labels, np.float64) * baseline
    integer = _labels_are_integer(shifts)
    if integer:
        ref_bits, other_bits = census_pair(grey_ref, grey_other, window)
        other8 = to_uint8(other)
    else:
        ref_bits = census_transform(grey_ref, window)

    def fill(part):
        for j in part:
            shift = shifts[j]
            plane = volume[:, :, j]
            if integer:
                s = int(round(shift))
                plane[:] = COST_MAX
                if abs(s) >= w:
                    continue
                ref_cols, other_cols = (np.s_[s:], np.s_[: w - s]) if s >= 0 else (np.s_[: w + s], np.s_[-s:])
                hamming = np.bitwise_count(ref_bits[:, ref_cols] ^ other_bits[:, other_cols])
                ad = ad_of(ref8[:, ref_cols], other8[:, other_cols])
                plane[:, ref_cols] = cv2.add(cv2.LUT(hamming, census_lut), cv2.LUT(ad, ad_lut))
            else:
                shifted, inside = shift_columns(np.asarray(other, np.float32), shift)
                shifted_grey, _ = shift_columns(grey_other, shift)
                hamming = np.bitwise_count(ref_bits ^ census_transform(shifted_grey, window))
                cost = cv2.add(cv2.LUT(hamming, census_lut), cv2.LUT(ad_of(ref8, to_uint8(shifted)), ad_lut))
                cost[:, ~inside] = COST_MAX
                plane[:] = cost

    in_two_threads(fill, range(shifts.size))
    return volume


def _grey(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image, np.float32)
    if image.ndim == 3:
        return image @ np.array([0.299, 0.587, 0.114], np.float32)
    return image
