"""``stereo``: a calibrated, unrectified stereo pair with lens distortion, its board images and GT.

The rig: left camera = world frame (mm), right camera ``baseline_mm`` to the right with a small
rotation and its own distortion. The scene: a textured back wall, a floor, boxes, a cylinder and a
slanted panel between 0.9 and 3 m. Ground truth: the left depth map (raw, distorted view) and an ideal
rectified pair rendered directly (pinhole, no distortion, rows aligned) with its exact disparity
(x_right = x_left − d) and non-occlusion mask, so that the matcher can be scored without calibration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli.cameras import PinholeCamera
from ici_cli.rig import Calibration, Pose, Rig, StereoPair
from ici_cli.simulate import Sample, register
from ici_cli.simulate.boards import Checkerboard, board_poses, render_board_views, rotation
from ici_cli.simulate.render import Material, Scene, box, cylinder, quad, render_pinhole, to_uint8


@dataclass(frozen=True)
class StereoParameters:
    """Options of ``ici simulate stereo`` (lengths mm, image sizes px, noise in grey levels)."""

    seed: int = 0
    width: int = 640
    height: int = 480
    focal_px: float = 600.0
    baseline_mm: float = 100.0
    noise: float = 1.0
    boards: int = 10
    distortion: float = 1.0  # scales the default lens distortion; 0 = ideal lens
    samples: int = 2  # rays per pixel along each axis (anti-aliasing)


def rectifying_rotation(baseline_direction: np.ndarray) -> np.ndarray:
    """Rotation (rows = new x, y, z) that turns the reference frame so x runs along the baseline.

    The minimal turn of the optical axis (Fusiello's choice): new y ⟂ (old z, baseline), new z = x × y.
    """
    e1 = np.asarray(baseline_direction, float) / np.linalg.norm(baseline_direction)
    e2 = np.cross([0.0, 0.0, 1.0], e1)
    e2 /= np.linalg.norm(e2)
    e3 = np.cross(e1, e2)
    return np.stack([e1, e2, e3])


def disparity_from_depth(depth: np.ndarray, focal_px: float, baseline_mm: float) -> np.ndarray:
    """d = f·B/Z (px) for a rectified pair; NaN where depth is NaN."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return (focal_px * baseline_mm / depth).astype(np.float32)


def non_occluded(disparity_ref: np.ndarray, disparity_other: np.ndarray, *, tolerance: float = 0.5) -> np.ndarray:
    """Pixels of the reference view that the other view also sees (left-right check of exact GT).

    ``disparity_other`` is the other view's own disparity map (its pixel x sees the point of reference
    pixel x + d). A reference pixel counts when the other view's disparity at x − d, at the floor or
    the ceiling of the sub-pixel position, agrees within ``tolerance`` px.
    """
    height, width = disparity_ref.shape
    x = np.arange(width)[None, :] - disparity_ref
    ok = np.isfinite(x) & (x >= 0) & (x <= width - 1)
    xs = np.where(ok, x, 0)
    rows = np.repeat(np.arange(height)[:, None], width, axis=1)
    best = np.full(disparity_ref.shape, np.inf)
    for column in (np.floor(xs).astype(int), np.ceil(xs).astype(int)):
        other = disparity_other[rows, column]
        best = np.minimum(best, np.where(np.isfinite(other), np.abs(other - disparity_ref), np.inf))
    return ok & (best < tolerance)


def stereo_scene(seed: int, texture_scale: float = 1.0) -> Scene:
    """Back wall, floor, boxes, a cylinder and a slanted panel in the left camera's frame (mm).

    ``texture_scale`` enlarges the texture for low-resolution cameras so it stays band-limited.
    """
    rng = np.random.default_rng(seed + 101)
    scene = Scene(seed=seed)
    tex = dict(contrast=0.45, feature_mm=10.0 * texture_scale)  # ~2 px at the wall
    scene.add(*quad([[-4000, -3000, 3000], [4000, -3000, 3000], [4000, 900, 3000], [-4000, 900, 3000]]),
              Material(albedo=0.55, **tex))
    scene.add(*quad([[-4000, 900, 600], [4000, 900, 600], [4000, 900, 3000], [-4000, 900, 3000]]),
              Material(albedo=0.45, **tex))
    for _ in range(4):
        centre = [rng.uniform(-900, 900), rng.uniform(-300, 500), rng.uniform(1300, 2500)]
        size = rng.uniform(250, 550, 3)
        scene.add(*box(centre, size, rotation(0, rng.uniform(-35, 35), 0)),
                  Material(albedo=rng.uniform(0.4, 0.7), **tex))
    scene.add(*cylinder([rng.uniform(-500, 500), 900, 1800], [0, -1, 0], 180, 900),
              Material(albedo=0.6, **tex))
    panel = rotation(0, 50, 0)
    corners = np.array([[-250, -200, 0], [250, -200, 0], [250, 200, 0], [-250, 200, 0]]) @ panel.T + [-300, -350, 1100]
    scene.add(*quad(corners), Material(albedo=0.65, **tex))
    return scene


def rectified_pair_gt(scene: Scene, camera: PinholeCamera, reference: Pose, other_centre: np.ndarray, *,
                      rng: np.random.Generator, noise: float, samples: int) -> dict[str, np.ndarray]:
    """Render an ideal rectified pair from the reference camera centre and another centre.

    ``reference`` is camera_from_world of the reference camera; the pair is rotated so that its
    baseline is the rectified x axis. Returns images, exact disparity, non-occlusion mask, depth.
    """
    centre = reference.centre
    baseline = np.asarray(other_centre, float) - centre
    B = float(np.linalg.norm(baseline))
    world_R = reference.R
    direction_ref = world_R @ baseline / B
    R_rect = rectifying_rotation(direction_ref)
    R = R_rect @ world_R
    left_pose = Pose(R, -R @ centre)
    right_pose = Pose(R, -R @ np.asarray(other_centre, float))
    out = {}
    renders = {}
    for name, pose in (("reference", left_pose), ("other", right_pose)):
        radiance, depth = render_pinhole(scene, camera, pose, samples=samples)
        renders[name] = (radiance, depth)
    f = camera.K[0, 0]
    disparities = {}
    for name, (radiance, depth) in renders.items():
        img = to_uint8(radiance, rng, noise=noise)
        disp = disparity_from_depth(depth, f, B)
        out[name] = img
        disparities[name] = disp
        if name == "reference":
            out["depth"] = depth
    out["disparity"] = disparities["reference"]
    # the other view's own disparity sees the reference at x + d
    out["nonocc"] = non_occluded(disparities["reference"], disparities["other"])
    out["rotation"] = R_rect
    out["baseline_mm"] = B
    return out


def default_distortion(scale: float, which: int) -> np.ndarray:
    base = [np.array([-0.16, 0.09, 0.0006, -0.0004, -0.01]), np.array([-0.13, 0.06, -0.0005, 0.0003, 0.0])]
    return base[which] * scale


@register("stereo", StereoParameters)
def simulate_stereo(p: StereoParameters) -> Sample:
    rng = np.random.default_rng(p.seed)
    K_left = np.array([[p.focal_px * 1.002, 0, p.width / 2 + 3.5], [0, p.focal_px, p.height / 2 - 2.5], [0, 0, 1]])
    K_right = np.array([[p.focal_px * 0.997, 0, p.width / 2 - 4.0], [0, p.focal_px * 0.999, p.height / 2 + 1.5],
                        [0, 0, 1]])
    left = PinholeCamera(K_left, default_distortion(p.distortion, 0), (p.width, p.height))
    right = PinholeCamera(K_right, default_distortion(p.distortion, 1), (p.width, p.height))
    R_right = rotation(0.3, -1.2, 0.2)
    right_centre = np.array([p.baseline_mm, 0.6, -0.8])
    poses = {"left": Pose.identity(), "right": Pose(R_right, -R_right @ right_centre)}
    rig = Rig("left", poses, {"main": StereoPair("left", "right")})
    calibration = Calibration({"left": left, "right": right}, {"stereo": rig}, {},
                              {"source": "ici simulate stereo (true parameters)", "seed": p.seed})
    scene = stereo_scene(p.seed, max(1.0, 600.0 / p.focal_px))  # features ~2 px at any resolution
    sample = Sample("stereo", calibration)
    for name, camera in (("left", left), ("right", right)):
        radiance, depth = render_pinhole(scene, camera, poses[name], samples=p.samples)
        sample.images[f"{name}.png"] = to_uint8(radiance, rng, noise=p.noise)
        if name == "left":
            sample.maps["ground_truth/depth_left.tif"] = depth

    ideal = PinholeCamera(np.array([[p.focal_px, 0, p.width / 2 - 0.5], [0, p.focal_px, p.height / 2 - 0.5],
                                    [0, 0, 1]]), np.zeros(5), (p.width, p.height))
    gt = rectified_pair_gt(scene, ideal, poses["left"], right_centre, rng=rng, noise=p.noise, samples=p.samples)
    sample.images["ground_truth/rectified/left.png"] = gt["reference"]
    sample.images["ground_truth/rectified/right.png"] = gt["other"]
    sample.maps["ground_truth/rectified/disparity.tif"] = gt["disparity"]
    sample.images["ground_truth/rectified/nonocc.png"] = gt["nonocc"].astype(np.uint8) * 255

    board = Checkerboard((9, 6), 30.0)
    board_list = board_poses(rng, board, count=p.boards, distance_mm=(520, 900),
                             look_at=[p.baseline_mm / 2, 0, 1000], tilt_deg=30, spread_mm=170)
    sample.images.update(render_board_views(board, board_list, {"left": left, "right": right}, poses, rng,
                                            noise=p.noise, seed=p.seed + 7))
    valid = np.isfinite(gt["disparity"])
    sample.documents["ground_truth/scene.json"] = {
        "kind": "stereo",
        "parameters": p.__dict__,
        "board": board.to_dict(),
        "board_poses": [{"R": pose.R.tolist(), "t": pose.t.tolist()} for pose in board_list],
        "rectified": {
            "K": ideal.K.tolist(), "R_left": gt["rotation"].tolist(), "baseline_mm": gt["baseline_mm"],
            "convention": "x_right = x_left - d; disparity = f*B/Z; nonocc.png 255 = seen by both views",
            "disparity_range_px": [float(np.nanmin(gt["disparity"])), float(np.nanmax(gt["disparity"]))],
        },
    }
    sample.summary = {
        "images": 2, "board_views": len(board_list),
        "disparity_range_px": [round(float(np.nanmin(gt["disparity"][valid])), 2),
                               round(float(np.nanmax(gt["disparity"][valid])), 2)],
        "nonocc_fraction": round(float(gt["nonocc"].mean()), 3),
    }
    return sample
