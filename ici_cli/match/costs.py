"""Matching costs: census (Hamming distance of census transforms) and AD-census, as cost volumes.

A cost function fills an (H, W, n) uint8 view for n whole-pixel shifts s_j: the cost of pixel (y, x)
at shift j compares the reference at x with the other image at x − s_j. Costs are scaled to
0..COST_MAX; pixels whose match falls outside the other image get COST_MAX (no evidence), so that
aggregation carries them through from their neighbours. Fractional disparities are interpolated
between whole-pixel shifts by the caller (``ici_cli.match.numpy_backend``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ici_cli.levels import as_uint8
from ici_cli.threads import worker_threads

COST_MAX = 127  # keeps SGM's per-path costs (cost + P2) inside uint8/int16 arithmetic with room
#: AD-census's λ of the census term (bits) and of the absolute difference (grey levels), Mei et al. 2011
LAMBDA_CENSUS = 30.0
LAMBDA_AD = 10.0

#: name -> function(reference, other, shifts, *, window, out, cache) -> (H, W, n) uint8; ``cache`` (a dict or
#: None) keeps what depends on the reference alone across calls with the same reference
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
    if len(items) < 2 or worker_threads() == 1:
        return [function(items)]
    half = (len(items) + 1) // 2
    with ThreadPoolExecutor(max_workers=2) as pool:
        return list(pool.map(function, (items[:half], items[half:])))


def census_pair(reference: np.ndarray, other: np.ndarray, window: tuple[int, int],
                cache: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Census transforms of both images, one per thread; the reference's is kept in ``cache`` when given
    (a multi-view or sub-pixel volume matches one reference against many resampled images)."""
    from concurrent.futures import ThreadPoolExecutor

    key = ("census", tuple(window))
    if cache is not None and key in cache:
        return cache[key], census_transform(other, window)
    with ThreadPoolExecutor(max_workers=worker_threads()) as pool:
        a, b = pool.map(lambda image: census_transform(image, window), (reference, other))
    if cache is not None:
        cache[key] = a
    return a, b


#: pixels per block of rows of the census transform
CENSUS_BLOCK_PIXELS = 1 << 17


def census_transform(image: np.ndarray, window: tuple[int, int] = (9, 7), rows: np.ndarray | None = None) -> np.ndarray:
    """Census bits of every pixel, packed into uint64, shape (H, W); of the listed ``rows`` only, (len(rows), W).

    Bit k is set when neighbour k of the ``window`` (width, height; odd, at most 64 pixels besides the
    centre) is darker than the centre, neighbours in row-major order. Borders are replicated. The
    comparison runs on 8-bit grey values (rounded) with OpenCV's SIMD kernels, a byte of bits at a
    time, and the eight bytes of a pixel are then viewed as one uint64.
    """
    import cv2

    width, height = window
    if width % 2 == 0 or height % 2 == 0 or width * height - 1 > 64:
        raise ValueError(f"census window must be odd and hold at most 65 pixels, got {width}x{height}")
    image = as_uint8(image)
    bits = width * height - 1
    rx, ry = width // 2, height // 2
    padded = cv2.copyMakeBorder(image, ry, ry, rx, rx, cv2.BORDER_REPLICATE)
    w = image.shape[1]
    listed = np.arange(image.shape[0]) if rows is None else np.asarray(rows, np.int64)
    h = listed.size
    out = np.empty((h, w, 8), np.uint8)
    # blocks of rows whose images and eight bit planes stay in the core's cache across the 62 comparisons
    # (1.6× faster than whole images on a 421 × 5000 strip; an image up to ~300 rows × 500 px is one block)
    block = max(8, CENSUS_BLOCK_PIXELS // max(w, 1))
    planes = np.empty((8, min(h, block), w), np.uint8)
    darker = np.empty((min(h, block), w), np.uint8)
    for r0 in range(0, h, block):
        n = min(h, r0 + block) - r0
        # every row, as slices; listed rows, gathered
        at = slice(r0, r0 + n) if rows is None else listed[r0: r0 + n]
        centre = image[at]
        packed, dark = planes[:, :n], darker[:n]
        packed[(bits + 7) // 8:] = 0  # bytes no neighbour reaches (a window of fewer than 57 neighbours)
        bit = 0
        for dy in range(-ry, ry + 1):
            near = slice(r0 + ry + dy, r0 + ry + dy + n) if rows is None else listed[r0: r0 + n] + ry + dy
            band = padded[near]
            for dx in range(-rx, rx + 1):
                if dx == 0 and dy == 0:
                    continue
                neighbour = band[:, rx + dx: rx + dx + w]
                byte = packed[bit // 8]
                if bit % 8 == 0:  # a byte's first bit is written, not or-ed into a zeroed plane
                    cv2.compare(neighbour, centre, cv2.CMP_LT, dst=byte)  # 0/255
                    cv2.bitwise_and(byte, 1, dst=byte)
                else:  # the bit set where the neighbour is darker: one masked pass instead of an and and an or
                    cv2.compare(neighbour, centre, cv2.CMP_LT, dst=dark)
                    cv2.bitwise_or(byte, 1 << (bit % 8), dst=byte, mask=dark)
                bit += 1
        # the eight bit planes interleaved into each pixel's eight bytes by OpenCV's merge (2.5× NumPy's copy
        # of the transposed planes, which had been a third of the transform)
        cv2.merge(list(packed), dst=out[r0: r0 + n])
    return out.view("<u8")[:, :, 0]


def shift_columns(image: np.ndarray, shift: float) -> tuple[np.ndarray, np.ndarray]:
    """``image`` sampled at x − shift and the mask of columns whose sample lies inside the image.

    Cubic convolution (Keys, a = −0.5; edges replicated): linear interpolation blurs a half-pixel shift
    with [½, ½] but leaves a whole one sharp, so matching costs would favour whole shifts of every view and
    bias sub-pixel disparities (tens of µm per step on the ICI sample); the cubic kernel keeps the contrast.
    The shift is the same for every pixel, so it is one 4-tap filter (OpenCV) and a whole-column shift.
    """
    import cv2

    h, w = image.shape[:2]
    inside = (np.arange(w) - shift >= 0) & (np.arange(w) - shift <= w - 1)
    whole = int(np.floor(shift))
    t = float(shift) - whole
    image = np.asarray(image, np.float32)
    if t == 0:
        filtered, offset = image, whole
    else:
        f = 1.0 - t  # x − shift = (x − whole − 1) + f: interpolate at +f from column x − whole − 1
        taps = np.array([((-0.5 * f + 1.0) * f - 0.5) * f, (1.5 * f - 2.5) * f * f + 1.0,
                         ((-1.5 * f + 2.0) * f + 0.5) * f, (0.5 * f - 0.5) * f * f], np.float32)
        filtered = cv2.filter2D(image, -1, taps[None, :], anchor=(1, 0), borderType=cv2.BORDER_REPLICATE)
        if filtered.ndim < image.ndim:  # OpenCV drops a single channel axis
            filtered = filtered[..., None]
        offset = whole + 1
    return filtered[:, np.clip(np.arange(w) - offset, 0, w - 1)], inside


def _columns(shift: int, width: int):
    """Column slices (reference, other) that overlap for a whole-pixel shift (x_other = x_ref − shift)."""
    return (np.s_[shift:], np.s_[: width - shift]) if shift >= 0 else (np.s_[: width + shift], np.s_[-shift:])


def census_volume(reference: np.ndarray, other: np.ndarray, shifts: np.ndarray, *,
                  window: tuple[int, int] = (9, 7), out: np.ndarray | None = None,
                  cache: dict | None = None) -> np.ndarray:
    """Census cost volume (H, W, n) uint8 for whole-pixel ``shifts``: Hamming distance scaled to 0..COST_MAX."""
    reference, other = census_image(reference), census_image(other)
    h, w = reference.shape
    volume = np.empty((h, w, len(shifts)), np.uint8) if out is None else out
    ref_bits, other_bits = census_pair(reference, other, window, cache)
    pair = PairCost(ref_bits, other_bits, *cost_tables("census", window), bits=window[0] * window[1] - 1)

    def fill(part):
        scratch = _scratch(h, w)
        for rows in _row_blocks(h, w):
            for j in part:
                pair.plane(rows, int(shifts[j]), volume[rows, :, j], scratch)

    in_two_threads(fill, range(len(shifts)))
    return volume


#: census words per block of the cost loops (512 kB): a block's words and distances stay in the processor's cache
#: across the labels (2× faster than whole planes on a 421 × 5000 strip; an image a few hundred pixels wide
#: is a few blocks, whose calls then cost less than the loop over them)
BLOCK_WORDS = 1 << 16


def _block_rows(height: int, width: int) -> int:
    """Rows per block: BLOCK_WORDS census words, at least 8 rows, at most the image."""
    return min(height, max(8, BLOCK_WORDS // max(width, 1)))


def _row_blocks(height: int, width: int):
    rows = _block_rows(height, width)
    return [np.s_[y: min(height, y + rows)] for y in range(0, height, rows)]


def _scratch(height: int, width: int, rows: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One block's buffers for :func:`_hamming` and :meth:`PairCost.plane` (one set per thread): blocks of
    ``rows`` rows, by default those of :func:`_row_blocks`."""
    rows = _block_rows(height, width) if rows is None else rows
    return np.empty((rows, width), np.uint64), np.empty((rows, width), np.uint8), np.empty((rows, width), np.uint8)


def _hamming(a: np.ndarray, b: np.ndarray, scratch) -> np.ndarray:
    """Hamming distances (uint8) of two blocks of census words, in ``scratch`` (valid until the next call)."""
    n, m = a.shape
    xor = np.bitwise_xor(a, b, out=scratch[0][:n, :m])
    return np.bitwise_count(xor, out=scratch[1][:n, :m])


def cost_tables(cost: str, window: tuple[int, int]) -> tuple[np.ndarray, np.ndarray | None]:
    """The look-up tables of a cost: (Hamming distance → cost, |ΔI| → cost or None for the plain census).

    Census: the distance scaled to 0..COST_MAX. AD-census (Mei et al., 2011): ρ(c, λ) = 1 − e^(−c/λ) of the
    distance (λ 30) and of the absolute difference (λ 10), each scaled to half of COST_MAX."""
    bits = window[0] * window[1] - 1
    if cost == "census":  # 256 entries, as OpenCV's LUT takes them (distances above ``bits`` do not occur)
        census_lut = np.full(256, COST_MAX, np.uint8)
        census_lut[: bits + 1] = np.round(np.arange(bits + 1) * (COST_MAX / bits))
        return census_lut, None
    half = COST_MAX / 2
    census_lut = np.zeros(256, np.uint8)
    census_lut[: bits + 1] = np.round((1 - np.exp(-np.arange(bits + 1) / LAMBDA_CENSUS)) * half)
    return census_lut, np.round((1 - np.exp(-np.arange(256) / LAMBDA_AD)) * half).astype(np.uint8)


class PairCost:
    """The cost of a reference against one view at whole-pixel shifts, a block of rows at a time.

    ``ref_bits``/``other_bits``: census words (H, W) uint64; ``census_lut``, ``ad_lut``: :func:`cost_tables`;
    ``ref8``/``other8``: 8-bit grey or colour images for the absolute difference (AD-census only).
    """

    def __init__(self, ref_bits, other_bits, census_lut, ad_lut=None, ref8=None, other8=None, *, bits: int):
        self.ref_bits, self.other_bits, self.bits = ref_bits, other_bits, bits
        self.census_lut, self.ad_lut = census_lut, ad_lut
        self.ref8, self.other8 = ref8, other8
        channels = 1 if ref8 is None or ref8.ndim == 2 else ref8.shape[2]
        self.mean = None if channels == 1 else np.full((1, channels), 1.0 / channels, np.float32)

    def plane(self, rows: slice, shift: int, out: np.ndarray, scratch, census_shift: int | None = None) -> np.ndarray:
        """Fill ``out`` (rows, W) uint8 with the costs of those rows at ``shift`` (COST_MAX where the match
        falls outside the view); ``census_shift``: the census term's own whole shift, if another."""
        import cv2

        w = self.ref_bits.shape[1]
        census_shift = shift if census_shift is None else census_shift
        if max(abs(shift), abs(census_shift)) >= w:
            out[:] = COST_MAX
            return out
        ref_cols, other_cols = _columns(shift, w)
        out[:, : max(shift, 0)] = COST_MAX  # only the columns whose match falls outside the view
        out[:, w + min(shift, 0):] = COST_MAX
        if census_shift == shift:
            hamming = _hamming(self.ref_bits[rows, ref_cols], self.other_bits[rows, other_cols], scratch)
        else:  # the census term at its own shift (no match there: the largest distance)
            block = scratch[2][: out.shape[0]]
            block[:] = self.bits
            rc, oc = _columns(census_shift, w)
            block[:, rc] = _hamming(self.ref_bits[rows, rc], self.other_bits[rows, oc], scratch)
            hamming = np.ascontiguousarray(block[:, ref_cols])
        if self.ad_lut is None:  # OpenCV's table look-up: 1.7× NumPy's indexing and copy
            target = out[:, ref_cols]
            if target.strides[1] == target.itemsize:  # OpenCV writes into rows apart in memory, as here
                cv2.LUT(hamming, self.census_lut, dst=target)
            else:  # a plane of a volume whose labels are interleaved
                target[:] = cv2.LUT(hamming, self.census_lut)
            return out
        diff = cv2.absdiff(self.ref8[rows, ref_cols], self.other8[rows, other_cols])
        ad = diff if self.mean is None else cv2.transform(diff, self.mean)
        out[:, ref_cols] = cv2.add(cv2.LUT(hamming, self.census_lut), cv2.LUT(ad, self.ad_lut))
        return out


@register_cost("census")
def census_cost(reference, other, shifts, *, window=(9, 7), out=None, cache=None):
    return census_volume(reference, other, shifts, window=window, out=out, cache=cache)


@register_cost("ad_census")
def ad_census_cost(reference, other, shifts, *, window=(9, 7), out=None, cache=None,
                   census_other: np.ndarray | None = None, census_shifts: np.ndarray | None = None):
    """AD-census (Mei et al., 2011): ρ(census, λc) + ρ(mean |ΔI| over colour, λAD), ρ(c, λ) = 1 − e^(−c/λ).

    Each robust term is a 256-entry lookup table scaled to half of COST_MAX, so a shift costs an XOR,
    a popcount, an absolute difference and two table lookups (OpenCV's SIMD kernels for the 8-bit
    steps). ``census_other`` / ``census_shifts``: take the census term from these bits at these shifts
    instead (the nearest whole shift of the unresampled image, for fast sub-pixel volumes).
    """
    grey_ref, grey_other = census_image(reference), census_image(other)
    h, w = grey_ref.shape
    if census_other is None:
        ref_bits, other_bits = census_pair(grey_ref, grey_other, window, cache)
        census_shifts = shifts
    else:
        key = ("census", tuple(window))
        ref_bits = cache[key] if cache is not None and key in cache else census_transform(grey_ref, window)
        if cache is not None:
            cache[key] = ref_bits
        other_bits = census_other
    pair = PairCost(ref_bits, other_bits, *cost_tables("ad_census", window), as_uint8(reference), as_uint8(other),
                    bits=window[0] * window[1] - 1)
    volume = np.empty((h, w, len(shifts)), np.uint8) if out is None else out

    def fill(part):
        scratch = _scratch(h, w)
        for rows in _row_blocks(h, w):
            for j in part:
                pair.plane(rows, int(shifts[j]), volume[rows, :, j], scratch, census_shift=int(census_shifts[j]))

    in_two_threads(fill, range(len(shifts)))
    return volume


def census_image(image: np.ndarray) -> np.ndarray:
    """The grey image a census compares: an 8-bit grey image as it is (the census rounds to 8 bits anyway, so a
    float copy would only be rounded back), anything else through :func:`grey`."""
    image = np.asarray(image)
    return image if image.dtype == np.uint8 and image.ndim == 2 else grey(image)


def grey(image: np.ndarray) -> np.ndarray:
    """Float32 grey values (H, W): luma for RGB, the image itself otherwise."""
    image = np.asarray(image, np.float32)
    if image.ndim == 3:
        return image @ np.array([0.299, 0.587, 0.114], np.float32)
    return image
