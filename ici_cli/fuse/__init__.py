"""Fusion of the disparity maps of several stereo pairs that share a reference camera (Meier et al. 2014).

A line parallel to a pair's epipolar line cannot be matched by that pair, and SGM reports the wrong
match with an excellent score; a pair with a perpendicular baseline sees the same line across its
epipolar line and matches it. Meier et al. (2014, section V) predict where each pair fails from its
SGM score image alone and take each pixel from the pair least likely to have failed.

Conventions: every map is (H, W) in the reference image's orientation; disparities are in px of the
*first* pair's units (the caller scales the others by the ratio of f·B, see ``ici_cli.cli.fuse``); scores
are our matching cost, 0 = perfect … 1 = no evidence (``ici match``'s score.tif). Methods are registered
by name in ``METHODS``: ``evidence`` (the default: Meier et al.'s fault prediction together with evidence that a
whole pair is worse, the texture along each baseline and the matcher's own checks), ``fault`` (Meier et al.'s,
exactly), and the two baselines the paper argues against, ``average`` (score-weighted average of all pairs) and
``lowest-score`` (per pixel the pair with the better score).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ici_cli.match.validity import LOW_TEXTURE

EPIPOLAR = ("horizontal", "vertical")


@dataclass(frozen=True)
class PairMaps:
    """One pair's match in the reference orientation, disparity already in the common units (px)."""

    name: str
    disparity: np.ndarray  # (H, W) float, NaN = invalid
    score: np.ndarray  # (H, W) float 0..1, lower is better
    epipolar: str  # "horizontal" (baseline along x) or "vertical" (along y)
    checked: np.ndarray | None = None  # (H, W) bool: passed the matcher's checks (left-right, …); None = unknown
    cost: str = ""  # the matching cost the score is of ("census", "ad_census"; "" = unknown)

    def __post_init__(self) -> None:
        if self.epipolar not in EPIPOLAR:
            raise ValueError(f"pair {self.name!r}: epipolar direction must be one of {EPIPOLAR}, got {self.epipolar!r}")
        if self.disparity.ndim != 2 or self.disparity.shape != self.score.shape:
            raise ValueError(f"pair {self.name!r}: disparity {self.disparity.shape} and score {self.score.shape} "
                             "must be the same 2-D size")
        if self.checked is not None and self.checked.shape != self.disparity.shape:
            raise ValueError(f"pair {self.name!r}: its valid map {self.checked.shape} and disparity "
                             f"{self.disparity.shape} must be the same size")


@dataclass(frozen=True)
class FuseParameters:
    """The constants of Meier et al. 2014, section V (defaults are the paper's), then those of the ``evidence``
    method (the weights of the terms of each pair's risk, see :func:`fuse_by_evidence`; 0 turns a term off)."""

    score_sigma: float = 3.0  # px; Gaussian on the score image, to the scale of the median-filtered depth map
    sobel_size: int = 7  # px; 1-D Sobel derivative across the epipolar line
    grow_sigma: float = 10.0  # px; Gaussian that grows the fault region ("err on the side of the other pair")
    fault_weight: float = 2.0  # s in c = m + s·f
    agreement: float = 0.10  # relative; pairs closer than this are averaged, weighted by their scores
    # evidence: the risk of a pair at a pixel is
    #   pair_cost_weight·ln(its median cost) − texture_weight·ln(texture along its baseline)
    #   + fault_evidence·f + checks_weight·(share of failed checks around the pixel)
    pair_cost_weight: float = 4.0  # whole-pair evidence: blur, noise or aliasing in one view raise its median cost
    degraded_ratio: float = 1.5  # a pair whose median cost is this many times the best pair's is never averaged in
    # … nor one whose disparity noise (px²) is this many times the smoothest pair's (sound pairs measured: 1.0–1.2)
    degraded_roughness: float = 3.0
    texture_weight: float = 1.0  # a pair cannot match where the image has no gradient along its baseline
    texture_sigma: float = 3.0  # px; Gaussian window of the texture evidence
    fault_evidence: float = 20.0  # Meier et al.'s fault score f (typically 0.05 … 0.4), in units of the risk
    checks_weight: float = 2.0  # share of the pixels (Gaussian of grow_sigma) that failed the matcher's checks
    agreement_px: float = 1.0  # px of the first pair: pairs this close to the chosen one are averaged
    blend_temperature: float = 0.5  # τ: sound pairs that disagree are blended by exp(−risk/τ); 0 = lowest risk only

    def __post_init__(self) -> None:
        if self.sobel_size not in (1, 3, 5, 7):
            raise ValueError(f"sobel size must be 1, 3, 5 or 7, got {self.sobel_size}")
        for name in ("degraded_ratio", "degraded_roughness"):
            if not getattr(self, name) >= 1:
                raise ValueError(f"{name.replace('_', ' ')} must be ≥ 1, got {getattr(self, name)}")
        for name in ("score_sigma", "grow_sigma", "fault_weight", "agreement", "pair_cost_weight", "texture_weight",
                     "texture_sigma", "fault_evidence", "checks_weight", "agreement_px", "blend_temperature"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name.replace('_', ' ')} must be ≥ 0, got {getattr(self, name)}")


@dataclass
class FusedMaps:
    """The fused result, each (H, W): disparity (px, first pair's units, NaN = invalid), the final score
    c = m + s·f (lower is better), confidence 1 − c clipped to 0..1 (0 where invalid), ``source`` (index of
    the pair the pixel came from, −1 = none, ``len(pairs)`` = an average of agreeing pairs), the fault
    score of every pair by name, and the method's other intermediate maps by name (``evidence``: each pair's
    texture share and risk)."""

    disparity: np.ndarray
    score: np.ndarray
    confidence: np.ndarray
    source: np.ndarray
    fault_scores: dict[str, np.ndarray] = field(default_factory=dict)
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    #: per pair: its median matching cost and whether it was taken as degraded (evidence)
    pair_costs: dict[str, float] = field(default_factory=dict)
    degraded: tuple[str, ...] = ()
    costs_comparable: bool = True  # False: the pairs were matched with different costs, their scores not compared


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


def texture_along(reference: np.ndarray, epipolar: str, sigma: float) -> np.ndarray:
    """The reference image's gradient energy along a pair's baseline, (H, W) float32: a Gaussian (σ px) mean of
    (∂I/∂x)² for a horizontal pair, (∂I/∂y)² for a vertical one (central differences, grey levels²/px²).
    A pair measures its disparity from this gradient alone: where it is ~0 (a line parallel to the baseline,
    a blank wall) any disparity along the line fits."""
    import cv2

    from ici_cli.match.costs import grey

    g = grey(reference)
    derivative = np.array([-0.5, 0.0, 0.5], np.float32)
    one = np.ones(1, np.float32)
    kx, ky = (derivative, one) if epipolar == "horizontal" else (one, derivative)
    gradient = cv2.sepFilter2D(g, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_REFLECT)
    return _blur(gradient * gradient, sigma)


def pair_cost(pair: PairMaps) -> float:
    """A pair's median matching cost over its valid pixels (1 = no evidence where it has none): one view blurred,
    noisier or aliased raises it everywhere, as a bad lens or focus does."""
    valid = np.isfinite(pair.disparity)
    if not valid.any():
        return 1.0
    return float(np.median(np.nan_to_num(np.asarray(pair.score, np.float64)[valid], nan=1.0)))


def pair_roughness(pair: PairMaps) -> float:
    """A pair's disparity noise, px²: the median over its valid pixels of the squared difference between its
    disparity and the 5×5 median of it. One view aliased or noisier makes the whole map rougher even where its
    matching cost hardly rises."""
    import cv2

    valid = np.isfinite(pair.disparity)
    if valid.sum() < 25:
        return np.inf
    d = np.where(valid, pair.disparity, 0).astype(np.float32)
    deviation = d - cv2.medianBlur(d, 5)
    return float(np.median((deviation * deviation)[valid]))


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


def measured(pairs: list[PairMaps], source: np.ndarray) -> np.ndarray | None:
    """(H, W) bool: where the fused value rests on a measurement, i.e. the pair it was taken from passed its
    matcher's checks there (an average of agreeing pairs: at least one of them did). Elsewhere the value is one
    a matcher filled in from its neighbours in every pair it came from. None where a pair's checks are unknown."""
    if any(p.checked is None for p in pairs):
        return None
    out = np.zeros(source.shape, bool)
    for i, p in enumerate(pairs):
        out |= (source == i) & p.checked
    out |= (source == len(pairs)) & np.logical_or.reduce([p.checked for p in pairs])
    return out


def _finish(disparity, score, source, faults, confidence=None) -> FusedMaps:
    invalid = ~np.isfinite(disparity)
    score = np.where(invalid, np.nan, score).astype(np.float32)
    if confidence is None:
        confidence = 1.0 - np.nan_to_num(score, nan=1.0)
    confidence = np.where(invalid, 0.0, np.clip(confidence, 0.0, 1.0)).astype(np.float32)
    source = np.where(invalid, -1, source).astype(np.int16)
    return FusedMaps(disparity.astype(np.float32), score, confidence, source, faults)


#: name -> function(pairs, params, reference) -> FusedMaps; reference: the reference image or None
METHODS: dict[str, Callable[[list[PairMaps], FuseParameters, np.ndarray | None], FusedMaps]] = {}


def register_method(name: str):
    def decorate(function):
        METHODS[name] = function
        return function

    return decorate


@register_method("evidence")
def fuse_by_evidence(pairs: list[PairMaps], params: FuseParameters = FuseParameters(),
                     reference: np.ndarray | None = None) -> FusedMaps:
    """Per pixel the pair with the lowest risk, averaged with the pairs that agree with it within
    ``agreement_px``; a pair that is worse as a whole is never averaged in.

    Meier et al.'s fault score sees the lines along which SGM propagated a wrong match, but not a pair that is
    worse everywhere (one view out of focus, noisier, aliased): averaging such a pair in, or choosing it where
    its score happens to look better, makes the fused map worse than the good pair alone. So each pair k gets a
    risk at every pixel (lower is better; ``params`` holds the weights):

    * whole-pair evidence ``pair_cost_weight · ln(c_k + 0.01)``, c_k its median matching cost (:func:`pair_cost`);
    * texture evidence ``− texture_weight · ln(T_k + σ²/2)``, T_k the reference's gradient energy along its
      baseline (:func:`texture_along`, σ ``texture_sigma``; σ²/2 that of camera noise of σ LOW_TEXTURE grey
      levels): a pair fails where the image has no gradient along it;
    * Meier et al.'s fault score above the pair's own median, ``fault_evidence · max(f_k − median f_k, 0)``
      (grown over σ ``grow_sigma``: a regional decision);
    * the share of pixels around (Gaussian of σ ``grow_sigma``) that failed the matcher's own checks
      (``checks_weight``; the left-right check, uniqueness, speckles: ``PairMaps.checked``).

    A pair whose median cost is over ``degraded_ratio`` times the best pair's, or whose disparity noise
    (:func:`pair_roughness`) is over ``degraded_roughness`` times the smoothest pair's, is *degraded*: it is
    used only where it is the chosen one and no sound pair agrees with it. The agreeing pairs are averaged with
    equal weights (the matching cost or texture as weights made the average noisier on HCI light fields); where
    sound pairs disagree they are blended by exp(−risk/``blend_temperature``). The texture evidence needs
    ``reference`` (the reference image); without it that term is left out. Score: mean cost of the averaged
    pairs; confidence: 1 − that, times the share of the usable (valid, not degraded) pairs that agree.
    """
    _check(pairs)
    faults = {p.name: fault_score(p.score, p.epipolar, params) for p in pairs}
    d = np.stack([np.asarray(p.disparity, np.float64) for p in pairs])
    m = np.stack([np.nan_to_num(np.asarray(p.score, np.float64), nan=1.0) for p in pairs])
    valid = np.isfinite(d)
    costs = {p.name: pair_cost(p) for p in pairs}
    best = min(costs.values())
    # scores of different matching costs (census, AD-census) are not on one scale: then only the disparity
    # noise says whether a pair is worse as a whole
    comparable = len({p.cost for p in pairs if p.cost}) <= 1
    cost_weight = params.pair_cost_weight if comparable else 0.0
    rough = {p.name: pair_roughness(p) + 1e-6 for p in pairs}  # + (0.001 px)²: a perfectly flat map is not 0
    smoothest = min(rough.values())
    degraded = np.array([(comparable and costs[p.name] > params.degraded_ratio * best)
                         or rough[p.name] > params.degraded_roughness * smoothest for p in pairs])
    textures = ([texture_along(reference, p.epipolar, params.texture_sigma) for p in pairs]
                if reference is not None and params.texture_weight > 0 else None)
    if textures is not None:
        # the gradient energy of camera noise alone (σ LOW_TEXTURE grey levels: a central difference has variance
        # σ²/2): where both pairs' texture is below it their ratio is noise and says nothing
        floor = LOW_TEXTURE ** 2 / 2
    maps, risks = {}, []
    for k, p in enumerate(pairs):
        # the fault score above the pair's own median: a pair whose score varies more everywhere (a sharper view,
        # more contrast) is not taken for a failing one; the lines where SGM failed stand out of it
        excess = np.maximum(faults[p.name] - float(np.median(faults[p.name])), 0.0)
        risk = cost_weight * np.log(costs[p.name] + 0.01) + params.fault_evidence * excess
        if textures is not None:
            risk = risk - params.texture_weight * np.log(textures[k] + floor)
            maps[f"texture_{p.name}"] = (textures[k] / (sum(textures) + floor)).astype(np.float32)
        if p.checked is not None and params.checks_weight > 0:
            failed = _blur((~np.asarray(p.checked, bool)).astype(np.float32), params.grow_sigma)
            risk = risk + params.checks_weight * failed
        risks.append(np.where(valid[k], risk, np.inf))
        maps[f"risk_{p.name}"] = np.where(valid[k], risk, np.nan).astype(np.float32)
    risk = np.stack(risks)
    chosen = np.argmin(risk, axis=0)
    take = lambda stack: np.take_along_axis(stack, chosen[None], axis=0)[0]  # noqa: E731
    d_chosen = take(d)
    index = np.arange(len(pairs))[:, None, None]
    with np.errstate(invalid="ignore"):
        agree = valid & (np.abs(d - d_chosen[None]) <= params.agreement_px)
    # a degraded pair is never averaged in: where one is chosen and a sound pair agrees with it, the sound
    # pair alone (it says the same, less noisily); where none agrees, the degraded pair alone
    sound = agree & ~degraded[:, None, None]
    agree = np.where(sound.any(axis=0)[None], sound, agree & (index == chosen[None]))
    # where sound pairs disagree, the evidence is often not decisive (both wrong, near an occlusion): their
    # disparities blended by exp(−risk/τ) cost less squared error than a hard choice, and a clear risk
    # difference still picks one (HCI antinous, right + down pairs: MSE×100 16.3 → 14.3 at step 1, 19.7 → 17.3 at
    # step 2, where the pairs alone have 12.6 and 16.9; BadPix(0.07) 13.77 → 14.01 at step 2)
    sound_valid = valid & ~degraded[:, None, None]
    undecided = (sound_valid.sum(axis=0) >= 2) & ((agree & sound_valid).sum(axis=0) < 2)
    if params.blend_temperature > 0 and undecided.any():
        lowest = np.where(sound_valid, risk, np.inf).min(axis=0)
        with np.errstate(invalid="ignore", over="ignore"):
            w = np.where(sound_valid, np.exp(-(risk - lowest[None]) / params.blend_temperature), 0.0)
            blend = (w * np.where(sound_valid, d, 0.0)).sum(axis=0) / w.sum(axis=0)
    else:
        undecided = np.zeros_like(undecided)
    count = agree.sum(axis=0)
    usable = np.maximum((valid & (~degraded[:, None, None] | (index == chosen[None]))).sum(axis=0), 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        disparity = np.where(agree, d, 0.0).sum(axis=0) / count
        score = np.where(agree, m, 0.0).sum(axis=0) / count
    disparity = np.where(count > 0, disparity, np.nan)
    if undecided.any():
        disparity = np.where(undecided, blend, disparity)
    source = np.where(count >= 2, len(pairs), chosen)
    fused = _finish(disparity, score, source, faults, confidence=(1.0 - score) * count / usable)
    fused.maps, fused.pair_costs = maps, costs
    fused.degraded = tuple(p.name for p, bad in zip(pairs, degraded) if bad)
    fused.costs_comparable = comparable
    return fused


@register_method("fault")
def fuse_by_fault(pairs: list[PairMaps], params: FuseParameters = FuseParameters(),
                  reference: np.ndarray | None = None) -> FusedMaps:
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
def fuse_by_average(pairs: list[PairMaps], params: FuseParameters = FuseParameters(),
                    reference: np.ndarray | None = None) -> FusedMaps:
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
def fuse_by_lowest_score(pairs: list[PairMaps], params: FuseParameters = FuseParameters(),
                         reference: np.ndarray | None = None) -> FusedMaps:
    """Baseline: per pixel the valid pair with the lowest matching score (fooled where a line matches perfectly)."""
    _check(pairs)
    d = np.stack([np.asarray(p.disparity, np.float64) for p in pairs])
    m = np.stack([np.nan_to_num(np.asarray(p.score, np.float64), nan=1.0) for p in pairs])
    chosen = np.argmin(np.where(np.isfinite(d), m, np.inf), axis=0)
    take = lambda stack: np.take_along_axis(stack, chosen[None], axis=0)[0]  # noqa: E731
    return _finish(take(d), take(m), chosen, {})


def fuse(pairs: list[PairMaps], params: FuseParameters = FuseParameters(), *, method: str = "evidence",
         reference: np.ndarray | None = None) -> FusedMaps:
    """Fuse the pairs' disparity maps with a registered method (see the module docstring); ``reference``: the
    reference image, (H, W) or (H, W, 3), in the maps' orientation (the ``evidence`` method's texture term)."""
    if method not in METHODS:
        raise ValueError(f"unknown fusion method {method!r} (known: {', '.join(METHODS)})")
    if reference is not None and reference.shape[:2] != pairs[0].disparity.shape:
        raise ValueError(f"the reference image is {reference.shape[1]}x{reference.shape[0]} but the maps are "
                         f"{pairs[0].disparity.shape[1]}x{pairs[0].disparity.shape[0]}")
    return METHODS[method](pairs, params, reference)
