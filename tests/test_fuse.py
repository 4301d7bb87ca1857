"""``ici fuse`` (Meier et al. 2014): the fault predictor, fusion on the simulated orthogonal rig against its ground
truth, the baseline-ratio and transposition conventions, and one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli
from ici_cli.fuse import FuseParameters, PairMaps, fault_score, fuse
from ici_cli.io.maps import read_map, write_map

from conftest import rig_calibration


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def _bar_scene():
    """A textured background at disparity 4 px behind a weakly textured horizontal bar at 12 px (rows 70..78)."""
    import cv2

    rng = np.random.default_rng(1)
    h, w = 160, 200
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + 64)).astype(np.float32), (0, 0), 1.0)
    left, right = texture[:, 32:32 + w].copy(), texture[:, 36:36 + w].copy()
    weak = cv2.GaussianBlur(rng.uniform(-1, 1, (9, w + 64)).astype(np.float32), (0, 0), 3) * 40
    bar = (120 + 60 * np.sin(np.arange(9) / 8 * np.pi))[:, None] + weak
    left[70:79], right[70:79] = bar[:, 32:32 + w], bar[:, 44:44 + w]
    noisy = lambda a: np.clip(a + rng.normal(0, 0.5, a.shape), 0, 255).astype(np.uint8)  # noqa: E731
    return noisy(left), noisy(right)


def test_fault_predictor_fires_on_a_line_parallel_to_the_baseline_not_on_texture():
    from ici_cli.match import MatchParameters, match_pair

    left, right = _bar_scene()
    result = match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=23))
    assert np.mean(np.abs(result.disparity[70:79] - 12) > 1) > 0.3  # the horizontal pair does fail on the bar
    across = fault_score(result.score, "horizontal")  # derivative across the (horizontal) epipolar line
    along = fault_score(result.score, "vertical")
    on_bar, on_texture = across[70:79, 20:-20].mean(), across[120:150, 20:-20].mean()
    assert on_bar > 3 * on_texture
    assert on_bar > 2 * along[70:79, 20:-20].mean()  # the direction matters, not just any gradient


def test_fault_score_of_a_flat_score_is_zero():
    assert np.allclose(fault_score(np.full((50, 60), 0.3), "horizontal"), 0, atol=1e-6)


def test_fusion_picks_per_pixel_and_averages_where_pairs_agree():
    d_h = np.full((40, 40), 10.0)
    d_v = np.full((40, 40), 10.5)
    d_v[:, :20] = 30.0  # disagrees on the left half
    score_h = np.full((40, 40), 0.2)
    score_v = np.full((40, 40), 0.6)
    pairs = [PairMaps("h", d_h, score_h, "horizontal"), PairMaps("v", d_v, score_v, "vertical")]
    fused = fuse(pairs, method="fault")
    # flat scores: no fault anywhere, ties go to the first pair; agreeing pixels are averaged by 1 − m
    assert np.allclose(fused.disparity[:, :20], 10.0)
    assert np.allclose(fused.disparity[:, 25:], (0.8 * 10 + 0.4 * 10.5) / 1.2)
    assert (fused.source[:, 25:] == 2).all() and (fused.source[:, :15] == 0).all()
    d_h[5, 5] = np.nan  # an invalid pixel is taken from the other pair
    assert fuse(pairs, method="fault").disparity[5, 5] == 30.0
    with pytest.raises(ValueError, match="is 30x40"):
        fuse([pairs[0], PairMaps("v", d_v[:, :30], score_v[:, :30], "vertical")])


@pytest.fixture(scope="module")
def orthogonal_matches():
    """The default sample's horizontal and vertical pair matched as `make demo` does."""
    from conftest import REPO

    from ici_cli.io.images import read_image
    from ici_cli.match import MatchParameters, match_pair

    folder = REPO / "sample_data" / "orthogonal"
    reference = read_image(folder / "reference.png")
    params = MatchParameters(min_disparity=8, max_disparity=43)
    h = match_pair(reference, read_image(folder / "right.png"), params)
    v = match_pair(reference, read_image(folder / "bottom.png"), params, transpose=True)
    gt = folder / "ground_truth"
    mask = lambda n: read_image(gt / n, grayscale=True) > 0  # noqa: E731
    truth = read_map(gt / "disparity_horizontal.tif")  # equal baselines: the same map as disparity_vertical
    both = mask("nonocc_horizontal.png") & mask("nonocc_vertical.png")
    return h, v, truth, both, mask("horizontal_structures.png"), mask("vertical_structures.png"), reference


def _mean_error(d, truth, where):
    return float(np.mean(np.abs(d - truth)[where]))


def _pairs(h, v):
    return [PairMaps("h", h.disparity, h.score, "horizontal", h.valid, h.cost),
            PairMaps("v", v.disparity, v.score, "vertical", v.valid, v.cost)]


@pytest.mark.parametrize("method", ["evidence", "fault"])
def test_fusion_on_the_orthogonal_rig(orthogonal_matches, method):
    import cv2

    h, v, truth, both, horizontal, vertical, reference = orthogonal_matches
    pairs = _pairs(h, v)
    fused = fuse(pairs, method=method, reference=reference).disparity
    on_h, on_v = horizontal & both, vertical & both
    # each pair fails on the structures parallel to its baseline; fusion takes them from the other pair
    assert _mean_error(fused, truth, on_h) < 0.30 * _mean_error(h.disparity, truth, on_h)
    assert _mean_error(fused, truth, on_v) < 0.25 * _mean_error(v.disparity, truth, on_v)
    # and beats both baselines of Meier et al. 2014 there
    for method in ("average", "lowest-score"):
        other = fuse(pairs, method=method).disparity
        assert _mean_error(fused, truth, on_h | on_v) < 0.5 * _mean_error(other, truth, on_h | on_v)
    # well-textured areas (25 px from any structure): no worse than either pair (Meier et al.'s brush experiment)
    far = both & (cv2.dilate((horizontal | vertical).astype(np.uint8), np.ones((51, 51), np.uint8)) == 0)
    assert far.sum() > 10000
    assert _mean_error(fused, truth, far) <= min(_mean_error(h.disparity, truth, far),
                                                 _mean_error(v.disparity, truth, far))


@pytest.mark.parametrize("method", ["evidence", "fault"])
def test_fusion_target_on_thin_structures(orthogonal_matches, method):
    """Thin structures of both orientations: fused ≤ 0.25× the mean error of the pair that fails there, and
    texture 25 px from any structure not degraded (≤ 1.02× the better pair). Measured: the evidence fusion
    0.143× / 0.035×, Meier et al.'s 0.181× / 0.038× (0.272× before the matcher told occlusions from
    mismatches when it filled its holes: the vertical pair's filled bars were fattened into the region the
    fault score gives it)."""
    import cv2

    h, v, truth, both, horizontal, vertical, reference = orthogonal_matches
    fused = fuse(_pairs(h, v), method=method, reference=reference).disparity
    on_h, on_v = horizontal & both, vertical & both
    assert _mean_error(fused, truth, on_h) <= 0.25 * _mean_error(h.disparity, truth, on_h)
    assert _mean_error(fused, truth, on_v) <= 0.25 * _mean_error(v.disparity, truth, on_v)
    far = both & (cv2.dilate((horizontal | vertical).astype(np.uint8), np.ones((51, 51), np.uint8)) == 0)
    assert _mean_error(fused, truth, far) <= 1.02 * min(_mean_error(h.disparity, truth, far),
                                                        _mean_error(v.disparity, truth, far))


def _match_dir(folder, disparity, score, *, vertical=None):
    folder.mkdir()
    write_map(folder / "disparity.tif", disparity.astype(np.float32))
    write_map(folder / "score.tif", score.astype(np.float32))
    if vertical is not None:
        (folder / "manifest.json").write_text(json.dumps({"parameters": {"vertical": vertical}}))
    return folder


def test_a_fused_value_is_measured_where_the_pair_it_came_from_passed_its_checks():
    """valid.tif of a fusion: a value taken from one pair is measured where that pair's checks passed, an average of
    agreeing pairs where one of them did; a pixel both pairs filled stays a guess (left out of point clouds)."""
    from ici_cli.fuse import measured

    shape = (4, 6)
    checked_h = np.ones(shape, bool)
    checked_h[:, :2] = False  # the horizontal pair filled columns 0–1
    checked_v = np.ones(shape, bool)
    checked_v[:, 1:3] = False  # the vertical pair filled columns 1–2
    pairs = [PairMaps("h", np.zeros(shape), np.zeros(shape), "horizontal", checked_h),
             PairMaps("v", np.zeros(shape), np.zeros(shape), "vertical", checked_v)]
    source = np.array([[0, 0, 0, 1, 1, 2]] * 4)  # from h, h, h, v, v, averaged
    expected = np.array([[False, False, True, True, True, True]] * 4)
    assert np.array_equal(measured(pairs, source), expected)
    source = np.full(shape, 2)  # everywhere averaged: column 1 was filled by both
    assert np.array_equal(measured(pairs, source)[0], [True, False, True, True, True, True])
    assert measured([pairs[0], PairMaps("v", np.zeros(shape), np.zeros(shape), "vertical")], source) is None


def test_cli_scales_by_the_baseline_ratio_and_transposes_back(tmp_path):
    rng = np.random.default_rng(0)
    truth = rng.uniform(10, 20, (48, 64))  # horizontal pair's units (B = 120 mm)
    score = np.full((48, 64), 0.1)
    calib = rig_calibration(tmp_path / "c.json", vertical_baseline=60.0)
    h = _match_dir(tmp_path / "h", truth, score)
    v = _match_dir(tmp_path / "v", truth / 2, score, vertical=True)  # half the baseline: half the disparity
    result = run("--json", "fuse", h, v, "--calib", calib, "-o", tmp_path / "out")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["results"]["scale_to_first_pair"] == [1.0, 2.0]
    assert np.allclose(read_map(tmp_path / "out" / "disparity.tif"), truth, rtol=1e-6)
    for name in ("confidence.tif", "score.tif", "source.tif", "fault_horizontal.tif", "fault_vertical.png"):
        assert (tmp_path / "out" / name).is_file()
    # a vertical pair rectified by `ici rectify` is stored (and matched) transposed: its maps come back
    calib_t = rig_calibration(tmp_path / "ct.json", vertical_baseline=60.0, transposed=True)
    vt = _match_dir(tmp_path / "vt", (truth / 2).T, score.T, vertical=False)
    result = run("fuse", h, vt, "--calib", calib_t, "-o", tmp_path / "out_t")
    assert result.exit_code == 0, result.output
    assert np.allclose(read_map(tmp_path / "out_t" / "disparity.tif"), truth, rtol=1e-5)


def test_cli_errors_name_the_file_and_write_nothing(tmp_path):
    score = np.full((48, 64), 0.1)
    calib = rig_calibration(tmp_path / "c.json")
    h = _match_dir(tmp_path / "h", np.full((48, 64), 10.0), score)
    small = _match_dir(tmp_path / "small", np.full((40, 64), 10.0), np.full((40, 64), 0.1), vertical=True)
    result = run("fuse", h, small, "--calib", calib, "-o", tmp_path / "o1")
    assert result.exit_code == 2 and "small" in result.output and "64x40" in result.output
    no_score = tmp_path / "noscore"
    no_score.mkdir()
    write_map(no_score / "disparity.tif", np.full((48, 64), 10.0, np.float32))
    result = run("fuse", h, no_score, "--calib", calib, "-o", tmp_path / "o2")
    assert result.exit_code == 2 and "noscore" in result.output and "has no score.tif" in result.output
    result = run("fuse", h, h, "--calib", calib, "--pairs", "horizontal,diagonal", "-o", tmp_path / "o3")
    assert result.exit_code == 2 and "c.json" in result.output and "no pair 'diagonal'" in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not any((tmp_path / n).exists() for n in ("o1", "o2", "o3"))


def test_parameters_are_checked():
    with pytest.raises(ValueError, match="sobel size"):
        FuseParameters(sobel_size=4)
