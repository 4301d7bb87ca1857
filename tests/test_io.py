"""Readers and writers: round trips for every format, and errors that name the file and the problem."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ici_cli.cameras import MultiLineScanCamera, PinholeCamera, Plane
from ici_cli.errors import InputError, NoInputMatched, OutputExists
from ici_cli.io.calibration import calibration_to_dict, read_calibration, write_calibration
from ici_cli.io.capture import LineScanCapture, read_capture, write_capture
from ici_cli.io.images import read_image, read_stack, write_image, write_tiff
from ici_cli.io.maps import read_map, read_pfm, write_kitti_png, write_map, write_pfm, write_preview
from ici_cli.rig import Calibration, Pose, Rectification, Rig, StereoPair
from tests.conftest import shared_dataset


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_tiff_stack_round_trip(tmp_path, dtype):
    rng = np.random.default_rng(0)
    stack = (rng.random((4, 30, 50)) * 1000).astype(dtype)
    write_tiff(tmp_path / "stack.tif", stack)
    back, files = read_stack(tmp_path / "stack.tif")
    assert back.dtype == dtype and np.array_equal(back, stack) and len(files) == 1


def test_folder_and_glob_stacks_sort_naturally(tmp_path):
    for index in (10, 2, 1):
        write_image(tmp_path / f"img{index}.png", np.full((8, 9), index, np.uint8))
    stack, files = read_stack(tmp_path)
    assert [f.name for f in files] == ["img1.png", "img2.png", "img10.png"]
    assert list(stack[:, 0, 0]) == [1, 2, 10]
    stack, files = read_stack(str(tmp_path / "img*.png"))
    assert len(files) == 3


def test_stack_with_differing_sizes_names_the_file(tmp_path):
    write_image(tmp_path / "a.png", np.zeros((8, 9), np.uint8))
    write_image(tmp_path / "b.png", np.zeros((8, 10), np.uint8))
    with pytest.raises(InputError, match=r"b\.png: image is \(8, 10\)"):
        read_stack(tmp_path)


def test_glob_matching_nothing_is_its_own_error(tmp_path):
    with pytest.raises(NoInputMatched, match="matched no file"):
        read_stack(str(tmp_path / "*.png"))
    with pytest.raises(NoInputMatched, match="holds no image"):
        read_stack(tmp_path)


def test_bad_image_files(tmp_path):
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "text.png").write_text("this is not a png")
    (tmp_path / "cut.tif").write_bytes(b"II*\x00\x08\x00\x00\x00\x99")
    with pytest.raises(InputError, match=r"empty\.png: file is empty"):
        read_image(tmp_path / "empty.png")
    with pytest.raises(InputError, match=r"text\.png: not a readable image"):
        read_image(tmp_path / "text.png")
    with pytest.raises(InputError, match=r"cut\.tif: not a readable TIFF"):
        read_image(tmp_path / "cut.tif")


def test_colour_png_round_trip_keeps_rgb_order(tmp_path):
    image = np.zeros((4, 5, 3), np.uint8)
    image[..., 0] = 200  # red
    write_image(tmp_path / "c.png", image)
    back = read_image(tmp_path / "c.png")
    assert back.shape == (4, 5, 3) and back[0, 0].tolist() == [200, 0, 0]


def test_pfm_round_trip_and_nan(tmp_path):
    rng = np.random.default_rng(1)
    disparity = rng.normal(0, 3, (7, 11)).astype(np.float32)
    disparity[2, 3] = np.nan
    write_pfm(tmp_path / "d.pfm", disparity)
    back = read_pfm(tmp_path / "d.pfm")
    assert np.array_equal(np.isnan(back), np.isnan(disparity))
    assert np.allclose(back[~np.isnan(back)], disparity[~np.isnan(disparity)])
    # map reader: NaN stays the invalid marker
    assert np.isnan(read_map(tmp_path / "d.pfm")[2, 3])


def test_truncated_pfm(tmp_path):
    (tmp_path / "t.pfm").write_bytes(b"Pf\n10 10\n-1.0\n" + b"\x00" * 12)
    with pytest.raises(InputError, match="truncated"):
        read_pfm(tmp_path / "t.pfm")


def test_float_tiff_map_round_trip(tmp_path):
    disparity = np.arange(12, dtype=np.float32).reshape(3, 4) - 5.5
    disparity[0, 0] = np.nan
    write_map(tmp_path / "d.tif", disparity, metadata={"units": "px"})
    back = read_map(tmp_path / "d.tif")
    assert np.isnan(back[0, 0]) and np.array_equal(back[1:], disparity[1:])


def test_kitti_png_round_trip(tmp_path):
    disparity = np.array([[0.5, 10.25, np.nan], [100.0, 255.996, 3.0]], np.float32)
    write_kitti_png(tmp_path / "k.png", disparity)
    back = read_map(tmp_path / "k.png", format="kitti")
    assert np.isnan(back[0, 2])
    assert np.allclose(back[np.isfinite(back)], disparity[np.isfinite(disparity)], atol=1 / 512)


def test_middlebury_png_needs_and_uses_scale(tmp_path):
    write_image(tmp_path / "gt.png", np.array([[0, 64, 128]], np.uint8))
    with pytest.raises(InputError, match="scale factor"):
        read_map(tmp_path / "gt.png", format="middlebury")
    back = read_map(tmp_path / "gt.png", format="middlebury", scale=4)
    assert np.isnan(back[0, 0]) and back[0, 1] == 16 and back[0, 2] == 32


def test_preview_is_rgb_and_black_where_invalid(tmp_path):
    values = np.array([[np.nan, 1.0], [2.0, 3.0]], np.float32)
    write_preview(tmp_path / "p.png", values)
    rgb = read_image(tmp_path / "p.png")
    assert rgb.shape == (2, 2, 3) and rgb[0, 0].tolist() == [0, 0, 0]


@pytest.mark.shared_data
def test_middlebury_tsukuba_gt_encoding():
    # PROVENANCE.md: Tsukuba GT is a palette PNG, scale 16, GT range 5.0 – 14.0 px, 79.3 % valid
    folder = shared_dataset("middlebury_v2") / "tsukuba"
    gt = read_map(folder / "groundtruth.png", format="middlebury", scale=16)
    assert gt.shape == (288, 384)
    assert np.nanmin(gt) == pytest.approx(5.0) and np.nanmax(gt) == pytest.approx(14.0)
    assert np.isfinite(gt).mean() == pytest.approx(0.793, abs=0.002)


@pytest.mark.shared_data
def test_hci_pfm_gt_encoding():
    # PROVENANCE.md: antinous GT is 512x512 float32 PFM, rows bottom-up, range −3.13 … +2.69 px/step
    gt = read_pfm(shared_dataset("hci_4d_lf") / "antinous" / "gt_disp_lowres.pfm")
    assert gt.shape == (512, 512) and gt.dtype == np.float32
    assert np.min(gt) == pytest.approx(-3.13, abs=0.01) and np.max(gt) == pytest.approx(2.69, abs=0.01)


def test_capture_round_trip_and_sidecar_checks(tmp_path):
    images = np.random.default_rng(2).integers(0, 255, (3, 20, 16), dtype=np.uint8)
    write_capture(tmp_path / "cap.tif", LineScanCapture(images, (100.0, 200.0, 300.0), 5))
    capture = read_capture(tmp_path / "cap.tif")
    assert np.array_equal(capture.images, images) and capture.sensor_rows == (100.0, 200.0, 300.0)
    assert capture.column_offset == 5
    (tmp_path / "cap.json").write_text(json.dumps({"sensor_rows": [1, 2]}))
    with pytest.raises(InputError, match="3 pages but its sidecar names 2 sensor rows"):
        read_capture(tmp_path / "cap.tif")
    (tmp_path / "cap.json").unlink()
    with pytest.raises(InputError, match=r"cap\.json: capture sidecar is missing"):
        read_capture(tmp_path / "cap.tif")


def _calibration() -> Calibration:
    K = np.array([[800.0, 0, 320], [0, 801.0, 240], [0, 0, 1]])
    left = PinholeCamera(K, np.array([-0.1, 0.01, 0, 0, 0]), (640, 480))
    right = PinholeCamera(K, np.array([-0.11, 0.02, 0, 0, 0]), (640, 480))
    rect = Rectification(np.eye(3), np.eye(3), np.hstack([K, np.zeros((3, 1))]),
                         np.hstack([K, [[-80000.0], [0], [0]]]), np.eye(4), (640, 480))
    rig = Rig("left", {"left": Pose.identity(), "right": Pose(np.eye(3), [-100.0, 0, 0])},
              {"main": StereoPair("left", "right", rect)}, {"ground": Pose.identity()})
    t = np.array([0.03, 0.999, 0.02])
    line = MultiLineScanCamera(left, (100.0, 200.0), t / np.linalg.norm(t), 0.125, 10, 400,
                               Plane(np.array([0.0, 0.0, 1.0]), 250.0))
    return Calibration({"left": left, "right": right}, {"stereo": rig}, {"ici": line}, {"note": "test"})


def test_calibration_round_trip(tmp_path):
    write_calibration(tmp_path / "c.json", _calibration())
    back = read_calibration(tmp_path / "c.json")
    assert calibration_to_dict(back) == calibration_to_dict(_calibration())
    assert back.rigs["stereo"].baseline_mm("main") == pytest.approx(100.0)


def test_calibration_is_not_overwritten_without_asking(tmp_path):
    write_calibration(tmp_path / "c.json", _calibration())
    with pytest.raises(OutputExists, match="--overwrite"):
        write_calibration(tmp_path / "c.json", _calibration())


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d["cameras"]["left"].pop("K"), r"cameras\.left\.K: missing"),
    (lambda d: d["cameras"]["left"].__setitem__("K", "eye"), r"cameras\.left\.K: expected an array"),
    (lambda d: d["cameras"]["left"]["distortion"].__setitem__(0, float("nan")), "NaN"),
    (lambda d: d["line_scan_cameras"]["ici"].__setitem__("transport_direction", [0, 2, 0]),
     r"transport_direction: must be a unit vector"),
    (lambda d: d["line_scan_cameras"]["ici"].__setitem__("step_mm", -1), r"step_mm: must be positive"),
    (lambda d: d["rigs"]["stereo"]["pairs"]["main"].__setitem__("other", "nobody"), r"pairs\.main\.other"),
    (lambda d: d.__setitem__("version", 99), r"version: this ici reads version 1"),
    (lambda d: d["rigs"]["stereo"]["poses"]["right"].__setitem__("R", [[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
     "not a rotation"),
])
def test_calibration_schema_errors_name_the_key(tmp_path, mutate, message):
    document = calibration_to_dict(_calibration())
    mutate(document)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(document))
    with pytest.raises(InputError, match=message) as info:
        read_calibration(path)
    assert str(info.value).startswith(str(path))
    assert "\n" not in str(info.value)


def test_calibration_not_json(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_calibration(path)


def test_a_tiff_that_declares_more_pixels_than_it_holds_is_refused(tmp_path):
    """A corrupt width and height (60000 × 60000 in a 300-byte file) must be a one-line error, not 3.4 GiB of
    allocation: a fuzzed capture once had the test process killed for memory."""
    import struct

    import tifffile

    from ici_cli.errors import InputError
    from ici_cli.io.images import read_tiff

    path = tmp_path / "small.tif"
    tifffile.imwrite(path, np.zeros((20, 16), np.uint8), compression="zlib")
    data = bytearray(path.read_bytes())
    with tifffile.TiffFile(path) as tif:
        offsets = [tif.pages[0].tags[name].valueoffset for name in ("ImageWidth", "ImageLength")]
    for offset in offsets:
        data[offset:offset + 2] = struct.pack("<H", 60000)
    (tmp_path / "corrupt.tif").write_bytes(bytes(data))
    with pytest.raises(InputError, match="declares 60000×60000 uint8 pixels"):
        read_tiff(tmp_path / "corrupt.tif")


def test_a_preview_spans_the_maps_1st_to_99th_percentile_also_for_long_and_sparse_maps():
    """colorize takes its default range from at most ~1 M of a long map's values: the colours still span the
    map's own 1st…99th percentiles (to a colour step), and a sparse map's few values still set the range."""
    from ici_cli.io.maps import colorize

    rng = np.random.default_rng(5)
    values = rng.normal(0.0, 1.0, (4000, 1000)).astype(np.float32)  # 4 M values
    lo, hi = np.percentile(values, [1, 99])
    grey = colorize(values, colormap="gray")[..., 0].astype(float)
    expected = np.clip((values - lo) / (hi - lo) * 255, 0, 255)
    assert np.abs(grey - expected).max() <= 2.0  # within two of 256 grey levels
    sparse = np.full((3000, 1000), np.nan, np.float32)
    sparse[1234, 567], sparse[2001, 1] = 5.0, 7.0  # odd flat indices: between the samples of every 2nd value
    grey = colorize(sparse, colormap="gray")[..., 0]
    assert grey[1234, 567] < 10 and grey[2001, 1] > 245 and not grey[0, 0]


def test_a_tiff_whose_page_directories_loop_is_refused_not_read_for_ever():
    """tests/data/tiff_directory_loop.tif is a 3-page capture with five bytes changed, found by the fuzz test of
    tests/reliability: a page directory's next offset points into the header, and the chain from there comes back
    to it. tifffile (2026.3) walks such a chain for ever while it gathers the series; a CI run once hung 21 min on
    it. Read in a child process so that a regression fails here instead of hanging the suite."""
    path = Path(__file__).parent / "data" / "tiff_directory_loop.tif"
    probe = ("import sys\nfrom ici_cli.errors import InputError\nfrom ici_cli.io.images import read_tiff, "
             "read_stack_shape\nfor reader in (read_tiff, read_stack_shape):\n    try:\n        reader(sys.argv[1])\n"
             "    except InputError as error:\n        print(error)\n")
    result = subprocess.run([sys.executable, "-c", probe, str(path)], capture_output=True, text=True, timeout=120,
                            cwd=Path(__file__).parent.parent)
    lines = result.stdout.strip().splitlines()
    assert result.returncode == 0 and len(lines) == 2, result.stderr
    for line in lines:
        assert line.startswith(str(path)) and "loops back" in line, line


def test_a_tiff_with_fewer_strips_than_its_height_needs_is_refused_not_zero_filled(tmp_path):
    """A corrupt image height (20 → 4000 rows, one row per strip) declares 4000 strips where the file holds one.
    tifffile reads the one strip and fills the other 3999 with zeros, a silently wrong image, and with a height in
    the millions it spends minutes scheduling the strips one by one; the reader refuses it in one line."""
    import struct

    import tifffile

    from ici_cli.errors import InputError
    from ici_cli.io.images import read_tiff

    path = tmp_path / "small.tif"
    tifffile.imwrite(path, np.full((20, 16), 7, np.uint8), rowsperstrip=20)  # uncompressed, one strip
    data = bytearray(path.read_bytes())
    with tifffile.TiffFile(path) as tif:
        tags = tif.pages[0].tags
        patches = {tags["ImageLength"].valueoffset: 4000, tags["RowsPerStrip"].valueoffset: 1}
        formats = {tags["ImageLength"].valueoffset: tags["ImageLength"].dtype,
                   tags["RowsPerStrip"].valueoffset: tags["RowsPerStrip"].dtype}
    for offset, value in patches.items():
        fmt = "<H" if formats[offset] == 3 else "<I"
        data[offset:offset + struct.calcsize(fmt)] = struct.pack(fmt, value)
    corrupt = tmp_path / "corrupt.tif"
    corrupt.write_bytes(bytes(data))
    with tifffile.TiffFile(corrupt) as tif:  # what tifffile alone makes of it: the shape it declares, zero-filled
        assert tif.pages[0].shape == (4000, 16)
    with pytest.raises(InputError, match="declares 4000 strips of pixels but holds 1") as info:
        read_tiff(corrupt)
    assert str(info.value).startswith(str(corrupt)) and "\n" not in str(info.value)
