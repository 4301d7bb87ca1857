"""3-D points of a parking lot from a raw stereo pair, three ways (Wah 2014):

* ``dense_points``: the project's own steps, rectify → match (SGM, no hole filling: a filled pixel is a
  guess, and a guessed point inside a prism would count as a car) → points from Q;
* ``sparse_points`` calibrated: Harris corners, putative matches by normalised correlation in windows,
  RANSAC fundamental matrix, triangulation with the rig's projection matrices;
* ``sparse_points`` uncalibrated: the same matches, camera matrices from F alone (P = [I|0],
  P' = [[e']ₓF | e']), projective triangulation, then the projective-to-Euclidean upgrade from five
  known 3-D points (no four coplanar) in their frame.

Frames: dense and calibrated sparse points are in the reference (left) camera frame, mm; uncalibrated
points are in the frame of the control points (the ground frame of this project's samples).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli.cameras import PinholeCamera
from ici_cli.rig import Pose


def dense_points(left: np.ndarray, right: np.ndarray, reference: PinholeCamera, other: PinholeCamera, pose: Pose,
                 *, min_disparity: float, max_disparity: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (H, W, 3) mm in the left camera frame (NaN where unmatched) and the rectified left image."""
    from ici_cli.match import MatchParameters, match_pair
    from ici_cli.pointcloud import pinhole_points
    from ici_cli.rectify.pinhole import rectify_pair, remap

    from ici_cli import progress

    stages = progress.bar(3, what="reconstructing (rectify, match, points)", unit="stage")
    rect, maps = rectify_pair(reference, other, pose)
    a, b = remap(left, maps.reference), remap(right, maps.other)
    stages.update()
    params = MatchParameters(min_disparity=float(np.floor(min_disparity)), max_disparity=float(np.ceil(max_disparity)),
                             fill=False)
    result = match_pair(a, b, params)
    stages.update()
    points = pinhole_points(result.disparity, rect)
    stages.update()
    stages.close()
    return points, a


def disparity_range(reference: PinholeCamera, other: PinholeCamera, pose: Pose, points: np.ndarray,
                    margin: float = 0.15) -> tuple[float, float]:
    """The rectified disparity range (px) that covers ``points`` (N, 3, left camera frame), widened by ``margin``."""
    from ici_cli.rectify.pinhole import baseline_px_mm, rectify_pair

    rect, _ = rectify_pair(reference, other, pose)
    f, baseline = baseline_px_mm(rect)
    depth = (np.asarray(points, np.float64) @ rect.R1.T)[:, 2]
    d = f * baseline / depth[depth > 0]
    return float(d.min() * (1 - margin)), float(d.max() * (1 + margin))


@dataclass
class SparseMatches:
    """Corresponding pixels (N, 2) in the raw left and right images and the fundamental matrix (3, 3)."""

    left: np.ndarray
    right: np.ndarray
    F: np.ndarray


def _grey(image: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def harris_matches(left: np.ndarray, right: np.ndarray, *, corners: int = 8000, quality: float = 1e-4, window: int = 11,
                   search: tuple[int, int] = (200, 24), min_ncc: float = 0.85, ransac_px: float = 0.5) -> SparseMatches:
    """Harris corners in both images, putative matches by normalised cross-correlation of ``window``² patches
    among the right corners within ``search`` (±dx, ±dy px) of the left one (best match both ways), then a
    RANSAC fundamental matrix; returns the inliers. Raises ValueError when too few matches survive."""
    import cv2

    a, b = _grey(left).astype(np.float32), _grey(right).astype(np.float32)
    found = []
    from ici_cli import progress

    for image in progress.steps((a, b), what="finding corners", unit="image", total=2):
        pts = cv2.goodFeaturesToTrack(image, corners, quality, 4, useHarrisDetector=True, k=0.04, blockSize=5)
        if pts is None or len(pts) < 8:
            raise ValueError("fewer than 8 Harris corners: the image has no texture")
        refined = np.ascontiguousarray(pts.reshape(-1, 1, 2), np.float32)  # cornerSubPix refines in place
        cv2.cornerSubPix(image, refined, (3, 3), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.01))
        pts = refined.reshape(-1, 2)
        r = window // 2 + 1
        h, w = image.shape
        found.append(pts[(pts[:, 0] >= r) & (pts[:, 1] >= r) & (pts[:, 0] < w - r - 1) & (pts[:, 1] < h - r - 1)])

    def patches(image, pts):
        r = window // 2
        ix = np.round(pts).astype(int)
        offsets = np.arange(-r, r + 1)
        rows = ix[:, 1, None, None] + offsets[None, :, None]
        cols = ix[:, 0, None, None] + offsets[None, None, :]
        p = image[rows, cols].reshape(len(pts), -1)
        p = p - p.mean(axis=1, keepdims=True)
        norm = np.linalg.norm(p, axis=1, keepdims=True)
        return p / np.maximum(norm, 1e-6), norm[:, 0] > 1e-3 * window

    pl, okl = patches(a, found[0])
    pr, okr = patches(b, found[1])
    ncc = pl @ pr.T  # (Nl, Nr)
    dx = found[1][None, :, 0] - found[0][:, None, 0]
    dy = found[1][None, :, 1] - found[0][:, None, 1]
    ncc[(np.abs(dx) > search[0]) | (np.abs(dy) > search[1]) | ~okl[:, None] | ~okr[None, :]] = -1
    best_r = np.argmax(ncc, axis=1)
    best_l = np.argmax(ncc, axis=0)
    mutual = best_l[best_r] == np.arange(len(best_r))
    good = mutual & (ncc[np.arange(len(best_r)), best_r] >= min_ncc)
    xl, xr = found[0][good], found[1][best_r[good]]
    if len(xl) < 8:
        raise ValueError(f"only {len(xl)} putative matches (need 8 for the fundamental matrix)")
    F, keep = fundamental_matrix(xl, xr, ransac_px, inliers=True)
    return SparseMatches(xl[keep], xr[keep], F)


def fundamental_matrix(left: np.ndarray, right: np.ndarray, ransac_px: float = 0.5, *, inliers: bool = False):
    """F (3, 3) with x_rightᵀ·F·x_left = 0 by USAC_ACCURATE (graph-cut RANSAC with local optimisation: a steadier
    F than plain RANSAC on the simulated lots, and the uncalibrated upgrade is sensitive to it); with
    ``inliers`` also the inlier mask."""
    import cv2

    F, mask = cv2.findFundamentalMat(np.ascontiguousarray(left, np.float64), np.ascontiguousarray(right, np.float64),
                                     cv2.USAC_ACCURATE, ransac_px, 0.9999)
    if F is None or F.shape != (3, 3):
        raise ValueError("RANSAC found no fundamental matrix")
    return (F, mask.ravel().astype(bool)) if inliers else F


def triangulate(P1: np.ndarray, P2: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Homogeneous points (N, 4) from two 3×4 cameras and pixel pairs (N, 2); OpenCV wants 2×N arrays."""
    import cv2

    X = cv2.triangulatePoints(P1, P2, np.ascontiguousarray(x1.T, np.float64), np.ascontiguousarray(x2.T, np.float64))
    return X.T


def calibrated_points(matches: SparseMatches, reference: PinholeCamera, other: PinholeCamera, pose: Pose) -> np.ndarray:
    """Points (N, 3) mm in the left camera frame: undistorted pixels triangulated with K[I|0] and K'[R|t]."""
    def normalised(camera, pixels):  # ideal image coordinates x/z, y/z (distortion removed)
        rays = camera.unproject(pixels)
        return rays[:, :2] / rays[:, 2:3]

    x1, x2 = normalised(reference, matches.left), normalised(other, matches.right)
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([pose.R, pose.t.reshape(3, 1)])
    X = triangulate(P1, P2, x1, x2)
    return X[:, :3] / X[:, 3:4]


def undistorted_pixels(camera: PinholeCamera, pixels: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) with the lens distortion removed (same K): for the uncalibrated mode when each camera's
    lens is known but the rig is not."""
    rays = camera.unproject(pixels)
    return rays[:, :2] / rays[:, 2:3] * camera.K[[0, 1], [0, 1]] + camera.K[:2, 2]


def cameras_from_fundamental(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The canonical projective pair P = [I|0], P' = [[e']ₓF | e'] (Hartley & Zisserman, result 9.14)."""
    e2 = np.linalg.svd(F.T)[2][-1]  # left null vector: Fᵀe' = 0
    ex = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]])
    return np.hstack([np.eye(3), np.zeros((3, 1))]), np.hstack([ex @ F, e2.reshape(3, 1)])


def euclidean_upgrade(projective: np.ndarray, euclidean: np.ndarray) -> np.ndarray:
    """The 4×4 homography H with X_euclidean ~ H·X_projective from five (or more) correspondences.

    ``projective`` (N, 4) homogeneous, ``euclidean`` (N, 3). Each point gives three linear equations in the
    16 entries of H (DLT); five points in general position fix its 15 degrees of freedom. Four coplanar points
    (or three collinear) leave a family of solutions: refused with ValueError.
    """
    Xp = np.asarray(projective, np.float64)
    Xe = np.asarray(euclidean, np.float64)
    if len(Xp) < 5 or len(Xp) != len(Xe):
        raise ValueError(f"the Euclidean upgrade needs five control points, got {len(Xe)}")
    from itertools import combinations

    for four in combinations(range(len(Xe)), 4):
        if _coplanar(Xe[list(four)]):
            raise ValueError("four of the control points are coplanar: the upgrade is not determined "
                                 "(choose points off the ground, e.g. on roofs)")
    # normalise both point sets (Hartley) for a well-conditioned solve
    scale = np.linalg.norm(Xe - Xe.mean(axis=0), axis=1).mean() / np.sqrt(3)
    T = np.diag([1 / scale] * 3 + [1.0])
    T[:3, 3] = -Xe.mean(axis=0) / scale
    Xp = Xp / np.linalg.norm(Xp, axis=1, keepdims=True)
    rows = []
    for p, e in zip(Xp, (Xe - Xe.mean(axis=0)) / scale):
        for k in range(3):  # e_k · (h4·p) − (h_k·p) = 0
            row = np.zeros(16)
            row[4 * k:4 * k + 4] = -p
            row[12:16] = e[k] * p
            rows.append(row)
    A = np.array(rows)
    s = np.linalg.svd(A, compute_uv=False)
    if len(Xe) == 5 and s[-2] < 1e-8 * s[0]:
        raise ValueError("the control points do not determine the upgrade (degenerate configuration)")
    H = np.linalg.svd(A)[2][-1].reshape(4, 4)
    return np.linalg.inv(T) @ H


def _coplanar(points: np.ndarray) -> bool:
    centred = points - points.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return s[-1] < 1e-3 * s[0]


def uncalibrated_points(matches: SparseMatches, control_left: np.ndarray, control_right: np.ndarray,
                        control_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) in the control points' frame and the left camera's centre there (3,), from F alone.

    ``control_left``/``control_right`` (5, 2) raw pixels of the control points, ``control_xyz`` (5, 3).
    Raw pixels are used (lens distortion unmodelled: the price of having no calibration).
    """
    # Work in normalised pixels (centred, unit spread): with raw pixels of ~1000 the canonical frame puts the
    # scene next to its plane at infinity and the five-point upgrade becomes ill-conditioned.
    both = np.vstack([matches.left, matches.right])
    centre_px, spread = both.mean(axis=0), both.std() or 1.0
    T = np.array([[1 / spread, 0, -centre_px[0] / spread], [0, 1 / spread, -centre_px[1] / spread], [0, 0, 1]])
    norm = lambda x: (np.asarray(x, np.float64) - centre_px) / spread  # noqa: E731
    P1, P2 = cameras_from_fundamental(np.linalg.inv(T).T @ matches.F @ np.linalg.inv(T))
    H = euclidean_upgrade(triangulate(P1, P2, norm(control_left), norm(control_right)), control_xyz)
    X = triangulate(P1, P2, norm(matches.left), norm(matches.right)) @ H.T
    centre = H @ np.array([0.0, 0.0, 0.0, 1.0])  # P1 = [I|0] has its centre at the projective origin
    return X[:, :3] / X[:, 3:4], centre[:3] / centre[3]
