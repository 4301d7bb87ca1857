"""The other view's grey levels fitted to the reference's at the matched pixels (ici_cli.match.radiometry):
a smooth gain and offset is found and undone, views that already agree are left alone, and a pair under a
lighting gradient is matched as if the cameras agreed."""

from __future__ import annotations

import numpy as np

from ici_cli.match import MatchParameters, match_pair
from ici_cli.match.radiometry import fit_grey_levels
from ici_cli.simulate.radiometry import lighting_gradient, vignetting


def _pair(disparity=6.0, shape=(240, 320), seed=3):
    """A textured pair: the right view is the left one moved by ``disparity`` px (x_right = x_left − d), both
    with one grey level of sensor noise."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = shape
    texture = cv2.GaussianBlur(rng.random((h, w + 32)).astype(np.float32) * 255, (0, 0), 1.5)
    texture = np.clip((texture - texture.mean()) * 3 + 128, 10, 245)
    left = texture[:, 16: 16 + w]
    right = texture[:, 16 + int(disparity): 16 + int(disparity) + w]
    noisy = [np.clip(np.round(v + rng.normal(0, 1.0, v.shape)), 0, 255).astype(np.uint8) for v in (left, right)]
    return noisy[0], noisy[1], np.full((h, w), disparity, np.float32)


def test_a_lighting_gradient_is_found_and_undone():
    left, right, truth = _pair()
    lit = lighting_gradient(right, 0.3)  # ±15 % across the view
    valid = np.ones(truth.shape, bool)
    valid[:, :8] = False  # no match at the left edge (seen nowhere in the right view)
    fitted = fit_grey_levels(left, lit, truth, valid)
    assert fitted is not None
    fit, corrected = fitted
    assert fit.worth_a_second_match, fit
    # the corrected view is the right view as the reference's camera would see it: within the noise of two views
    inner = (slice(20, -20), slice(40, -40))
    assert np.median(np.abs(corrected - right.astype(np.float32))[inner]) < 1.0
    assert np.median(np.abs(lit.astype(np.float32) - right)[inner]) > 5.0  # what it was (7 levels)


def test_views_that_agree_are_left_as_they_are():
    left, right, truth = _pair()
    fit, _ = fit_grey_levels(left, right, truth, np.ones(truth.shape, bool))
    assert not fit.worth_a_second_match, fit  # the residual is the views' noise, which no fit removes


def test_a_view_clipped_by_its_exposure_is_not_corrected():
    left, right, truth = _pair()
    bright = np.clip(right.astype(np.float32) * 1.6, 0, 255).astype(np.uint8)  # a fifth of the view at 255
    fit, _ = fit_grey_levels(left, bright, truth, np.ones(truth.shape, bool))
    assert fit.clipped > 0.02 and not fit.worth_a_second_match, fit


def test_the_default_matches_a_vignetted_pair_as_well_as_the_pair_itself():
    """cost="auto": a 20 % vignetting of the right view keeps the histograms within tolerance; the fit finds it,
    corrects the view and the pair is matched again (bad-1 against the known disparity within 0.3 points of the
    unchanged pair's; AD-census on the vignetted view as it is loses more)."""
    left, right, truth = _pair()
    params = MatchParameters(min_disparity=0, max_disparity=16)

    def bad1(result):
        inner = (slice(10, -10), slice(30, -10))
        return 100 * float(np.mean(~(np.abs(result.disparity - truth)[inner] <= 1.0)))

    base = match_pair(left, right, params)
    changed = match_pair(left, vignetting(right, 0.2), params)
    assert changed.radiometry is not None and changed.radiometry.corrected
    assert bad1(changed) <= bad1(base) + 0.3
