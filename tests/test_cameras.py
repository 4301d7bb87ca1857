"""Camera models against OpenCV and against themselves (round trips)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ici_cli.cameras import MultiLineScanCamera, PinholeCamera, Plane, distort_normalized, undistort_normalized

K = np.array([[812.5, 0.0, 330.2], [0.0, 809.1, 241.7], [0.0, 0.0, 1.0]])
DISTORTIONS = {
    "radial5": np.array([-0.28, 0.09, 0.0012, -0.0007, 0.02]),
    "rational8": np.array([0.1, -0.05, 0.001, 0.002, 0.01, 0.05, -0.02, 0.01]),
    "thin_prism12": np.array([-0.2, 0.05, 0.0, 0.001, 0.0, 0.0, 0.0, 0.0, 0.002, -0.001, 0.001, 0.0005]),
}


@pytest.mark.parametrize("name", DISTORTIONS)
def test_project_matches_opencv(name):
    # reference: cv2.projectPoints implements the same (OpenCV) distortion model
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-400, 400, 500), rng.uniform(-300, 300, 500), rng.uniform(500, 2000, 500)])
    camera = PinholeCamera(K, DISTORTIONS[name], (640, 480))
    ours = camera.project(points)
    theirs, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, DISTORTIONS[name])
    assert np.max(np.abs(ours - theirs.reshape(-1, 2))) < 1e-6


@pytest.mark.parametrize("name", DISTORTIONS)
def test_distortion_inverse_round_trip(name):
    rng = np.random.default_rng(2)
    ideal = rng.uniform(-0.45, 0.45, (2000, 2))
    distorted = distort_normalized(ideal, DISTORTIONS[name])
    recovered = undistort_normalized(distorted, DISTORTIONS[name])
    # 1e-10 in normalized units is 1e-7 px at f = 800 px
    assert np.nanmax(np.abs(recovered - ideal)) < 1e-10
    assert not np.isnan(recovered).any()


def test_unproject_then_project_is_identity():
    camera = PinholeCamera(K, DISTORTIONS["radial5"], (640, 480))
    vv, uu = np.mgrid[0:480:7, 0:640:7]
    pixels = np.column_stack([uu.ravel(), vv.ravel()]).astype(float)
    rays = camera.unproject(pixels)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    assert np.max(np.abs(camera.project(rays * 1234.5) - pixels)) < 1e-7


def test_unproject_agrees_with_opencv_undistort():
    camera = PinholeCamera(K, DISTORTIONS["radial5"], (640, 480))
    pixels = np.array([[10.0, 12.0], [320.0, 240.0], [630.0, 470.0], [100.0, 400.0]])
    ours = camera.unproject(pixels)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    # OpenCV 5 folded undistortPointsIter into undistortPoints (criteria argument)
    theirs = cv2.undistortPoints(pixels.reshape(-1, 1, 2), K, DISTORTIONS["radial5"], None, None, None, criteria)
    assert np.max(np.abs(ours[:, :2] / ours[:, 2:] - theirs.reshape(-1, 2))) < 1e-8


def test_points_behind_the_camera_project_to_nan():
    camera = PinholeCamera(K, np.zeros(5), (640, 480))
    assert np.isnan(camera.project(np.array([[0.0, 0.0, -5.0]]))).all()


def test_camera_rejects_bad_intrinsics():
    with pytest.raises(ValueError, match="K"):
        PinholeCamera(np.eye(2), np.zeros(5), (10, 10))
    with pytest.raises(ValueError, match="distortion"):
        PinholeCamera(K, np.zeros(3), (10, 10))


def _line_scan(skew_deg=3.0, t3=0.03, distortion=DISTORTIONS["radial5"]) -> MultiLineScanCamera:
    skew = np.radians(skew_deg)
    t = np.array([np.sin(skew), np.cos(skew), t3])
    camera = PinholeCamera(np.array([[2000.0, 0, 640.0], [0, 2000.0, 512.0], [0, 0, 1]]), distortion * 0.3, (1280, 1024))
    return MultiLineScanCamera(camera, (112.0, 312.0, 512.0, 712.0, 912.0), t / np.linalg.norm(t), 0.125,
                               column_offset=400, width=480)


def test_track_lands_on_each_sensor_row():
    cam = _line_scan()
    rng = np.random.default_rng(3)
    points = np.column_stack([rng.uniform(-20, 20, 300), rng.uniform(-120, -60, 300), rng.uniform(240, 260, 300)])
    triggers, columns = cam.track(points)
    for view, row in enumerate(cam.sensor_rows):
        pixels = cam.image_of(points, triggers[view])
        assert np.max(np.abs(pixels[:, 1] - row)) < 1e-6
        assert np.max(np.abs(pixels[:, 0] - cam.column_offset - columns[view])) < 1e-9


def test_ideal_rig_time_disparity_grows_with_depth():
    # the ideal multi-line-scan geometry (docs/geometry.md): Δk = (v_i − v_j)·Z/(f·s) for t = (0, 1, 0) and no distortion
    cam = _line_scan(skew_deg=0.0, t3=0.0, distortion=np.zeros(5))
    points = np.array([[0.0, -100.0, 100.0], [0.0, -100.0, 250.0]])
    triggers, columns = cam.track(points)
    delta = triggers[1] - triggers[0]
    expected = (312.0 - 112.0) * points[:, 2] / (2000.0 * 0.125)
    assert np.allclose(delta, expected, atol=1e-9)
    assert np.allclose(columns, columns[0], atol=1e-9)  # u is constant along the track


def test_line_scan_validation():
    cam = _line_scan()
    with pytest.raises(ValueError, match="unit vector"):
        MultiLineScanCamera(cam.camera, cam.sensor_rows, np.array([0.0, 2.0, 0.0]), 0.1)
    with pytest.raises(ValueError, match="step_mm"):
        MultiLineScanCamera(cam.camera, cam.sensor_rows, cam.transport_direction, -1.0)
    with pytest.raises(ValueError, match="unit vector"):
        Plane(np.array([0.0, 0.0, 2.0]), 100.0)
