"""Simulator ground truth is consistent with what it renders."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ici_cli.groundtruth import warp_error


def _smooth(disparity: np.ndarray) -> np.ndarray:
    """Pixels away from depth discontinuities: a pixel blends both sides of an edge there."""
    import cv2

    d = np.nan_to_num(disparity, nan=-1e3)
    jump = np.zeros(d.shape, bool)
    jump[:, 1:] |= np.abs(np.diff(d, axis=1)) > 0.5
    jump[1:, :] |= np.abs(np.diff(d, axis=0)) > 0.5
    jump = cv2.dilate(jump.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    return ~jump & np.isfinite(disparity)


def _assert_reproduces(reference, other, disparity, nonocc, *, vertical=False):
    mask = nonocc & _smooth(disparity)
    error = warp_error(reference, other, disparity, mask, vertical=vertical)
    assert error.pixels > 0.5 * mask.size
    # noise is N(0, 1) grey level per image: |difference| has median 0.95 and 95th percentile 2.8;
    # interpolating the warped view adds a little
    assert error.median_abs < 1.5
    assert error.p95_abs < 5.0


def test_stereo_rectified_gt_reproduces_the_left_view(small_stereo):
    g = "ground_truth/rectified/"
    _assert_reproduces(small_stereo.images[g + "left.png"], small_stereo.images[g + "right.png"],
                       small_stereo.maps[g + "disparity.tif"], small_stereo.images[g + "nonocc.png"] > 0)


def test_orthogonal_gt_reproduces_the_reference_in_both_pairs(small_orthogonal):
    s = small_orthogonal
    d = s.maps["ground_truth/disparity_horizontal.tif"]
    _assert_reproduces(s.images["reference.png"], s.images["right.png"], d,
                       s.images["ground_truth/nonocc_horizontal.png"] > 0)
    _assert_reproduces(s.images["reference.png"], s.images["bottom.png"], s.maps["ground_truth/disparity_vertical.tif"],
                       s.images["ground_truth/nonocc_vertical.png"] > 0, vertical=True)


def test_wrong_disparity_is_detected(small_stereo):
    # the check above can fail: GT off by one pixel no longer reproduces the view
    g = "ground_truth/rectified/"
    d = small_stereo.maps[g + "disparity.tif"]
    error = warp_error(small_stereo.images[g + "left.png"], small_stereo.images[g + "right.png"], d + 1.0,
                       (small_stereo.images[g + "nonocc.png"] > 0) & _smooth(d))
    assert error.median_abs > 3.0


def test_orthogonal_structure_masks_are_thin_structures(small_orthogonal):
    h = small_orthogonal.images["ground_truth/horizontal_structures.png"] > 0
    v = small_orthogonal.images["ground_truth/vertical_structures.png"] > 0
    assert h.any() and v.any() and not (h & v).any()
    # power lines cross the whole image along a row; fence posts run down columns, each a few px wide
    assert h.mean(axis=1).max() > 0.9 and h.mean(axis=0).max() < 0.3
    assert v.mean(axis=0).max() > 0.3 and v.mean(axis=1).max() < 0.5


@pytest.fixture(scope="module")
def small_ici():
    from ici_cli.simulate.ici import IciParameters, build_scene, line_scan_camera, render_line_scan

    p = IciParameters(width=64, rows=5, intrinsics_boards=0, transport_positions=(), skew_deg=4.0, t3=0.04)
    cam = line_scan_camera(p)
    scene, objects, b_range, n_triggers = build_scene(p, cam)
    _, hits = render_line_scan(scene, cam, n_triggers, samples=1, keep_hits=True)
    return p, cam, hits, n_triggers


def test_ici_rendered_track_follows_the_camera_model(small_ici):
    # the rendered track of a stage point follows the model's prediction to 0.01 px.
    # The renderer casts rays through the inverted distortion; the model projects forward and solves
    # for the trigger: independent paths that must agree on where every rendered point is recorded.
    p, cam, hits, n_triggers = small_ici
    rng = np.random.default_rng(0)
    for view, view_hits in enumerate(hits):
        index = rng.choice(np.flatnonzero(view_hits.hit), 400, replace=False)
        triggers, columns = cam.track(view_hits.points[index].astype(np.float64))
        k_rendered, column_rendered = np.divmod(index, cam.width)
        assert np.max(np.abs(triggers[view] - k_rendered)) < 0.01
        assert np.max(np.abs(columns[view] - column_rendered)) < 0.01


def test_ici_height_map_gt_matches_rendered_heights(small_ici):
    from ici_cli.simulate import simulate
    from ici_cli.cameras import stage_frame

    p, cam, hits, _ = small_ici
    sample = simulate("ici", width=64, rows=5, intrinsics_boards=0, transport_positions=(), skew_deg=4.0, t3=0.04)
    heights = sample.maps["ground_truth/height_map.tif"]
    grid = sample.documents["ground_truth/objects.json"]["height_map_grid"]
    basis, origin = stage_frame(cam)
    points = hits[2].points[hits[2].hit].astype(np.float64)
    ab = (points - origin) @ basis[:2].T
    rendered = cam.stage_plane.height_mm(points)
    col = np.round((ab[:, 0] - grid["a0_mm"]) / grid["spacing_mm"]).astype(int)
    row = np.round((ab[:, 1] - grid["b0_mm"]) / grid["spacing_mm"]).astype(int)
    inside = (row >= 1) & (row < heights.shape[0] - 1) & (col >= 1) & (col < heights.shape[1] - 1)
    row, col, rendered = row[inside], col[inside], rendered[inside]
    # only where the 3×3 neighbourhood of the map is one surface (edges are ambiguous at the grid's size)
    stack = np.stack([heights[row + dr, col + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)])
    flat = np.ptp(stack, axis=0) == 0
    assert flat.sum() > 1000
    assert (rendered[flat] > 0.1).sum() > 100  # objects, not only the stage, are checked
    assert np.max(np.abs(rendered[flat] - heights[row[flat], col[flat]])) < 1e-3


def test_ici_capture_shape_and_calibration():
    from ici_cli.simulate import simulate

    sample = simulate("ici", width=48, rows=13, intrinsics_boards=0, transport_positions=())
    capture = sample.captures["capture.tif"]
    cam = sample.calibration.line_scan_cameras["ici"]
    assert capture.images.shape[0] == 13 and capture.images.shape[2] == 48
    assert capture.sensor_rows == cam.sensor_rows
    assert abs(np.linalg.norm(cam.transport_direction) - 1) < 1e-12
    assert abs(cam.transport_direction @ cam.stage_plane.normal) < 1e-12  # the stage contains t


@pytest.fixture(scope="module")
def small_parking():
    from ici_cli.simulate import simulate

    return simulate("parking", width=480, height=270, focal_px=600.0)


def test_parking_control_points_project_and_are_not_coplanar(small_parking):
    doc = small_parking.documents["ground_truth/control_points.json"]
    points = np.array([c["ground_mm"] for c in doc["points"]])
    assert len(points) == 5
    for quad in itertools.combinations(range(5), 4):
        a, b, c, d = points[list(quad)]
        volume = abs(np.linalg.det(np.stack([b - a, c - a, d - a]))) / 6
        assert volume > 100.0  # mm³: well away from coplanar
    rig = small_parking.calibration.rigs["parking"]
    ground = rig.frames["ground"]
    for c in doc["points"]:
        left = small_parking.calibration.cameras["left"].project(ground.apply(np.array([c["ground_mm"]])))
        assert np.allclose(left[0], c["pixels"]["left"])


def test_parking_occupancy_matches_the_scene():
    from ici_cli.simulate.parking import ParkingParameters, lot_layout, parking_scene

    p = ParkingParameters(seed=3)
    spaces = lot_layout(p)
    scene, occupancy, _ = parking_scene(p, spaces, np.random.default_rng(p.seed))
    for space in spaces:
        corners = np.array(space["corners"])
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        xx, yy = np.meshgrid(np.linspace(lo[0] + 3, hi[0] - 3, 8), np.linspace(lo[1] + 3, hi[1] - 3, 12))
        origins = np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, 200.0)])
        hits = scene.cast(origins, np.tile([0.0, 0.0, -1.0], (xx.size, 1)))
        tallest = float(np.max(200.0 - hits.t))
        assert (tallest > 5.0) == (occupancy[space["id"]] == "occupied"), space["id"]
