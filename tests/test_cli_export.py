"""``ici export-pointcloud``: both modes through the command line, and one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli
from ici_cli.io.calibration import write_calibration
from ici_cli.io.maps import read_map, write_map
from ici_cli.pointcloud import read_point_cloud


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def _match_dir(folder, disparity, confidence=None):
    folder.mkdir()
    write_map(folder / "disparity.tif", disparity)
    write_map(folder / "confidence.tif", np.ones_like(disparity) if confidence is None else confidence)
    return folder


@pytest.fixture()
def rectified_rig(tmp_path):
    import cv2

    from ici_cli.cameras import PinholeCamera
    from ici_cli.rig import Calibration, Pose, Rectification, Rig, StereoPair

    K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), (320, 240), np.eye(3),
                                                np.array([[-80.0], [0], [0]]), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    cams = {"left": PinholeCamera(K, np.zeros(5), (320, 240)), "right": PinholeCamera(K, np.zeros(5), (320, 240))}
    rig = Rig("left", {"left": Pose.identity(), "right": Pose(np.eye(3), [-80.0, 0, 0])},
              {"main": StereoPair("left", "right", Rectification(R1, R2, P1, P2, Q, (320, 240)))})
    write_calibration(tmp_path / "calib.json", Calibration(cams, {"rig": rig}, {}, {}))
    return tmp_path / "calib.json", P1[0, 0]


def test_pinhole_export(tmp_path, rectified_rig):
    calib, f = rectified_rig
    disparity = np.random.default_rng(0).uniform(8, 40, (240, 320)).astype(np.float32)
    disparity[:10] = np.nan
    confidence = np.ones_like(disparity)
    confidence[10:20] = 0.1
    match = _match_dir(tmp_path / "m", disparity, confidence)
    result = run("--json", "export-pointcloud", match, "--calib", calib, "--min-confidence", 0.5, "-o", tmp_path / "out")
    assert result.exit_code == 0, result.output
    depth = read_map(tmp_path / "out" / "depth.tif")
    ok = np.isfinite(depth)
    assert ok.sum() == 220 * 320  # NaN rows and low-confidence rows dropped
    assert np.allclose(depth[ok], (f * 80.0 / disparity)[ok], rtol=1e-5)  # Z = f·B/d
    assert read_point_cloud(tmp_path / "out" / "points.ply").shape == (220 * 320, 3)  # same count read back
    assert json.loads(result.output)["results"]["points"] == 220 * 320


def test_a_pixel_without_confidence_counts_as_confidence_0(tmp_path, rectified_rig):
    """A NaN in confidence.tif is a confidence of 0: its point is kept at the default threshold (0) and dropped
    by any positive --min-confidence."""
    calib, _ = rectified_rig
    disparity = np.full((240, 320), 20.0, np.float32)
    confidence = np.ones_like(disparity)
    confidence[:30] = np.nan
    match = _match_dir(tmp_path / "m", disparity, confidence)
    counts = {}
    for threshold in (0.0, 0.01):
        result = run("--json", "export-pointcloud", match, "--calib", calib, "--min-confidence", threshold, "-o",
                     tmp_path / f"out{threshold}")
        assert result.exit_code == 0, result.output
        counts[threshold] = json.loads(result.output)["results"]["points"]
    assert counts == {0.0: 240 * 320, 0.01: 210 * 320}


def test_the_pixels_a_match_filled_are_left_out_unless_asked_for(tmp_path, rectified_rig):
    """`ici match` fills its invalid pixels (valid.tif 0) from their neighbours: a guess, not a measurement, so the
    point cloud and depth map leave them out by default and keep them with --keep-filled."""

    calib, f = rectified_rig
    disparity = np.full((240, 320), 20.0, np.float32)
    match = _match_dir(tmp_path / "m", disparity)
    valid = np.full(disparity.shape, 255, np.uint8)
    valid[:, :40] = 0  # an occlusion the match filled
    write_map(match / "valid.tif", valid)
    counts = {}
    for flags in ([], ["--keep-filled"]):
        out = tmp_path / ("kept" if flags else "measured")
        result = run("--json", "export-pointcloud", match, "--calib", calib, *flags, "-o", out)
        assert result.exit_code == 0, result.output
        counts[bool(flags)] = json.loads(result.output)["results"]["points"]
        depth = read_map(out / "depth.tif")
        assert np.isfinite(depth[:, :40]).all() == bool(flags) and np.isfinite(depth[:, 40:]).all()
    assert counts == {False: 240 * 280, True: 240 * 320}


def _rectified_sample(tmp_path):
    """A small simulated line-scan capture rectified into tmp_path/r: (its folder, the stack's triggers and width)."""
    from ici_cli.io.atomic import OutputFolder
    from ici_cli.io.sample import write_sample
    from ici_cli.simulate import simulate

    sample = simulate("ici", width=64, rows=5, intrinsics_boards=0, transport_positions=())
    with OutputFolder(tmp_path / "ici") as out:
        write_sample(out, sample)
    folder = tmp_path / "ici"
    assert run("rectify", folder / "capture.tif", "--calib", folder / "calibration.json", "-o", tmp_path / "r").exit_code == 0
    return folder, json.loads((tmp_path / "r" / "manifest.json").read_text())["results"]


def test_line_scan_export(tmp_path):
    folder, stack_shape = _rectified_sample(tmp_path)
    disparity = np.zeros((stack_shape["triggers"], stack_shape["width"]), np.float32)  # everything on the stage
    match = _match_dir(tmp_path / "m", disparity)
    result = run("--json", "export-pointcloud", match, "--calib", folder / "calibration.json", "--stack",
                 tmp_path / "r" / "rectified.tif", "--format", "pcd", "-o", tmp_path / "out")
    assert result.exit_code == 0, result.output
    heights = read_map(tmp_path / "out" / "height_map.tif")
    assert np.nanmax(np.abs(heights)) < 1e-6
    assert (tmp_path / "out" / "all_in_focus.png").is_file()
    assert read_point_cloud(tmp_path / "out" / "points.pcd").shape[0] == disparity.size


def test_a_line_scan_cloud_written_in_chunks_is_the_one_in_one_piece(tmp_path, monkeypatch):
    """A long capture's binary PLY is written a chunk of triggers at a time (its points are never one array): the
    same file byte for byte as Open3D's one piece would hold the same points (here: the points read back), with
    colours, holes and dropped low-confidence points, whatever the chunk (7 triggers)."""
    import ici_cli.heights as heights

    folder, shape = _rectified_sample(tmp_path)
    rng = np.random.default_rng(4)
    disparity = rng.uniform(0, 1, (shape["triggers"], shape["width"])).astype(np.float32)
    disparity[rng.random(disparity.shape) < 0.1] = np.nan
    confidence = rng.random(disparity.shape).astype(np.float32)
    match = _match_dir(tmp_path / "m", disparity, confidence)
    common = ["export-pointcloud", match, "--calib", folder / "calibration.json", "--stack", tmp_path / "r" / "rectified.tif",
              "--min-confidence", 0.2]
    whole = run("--json", *common, "-o", tmp_path / "whole")
    monkeypatch.setattr(heights, "CHUNK_POINTS", 7 * shape["width"])
    chunked = run("--json", *common, "-o", tmp_path / "chunked")
    ascii_ = run("--json", *common, "--ascii", "-o", tmp_path / "ascii")  # Open3D's writer, in one piece
    assert whole.exit_code == chunked.exit_code == ascii_.exit_code == 0, whole.output + chunked.output + ascii_.output
    assert (tmp_path / "whole" / "points.ply").read_bytes() == (tmp_path / "chunked" / "points.ply").read_bytes()
    assert (tmp_path / "whole" / "height_map.tif").read_bytes() == (tmp_path / "chunked" / "height_map.tif").read_bytes()
    kept = np.isfinite(disparity) & (confidence >= 0.2)
    results = [json.loads(r.output)["results"] for r in (whole, chunked, ascii_)]
    assert results[0]["points"] == results[1]["points"] == results[2]["points"] == int(kept.sum())
    assert results[0]["bounds_mm"] == results[1]["bounds_mm"] == results[2]["bounds_mm"]
    np.testing.assert_allclose(read_point_cloud(tmp_path / "chunked" / "points.ply"),
                               read_point_cloud(tmp_path / "ascii" / "points.ply"), atol=1e-3)


def test_errors(tmp_path, rectified_rig):
    calib, _ = rectified_rig
    (tmp_path / "empty").mkdir()
    result = run("export-pointcloud", tmp_path / "empty", "--calib", calib, "-o", tmp_path / "o1")
    assert result.exit_code == 2 and "has no disparity.tif" in result.output
    match = _match_dir(tmp_path / "m", np.ones((100, 100), np.float32))
    result = run("export-pointcloud", match, "--calib", calib, "-o", tmp_path / "o2")
    assert result.exit_code == 2 and "rectified at 320x240" in result.output
    match = _match_dir(tmp_path / "m2", np.full((240, 320), np.nan, np.float32))
    result = run("export-pointcloud", match, "--calib", calib, "-o", tmp_path / "o3")
    assert result.exit_code == 1 and "no valid point" in result.output
    assert not any((tmp_path / n).exists() for n in ("o1", "o2", "o3"))


def test_points_in_a_rig_frame(tmp_path, rectified_rig):
    from ici_cli.io.calibration import read_calibration
    from ici_cli.rig import Calibration, Pose, Rig

    calib, f = rectified_rig
    c = read_calibration(calib)
    rig = c.rigs["rig"]
    # a ground frame 1000 mm in front of the camera: X_reference = R·X_ground + t
    ground = Pose(np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), [0, 0, 1000.0])
    write_calibration(tmp_path / "g.json", Calibration(c.cameras, {"rig": Rig(rig.reference, rig.poses, rig.pairs,
                                                                                {"ground": ground})}, {}, {}))
    disparity = np.full((240, 320), f * 80.0 / 1000.0, np.float32)  # a wall 1000 mm away
    match = _match_dir(tmp_path / "m", disparity)
    assert run("export-pointcloud", match, "--calib", tmp_path / "g.json", "--frame", "ground", "--format", "pcd",
               "-o", tmp_path / "out").exit_code == 0
    points = read_point_cloud(tmp_path / "out" / "points.pcd")
    assert np.allclose(points[:, 1], 0.0, atol=1e-6)  # the wall is the ground frame's y = 0 plane
    assert np.allclose(read_map(tmp_path / "out" / "depth.tif"), 1000.0, rtol=1e-6)  # depth stays camera Z
    result = run("export-pointcloud", match, "--calib", tmp_path / "g.json", "--frame", "sky", "-o", tmp_path / "o2")
    assert result.exit_code == 2 and "no frame 'sky'" in result.output and not (tmp_path / "o2").exists()


def _invoke(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result


def test_an_ideal_parallel_rig_exports_without_rectifying(tmp_path):
    """The orthogonal sample is a parallel rig without distortion (its calibration holds no rectification): the
    fused map and the vertical pair alone export depths that agree with the simulator's true depth of the
    reference view (ground_truth/depth_reference.tif): median relative error measured 0.16 % / 0.21 %."""
    from conftest import REPO

    sample = REPO / "sample_data" / "orthogonal"
    _invoke("match", sample / "reference.png", sample / "right.png", "--min-disparity", 8, "--max-disparity", 43,
            "-o", tmp_path / "h")
    _invoke("match", sample / "reference.png", sample / "bottom.png", "--vertical", "--min-disparity", 8,
            "--max-disparity", 43, "-o", tmp_path / "v")
    _invoke("fuse", tmp_path / "h", tmp_path / "v", "--calib", sample / "calibration.json", "-o", tmp_path / "f")
    truth = read_map(sample / "ground_truth" / "depth_reference.tif")
    for folder, pair in (("f", "horizontal"), ("v", "vertical")):
        _invoke("export-pointcloud", tmp_path / folder, "--calib", sample / "calibration.json", "--pair", pair,
                "--keep-filled", "-o", tmp_path / f"p{folder}")
        depth = read_map(tmp_path / f"p{folder}" / "depth.tif")
        known = np.isfinite(depth) & np.isfinite(truth) & (truth > 0)
        relative = np.abs(depth[known] - truth[known]) / truth[known]
        assert known.mean() > 0.9
        assert np.median(relative) < 0.005, pair
        # by default only what the match (or a fused pair) measured: its valid.tif
        _invoke("export-pointcloud", tmp_path / folder, "--calib", sample / "calibration.json", "--pair", pair,
                "-o", tmp_path / f"m{folder}")
        measured = read_map(tmp_path / folder / "valid.tif") > 0
        assert np.array_equal(np.isfinite(read_map(tmp_path / f"m{folder}" / "depth.tif")), measured)
        assert 0.7 < measured.mean() < 1.0, folder


def test_a_rig_that_needs_rectifying_is_not_taken_as_parallel():
    from ici_cli.cameras import PinholeCamera
    from ici_cli.rig import Calibration, Pose, Rig, StereoPair

    K = np.array([[500.0, 0, 255.5], [0, 500.0, 191.5], [0, 0, 1]])
    turned = np.array([[np.cos(0.01), 0, np.sin(0.01)], [0, 1, 0], [-np.sin(0.01), 0, np.cos(0.01)]])
    for distortion, rotation in ((np.zeros(5), np.eye(3)), (np.array([0.1, 0, 0, 0, 0]), np.eye(3)),
                                 (np.zeros(5), turned)):
        cameras = {"a": PinholeCamera(K, np.zeros(5), (512, 384)), "b": PinholeCamera(K, distortion, (512, 384))}
        rig = Rig("a", {"a": Pose(np.eye(3), np.zeros(3)), "b": Pose(rotation, np.array([-120.0, 0, 0]))},
                  {"p": StereoPair("a", "b")})
        found = Calibration(cameras, {"r": rig}).pair_rectification("r", "p")
        ideal = distortion[0] == 0 and rotation is not turned
        assert (found is not None) == ideal
        if ideal:  # Z = f·B / d: 500 px · 120 mm / 20 px = 3000 mm
            point = found.Q @ np.array([255.5, 191.5, 20.0, 1.0])
            assert point[2] / point[3] == pytest.approx(3000.0)
