"""Point clouds from disparity: Z = f·B/d on a simulated rig, and the file round trip through Open3D."""

from __future__ import annotations

import numpy as np
import pytest

from ici_cli.pointcloud import pinhole_points, read_point_cloud, write_point_cloud


def _rectification(transposed=False):
    import cv2

    from ici_cli.rig import Rectification

    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    baseline = 100.0
    t = np.array([0.0, -baseline, 0.0]) if transposed else np.array([-baseline, 0.0, 0.0])
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), (640, 480), np.eye(3),
                                                t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    return Rectification(R1, R2, P1, P2, Q, (640, 480), transposed), P1[0, 0], baseline


@pytest.mark.parametrize("transposed", [False, True])
def test_depth_is_f_b_over_d(transposed):
    rect, f, baseline = _rectification(transposed)
    rng = np.random.default_rng(0)
    disparity = rng.uniform(10, 60, (480, 640)).astype(np.float32)
    disparity[5, 7] = np.nan
    disparity[6, 7] = -1.0
    matched = disparity.T.copy() if transposed else disparity  # a vertical pair is matched transposed
    points = pinhole_points(matched, rect)
    assert points.shape == (480, 640, 3)
    assert np.isnan(points[5, 7]).all() and np.isnan(points[6, 7]).all()
    ok = np.isfinite(disparity) & (disparity > 0)
    assert np.allclose(points[..., 2][ok], f * baseline / disparity[ok], rtol=1e-9)  # Z = f·B/d


def test_simulated_rig_points_match_the_rendered_depth(small_stereo):
    # the simulator's ideal rectified pair: depth rendered by ray casting, disparity = f·B/Z from it
    import cv2

    from ici_cli.rig import Rectification

    g = "ground_truth/rectified/"
    truth = small_stereo.maps[g + "disparity.tif"]
    scene = small_stereo.documents[g.split("/")[0] + "/scene.json"]
    K = np.array(scene["rectified"]["K"])
    B = scene["rectified"]["baseline_mm"]
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), (320, 240), np.eye(3),
                                                np.array([[-B], [0.0], [0.0]]), flags=cv2.CALIB_ZERO_DISPARITY,
                                                alpha=0)
    points = pinhole_points(truth, Rectification(R1, R2, P1, P2, Q, (320, 240)))
    depth = K[0, 0] * B / truth
    ok = np.isfinite(truth)
    assert np.max(np.abs(points[..., 2][ok] / depth[ok] - 1)) < 1e-6


@pytest.mark.parametrize("suffix, ascii", [("ply", False), ("ply", True), ("pcd", False)])
def test_file_round_trip(tmp_path, suffix, ascii):
    rng = np.random.default_rng(1)
    points = rng.uniform(-100, 100, (1000, 3))
    points[::10] = np.nan
    colours = rng.uniform(0, 1, (1000, 3))
    path = tmp_path / f"cloud.{suffix}"
    written = write_point_cloud(path, points, colours, ascii=ascii)
    back = read_point_cloud(path)
    assert written == 900 and back.shape == (900, 3)
    assert np.allclose(back.min(axis=0), np.nanmin(points, axis=0), atol=1e-3)
    assert np.allclose(back.max(axis=0), np.nanmax(points, axis=0), atol=1e-3)


def test_empty_cloud_and_bad_file(tmp_path):
    with pytest.raises(ValueError, match="no valid point"):
        write_point_cloud(tmp_path / "x.ply", np.full((5, 3), np.nan))
    (tmp_path / "bad.ply").write_text("not a ply")
    with pytest.raises(ValueError, match="no points"):
        read_point_cloud(tmp_path / "bad.ply")


def test_matched_points_are_within_half_a_percent_of_the_rendered_depth():
    # points within 0.5 % of the GT depth where the disparity is right; the sample's ideal rectified
    # pair, matched as `make demo` does; GT depth = f·B/d_GT from the ray-cast depth (ground_truth/scene.json)
    import cv2
    import json

    from conftest import REPO

    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map
    from ici_cli.match import MatchParameters, match_pair
    from ici_cli.rig import Rectification

    g = REPO / "sample_data" / "stereo" / "ground_truth"
    left, right = read_image(g / "rectified" / "left.png"), read_image(g / "rectified" / "right.png")
    truth = read_map(g / "rectified" / "disparity.tif")
    nonocc = read_image(g / "rectified" / "nonocc.png", grayscale=True) > 0
    scene = json.loads((g / "scene.json").read_text())["rectified"]
    K, B = np.array(scene["K"]), scene["baseline_mm"]
    size = (left.shape[1], left.shape[0])
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), size, np.eye(3),
                                                np.array([[-B], [0.0], [0.0]]), flags=cv2.CALIB_ZERO_DISPARITY,
                                                alpha=0)
    disparity = match_pair(left, right, MatchParameters(min_disparity=16, max_disparity=71)).disparity
    points = pinhole_points(disparity, Rectification(R1, R2, P1, P2, Q, size))
    relative = np.abs(points[..., 2] / (K[0, 0] * B / truth) - 1)
    right_disparity = nonocc & (np.abs(disparity - truth) <= 0.5)
    assert right_disparity.mean() > 0.9
    assert np.median(relative[right_disparity]) < 0.005
    assert np.mean(relative[right_disparity] < 0.005) > 0.85  # measured 0.90 (docs/benchmarks.md)
