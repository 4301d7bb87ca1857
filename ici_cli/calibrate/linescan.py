"""The multi-line-scan transport from area-mode images of a board lying on the stage.

The board rides the stage: in the image taken after k_j triggers its points are X_i + k_j·s·t
(camera frame), X_i = R·P_i + T its pose at trigger 0. One least-squares fit over every corner of
every image estimates (R, T) and the motion per trigger b = s·t together: a line fit through
separately estimated poses would inherit each pose's depth noise, the joint fit shares the board's
shape across all of them. t = b/|b|, s = |b|; the stage plane is the board's face.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli.calibrate.boards import Detection
from ici_cli.calibrate.pinhole import CalibrationFailed
from ici_cli.cameras import PinholeCamera, Plane, project


@dataclass
class TransportCalibration:
    """Transport direction (unit, camera frame), step per trigger (mm), stage plane and residuals."""

    transport_direction: np.ndarray
    step_mm: float
    stage_plane: Plane
    rms_px: float
    per_image_rms_px: dict[str, float]
    line_residual_mm: float  # largest distance of a separately estimated board position from the fitted line


def _rotation(rvec: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]


def _residuals(params, camera, points, pixels, triggers):
    R = _rotation(params[:3])
    T, b = params[3:6], params[6:9]
    out = []
    for P, uv, k in zip(points, pixels, triggers):
        out.append((project(camera, P @ R.T + T + k * b) - uv).ravel())
    return np.concatenate(out)


def _levenberg_marquardt(function, x0, *, iterations: int = 100):
    x = np.asarray(x0, np.float64)
    r = function(x)
    cost = r @ r
    damping = 1e-3
    for _ in range(iterations):
        steps = np.maximum(np.abs(x) * 1e-7, 1e-9)
        J = np.stack([(function(x + np.eye(x.size)[i] * steps[i]) - r) / steps[i] for i in range(x.size)], axis=1)
        A = J.T @ J
        g = J.T @ r
        improved = False
        for _ in range(10):
            delta = np.linalg.solve(A + damping * np.diag(np.diag(A) + 1e-12), -g)
            trial = x + delta
            r_trial = function(trial)
            if r_trial @ r_trial < cost:
                x, r, cost = trial, r_trial, r_trial @ r_trial
                damping = max(damping / 10, 1e-12)
                improved = True
                break
            damping *= 10
        if not improved or np.max(np.abs(delta)) < 1e-12:
            break
    return x, r


def calibrate_transport(camera: PinholeCamera, detections: dict[str, Detection], triggers: dict[str, int], *,
                        board_thickness_mm: float = 0.0, max_line_residual_mm: float = 0.5) -> TransportCalibration:
    """Estimate t, s and the stage plane from board detections keyed by image name and their trigger counts."""
    import cv2

    names = sorted(detections, key=lambda n: triggers[n])
    if len(names) < 3:
        raise CalibrationFailed(f"the board was found in {len(names)} transport images; at least 3 positions are needed")
    k = np.array([triggers[n] for n in names], np.float64)
    if np.ptp(k) == 0:
        raise CalibrationFailed("every transport image was taken at the same trigger count: the motion is unobservable")
    if len({d.points.shape for d in detections.values()}) != 1 or not all(
            np.array_equal(detections[n].ids, detections[names[0]].ids) for n in names):
        raise CalibrationFailed("the board is not seen whole and the same in every transport image")
    origins, rotations = [], []
    for n in names:
        ok, rvec, tvec = cv2.solvePnP(detections[n].points, detections[n].pixels, camera.K, camera.distortion,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            raise CalibrationFailed(f"{n}: the board pose could not be estimated")
        rotations.append(rvec.ravel())
        origins.append(tvec.ravel())
    origins = np.array(origins)
    # straight-line fit of the separate poses: start values and the degeneracy check
    design = np.stack([np.ones_like(k), k], axis=1)
    coefficients, *_ = np.linalg.lstsq(design, origins, rcond=None)
    line_residual = float(np.max(np.linalg.norm(origins - design @ coefficients, axis=1)))
    if line_residual > max_line_residual_mm:
        raise CalibrationFailed(f"the board positions are not on a line (a position lies {line_residual:.2f} mm off "
                                f"it; limit {max_line_residual_mm} mm): check positions.json")
    x0 = np.concatenate([rotations[0], coefficients[0], coefficients[1]])
    points = [detections[n].points for n in names]
    pixels = [detections[n].pixels for n in names]
    x, residual = _levenberg_marquardt(lambda p: _residuals(p, camera, points, pixels, k), x0)
    b = x[6:9]
    step = float(np.linalg.norm(b))
    if step == 0:
        raise CalibrationFailed("the fitted motion per trigger is zero")
    t = b / step
    R = _rotation(x[:3])
    normal = R[:, 2]  # the board's z axis points into the board, i.e. into the stage
    if normal[2] < 0:
        normal = -normal
    # t lies in the stage plane in theory; remove the fitted out-of-plane part from the normal, not from t
    normal = normal - (normal @ t) * t
    normal /= np.linalg.norm(normal)
    distance = float(normal @ x[3:6]) + board_thickness_mm
    counts = [len(p) * 2 for p in points]
    per_image = {}
    start = 0
    for n, c in zip(names, counts):
        per_image[n] = float(np.sqrt(np.mean(residual[start:start + c] ** 2)))
        start += c
    return TransportCalibration(t, step, Plane(normal, distance), float(np.sqrt(np.mean(residual**2))), per_image,
                                line_residual)
