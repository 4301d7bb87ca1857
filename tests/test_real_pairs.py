"""The matcher on real pairs whose cameras disagree: the right view's grey levels changed as another camera
would (gain, offset, gamma, vignetting, lighting), and sub-pixel disparities without a bias towards whole
pixels, on real images with known shifts."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from ici_cli.match import MatchParameters, match_pair
from ici_cli.simulate.radiometry import BETWEEN_VIEWS

from conftest import REPO, shared_dataset

sys.path.insert(0, str(REPO))
from benchmarks.bench_real_pairs import bad1, shifted_pair  # noqa: E402


def _teddy():
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map

    folder = shared_dataset("middlebury_v2") / "teddy"
    truth = read_map(folder / "groundtruth.png", format="middlebury", scale=4)  # PROVENANCE.md: d = value / 4
    nonocc = read_image(folder / "nonocc.png", grayscale=True) > 0
    return read_image(folder / "imL.png"), read_image(folder / "imR.png"), truth, nonocc


def _tsukuba():
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map

    folder = shared_dataset("middlebury_v2") / "tsukuba"
    truth = read_map(folder / "groundtruth.png", format="middlebury", scale=16)  # PROVENANCE.md: d = value / 16
    mask = read_image(folder / "nonocc.png", grayscale=True) > 0
    left, right = read_image(folder / "imL.png"), read_image(folder / "imR.png")
    return left, right, truth, mask


def _motorcycle(right="im1.png"):
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map

    folder = shared_dataset("middlebury_2014") / "Motorcycle"
    truth = read_map(folder / "disp0.pfm")  # px, +inf unknown (PROVENANCE.md)
    mask = read_image(folder / "mask0nocc.png", grayscale=True) == 255
    return read_image(folder / "im0.png"), read_image(folder / right), np.where(np.isfinite(truth), truth, np.nan), mask


# A change that saturates part of the view (a gain of 2 on a bright scene, an offset of −40 on a dark one)
# deletes the texture there, which no cost can match; such changes are measured in the benchmark, not bounded
# here (Teddy: gain 2 newly clips 29 % of the right view's pixels, Motorcycle: gain 2 29 %, offset −40 8 %).
# The census cost keeps every other change within 1 point of dense bad-1 (the target for real pairs); so does
# the default on Teddy, which sees the change and takes census (AD-census alone moved by up to +4.6 points).
CLIPPED = 0.02


def _newly_clipped(image, changed) -> float:
    before = (image <= 0) | (image >= 255)
    after = (changed <= 0) | (changed >= 255)
    return float(np.mean(after & ~before))


def _check(left, right, truth, mask, change, largest, cost="census", align_rows=True):
    changed = change(right)
    clipped = _newly_clipped(right, changed)
    if clipped > CLIPPED:  # see above: reported in the test summary, measured in the benchmark
        pytest.skip(f"{change.name} saturates {100 * clipped:.0f} % of this right view's pixels")
    params = MatchParameters(min_disparity=0, max_disparity=largest, cost=cost, align_rows=align_rows)
    base = bad1(match_pair(left, right, params).disparity, truth, mask)
    moved = bad1(match_pair(left, changed, params).disparity, truth, mask)
    assert abs(moved - base) <= 1.0, f"{change.name}: {base:.2f} → {moved:.2f}"


@pytest.mark.shared_data
@pytest.mark.parametrize("change", BETWEEN_VIEWS, ids=[c.name for c in BETWEEN_VIEWS])
def test_another_cameras_grey_levels_barely_move_bad1_on_teddy(change):
    _check(*_teddy(), change, 59)


@pytest.mark.shared_data
@pytest.mark.parametrize("change", BETWEEN_VIEWS, ids=[c.name for c in BETWEEN_VIEWS])
def test_the_default_cost_holds_under_another_cameras_grey_levels_on_teddy(change):
    _check(*_teddy(), change, 59, cost="auto")  # measured: within 0.7 points


@pytest.mark.shared_data
def test_auto_cost_tells_cameras_that_disagree_on_grey_levels():
    """cost="auto": AD-census for the Middlebury v2 pairs (one camera, one exposure), census for the 2014 right
    views under another exposure (im1E) and other lighting (im1L) and for every radiometric change of the
    sweep (ici_cli.match.RADIOMETRY_TOLERANCE)."""
    from ici_cli.match import concrete_cost

    params = MatchParameters()
    left, right, _, _ = _teddy()
    assert concrete_cost(params, left, [right]).cost == "ad_census"
    for change in BETWEEN_VIEWS:
        assert concrete_cost(params, left, [change(right)]).cost == "census", change.name
    for other in ("im1E.png", "im1L.png"):
        folder = shared_dataset("middlebury_2014") / ("Motorcycle" if other == "im1E.png" else "Piano")
        from ici_cli.io.images import read_image

        assert concrete_cost(params, read_image(folder / "im0.png"), [read_image(folder / other)]).cost == "census"
    assert concrete_cost(MatchParameters(cost="ad_census"), left, [right]).cost == "ad_census"  # asked: kept


@pytest.mark.shared_data
def test_a_mild_lighting_gradient_does_not_slip_past_the_choice_of_cost():
    """Tsukuba with its right view under a lighting gradient of ±10 % (milder than the sweep's ±25 %, which the
    histograms do see): the default stays within 1 point of dense bad-1 (the target for real pairs). The
    histograms keep AD-census, which the gradient cost 2.4 points; the grey-level fit after the match finds
    the gradient and the corrected view is matched again (+0.31, docs/benchmarks.md)."""
    from ici_cli.simulate.radiometry import lighting_gradient

    left, right, truth, mask = _tsukuba()
    params = MatchParameters(min_disparity=0, max_disparity=15)
    base = bad1(match_pair(left, right, params).disparity, truth, mask)
    moved = bad1(match_pair(left, lighting_gradient(right, 0.2), params).disparity, truth, mask)
    assert abs(moved - base) <= 1.0, f"{base:.2f} → {moved:.2f}"


@pytest.mark.shared_data
@pytest.mark.parametrize("exponent", [0.7, 1.4])
def test_another_cameras_tone_curve_is_fitted_before_the_second_match(exponent):
    """Tsukuba with its right view through a gamma of 0.7 or 1.4 (another camera's tone curve): the default stays
    within 1 point of dense bad-1 (the target for real pairs): +0.19 / +0.42. The grey-level fit takes the
    other view's tone curve first; with a gain and offset alone it did not explain the views, census was kept,
    and Tsukuba lost 1.12 / 1.29 points (docs/benchmarks.md)."""
    from ici_cli.simulate.radiometry import gamma

    left, right, truth, mask = _tsukuba()
    params = MatchParameters(min_disparity=0, max_disparity=15)
    base = bad1(match_pair(left, right, params).disparity, truth, mask)
    result = match_pair(left, gamma(right, exponent), params)
    assert result.radiometry.tone_curve and result.radiometry.corrected
    assert abs(bad1(result.disparity, truth, mask) - base) <= 1.0


@pytest.mark.shared_data
def test_another_exposure_of_the_same_rig_is_matched_with_its_tone_curve():
    """Motorcycle im0/im1E (Middlebury 2014: the right view under another exposure, PROVENANCE.md): with the
    other view's tone curve fitted before its gain and offset, the corrected view is matched again and the dense
    bad-1 is 4.15 % against 4.98 with census alone (docs/benchmarks.md); bounded here at 4.6 %."""
    left, right, truth, mask = _motorcycle("im1E.png")
    result = match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=269))
    assert result.radiometry.tone_curve and result.radiometry.corrected
    assert bad1(result.disparity, truth, mask) <= 4.6


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.parametrize("change", BETWEEN_VIEWS, ids=[c.name for c in BETWEEN_VIEWS])
def test_another_cameras_grey_levels_barely_move_bad1_on_motorcycle(change):
    # calib.txt: ndisp = 270. The cost alone, on the rows as given: re-aligned (test_alignment.py) every match of
    # Motorcycle runs twice, and this test's 16 matches took 50 s of the suite's 10 minutes
    _check(*_motorcycle(), change, 269, align_rows=False)


def test_the_clipping_rule_tells_saturating_changes_apart():
    ramp = np.tile(np.arange(256, dtype=np.uint8), (8, 1))
    assert _newly_clipped(ramp, BETWEEN_VIEWS[1](ramp)) > 0.4  # gain 2: the upper half saturates
    assert _newly_clipped(ramp, BETWEEN_VIEWS[4](ramp)) == 0.0  # gamma 0.7 keeps every level inside


@pytest.mark.shared_data
@pytest.mark.parametrize("shift", [5.25, 7.3, 9.5, 11.75])
def test_known_fractional_shift_of_a_real_image_is_unbiased(shift):
    """Teddy's left view and the same view shifted by an exact Fourier shift: the bound of the sub-pixel target
    (|bias| ≤ 0.05 px for every fraction) with --refinement continuous; the parabola alone is off by up to
    0.25 px here, and so are OpenCV's 1/16 px until refined the same way."""
    left, _, _, _ = _teddy()
    a, b = shifted_pair(left, shift)
    for backend in ("numpy", "opencv"):
        params = MatchParameters(min_disparity=0, max_disparity=31, refinement="continuous")
        disparity = match_pair(a, b, params, backend=backend).disparity[16:-16, 40:-40]
        assert abs(float(np.nanmedian(disparity)) - shift) <= 0.05, backend
    parabola = match_pair(a, b, MatchParameters(min_disparity=0, max_disparity=31)).disparity[16:-16, 40:-40]
    if shift % 1 in (0.25, 0.75):  # the fractions the parabola locks worst: the test can tell the two apart
        assert abs(float(np.nanmedian(parabola)) - shift) > 0.1


@pytest.mark.shared_data
def test_slanted_plane_from_a_real_image_has_no_pixel_locking():
    """Teddy's left view warped onto a plane whose disparity sweeps 4 … 12 px across the image: mean |error|
    ≤ 0.10 px and |corr(error, fractional part)| < 0.2 (the sub-pixel target for pairs), --refinement continuous."""
    import cv2

    from ici_cli.match.costs import grey

    left, _, _, _ = _teddy()
    image = grey(left)
    h, w = image.shape
    truth = np.repeat(np.linspace(4.0, 12.0, w, dtype=np.float32)[None, :], h, 0)
    # right(x_r) = left(x_l) with x_r = x_l − d(x_l): fixed-point iteration for x_l at each right pixel
    ys = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)
    xr = np.repeat(np.arange(w, dtype=np.float32)[None, :], h, 0)
    xl = xr.copy()
    for _ in range(30):
        xl = xr + cv2.remap(truth, xl, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    right = np.clip(np.round(cv2.remap(image, xl, ys, cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REFLECT)), 0, 255)
    disparity = match_pair(np.round(image).astype(np.uint8), right.astype(np.uint8),
                           MatchParameters(min_disparity=0, max_disparity=15, refinement="continuous")).disparity
    inner = np.s_[16:-16, 40:-40]
    error = (disparity - truth)[inner]
    good = np.abs(error) < 1.0  # sub-pixel accuracy where the match is right
    assert good.mean() > 0.95
    assert np.mean(np.abs(error[good])) <= 0.10
    fraction = np.mod(truth[inner][good], 1.0)
    assert abs(np.corrcoef(error[good], fraction)[0, 1]) < 0.2
