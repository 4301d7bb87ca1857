"""Camera models: pinhole with OpenCV's distortion model, and the multi-line-scan camera over a transport.

Pure NumPy; no file system and no OpenCV calls, so that the models can be tested against OpenCV.
"""

from ici_cli.cameras.pinhole import (
    PinholeCamera,
    distort_normalized,
    project,
    undistort_normalized,
    unproject,
)
from ici_cli.cameras.linescan import MultiLineScanCamera, Plane, stage_basis, stage_frame

__all__ = [
    "PinholeCamera",
    "MultiLineScanCamera",
    "Plane",
    "distort_normalized",
    "project",
    "stage_basis",
    "stage_frame",
    "undistort_normalized",
    "unproject",
]
