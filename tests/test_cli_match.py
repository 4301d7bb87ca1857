"""``ici match`` through the command line: outputs, manifest, views, and one-line errors for bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli
from ici_cli.io.images import read_image, write_image, write_tiff
from ici_cli.io.maps import read_map
from tests.test_match import _warp_pair


@pytest.fixture()
def pair(tmp_path):
    truth = np.full((64, 160), 7.0, np.float32)
    left, right = _warp_pair(truth, seed=11)
    write_image(tmp_path / "left.png", left)
    write_image(tmp_path / "right.png", right)
    return tmp_path


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.mark.parametrize("backend", ["numpy", "opencv"])
def test_match_writes_every_map(pair, backend):
    out = pair / f"out_{backend}"
    result = run("match", pair / "left.png", pair / "right.png", "-o", out, "--max-disparity", 31,
                 "--backend", backend)
    assert result.exit_code == 0, result.output
    for name in ("disparity.tif", "valid.tif", "score.tif", "confidence.tif", "disparity.png", "manifest.json"):
        assert (out / name).is_file(), name
    disparity = read_map(out / "disparity.tif")
    assert np.isfinite(disparity).all()  # dense by default
    assert np.median(np.abs(disparity[4:-4, 40:-4] - 7.0)) < 0.3
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["parameters"]["backend"] == backend and "match" in manifest["timings_s"]


def test_no_fill_leaves_nan_where_invalid(pair):
    out = pair / "out"
    assert run("match", pair / "left.png", pair / "right.png", "-o", out, "--max-disparity", 31,
               "--no-fill").exit_code == 0
    disparity = read_map(out / "disparity.tif")
    valid = read_image(out / "valid.tif") > 0
    assert np.array_equal(np.isfinite(disparity), valid)


def test_a_stack_clamped_at_the_smallest_disparity_is_pointed_out(tmp_path):
    """A light field's disparities go below 0 (HCI antinous: 65 % of its pixels, behind the focal plane). A stack
    has no left-right check whose failures would tell a clamped scene from a far background, so a stack matched
    from 0 px with most of it at −1.5 px says so; matched from −4 px it does not."""
    truth = np.full((48, 128), -1.5, np.float32)
    views = [_warp_pair(truth * b, seed=12)[1] if b else _warp_pair(truth, seed=12)[0] for b in (-1, 0, 1, 2)]
    write_tiff(tmp_path / "views.tif", np.stack(views))
    common = ["match", "--views", tmp_path / "views.tif", "--reference", 1, "--max-disparity", 4,
              "--disparity-step", 0.25]
    clamped = run(*common, "--min-disparity", 0, "-o", tmp_path / "clamped")
    assert clamped.exit_code == 0, clamped.output
    assert "lie at the smallest disparity searched (0 px), clamped there" in clamped.output
    assert "views.tif" in clamped.output
    whole = run(*common, "--min-disparity", -4, "-o", tmp_path / "whole")
    assert whole.exit_code == 0 and "WARNING" not in whole.output, whole.output


def test_views_stack(tmp_path):
    truth = np.full((48, 128), 1.5, np.float32)
    views = [_warp_pair(truth * b, seed=12)[1] if b else _warp_pair(truth, seed=12)[0] for b in (-1, 0, 1, 2)]
    write_tiff(tmp_path / "views.tif", np.stack(views))
    out = tmp_path / "out"
    result = run("--json", "match", "--views", tmp_path / "views.tif", "--reference", 1, "-o", out,
                 "--min-disparity", -4, "--max-disparity", 4, "--disparity-step", 0.25, "--p1", 8)
    assert result.exit_code == 0, result.output
    disparity = read_map(out / "disparity.tif")
    assert np.median(np.abs(disparity[4:-4, 16:-16] - 1.5)) < 0.15
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["parameters"]["view_baselines"] == [-1.0, 0.0, 1.0, 2.0]
    assert len(manifest["inputs"]) == 1


def test_views_stack_takes_its_baselines_from_the_rectified_sidecar(tmp_path):
    # views at uneven baselines (as a skewed transport leaves them): the sidecar `ici rectify` writes knows them
    truth = np.full((48, 128), 1.5, np.float32)
    baselines = [-1.1, 0.0, 0.95, 2.1]
    views = [_warp_pair(truth * b, seed=12)[1] if b else _warp_pair(truth, seed=12)[0] for b in baselines]
    write_tiff(tmp_path / "rectified.tif", np.stack(views))
    (tmp_path / "rectified.json").write_text(json.dumps({"baselines": baselines, "reference_view": 1}))
    result = run("match", "--views", tmp_path / "rectified.tif", "-o", tmp_path / "out", "--min-disparity", -4,
                 "--max-disparity", 4, "--disparity-step", 0.25, "--p1", 8)
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["parameters"]["view_baselines"] == baselines and manifest["parameters"]["reference_view"] == 1
    assert np.median(np.abs(read_map(tmp_path / "out" / "disparity.tif")[4:-4, 16:-16] - 1.5)) < 0.15
    result = run("match", "--views", tmp_path / "rectified.tif", "-o", tmp_path / "regular", "--baselines", "regular",
                 "--reference", 1, "--min-disparity", -4, "--max-disparity", 4, "--disparity-step", 0.25)
    assert json.loads((tmp_path / "regular" / "manifest.json").read_text())["parameters"]["view_baselines"] == \
        [-1.0, 0.0, 1.0, 2.0]


def _one_line_error(result, *fragments):
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.strip().splitlines() if line.startswith("ici: error:")]
    assert len(lines) == 1 and "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in lines[0]


def test_sizes_differ(pair):
    write_image(pair / "small.png", np.zeros((60, 160), np.uint8))
    result = run("match", pair / "left.png", pair / "small.png", "-o", pair / "out", "--max-disparity", 31)
    _one_line_error(result, "left.png", "image sizes differ")
    assert not (pair / "out").exists()


def test_empty_image_file(pair):
    (pair / "empty.png").write_bytes(b"")
    _one_line_error(run("match", pair / "left.png", pair / "empty.png", "-o", pair / "out"), "empty.png",
                    "file is empty")
    assert not (pair / "out").exists()


def test_range_wider_than_image(pair):
    result = run("match", pair / "left.png", pair / "right.png", "-o", pair / "out", "--max-disparity", 400)
    _one_line_error(result, "wider than the image")


def test_nan_in_float_input(pair):
    image = read_image(pair / "left.png").astype(np.float32)
    image[3, 3] = np.nan
    write_tiff(pair / "nan.tif", image)
    result = run("match", pair / "nan.tif", pair / "right.png", "-o", pair / "out", "--max-disparity", 31)
    _one_line_error(result, "nan.tif", "NaN")


def test_stack_where_an_image_is_expected(pair):
    write_tiff(pair / "stack.tif", np.zeros((4, 64, 160), np.uint8))
    result = run("match", pair / "stack.tif", pair / "right.png", "-o", pair / "out", "--max-disparity", 31)
    _one_line_error(result, "stack.tif", "4 pages")


def test_glob_without_match_has_its_own_exit_code(tmp_path):
    result = run("match", "--views", str(tmp_path / "*.png"), "-o", tmp_path / "out")
    assert result.exit_code == 3 and "matched no file" in result.output


def test_swapped_views_or_a_cut_range_are_pointed_out(pair):
    """Matches that pile up at an end of the range say so, naming the files: the views given in the wrong order
    (the true disparity, 7 px, becomes −7: below the range) and a range that stops short of the scene (5 px)."""
    right_first = run("match", pair / "right.png", pair / "left.png", "-o", pair / "swapped", "--max-disparity", 31)
    assert right_first.exit_code == 0, right_first.output
    assert "smallest disparity searched (0 px) and" in right_first.output
    assert "are the two views swapped" in right_first.output
    assert "right.png, " in right_first.output
    short = run("match", pair / "left.png", pair / "right.png", "-o", pair / "short", "--max-disparity", 5)
    assert short.exit_code == 0, short.output
    assert "largest disparity searched (5 px)" in short.output
    right = run("match", pair / "left.png", pair / "right.png", "-o", pair / "right", "--max-disparity", 31)
    assert right.exit_code == 0 and "WARNING" not in right.output, right.output


def test_a_vertical_pair_matched_along_its_rows_is_pointed_out(tmp_path):
    """The orthogonal sample's reference and bottom views (the other camera below, 8 … 43 px) matched as a
    horizontal pair: 1 % of the pixels pass the checks (measured) and the warning names --vertical; matched with
    it, the pair gets no warning."""
    from conftest import REPO

    folder = REPO / "sample_data" / "orthogonal"
    views = [folder / "reference.png", folder / "bottom.png", "--min-disparity", 8, "--max-disparity", 43]
    along_rows = run("match", *views, "-o", tmp_path / "rows")
    assert along_rows.exit_code == 0, along_rows.output
    assert "a pair one above the other matched without --vertical" in along_rows.output
    vertical = run("match", *views, "--vertical", "-o", tmp_path / "vertical")
    assert vertical.exit_code == 0 and "WARNING" not in vertical.output, vertical.output


def test_the_same_image_twice_is_pointed_out(pair):
    """The same file given for both views passes every check at disparity 0 (100 % valid): only a warning tells
    the user; a real pair (7 px everywhere) gets none (the test above)."""
    twice = run("match", pair / "left.png", pair / "left.png", "-o", pair / "twice", "--max-disparity", 31)
    assert twice.exit_code == 0, twice.output
    assert "the two images are identical" in twice.output and "left.png, " in twice.output
    assert np.all(read_map(pair / "twice" / "disparity.tif") == 0)


def test_a_pair_mostly_nearer_than_the_range_is_pointed_out(tmp_path):
    """Most of the scene (its left three quarters) nearer than the range searched: the wrong matches spread over the
    range instead of piling at its end, but most pixels fail the left-right check (measured: 36 % valid
    over 0 … 20 px, 84 % over 0 … 40 px with these views), and the match says so."""
    truth = np.full((96, 200), 30.0, np.float32)
    truth[:, 150:] = 12.0  # the rest within the range
    left, right = _warp_pair(truth, seed=3)
    write_image(tmp_path / "left.png", left)
    write_image(tmp_path / "right.png", right)
    short = run("match", tmp_path / "left.png", tmp_path / "right.png", "-o", tmp_path / "short", "--max-disparity", 20)
    assert short.exit_code == 0, short.output
    assert "of the pixels passed the left-right and uniqueness checks" in short.output
    assert "0 … 20 px: raise --max-disparity" in short.output and "left.png, " in short.output
    whole = run("match", tmp_path / "left.png", tmp_path / "right.png", "-o", tmp_path / "whole", "--max-disparity", 40)
    assert whole.exit_code == 0 and "WARNING" not in whole.output, whole.output
    # a reference mostly masked out (no data there) is not a failed match: the share is of the pixels with data
    mask = np.zeros(truth.shape, np.uint8)
    mask[:, 150:] = 255
    write_image(tmp_path / "mask.png", mask)
    masked = run("match", tmp_path / "left.png", tmp_path / "right.png", "--mask-left", tmp_path / "mask.png", "-o",
                 tmp_path / "masked", "--max-disparity", 40)
    assert masked.exit_code == 0 and "passed the left-right" not in masked.output, masked.output
