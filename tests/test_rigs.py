"""Line-scan rigs other than the sample's, rendered by the simulator and taken through the whole chain: a camera
mounted turned by 180° over the belt with its rows listed bottom to top, unevenly spaced sensor rows, a camera
looking at the belt through a fold mirror, and a narrow-field lens with strong k2 (calibrated with a board of its
own size). The
chain's targets (steps within 10 µm RMS above the stage plane, coins within 1 % of their thickness against the
stage beside them) against the simulator's ground truth, once with the rig's true calibration (what rectify,
match and export do with the mounting) and once with the calibration estimated from the rig's own board images
(the whole job)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from test_ici_chain import _measure, run

RIGS = {
    "turned 180°, rows bottom to top": ["--mounting", "rotated-180", "--row-order", "descending"],
    "uneven rows": ["--sensor-rows", "112,180,300,390,512,560,700,850,912"],
    # a fold mirror: every image mirrored; the chain measures the mirror image of the part (its ground truth in
    # objects.json is in that frame: across axis a → −a), heights unchanged
    "through a fold mirror": ["--mounting", "mirrored"],
    # f = 4000 px with k1 −0.25, k2 0.4: 5 mm of height per px of disparity, twice the sample's, so every bias of
    # the sub-pixel chain counts double; its field of view takes a board of 4 mm squares moved over 20 mm
    "narrow-field lens with strong k2": ["--focal-px", 4000, "--lens-distortion=-0.25,0.4,0,0,0", "--width", 1100],
}


@pytest.fixture(scope="module", params=list(RIGS))
def rig(request, tmp_path_factory):
    work = tmp_path_factory.mktemp("rig")
    folder = work / "capture"
    run("simulate", "ici", folder, *RIGS[request.param])
    square_mm = json.loads((folder / "ground_truth" / "objects.json").read_text())["board"]["square_mm"]
    run("calibrate", "ici", "--intrinsics", f"{folder}/calibration_images/intrinsics/*.png", "--transport",
        folder / "calibration_images/transport/positions.json", "--square-mm", square_mm, "--capture",
        folder / "capture.tif", "-o", work / "estimated.json")
    return request.param, work, folder


def _chain(work, folder, calibration, tag):
    run("rectify", folder / "capture.tif", "--calib", calibration, "-o", work / f"r{tag}")
    sidecar = json.loads((work / f"r{tag}" / "rectified.json").read_text())
    assert min(sidecar["height_per_disparity_mm"]) > 0  # heights positive up whatever the mounting
    run("match", "--views", work / f"r{tag}" / "rectified.tif", "--vertical", "--height-range-mm", "-0.5,3", "-o",
        work / f"m{tag}")
    run("export-pointcloud", work / f"m{tag}", "--calib", calibration, "--stack", work / f"r{tag}" / "rectified.tif",
        "-o", work / f"p{tag}")
    objects = json.loads((folder / "ground_truth" / "objects.json").read_text())["objects"]
    regions = _measure(work / f"p{tag}" / "height_map.tif", objects)
    errors = [regions[f"step_{s['height_mm']}"]["median_um"] - 1000 * s["height_mm"] for s in objects["steps"]]
    coins = {c["name"]: (regions[f"coin_{c['name']}"]["median_um"] - regions[f"stage_{c['name']}"]["median_um"])
             / 1000 / c["thickness_mm"] - 1 for c in objects["coins"]}
    return float(np.sqrt(np.mean(np.square(errors)))), coins


@pytest.mark.slow
def test_the_chain_handles_the_rig_with_its_true_calibration(rig):
    # measured: 3.4 µm (turned 180°), 6.4 µm (uneven rows), 4.2 µm (fold mirror), 7.7 µm (narrow field, 13.9 µm
    # with a bilinear rectification); coins within 0.7 %
    name, work, folder = rig
    steps_rms, coins = _chain(work, folder, folder / "calibration.json", "true")
    assert steps_rms <= 10.0, name
    assert all(abs(error) <= 0.01 for error in coins.values()), (name, coins)


@pytest.mark.slow
def test_the_chain_handles_the_rig_with_its_own_calibration(rig):
    # measured 5.1 µm RMS turned 180° (10.4 µm with cornerSubPix's corners, 0.07 px RMS from the truth, before the
    # sector-based fit), 3.4 µm through a fold mirror, 8.3 µm with the narrow-field lens (its distortion fitted as
    # k1 alone: the corners reach 69 % of the field radius); coins within 0.8 %
    name, work, folder = rig
    steps_rms, coins = _chain(work, folder, work / "estimated.json", "own")
    assert all(abs(error) <= 0.01 for error in coins.values()), (name, coins)
    assert steps_rms <= 10.0, name


def test_the_mirrored_rig_is_the_mirror_image_of_the_upright_one():
    """The true calibration the simulator writes for a rig behind a fold mirror: a point X seen by the upright
    camera at column u is, mirrored (x → −x), seen by the mirrored camera at W − 1 − u, in the same row;
    the transport and the stage normal are mirrored, so every height is the same."""
    from ici_cli.cameras import project
    from ici_cli.simulate.ici import IciParameters, line_scan_camera, mirrored_camera

    upright = line_scan_camera(IciParameters(lens_distortion=(-0.2, 0.1, 0.001, -0.002, 0.0)))
    mirror = mirrored_camera(upright)
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-40, 40, 50), rng.uniform(-30, 30, 50), rng.uniform(200, 300, 50)])
    flip = np.array([-1.0, 1.0, 1.0])
    seen, mirrored = project(upright.camera, points), project(mirror.camera, points * flip)
    width = upright.camera.image_size[0]
    assert np.allclose(mirrored[:, 0], width - 1 - seen[:, 0], atol=1e-9)
    assert np.allclose(mirrored[:, 1], seen[:, 1], atol=1e-9)
    height = lambda cam, X: cam.stage_plane.distance_mm - X @ cam.stage_plane.normal  # noqa: E731
    assert np.allclose(height(upright, points), height(mirror, points * flip))
    assert mirror.column_offset + mirror.width == width - upright.column_offset


@pytest.mark.slow
def test_the_calibration_says_how_well_its_views_determine_the_transport(rig):
    """`ici calibrate ici` reports the transport direction's 1σ from every corner (intrinsics, board poses and the
    stage line in one model): the estimate's error against the rig's true direction lies within 3σ, and the
    narrow-field lens, whose views leave its principal point uncertain by a pixel (0.019–0.030° off,
    docs/calibration.md), reports more than the 0.01° asked, which is what the calibration warns about."""
    name, work, folder = rig
    report = json.loads((work / "estimated.json").read_text())["info"]["report"]
    estimated = json.loads((work / "estimated.json").read_text())["line_scan_cameras"]["ici"]["transport_direction"]
    true = json.loads((folder / "calibration.json").read_text())["line_scan_cameras"]["ici"]["transport_direction"]
    error = float(np.degrees(np.arccos(np.clip(np.dot(estimated, true) / np.linalg.norm(estimated)
                                               / np.linalg.norm(true), -1, 1))))
    sigma = report["transport"]["direction_sigma_deg"]
    assert 0 < sigma and error <= 3 * sigma, (name, error, sigma)
    if name.startswith("narrow-field"):
        assert sigma > 0.01 and max(report["intrinsics"]["principal_point_sigma_px"]) > 0.5, sigma
