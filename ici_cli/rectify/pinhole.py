"""Pinhole pairs: OpenCV's stereoRectify + initUndistortRectifyMap + remap.

Vertical pairs (the other camera below the reference) come out of stereoRectify with vertical
epipolar lines; they are stored transposed (``Rectification.transposed``), so that matching sees a
horizontal problem with x_other = x_reference − d, and the images are written transposed too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli.cameras import PinholeCamera
from ici_cli.rig import Pose, Rectification


@dataclass
class RectifyMaps:
    """Pixel look-up maps (float32, OpenCV's remap convention) for both cameras of a pair."""

    reference: tuple[np.ndarray, np.ndarray]
    other: tuple[np.ndarray, np.ndarray]


def rectify_pair(reference: PinholeCamera, other: PinholeCamera, pose: Pose, *, alpha: float = 0.0,
                 size: tuple[int, int] | None = None) -> tuple[Rectification, RectifyMaps]:
    """Rectification of a pair with X_other = R · X_reference + t (mm).

    ``alpha`` as in OpenCV: 0 keeps only valid pixels, 1 keeps every source pixel. ``size`` of the
    rectified images (default: the reference's).
    """
    import cv2

    size = tuple(size or reference.image_size)
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        reference.K, reference.distortion, other.K, other.distortion, reference.image_size, pose.R,
        pose.t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha, newImageSize=size)
    vertical = abs(P2[1, 3]) > abs(P2[0, 3])
    rectification = Rectification(R1, R2, P1, P2, Q, size, transposed=bool(vertical))
    maps = RectifyMaps(
        cv2.initUndistortRectifyMap(reference.K, reference.distortion, R1, P1, size, cv2.CV_32FC1),
        cv2.initUndistortRectifyMap(other.K, other.distortion, R2, P2, size, cv2.CV_32FC1))
    return rectification, maps


def remap(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray], *, transposed: bool = False) -> np.ndarray:
    """Apply a rectification map (bilinear); transposed pairs come out transposed."""
    import cv2

    out = cv2.remap(np.ascontiguousarray(image), maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return np.ascontiguousarray(np.swapaxes(out, 0, 1)) if transposed else out


def baseline_px_mm(rectification: Rectification) -> tuple[float, float]:
    """Focal length (px) and baseline (mm) of a rectified pair: d = f·B/Z."""
    P2 = rectification.P2
    f = float(P2[0, 0])
    shift = P2[1, 3] if rectification.transposed else P2[0, 3]
    return f, float(abs(shift) / f)
