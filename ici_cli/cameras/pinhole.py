"""Pinhole camera with OpenCV's lens distortion model.

Frames and units: camera frame x right, y down, z forward (mm); pixel (u, v) with u along image rows
(columns index) and v down, in px, the centre of the top-left pixel at (0, 0) as in OpenCV.
Distortion coefficients follow OpenCV's order (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4]]]).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SUPPORTED_DISTORTION_LENGTHS = (0, 4, 5, 8, 12)


def _as_points(array: np.ndarray, width: int, name: str) -> np.ndarray:
    array = np.asarray(array, dtype=np.float64)
    if array.ndim == 1 and array.shape[0] == width:
        array = array[None]
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{name}: expected shape (N, {width}), got {array.shape}")
    return array


def _full_coefficients(distortion: np.ndarray) -> np.ndarray:
    """Pad OpenCV-style coefficients to the 12 of the rational + thin-prism model."""
    distortion = np.asarray(distortion, dtype=np.float64).ravel()
    if distortion.size == 14:
        if np.any(distortion[12:] != 0):
            raise ValueError("tilted-sensor distortion (tauX, tauY) is not supported")
        distortion = distortion[:12]
    if distortion.size not in SUPPORTED_DISTORTION_LENGTHS:
        raise ValueError(f"distortion: expected 0, 4, 5, 8, 12 or 14 coefficients, got {distortion.size}")
    full = np.zeros(12)
    full[: distortion.size] = distortion
    return full


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """A calibrated area camera.

    Attributes
    ----------
    K : ndarray, shape (3, 3)
        Intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in px.
    distortion : ndarray, shape (n,)
        OpenCV distortion coefficients, n in {0, 4, 5, 8, 12}.
    image_size : tuple (width, height)
        Sensor size in px.
    """

    K: np.ndarray
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))
    image_size: tuple[int, int] = (0, 0)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K: expected a finite 3x3 matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or np.any(K[1:, 0] != 0) or K[2, 1] != 0:
            raise ValueError("K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        distortion = np.asarray(self.distortion, dtype=np.float64).ravel()
        _full_coefficients(distortion)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "distortion", distortion)
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    @property
    def focal_px(self) -> tuple[float, float]:
        return float(self.K[0, 0]), float(self.K[1, 1])

    @property
    def principal_point(self) -> tuple[float, float]:
        return float(self.K[0, 2]), float(self.K[1, 2])

    def with_distortion(self, distortion: np.ndarray) -> PinholeCamera:
        return PinholeCamera(self.K, distortion, self.image_size)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of camera-frame points (N, 3) in mm; NaN for points at or behind the camera."""
        return project(self, points)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Unit ray directions (N, 3) in the camera frame for pixels (N, 2)."""
        return unproject(self, pixels)


def distort_normalized(xy: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """Apply OpenCV's distortion to ideal normalized coordinates (x/z, y/z), shape (N, 2)."""
    xy = _as_points(xy, 2, "xy")
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = _full_coefficients(distortion)
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + r2 * (s1 + s2 * r2)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + r2 * (s3 + s4 * r2)
    return np.stack([xd, yd], axis=1)


def _distortion_jacobian(xy: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """d(distorted)/d(ideal), shape (N, 2, 2)."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = coefficients
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    a = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    b = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    da = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    db = k4 + r2 * (2 * k5 + 3 * k6 * r2)
    radial = a / b
    dradial = (da * b - a * db) / (b * b)  # d radial / d r2
    prism_x = s1 + 2 * s2 * r2
    prism_y = s3 + 2 * s4 * r2
    jac = np.empty((xy.shape[0], 2, 2))
    jac[:, 0, 0] = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x + 2 * x * prism_x
    jac[:, 0, 1] = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y + 2 * y * prism_x
    jac[:, 1, 0] = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y + 2 * x * prism_y
    jac[:, 1, 1] = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x + 2 * y * prism_y
    return jac


def undistort_normalized(xy_distorted: np.ndarray, distortion: np.ndarray, *, iterations: int = 20,
                         tolerance: float = 1e-14) -> np.ndarray:
    """Invert :func:`distort_normalized` by Newton's method, shape (N, 2).

    OpenCV's ``undistortPoints`` uses a fixed-point iteration that stalls for strong distortion; Newton
    with the analytic Jacobian converges quadratically wherever the model is locally invertible. Points
    where it does not converge (outside the model's valid field) come back as NaN.
    """
    target = _as_points(xy_distorted, 2, "xy_distorted")
    coefficients = _full_coefficients(distortion)
    if not np.any(coefficients):
        return target.copy()
    xy = target.copy()
    active = np.arange(target.shape[0])  # iterate only where not yet converged: the tail is cheap
    for _ in range(iterations):
        current = xy[active]
        residual = distort_normalized(current, coefficients) - target[active]
        unconverged = np.max(np.abs(residual), axis=1) >= tolerance
        if not unconverged.any():
            break
        active, current, residual = active[unconverged], current[unconverged], residual[unconverged]
        jac = _distortion_jacobian(current, coefficients)
        det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
        det = np.where(np.abs(det) < 1e-12, np.nan, det)
        current[:, 0] -= (jac[:, 1, 1] * residual[:, 0] - jac[:, 0, 1] * residual[:, 1]) / det
        current[:, 1] -= (-jac[:, 1, 0] * residual[:, 0] + jac[:, 0, 0] * residual[:, 1]) / det
        xy[active] = current
    residual = np.max(np.abs(distort_normalized(xy, coefficients) - target), axis=1)
    xy[~(residual < 1e-9)] = np.nan
    return xy


def project(camera: PinholeCamera, points: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3); NaN where z <= 0."""
    points = _as_points(points, 3, "points")
    z = points[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = points[:, :2] / np.where(z > 0, z, np.nan)[:, None]
    xy = distort_normalized(xy, camera.distortion)
    K = camera.K
    u = K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2]
    v = K[1, 1] * xy[:, 1] + K[1, 2]
    return np.stack([u, v], axis=1)


def pixels_to_normalized(camera: PinholeCamera, pixels: np.ndarray) -> np.ndarray:
    """Undistorted normalized coordinates (x/z, y/z), shape (N, 2), of pixels (N, 2)."""
    pixels = _as_points(pixels, 2, "pixels")
    K = camera.K
    yd = (pixels[:, 1] - K[1, 2]) / K[1, 1]
    xd = (pixels[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    return undistort_normalized(np.stack([xd, yd], axis=1), camera.distortion)


def unproject(camera: PinholeCamera, pixels: np.ndarray) -> np.ndarray:
    """Unit ray directions (N, 3) in the camera frame through pixels (N, 2)."""
    xy = pixels_to_normalized(camera, pixels)
    rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)
