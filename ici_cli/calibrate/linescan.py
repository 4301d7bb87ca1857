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
from ici_cli.calibrate.pinhole import CalibrationFailed, CameraCalibration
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
    #: the fit's parameters: the board's rotation vector and origin at trigger 0 (mm), the motion per trigger b (mm)
    parameters: np.ndarray | None = None


@dataclass
class TransportUncertainty:
    """How well the views determine the calibration (1σ): the transport direction's angle (°, the RMS of its
    error), the principal point (px) and the focal length (%)."""

    direction_deg: float
    principal_point_px: tuple[float, float]
    focal_percent: float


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


def _jacobian(function, x: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Forward differences of ``function`` at ``x`` (where it is ``r``), a relative step of 1e-7 per parameter."""
    steps = np.maximum(np.abs(x) * 1e-7, 1e-9)
    return np.stack([(function(x + np.eye(x.size)[i] * steps[i]) - r) / steps[i] for i in range(x.size)], axis=1)


def _levenberg_marquardt(function, x0, *, iterations: int = 100):
    x = np.asarray(x0, np.float64)
    r = function(x)
    cost = r @ r
    damping = 1e-3
    for _ in range(iterations):
        J = _jacobian(function, x, r)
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
                                line_residual, x)


#: OpenCV's distortion coefficients by name, as a distortion model lists them
_DISTORTION_INDEX = {"k1": 0, "k2": 1, "p1": 2, "p2": 3, "k3": 4}


def transport_uncertainty(intrinsics: CameraCalibration, free_views: dict[str, Detection],
                          stage: dict[str, Detection], triggers: dict[str, int],
                          transport: TransportCalibration) -> TransportUncertainty:
    """1σ of the transport direction, principal point and focal length from every corner at once.

    The two steps (intrinsics from all views, then the transport with the intrinsics fixed) hide what the
    intrinsics' own uncertainty does to t: a principal point off by a pixel tilts t. Here one model holds
    them all — the intrinsics and the fitted distortion terms, a free pose for each view of ``free_views``
    (names of ``intrinsics.board_poses``), and the stage's board at trigger 0 with its motion per trigger for
    the ``stage`` views — and its covariance at the estimates, (JᵀJ)⁻¹ times the residual variance, is
    propagated to the angle of t (tested against the spread of the errors over noise draws). A joint fit from
    there moved t by 0.0003–0.001° on simulated rigs and the residual not at all: the estimates are the joint
    optimum, their covariance is what this adds."""
    import cv2

    camera = intrinsics.camera
    distortion = np.zeros(5)
    distortion[: min(5, len(camera.distortion))] = np.asarray(camera.distortion, np.float64)[:5]
    terms = [_DISTORTION_INDEX[t] for t in intrinsics.distortion_model.split() if t in _DISTORTION_INDEX]
    if not terms:  # a model given by flags: the terms that are not zero
        terms = [i for i in range(5) if distortion[i] != 0]
    names = [n for n in free_views if n in intrinsics.board_poses]
    stage_names = sorted(stage, key=lambda n: triggers[n])
    x0 = [camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2], *distortion[terms]]
    n_camera = len(x0)
    for name in names:
        pose = intrinsics.board_poses[name]
        x0 += [*cv2.Rodrigues(np.asarray(pose.R, np.float64))[0].ravel(), *np.asarray(pose.t, np.float64)]
    x0 = np.array([*x0, *transport.parameters], np.float64)

    def residuals(x):
        d = distortion.copy()
        d[terms] = x[4:n_camera]
        model = PinholeCamera(np.array([[x[0], 0, x[2]], [0, x[1], x[3]], [0, 0, 1.0]]), d, camera.image_size)
        out = []
        for j, name in enumerate(names):
            q = x[n_camera + 6 * j: n_camera + 6 * j + 6]
            seen = free_views[name]
            out.append((project(model, seen.points @ _rotation(q[:3]).T + q[3:]) - seen.pixels).ravel())
        line = x[n_camera + 6 * len(names):]
        out.append(_residuals(line, model, [stage[n].points for n in stage_names],
                              [stage[n].pixels for n in stage_names], [triggers[n] for n in stage_names]))
        return np.concatenate(out)

    r = residuals(x0)
    J = _jacobian(residuals, x0, r)
    covariance = np.linalg.pinv(J.T @ J) * float(r @ r) / max(r.size - x0.size, 1)
    b = x0[-3:]
    t = b / np.linalg.norm(b)
    across = (np.eye(3) - np.outer(t, t)) / np.linalg.norm(b)  # d(t)/d(b): only b's part across t turns t
    angle = np.sqrt(max(float(np.trace(across @ covariance[-3:, -3:] @ across.T)), 0.0))
    return TransportUncertainty(float(np.degrees(angle)),
                                (float(np.sqrt(covariance[2, 2])), float(np.sqrt(covariance[3, 3]))),
                                float(100 * np.sqrt(covariance[0, 0]) / x0[0]))
