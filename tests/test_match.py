"""The matcher: costs and SGM against brute force, synthetic pairs with known disparity, tiling, backends."""

from __future__ import annotations

import numpy as np
import pytest

from ici_cli.match import MatchParameters, match_pair, match_views
from ici_cli.match.costs import census_transform, census_volume
from ici_cli.match.opencv_backend import decode_sgbm
from ici_cli.match.sgm import SgmPenalties, aggregate


def _texture(shape, seed=0, blur=1.2):
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.random(shape).astype(np.float32) * 255
    return np.clip(cv2.GaussianBlur(noise, (0, 0), blur) * 2.5 - 190, 0, 255).astype(np.float32)


def _warp_pair(disparity: np.ndarray, seed=0, noise=1.0):
    """Left = texture; right(y, x − d(y, x)) = left(y, x), built by inverse mapping of a smooth field."""
    import cv2

    h, w = disparity.shape
    pad = 64
    tex = _texture((h, w + 2 * pad), seed)
    left = tex[:, pad: pad + w]
    # for each right pixel find the left x with x − d(x) = x_r (d varies slowly: fixed-point iteration)
    xr = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0)
    x = xr.copy()
    for _ in range(20):
        d = cv2.remap(disparity.astype(np.float32), x, np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        x = xr + d
    right = cv2.remap(tex, x + pad, np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1), cv2.INTER_CUBIC)
    rng = np.random.default_rng(seed + 1)
    return (np.clip(left + rng.normal(0, noise, left.shape), 0, 255).astype(np.uint8),
            np.clip(right + rng.normal(0, noise, right.shape), 0, 255).astype(np.uint8))


def _bad(disparity, truth, threshold, region=None):
    region = np.ones(truth.shape, bool) if region is None else region
    return 100.0 * np.mean((np.abs(disparity - truth) > threshold)[region])


def test_census_matches_brute_force():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 6, (9, 11)).astype(np.float32)  # many ties: the comparison must be strict
    bits = census_transform(image, (5, 3))
    padded = np.pad(image, ((1, 1), (2, 2)), mode="edge")
    for y in range(9):
        for x in range(11):
            expected, k = 0, 0
            for dy in (-1, 0, 1):
                for dx in (-2, -1, 0, 1, 2):
                    if dx == 0 and dy == 0:
                        continue
                    expected |= int(padded[y + 1 + dy, x + 2 + dx] < image[y, x]) << k
                    k += 1
            assert int(bits[y, x]) == expected


def test_census_volume_is_hamming_distance_at_each_shift():
    rng = np.random.default_rng(1)
    left = rng.random((6, 20)).astype(np.float32)
    right = rng.random((6, 20)).astype(np.float32)
    volume = census_volume(left, right, np.array([-2, 0, 3]), window=(3, 3))
    bl, br = census_transform(left, (3, 3)), census_transform(right, (3, 3))
    for j, s in enumerate((-2, 0, 3)):
        for x in range(20):
            if 0 <= x - s < 20:
                hamming = bin(int(bl[2, x]) ^ int(br[2, x - s])).count("1")
                assert volume[2, x, j] == round(hamming * 127 / 8)
            else:
                assert volume[2, x, j] == 127  # no evidence outside the other image


def _brute_sgm(costs, p1, p2, directions):
    h, w, d = costs.shape
    total = np.zeros((h, w, d), np.int64)
    for rx, ry in directions:
        path = np.zeros((h, w, d), np.int64)
        xs = range(w) if rx >= 0 else range(w - 1, -1, -1)
        ys = range(h) if ry >= 0 else range(h - 1, -1, -1)
        order = [(y, x) for x in xs for y in ys] if rx != 0 else [(y, x) for y in ys for x in xs]
        for y, x in order:
            py, px = y - ry, x - rx
            if 0 <= py < h and 0 <= px < w:
                prev = path[py, px]
                best = prev.copy()
                best[1:] = np.minimum(best[1:], prev[:-1] + p1)
                best[:-1] = np.minimum(best[:-1], prev[1:] + p1)
                best = np.minimum(best, prev.min() + p2)
                path[y, x] = costs[y, x] + best - prev.min()
            else:
                path[y, x] = costs[y, x]
        total += path
    return total


EIGHT = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)]
SIXTEEN = EIGHT + [(1, 2), (1, -2), (-1, 2), (-1, -2), (2, 1), (-2, 1), (2, -1), (-2, -1)]


@pytest.mark.parametrize("paths, directions", [(4, EIGHT[:4]), (8, EIGHT), (16, SIXTEEN)])
def test_sgm_matches_brute_force(paths, directions):
    # Hirschmüller's recurrence, pixel by pixel, against the vectorized sweeps
    costs = np.random.default_rng(2).integers(0, 128, (7, 9, 6)).astype(np.uint8)
    ours = aggregate(np.ascontiguousarray(costs.transpose(0, 2, 1)), paths=paths, penalties=SgmPenalties(7, 40))
    expected = _brute_sgm(costs, 7, 40, directions)
    assert np.array_equal(ours.total.transpose(0, 2, 1), expected)
    assert np.array_equal(ours.best, np.argmin(expected, axis=2))


@pytest.mark.parametrize("d_min, d_max, field", [
    (0, 31, lambda y, x: np.full(y.shape, 12.0)),  # fronto-parallel plane
    (0, 31, lambda y, x: 6.0 + 0.05 * x),  # slanted plane
    (-24, 7, lambda y, x: -5.0 - 0.02 * y),  # negative range
])
def test_synthetic_planes_are_recovered(d_min, d_max, field):
    yy, xx = np.mgrid[0:96, 0:256].astype(np.float32)
    truth = field(yy, xx).astype(np.float32)
    left, right = _warp_pair(truth)
    result = match_pair(left, right, MatchParameters(min_disparity=d_min, max_disparity=d_max))
    inner = np.zeros(truth.shape, bool)
    inner[8:-8, 40:-8] = True  # away from the borders where the right image has no match
    assert _bad(result.disparity, truth, 1.0, inner) < 1.0
    assert np.median(np.abs(result.disparity - truth)[inner]) < 0.25  # sub-pixel refinement works


def test_occluding_square_keeps_its_edges():
    # two fronto-parallel layers painted back to front, so the square hides the background in the right view
    truth = np.full((96, 192), 4.0, np.float32)
    truth[30:70, 80:130] = 20.0
    tex = _texture((96, 192 + 64), seed=3)
    left = tex[:, :192].copy()
    right = tex[:, 4:196].copy()  # background: right(x) = left(x + 4)
    square = np.zeros((96, 192), bool)
    square[30:70, 60:110] = True  # the square's columns 80..130 seen 20 px to the left
    right[square] = tex[:, 20:212][square]
    rng = np.random.default_rng(4)
    left = np.clip(left + rng.normal(0, 1, left.shape), 0, 255).astype(np.uint8)
    right = np.clip(right + rng.normal(0, 1, right.shape), 0, 255).astype(np.uint8)
    result = match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=31))
    visible = np.zeros(truth.shape, bool)
    visible[4:-4, 36:-4] = True
    visible[30:70, 64:80] = False  # background hidden by the square in the right view
    assert _bad(result.disparity, truth, 1.0, visible) < 4.0
    # the filled occlusion takes the background, not the square
    assert np.median(result.disparity[35:65, 66:78]) < 8.0


def test_matching_the_simulated_rectified_pair(small_stereo):
    # ground truth rendered by the simulator (ici simulate stereo): d = f·B/Z exactly
    g = "ground_truth/rectified/"
    truth = small_stereo.maps[g + "disparity.tif"]
    nonocc = small_stereo.images[g + "nonocc.png"] > 0
    low, high = int(np.nanmin(truth)) - 2, int(np.nanmax(truth)) + 2
    result = match_pair(small_stereo.images[g + "left.png"], small_stereo.images[g + "right.png"],
                        MatchParameters(min_disparity=low, max_disparity=high))
    region = nonocc & np.isfinite(truth)
    region[:, : high] = False
    assert _bad(result.disparity, truth, 1.0, region) < 5.0


def test_vertical_pair_by_transposition():
    truth = np.full((160, 96), 9.0, np.float32)
    left, right = _warp_pair(truth.T.copy(), seed=4)  # horizontal pair, then turn it vertical
    result = match_pair(left.T.copy(), right.T.copy(), MatchParameters(min_disparity=0, max_disparity=23),
                        transpose=True)
    assert result.disparity.shape == (160, 96)
    assert _bad(result.disparity[24:-4, 4:-4], 9.0 * np.ones((132, 88)), 1.0) < 1.0


def test_tiled_equals_untiled_away_from_seams():
    yy, xx = np.mgrid[0:240, 0:160].astype(np.float32)
    truth = 8.0 + 0.03 * xx + 3.0 * (yy > 120)
    left, right = _warp_pair(truth, seed=5)
    params = MatchParameters(min_disparity=0, max_disparity=23)
    whole = match_pair(left, right, params)
    per_row = 160 * 24 * 6 + 160 * 64
    tiled_params = MatchParameters(min_disparity=0, max_disparity=23, max_memory=per_row * 130, strip_overlap=40)
    tiled = match_pair(left, right, tiled_params)
    assert tiled.strips > 1
    same = np.abs(tiled.disparity - whole.disparity) < 1e-4
    assert same.mean() > 0.995


def test_a_transposed_stack_is_tiled_along_its_long_axis():
    # a line-scan stack: few columns, many triggers; matched transposed, its strips cut across the triggers
    yy, xx = np.mgrid[0:600, 0:64].astype(np.float32)
    truth = 1.2 + 0.4 * (yy > 300)
    views = [_warp_pair((truth * b).T, seed=7)[1].T if b else _warp_pair(truth.T, seed=7)[0].T for b in (-2, -1, 0, 1, 2)]
    params = MatchParameters(min_disparity=0, max_disparity=3, disparity_step=0.1, p1=8)
    whole = match_views(views[2], [views[i] for i in (0, 1, 3, 4)], [-2, -1, 1, 2], params, transpose=True)
    per_column = 64 * 31 * 5 + 64 * 64  # strip_rows' bytes per trigger
    tiled = match_views(views[2], [views[i] for i in (0, 1, 3, 4)], [-2, -1, 1, 2],
                        MatchParameters(min_disparity=0, max_disparity=3, disparity_step=0.1, p1=8,
                                        max_memory=per_column * 200, strip_overlap=40), transpose=True)
    assert tiled.strips >= 4 and tiled.disparity.shape == (600, 64)
    assert np.mean(np.abs(tiled.disparity - whole.disparity) < 1e-4) > 0.99


def test_multi_view_beats_one_pair_and_handles_fractional_baselines():
    rng_field = np.full((80, 200), 1.3, np.float32)  # 1.3 px per unit baseline
    views = {}
    for b in (-2, -1, 1, 2):
        _, views[b] = _warp_pair(rng_field * b, seed=6, noise=2.0)
    reference = _warp_pair(rng_field, seed=6, noise=2.0)[0]
    params = MatchParameters(min_disparity=-3, max_disparity=3, disparity_step=0.1, p1=8)
    result = match_views(reference, [views[b] for b in views], list(views), params)
    inner = (slice(8, -8), slice(16, -16))
    assert np.median(np.abs(result.disparity[inner] - 1.3)) < 0.05


def test_opencv_backend_decodes_fixed_point():
    raw = np.array([[16 * 5 + 8, -16, 16 * 70]], np.int16)  # 5.5 px, invalid (minDisparity 0), out of range
    disparity, valid = decode_sgbm(raw, 0, 63)
    assert disparity[0, 0] == 5.5 and valid.tolist() == [[True, False, False]]
    assert np.isnan(disparity[0, 1])
    raw = np.array([[-16 * 9, -16 * 3]], np.int16)  # minDisparity -8: invalid is (-8 - 1)·16
    disparity, valid = decode_sgbm(raw, -8, 7)
    assert valid.tolist() == [[False, True]] and disparity[0, 1] == -3.0


def test_opencv_backend_produces_the_same_maps():
    truth = np.full((64, 160), 10.0, np.float32)
    left, right = _warp_pair(truth, seed=7)
    result = match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=31), backend="opencv")
    assert result.disparity.shape == result.score.shape == result.confidence.shape == truth.shape
    assert np.isfinite(result.disparity).all()
    assert _bad(result.disparity[4:-4, 40:-4], truth[4:-4, 40:-4], 1.0) < 2.0
    assert 0 <= result.score.min() and result.score.max() <= 1


@pytest.mark.parametrize("left, right, params, message", [
    (np.zeros((10, 20)), np.zeros((10, 21)), MatchParameters(max_disparity=3), "image sizes differ"),
    (np.zeros((0, 20)), np.zeros((0, 20)), MatchParameters(max_disparity=3), "empty"),
    (np.zeros((10, 20)), np.zeros((10, 20)), MatchParameters(max_disparity=40), "wider than the image"),
    (np.full((10, 20), np.nan), np.zeros((10, 20)), MatchParameters(max_disparity=3), "NaN"),
    (np.zeros((10, 20, 5)), np.zeros((10, 20, 5)), MatchParameters(max_disparity=3), "grey or"),
])
def test_bad_input_is_refused(left, right, params, message):
    with pytest.raises(ValueError, match=message):
        match_pair(left, right, params)


def test_weighted_median_denoising_smooths_flat_regions_and_keeps_the_edge():
    from ici_cli.match.refine import weighted_median

    rng = np.random.default_rng(8)
    guide = np.full((60, 80), 60.0)
    guide[:, 40:] = 200.0  # the image edge the depth edge follows
    truth = np.where(np.arange(80)[None, :] < 40, 5.0, 15.0) * np.ones((60, 1))
    noisy = (truth + rng.normal(0, 0.3, truth.shape)).astype(np.float32)
    smoothed = weighted_median(noisy, guide, radius=5)
    flat = np.s_[:, 5:35]
    assert np.std(smoothed[flat] - truth[flat]) < 0.5 * np.std(noisy[flat] - truth[flat])
    # the edge stays where it was: no column near it is pulled towards the other side
    assert np.all(np.abs(smoothed[:, 36:44] - truth[:, 36:44]) < 1.0)


def test_unknown_denoising_is_refused():
    with pytest.raises(ValueError, match="unknown denoising"):
        match_pair(np.zeros((20, 40), np.uint8), np.zeros((20, 40), np.uint8),
                   MatchParameters(max_disparity=3, denoise="bilateral"))


def test_fast_subpixel_census_recovers_fractional_disparity():
    # --no-subpixel-census: census from the nearest whole shift, AD from the resampled image
    truth = np.full((64, 160), 6.3, np.float32)
    left, right = _warp_pair(truth, seed=9)
    params = MatchParameters(min_disparity=2, max_disparity=10, disparity_step=0.1, p1=8, subpixel_census=False)
    result = match_pair(left, right, params)
    assert np.median(np.abs(result.disparity[4:-4, 24:-4] - 6.3)) < 0.1


def test_holes_left_of_a_foreground_edge_take_the_background():
    """The left view's occlusion: a hole between background (10 px) on its left and a foreground edge (30 px)
    on its right is the background the right view cannot see, whatever lies above and below it."""
    from ici_cli.match.refine import fill_holes

    disparity = np.full((9, 40), 10.0, np.float32)
    disparity[:, 20:] = 30.0
    valid = np.ones_like(disparity, bool)
    valid[:, 14:20] = False  # the whole band: nothing above or below either
    valid[4, 10:14] = False  # and a wider hole on one row, with background above and below
    filled = fill_holes(disparity, valid)
    assert np.all(filled[:, 14:20] == 10.0) and np.all(filled[4, 10:14] == 10.0)


def test_a_mismatch_inside_a_surface_takes_the_surface_not_its_neighbour_behind():
    """A mismatch (no foreground edge on its right): a hole at the right edge of an object (30 px), between the
    object on its left and the background (10 px) on its right, with the object above and below it, takes
    the object's disparity (the second lowest of its four neighbours) where its own disparity is out of their
    range, and keeps its own where it is within it; the row's lower value alone, as before, put the background
    there."""
    from ici_cli.match.refine import fill_holes

    disparity = np.full((11, 40), 10.0, np.float32)
    disparity[:, 10:25] = 30.0  # an object whose right edge is at column 25
    valid = np.ones_like(disparity, bool)
    valid[5, 20:27] = False  # a hole across that edge on one row, its own disparities wrong (outside 10 … 30)
    disparity[5, 20:27] = 55.0
    filled = fill_holes(disparity, valid)
    assert np.all(filled[5, 20:25] == 30.0), filled[5]
    assert np.all(filled[5, 25:27] == 10.0), filled[5]  # its neighbours there 30, 10, 10, 10: the second lowest 10
    disparity[5, 20:27] = 29.5  # its own disparities within the neighbours': kept
    assert np.all(fill_holes(disparity, valid)[5, 20:27] == 29.5)


def test_filling_reaches_rows_and_columns_without_a_valid_pixel():
    from ici_cli.match.refine import fill_holes

    disparity = np.arange(30, dtype=np.float32).reshape(5, 6)
    valid = np.zeros_like(disparity, bool)
    valid[1, 2] = True
    filled = fill_holes(disparity, valid)
    assert np.all(filled == 8.0)
    assert np.isnan(fill_holes(disparity, np.zeros_like(valid))).all()
    # nothing to fill: every value as it was, in a map of its own (the caller may write into either)
    everywhere = fill_holes(disparity, np.ones_like(valid))
    assert np.array_equal(everywhere, disparity) and everywhere.dtype == np.float32
    assert not np.shares_memory(everywhere, disparity)
