"""The evaluator against hand-computed cases, and the matcher's accuracy on Middlebury v2."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli
from ici_cli.evaluate import evaluate
from ici_cli.io.images import write_image
from ici_cli.io.maps import write_kitti_png, write_map, write_pfm
from tests.conftest import shared_dataset


def test_scores_by_hand():
    truth = np.array([[10.0, 10.0, 10.0, np.nan], [5.0, 5.0, 5.0, 5.0]])
    estimate = np.array([[10.4, 11.5, np.nan, 3.0], [5.0, 9.0, 5.9, 5.2]])
    mask = np.array([[True, True, True, True], [True, True, False, False]])
    scores = evaluate(estimate, truth, mask=mask, thresholds=(0.5, 1.0))
    # all GT: 7 pixels (the NaN GT is not scored), 6 estimated; errors 0.4, 1.5, —, 0, 4, 0.9, 0.2
    all_ = scores["all"]
    assert all_["pixels"] == 7 and all_["density_percent"] == pytest.approx(600 / 7)
    assert all_["bad_1"]["dense_percent"] == pytest.approx(100 * 3 / 7)  # 1.5, 4 and the missing one
    assert all_["bad_1"]["valid_only_percent"] == pytest.approx(100 * 2 / 6)
    assert all_["bad_0.5"]["valid_only_percent"] == pytest.approx(100 * 3 / 6)  # 1.5, 4, 0.9
    assert all_["mean_abs_px"] == pytest.approx((0.4 + 1.5 + 0 + 4 + 0.9 + 0.2) / 6)
    assert all_["rms_px"] == pytest.approx(np.sqrt((0.16 + 2.25 + 16 + 0.81 + 0.04) / 6))
    # mask: pixels (0,0), (0,1), (0,2), (1,0), (1,1); (0,3) has no GT
    masked = scores["mask"]
    assert masked["pixels"] == 5
    assert masked["bad_1"]["dense_percent"] == pytest.approx(100 * 3 / 5)


def test_size_mismatch():
    with pytest.raises(ValueError, match="ground truth is 3x2"):
        evaluate(np.zeros((2, 2)), np.zeros((2, 3)))


@pytest.mark.parametrize("fmt", ["tiff", "pfm", "kitti", "middlebury"])
def test_evaluate_command_reads_every_gt_format(tmp_path, fmt):
    truth = np.array([[8.0, 16.0], [32.0, 4.0]], np.float32)
    estimate = truth + np.array([[0.25, 3.0], [0.0, -0.5]], np.float32)
    write_map(tmp_path / "d.tif", estimate)
    args = []
    if fmt == "tiff":
        write_map(tmp_path / "gt.tif", truth)
        gt = "gt.tif"
    elif fmt == "pfm":
        write_pfm(tmp_path / "gt.pfm", truth)
        gt = "gt.pfm"
    elif fmt == "kitti":
        write_kitti_png(tmp_path / "gt.png", truth)
        gt, args = "gt.png", ["--gt-format", "kitti"]
    else:
        write_image(tmp_path / "gt.png", (truth * 4).astype(np.uint8))
        gt, args = "gt.png", ["--gt-format", "middlebury", "--scale", "4"]
    result = CliRunner().invoke(cli, ["--json", "evaluate", str(tmp_path / "d.tif"), str(tmp_path / gt),
                                      *args, "--threshold", "1"])
    assert result.exit_code == 0, result.output
    scores = json.loads(result.output)["scores"]["all"]
    assert scores["bad_1"]["dense_percent"] == pytest.approx(25.0)  # only the 3 px error


MIDDLEBURY = {
    # scene: (GT scale, published SGM non-occluded bad-1.0 from the issue: 3.26, 1.00, 6.02, 3.06;
    #         the bound for our dense output)
    "tsukuba": (16, 3.3),
    "venus": (8, 1.5),
    "teddy": (4, 6.5),
    "cones": (4, 3.5),
}


@pytest.mark.shared_data
@pytest.mark.parametrize("scene", list(MIDDLEBURY))
def test_middlebury_accuracy(tmp_path, scene):
    folder = shared_dataset("middlebury_v2") / scene
    scale, bound = MIDDLEBURY[scene]
    labels = int((folder / "info.txt").read_text().split()[1])  # max disparity allowed = labels − 1
    runner = CliRunner()
    out = tmp_path / scene
    result = runner.invoke(cli, ["match", str(folder / "imL.png"), str(folder / "imR.png"), "-o", str(out),
                                 "--max-disparity", str(labels - 1)])
    assert result.exit_code == 0, result.output
    result = runner.invoke(cli, ["--json", "evaluate", str(out / "disparity.tif"), str(folder / "groundtruth.png"),
                                 "--scale", str(scale), "--mask", str(folder / "nonocc.png"), "--threshold", "1"])
    assert result.exit_code == 0, result.output
    bad = json.loads(result.output)["scores"]["mask"]["bad_1"]["dense_percent"]
    assert bad <= bound


def test_a_mask_scores_its_white_pixels_only():
    """Middlebury's masks are three-level (MiddEval3 mask0nocc.png: 255 non-occluded, 128 occluded, 0 no ground
    truth; the 2014 PROVENANCE.md here): the grey occluded pixels are not scored, a 0/1 mask scores its ones."""
    from ici_cli.evaluate import scored_pixels

    three = np.array([[0, 128, 255], [255, 128, 0]], np.uint8)
    assert scored_pixels(three).tolist() == [[False, False, True], [True, False, False]]
    assert scored_pixels(np.array([[0, 1], [1, 0]], np.uint8)).tolist() == [[False, True], [True, False]]
    with pytest.raises(ValueError, match="no white pixel"):
        scored_pixels(np.zeros((2, 2), np.uint8))


def test_evaluate_with_a_black_mask_says_which_file(tmp_path):
    write_map(tmp_path / "d.tif", np.ones((4, 4), np.float32))
    write_map(tmp_path / "gt.tif", np.ones((4, 4), np.float32))
    write_image(tmp_path / "mask.png", np.zeros((4, 4), np.uint8))
    result = CliRunner().invoke(cli, ["evaluate", str(tmp_path / "d.tif"), str(tmp_path / "gt.tif"),
                                      "--mask", str(tmp_path / "mask.png")])
    assert result.exit_code == 2 and "mask.png" in result.output and "no white pixel" in result.output
    assert len(result.output.strip().splitlines()) == 1


@pytest.mark.shared_data
def test_evaluate_scores_the_non_occluded_pixels_of_a_middlebury_2014_mask(tmp_path):
    """`ici evaluate --mask mask0nocc.png` scores the 319 078 non-occluded pixels of Motorcycle (the count in
    ../shared/data/middlebury_2014/PROVENANCE.md), not the 360 593 with ground truth."""
    folder = shared_dataset("middlebury_2014") / "Motorcycle"
    result = CliRunner().invoke(cli, ["--json", "evaluate", str(folder / "disp0.pfm"), str(folder / "disp0.pfm"),
                                      "--mask", str(folder / "mask0nocc.png")])
    assert result.exit_code == 0, result.output
    scores = json.loads(result.output)["scores"]
    assert scores["mask"]["pixels"] == 319078 and scores["all"]["pixels"] == 360593
