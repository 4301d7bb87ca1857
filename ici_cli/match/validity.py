"""What each pixel's validity means: a bit code per pixel of the reference image, and input masks.

``valid.tif`` says whether a pixel passed the checks; ``validity.tif`` (uint16) says why or why not, one bit
per reason, as CNES Pandora's validity mask does. Some bits invalidate the pixel (occluded, mismatch, speckle,
masked, no match in range, rejected); the others describe it (border, range incomplete, low texture, filled).

Input masks (``--mask-left`` / ``--mask-right``) mark the pixels without data (0 in the mask image): a masked
reference pixel is never matched (no disparity, even with hole filling) and a masked pixel of the other image is
never a match (its costs carry no evidence, so aggregation decides from the neighbours).

Conventions as in :mod:`ici_cli.match`: the other view sees reference pixel x at x − d·b (px, same row).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: bit → (name, meaning, whether the pixel is invalid because of it)
VALIDITY_BITS: dict[int, tuple[str, str, bool]] = {
    1: ("border", "within the census window of the image border (the window is padded)", False),
    2: ("no_match_in_range", "every disparity of the range puts the match outside the other image", True),
    4: ("range_incomplete", "part of the disparity range puts the match outside the other image", False),
    8: ("occluded", "failed the left-right check (seen by one camera only, or a mismatch)", True),
    16: ("mismatch", "the second-best cost is too close to the best (--uniqueness)", True),
    32: ("speckle", "in a small region that disagrees with its surroundings (--speckle-size)", True),
    64: ("low_texture", "grey levels in the census window vary by less than 2 grey levels (std, 8-bit scale)", False),
    128: ("filled", "the disparity is interpolated from the valid neighbours (--fill)", False),
    256: ("masked_reference", "no data in the reference image (--mask-left)", True),
    512: ("masked_other", "the match falls on a pixel without data in the other image (--mask-right)", True),
    1024: ("rejected", "invalid by the backend's own checks, which do not say which one (OpenCV)", False),
}
BIT = {name: bit for bit, (name, _, _) in VALIDITY_BITS.items()}

#: standard deviation (grey levels, 8-bit scale) of the census window below which a pixel is "low texture":
#: about the noise of an 8-bit camera, so its census bits are decided by noise
LOW_TEXTURE = 2.0


@dataclass(frozen=True)
class Masks:
    """Where the images have data, (H, W) bool each (True = use the pixel); None = everywhere."""

    reference: np.ndarray | None = None
    other: np.ndarray | None = None

    def transposed(self) -> "Masks":
        def t(mask):
            return None if mask is None else np.ascontiguousarray(mask.T)

        return Masks(t(self.reference), t(self.other))


def mask_costs(volume: np.ndarray, labels: np.ndarray, masks: Masks, no_evidence: int) -> None:
    """Set the costs of masked pixels in ``volume`` (H, D, W) to ``no_evidence``, in place: every label of a masked
    reference pixel, and every label whose match (x − d, the two whole pixels around it) has no data."""
    h, n, w = volume.shape
    if masks.reference is not None:
        cells = volume.transpose(0, 2, 1)  # (H, W, D) view
        cells[~masks.reference] = no_evidence
    if masks.other is not None:
        missing = ~masks.other
        if not missing.any():
            return
        for j, d in enumerate(labels):
            for shift in {int(np.floor(d)), int(np.ceil(d))}:
                hit = _shifted(missing, shift)
                plane = volume[:, j, :]
                plane[hit] = no_evidence


def _shifted(missing: np.ndarray, shift: int) -> np.ndarray:
    """``out[y, x] = missing[y, x − shift]`` (False where x − shift leaves the image)."""
    h, w = missing.shape
    out = np.zeros_like(missing)
    if abs(shift) >= w:
        return out
    if shift >= 0:
        out[:, shift:] = missing[:, : w - shift]
    else:
        out[:, :shift] = missing[:, -shift:]
    return out


def range_reasons(width: int, min_disparity: float, max_disparity: float, baselines: list[float]) -> np.ndarray:
    """The range bits of every column (W,) uint16: no disparity of the range, or only part of it, puts the match
    (x − d·b) inside the other image, for any view (``baselines``: the views', [1.0] for a pair)."""
    x = np.arange(width, dtype=np.float64)
    none_inside = np.ones(width, bool)
    incomplete = np.zeros(width, bool)
    for b in baselines:
        lo, hi = sorted((min_disparity * b, max_disparity * b))
        # x − s lies in 0 … W − 1 for the shifts s in x − (W − 1) … x
        outside_all = (hi < x - (width - 1)) | (lo > x)
        none_inside &= outside_all
        incomplete |= outside_all | (lo < x - (width - 1)) | (hi > x)
    reasons = np.zeros(width, np.uint16)
    reasons[none_inside] |= BIT["no_match_in_range"]
    reasons[incomplete & ~none_inside] |= BIT["range_incomplete"]
    return reasons


def validity_codes(reference_grey: np.ndarray, disparity: np.ndarray, valid: np.ndarray, reasons: np.ndarray,
                   census_window: tuple[int, int], *, edges: tuple[bool, bool, bool, bool] = (True,) * 4) -> np.ndarray:
    """The uint16 code of every pixel (see ``VALIDITY_BITS``): the matcher's ``reasons`` (occluded, mismatch,
    speckle, masked, range, rejected) with the descriptive bits added: border and low texture from the reference's
    grey levels in the census window (width, height px), filled where the final ``disparity`` is finite but the
    pixel not ``valid``.

    ``edges`` (top, bottom, left, right): which sides of these maps are the image's own edges, False for the sides
    of a strip cut inside the image (no border there; its overlap holds the window's context)."""
    import cv2

    h, w = disparity.shape
    codes = np.asarray(reasons, np.uint16).copy()
    rx, ry = census_window[0] // 2, census_window[1] // 2
    top, bottom, left, right = edges
    border = np.zeros((h, w), bool)
    if top:
        border[:ry] = True
    if bottom:
        border[h - ry:] = True
    if left:
        border[:, :rx] = True
    if right:
        border[:, w - rx:] = True
    codes[border] |= BIT["border"]
    g = np.asarray(reference_grey, np.float32)
    size = (int(census_window[0]), int(census_window[1]))
    mean = cv2.blur(g, size, borderType=cv2.BORDER_REPLICATE)
    variance = cv2.blur(g * g, size, borderType=cv2.BORDER_REPLICATE) - mean * mean
    codes[variance < LOW_TEXTURE ** 2] |= BIT["low_texture"]
    codes[~valid & np.isfinite(disparity)] |= BIT["filled"]
    return codes


def mask_reasons(disparity: np.ndarray, masks: Masks | None) -> np.ndarray:
    """The masked bits of a pair's disparity (H, W) px before filling: the reference pixel has no data, or its match
    (x − d, rounded) falls on a pixel of the other image without data."""
    h, w = disparity.shape
    reasons = np.zeros((h, w), np.uint16)
    if masks is None:
        return reasons
    if masks.reference is not None:
        reasons[~masks.reference] |= BIT["masked_reference"]
    if masks.other is not None:
        column = np.round(np.arange(w)[None, :] - np.nan_to_num(disparity, nan=np.inf))
        inside = np.isfinite(column) & (column >= 0) & (column <= w - 1)
        rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
        lands = np.zeros((h, w), bool)
        lands[inside] = ~masks.other[rows[inside], column[inside].astype(np.int64)]
        reasons[lands] |= BIT["masked_other"]
    return reasons


def invalidating(codes: np.ndarray) -> np.ndarray:
    """Where a code holds a reason that makes the pixel invalid."""
    bits = sum(bit for bit, (_, _, invalid) in VALIDITY_BITS.items() if invalid)
    return (codes & np.uint16(bits)) != 0


def summary(codes: np.ndarray) -> dict[str, float]:
    """Percent of the pixels with each bit set (bits that occur only)."""
    out = {}
    for bit, (name, _, _) in VALIDITY_BITS.items():
        share = float(((codes & np.uint16(bit)) != 0).mean())
        if share > 0:
            out[name] = round(100 * share, 2)
    return out


#: a match looks like the wrong range or swapped views when more than this share of its pixels lie at one end of
#: the range searched (the Middlebury pairs with their ranges: at most 5 %; Motorcycle's views swapped: 68 % at
#: 0 px, its range cut to 0 … 40 px where half the scene lies beyond: 19 % at 40 px). A line-scan stack's heights
#: at an end of their range are clamped there (a stage at the lowest height searched has half its pixels clamped
#: and its level biased up)
SUSPECT_END_SHARE = 0.1
#: … except at a pair's disparity 0, where a far background rightly lies, unless fewer than this share of the
#: pixels are valid (those pairs: 64–96 %; swapped 15 %)
SUSPECT_VALID_SHARE = 0.6
#: a pair where fewer than this share of the pixels pass the checks was matched over a range that misses much of
#: the scene, unrectified, or swapped: the real pairs here pass 64–96 % (Piano under other lighting the lowest);
#: a chessboard pair of OpenCV's stereo set (left01), its board at ~100 px, matched over 0 … 63 px: 25 % (over
#: 0 … 159 px 37 %: a fifth of that scene has no texture)
MOSTLY_INVALID_SHARE = 0.4


def range_end_shares(disparity: np.ndarray, low: float, high: float, step: float) -> tuple[float, float]:
    """Shares of the pixels with a disparity (finite) that lie within half a label (``step`` px) of the smallest
    (``low``) and of the largest (``high``) disparity searched: where the true disparities lie beyond an end of
    the range (too narrow a range, or the views swapped, which makes them negative), the matches pile up there.
    """
    d = np.asarray(disparity, np.float32)
    finite = np.isfinite(d)
    count = max(int(finite.sum()), 1)
    half = np.float32(0.5 * step)
    return (int((finite & (d <= np.float32(low) + half)).sum()) / count,
            int((finite & (d >= np.float32(high) - half)).sum()) / count)


def legend() -> dict[str, str]:
    """Bit → "name: meaning", for the TIFF's metadata and the docs."""
    return {str(bit): f"{name}: {meaning}" for bit, (name, meaning, _) in VALIDITY_BITS.items()}
