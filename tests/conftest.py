"""Shared fixtures: the public datasets in ../shared/data (skipped when absent) and small simulated samples."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("ICI_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_dataset(name: str) -> Path:
    """Path of a dataset under ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"shared dataset {name!r} not found at {path} (set ICI_SHARED_DATA to its folder)")
    return path


@pytest.fixture(scope="session")
def small_stereo():
    from ici_cli.simulate import simulate

    return simulate("stereo", width=320, height=240, focal_px=300.0, boards=0)


@pytest.fixture(scope="session")
def small_orthogonal():
    from ici_cli.simulate import simulate

    return simulate("orthogonal", width=256, height=192, focal_px=250.0, boards=0)


#: an `ici run` pipeline for line-scan captures; {calib} is the calibration's path
LINE_SCAN_PIPELINE = """
[pipeline]
steps = ["rectify", "match", "export-pointcloud"]
calib = "{calib}"

[match]
height-range-mm = [-0.5, 3.0]
height-step-um = 50
"""


@pytest.fixture(scope="session")
def small_ici(tmp_path_factory):
    """A small simulated line-scan capture (96 px wide, 5 rows) with its true calibration, written to a folder."""
    from ici_cli.io.atomic import OutputFolder
    from ici_cli.io.sample import write_sample
    from ici_cli.simulate import simulate

    root = tmp_path_factory.mktemp("ici_sample")
    with OutputFolder(root / "sample") as out:
        write_sample(out, simulate("ici", width=96, rows=5, intrinsics_boards=0, transport_positions=()))
    return root / "sample"


def rig_calibration(path, *, vertical_baseline=60.0, transposed=False, size=(64, 48)):
    """A calibration file with a reference camera, one to its right (B = 120 mm) and one below it (B =
    ``vertical_baseline``), pairs ``horizontal`` and ``vertical``; the vertical pair rectified transposed on request."""
    import cv2

    from ici_cli.cameras import PinholeCamera
    from ici_cli.io.calibration import write_calibration
    from ici_cli.rig import Calibration, Pose, Rectification, Rig, StereoPair

    K = np.array([[400.0, 0, (size[0] - 1) / 2], [0, 400.0, (size[1] - 1) / 2], [0, 0, 1]])
    cams = {n: PinholeCamera(K, np.zeros(5), size) for n in ("ref", "right", "bottom")}
    poses = {"ref": Pose.identity(), "right": Pose(np.eye(3), [-120.0, 0, 0]),
             "bottom": Pose(np.eye(3), [0, -vertical_baseline, 0])}
    pairs = {"horizontal": StereoPair("ref", "right"), "vertical": StereoPair("ref", "bottom")}
    if transposed:
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), size, np.eye(3),
                                                    np.array([[0.0], [-vertical_baseline], [0]]),
                                                    flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
        pairs["vertical"] = StereoPair("ref", "bottom", Rectification(R1, R2, P1, P2, Q, size, transposed=True))
    write_calibration(path, Calibration(cams, {"rig": Rig("ref", poses, pairs)}, {}, {}))
    return path
