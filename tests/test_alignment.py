"""A pair whose rows are not exactly aligned (a rectification is never exact): the offset across the epipolar
lines measured from the match, and the pair matched again with the second view moved by it."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from ici_cli.match import MatchParameters, match_pair
from ici_cli.lanczos import lanczos_weights
from ici_cli.match.alignment import ROW_OFFSET_TOLERANCE, resample_rows, row_offset

from conftest import REPO, shared_dataset

sys.path.insert(0, str(REPO))
from benchmarks.bench_real_pairs import bad1  # noqa: E402

DISPARITY = 6.0  # px, of the synthetic plane below


def _texture(h=180, w=240, seed=3) -> np.ndarray:
    """A smooth random texture on the 8-bit scale (float32): noise low-passed so that it can be resampled."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 1.2)
    return (128 + 60 * noise / noise.std()).astype(np.float32)


def _pair(offset: float, *, h=180, w=240):
    """(left, right) of a fronto-parallel plane at DISPARITY px whose right view is ``offset`` px lower: the
    right view's row y shows what the left's row y − offset shows (x_right = x_left − DISPARITY)."""
    import cv2

    scene = _texture(h + 20, w + 20)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    left = cv2.remap(scene, xs + 10, ys + 10, cv2.INTER_CUBIC)
    right = cv2.remap(scene, xs + 10 + DISPARITY, ys + 10 - offset, cv2.INTER_CUBIC)
    return np.clip(np.round(left), 0, 255).astype(np.uint8), np.clip(np.round(right), 0, 255).astype(np.uint8)


def test_resampling_rows_follows_the_lanczos_definition():
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 255, (40, 7)).astype(np.float32)
    assert np.array_equal(resample_rows(image, 0.0), image)
    # a whole offset is a row shift (edges replicated)
    assert np.allclose(resample_rows(image, 2.0)[:-2], image[2:], atol=1e-4)
    assert np.allclose(resample_rows(image, -3.0)[3:], image[:-3], atol=1e-4)
    # a fractional one: the 6 taps of Lanczos-3 around y + offset, written out
    weights = lanczos_weights(0.3, 3)[:, 0]
    for y in range(5, 30):
        expected = sum(w * image[y + 1 + t] for w, t in zip(weights, range(-2, 4)))
        assert resample_rows(image, 1.3)[y] == pytest.approx(expected, abs=1e-3)
    assert resample_rows(image.astype(np.uint8), 0.5).dtype == np.uint8


@pytest.mark.parametrize("offset", [0.0, 0.3, -0.6, 1.2])
def test_the_offset_is_measured_at_the_true_disparity(offset):
    left, right = _pair(offset)
    disparity = np.full(left.shape, DISPARITY, np.float32)
    measured = row_offset(left, right, disparity, np.ones(left.shape, bool))
    # the second view moved by the offset measured shows what the reference shows: o is the true offset
    assert measured.offset_px == pytest.approx(offset, abs=0.05)


@pytest.mark.parametrize("change", ["noise", "exposure", "colour"])
def test_the_offset_is_measured_through_noise_exposure_and_colour(change):
    """What two real cameras add: sensor noise (σ 4 grey levels in each view), another exposure and tone curve
    (gain 0.6, γ 1.3: the census compares only the order of grey levels), colour images."""
    left, right = _pair(0.35)
    rng = np.random.default_rng(5)
    if change == "noise":
        left, right = (np.clip(np.round(v + rng.normal(0, 4, v.shape)), 0, 255).astype(np.uint8) for v in (left, right))
    elif change == "exposure":
        right = np.clip(np.round(255 * (0.6 * right / 255.0) ** 1.3), 0, 255).astype(np.uint8)
    else:
        left, right = (np.dstack([v, np.roll(v, 1, axis=1), 255 - v]) for v in (left, right))
    result = match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=15))
    assert result.row_offset_px == pytest.approx(0.35, abs=0.05)


def test_a_pair_out_of_alignment_is_matched_as_if_it_were_aligned():
    params = MatchParameters(min_disparity=0, max_disparity=15)
    aligned = match_pair(*_pair(0.0), params)
    off = _pair(0.45)
    result = match_pair(*off, params)
    unaligned = match_pair(*off, MatchParameters(min_disparity=0, max_disparity=15, align_rows=False))
    truth = np.full(aligned.disparity.shape, DISPARITY)
    inner = np.zeros(truth.shape, bool)
    inner[10:-10, 20:-10] = True

    def error(r):
        return float(np.mean(np.abs(r.disparity - truth)[inner]))

    assert result.row_offset_px == pytest.approx(0.45, abs=0.05)
    assert error(result) < 0.5 * error(unaligned)
    assert error(result) <= error(aligned) + 0.02
    assert "row_alignment" in result.timings_s


def test_a_well_aligned_pair_is_not_resampled():
    left, right = _pair(0.0)
    params = MatchParameters(min_disparity=0, max_disparity=15)
    result = match_pair(left, right, params)
    plain = match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=15, align_rows=False))
    assert result.row_offset_px == 0.0
    assert abs(result.row_offset_measured_px) < ROW_OFFSET_TOLERANCE
    assert np.array_equal(result.disparity, plain.disparity, equal_nan=True)


def test_a_vertical_pair_is_aligned_across_its_columns():
    # the lower camera of a vertical pair, its columns 0.4 px apart: the same problem transposed
    left, right = _pair(-0.4)
    result = match_pair(left.T.copy(), right.T.copy(), MatchParameters(min_disparity=0, max_disparity=15),
                        transpose=True)
    assert result.row_offset_px == pytest.approx(-0.4, abs=0.05)
    inner = result.disparity[20:-10, 10:-10]
    assert float(np.mean(np.abs(inner - DISPARITY))) < 0.1


def test_masks_move_with_the_view():
    from ici_cli.match.validity import Masks

    left, right = _pair(0.5)
    mask = np.ones(right.shape, bool)
    mask[:, 100:110] = False  # a column band without data in the right view
    result = match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=15),
                        masks=Masks(None, mask))
    assert result.row_offset_px == pytest.approx(0.5, abs=0.05)
    # no pixel is taken as a match inside the band (x_right = x − 6 in 100..109)
    matched = np.round(np.arange(right.shape[1])[None, :] - result.disparity)
    assert not np.any(result.valid & (matched >= 100) & (matched <= 109))


@pytest.mark.shared_data
def test_motorcycle_is_matched_at_its_rows_offset():
    """Middlebury 2014's pairs are rectified from the calibration as a user's rig is (the "imperfect" version,
    PROVENANCE.md): Motorcycle's views are about 0.25 px apart vertically. Dense bad-1 on the non-occluded
    pixels against its ground truth: 7.85 % as given, 4.65 % matched at the measured offset (docs/benchmarks.md,
    OpenCV SGBM-HH 14.6 % in the same benchmark)."""
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map

    folder = shared_dataset("middlebury_2014") / "Motorcycle"
    truth = read_map(folder / "disp0.pfm")
    mask = read_image(folder / "mask0nocc.png", grayscale=True) == 255
    left, right = read_image(folder / "im0.png"), read_image(folder / "im1.png")
    params = MatchParameters(min_disparity=0, max_disparity=69)
    result = match_pair(left, right, params)
    plain = match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=69, align_rows=False))
    truth = np.where(np.isfinite(truth), truth, np.nan)
    assert -0.35 < result.row_offset_px < -0.15
    assert bad1(result.disparity, truth, mask) < 5.5 < 7.0 < bad1(plain.disparity, truth, mask)


@pytest.mark.shared_data
@pytest.mark.parametrize("offset", [0.5, -1.0])
def test_a_middlebury_pair_moved_across_its_rows_keeps_its_accuracy(offset):
    """Tsukuba (Middlebury v2, one camera moved along a rail: its rows agree) with its right view moved by a
    rectification's error: dense bad-1 within 0.3 points of the pair as given (2.88 %, ground truth ×16,
    PROVENANCE.md; moved: 3.01 and 2.93 %); without the alignment 5.4 % at +0.5 px and 8.5 % at −1 px."""
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map

    folder = shared_dataset("middlebury_v2") / "tsukuba"
    truth = read_map(folder / "groundtruth.png", format="middlebury", scale=16)
    mask = read_image(folder / "nonocc.png", grayscale=True) == 255
    left, right = read_image(folder / "imL.png"), read_image(folder / "imR.png")
    params = MatchParameters(min_disparity=0, max_disparity=15)
    given = bad1(match_pair(left, right, params).disparity, truth, mask)
    moved = match_pair(left, resample_rows(right, offset), params)
    assert moved.row_offset_px == pytest.approx(-offset, abs=0.1)
    assert bad1(moved.disparity, truth, mask) <= given + 0.3


def test_ici_match_reports_the_offset_and_warns_when_rows_are_far_apart(tmp_path):
    import tifffile
    from click.testing import CliRunner

    from ici_cli.cli.main import cli as main

    for name, offset in (("near", 0.0), ("far", 0.8)):
        left, right = _pair(offset)
        tifffile.imwrite(tmp_path / f"{name}_l.tif", left)
        tifffile.imwrite(tmp_path / f"{name}_r.tif", right)
    runner = CliRunner()
    near = runner.invoke(main, ["match", str(tmp_path / "near_l.tif"), str(tmp_path / "near_r.tif"),
                                "--max-disparity", "15", "-o", str(tmp_path / "near")])
    assert near.exit_code == 0, near.output
    assert "apart" not in near.output
    manifest = json.loads((tmp_path / "near" / "manifest.json").read_text())
    assert manifest["results"]["row_offset_px"] == 0.0
    far = runner.invoke(main, ["match", str(tmp_path / "far_l.tif"), str(tmp_path / "far_r.tif"),
                               "--max-disparity", "15", "-o", str(tmp_path / "far")])
    assert far.exit_code == 0, far.output
    assert "px apart" in far.output and "far_l.tif" in far.output
    manifest = json.loads((tmp_path / "far" / "manifest.json").read_text())
    assert manifest["results"]["row_offset_px"] == pytest.approx(0.8, abs=0.05)
    off = runner.invoke(main, ["match", str(tmp_path / "far_l.tif"), str(tmp_path / "far_r.tif"),
                               "--max-disparity", "15", "--no-align-rows", "-o", str(tmp_path / "off")])
    assert off.exit_code == 0, off.output
    assert json.loads((tmp_path / "off" / "manifest.json").read_text())["results"]["row_offset_px"] is None


def test_a_pair_without_texture_is_left_as_it_is():
    """Nothing to measure from (a blank wall): no offset is measured and the views are matched as given."""
    blank = np.full((120, 160), 90, np.uint8)
    result = match_pair(blank, blank.copy(), MatchParameters(min_disparity=0, max_disparity=15))
    assert result.row_offset_px == 0.0 and result.row_offset_measured_px is None


def test_the_views_of_a_stack_drift_in_proportion_to_their_baselines():
    """Five views of a plane, view k moved c·b_k across the epipolar lines (a transport turned in the belt's
    plane): the measured drift per unit baseline is c."""
    import cv2

    from ici_cli.match import match_views

    c, baselines = 0.08, [-2.0, -1.0, 1.0, 2.0]
    scene = _texture(220, 280)
    ys, xs = np.mgrid[0:180, 0:240].astype(np.float32)
    disparity = 2.5  # px per unit baseline

    def view(b):
        image = cv2.remap(scene, xs + 20 + disparity * b, ys + 20 - c * b, cv2.INTER_CUBIC)
        return np.clip(np.round(image), 0, 255).astype(np.uint8)

    result = match_views(view(0.0), [view(b) for b in baselines], baselines,
                         MatchParameters(min_disparity=0, max_disparity=5, disparity_step=0.1))
    drift = result.view_drift
    # each offset to the measure's precision on a synthetic pair (0.05 px, the tests above)
    assert drift.offsets_px[0] == pytest.approx(-2 * c, abs=0.05)
    assert drift.offsets_px[3] == pytest.approx(2 * c, abs=0.05)
    assert drift.offsets_px[1] is None and drift.offsets_px[2] is None  # only the outer views are measured
    assert drift.per_baseline_px == pytest.approx(c, abs=0.025)


def test_a_stack_rectified_with_a_turned_transport_is_pointed_out(tmp_path):
    """The sample capture rectified with its calibration's transport turned by 0.1° in the belt's plane (a camera
    knocked after calibration): `ici match --views` measures 0.1° from the views' drift across the belt and warns;
    rectified with the true calibration, it measures under 0.005° and says nothing (sample_data/ici: the
    simulator's true parameters). The true one is matched without --vertical: a stack `ici rectify` wrote is
    matched along its triggers whether the flag is given or not."""
    from click.testing import CliRunner

    from ici_cli.cli.main import cli

    sample = REPO / "sample_data" / "ici"
    calibration = json.loads((sample / "calibration.json").read_text())
    t = np.array(calibration["line_scan_cameras"]["ici"]["transport_direction"])
    a = np.radians(0.1)
    turned = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) @ t
    calibration["line_scan_cameras"]["ici"]["transport_direction"] = turned.tolist()
    (tmp_path / "turned.json").write_text(json.dumps(calibration))
    runner = CliRunner()
    for name, calib in (("true", sample / "calibration.json"), ("turned", tmp_path / "turned.json")):
        done = runner.invoke(cli, ["rectify", str(sample / "capture.tif"), "--calib", str(calib), "-o",
                                   str(tmp_path / f"r_{name}")])
        assert done.exit_code == 0, done.output
        flags = ["--vertical"] if name == "turned" else []
        done = runner.invoke(cli, ["match", "--views", str(tmp_path / f"r_{name}" / "rectified.tif"), *flags,
                                   "--height-range-mm", "-0.5,3", "-o", str(tmp_path / f"m_{name}")])
        assert done.exit_code == 0, done.output
        manifest = json.loads((tmp_path / f"m_{name}" / "manifest.json").read_text())
        drift = manifest["results"]["transport_drift_deg"]
        assert manifest["parameters"]["vertical"] is True
        if name == "true":
            assert abs(drift) < 0.005 and "across the belt" not in done.output
        else:
            assert drift == pytest.approx(0.1, abs=0.01)
            assert "across the belt" in done.output and "Calibrate it again" in done.output


@pytest.fixture(scope="module")
def rectified_chessboard_pairs(tmp_path_factory):
    """Three pairs of the OpenCV stereo chessboard set (Bouguet's rig), calibrated from all 13 and rectified."""
    from click.testing import CliRunner

    from ici_cli.cli.main import cli

    folder = shared_dataset("opencv_stereo_chessboard")
    out = tmp_path_factory.mktemp("chessboard")
    runner = CliRunner()
    done = runner.invoke(cli, ["calibrate", "stereo", "--camera", f"left={folder}/left*.jpg", "--camera",
                               f"right={folder}/right*.jpg", "--inner-corners", "9x6", "--square-mm", "30", "-o",
                               str(out / "calib.json")])
    assert done.exit_code == 0, done.output
    done = runner.invoke(cli, ["rectify", "--calib", str(out / "calib.json"), "--camera",
                               f"left={folder}/left{{01,06,14}}.jpg", "--camera",
                               f"right={folder}/right{{01,06,14}}.jpg", "-o", str(out / "rect")])
    if done.exit_code != 0:  # no brace globs: one pattern per camera
        done = runner.invoke(cli, ["rectify", "--calib", str(out / "calib.json"), "--camera",
                                   f"left={folder}/left0[16].jpg", "--camera", f"right={folder}/right0[16].jpg",
                                   "-o", str(out / "rect")])
    assert done.exit_code == 0, done.output
    return sorted((out / "rect" / "main" / "left").glob("*.png"))


@pytest.mark.shared_data
def test_the_offset_of_a_real_rectified_pair_is_the_boards_own(rectified_chessboard_pairs):
    """Real pairs rectified from their calibration: the measure (from the whole scene) agrees within 0.1 px with
    the mean row difference of the board's 54 corners in the two views (OpenCV's detection). Moved 0.6 px down by
    hand, the right view is matched 0.6 px further down than as rectified (within 0.1 px)."""
    from ici_cli.calibrate.boards import Chessboard
    from ici_cli.io.images import read_image

    board = Chessboard((9, 6), 30.0)
    for left_path in rectified_chessboard_pairs:
        left = read_image(left_path)
        right = read_image(left_path.parent.parent / "right" / left_path.name.replace("left", "right"))
        a, b = board.detect(left), board.detect(right)
        corners = float(np.mean(b.pixels[:, 1] - a.pixels[:, 1]))  # + = the right view sees the board lower
        largest = 16 * int(np.ceil((np.max(a.pixels[:, 0] - b.pixels[:, 0]) + 32) / 16)) - 1
        params = MatchParameters(min_disparity=0, max_disparity=largest)
        given = match_pair(left, right, params)
        assert given.row_offset_measured_px == pytest.approx(corners, abs=0.1), left_path.name
        moved = match_pair(left, resample_rows(right, -0.6), params)  # its row y now shows the row y − 0.6
        assert moved.row_offset_px == pytest.approx(given.row_offset_measured_px + 0.6, abs=0.1), left_path.name


@pytest.mark.shared_data
def test_a_re_alignment_is_judged_on_the_pixels_both_matches_share(rectified_chessboard_pairs):
    """AD-census on the chessboard pair left06 moved 0.6 px down: the re-match at the measured offset passes more
    pixels (33 → 36 %), the harder ones, so its mean cost over its own valid pixels rose and the re-alignment was
    refused (0.0 px applied). On the pixels both matches share, its cost is lower, and it is kept."""
    from ici_cli.io.images import read_image

    left_path = next(p for p in rectified_chessboard_pairs if p.name == "left06.png")
    left, right = read_image(left_path), read_image(left_path.parent.parent / "right" / "right06.png")
    params = MatchParameters(min_disparity=0, max_disparity=175, cost="ad_census")
    given = match_pair(left, right, params)
    moved = match_pair(left, resample_rows(right, -0.6), params)
    assert moved.row_offset_px == pytest.approx(given.row_offset_measured_px + 0.6, abs=0.1)
