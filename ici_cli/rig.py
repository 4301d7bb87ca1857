"""Calibrated rigs: the in-memory form of a calibration file (``ici_cli.io.calibration``).

Frames: every camera pose of a rig is given relative to the rig's reference camera,
X_camera = R · X_reference + t (mm). A rig may name further frames the same way (``frames``), e.g. a
``ground`` frame with x, y on the ground and z up: X_reference = R · X_ground + t.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ici_cli.cameras import MultiLineScanCamera, PinholeCamera


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid transform X_to = R · X_from + t; R (3, 3) orthonormal, t (3,) in mm."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64)
        t = np.asarray(self.t, dtype=np.float64).ravel()
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ValueError(f"R: expected a finite 3x3 matrix, got shape {R.shape}")
        if np.max(np.abs(R @ R.T - np.eye(3))) > 1e-6 or np.linalg.det(R) < 0:
            raise ValueError("R: not a rotation matrix (R·Rᵀ ≠ I or det < 0)")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError("t: expected 3 finite numbers")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @staticmethod
    def identity() -> Pose:
        return Pose(np.eye(3), np.zeros(3))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points (N, 3)."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def inverse(self) -> Pose:
        return Pose(self.R.T, -self.R.T @ self.t)

    def compose(self, other: Pose) -> Pose:
        """``self ∘ other``: first ``other``, then ``self``."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    @property
    def centre(self) -> np.ndarray:
        """Origin of the 'to' frame expressed in the 'from' frame (a camera centre for reference→camera)."""
        return -self.R.T @ self.t


@dataclass(frozen=True, eq=False)
class Rectification:
    """The result of rectifying one stereo pair (OpenCV's stereoRectify convention).

    R1, R2 (3, 3) rotate the reference / other camera frame into the rectified frame; P1, P2 (3, 4) are
    the rectified projection matrices; Q (4, 4) maps (x, y, disparity, 1) to homogeneous 3-D points in
    the rectified reference frame; ``image_size`` (width, height) of the rectified images.
    ``transposed`` is True for a vertical pair stored so that matching sees a horizontal problem.
    """

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    image_size: tuple[int, int]
    transposed: bool = False


@dataclass(frozen=True, eq=False)
class StereoPair:
    """Two cameras of a rig matched together; ``reference`` is the left (or top) image."""

    reference: str
    other: str
    rectification: Rectification | None = None


@dataclass(frozen=True, eq=False)
class Rig:
    """N pinhole cameras with poses relative to the reference camera, named pairs and frames."""

    reference: str
    poses: dict[str, Pose]
    pairs: dict[str, StereoPair] = field(default_factory=dict)
    frames: dict[str, Pose] = field(default_factory=dict)

    def baseline_mm(self, pair: str) -> float:
        """Distance between the two camera centres of a named pair, mm."""
        p = self.pairs[pair]
        return float(np.linalg.norm(self.poses[p.reference].centre - self.poses[p.other].centre))

    def epipolar(self, pair: str) -> str:
        """``"horizontal"`` or ``"vertical"``: the direction of the pair's baseline in the reference image
        (the larger of its x and y components in the reference camera frame; y points down)."""
        p = self.pairs[pair]
        if p.rectification is not None and p.rectification.transposed:
            return "vertical"
        baseline = self.poses[p.other].centre - self.poses[p.reference].centre
        return "vertical" if abs(baseline[1]) > abs(baseline[0]) else "horizontal"


@dataclass(frozen=True, eq=False)
class Calibration:
    """Everything one calibration file holds."""

    cameras: dict[str, PinholeCamera] = field(default_factory=dict)
    rigs: dict[str, Rig] = field(default_factory=dict)
    line_scan_cameras: dict[str, MultiLineScanCamera] = field(default_factory=dict)
    #: free-form provenance (how it was made, residuals); written back unchanged
    info: dict = field(default_factory=dict)

    def pair_rectification(self, rig: str, pair: str) -> Rectification | None:
        """The pair's stored rectification, or for a pair that needs none (an ideal parallel rig: both cameras
        without distortion, the same K and orientation, the baseline along x or y of the reference image) the
        identity rectification; None otherwise (its images must go through `ici rectify`).

        For such a pair Q maps (x, y, d, 1) to (x − cx, y − cy, f, d / B): Z = f·B / d along either baseline.
        """
        r = self.rigs[rig]
        p = r.pairs[pair]
        if p.rectification is not None:
            return p.rectification
        a, b = self.cameras[p.reference], self.cameras[p.other]
        relative = r.poses[p.other].R @ r.poses[p.reference].R.T
        baseline = r.poses[p.other].centre - r.poses[p.reference].centre
        along = 1 if r.epipolar(pair) == "vertical" else 0
        K = a.K
        if (np.any(np.abs(a.distortion) > 1e-12) or np.any(np.abs(b.distortion) > 1e-12)
                or not np.allclose(a.K, b.K, atol=1e-9) or abs(K[0, 0] - K[1, 1]) > 1e-9 or abs(K[0, 1]) > 1e-12
                or not np.allclose(relative, np.eye(3), atol=1e-9)
                or np.linalg.norm(np.delete(baseline, along)) > 1e-9 * np.linalg.norm(baseline)
                or baseline[along] <= 0):
            return None
        f, cx, cy, B = float(K[0, 0]), float(K[0, 2]), float(K[1, 2]), float(baseline[along])
        P1 = np.hstack([K, np.zeros((3, 1))])
        P2 = P1.copy()
        P2[along, 3] = -f * B
        Q = np.array([[1, 0, 0, -cx], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, 1 / B, 0]], np.float64)
        return Rectification(np.eye(3), np.eye(3), P1, P2, Q, tuple(a.image_size), transposed=False)

    def disparity_per_inverse_depth(self, rig: str, pair: str) -> float:
        """f·B (px·mm) of a named pair: its disparity is f·B / Z. The focal length is the rectified one
        where the pair is rectified, else the reference camera's along the baseline (fx or fy)."""
        r = self.rigs[rig]
        p = r.pairs[pair]
        if p.rectification is not None:
            focal = float(p.rectification.P1[0, 0])
        else:
            K = self.cameras[p.reference].K
            focal = float(K[1, 1] if r.epipolar(pair) == "vertical" else K[0, 0])
        return focal * r.baseline_mm(pair)
