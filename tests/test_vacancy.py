"""``ici vacancy`` (Wah 2014): prism membership, ray evidence, the five-point upgrade, the probability model,
the default sample against its true occupancy, and bad spaces files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli
from ici_cli.vacancy import OccupancyModel, count_points, decide, fit_model, make_prism, parse_spaces

SQUARE = {"id": "S", "permit": "student", "corners": [[0, 0, 0], [10, 0, 0], [10, 20, 0], [0, 20, 0]], "height_mm": 5}


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def _inside(points, prism, clearance=0.0):
    counts = count_points(np.array(points, float), np.array([5.0, 10.0, 100.0]), [prism], clearance=clearance)
    return int(counts.inside[0])


def test_prism_membership_inside_on_a_face_and_just_outside():
    prism = make_prism(SQUARE)
    assert _inside([[5, 10, 2]], prism) == 1
    assert _inside([[10, 10, 2], [5, 20, 5], [0, 0, 0]], prism) == 3  # faces, the top, a floor corner count
    assert _inside([[10.001, 10, 2], [5, -0.001, 2], [5, 10, 5.001], [5, 10, -0.001]], prism) == 0
    # the clearance lifts the floor: ground points and noise do not count
    assert _inside([[5, 10, 0.5], [5, 10, 1.5]], prism, clearance=1.0) == 1


def test_prism_on_tilted_ground():
    tilt = np.deg2rad(10)
    corners = [[0, 0, 0], [10, 0, 0], [10, 20 * np.cos(tilt), 20 * np.sin(tilt)], [0, 20 * np.cos(tilt), 20 * np.sin(tilt)]]
    prism = make_prism({**SQUARE, "corners": corners})
    up = np.array([0, -np.sin(tilt), np.cos(tilt)])
    assert np.allclose(prism.up, up)
    on_slope = np.array([5, 15 * np.cos(tilt), 15 * np.sin(tilt)])
    assert _inside([on_slope + 3 * up], prism) == 1
    assert _inside([on_slope + 5.01 * up, on_slope - 0.01 * up], prism) == 0
    # a point straight above a footprint point but outside the tilted prism's walls
    assert _inside([np.array([5, 20 * np.cos(tilt) - 0.2, 20 * np.sin(tilt) + 4.9])], prism) == 0


def test_rays_through_and_in_front_of_a_prism():
    prism = make_prism(SQUARE)
    camera = np.array([5.0, -50.0, 30.0])
    behind = [[5, 25, 0]]  # the ray crosses the prism and ends on the ground behind it
    in_front = [[5, -10, 8]]  # stops before the prism (an occluder), its line continues into the prism
    counts = count_points(np.array(behind + in_front, float), camera, [prism], clearance=0.5)
    assert (counts.inside[0], counts.through[0], counts.in_front[0]) == (0, 1, 1)


def test_probability_is_monotone_and_unknown_needs_evidence():
    model = OccupancyModel()
    p = model.probability(np.linspace(0, 1, 101))
    assert np.all(np.diff(p) > 0) and p[0] < 0.05 and p[-1] > 0.95
    from ici_cli.vacancy import RayCounts

    prisms = [make_prism({**SQUARE, "id": i}) for i in ("a", "b", "c")]
    counts = RayCounts(np.array([500, 0, 5]), np.array([500, 900, 3]), np.array([0, 100, 0]))
    assert [d.status for d in decide(prisms, counts, model)] == ["occupied", "vacant", "unknown"]


def test_fit_learns_a_separating_threshold():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(0, 0.05, 40), rng.uniform(0.3, 0.7, 40)])
    y = np.concatenate([np.zeros(40), np.ones(40)])
    model = fit_model(x, y)
    assert 0.05 < model.threshold < 0.3 and model.slope > 0
    with pytest.raises(ValueError, match="both classes"):
        fit_model(x[:40], y[:40])


def test_five_point_upgrade_on_synthetic_cameras():
    # Hartley & Zisserman §10.4: five points in general position fix the projective ambiguity exactly
    import cv2

    from ici_cli.vacancy.reconstruct import SparseMatches, euclidean_upgrade, uncalibrated_points

    rng = np.random.default_rng(0)
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.02, -0.1, 0.01]))[0]
    P1 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = K @ np.hstack([R, [[-100.0], [2.0], [5.0]]])
    X = rng.uniform([-300, -200, 800], [300, 200, 1500], (200, 3))

    def project(P):
        h = np.hstack([X, np.ones((len(X), 1))]) @ P.T
        return h[:, :2] / h[:, 2:]

    x1, x2 = project(P1), project(P2)
    F, _ = cv2.findFundamentalMat(x1, x2, cv2.FM_8POINT)
    points, centre = uncalibrated_points(SparseMatches(x1, x2, F), x1[:5], x2[:5], X[:5])
    assert np.max(np.linalg.norm(points - X, axis=1) / np.linalg.norm(X, axis=1)) < 1e-5
    assert np.linalg.norm(centre) < 1e-2  # the left camera sits at the origin of this frame
    coplanar = X[:5].copy()
    coplanar[:4, 2] = 1000.0
    with pytest.raises(ValueError, match="coplanar"):
        euclidean_upgrade(np.hstack([X[:5], np.ones((5, 1))]), coplanar)


@pytest.mark.parametrize("change, message", [
    (lambda s: s["spaces"][0].update(corners=[[0, 0, 0], [30, 60, 0], [30, 0, 0], [0, 60, 0]]), "intersects itself"),
    (lambda s: s["spaces"][0].update(height_mm=-5), "height must be a positive number"),
    (lambda s: s.update(frame="moon"), "unknown frame 'moon'"),
    (lambda s: s["spaces"][1].update(id=s["spaces"][0]["id"]), "duplicate space ids: A1"),
    (lambda s: s["spaces"][0].update(corners=[[0, 0, 0], [1, 1, 0]]), "four finite"),
    (lambda s: s.update(units="m"), "units 'm'"),  # corners in metres would make every prism 1000× too small
])
def test_bad_spaces_files_are_refused_in_one_line(tmp_path, change, message):
    from conftest import REPO

    S = REPO / "sample_data" / "parking"
    spaces = json.loads((S / "spaces.json").read_text())
    change(spaces)
    (tmp_path / "spaces.json").write_text(json.dumps(spaces))
    result = run("vacancy", "--spaces", tmp_path / "spaces.json", "--pair", S / "left.png", S / "right.png",
                 "--calib", S / "calibration.json", "-o", tmp_path / "out")
    assert result.exit_code == 2, result.output
    assert message in result.output and "spaces.json" in result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_empty_cloud_is_an_error(tmp_path):
    from conftest import REPO

    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                        "property float y\nproperty float z\nend_header\n")
    S = REPO / "sample_data" / "parking"
    result = run("vacancy", "--spaces", S / "spaces.json", "--cloud", tmp_path / "empty.ply", "--calib",
                 S / "calibration.json", "-o", tmp_path / "out")
    assert result.exit_code == 2 and "empty.ply" in result.output and "no points" in result.output
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory):
    from conftest import REPO

    S = REPO / "sample_data" / "parking"
    out = tmp_path_factory.mktemp("vacancy") / "dense"
    result = run("--json", "vacancy", "--spaces", S / "spaces.json", "--pair", S / "left.png", S / "right.png",
                 "--calib", S / "calibration.json", "-o", out)
    assert result.exit_code == 0, result.output
    return S, out, json.loads(result.output)


def test_default_sample_dense_is_all_correct(sample_run):
    # 100 % correct statuses on the default sample; truth from the simulator (ground_truth/occupancy.json)
    S, out, summary = sample_run
    truth = json.loads((S / "ground_truth" / "occupancy.json").read_text())["status"]
    assert summary["results"]["status"] == truth
    doc = json.loads((out / "vacancy.json").read_text())
    free = {p: sum(1 for i, s in truth.items() if s == "vacant" and i[0] == ("A" if p == "faculty" else "B"))
            for p in ("faculty", "student")}
    assert {p: t["vacant"] for p, t in doc["totals"].items()} == free
    assert (out / "overlay.png").is_file() and (out / "vacancy.csv").read_text().count("\n") == len(truth) + 1


def test_fit_writes_a_model_later_runs_use(sample_run, tmp_path):
    S, out, _ = sample_run
    result = run("vacancy", "fit", "--labelled", out, S / "ground_truth" / "occupancy.json", "-o", tmp_path / "m.json")
    assert result.exit_code == 0, result.output
    from ici_cli.io.spaces import read_model

    model = read_model(tmp_path / "m.json")
    doc = json.loads((out / "vacancy.json").read_text())
    truth = json.loads((S / "ground_truth" / "occupancy.json").read_text())["status"]
    p = model.probability(np.array([s["normalised"] for s in doc["spaces"]]))
    assert [("occupied" if v >= 0.5 else "vacant") for v in p] == [truth[s["id"]] for s in doc["spaces"]]


def test_spaces_of_the_sample_parse():
    from conftest import REPO

    frame, prisms = parse_spaces(json.loads((REPO / "sample_data" / "parking" / "spaces.json").read_text()))
    assert frame == "ground" and len(prisms) == 16 and np.allclose(prisms[0].up, [0, 0, 1])


def test_uncalibrated_rig_with_known_lenses_is_within_five_percent():
    # median relative 3-D error ≤ 5 % with five well-spread GT points; GT = the ray-cast depth of the
    # sample's scene (rebuilt from its seed) at the matched left pixels
    from conftest import REPO

    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.images import read_image
    from ici_cli.io.spaces import read_control_points
    from ici_cli.simulate.parking import ParkingParameters, lot_layout, parking_scene
    from ici_cli.simulate.render import render_pinhole
    from ici_cli.vacancy import reconstruct

    S = REPO / "sample_data" / "parking"
    calibration = read_calibration(S / "calibration.json")
    left_cam, right_cam = calibration.cameras["left"], calibration.cameras["right"]
    ground = calibration.rigs["parking"].frames["ground"]
    p = ParkingParameters()
    scene, _, _ = parking_scene(p, lot_layout(p), np.random.default_rng(p.seed))
    _, depth = render_pinhole(scene, left_cam, ground, samples=1, with_depth=True)
    matches = reconstruct.harris_matches(read_image(S / "left.png"), read_image(S / "right.png"))
    pixel = np.round(matches.left).astype(int)
    z = depth[pixel[:, 1], pixel[:, 0]]
    rays = left_cam.unproject(matches.left)
    truth = ground.inverse().apply(rays / rays[:, 2:3] * z[:, None])
    camera = ground.inverse().apply(np.zeros((1, 3)))[0]
    u = reconstruct.undistorted_pixels
    lens = reconstruct.SparseMatches(u(left_cam, matches.left), u(right_cam, matches.right), None)
    lens.F = reconstruct.fundamental_matrix(lens.left, lens.right)
    pl, pr, xyz = read_control_points(S / "ground_truth" / "control_points.json", "left", "right")
    points, _ = reconstruct.uncalibrated_points(lens, u(left_cam, pl), u(right_cam, pr), xyz)
    ok = np.isfinite(z)
    error = np.linalg.norm(points - truth, axis=1)[ok] / np.linalg.norm(truth - camera, axis=1)[ok]
    assert np.median(error) < 0.05
    calibrated = ground.inverse().apply(reconstruct.calibrated_points(matches, left_cam, right_cam,
                                                                      calibration.rigs["parking"].poses["right"]))
    assert np.median(np.linalg.norm(calibrated - truth, axis=1)[ok] / np.linalg.norm(truth - camera, axis=1)[ok]) < 0.01


def test_spaces_in_the_camera_frame_use_the_fitted_ground(tmp_path, sample_run):
    # the same lot with its spaces given in the reference camera frame: "up" comes from RANSAC on the cloud
    from ici_cli.io.calibration import read_calibration

    S, _, _ = sample_run
    ground = read_calibration(S / "calibration.json").rigs["parking"].frames["ground"]
    spaces = json.loads((S / "spaces.json").read_text())
    spaces["frame"] = "camera"
    for space in spaces["spaces"]:
        space["corners"] = ground.apply(np.array(space["corners"])).tolist()
    (tmp_path / "spaces.json").write_text(json.dumps(spaces))
    result = run("--json", "vacancy", "--spaces", tmp_path / "spaces.json", "--pair", S / "left.png", S / "right.png",
                 "--calib", S / "calibration.json", "-o", tmp_path / "out")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)["results"]
    assert summary["status"] == json.loads((S / "ground_truth" / "occupancy.json").read_text())["status"]
    normal = np.array(summary["ground_plane"][:3]) / np.linalg.norm(summary["ground_plane"][:3])
    assert abs(abs(normal @ ground.R[:, 2]) - 1) < 1e-3  # the fitted plane is the true ground (z of the frame)


def test_unknown_lenses_are_warned_about(tmp_path):
    """sparse-uncalibrated without --calib uses raw pixels (lens distortion not modelled): on the parking sample
    that misjudged 2 of the 8 faculty spaces when measured, so the user is told on stderr; with the lenses known, not."""
    import subprocess
    import sys

    from conftest import REPO

    sample = REPO / "sample_data" / "parking"
    common = ["--spaces", sample / "spaces.json", "--pair", sample / "left.png", sample / "right.png",
              "--reconstruction", "sparse-uncalibrated", "--control-points",
              sample / "ground_truth" / "control_points.json"]
    raw = subprocess.run([sys.executable, "-m", "ici_cli", "vacancy", *map(str, common), "-o", str(tmp_path / "raw")], capture_output=True,
                         text=True)
    assert raw.returncode == 0, raw.stderr
    assert "lenses are unknown" in raw.stderr and "left.png" in raw.stderr
    known = subprocess.run([sys.executable, "-m", "ici_cli", "vacancy", *map(str, common), "--calib", str(sample / "calibration.json"), "-o",
                            str(tmp_path / "known")], capture_output=True, text=True)
    assert known.returncode == 0, known.stderr
    assert "lenses are unknown" not in known.stderr
