"""Calibration and rectification: OpenCV's stereo set against Bouguet's published figures, ChArUco
detection, simulated rigs against the truth they were rendered with, foreign formats, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.calibrate.boards import CharucoBoard, Chessboard
from ici_cli.cli.main import cli
from ici_cli.io.calibration import read_calibration
from ici_cli.io.images import read_image, write_image
from tests.conftest import shared_dataset


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.fixture(scope="module")
def chessboard_calibration(tmp_path_factory):
    folder = shared_dataset("opencv_stereo_chessboard")
    out = tmp_path_factory.mktemp("cb")
    result = run("--json", "calibrate", "stereo", "--camera", f"left={folder}/left*.jpg", "--camera",
                 f"right={folder}/right*.jpg", "--inner-corners", "9x6", "--square-mm", 30, "-o", out / "calib.json")
    assert result.exit_code == 0, result.output
    return folder, out, json.loads(result.output)["report"]


@pytest.mark.shared_data
def test_opencv_stereo_set_matches_bouguet(chessboard_calibration):
    folder, out, report = chessboard_calibration
    pair = report["pairs"]["main"]
    assert pair["frames"] == 13 and not pair["rejected"]  # all 13 pairs used
    assert pair["rms_px"] <= 0.45  # OpenCV gets 0.448 with fixed intrinsics
    # Bouguet's published T = (−99.80198, 1.12443, 0.05041) mm (PROVENANCE.md): |T| = 99.808
    assert abs(pair["baseline_mm"] - 99.808) / 99.808 < 0.005


@pytest.mark.shared_data
def test_rectified_rows_agree(chessboard_calibration):
    folder, out, _ = chessboard_calibration
    result = run("rectify", "--calib", out / "calib.json", "--camera", f"left={folder}/left*.jpg", "--camera",
                 f"right={folder}/right*.jpg", "-o", out / "rect")
    assert result.exit_code == 0, result.output
    board = Chessboard((9, 6), 30.0)
    dy = []
    for left in sorted((out / "rect" / "main" / "left").glob("*.png")):
        a = board.detect(read_image(left))
        b = board.detect(read_image(out / "rect" / "main" / "right" / left.name.replace("left", "right")))
        assert a is not None and b is not None
        dy.append(a.pixels[:, 1] - b.pixels[:, 1])
    assert np.sqrt(np.mean(np.concatenate(dy) ** 2)) <= 0.3  # the target
    rect = read_calibration(out / "rect" / "calibration.json").rigs["rig"].pairs["main"].rectification
    assert rect is not None and not rect.transposed


@pytest.mark.shared_data
def test_charuco_detection():
    # PROVENANCE.md: 5×7 squares → 24 inner ChArUco corners; the occluded view loses some
    folder = shared_dataset("opencv_contrib_charuco")
    board = CharucoBoard((5, 7), 40.0, 20.0, "DICT_6X6_250")
    for name in ("img_00.jpg", "img_01.jpg", "img_02.jpg", "img_03.jpg"):
        detection = board.detect(read_image(folder / name))
        assert detection is not None and detection.ids.tolist() == list(range(24))
        # ids are right when the board points explain the pixels through one homography
        import cv2

        H, _ = cv2.findHomography(detection.points[:, :2], detection.pixels)
        mapped = cv2.perspectiveTransform(detection.points[None, :, :2], H)[0]
        assert np.max(np.linalg.norm(mapped - detection.pixels, axis=1)) < 3.0
    occluded = board.detect(read_image(folder / "chocclusion_original.jpg"))
    assert occluded is not None and 4 <= occluded.ids.size < 24


def test_simulated_stereo_rig(tmp_path):
    from ici_cli.simulate import simulate

    sample = simulate("stereo", boards=12)
    for name, image in sample.images.items():
        if name.startswith("calibration_images/"):
            write_image(tmp_path / name.split("/")[-1], image)
    result = run("--json", "calibrate", "stereo", "--camera", f"left={tmp_path}/left_*.png", "--camera",
                 f"right={tmp_path}/right_*.png", "--square-mm", 30, "-o", tmp_path / "calib.json")
    assert result.exit_code == 0, result.output
    ours = read_calibration(tmp_path / "calib.json")
    true = sample.calibration
    for cam in ("left", "right"):
        K, T = ours.cameras[cam].K, true.cameras[cam].K
        assert np.all(np.abs(K[[0, 1], [0, 1]] / T[[0, 1], [0, 1]] - 1) < 0.002)  # focal within 0.2 %
        assert np.all(np.abs(K[:2, 2] - T[:2, 2]) / np.array(true.cameras[cam].image_size) < 0.002)
    baseline = ours.rigs["rig"].baseline_mm("main")
    assert abs(baseline / true.rigs["stereo"].baseline_mm("main") - 1) < 0.001  # baseline within 0.1 %


def test_a_chessboard_listed_from_its_opposite_corner_in_one_camera_is_kept():
    # a chessboard has no up: OpenCV may list one camera's corners from the opposite corner of the board. The
    # pair calibration tries such a frame with that order reversed instead of dropping it; the truth is the
    # stereo sample's baseline (sample_data/stereo/calibration.json, 100 mm)
    from ici_cli.calibrate.boards import Detection
    from ici_cli.calibrate.pinhole import calibrate_camera, calibrate_pair
    from tests.conftest import REPO

    images = REPO / "sample_data" / "stereo" / "calibration_images"
    board = Chessboard((9, 6), 30.0)
    found = {cam: {p.stem.split("_")[1]: board.detect(read_image(p)) for p in sorted(images.glob(f"{cam}_*.png"))}
             for cam in ("left", "right")}
    found = {cam: {k: d for k, d in views.items() if d is not None} for cam, views in found.items()}
    left, right = (calibrate_camera(found[cam]).camera for cam in ("left", "right"))
    plain, rejected, _, _ = calibrate_pair(found["left"], found["right"], left, right)
    assert not rejected
    frame = plain.frames[len(plain.frames) // 2]
    turned = dict(found["right"])
    d = turned[frame]
    turned[frame] = Detection(d.pixels[::-1].copy(), d.points, d.ids, d.image_size)
    result, rejected, _, _ = calibrate_pair(found["left"], turned, left, right)
    assert frame in result.frames and not rejected
    assert result.baseline_mm == pytest.approx(plain.baseline_mm, rel=1e-9)
    true = read_calibration(REPO / "sample_data" / "stereo" / "calibration.json").rigs["stereo"].baseline_mm("main")
    assert abs(result.baseline_mm / true - 1) < 0.001


def _model_error_px(estimated, true_camera, board_points, poses):
    """Reprojection error of the estimated model on noise-free corners of the true views (poses refit)."""
    import cv2

    errors = []
    for pose in poses:
        pixels = true_camera.project(pose.apply(board_points))
        ok, rvec, tvec = cv2.solvePnP(board_points, pixels, estimated.K, estimated.distortion)
        projected, _ = cv2.projectPoints(board_points, rvec, tvec, estimated.K, estimated.distortion)
        errors.append(np.linalg.norm(projected.reshape(-1, 2) - pixels, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))


def _calibrate_simulated_ici(tmp_path, **parameters):
    from ici_cli.io.sample import write_sample
    from ici_cli.io.atomic import OutputFolder
    from ici_cli.simulate import simulate

    sample = simulate("ici", width=64, rows=5, **parameters)
    with OutputFolder(tmp_path / "ici") as out:
        write_sample(out, sample)
    folder = tmp_path / "ici"
    result = run("--json", "calibrate", "ici", "--intrinsics", f"{folder}/calibration_images/intrinsics/*.png",
                 "--transport", folder / "calibration_images/transport/positions.json", "--square-mm", 8,
                 "--capture", folder / "capture.tif", "-o", tmp_path / "calib.json")
    assert result.exit_code == 0, result.output
    return sample, read_calibration(tmp_path / "calib.json").line_scan_cameras["ici"], folder


_LINE_SCAN_CASES: dict = {}


def _line_scan_case(tmp_path_factory, skew, t3):
    """Simulate and calibrate once per configuration (each takes ~15 s)."""
    if (skew, t3) not in _LINE_SCAN_CASES:
        _LINE_SCAN_CASES[(skew, t3)] = _calibrate_simulated_ici(tmp_path_factory.mktemp("ici"), skew_deg=skew, t3=t3)
    return _LINE_SCAN_CASES[(skew, t3)]


SWEEP = [(0.0, 0.0), (2.0, 0.02), (5.0, 0.05)]  # skews 0° to 5°, t3 up to 0.05


@pytest.mark.slow
@pytest.mark.parametrize("skew, t3", SWEEP)
def test_simulated_line_scan_intrinsics_step_and_rectification(tmp_path_factory, skew, t3):
    from ici_cli.rectify.linescan import plan, rectified_position
    from ici_cli.rig import Pose
    from ici_cli.simulate.boards import Checkerboard
    from ici_cli.cameras import stage_frame

    sample, ours, _ = _line_scan_case(tmp_path_factory, skew, t3)
    true = sample.calibration.line_scan_cameras["ici"]
    K, T = ours.camera.K, true.camera.K
    assert np.all(np.abs(K[[0, 1], [0, 1]] / T[[0, 1], [0, 1]] - 1) < 0.002)  # focal within 0.2 %
    assert np.all(np.abs(K[:2, 2] - T[:2, 2]) / np.array(true.camera.image_size) < 0.002)
    poses = [Pose(np.array(p["R"]), np.array(p["t"])) for p in sample.documents["ground_truth/objects.json"]
             ["board_poses_intrinsics"]]
    assert _model_error_px(ours.camera, true.camera, Checkerboard((9, 6), 8.0).corners(), poses) < 0.05
    assert abs(ours.step_mm / true.step_mm - 1) < 0.001  # step within 0.1 %
    # after rectification with the estimated calibration, a stage point has one u' and one trigger in
    # every view: push true stage points through the true model, then through our rectification
    basis, origin = stage_frame(true)
    rng = np.random.default_rng(0)
    points = origin + np.stack([rng.uniform(-3, 3, 200), rng.uniform(-30, 10, 200), np.zeros(200)], 1) @ basis
    triggers, columns = true.track(points)
    for calibrated in (True, False):
        rect = plan(ours, calibrated=calibrated)
        positions = [rectified_position(rect, i, triggers[i], columns[i]) for i in range(true.n_views)]
        k = np.array([q[0] for q in positions])
        u = np.array([q[1] for q in positions])
        u_rms = np.sqrt(np.mean((u - u.mean(axis=0)) ** 2))
        k_rms = np.sqrt(np.mean((k - k.mean(axis=0)) ** 2))
        if calibrated:
            assert u_rms < 0.05 and k_rms < 0.1  # same u' in every view to 0.05 px RMS
        elif skew >= 2.0:
            assert u_rms > 1.0  # without the correction the views drift apart (reported in the benchmark)


def _transport_error_deg(tmp_path_factory, skew, t3):
    sample, ours, _ = _line_scan_case(tmp_path_factory, skew, t3)
    true = sample.calibration.line_scan_cameras["ici"]
    return float(np.degrees(np.arccos(np.clip(ours.transport_direction @ true.transport_direction, -1, 1))))


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="the target is 0.01°: met on these three rigs (0.005°, 0.009°, 0.003°) and "
                                        "on 8 of 9 over 3 seeds (0.001–0.010°), not on 3 of the benchmark's 5 rigs "
                                        "(0.011–0.014°; within 0.007° with the true intrinsics), docs/benchmarks.md")
@pytest.mark.parametrize("skew, t3", SWEEP)
def test_simulated_transport_direction_target(tmp_path_factory, skew, t3):
    assert _transport_error_deg(tmp_path_factory, skew, t3) < 0.01  # the target


@pytest.mark.slow
@pytest.mark.parametrize("skew, t3", SWEEP)
def test_simulated_transport_direction_regression_guard(tmp_path_factory, skew, t3):
    # not the target (above): a guard at what the method reaches today, so that it cannot get worse
    assert _transport_error_deg(tmp_path_factory, skew, t3) < 0.05


def test_degenerate_transport_positions(tmp_path):
    sample, _, folder = _calibrate_simulated_ici(tmp_path, intrinsics_boards=6, transport_positions=(0, 80, 160))
    positions = folder / "calibration_images/transport/positions.json"
    base = ["calibrate", "ici", "--intrinsics", f"{folder}/calibration_images/intrinsics/*.png", "--square-mm", 8,
            "--capture", folder / "capture.tif", "-o", tmp_path / "bad.json"]
    for document, message in (
        ({"positions": {"stage_00.png": 0, "stage_01.png": 0, "stage_02.png": 0}}, "same trigger count"),
        ({"positions": {"stage_00.png": 0, "stage_01.png": 80}}, "at least 3"),
        ({"positions": {"stage_00.png": 0, "stage_01.png": 80, "missing.png": 160}}, "missing.png"),
        ({"positions": {"stage_00.png": 0, "stage_01.png": 500, "stage_02.png": 160}}, "not on a line"),
    ):
        positions.write_text(json.dumps(document))
        result = run(*base, "--transport", positions)
        assert result.exit_code in (1, 2), result.output
        assert message in result.output and "Traceback" not in result.output
        assert not (tmp_path / "bad.json").exists()


def test_no_board_anywhere(tmp_path):
    for cam in ("left", "right"):
        for i in range(3):
            write_image(tmp_path / f"{cam}{i}.png", np.full((120, 160), 128, np.uint8))
    result = run("calibrate", "stereo", "--camera", f"left={tmp_path}/left*.png", "--camera",
                 f"right={tmp_path}/right*.png", "-o", tmp_path / "c.json")
    assert result.exit_code == 1 and "found in no image" in result.output
    assert not (tmp_path / "c.json").exists()


def test_mixed_sizes_and_unreadable_images(tmp_path):
    write_image(tmp_path / "left1.png", np.zeros((120, 160), np.uint8))
    write_image(tmp_path / "left2.png", np.zeros((100, 160), np.uint8))
    write_image(tmp_path / "right1.png", np.zeros((120, 160), np.uint8))
    result = run("calibrate", "stereo", "--camera", f"left={tmp_path}/left*.png", "--camera",
                 f"right={tmp_path}/right*.png", "-o", tmp_path / "c.json")
    assert result.exit_code == 2 and "left2.png: image is 160x100" in result.output
    (tmp_path / "left2.png").write_text("not a png")
    result = run("calibrate", "stereo", "--camera", f"left={tmp_path}/left*.png", "--camera",
                 f"right={tmp_path}/right*.png", "-o", tmp_path / "c.json")
    assert result.exit_code == 2 and "left2.png: not a readable image" in result.output
    assert not (tmp_path / "c.json").exists()


@pytest.mark.parametrize("fmt, suffix", [("opencv", "yml"), ("opencv", "xml"), ("middlebury", "txt"), ("kitti", "txt")])
def test_foreign_format_round_trip(tmp_path, fmt, suffix):
    from ici_cli.cameras import PinholeCamera
    from ici_cli.io.calibration import write_calibration
    from ici_cli.rig import Calibration, Pose, Rig, StereoPair

    K = np.array([[700.0, 0, 320.5], [0, 700.0, 240.25], [0, 0, 1]])
    distortion = np.zeros(5) if fmt != "opencv" else np.array([-0.1, 0.02, 0.001, -0.0005, 0.0])
    cams = {"a": PinholeCamera(K, distortion, (640, 480)), "b": PinholeCamera(K, distortion, (640, 480))}
    R = np.eye(3) if fmt != "opencv" else __import__("cv2").Rodrigues(np.array([0.01, -0.02, 0.003]))[0]
    rig = Rig("a", {"a": Pose.identity(), "b": Pose(R, [-120.0, 0.0, 0.0])}, {"main": StereoPair("a", "b")})
    write_calibration(tmp_path / "c.json", Calibration(cams, {"rig": rig}, {}, {}))
    out = tmp_path / f"exported.{suffix}"
    extra = ["--ndisp", 64] if fmt == "middlebury" else []  # Middlebury's calib.txt needs the disparity bound
    assert run("calibrate", "export", tmp_path / "c.json", "--format", fmt, *extra, "-o", out).exit_code == 0
    result = run("calibrate", "import", out, "--format", fmt, "--image-size", "640,480", "-o", tmp_path / "back.json")
    assert result.exit_code == 0, result.output
    back = read_calibration(tmp_path / "back.json")
    first, second = list(back.cameras)
    assert np.allclose(back.cameras[first].K, K) and np.allclose(back.cameras[second].distortion[:5], distortion)
    assert back.rigs["rig"].baseline_mm(next(iter(back.rigs["rig"].pairs))) == pytest.approx(120.0)
    assert np.allclose(back.rigs["rig"].poses[second].R, R, atol=1e-9)


def test_orthogonal_rig_calibration_and_transposed_vertical_pair(tmp_path):
    # ici simulate orthogonal: reference, right (+x) and bottom (+y) cameras 120 mm apart (the truth)
    from ici_cli.io.maps import read_map
    from ici_cli.match import MatchParameters, match_pair
    from tests.conftest import REPO

    sample = REPO / "sample_data" / "orthogonal"
    images = sample / "calibration_images"
    result = run("--json", "calibrate", "rig", "--camera", f"reference={images}/reference_*.png", "--camera",
                 f"right={images}/right_*.png", "--camera", f"bottom={images}/bottom_*.png", "--square-mm", 40,
                 "-o", tmp_path / "rig.json")
    assert result.exit_code == 0, result.output
    pairs = json.loads(result.output)["report"]["pairs"]
    assert set(pairs) == {"horizontal", "vertical"}
    for pair in pairs.values():
        assert abs(pair["baseline_mm"] / 120.0 - 1) < 0.001  # baseline within 0.1 %
    result = run("rectify", "--calib", tmp_path / "rig.json", "--camera", f"reference={sample}/reference.png",
                 "--camera", f"right={sample}/right.png", "--camera", f"bottom={sample}/bottom.png",
                 "-o", tmp_path / "rect")
    assert result.exit_code == 0, result.output
    rig = read_calibration(tmp_path / "rect" / "calibration.json").rigs["rig"]
    assert not rig.pairs["horizontal"].rectification.transposed
    assert rig.pairs["vertical"].rectification.transposed
    reference = read_image(tmp_path / "rect/vertical/reference/reference.png")
    bottom = read_image(tmp_path / "rect/vertical/bottom/bottom.png")
    assert reference.shape == (512, 384)  # stored transposed: the vertical baseline runs along x now
    disparity = match_pair(reference, bottom, MatchParameters(min_disparity=8, max_disparity=43)).disparity
    truth = read_map(sample / "ground_truth/disparity_vertical.tif").T  # GT in the reference orientation
    nonocc = (read_image(sample / "ground_truth/nonocc_vertical.png") > 0).T
    textured = ~((read_image(sample / "ground_truth/vertical_structures.png") > 0).T)
    region = nonocc & textured
    region[:, :48] = False
    # the rig is ideal, so its rectification is close to the identity and the GT still applies
    assert np.mean(np.abs(disparity - truth)[region] > 1.0) < 0.15


def _narrow_field_detections(seed=0, noise_px=0.1):
    """Board corners seen by a narrow-field lens (f = 4000 px on a 1280 × 1200 sensor, strong k2: the rig of a
    user's line-scan camera whose calibration fitted k3 = 19 for a true 0), as detections with 0.1 px noise."""
    from ici_cli.calibrate.boards import Detection
    from ici_cli.cameras import PinholeCamera, project
    from ici_cli.simulate.boards import Checkerboard, board_poses

    true = PinholeCamera(np.array([[4000.0, 0, 641.0], [0, 4000.0, 598.0], [0, 0, 1]]),
                         np.array([-0.25, 0.4, 0.0, 0.0, 0.0]), (1280, 1200))
    board = Checkerboard((9, 6), 4.0)
    rng = np.random.default_rng(seed)
    detections = {}
    for i, pose in enumerate(board_poses(rng, board, count=40, distance_mm=(380.0, 460.0),
                                         look_at=np.array([0.0, 0.0, 1.0]), tilt_deg=35.0, spread_mm=70.0)):
        points = board.corners()
        pixels = project(true, points @ pose.R.T + pose.t)
        if np.all(np.isfinite(pixels)) and np.all((pixels >= 0) & (pixels < [1280, 1200])):
            detections[f"view {i}"] = Detection(pixels + rng.normal(0, noise_px, pixels.shape), points,
                                                np.arange(len(points)), (1280, 1200))
    return true, detections


def test_a_narrow_field_fits_only_the_terms_its_views_determine():
    from ici_cli.calibrate.pinhole import calibrate_camera, radial_is_monotone
    from ici_cli.cameras import project

    true, detections = _narrow_field_detections()
    assert len(detections) >= 8
    result = calibrate_camera(detections)
    # r⁶ varies by 1e-4 over this field: k3 is not determined by the views, so it is not fitted (the fullest
    # model fits k3 = −1.3 … −35 on these views, the user's calibration 19)
    assert "k3" not in result.distortion_model
    assert result.camera.distortion[4] == 0.0
    assert radial_is_monotone(result.camera, result.coverage.sensor_radius)
    assert 0 < result.coverage.field_radius <= result.coverage.sensor_radius
    assert result.coverage.covers_rows([300.0, 900.0]) and not result.coverage.covers_rows([0.0, 1199.5])


def test_a_radial_model_that_folds_back_is_recognised():
    from ici_cli.calibrate.pinhole import radial_is_monotone
    from ici_cli.cameras import PinholeCamera

    K = np.array([[1000.0, 0, 640], [0, 1000.0, 480], [0, 0, 1]])
    # r(1 + k1 r²) with k1 = −1 turns back at r = 1/√3 ≈ 0.58
    folding = PinholeCamera(K, np.array([-1.0, 0, 0, 0, 0]), (1280, 960))
    assert radial_is_monotone(folding, 0.5) and not radial_is_monotone(folding, 0.8)


@pytest.fixture(scope="module")
def rectified_stereo(tmp_path_factory):
    """The stereo sample's true calibration (lenses with distortion, a rotated pair) rectified by `ici rectify`."""
    from tests.conftest import REPO

    sample = REPO / "sample_data" / "stereo"
    work = tmp_path_factory.mktemp("foreign")
    result = run("rectify", "--calib", sample / "calibration.json", "--camera", f"left={sample}/left.png", "--camera",
                 f"right={sample}/right.png", "-o", work / "rect")
    assert result.exit_code == 0, result.output
    return work, work / "rect" / "calibration.json"


def _point_seen_by(rect, X):
    """Pixel (x, y) of a point X (reference camera frame, mm) in the rectified reference view, and its disparity."""
    Xr = rect.R1 @ X
    left = rect.P1 @ np.append(Xr, 1.0)
    right = rect.P2 @ np.append(Xr, 1.0)
    return left[:2] / left[2], left[0] / left[2] - right[0] / right[2]


def test_middlebury_export_is_read_back_by_middleburys_formula(rectified_stereo):
    """calib.txt as Middlebury's own code reads it (key=value; Z = baseline · f / (d + doffs), mm) gives the depth of
    a point that the rectified pair sees, within 1e-6; the unrectified calibration is refused in one line."""
    from tests.conftest import REPO

    work, calib = rectified_stereo
    rect = next(iter(read_calibration(calib).rigs.values())).pairs["main"].rectification
    out = work / "calib.txt"
    assert run("calibrate", "export", calib, "--format", "middlebury", "--ndisp", 128, "-o", out).exit_code == 0
    values = dict(line.split("=", 1) for line in out.read_text().splitlines())
    cam0 = np.array([[float(v) for v in row.split()] for row in values["cam0"].strip("[]").split(";")])
    f, baseline, doffs = cam0[0, 0], float(values["baseline"]), float(values["doffs"])
    assert (int(values["width"]), int(values["height"])) == tuple(rect.image_size) and values["ndisp"] == "128"
    X = np.array([35.0, -20.0, 1800.0])  # mm, in front of both cameras
    _, d = _point_seen_by(rect, X)
    assert baseline * f / (d + doffs) == pytest.approx((rect.R1 @ X)[2], rel=1e-6)
    raw = run("calibrate", "export", REPO / "sample_data" / "stereo" / "calibration.json", "--format", "middlebury",
              "--ndisp", 128, "-o", work / "raw.txt")
    assert raw.exit_code == 2 and "not rectified" in raw.output and raw.output.strip().count("\n") == 0
    assert not (work / "raw.txt").exists()
    no_ndisp = run("calibrate", "export", calib, "--format", "middlebury", "-o", work / "n.txt")
    assert no_ndisp.exit_code == 2 and "--ndisp" in no_ndisp.output


def test_kitti_export_is_in_metres_and_read_back_as_kitti_reads_it(rectified_stereo):
    """KITTI's convention: P_rect in metres, baseline = −P1[0, 3] / P1[0, 0], Z = f · baseline / d; our import
    converts back to mm and keeps the pair rectified."""
    work, calib = rectified_stereo
    rect = next(iter(read_calibration(calib).rigs.values())).pairs["main"].rectification
    out = work / "calib_cam_to_cam.txt"
    assert run("calibrate", "export", calib, "--format", "kitti", "-o", out).exit_code == 0
    P = {line.split(":")[0]: np.array([float(v) for v in line.split(":")[1].split()]).reshape(3, 4)
         for line in out.read_text().splitlines()}
    baseline_m = -P["P1"][0, 3] / P["P1"][0, 0]
    assert baseline_m == pytest.approx(abs(rect.P2[0, 3] / rect.P2[0, 0]) / 1000.0, rel=1e-9)
    X = np.array([-40.0, 15.0, 2500.0])
    _, d = _point_seen_by(rect, X)
    assert P["P0"][0, 0] * baseline_m / d == pytest.approx((rect.R1 @ X)[2] / 1000.0, rel=1e-6)
    missing = run("calibrate", "import", out, "--format", "kitti", "-o", work / "k.json")
    assert missing.exit_code == 2 and "--image-size" in missing.output
    size = ",".join(map(str, rect.image_size))
    assert run("calibrate", "import", out, "--format", "kitti", "--image-size", size, "-o", work / "k.json").exit_code == 0
    back = read_calibration(work / "k.json")
    pair = back.rigs["rig"].pairs["cam0-cam1"]
    assert back.rigs["rig"].baseline_mm("cam0-cam1") == pytest.approx(baseline_m * 1000.0, rel=1e-9)
    assert pair.rectification is not None  # KITTI's cameras are rectified: its disparities export as points
    xy, d = _point_seen_by(rect, X)
    point = pair.rectification.Q @ np.array([xy[0], xy[1], d, 1.0])
    assert point[2] / point[3] == pytest.approx((rect.R1 @ X)[2], rel=1e-6)


def test_kitti_import_offers_the_colour_pair(tmp_path):
    # a KITTI stereo 2015 calib_cam_to_cam-style file: P0/P1 grey, P2/P3 colour (values of the format, metres)
    text = ("P0: 7.215377e+02 0 6.095593e+02 0 0 7.215377e+02 1.728540e+02 0 0 0 1 0\n"
            "P1: 7.215377e+02 0 6.095593e+02 -3.875744e+02 0 7.215377e+02 1.728540e+02 0 0 0 1 0\n"
            "P2: 7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 2.163791e-01 0 0 1 2.745884e-03\n"
            "P3: 7.215377e+02 0 6.095593e+02 -3.395242e+02 0 7.215377e+02 1.728540e+02 2.199936e+00 0 0 1 "
            "2.729905e-03\n")
    (tmp_path / "calib.txt").write_text(text)
    result = run("calibrate", "import", tmp_path / "calib.txt", "--format", "kitti", "--image-size", "1242,375", "-o",
                 tmp_path / "k.json")
    assert result.exit_code == 0, result.output
    rig = read_calibration(tmp_path / "k.json").rigs["rig"]
    assert set(rig.pairs) == {"cam0-cam1", "cam2-cam3"}
    assert rig.baseline_mm("cam0-cam1") == pytest.approx(537.15, abs=0.01)  # 387.5744 / 721.5377 m
    assert rig.baseline_mm("cam2-cam3") == pytest.approx(532.72, abs=0.05)


def _transport_views(seed, noise_px=0.05):
    """A line-scan camera's calibration views with known truth: 12 board poses for the intrinsics and a board
    lying on the stage, seen after 0 … 160 triggers of 0.125 mm along t; corners with Gaussian noise."""
    from ici_cli.calibrate.boards import Detection
    from ici_cli.calibrate.linescan import _rotation
    from ici_cli.cameras import PinholeCamera, project
    from ici_cli.simulate.boards import Checkerboard, board_poses

    true = PinholeCamera(np.array([[2000.0, 0, 642.3], [0, 2000.0, 510.4], [0, 0, 1]]),
                         np.array([-0.08, 0.05, 0.0, 0.0, 0.0]), (1280, 1024))
    board = Checkerboard((9, 6), 8.0)
    rng = np.random.default_rng(seed)
    points = board.corners()

    def seen(camera_points):
        pixels = project(true, camera_points)
        assert np.all((pixels >= 0) & (pixels < [1280, 1024]))
        return Detection(pixels + rng.normal(0, noise_px, pixels.shape), points, np.arange(len(points)), (1280, 1024))

    views = {f"pose {i}": seen(points @ p.R.T + p.t) for i, p in enumerate(
        board_poses(rng, board, count=12, distance_mm=(230.0, 270.0), look_at=np.array([0.0, 0.0, 1.0]),
                    tilt_deg=35.0, spread_mm=15.0))}
    t = np.array([0.0349, 0.9991, 0.0201]) / np.linalg.norm([0.0349, 0.9991, 0.0201])
    R = _rotation(np.array([0.02, -0.01, 0.015]))
    origin = np.array([-32.0, -30.0, 250.0])
    triggers = {f"stage {k}.png": k for k in (0, 40, 80, 120, 160)}
    stage = {n: seen(points @ R.T + origin + k * 0.125 * t) for n, k in triggers.items()}
    return t, views, stage, triggers


def test_the_transport_uncertainty_is_the_spread_of_its_errors():
    """The calibration's 1σ of the transport direction (a joint model of the intrinsics, every board pose and the
    stage line) against the truth: over 16 noise draws its RMS error is the predicted σ, within the ±35 % that
    16 draws of a 2-D error allow (measured: 0.034° against 0.036°)."""
    from ici_cli.calibrate.linescan import calibrate_transport, transport_uncertainty
    from ici_cli.calibrate.pinhole import calibrate_camera

    errors, sigmas, fixed = [], [], []
    for seed in range(16):
        t, views, stage, triggers = _transport_views(seed)
        intrinsics = calibrate_camera(views | stage)
        transport = calibrate_transport(intrinsics.camera, stage, triggers)
        u = transport_uncertainty(intrinsics, views, stage, triggers, transport)
        errors.append(np.degrees(np.arccos(np.clip(transport.transport_direction @ t, -1, 1))))
        sigmas.append(u.direction_deg)
        assert u.principal_point_px[0] > 0 and u.focal_percent > 0
    rms, sigma = float(np.sqrt(np.mean(np.square(errors)))), float(np.mean(sigmas))
    assert 0.65 < rms / sigma < 1.35, (rms, sigma)
