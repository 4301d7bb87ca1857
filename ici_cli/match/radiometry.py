"""The grey levels of two real cameras: how the other view's relate to the reference's at the pixels a match
paired, and the other view brought onto the reference's where a smooth local gain and offset explain them.

Two cameras never agree exactly: exposure, black level, vignetting and lighting differ a little between them,
and smoothly across the image. AD-census (census plus the absolute difference of grey levels) is the more
accurate cost where the views agree (Middlebury v2: Tsukuba 3.1 against census's 4.7 % bad-1), and census,
which compares only the order of grey levels, the robust one. ``cost="auto"`` chooses between them by the two
views' histograms (ici_cli.match.concrete_cost), which miss what histograms do not show: a ±10 % lighting
gradient or a 10 % vignetting of one view leaves the quantiles within a few levels and cost AD-census 1–2.4
points of bad-1 (Tsukuba, Motorcycle, Piano).

So after a pair's AD-census match, the reference's grey levels are fitted at the pixels that passed its checks
by a gain and an offset of the other view's, in a Gaussian window of a sixteenth of the image, per colour
channel (a guided filter's local linear model, over a window wide enough to hold texture; on the pair at half
size, the fields being smooth): ref ≈ a(x, y) · other + b(x, y). Where the fit removes at least EXPLAINED of
the median residual and what it leaves is within RELIABLE_RESIDUAL of the reference's texture, the other view
is corrected by it and the pair matched again with AD-census, whichever cost the histograms chose. Measured on
the eight real pairs of docs/benchmarks.md and under gradients, vignetting, gains, offsets and tone curves of
the right view: every pair the rule matched again came out better (Cones 2.77 → 2.61 %; Tsukuba under a ±10 %
gradient 5.52 → 3.45; Teddy under a 30 % vignetting, which the histograms send to census, 6.54 → 6.0).
Two cameras' tone curves differ too (another exposure, another gamma): where a global monotone curve of the
other view's grey levels, fitted at the same pixels, leaves clearly less than the gain and offset alone, the
curve is applied first and the local gain and offset fitted on top.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: share of the raw views' median residual the fit must remove for the pair to be matched again (a second
#: match doubles the time): then the views' difference is mostly their grey levels, not their noise. Removing
#: 61–87 % (Tsukuba, Venus, Teddy and Motorcycle under gradients of ±5–10 % or a gamma of 0.9, Cones as given),
#: the second match gained 0.1–2.9 points of bad-1; removing 41–54 % (Teddy and Motorcycle as given, Tsukuba
#: under a ±5 % gradient or a 10 % vignetting, Piano under a 10 % vignetting) it gained 0.5–2.2 points too, at
#: twice the time of a match whose result was already within 1.2 points; Venus as given 22 % (1.07 → 1.09)
EXPLAINED = 0.6
#: the fit's median residual, as a share of the reference's texture (median |I − its σ 2 px blur|), above which
#: no smooth linear relation explains the two views: the views of one scene under one light leave 0.13–0.27 of
#: it (the same pairs), other exposure or lighting 0.35–2
RELIABLE_RESIDUAL = 0.3
#: share of its pixels the other view may have clipped where the reference has not and still be corrected: a
#: clipped pixel's corrected grey level is no grey level of the scene, and AD-census compared those (Motorcycle
#: under a gain of 2, 29 % clipped: 24.0 % bad-1 matched corrected, 17.2 with census as the histograms chose)
SATURATED = 0.02
#: σ of the fit's window as a share of the image's longer side
WINDOW_SHARE = 1 / 16
#: grey levels of a pixel left out of the fit as clipped (its value is not the scene's)
CLIPPED = 2.0
#: the fit's ridge, grey levels²: a window with less texture than this keeps a gain near the ratio of its means
RIDGE = 4.0
#: the fit is made on the pair at 1/FIT_SCALE of its size, and its window sums on a grid BLUR_STEP times
#: coarser still (the window's σ is 4–5 of those cells and more)
FIT_SCALE, BLUR_STEP = 2, 4
#: σ of the first, gain-only window as a share of the fit's
NEAR = 0.5
#: the smallest fitted image (px, shorter side) and share of matched pixels worth fitting
MIN_SIDE, MIN_MATCHED = 24, 0.05
#: the other camera's tone curve (:func:`tone_curve`) is applied before the local gain and offset where the fit
#: with it leaves at most this share of the residual the gain and offset leave alone. A gamma or another
#: exposure's curve is no gain and offset: with it Tsukuba under a gamma of 0.7 / 1.4 moved by +0.19 / +0.42
#: points of bad-1 instead of +1.12 / +1.29, Cones by −0.03 / +0.00 instead of +1.04 / +0.24, and Motorcycle
#: im0/im1E (another exposure of the same rig) went 4.98 → 4.15 %. Under a lighting gradient the curve explains
#: little more than the gain and offset, and taken there it cost up to 1.1 points (Cones under ±25 %)
TONE_CURVE_SHARE = 0.8
#: matched pixels a grey level of the other view needs for its own median in the tone curve
TONE_CURVE_SAMPLES = 20


@dataclass(frozen=True)
class GreyLevelFit:
    """How the other view's grey levels relate to the reference's at the matched pixels: the median residuals
    (grey levels, 8-bit scale) of the raw and of the fitted view, beside the reference's texture on the same
    scale, and whether the pair was matched again with the other view corrected by the fit."""

    residual_raw: float
    residual_fitted: float
    texture: float
    corrected: bool
    #: share of the pixels clipped (at 0 or 255 within CLIPPED) in the other view and not in the reference
    clipped: float = 0.0
    #: whether the other view's grey levels went through a fitted tone curve before the local gain and offset
    tone_curve: bool = False

    @property
    def worth_a_second_match(self) -> bool:
        return (self.residual_fitted <= (1 - EXPLAINED) * self.residual_raw
                and self.residual_fitted <= RELIABLE_RESIDUAL * self.texture and self.clipped <= SATURATED)

    def describe(self) -> dict:
        return {"residual_raw_levels": round(self.residual_raw, 3),
                "residual_fitted_levels": round(self.residual_fitted, 3),
                "texture_levels": round(self.texture, 3), "clipped_share": round(self.clipped, 4),
                "tone_curve": self.tone_curve, "matched_again_corrected": self.corrected}


def _toned(values: np.ndarray, curve: np.ndarray | None) -> np.ndarray:
    """Grey levels through a :func:`tone_curve` (256 values, one per level; linear between them); as they are
    without one."""
    return values if curve is None else np.interp(values, np.arange(256), curve).astype(np.float32)


def _channels(image: np.ndarray) -> list[np.ndarray]:
    image = np.asarray(image, np.float32)
    return [image] if image.ndim == 2 else [np.ascontiguousarray(image[..., c]) for c in range(image.shape[2])]


def fit_grey_levels(reference: np.ndarray, other: np.ndarray, disparity: np.ndarray, valid: np.ndarray
                    ) -> tuple[GreyLevelFit, np.ndarray] | None:
    """The fit of the reference's grey levels by the other view's at the pixels a match paired, and the other
    view corrected by it; None where the images are too small or too few of their pixels matched.

    ``reference``, ``other``: (H, W) or (H, W, 3) on the 8-bit scale, the other view where the match saw it
    (moved across its rows where the match re-aligned it); ``disparity`` (H, W) px, the reference's pixel x
    seen at x − d in the other view; ``valid`` (H, W) bool, the pixels that passed the match's checks.
    Returns (the fit, with ``corrected`` False, and the corrected other view, float32 on the 8-bit scale).
    """
    import cv2

    from ici_cli.match.costs import grey

    height, width = reference.shape[:2]
    size = (-(-width // FIT_SCALE), -(-height // FIT_SCALE))
    if min(size) < MIN_SIDE:
        return None
    small = [cv2.resize(np.asarray(image, np.float32), size, interpolation=cv2.INTER_AREA)
             for image in (reference, other)]
    paired = (valid & np.isfinite(disparity)).astype(np.float32)
    share = cv2.resize(paired, size, interpolation=cv2.INTER_AREA)
    # a small pixel is matched where all of its pixels are; its disparity their mean, in small pixels
    summed = cv2.resize(np.where(paired > 0, disparity, 0).astype(np.float32), size, interpolation=cv2.INTER_AREA)
    matched = share > 0.99
    if matched.mean() < MIN_MATCHED:
        return None
    disparity = np.where(matched, summed / np.maximum(share, 1e-6) / FIT_SCALE, 0).astype(np.float32)
    h, w = disparity.shape
    sigma = max(h, w) * WINDOW_SHARE
    coarse_size = (max(1, w // BLUR_STEP), max(1, h // BLUR_STEP))

    def blur(values, share=1.0):  # the window's sums on the coarse grid (17 blurs at full σ were most of the fit)
        shrunk = cv2.resize(values, coarse_size, interpolation=cv2.INTER_AREA)
        shrunk = cv2.GaussianBlur(shrunk, (0, 0), share * sigma / BLUR_STEP, borderType=cv2.BORDER_REFLECT)
        return cv2.resize(shrunk, (w, h), interpolation=cv2.INTER_LINEAR)

    xx, yy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    # the fit lives in the reference's frame; the other view's pixel x_o sees the reference's x_o + d, with d
    # smoothed over the window (the fit is as smooth)
    weight_sum = np.maximum(blur(matched.astype(np.float32)), 1e-3)
    back = xx + blur(disparity) / weight_sum

    # per channel: the reference, the other view as the reference's pixels see it (raw) and the pixels neither
    # clips, the same for the fits with and without the tone curve
    sampled = []
    for ref, oth in zip(_channels(small[0]), _channels(small[1])):
        raw = cv2.remap(oth, xx - disparity, yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        sampled.append((ref, raw, matched & (ref > CLIPPED) & (ref < 255 - CLIPPED) & (raw > CLIPPED)
                        & (raw < 255 - CLIPPED)))

    def local_fit(with_curve: bool):
        """The local gain and offset fit, after the global tone curve where ``with_curve``: per channel the other
        view as the reference's pixels see it (raw), its fitted values, the pixels used, the fields (gain,
        offset) in the other view's frame at full size and the curve (None without)."""
        seen_channels, fitted_channels, usable, fields, curves = [], [], matched.copy(), [], []
        for ref, raw, use in sampled:
            curve = tone_curve(raw[use], ref[use]) if with_curve else None
            curves.append(curve)
            seen = _toned(raw, curve)
            weight = use.astype(np.float32)
            # first the gain alone over a window half as wide (vignetting and lighting change it by ±10 % over the
            # fit's window near the corners, more than one gain per window can hold), then gain and offset
            near = np.clip(blur(weight * ref, NEAR) / np.maximum(blur(weight * seen, NEAR), 1.0), 0.5, 2.0)
            toned, seen = seen, seen * near  # (toned: after the tone curve, before the near gain)
            total = np.maximum(blur(weight), 1e-3)
            mean_ref, mean_oth = blur(weight * ref) / total, blur(weight * seen) / total
            covariance = blur(weight * ref * seen) / total - mean_ref * mean_oth
            variance = blur(weight * seen * seen) / total - mean_oth * mean_oth
            # the regression's gain, drawn towards the ratio of the means where the window has little texture of
            # its own (a gain of covariance / (variance + ridge) alone went to 0 there and flattened the view)
            ratio = mean_ref / np.maximum(mean_oth, 1.0)
            gain = np.clip((covariance + RIDGE * ratio) / (variance + RIDGE), 0.5, 2.0)
            offset = mean_ref - gain * mean_oth
            gain = gain * near
            usable &= use
            seen_channels.append(raw)
            fitted_channels.append(gain * toned + offset)
            # the fields in the other view's frame, at its full size
            fields.append(tuple(cv2.resize(cv2.remap(f, back, yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
                                           (width, height), interpolation=cv2.INTER_LINEAR) for f in (gain, offset)))

        return seen_channels, fitted_channels, usable, fields, curves

    def as_grey(channels):  # the residuals on the grey levels the texture is measured on (colour noise averages)
        return grey(channels[0] if len(channels) == 1 else np.stack(channels, axis=-1)).astype(np.float32)

    g = grey(small[0]).astype(np.float32)
    seen_channels, fitted_channels, usable, fields, curves = local_fit(False)
    if usable.sum() < 100:
        return None
    # the other camera's tone curve first, where it explains clearly more than the gain and offset alone
    curved = local_fit(True)
    _, curved_fitted, curved_usable, _, curved_curves = curved
    if all(curve is not None for curve in curved_curves):
        residual = float(np.median(np.abs(g - as_grey(fitted_channels))[usable]))
        if float(np.median(np.abs(g - as_grey(curved_fitted))[curved_usable])) <= TONE_CURVE_SHARE * residual:
            seen_channels, fitted_channels, usable, fields, curves = curved
    texture = float(np.median(np.abs(g - cv2.GaussianBlur(g, (0, 0), 2.0))[matched]))

    def clipped(image):
        levels = grey(np.asarray(image, np.float32))
        return (levels <= CLIPPED) | (levels >= 255 - CLIPPED)

    fit = GreyLevelFit(residual_raw=float(np.median(np.abs(g - as_grey(seen_channels))[usable])),
                       residual_fitted=float(np.median(np.abs(g - as_grey(fitted_channels))[usable])),
                       texture=texture, corrected=False,
                       clipped=max(0.0, float(np.mean(clipped(other)) - np.mean(clipped(reference)))),
                       tone_curve=curves[0] is not None)
    corrected = [np.clip(a * _toned(channel, curve) + b, 0, 255).astype(np.float32)
                 for channel, (a, b), curve in zip(_channels(other), fields, curves)]
    return fit, corrected[0] if len(corrected) == 1 else np.stack(corrected, axis=-1)


def tone_curve(other: np.ndarray, reference: np.ndarray, *, least: int = TONE_CURVE_SAMPLES) -> np.ndarray | None:
    """The reference's grey level for each of the other view's 256 levels, from the grey levels of matched pixel
    pairs (1-D arrays, the 8-bit scale): the median of the reference's per level of the other's (robust to the
    match's wrong pairs), interpolated across levels with fewer than ``least`` pairs and continued beyond the
    levels seen along the slope of their last 8, made non-decreasing (a camera's response is monotone).
    None where fewer than 8 levels have enough pairs."""
    levels = np.clip(np.round(other), 0, 255).astype(np.int64)
    counts = np.bincount(levels, minlength=256)
    have = counts >= least
    if have.sum() < 8:
        return None
    # one sort by (the other's level, the reference's value): each level's pairs in a run, in order, so that
    # its median is the middle of its run
    ordered = np.sort(levels * 512.0 + np.clip(reference, 0, 255))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    known = np.flatnonzero(have)
    low, high = starts[known] + (counts[known] - 1) // 2, starts[known] + counts[known] // 2
    medians = 0.5 * (ordered[low] + ordered[high]) - known * 512.0
    curve = np.interp(np.arange(256), known, medians)
    # beyond the levels seen: the nearest known slope's line (a gain), not a flat end
    lo, hi = known[0], known[-1]
    if hi - lo >= 8:
        slope_lo = (curve[lo + 8] - curve[lo]) / 8
        slope_hi = (curve[hi] - curve[hi - 8]) / 8
        curve[:lo] = curve[lo] - slope_lo * (lo - np.arange(lo))
        curve[hi + 1:] = curve[hi] + slope_hi * (np.arange(hi + 1, 256) - hi)
    return np.maximum.accumulate(curve).astype(np.float32)
