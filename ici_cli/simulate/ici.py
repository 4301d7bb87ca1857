"""``ici``: a multi-line-scan capture of a staircase and two euro coins on a skewed transport stage.

Geometry (``docs/geometry.md``): an area sensor of which ``rows`` rows are read out, looking down at
a stage ``distance_mm`` away. Objects move by ``step_mm`` along t = normalize(sin(skew), cos(skew), t3)
per trigger (camera frame); the stage plane contains t and is rolled by ``stage_roll_deg`` about it.
Stage coordinates (a, b, h): across, along t, height towards the camera (mm), origin where the
optical axis meets the stage at trigger 0.

Outputs: the capture (L, T, W) with its sidecar, the true calibration, area-mode board images for
intrinsics and for the transport (board lying on the stage after known trigger counts,
``positions.json``), and ground truth: the height map on the stage grid and the object dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli import progress
from ici_cli.cameras import MultiLineScanCamera, PinholeCamera, Plane, stage_frame
from ici_cli.io.capture import LineScanCapture
from ici_cli.rig import Calibration, Pose
from ici_cli.simulate import Sample, register
from ici_cli.simulate.boards import Checkerboard, board_poses, render_board_views, rotation
from ici_cli.simulate.render import Hits, Material, Scene, box, cylinder, quad, to_uint8

#: euro cent coins (Blaschitz et al., AIT ICI slide 21): diameter and thickness in mm
COINS = {"10c": (19.75, 1.93), "2c": (18.75, 1.67)}


@dataclass(frozen=True)
class IciParameters:
    """Options of ``ici simulate ici`` (mm, px, degrees, grey levels)."""

    seed: int = 0
    rows: int = 9
    row_spacing_px: float = 0.0  # 0 = spread the rows over 880 px of the sensor (100 px for 9 rows)
    skew_deg: float = 2.0  # transport direction turned across the belt
    t3: float = 0.02  # transport direction's z component before normalising (stage not parallel)
    transport_sign: int = 1  # +1: the belt carries objects towards +v in the image; −1: towards −v
    # "rotated-180": the camera turned by 180° about its optical axis over the belt; "mirrored": it looks at the
    # belt through a fold mirror (or reads its columns reversed), so every image it takes is mirrored left-right
    mounting: str = "upright"
    row_order: str = "ascending"  # the capture's views in sensor-row order, or "descending"
    sensor_rows: tuple[float, ...] = ()  # the read-out rows, px, any spacing (replaces rows / row_spacing_px)
    stage_roll_deg: float = 0.5
    width: int = 448
    focal_px: float = 2000.0
    distance_mm: float = 250.0
    step_mm: float = 0.125
    step_heights_mm: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5)
    noise: float = 1.0
    distortion: float = 1.0
    lens_distortion: tuple[float, ...] = ()  # k1, k2, p1, p2, k3 of the lens (replaces the default × distortion)
    samples: int = 2  # rays per pixel across the belt (anti-aliasing)
    intrinsics_boards: int = 12
    board_tilt_deg: float = 40.0  # largest tilt of the intrinsics board views
    transport_positions: tuple[int, ...] = ()  # () = five positions over 40 mm of stage (less for longer lenses)


SENSOR = (1280, 1024)
MOUNTINGS = ("upright", "rotated-180", "mirrored")


def mirrored_camera(cam: MultiLineScanCamera) -> MultiLineScanCamera:
    """The rig as its mirrored images show it: the mirror image x → −x of the camera frame (a right-handed
    camera that sees the mirror world). Column u of the sensor becomes W − 1 − u, so cx → W − 1 − cx and the
    read-out window starts at W − offset − width; the tangential term p2 changes sign (p1 does not); the
    transport and the stage normal lose the sign of their x."""
    K = cam.camera.K.copy()
    K[0, 2] = cam.camera.image_size[0] - 1 - K[0, 2]
    k1, k2, p1, p2, k3 = (list(cam.camera.distortion) + [0.0] * 5)[:5]
    flip = np.array([-1.0, 1.0, 1.0])
    plane = Plane(cam.stage_plane.normal * flip, cam.stage_plane.distance_mm)
    return MultiLineScanCamera(PinholeCamera(K, np.array([k1, k2, p1, -p2, k3]), cam.camera.image_size),
                               cam.sensor_rows, cam.transport_direction * flip, cam.step_mm,
                               cam.camera.image_size[0] - cam.column_offset - cam.width, cam.width, plane)


def line_scan_camera(p: IciParameters) -> MultiLineScanCamera:
    """The true rig of the sample: sensor, read-out rows, transport, stage plane."""
    K = np.array([[p.focal_px * 1.0015, 0, SENSOR[0] / 2 + 2.3], [0, p.focal_px, SENSOR[1] / 2 - 1.7], [0, 0, 1]])
    if p.lens_distortion:
        if len(p.lens_distortion) != 5:
            raise ValueError(f"lens distortion needs k1,k2,p1,p2,k3 (5 numbers), got {len(p.lens_distortion)}")
        distortion = np.asarray(p.lens_distortion, np.float64)
    else:
        distortion = np.array([-0.09, 0.16, 0.0003, -0.0002, 0.0]) * p.distortion
    camera = PinholeCamera(K, distortion, SENSOR)
    if p.sensor_rows:
        rows = tuple(float(r) for r in p.sensor_rows)
        if len(rows) < 2 or len(set(rows)) != len(rows) or not all(0 <= r <= SENSOR[1] - 1 for r in rows):
            raise ValueError(f"sensor rows must be at least two different rows inside the sensor's 0..{SENSOR[1] - 1}")
        rows = tuple(sorted(rows))
    else:
        spacing = p.row_spacing_px or min(100.0, 880.0 / (p.rows - 1))
        rows = tuple(float(round(SENSOR[1] / 2 + (i - (p.rows - 1) / 2) * spacing, 3)) for i in range(p.rows))
    if p.row_order not in ("ascending", "descending"):
        raise ValueError(f"row order must be ascending or descending, got {p.row_order!r}")
    if p.row_order == "descending":
        rows = rows[::-1]
    skew = np.radians(p.skew_deg)
    if p.transport_sign not in (1, -1):
        raise ValueError(f"transport sign must be 1 or -1, got {p.transport_sign}")
    if p.mounting not in MOUNTINGS:
        raise ValueError(f"mounting must be one of {', '.join(MOUNTINGS)}, got {p.mounting!r}")
    # turned by 180° about the optical axis, the camera sees the belt's directions with x and y negated
    turn = np.array([-1.0, -1.0, 1.0]) if p.mounting == "rotated-180" else np.ones(3)
    t = np.array([np.sin(skew), p.transport_sign * np.cos(skew), p.t3]) * turn
    t /= np.linalg.norm(t)
    across = np.array([turn[0], 0, 0]) - turn[0] * t[0] * t
    across /= np.linalg.norm(across)
    # roll the stage about t: Rodrigues rotation of the across axis
    angle = np.radians(p.stage_roll_deg)
    across = across * np.cos(angle) + np.cross(t, across) * np.sin(angle) + t * (t @ across) * (1 - np.cos(angle))
    normal = np.cross(across, t)
    normal /= np.linalg.norm(normal)
    if normal[2] < 0:
        normal = -normal
    plane = Plane(normal, float(normal @ np.array([0, 0, p.distance_mm])))
    offset = (SENSOR[0] - p.width) // 2
    return MultiLineScanCamera(camera, rows, t, p.step_mm, offset, p.width, plane)


def _row_footprints(cam: MultiLineScanCamera, basis, origin) -> np.ndarray:
    """Along-stage coordinate b (mm) seen by the middle column of each row at trigger 0."""
    b = []
    for view in range(cam.n_views):
        ray = cam.row_rays(view)[cam.width // 2]
        t_hit = cam.stage_plane.distance_mm / (cam.stage_plane.normal @ ray)
        b.append(basis[1] @ (ray * t_hit - origin))
    return np.array(b)


def build_scene(p: IciParameters, cam: MultiLineScanCamera) -> tuple[Scene, dict, float, int]:
    """Stage, staircase and coins placed to pass under every row; returns scene, objects, b range, T."""
    basis, origin = stage_frame(cam)
    footprints = _row_footprints(cam, basis, origin)
    margin = 4.0
    coin_length = 2 * max(d for d, _ in COINS.values()) / 2 + 1.0
    stairs_depth = 6.0
    stairs_length = stairs_depth * len(p.step_heights_mm)
    length = coin_length + 6.0 + stairs_length
    b_front = footprints.min() - margin  # the object front reaches the first row just after trigger 0
    b_back = b_front - length
    n_triggers = int(np.ceil((footprints.max() - b_back + margin) / p.step_mm))
    # centre the objects across at mid-capture, so a skewed transport keeps them in the field
    drift = (n_triggers / 2) * p.step_mm * (cam.transport_direction @ basis[0])
    a_shift = -drift

    def to_camera(abh: np.ndarray) -> np.ndarray:
        return origin + np.asarray(abh, float) @ basis

    scene = Scene(seed=p.seed, light_direction=np.array([0.25, 0.35, 1.0]))
    stage_corners = np.array([[-200, -400, 0], [200, -400, 0], [200, 400, 0], [-200, 400, 0]], float)
    scene.add(*quad(to_camera(stage_corners)), Material(albedo=0.4, contrast=0.55, feature_mm=0.45))
    objects = {"coins": [], "steps": []}
    coin_b = b_front - coin_length / 2
    for (name, (diameter, thickness)), a in zip(COINS.items(), (-10.8, 10.6)):
        base = to_camera([a + a_shift, coin_b, 0.0])
        scene.add(*cylinder(base, basis[2], diameter / 2, thickness, segments=160),
                  Material(albedo=0.75, contrast=0.5, feature_mm=0.4))
        objects["coins"].append({"name": name, "diameter_mm": diameter, "thickness_mm": thickness,
                                 "centre_ab_mm": [a + a_shift, coin_b]})
    width = 36.0
    b0 = b_front - coin_length - 6.0
    for i, height in enumerate(p.step_heights_mm):
        b_centre = b0 - stairs_depth * (i + 0.5)
        centre = [a_shift, b_centre, height / 2]
        vertices, faces = box(centre, [width, stairs_depth, height])
        scene.add(to_camera(vertices), faces, Material(albedo=0.6, contrast=0.55, feature_mm=0.45))
        objects["steps"].append({"index": i, "height_mm": height, "a_range_mm": [a_shift - width / 2, a_shift + width / 2],
                                 "b_range_mm": [b_centre - stairs_depth / 2, b_centre + stairs_depth / 2]})
    return scene, objects, (b_back - margin, b_front + margin), n_triggers


def render_line_scan(scene: Scene, cam: MultiLineScanCamera, n_triggers: int, *, samples: int = 1,
                     keep_hits: bool = False) -> tuple[np.ndarray, list[Hits] | None]:
    """Radiance stack (L, T, W) in 0..1; with ``keep_hits`` also the pixel-centre hits of each view.

    Each pixel averages ``samples`` rays spread across its width (u ± 1/4 px for 2); the object moves
    by k·s·t at trigger k, i.e. the ray starts at -k·s·t in the object frame.
    """
    from ici_cli.cameras import unproject

    triggers = np.arange(n_triggers, dtype=np.float64)
    stack = np.empty((cam.n_views, n_triggers, cam.width), np.float32)
    all_hits = [] if keep_hits else None
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    columns = cam.sensor_columns()
    for view, row in progress.steps(enumerate(cam.sensor_rows), what="rendering", unit="row", total=cam.n_views):
        pixels = np.stack([(columns[:, None] + offsets[None, :]).ravel(), np.full(columns.size * samples, row)], 1)
        rays = unproject(cam.camera, pixels)  # (W·samples, 3)
        origins = np.repeat(cam.ray_origin(triggers), rays.shape[0], axis=0)
        directions = np.tile(rays, (n_triggers, 1))
        radiance, hits = scene.render(origins, directions)
        stack[view] = radiance.reshape(n_triggers, cam.width, samples).mean(axis=2)
        if keep_hits:
            centre = unproject(cam.camera, np.stack([columns, np.full(columns.size, row)], 1))
            all_hits.append(scene.cast(np.repeat(cam.ray_origin(triggers), columns.size, axis=0),
                                       np.tile(centre, (n_triggers, 1))))
    return stack, all_hits


def height_map_gt(p: IciParameters, objects: dict, b_range: tuple[float, float],
                  a_half_width: float) -> tuple[np.ndarray, dict]:
    """Heights (mm) on a regular stage grid (a across = columns, b along = rows), step_mm per cell."""
    spacing = p.step_mm
    a = np.arange(-a_half_width, a_half_width + 1e-9, spacing)
    b = np.arange(b_range[0], b_range[1] + 1e-9, spacing)
    A, B = np.meshgrid(a, b)
    heights = np.zeros(A.shape, np.float32)
    for step in objects["steps"]:
        (a0, a1), (b0, b1) = step["a_range_mm"], step["b_range_mm"]
        heights[(A >= a0) & (A < a1) & (B >= b0) & (B < b1)] = step["height_mm"]
    for coin in objects["coins"]:
        ca, cb = coin["centre_ab_mm"]
        heights[(A - ca) ** 2 + (B - cb) ** 2 <= (coin["diameter_mm"] / 2) ** 2] = coin["thickness_mm"]
    grid = {"a0_mm": float(a[0]), "b0_mm": float(b[0]), "spacing_mm": spacing,
            "axes": "row = along transport b (mm), column = across a (mm); value = height above stage (mm)"}
    return heights, grid


def field_zoom(p: IciParameters) -> float:
    """How much narrower the rig's field of view on the stage is than the sample's (f = 2000 px at 250 mm), at least 1."""
    return max(1.0, p.focal_px / 2000.0 * 250.0 / p.distance_mm)


def stage_square_mm(p: IciParameters) -> float:
    """The calibration board's square (mm) for the rig ``p``: 8 mm for the sample's field of view or a wider one,
    smaller in proportion for a narrower one, so that the board and its travel on the stage stay inside it."""
    return 8.0 / field_zoom(p)


def transport_positions(p: IciParameters) -> tuple[int, ...]:
    """Trigger counts of the board-on-stage views: ``p.transport_positions``, or five over 40 mm of stage at
    f = 2000 px and 250 mm (the sample's 0 … 320 triggers of 0.125 mm), over proportionally less for a narrower
    field, so that the board stays whole in the image at every position."""
    if p.transport_positions:
        return tuple(int(k) for k in p.transport_positions)
    travel_mm = 40.0 / field_zoom(p)
    last = int(round(travel_mm / p.step_mm))
    return tuple(int(round(last * i / 4)) for i in range(5))


@register("ici", IciParameters)
def simulate_ici(p: IciParameters) -> Sample:
    rng = np.random.default_rng(p.seed)
    cam = line_scan_camera(p)
    scene, objects, b_range, n_triggers = build_scene(p, cam)
    radiance, _ = render_line_scan(scene, cam, n_triggers, samples=p.samples)
    capture = LineScanCapture(to_uint8(radiance, rng, noise=p.noise), cam.sensor_rows, cam.column_offset)
    calibration = Calibration({}, {}, {"ici": cam}, {"source": "ici simulate ici (true parameters)", "seed": p.seed})
    sample = Sample("ici", calibration)
    sample.captures["capture.tif"] = capture
    half_width = p.width / 2 * p.distance_mm / p.focal_px
    heights, grid = height_map_gt(p, objects, b_range, half_width)
    sample.maps["ground_truth/height_map.tif"] = heights

    # calibration captures in area mode: the full sensor, no line read-out
    # a board as large in the image whatever the lens: a longer focal length takes a smaller board (8 mm squares
    # at f = 2000 px, 4 mm at 4000) and moves it less, as a narrow-field rig's board must fit its field
    # (a shorter lens holds the 8 mm board nearer instead)
    zoom, near = field_zoom(p), min(1.0, p.focal_px / 2000.0)
    board = Checkerboard((9, 6), stage_square_mm(p))
    sensor_pose = {"sensor": Pose.identity()}
    intrinsics = board_poses(rng, board, count=p.intrinsics_boards, distance_mm=(210 * near, 290 * near),
                             look_at=[0, 0, 1], tilt_deg=p.board_tilt_deg, spread_mm=32 * near / zoom)
    sample.images.update(render_board_views(board, intrinsics, {"sensor": cam.camera}, sensor_pose, rng,
                                            noise=p.noise, seed=p.seed + 11, folder="calibration_images/intrinsics"))
    basis, origin = stage_frame(cam)
    w, h = board.size_mm
    m = board.square_mm
    # the board lies on the stage (its face at h = 0), long side across, centred 20 mm upstream
    # board x = across, y = along, z = into the stage (-up); (across, along, up) is left-handed, so this
    # triple is a proper rotation
    board_R = np.stack([basis[0], basis[1], -basis[2]], axis=1)
    # turned a few degrees on the stage, as a board laid by hand is: edges aligned with the pixel grid
    # would bias the corner refinement the same way in every image
    board_R = board_R @ rotation(0, 0, 7.0)
    stage_triggers = transport_positions(p)
    # the travel centred on the optical axis
    travel = (max(stage_triggers) + min(stage_triggers)) * cam.step_mm / 2
    centre = origin + np.array([0.0, -travel, 0.0]) @ basis
    start = Pose(board_R, centre - board_R @ np.array([w / 2 - m, h / 2 - m, 0.0]))
    moved = [Pose(start.R, start.t + k * cam.step_mm * cam.transport_direction) for k in stage_triggers]
    images = render_board_views(board, moved, {"sensor": cam.camera}, sensor_pose, rng, noise=p.noise,
                                seed=p.seed + 13, folder="calibration_images/transport")
    positions = {}
    for index, (k, image) in enumerate(zip(stage_triggers, images.values())):
        sample.images[f"calibration_images/transport/stage_{index:02d}.png"] = image
        positions[f"stage_{index:02d}.png"] = int(k)
    sample.documents["calibration_images/transport/positions.json"] = {
        "units": "triggers", "positions": positions,
        "note": "board lying on the stage; image name -> trigger count at which it was taken"}
    sample.documents["ground_truth/objects.json"] = {
        "kind": "ici",
        "parameters": {k: (list(v) if isinstance(v, tuple) else v) for k, v in p.__dict__.items()},
        "board": board.to_dict(),
        "board_poses_intrinsics": [{"R": q.R.tolist(), "t": q.t.tolist()} for q in intrinsics],
        "stage_frame": {"basis_rows_across_along_up": basis.tolist(), "origin_mm": origin.tolist()},
        "height_map_grid": grid,
        "objects": objects,
        "n_triggers": n_triggers,
    }
    if p.mounting == "mirrored":
        _mirror(sample, p)
    sample.summary = {"views": cam.n_views, "triggers": n_triggers, "width": cam.width,
                      "skew_deg": p.skew_deg, "step_heights_mm": list(p.step_heights_mm),
                      "board_square_mm": stage_square_mm(p),
                      "coin_thickness_mm": {c["name"]: c["thickness_mm"] for c in objects["coins"]}}
    return sample


def _mirror(sample: Sample, p: IciParameters) -> None:
    """Turn the sample of an upright rig into what a mirrored one records: every image reversed left-right, the
    true calibration the mirrored rig's (:func:`mirrored_camera`), and the ground truth in the stage frame that
    calibration gives, whose across axis a runs the other way (a → −a)."""
    for name, capture in sample.captures.items():
        cam = sample.calibration.line_scan_cameras["ici"]
        sample.captures[name] = LineScanCapture(np.ascontiguousarray(capture.images[..., ::-1]), capture.sensor_rows,
                                                cam.camera.image_size[0] - capture.column_offset - capture.images.shape[2])
    for name, image in sample.images.items():
        sample.images[name] = np.ascontiguousarray(image[:, ::-1])
    mirrored = mirrored_camera(sample.calibration.line_scan_cameras["ici"])
    sample.calibration = Calibration({}, {}, {"ici": mirrored}, dict(sample.calibration.info, mounting="mirrored"))
    truth = sample.documents["ground_truth/objects.json"]
    for step in truth["objects"]["steps"]:
        a0, a1 = step["a_range_mm"]
        step["a_range_mm"] = [-a1, -a0]
    for coin in truth["objects"]["coins"]:
        coin["centre_ab_mm"] = [-coin["centre_ab_mm"][0], coin["centre_ab_mm"][1]]
    basis, origin = stage_frame(mirrored)
    truth["stage_frame"] = {"basis_rows_across_along_up": basis.tolist(), "origin_mm": origin.tolist()}
    grid = truth["height_map_grid"]
    heights = sample.maps["ground_truth/height_map.tif"]
    grid["a0_mm"] = -(grid["a0_mm"] + (heights.shape[1] - 1) * grid["spacing_mm"])
    sample.maps["ground_truth/height_map.tif"] = np.ascontiguousarray(heights[:, ::-1])
