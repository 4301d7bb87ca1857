"""The reliability suite: every case is a broken input to a real command, and must end with a
non-zero exit code, one line of error naming the file and the problem, and no output at all.

Each case is (name, setup) where ``setup(d, good)`` breaks a copy of valid inputs in the folder ``d`` and returns
(command arguments, expected exit code, [substrings of the error line]). The output always goes to d/out.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """Valid inputs: a small line-scan capture with its calibration, a rectified pair, a parking lot."""
    from ici_cli.io.atomic import OutputFolder
    from ici_cli.io.images import read_image, write_image
    from ici_cli.io.sample import write_sample
    from ici_cli.simulate import simulate

    root = tmp_path_factory.mktemp("good")
    with OutputFolder(root / "ici") as out:
        write_sample(out, simulate("ici", width=64, rows=5, intrinsics_boards=0, transport_positions=()))
    pair = REPO / "sample_data" / "stereo" / "ground_truth" / "rectified"
    (root / "pair").mkdir()
    for side in ("left", "right"):
        write_image(root / "pair" / f"{side}.png", read_image(pair / f"{side}.png")[:120, :200])
    shutil.copytree(REPO / "sample_data" / "parking", root / "parking")
    return root


def _copy(d: Path, good: Path, name: str) -> Path:
    shutil.copytree(good / name, d / name)
    return d / name


def _capture(d, good):
    ici = _copy(d, good, "ici")
    return ici, ["rectify", ici / "capture.tif", "--calib", ici / "calibration.json", "-o", d / "out"]


def _calibration(d, good, edit):
    ici, args = _capture(d, good)
    data = json.loads((ici / "calibration.json").read_text())
    edit(data)
    (ici / "calibration.json").write_text(json.dumps(data) if not isinstance(data, str) else data)
    return args


def _pair(d, good, edit=None):
    pair = _copy(d, good, "pair")
    if edit:
        edit(pair)
    return ["match", pair / "left.png", pair / "right.png", "--max-disparity", 31, "-o", d / "out"]


def _spaces(d, good, edit):
    lot = _copy(d, good, "parking")
    spaces = json.loads((lot / "spaces.json").read_text())
    edit(spaces)
    (lot / "spaces.json").write_text(json.dumps(spaces))
    return ["vacancy", "--spaces", lot / "spaces.json", "--pair", lot / "left.png", lot / "right.png",
            "--calib", lot / "calibration.json", "-o", d / "out"]


def _truncate(path: Path, keep: float = 0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _retype_capture(d, good, dtype):
    import tifffile

    ici, args = _capture(d, good)
    pages = tifffile.imread(ici / "capture.tif")
    tifffile.imwrite(ici / "capture.tif", pages.astype(dtype), photometric="minisblack")
    return args


def _drop_page(d, good):
    import tifffile

    ici, args = _capture(d, good)
    tifffile.imwrite(ici / "capture.tif", tifffile.imread(ici / "capture.tif")[:-1], photometric="minisblack")
    return args


def _camera(data):
    return next(iter(data["line_scan_cameras"].values()))


def case(name, expected, *needles):
    def decorate(setup):
        setup.case = (name, expected, needles)
        return setup

    return decorate


@case("truncated TIFF", 2, "capture.tif", "not a readable TIFF")
def truncated_tiff(d, good):
    ici, args = _capture(d, good)
    _truncate(ici / "capture.tif", 0.3)
    return args


@case("TIFF with a page missing", 2, "capture.tif", "has 4 pages but its sidecar names 5 sensor rows")
def missing_page(d, good):
    return _drop_page(d, good)


@case("TIFF of int32 pixels", 2, "capture.tif", "unsupported pixel type int32")
def wrong_dtype(d, good):
    return _retype_capture(d, good, np.int32)


@case("TIFF of int8 pixels", 2, "capture.tif", "unsupported pixel type int8")
def wrong_dtype_int8(d, good):
    return _retype_capture(d, good, np.int8)


@case("PNG that is really text", 2, "left.png", "not a readable image")
def png_text(d, good):
    return _pair(d, good, lambda p: (p / "left.png").write_text("this is not a PNG\n"))


@case("zero-byte image", 2, "right.png", "empty (0 bytes)")
def zero_bytes(d, good):
    return _pair(d, good, lambda p: (p / "right.png").write_bytes(b""))


@case("truncated PNG", 2, "right.png", "not a readable image")
def truncated_png(d, good):
    return _pair(d, good, lambda p: _truncate(p / "right.png", 0.4))


@case("pair of different sizes", 2, "left.png", "image sizes differ")
def pair_sizes(d, good):
    from ici_cli.io.images import read_image, write_image

    return _pair(d, good, lambda p: write_image(p / "right.png", read_image(p / "right.png")[:100], overwrite=True))


@case("stack of different sizes", 2, "v2.png", "but v0.png is")
def stack_sizes(d, good):
    from ici_cli.io.images import read_image, write_image

    image = read_image(good / "pair" / "left.png")
    (d / "views").mkdir()
    for i, crop in enumerate((image, image, image[:, :150])):
        write_image(d / "views" / f"v{i}.png", crop)
    return ["match", "--views", d / "views", "-o", d / "out"]


@case("capture sidecar missing", 2, "capture.json", "sidecar is missing")
def sidecar_missing(d, good):
    ici, args = _capture(d, good)
    (ici / "capture.json").unlink()
    return args


@case("sidecar rows not the calibration's", 2, "sensor rows", "calibration")
def sidecar_rows(d, good):
    ici, args = _capture(d, good)
    sidecar = json.loads((ici / "capture.json").read_text())
    sidecar["sensor_rows"] = [r + 7 for r in sidecar["sensor_rows"]]
    (ici / "capture.json").write_text(json.dumps(sidecar))
    return args


@case("sidecar that is not JSON", 2, "capture.json", "not valid JSON")
def sidecar_garbage(d, good):
    ici, args = _capture(d, good)
    (ici / "capture.json").write_text("{sensor_rows: [1, 2")
    return args


@case("calibration with a missing key", 2, "calibration.json", "step_mm")
def calib_missing_key(d, good):
    return _calibration(d, good, lambda c: _camera(c).pop("step_mm"))


@case("calibration with a wrong type", 2, "calibration.json", "step_mm")
def calib_wrong_type(d, good):
    return _calibration(d, good, lambda c: _camera(c).update(step_mm="fast"))


@case("calibration with NaN", 2, "calibration.json", "NaN")
def calib_nan(d, good):
    ici, args = _capture(d, good)
    text = (ici / "calibration.json").read_text()
    data = json.loads(text)
    data["line_scan_cameras"][next(iter(data["line_scan_cameras"]))]["step_mm"] = float("nan")
    (ici / "calibration.json").write_text(json.dumps(data))  # Python writes NaN, which is not JSON
    return args


@case("calibration with infinity", 2, "calibration.json", "Infinity")
def calib_inf(d, good):
    ici, args = _capture(d, good)
    data = json.loads((ici / "calibration.json").read_text())
    data["line_scan_cameras"][next(iter(data["line_scan_cameras"]))]["step_mm"] = float("inf")
    (ici / "calibration.json").write_text(json.dumps(data))
    return args


@case("non-unit transport direction", 2, "calibration.json", "unit")
def calib_transport(d, good):
    return _calibration(d, good, lambda c: _camera(c).update(transport_direction=[0.0, 2.0, 0.0]))


@case("calibration that is not JSON", 2, "calibration.json", "not valid JSON")
def calib_garbage(d, good):
    return _calibration(d, good, lambda c: None) and _write_garbage(d)


def _write_garbage(d):
    (d / "ici" / "calibration.json").write_text("]]")
    return ["rectify", d / "ici" / "capture.tif", "--calib", d / "ici" / "calibration.json", "-o", d / "out"]


@case("spaces: self-intersecting footprint", 2, "spaces.json", "intersects itself")
def spaces_bowtie(d, good):
    return _spaces(d, good, lambda s: s["spaces"][0].update(corners=[[0, 0, 0], [30, 60, 0], [30, 0, 0], [0, 60, 0]]))


@case("spaces: negative height", 2, "spaces.json", "height must be a positive number")
def spaces_height(d, good):
    return _spaces(d, good, lambda s: s["spaces"][3].update(height_mm=-1))


@case("spaces: unknown frame", 2, "spaces.json", "unknown frame")
def spaces_frame(d, good):
    return _spaces(d, good, lambda s: s.update(frame="world"))


@case("spaces: duplicate ids", 2, "spaces.json", "duplicate space ids")
def spaces_ids(d, good):
    return _spaces(d, good, lambda s: s["spaces"][2].update(id="A1"))


@case("empty folder of views", 3, "views", "holds no image")
def empty_folder(d, good):
    (d / "views").mkdir()
    return ["match", "--views", d / "views", "-o", d / "out"]


@case("glob that matches nothing", 3, "nothing-*.png", "matched no file")
def empty_glob(d, good):
    return ["match", "--views", str(d / "nothing-*.png"), "-o", d / "out"]


@case("a folder where an image should be", 2, "left.png", "is a directory")
def folder_as_file(d, good):
    def edit(p):
        (p / "left.png").unlink()
        (p / "left.png").mkdir()

    return _pair(d, good, edit)


@case("point cloud that is garbage", 2, "cloud.ply", "no points")
def cloud_garbage(d, good):
    lot = _copy(d, good, "parking")
    (d / "cloud.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n\x00\x01")
    return ["vacancy", "--spaces", lot / "spaces.json", "--cloud", d / "cloud.ply", "--calib", lot / "calibration.json",
            "-o", d / "out"]


@case("pipeline file that is not TOML", 2, "pipeline.toml", "not valid TOML")
def pipeline_garbage(d, good):
    (d / "pipeline.toml").write_text("[pipeline\n")
    return ["run", d / "pipeline.toml", _copy(d, good, "pair"), "-o", d / "out"]


@case("height map region outside the map", 2, "h.tif", "not inside the 20x20 map")
def measure_outside(d, good):
    from ici_cli.io.maps import write_map

    write_map(d / "h.tif", np.zeros((20, 20), np.float32))
    return ["measure", d / "h.tif", "--roi", "a=10,10,40,40"]


@case("truncated PFM", 2, "d.pfm", "PFM")
def pfm_truncated(d, good):
    from ici_cli.io.maps import write_pfm

    write_pfm(d / "d.pfm", np.ones((30, 40), np.float32))
    _truncate(d / "d.pfm", 0.5)
    return ["evaluate", d / "d.pfm", d / "d.pfm"]


CASES = [f for f in list(globals().values()) if callable(f) and hasattr(f, "case")]


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def test_the_suite_has_at_least_25_cases():
    assert len(CASES) >= 25


@pytest.mark.parametrize("setup", CASES, ids=[f.case[0] for f in CASES])
def test_bad_input(tmp_path, good, setup):
    name, expected, needles = setup.case
    result = run(*setup(tmp_path, good))
    lines = result.output.strip().splitlines()
    assert result.exit_code == expected, result.output
    assert len(lines) == 1 and lines[0].startswith("ici: error: "), result.output
    for needle in needles:
        assert needle in lines[0], f"{name}: {needle!r} not in {lines[0]!r}"
    assert not (tmp_path / "out").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]  # no staging left behind
