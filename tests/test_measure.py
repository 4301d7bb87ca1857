"""``ici measure`` against hand-computed regions of synthetic height maps."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli
from ici_cli.io.maps import write_map
from ici_cli.measure import measure, robust_plane


def _staircase():
    """Stage at 0 tilted 2 µm/px in x, a 500 µm step on the right half, one 5 mm speck of dust."""
    yy, xx = np.mgrid[0:40, 0:80].astype(np.float64)
    heights = 0.002 * xx  # mm
    heights[:, 40:] += 0.5
    heights[10, 60] += 5.0  # dust
    heights[0, 0] = np.nan
    return heights


def test_step_height_above_a_tilted_reference():
    heights = _staircase()
    stats = {s.name: s for s in measure(heights, {"stage": (0, 0, 40, 40), "step": (40, 0, 80, 40)}, "stage")}
    # by hand: the stage plane is z = 0.002·x mm; the step region is that plane + 0.5 mm (the dust is one px
    # of 1600 and is rejected by the robust fit but not by the mean: +5000 µm / 1600 px = 3.125 µm)
    assert stats["stage"].difference_um == pytest.approx(0.0, abs=1e-6)
    assert stats["step"].difference_um == pytest.approx(500.0 + 5000.0 / 1600, abs=1e-6)
    assert stats["step"].tilt_um_per_px[0] == pytest.approx(2.0, abs=1e-6)  # the dust does not tilt the plane
    assert stats["stage"].pixels == 1599  # the NaN pixel is left out
    assert stats["stage"].mean_um == pytest.approx(np.nanmean(heights[:, :40]) * 1000)
    assert stats["stage"].flatness_rms_um == pytest.approx(0.0, abs=1e-6)


def test_robust_plane_ignores_outliers():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 100, 500), rng.uniform(0, 100, 500)
    z = 1.0 + 0.01 * x - 0.02 * y
    z[:40] += rng.uniform(1, 5, 40)
    plane = robust_plane(x, y, z)
    assert (plane.a, plane.b, plane.c) == pytest.approx((1.0, 0.01, -0.02), abs=1e-9)


def test_measure_command(tmp_path):
    write_map(tmp_path / "h.tif", _staircase().astype(np.float32))
    result = CliRunner().invoke(cli, ["--json", "measure", str(tmp_path / "h.tif"), "--roi", "stage=0,0,40,40",
                                      "--roi", "step=40,0,80,40", "--reference", "stage"])
    assert result.exit_code == 0, result.output
    regions = {r["name"]: r for r in json.loads(result.output)["regions"]}
    assert regions["step"]["above_reference_um"] == pytest.approx(503.125, abs=0.01)


@pytest.mark.parametrize("args, message", [
    (["--roi", "a=0,0,100,10"], "not inside the 80x40 map"),
    (["--roi", "a=0,0,10,10", "--reference", "b"], "reference region 'b'"),
    (["--roi", "a=0,0,1,2"], "at least 3"),
])
def test_measure_bad_regions(tmp_path, args, message):
    write_map(tmp_path / "h.tif", _staircase().astype(np.float32))
    result = CliRunner().invoke(cli, ["measure", str(tmp_path / "h.tif"), *args])
    assert result.exit_code == 2 and message in result.output


def test_measure_bad_roi_syntax(tmp_path):
    write_map(tmp_path / "h.tif", _staircase().astype(np.float32))
    result = CliRunner().invoke(cli, ["measure", str(tmp_path / "h.tif"), "--roi", "a=1,2,3"])
    assert result.exit_code == 2 and "NAME=x0,y0,x1,y1" in result.output


def test_regions_in_stage_mm(tmp_path):
    # a 0.1 mm grid starting at a = −5 mm, b = 20 mm; a 0.5 mm block at a ∈ [−4, −2], b ∈ [21, 22]
    heights = np.zeros((100, 100), np.float32)
    heights[10:20, 10:30] = 0.5
    write_map(tmp_path / "h.tif", heights, metadata={"units": "mm", "a0_mm": -5.0, "b0_mm": 20.0, "spacing_mm": 0.1})
    result = CliRunner().invoke(cli, ["--json", "measure", str(tmp_path / "h.tif"), "--roi-mm", "block=-4,21,-2,22",
                                      "--roi", "stage=50,50,90,90", "--reference", "stage"])
    assert result.exit_code == 0, result.output
    regions = {r["name"]: r for r in json.loads(result.output)["regions"]}
    assert regions["block"]["box_px"] == [10, 10, 30, 20] and regions["block"]["pixels"] == 200
    assert regions["block"]["above_reference_um"] == pytest.approx(500.0, abs=1e-3)
    write_map(tmp_path / "plain.tif", heights)
    result = CliRunner().invoke(cli, ["measure", str(tmp_path / "plain.tif"), "--roi-mm", "block=-4,21,-2,22"])
    assert result.exit_code == 2 and "has no stage grid" in result.output
