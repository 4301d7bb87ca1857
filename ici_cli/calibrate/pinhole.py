"""Pinhole cameras and rigs from board detections: per-camera calibration, then stereo with the
intrinsics fixed (joint refinement optional, guarded), per-view errors and outlier rejection."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ici_cli.calibrate.boards import Detection
from ici_cli.cameras import PinholeCamera
from ici_cli.rig import Pose, Rig, StereoPair

log = logging.getLogger(__name__)


class CalibrationFailed(ValueError):
    """Too few usable views, or a result that fails its sanity check."""


@dataclass
class CameraCalibration:
    """Intrinsics of one camera and how well they explain its views."""

    camera: PinholeCamera
    rms_px: float
    per_view_rms_px: dict[str, float]
    rejected: dict[str, str] = field(default_factory=dict)
    board_poses: dict[str, Pose] = field(default_factory=dict)  # camera_from_board per view
    distortion_model: str = "k1 k2 p1 p2 k3"  # the terms that were fitted (the others fixed at 0)
    coverage: "SensorCoverage | None" = None


@dataclass(frozen=True)
class SensorCoverage:
    """Where on the sensor the board's corners were seen (px), and how far out in the field of view.

    ``rows`` and ``columns`` are the ranges of the corners' pixel coordinates; ``field_radius`` the largest
    normalised image radius |(x/z, y/z)| they reached, against ``sensor_radius`` at the sensor's corners.
    """

    rows: tuple[float, float]
    columns: tuple[float, float]
    field_radius: float
    sensor_radius: float

    def covers_rows(self, rows, *, margin_px: float = 0.0) -> bool:
        """Whether corners were seen on every row of ``rows`` (to within ``margin_px``)."""
        return min(rows) >= self.rows[0] - margin_px and max(rows) <= self.rows[1] + margin_px

    def describe(self) -> str:
        return (f"corners on rows {self.rows[0]:.0f}–{self.rows[1]:.0f}, columns {self.columns[0]:.0f}–"
                f"{self.columns[1]:.0f}, {100 * self.field_radius / self.sensor_radius:.0f} % of the field radius")


#: distortion models from the fullest to the simplest: (terms fitted, OpenCV flags fixing the others at 0)
DISTORTION_MODELS = (("k1 k2 p1 p2 k3", 0), ("k1 k2 p1 p2", "CALIB_FIX_K3"), ("k1 p1 p2", ("CALIB_FIX_K2", "CALIB_FIX_K3")))


def _flags(names) -> int:
    import cv2

    if not names:
        return 0
    return int(np.bitwise_or.reduce([getattr(cv2, n) for n in ((names,) if isinstance(names, str) else names)]))


def radial_is_monotone(camera: PinholeCamera, radius: float, *, samples: int = 400) -> bool:
    """Whether the radial distortion r·(1 + k1 r² + k2 r⁴ + k3 r⁶) increases over 0 … ``radius`` (normalised):
    a model that folds back maps two field angles onto one pixel and cannot be inverted there."""
    k = np.zeros(5)
    k[: min(5, camera.distortion.size)] = camera.distortion[:5]
    r = np.linspace(0.0, radius, samples)
    distorted = r * (1 + k[0] * r**2 + k[1] * r**4 + k[4] * r**6)
    return bool(np.all(np.diff(distorted) > 0))


def sensor_coverage(camera: PinholeCamera, detections: list[Detection]) -> SensorCoverage:
    """Where the detections' corners lie on the sensor and in the field of view (normalised radius)."""
    from ici_cli.cameras import unproject

    pixels = np.concatenate([d.pixels.reshape(-1, 2) for d in detections])
    rays = unproject(camera, pixels)
    field = np.hypot(rays[:, 0] / rays[:, 2], rays[:, 1] / rays[:, 2])
    w, h = camera.image_size
    K = camera.K
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    sensor = np.hypot((corners[:, 0] - K[0, 2]) / K[0, 0], (corners[:, 1] - K[1, 2]) / K[1, 1]).max()
    return SensorCoverage((float(pixels[:, 1].min()), float(pixels[:, 1].max())),
                          (float(pixels[:, 0].min()), float(pixels[:, 0].max())), float(np.nanmax(field)), float(sensor))


@dataclass
class PairCalibration:
    """Relative pose of two cameras: X_other = R · X_reference + t (mm)."""

    pose: Pose
    rms_px: float
    per_view_rms_px: dict[str, float]
    frames: list[str]
    joint: bool = False

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.pose.t))


def _arrays(detections: list[Detection]):
    objects = [d.points.astype(np.float32).reshape(-1, 1, 3) for d in detections]
    images = [d.pixels.astype(np.float32).reshape(-1, 1, 2) for d in detections]
    return objects, images


def calibrate_camera(detections: dict[str, Detection], *, flags: int = 0, reject_factor: float = 3.0,
                     reject_floor_px: float = 1.0, min_views: int = 3) -> CameraCalibration:
    """Intrinsics and distortion (k1, k2, p1, p2, k3) from board detections keyed by view name.

    Views whose RMS reprojection error exceeds ``max(reject_factor × median, reject_floor_px)`` are
    dropped one at a time (worst first) and the camera recalibrated, while at least ``min_views``
    remain; the report names every rejected view and why.
    """
    import cv2

    names = sorted(detections)
    if len(names) < min_views:
        raise CalibrationFailed(f"the board was found in {len(names)} views; at least {min_views} are needed")
    sizes = {detections[n].image_size for n in names}
    if len(sizes) > 1:
        raise CalibrationFailed(f"views differ in size: {sorted(sizes)}")
    size = sizes.pop()
    rejected: dict[str, str] = {}
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    while True:
        objects, images = _arrays([detections[n] for n in names])
        rms, K, dist, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(
            objects, images, size, None, None, flags=flags, criteria=criteria)
        per_view = per_view.ravel()
        worst = int(np.argmax(per_view))
        limit = max(reject_factor * float(np.median(per_view)), reject_floor_px)
        if per_view[worst] <= limit or len(names) <= min_views:
            break
        rejected[names[worst]] = f"reprojection error {per_view[worst]:.2f} px > {limit:.2f} px"
        log.info("rejected view %s: %s", names[worst], rejected[names[worst]])
        names.pop(worst)
    model = "k1 k2 p1 p2 k3" if not flags else "as the flags ask"
    if not flags:
        # fit only what the views determine: the simplest model that explains them as well as the fullest, and
        # never one whose radial distortion folds back inside the sensor
        objects, images = _arrays([detections[n] for n in names])
        full_rms = float(rms)
        sensor_radius = sensor_coverage(PinholeCamera(K, dist.ravel()[:5], size), [detections[n] for n in names]).sensor_radius
        fits = []
        for terms, fixed in DISTORTION_MODELS:
            fit = (rms, K, dist, rvecs, tvecs, per_view) if not fixed else None
            if fit is None:
                r, k_, d_, rv, tv, _, _, pv = cv2.calibrateCameraExtended(objects, images, size, None, None,
                                                                          flags=_flags(fixed), criteria=criteria)
                fit = (r, k_, d_, rv, tv, pv.ravel())
            fits.append((terms, fit))
        # the Bayesian information criterion: a term is worth fitting when it lowers n·ln(RSS) by more than ln n
        # (n residual coordinates); a narrow field of view leaves r⁶ (and k3) undetermined, and a fitted k3 of
        # 19 then bends the model wherever the views did not reach. A model whose radial distortion folds
        # back inside the sensor is never taken.
        n = 2 * sum(len(detections[name].pixels) for name in names)
        monotone = [(terms, fit) for terms, fit in fits
                    if radial_is_monotone(PinholeCamera(fit[1], fit[2].ravel()[:5], size), sensor_radius)]

        def bic(item):
            terms, fit = item
            return n * np.log(max(fit[0], 1e-12) ** 2) + len(terms.split()) * np.log(n)

        chosen = min(monotone, key=bic) if monotone else fits[-1]
        model, (rms, K, dist, rvecs, tvecs, per_view) = chosen
        log.info("distortion model %s (RMS %.4f px; the fullest model %.4f px)", model, rms, full_rms)
    poses = {n: Pose(cv2.Rodrigues(r)[0], t.ravel()) for n, r, t in zip(names, rvecs, tvecs)}
    camera = PinholeCamera(K, dist.ravel()[:5], size)
    return CameraCalibration(camera, float(rms), {n: float(e) for n, e in zip(names, np.ravel(per_view))}, rejected,
                             poses, model, sensor_coverage(camera, [detections[n] for n in names]))


def _common(a: Detection, b: Detection) -> tuple[Detection, Detection] | None:
    """The corners both views found (ChArUco boards may be partly hidden), same order."""
    if a.ids.shape == b.ids.shape and np.array_equal(a.ids, b.ids):
        return a, b
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if common.size < 6:
        return None
    return (Detection(a.pixels[ia], a.points[ia], common, a.image_size),
            Detection(b.pixels[ib], b.points[ib], common, b.image_size))


def calibrate_pair(reference: dict[str, Detection], other: dict[str, Detection], reference_camera: PinholeCamera,
                   other_camera: PinholeCamera, *, joint: bool = False, reject_factor: float = 3.0,
                   reject_floor_px: float = 1.0, min_views: int = 3) -> tuple[PairCalibration, dict[str, str],
                                                                              PinholeCamera, PinholeCamera]:
    """Pose of ``other`` relative to ``reference`` from the frames both saw, intrinsics fixed.

    With ``joint`` the intrinsics are refined too, but the joint result is kept only if it does not
    move the baseline by more than 2 % or raise the RMS (a joint run has converged to a wrong baseline
    before); otherwise the fixed-intrinsics result stands. Returns the pair, the rejected
    frames, and the (possibly refined) cameras.
    """
    import cv2

    frames = sorted(set(reference) & set(other))
    pairs = {}
    for f in frames:
        common = _common(reference[f], other[f])
        if common is not None:
            pairs[f] = common
    frames = sorted(pairs)
    if len(frames) < min_views:
        raise CalibrationFailed(f"both cameras saw the board in {len(frames)} frames; at least {min_views} are needed")
    rejected: dict[str, str] = {}
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)

    def run(names, flags, cam_a, cam_b):
        objects, images_a = _arrays([pairs[n][0] for n in names])
        _, images_b = _arrays([pairs[n][1] for n in names])
        R = np.eye(3)
        T = np.zeros((3, 1))
        rms, K1, D1, K2, D2, R, T, _, _, _, _, per_view = cv2.stereoCalibrateExtended(
            objects, images_a, images_b, cam_a.K.copy(), cam_a.distortion.copy(), cam_b.K.copy(),
            cam_b.distortion.copy(), cam_a.image_size, R, T, flags=flags, criteria=criteria)
        return rms, K1, D1, K2, D2, R, T, per_view.reshape(len(names), 2)

    names = list(frames)
    turned: dict[str, tuple[Detection, Detection]] = {}  # frames tried with the other view's corners turned
    while True:
        rms, _, _, _, _, R, T, per_view = run(names, cv2.CALIB_FIX_INTRINSIC, reference_camera, other_camera)
        view_rms = np.sqrt((per_view**2).mean(axis=1))
        worst = int(np.argmax(view_rms))
        limit = max(reject_factor * float(np.median(view_rms)), reject_floor_px)
        if view_rms[worst] <= limit or len(names) <= min_views:
            break
        frame = names[worst]
        if frame not in turned:
            # a chessboard has no up: one camera may list its corners from the opposite corner of the board
            # (the grid turned by 180°, a frame off by tens of pixels); tried once with the order reversed
            a, b = pairs[frame]
            turned[frame] = pairs[frame]
            pairs[frame] = (a, Detection(np.ascontiguousarray(b.pixels[::-1]), b.points, b.ids, b.image_size))
            continue
        pairs[frame] = turned[frame]  # turning did not fit either
        rejected[frame] = f"stereo reprojection error {view_rms[worst]:.2f} px > {limit:.2f} px"
        names.pop(worst)
    kept_turned = [f for f in names if f in turned]
    if kept_turned:
        log.info("frames %s: the other camera's chessboard corners taken in reverse order (the board turned by "
                 "180° between the detections)", ", ".join(kept_turned))
    result = PairCalibration(Pose(R, T.ravel()), float(rms), {n: float(e) for n, e in zip(names, view_rms)}, names)
    cam_a, cam_b = reference_camera, other_camera
    if joint:
        j = run(names, cv2.CALIB_USE_INTRINSIC_GUESS, reference_camera, other_camera)
        joint_pose = Pose(j[5], j[6].ravel())
        change = abs(np.linalg.norm(joint_pose.t) - result.baseline_mm) / result.baseline_mm
        if change <= 0.02 and j[0] <= result.rms_px * 1.0001:
            size = reference_camera.image_size
            cam_a = PinholeCamera(j[1], j[2].ravel()[:5], size)
            cam_b = PinholeCamera(j[3], j[4].ravel()[:5], other_camera.image_size)
            view_rms = np.sqrt((j[7] ** 2).mean(axis=1))
            result = PairCalibration(joint_pose, float(j[0]), {n: float(e) for n, e in zip(names, view_rms)},
                                     names, joint=True)
        else:
            log.warning("joint refinement rejected (baseline changed %.1f %%, RMS %.3f vs %.3f px); "
                        "keeping the fixed-intrinsics result", 100 * change, j[0], result.rms_px)
    return result, rejected, cam_a, cam_b


def default_pairs(cameras: list[str]) -> dict[str, tuple[str, str]]:
    """Named pairs of a rig: (reference, right) = horizontal, (reference, bottom) = vertical for a 2×2
    rig named that way; otherwise the reference with each other camera, 'main' for a single pair."""
    reference = cameras[0]
    others = cameras[1:]
    if set(others) >= {"right", "bottom"}:
        return {"horizontal": (reference, "right"), "vertical": (reference, "bottom")}
    if len(others) == 1:
        return {"main": (reference, others[0])}
    return {f"{reference}-{o}": (reference, o) for o in others}


@dataclass
class RigCalibration:
    """Everything ``calibrate_rig`` found, for the calibration file and the report."""

    cameras: dict[str, CameraCalibration]
    pairs: dict[str, PairCalibration]
    rig: Rig
    rejected_pairs: dict[str, dict[str, str]]
    final_cameras: dict[str, PinholeCamera]


def calibrate_rig(detections: dict[str, dict[str, Detection]], pairs: dict[str, tuple[str, str]], *,
                  joint: bool = False, reject_factor: float = 3.0) -> RigCalibration:
    """Calibrate every camera, then every named pair; poses relative to the first pair's reference.

    ``detections`` maps camera name → frame name → detection; the first camera is the reference.
    """
    names = list(detections)
    reference = names[0]
    singles = {n: calibrate_camera(detections[n], reject_factor=reject_factor) for n in names}
    finals = {n: singles[n].camera for n in names}
    results, rejected = {}, {}
    poses = {reference: Pose.identity()}
    for pair_name, (a, b) in pairs.items():
        pair, dropped, cam_a, cam_b = calibrate_pair(detections[a], detections[b], finals[a], finals[b], joint=joint,
                                                     reject_factor=reject_factor)
        results[pair_name], rejected[pair_name] = pair, dropped
        finals[a], finals[b] = cam_a, cam_b
        if a == reference:
            poses[b] = pair.pose
        elif b == reference:
            poses[a] = pair.pose.inverse()
        elif a in poses:
            poses[b] = pair.pose.compose(poses[a])
    missing = [n for n in names if n not in poses]
    if missing:
        raise CalibrationFailed(f"no pair links camera(s) {', '.join(missing)} to the reference {reference}")
    rig = Rig(reference, poses, {name: StereoPair(a, b) for name, (a, b) in pairs.items()})
    return RigCalibration(singles, results, rig, rejected, finals)
