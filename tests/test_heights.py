"""Heights from a rectified line-scan stack's disparity: analytic planes and steps, and the simulator's GT."""

from __future__ import annotations

import numpy as np
import pytest

from ici_cli.heights import height_map, line_scan_points, line_scan_surface, surface_height_map
from ici_cli.rectify.linescan import plan, rectify_stack
from ici_cli.simulate.ici import IciParameters, line_scan_camera


@pytest.fixture(scope="module")
def rig():
    camera = line_scan_camera(IciParameters(width=128, rows=5, skew_deg=3.0, t3=0.03, stage_roll_deg=0.5))
    return camera, plan(camera)


def test_zero_disparity_is_the_stage(rig):
    camera, rect = rig
    disparity = np.zeros((50, rect.u_virtual.size))
    points, heights = line_scan_points(disparity, rect)
    assert np.max(np.abs(heights)) < 1e-9  # every point lies on the stage plane
    # consecutive triggers are one step apart along the transport
    step = points[1:] - points[:-1]
    assert np.allclose(step @ camera.transport_direction, -camera.step_mm, atol=1e-9)


def test_disparity_maps_to_the_height_the_rectification_promises(rig):
    camera, rect = rig
    d = 0.8  # triggers per unit baseline
    disparity = np.full((20, rect.u_virtual.size), d)
    _, heights = line_scan_points(disparity, rect)
    # rectified.json's height_per_disparity is the same geometry in closed form
    assert np.allclose(heights, d * rect.height_per_disparity[None, :], rtol=1e-9)


def test_points_project_back_to_their_pixels(rig):
    # a point built from (k, j, d) must be seen by the reference row at trigger k, at column j's u'
    camera, rect = rig
    rng = np.random.default_rng(0)
    disparity = rng.uniform(0, 1.5, (30, rect.u_virtual.size))
    points, _ = line_scan_points(disparity, rect)
    triggers, columns = camera.track(points.reshape(-1, 3))
    ref = rect.reference_view
    k = np.repeat(np.arange(30), rect.u_virtual.size)
    assert np.max(np.abs(triggers[ref] - k)) < 1e-6
    expected_columns = np.tile(rect.columns[ref], 30)
    assert np.max(np.abs(columns[ref] - expected_columns)) < 1e-6


def test_height_map_grid(rig):
    camera, rect = rig
    disparity = np.zeros((400, rect.u_virtual.size))
    disparity[150:250, 40:90] = 0.5
    points, heights = line_scan_points(disparity, rect)
    hm = height_map(points, heights, camera)
    assert hm.spacing_mm == camera.step_mm
    assert np.nanmax(hm.heights) == pytest.approx(np.max(heights), rel=1e-6)
    assert np.nanmin(hm.heights) == pytest.approx(0.0, abs=1e-9)
    assert np.isfinite(hm.heights).mean() > 0.8  # one trigger per cell along, about one column per cell across


def test_the_height_map_from_the_surface_is_the_one_from_its_points(rig):
    """``ici export-pointcloud`` bins the stage coordinates of the separable surface without building its
    (T, W', 3) points: the same cells, the same means, and float32 points within 0.1 µm of float64."""
    camera, rect = rig
    rng = np.random.default_rng(1)
    disparity = rng.uniform(0, 1.5, (300, rect.u_virtual.size))
    disparity[rng.random(disparity.shape) < 0.1] = np.nan
    keep = rng.random(disparity.shape) > 0.05
    surface = line_scan_surface(np.where(keep, disparity, np.nan), rect)  # as the export masks it
    points = surface.points()
    expected = height_map(points, surface.heights, camera)
    got = surface_height_map(surface, camera)
    assert (got.a0_mm, got.b0_mm) == pytest.approx((expected.a0_mm, expected.b0_mm), abs=1e-12)
    assert np.array_equal(np.isfinite(got.heights), np.isfinite(expected.heights))
    assert np.nanmax(np.abs(got.heights - expected.heights)) < 1e-6
    single = surface.points(np.float32)
    assert np.array_equal(np.isnan(single), np.isnan(points))
    assert np.nanmax(np.abs(single - points)) < 1e-4  # mm


def test_the_height_map_in_chunks_of_triggers_is_the_one_in_one_piece(rig, monkeypatch):
    """The export bins a long capture a chunk of triggers at a time (its temporaries stay small): the same grid,
    cells and means as one piece, whatever the chunk (here 7 triggers, a chunk boundary inside every cell row)."""
    import ici_cli.heights as heights

    camera, rect = rig
    rng = np.random.default_rng(2)
    disparity = rng.uniform(0, 1.5, (200, rect.u_virtual.size))
    disparity[rng.random(disparity.shape) < 0.1] = np.nan
    disparity[60:80] = np.nan  # chunks without a point (each chunk is binned over its own band of cells)
    surface = line_scan_surface(disparity, rect)
    whole = surface_height_map(surface, camera)
    monkeypatch.setattr(heights, "CHUNK_POINTS", 7 * rect.u_virtual.size)
    chunked = surface_height_map(surface, camera)
    assert (chunked.a0_mm, chunked.b0_mm) == (whole.a0_mm, whole.b0_mm)
    assert chunked.heights.shape == whole.heights.shape
    assert np.array_equal(np.isfinite(chunked.heights), np.isfinite(whole.heights))
    assert np.nanmax(np.abs(chunked.heights - whole.heights)) < 1e-9


def test_a_transport_along_the_sensor_rows_is_refused_in_one_line():
    """A belt that runs along the sensor rows gives no time disparity between them: a degenerate rig, refused with
    what to check, not rectified into nonsense."""
    import dataclasses

    from ici_cli.io.calibration import read_calibration

    from conftest import REPO

    camera = read_calibration(REPO / "sample_data" / "ici" / "calibration.json").line_scan_cameras["ici"]
    along_rows = dataclasses.replace(camera, transport_direction=np.array([1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="must cross the sensor rows"):
        plan(along_rows)
    plan(camera)  # the sample's 2° skew is fine


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_rectifying_in_blocks_of_triggers_is_rectifying_in_one_piece(rig, monkeypatch, dtype):
    """`ici rectify` resamples a long capture a block of triggers at a time (both passes in cache): the same stack,
    value for value, as one block of the whole capture, whatever the block (here 13 triggers asked for, which
    the rectification raises to 4 × the rows a block's shifts and taps add, ~30), and a sample beyond the capture
    stays 0 (no data) while Lanczos's ringing is clipped to the capture's range."""
    import ici_cli.rectify.linescan as linescan

    camera, rect = rig
    rng = np.random.default_rng(3)
    high = 255 if dtype == np.uint8 else 4095
    capture = rng.integers(1, high + 1, (len(camera.sensor_rows), 300, 128)).astype(dtype)
    whole = linescan.rectify_stack(capture, rect)
    monkeypatch.setattr(linescan, "RECTIFY_BLOCK_PIXELS", 13 * rect.u_virtual.size)
    blocks = linescan.rectify_stack(capture, rect)
    assert np.array_equal(whole, blocks)
    assert (whole == 0).any() and whole[whole != 0].min() >= capture.min() and whole.max() <= capture.max()


def _lanczos_by_definition(view: np.ndarray, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """The 2-D Lanczos (a = 4) interpolation of ``view`` at (rows, columns) (T', W') in float64, tap by tap, a sample
    beyond the view reading 0: what the rectification computes, written out from the kernel's definition."""
    total = np.zeros(rows.shape)
    top, left = np.floor(rows).astype(int), np.floor(columns).astype(int)

    def weights(fraction):
        d = np.arange(-3, 5)[:, None, None] - fraction[None]
        w = np.sinc(d) * np.sinc(d / 4)
        return w / w.sum(axis=0)

    wy, wx = weights(rows - top), weights(columns - left)
    padded = np.pad(view.astype(np.float64), 8)  # 8 zeros a side: every tap that reaches beyond reads 0
    for a in range(8):
        r = np.clip(top + a - 3 + 8, 0, padded.shape[0] - 1)
        for b in range(8):
            c = np.clip(left + b - 3 + 8, 0, padded.shape[1] - 1)
            total += wy[a] * wx[b] * padded[r, c]
    return total


@pytest.mark.parametrize("dtype, low, high", [(np.uint8, 0, 200), (np.uint8, 12, 255), (np.uint8, 0, 255),
                                             (np.uint16, 0, 4095), (np.float32, -0.5, 0.75), (np.float32, 0.1, 0.9)])
def test_the_remap_is_clipped_to_the_captures_range_and_leaves_no_data_at_zero(rig, dtype, low, high):
    """Whatever the capture's type and range, the rectified stack is the Lanczos interpolation at each sample's
    exact position (rounded and saturated for integer types) with its ringing clipped to the capture's [min, max],
    and a sample beyond the capture stays 0 even where 0 is below that range (the clip takes one pass, or none,
    where the range allows: a 0 stays 0 when the range holds 0)."""
    import ici_cli.rectify.linescan as linescan

    camera, rect = rig
    rng = np.random.default_rng(4)
    shape = (len(camera.sensor_rows), 300, 128)
    capture = (rng.integers(low, high + 1, shape) if np.issubdtype(dtype, np.integer)
               else rng.uniform(low, high, shape)).astype(dtype)
    capture.flat[:2] = [low, high]
    result = linescan.rectify_stack(capture, rect)
    integer = np.issubdtype(dtype, np.integer)
    for i in range(shape[0]):
        rows = np.arange(shape[1])[:, None] + rect.offsets[i][None, :]
        columns = np.broadcast_to(rect.columns[i][None, :], rows.shape)
        exact = _lanczos_by_definition(capture[i], rows, columns)
        if integer:
            exact = np.clip(np.rint(exact), np.iinfo(dtype).min, np.iinfo(dtype).max)
        beyond = (np.floor(rows) + 4 < 0) | (np.floor(rows) - 3 > shape[1] - 1)  # every tap beyond the triggers
        assert (result[i][beyond] == 0).all(), i
        data = (result[i] != 0) & (exact != 0)  # (a sum of 0 is "no data"; float32 rounding may tip one either way)
        expected = np.clip(exact[data], capture.min(), capture.max())
        # float32 sums against float64: a value within ~1e-5 of a rounding boundary may round the other way
        tolerance = 1 if integer else 1e-5
        assert np.abs(result[i][data] - expected).max() <= tolerance, i
        assert np.mean(result[i][data] != expected) < (0.01 if integer else 1.0), i
        assert result[i][result[i] != 0].min() >= capture.min() and result[i].max() <= capture.max()


def test_the_rectification_interpolates_at_the_exact_sub_pixel_position(rig):
    """A smooth pattern (a sum of waves of 0.02–0.05 cycles per px) sampled as a float32 capture: each rectified
    sample is the Lanczos interpolation at its view's exact trigger + offset and column (within 1e-4 of the
    pattern's amplitude of the float64 definition), and so the pattern there to within Lanczos's own error (0.2–0.3 %
    of the amplitude at these frequencies). OpenCV's remap rounds every position to 1/32 px and misses the
    definition by ~100× more (the sub-pixel disparities the heights come from need the exact position)."""
    import cv2

    camera, rect = rig
    views, triggers, width = len(camera.sensor_rows), 400, camera.width
    amplitude = 2.2

    def pattern(t, c):
        return (np.sin(2 * np.pi * (0.041 * t + 0.023 * c)) + 0.7 * np.cos(2 * np.pi * (0.047 * t - 0.031 * c + 0.3))
                + 0.5 * np.sin(2 * np.pi * 0.043 * c))

    t, c = np.meshgrid(np.arange(triggers), np.arange(width), indexing="ij")
    capture = np.stack([pattern(t, c)] * views).astype(np.float32)
    result = rectify_stack(capture, rect)
    for i in range(views):
        rows = np.arange(triggers)[:, None] + rect.offsets[i][None, :]
        columns = np.broadcast_to(rect.columns[i][None, :], rows.shape)
        # away from the capture's first and last triggers and columns, where the taps reach beyond it
        keep = (rows > 4) & (rows < triggers - 5) & (columns > 4) & (columns < width - 5)
        # (clipped to the capture's range as the rectification's ringing is)
        definition = np.clip(_lanczos_by_definition(capture[i], rows, columns), capture.min(), capture.max())
        remapped = cv2.remap(capture[i], np.ascontiguousarray(columns, dtype=np.float32), rows.astype(np.float32),
                             cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        remapped = np.clip(remapped, capture.min(), capture.max())
        ours = np.abs(result[i] - definition)[keep].max()
        assert ours < 1e-4 * amplitude, i
        assert np.abs(remapped - definition)[keep].max() > 20 * ours, i
        assert np.abs(result[i] - pattern(rows, columns))[keep].max() < 0.004 * amplitude, i


@pytest.mark.parametrize("block", [1, 7, 1 << 16])
def test_the_cells_means_written_over_their_sums_are_the_means(monkeypatch, block):
    """The height map's means are written as float32 over the front half of the float64 sums' own memory, a block
    of cells at a time: whatever the block (here one cell, 7 cells, the default), each is its sum / count in
    float64 rounded to float32, NaN where the cell holds no point."""
    import ici_cli.heights as heights

    monkeypatch.setattr(heights, "MEAN_BLOCK_CELLS", block)
    rng = np.random.default_rng(6)
    count = rng.integers(0, 4, 1001).astype(np.int32)
    total = rng.normal(1.5, 2.0, count.size) * count
    expected = np.full(count.size, np.nan, np.float32)
    np.divide(total, count, out=expected, where=count > 0, casting="unsafe")
    means = heights._means_in_place(total.copy(), count)
    assert means.dtype == np.float32 and means.shape == count.shape
    assert np.array_equal(means, expected, equal_nan=True)
