"""Fusion of the disparity maps of several stereo pairs that share a reference camera (Meier et al. 2014).

A line parallel to a pair's epipolar line cannot be matched by that pair, and SGM reports the wrong
match with an excellent score; a pair with a perpendicular baseline sees the same line across its
epipolar line and matches it. Meier et al. (2014, section V) predict where each pair fails from its
SGM score image alone and take each pixel from the pair least likely to have failed.

Conventions: every map is (H, W) in the reference image's orientation; disparities are in px of the
*first* pair's units (the caller scales the others by the ratio of f·B, see ``ici_cli.cli.fuse``); scores
are our matching cost, 0 = perfect … 1 = no evidence (``ici match``'s score.tif). Methods are registered
by name in ``METHODS``: ``fault`` (Meier et al.'s), and the two baselines the paper argues against, ``average``
(score-weighted average of all pairs) and ``lowest-score`` (per pixel the pair with the better score).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

EPIPOLAR = ("horizontal", "vertical")


@dataclass(frozen=True)
class PairMaps:
    """One pair's match in the reference orientation, disparity already in the common units (px)."""

    name: str
    disparity: np.ndarray  # (H, W) float, NaN = invalid
    score: np.ndarray  # (H, W) float 0..1, lower is better
    epipolar: str  # "horizontal" (baseline along x) or "vertical" (along y)

    def __post_init__(self) -> None:
        if self.epipolar not in EPIPOLAR:
            raise ValueError(f"pair {self.name!r}: epipolar direction must be one of {EPIPOLAR}, got {self.epipolar!r}")
        if self.disparity.ndim != 2 or self.disparity.shape != self.score.shape:
            raise ValueError(f"pair {self.name!r}: disparity {self.disparity.shape} and score {self.score.shape} "
                             "must be the same 2-D size")


@dataclass(frozen=True)
class FuseParameters:
    """The constants of Meier et al. 2014, section V (defaults are the paper's)."""

    score_sigma: float = 3.0  # px; Gaussian on the score image, to the scale of the median-filtered depth map
    sobel_size: int = 7  # px; 1-D Sobel derivative across the epipolar line
    grow_sigma: float = 10.0  # px; Gaussian that grows the fault region ("err on the side of the other pair")
    fault_weight: float = 2.0  # s in c = m + s·f
    agreement: float = 0.10  # relative; pairs closer than this are averaged, weighted by their scores

    def __post_init__(self) -> None:
        if self.sobel_size not in (1, 3, 5, 7):
            raise ValueError(f"sobel size must be 1, 3, 5 or 7, got {self.sobel_size}")
        for name in ("score_sigma", "grow_sigma", "fault_weight", "agreement"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name.replace('_', ' ')} must be ≥ 0, got {getattr(self, name)}")


@dataclass
class FusedMaps:
    """The fused result, each (H, W): disparity (px, first pair's units, NaN = invalid), the final score
    c = m + s·f (lower is better), confidence 1 − c clipped to 0..1 (0 where invalid), ``source`` (index of
    the pair the pixel came from, −1 = none, ``len(pairs)`` = an average of agreeing pairs) and the fault
    score of every pair by name."""

    disparity: np.ndarray
    score: np.ndarray
    confidence: np.ndarray
    source: np.ndarray
    fault_scores: dict[str, np.ndarray] = field(default_factory=dict)


def _blur(image: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT) if sigma > 0 else image


def fault_score(score: np.ndarray, epipolar: str, params: FuseParameters = FuseParameters()) -> np.ndarray:
    """Meier et al.'s epipolar fault hypothesis f (H, W) ≥ 0 from one pair's score image.

    SGM does not smooth across strong gradients, and a wrong match propagated along an epipolar-parallel
    line leaves a line in the score image; its edges are gradients *across* the epipolar line. So: blur the
    score (σ = 3), take the magnitude of a 1-D Sobel derivative across the epipolar line (7 taps, OpenCV's
    unnormalised kernel, whose binomial smoothing is the 7-tap Gaussian of σ = 0.3·((7−1)/2 − 1) + 0.8 the
    paper's "0.3σ Gaussian" refers to), then grow the region with a wide blur (σ = 10). Invalid scores
    (NaN) count as 1, no evidence.
    """
    import cv2

    m = np.nan_to_num(np.asarray(score, np.float32), nan=1.0, posinf=1.0, neginf=1.0)
    m = _blur(m, params.score_sigma)
    derivative = cv2.getDerivKernels(1, 0, params.sobel_size, normalize=False)[0].ravel().astype(np.float32)
    one = np.ones(1, np.float32)
    kx, ky = (one, derivative) if epipolar == "horizontal" else (derivative, one)
    gradient = cv2.sepFilter2D(m, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_REFLECT)
    return _blur(np.abs(gradient), params.grow_sigma)


def _weights(score: np.ndarray) -> np.ndarray:
    """Averaging weights from scores: 1 − m, kept above zero so a perfect-score pixel never divides by 0."""
    return np.clip(1.0 - np.nan_to_num(score, nan=1.0), 1e-3, 1.0)


def _check(pairs: list[PairMaps]) -> tuple[int, int]:
    if len(pairs) < 2:
        raise ValueError(f"fusion needs at least two pairs, got {len(pairs)}")
    shape = pairs[0].disparity.shape
    for p in pairs[1:]:
        if p.disparity.shape != shape:
            raise ValueError(f"pair {p.name!r} is {p.disparity.shape[1]}x{p.disparity.shape[0]} but pair "
                             f"{pairs[0].name!r} is {shape[1]}x{shape[0]}")
    names = [p.name for p in pairs]
    if len(set(names)) != len(names):
        raise ValueError(f"pair names repeat: {names}")
    return shape


def _finish(disparity, score, source, faults) -> FusedMaps:
    invalid = ~np.isfinite(disparity)
    score = np.where(invalid, np.nan, score).astype(np.float32)
    confidence = np.where(invalid, 0.0, np.clip(1.0 - np.nan_to_num(score, nan=1.0), 0.0, 1.0)).astype(np.float32)
    source = np.where(invalid, -1, source).astype(np.int16)
    return FusedMaps(disparity.astype(np.float32), score, confidence, source, faults)


#: name -> function(pairs, params) -> FusedMaps
METHODS: dict[str, Callable[[list[PairMaps], FuseParameters], FusedMaps]] = {}


def register_method(name: str):
    def decorate(function):
        METHODS[name] = function
        return function

    return decorate


@register_method("fault")
def fuse_by_fault(pairs: list[PairMaps], params: FuseParameters = FuseParameters()) -> FusedMaps:
    """Meier et al. 2014: per pixel the pair with the lowest fault score f; where other pairs agree with it within
    ``agreement`` (relative), the score-weighted average of the agreeing pairs (this raises recall on weak
    texture). Final score c = m + s·f of the chosen pair (for an average: the weighted mean of m, plus s·f of
    the chosen pair). A pair whose disparity is invalid at a pixel is never chosen there.
    """
    _check(pairs)
    faults = {p.name: fault_score(p.score, p.epipolar, params) for p in pairs}
    d = np.stack([np.asarray(p.disparity, np.float64) for p in pairs])
    m = np.stack([np.nan_to_num(np.asarray(p.score, np.float64), nan=1.0) for p in pairs])
    f = np.stack([faults[p.name] for p in pairs]).astype(np.float64)
    valid = np.isfinite(d)
    chosen = np.argmin(np.where(valid, f, np.inf), axis=0)
    take = lambda stack: np.take_along_axis(stack, chosen[None], axis=0)[0]  # noqa: E731
    d_chosen, f_chosen = take(d), take(f)
    agree = valid & (np.abs(d - d_chosen[None]) <= params.agreement * np.abs(d_chosen)[None])
    w = np.where(agree, _weights(m), 0.0)
    total = w.sum(axis=0)
    several = agree.sum(axis=0) >= 2
    with np.errstate(invalid="ignore", divide="ignore"):
        average = (w * np.where(agree, d, 0.0)).sum(axis=0) / total
        mean_score = (w * m).sum(axis=0) / total
    disparity = np.where(several, average, d_chosen)
    score = np.where(several, mean_score, take(m)) + params.fault_weight * f_chosen
    source = np.where(several, len(pairs), chosen)
    return _finish(disparity, score, source, faults)


@register_method("average")
def fuse_by_average(pairs: list[PairMaps], params: FuseParameters = FuseParameters()) -> FusedMaps:
    """Baseline Meier et al. argue against: the score-weighted average of every valid pair (Denker and Umlauf)."""
    _check(pairs)
    d = np.stack([np.asarray(p.disparity, np.float64) for p in pairs])
    m = np.stack([np.nan_to_num(np.asarray(p.score, np.float64), nan=1.0) for p in pairs])
    valid = np.isfinite(d)
    w = np.where(valid, _weights(m), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        disparity = (np.where(valid, d, 0.0) * w).sum(axis=0) / w.sum(axis=0)
        score = (w * m).sum(axis=0) / w.sum(axis=0)
    source = np.where(valid.sum(axis=0) >= 2, len(pairs), np.argmax(valid, axis=0))
    return _finish(disparity, score, source, {})


@register_method("lowest-score")
def fuse_by_lowest_score(pairs: list[PairMaps], params: FuseParameters = FuseParameters()) -> FusedMaps:
    """Baseline: per pixel the valid pair with the lowest matching score (fooled where a line matches perfectly)."""
    _check(pairs)
    d = np.stack([np.asarray(p.disparity, np.float64) for p in pairs])
    m = np.stack([np.nan_to_num(np.asarray(p.score, np.float64), nan=1.0) for p in pairs])
    chosen = np.argmin(np.where(np.isfinite(d), m, np.inf), axis=0)
    take = lambda stack: np.take_along_axis(stack, chosen[None], axis=0)[0]  # noqa: E731
    return _finish(take(d), take(m), chosen, {})


def fuse(pairs: list[PairMaps], params: FuseParameters = FuseParameters(), *, method: str = "fault") -> FusedMaps:
    """Fuse the pairs' disparity maps with a registered method (see the module docstring)."""
    if method not in METHODS:
        raise ValueError(f"unknown fusion method {method!r} (known: {', '.join(METHODS)})")
    return METHODS[method](pairs, params)
