"""``parking``: a scale model of a parking lot seen obliquely from above by a calibrated stereo pair.

Ground frame (mm): x along the rows of spaces, y into the lot, z up; z = 0 is the asphalt. Two rows
of spaces face each other across a lane; box-shaped cars (body + cabin) of varied sizes stand in
some spaces, and from the high oblique viewpoint the near row hides much of the far row (Wah's
car-on-car occlusion). The calibration's rig carries the ``ground`` frame
(X_reference = R · X_ground + t), so a spaces file in the ground frame can be used directly.

Outputs: the raw pair, the true calibration, ``spaces.json`` (prisms with permit classes), the true
occupancy, five control points with their pixels (for the uncalibrated upgrade) and an ideal
rectified pair with exact disparity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli.cameras import PinholeCamera
from ici_cli.rig import Calibration, Pose, Rig, StereoPair
from ici_cli.simulate import Sample, register
from ici_cli.simulate.boards import rotation
from ici_cli.simulate.render import Material, Scene, box, quad, render_pinhole, to_uint8
from ici_cli.simulate.stereo import rectified_pair_gt


@dataclass(frozen=True)
class ParkingParameters:
    """Options of ``ici simulate parking`` (mm, px, grey levels)."""

    seed: int = 0
    width: int = 1280
    height: int = 720
    focal_px: float = 1600.0
    baseline_mm: float = 30.0
    spaces_per_row: int = 8
    occupancy: float = 0.6  # probability that a space holds a car
    noise: float = 1.0
    samples: int = 2
    space_width_mm: float = 30.0
    space_length_mm: float = 60.0
    lane_mm: float = 70.0
    prism_height_mm: float = 25.0
    camera_height_mm: float = 300.0
    camera_offset_mm: tuple[float, float] = (-150.0, -250.0)  # from the lot's first corner, on the ground


def look_at(centre: np.ndarray, target: np.ndarray) -> Pose:
    """camera_from_ground for a camera at ``centre`` looking at ``target`` with the ground's z up."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Pose(R, -R @ centre)


def lot_layout(p: ParkingParameters) -> list[dict]:
    """The spaces: id, permit class, four ground corners (counter-clockwise seen from above)."""
    spaces = []
    w, length = p.space_width_mm, p.space_length_mm
    for row, (y0, permit) in enumerate(((0.0, "faculty"), (length + p.lane_mm, "student"))):
        for i in range(p.spaces_per_row):
            x0 = i * w
            corners = [[x0, y0, 0.0], [x0 + w, y0, 0.0], [x0 + w, y0 + length, 0.0], [x0, y0 + length, 0.0]]
            spaces.append({"id": f"{'AB'[row]}{i + 1}", "permit": permit, "corners": corners,
                           "height_mm": p.prism_height_mm})
    return spaces


def parking_scene(p: ParkingParameters, spaces: list[dict], rng: np.random.Generator) -> tuple[Scene, dict, list]:
    """Asphalt with painted lines and cars; returns scene, occupancy by id, and car roof corners."""
    scene = Scene(seed=p.seed, light_direction=np.array([0.3, 0.5, -1.0]))
    w, length = p.space_width_mm, p.space_length_mm
    total_x = p.spaces_per_row * w
    segments = []
    for y0 in (0.0, length + p.lane_mm):
        for i in range(p.spaces_per_row + 1):
            segments.append((i * w, y0, i * w, y0 + length))
    segments.append((0.0, 0.0, total_x, 0.0))
    segments.append((0.0, 2 * length + p.lane_mm, total_x, 2 * length + p.lane_mm))
    scene.add(*quad([[-400, -600, 0], [total_x + 400, -600, 0], [total_x + 400, 800, 0], [-400, 800, 0]]),
              Material(albedo=0.3, contrast=0.5, feature_mm=1.2, pattern="lines", local_from_world=Pose.identity(),
                       segments=tuple(segments), line_width_mm=1.5, paint_albedo=0.85))
    occupancy, roofs = {}, []
    for space in spaces:
        occupied = bool(rng.random() < p.occupancy)
        occupancy[space["id"]] = "occupied" if occupied else "vacant"
        if not occupied:
            continue
        corners = np.array(space["corners"])
        centre = corners.mean(axis=0) + [rng.uniform(-2, 2), rng.uniform(-3, 3), 0]
        body = np.array([rng.uniform(19, 24), rng.uniform(44, 52), rng.uniform(11, 15)])
        turn = rotation(0, 0, rng.uniform(-5, 5))
        albedo = rng.uniform(0.35, 0.8)
        scene.add(*box(centre + [0, 0, body[2] / 2], body, turn), Material(albedo=albedo, contrast=0.45, feature_mm=1.0))
        cabin = np.array([body[0] * 0.85, body[1] * rng.uniform(0.45, 0.6), rng.uniform(7, 10)])
        cabin_centre = centre + turn @ np.array([0, rng.uniform(-4, 4), 0]) + [0, 0, body[2] + cabin[2] / 2]
        scene.add(*box(cabin_centre, cabin, turn), Material(albedo=albedo * 0.8, contrast=0.45, feature_mm=1.0))
        for sx, sy in ((-0.5, -0.5), (0.5, 0.5)):
            roofs.append(cabin_centre + turn @ (np.array([sx, sy, 0]) * cabin) + np.array([0, 0, cabin[2] / 2]))
    return scene, occupancy, roofs


def _visible(scene: Scene, pose: Pose, point: np.ndarray) -> bool:
    centre = pose.centre
    direction = point - centre
    distance = np.linalg.norm(direction)
    hits = scene.cast(centre, (direction / distance)[None])
    return bool(abs(float(hits.t[0]) - distance) < 0.05)


@register("parking", ParkingParameters)
def simulate_parking(p: ParkingParameters) -> Sample:
    rng = np.random.default_rng(p.seed)
    spaces = lot_layout(p)
    scene, occupancy, roofs = parking_scene(p, spaces, rng)
    total_x = p.spaces_per_row * p.space_width_mm
    lot_centre = np.array([total_x / 2, p.space_length_mm + p.lane_mm / 2, 0.0])
    # a corner viewpoint: the view runs diagonally along the rows, so cars hide their neighbours
    left_centre = np.array([p.camera_offset_mm[0], p.camera_offset_mm[1], p.camera_height_mm])
    left_pose = look_at(left_centre, lot_centre)
    K = np.array([[p.focal_px, 0, p.width / 2 + 2.0], [0, p.focal_px * 1.001, p.height / 2 - 3.0], [0, 0, 1]])
    left = PinholeCamera(K, np.array([-0.05, 0.02, 0, 0, 0]), (p.width, p.height))
    right = PinholeCamera(K.copy(), np.array([-0.045, 0.018, 0, 0, 0]), (p.width, p.height))
    R_lr = rotation(0.2, -0.8, 0.1)
    right_in_left = np.array([p.baseline_mm, 0.3, 0.2])
    rig_poses = {"left": Pose.identity(), "right": Pose(R_lr, -R_lr @ right_in_left)}
    camera_from_ground = {"left": left_pose, "right": rig_poses["right"].compose(left_pose)}
    rig = Rig("left", rig_poses, {"main": StereoPair("left", "right")}, {"ground": left_pose})
    calibration = Calibration({"left": left, "right": right}, {"parking": rig}, {},
                              {"source": "ici simulate parking (true parameters)", "seed": p.seed})
    sample = Sample("parking", calibration)
    for name, camera in (("left", left), ("right", right)):
        radiance, _ = render_pinhole(scene, camera, camera_from_ground[name], samples=p.samples, with_depth=False)
        sample.images[f"{name}.png"] = to_uint8(radiance, rng, noise=p.noise)

    ideal = PinholeCamera(np.array([[p.focal_px, 0, p.width / 2 - 0.5], [0, p.focal_px, p.height / 2 - 0.5],
                                    [0, 0, 1]]), np.zeros(5), (p.width, p.height))
    right_centre_ground = camera_from_ground["right"].centre
    gt = rectified_pair_gt(scene, ideal, left_pose, right_centre_ground, rng=rng, noise=p.noise, samples=p.samples)
    sample.images["ground_truth/rectified/left.png"] = gt["reference"]
    sample.images["ground_truth/rectified/right.png"] = gt["other"]
    sample.maps["ground_truth/rectified/disparity.tif"] = gt["disparity"]
    sample.images["ground_truth/rectified/nonocc.png"] = gt["nonocc"].astype(np.uint8) * 255

    sample.documents["spaces.json"] = {
        "format": "ici-spaces", "version": 1, "units": "mm", "frame": "ground",
        "frame_note": "x along the rows, y into the lot, z up; z = 0 is the ground; the calibration's "
                      "rig 'parking' has this frame as frames.ground",
        "spaces": spaces,
    }
    sample.documents["ground_truth/occupancy.json"] = {"status": occupancy}
    # five control points, no four coplanar: three ground corners far apart and two roof corners
    candidates = [np.array(c, float) for c in ([0, 0, 0], [total_x, 0, 0], [total_x, 2 * p.space_length_mm + p.lane_mm, 0],
                                              [0, 2 * p.space_length_mm + p.lane_mm, 0])]
    ground = [c for c in candidates if all(_visible(scene, camera_from_ground[n], c) for n in ("left", "right"))][:3]
    roof = [c for c in roofs if all(_visible(scene, camera_from_ground[n], c) for n in ("left", "right"))]
    roof = sorted(roof, key=lambda c: -c[2])[:1] + sorted(roof, key=lambda c: c[0])[:1]
    points = ground + roof
    control = []
    for index, point in enumerate(points):
        pixels = {name: cam.project(camera_from_ground[name].apply(point[None]))[0].tolist()
                  for name, cam in (("left", left), ("right", right))}
        control.append({"id": index + 1, "ground_mm": point.tolist(), "pixels": pixels})
    sample.documents["ground_truth/control_points.json"] = {
        "units": "mm (ground frame) and px (raw images)", "points": control}
    counts = {"faculty": 0, "student": 0}
    for space in spaces:
        if occupancy[space["id"]] == "vacant":
            counts[space["permit"]] += 1
    sample.summary = {"spaces": len(spaces), "occupied": sum(v == "occupied" for v in occupancy.values()),
                      "vacant_by_permit": counts, "control_points": len(control)}
    return sample
