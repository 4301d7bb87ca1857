"""``orthogonal``: a 2×2 rig (reference, right, bottom) looking at thin horizontal and vertical structures.

The failure case of single-baseline stereo (Meier et al. 2014): a structure parallel to a pair's baseline has
no texture along the epipolar line, so that pair matches it wrongly with a good score, while the
perpendicular pair sees it well. Structures are uniform (no texture), the background is textured.

The rig is built aligned: identical ideal cameras with parallel axes, the right camera ``baseline_mm``
along +x and the bottom camera ``baseline_mm`` along +y (down), so the raw images are already
rectified for both pairs. Conventions: horizontal pair x_right = x_ref − d; vertical pair
y_bottom = y_ref − d (transpose both images to match it as a horizontal pair); both GT maps are in the
reference image's orientation, d = f·B/Z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli.cameras import PinholeCamera
from ici_cli.rig import Calibration, Pose, Rig, StereoPair
from ici_cli.simulate import Sample, register
from ici_cli.simulate.boards import Checkerboard, board_poses, render_board_views
from ici_cli.simulate.render import Material, Scene, box, cylinder, quad, render_pinhole, to_uint8
from ici_cli.simulate.stereo import disparity_from_depth, non_occluded


@dataclass(frozen=True)
class OrthogonalParameters:
    """Options of ``ici simulate orthogonal`` (mm, px, grey levels)."""

    seed: int = 0
    width: int = 512
    height: int = 384
    focal_px: float = 500.0
    baseline_mm: float = 120.0
    noise: float = 1.0
    boards: int = 12
    samples: int = 2


def orthogonal_scene(seed: int, texture_scale: float = 1.0) -> tuple[Scene, set[int], set[int]]:
    """Textured wall and ground; uniform power lines, rails (horizontal) and fence posts (vertical).

    ``texture_scale`` enlarges the texture for low-resolution cameras so it stays band-limited.
    """
    rng = np.random.default_rng(seed + 202)
    scene = Scene(seed=seed, light_direction=np.array([0.2, 0.5, 1.0]))
    tex = dict(contrast=0.5, feature_mm=18.0 * texture_scale)  # ~2 px at the wall
    # no ground plane: seen at a grazing angle its texture aliases differently in the two views of
    # the vertical pair, which no real matcher could resolve either
    scene.add(*quad([[-6000, -4000, 5000], [6000, -4000, 5000], [6000, 4000, 5000], [-6000, 4000, 5000]]),
              Material(albedo=0.55, **tex))
    horizontal, vertical = set(), set()
    uniform = dict(contrast=0.0)
    # power lines: thin cylinders across the whole view at varied heights and depths
    for i in range(3):
        z = rng.uniform(2200, 3200)
        y = -900 + 350 * i + rng.uniform(-60, 60)
        horizontal.add(scene.add(*cylinder([-5000, y, z], [1, 0.0, 0], 12 + 6 * i, 10000, segments=24),
                                 Material(albedo=0.12 + 0.05 * i, **uniform)))
    # a rail: a flat horizontal bar
    horizontal.add(scene.add(*box([0, 560, 2000], [9000, 45, 30]), Material(albedo=0.85, **uniform)))
    # fence: vertical posts (fail in the vertical pair) with two horizontal rails
    z_fence = 1600.0
    for x in np.arange(-1100, 1101, 275):
        vertical.add(scene.add(*box([x + rng.uniform(-20, 20), 150, z_fence], [30, 1000, 30]),
                               Material(albedo=0.8, **uniform)))
    for y in (-100, 400):
        horizontal.add(scene.add(*box([0, y, z_fence + 25], [2600, 25, 20]), Material(albedo=0.2, **uniform)))
    return scene, horizontal, vertical


@register("orthogonal", OrthogonalParameters)
def simulate_orthogonal(p: OrthogonalParameters) -> Sample:
    rng = np.random.default_rng(p.seed)
    K = np.array([[p.focal_px, 0, p.width / 2 - 0.5], [0, p.focal_px, p.height / 2 - 0.5], [0, 0, 1]])
    camera = PinholeCamera(K, np.zeros(5), (p.width, p.height))
    cameras = {name: PinholeCamera(K, np.zeros(5), (p.width, p.height)) for name in ("reference", "right", "bottom")}
    centres = {"reference": np.zeros(3), "right": np.array([p.baseline_mm, 0, 0]),
               "bottom": np.array([0, p.baseline_mm, 0])}
    poses = {name: Pose(np.eye(3), -c) for name, c in centres.items()}
    rig = Rig("reference", poses, {"horizontal": StereoPair("reference", "right"),
                                   "vertical": StereoPair("reference", "bottom")})
    calibration = Calibration(cameras, {"orthogonal": rig}, {},
                              {"source": "ici simulate orthogonal (true parameters)", "seed": p.seed})
    # texture features stay ~2 px wide whatever the resolution (default: 500 px focal length)
    scene, horizontal, vertical = orthogonal_scene(p.seed, max(1.0, 500.0 / p.focal_px))
    sample = Sample("orthogonal", calibration)
    depths = {}
    for name in cameras:
        radiance, depth = render_pinhole(scene, camera, poses[name], samples=p.samples)
        sample.images[f"{name}.png"] = to_uint8(radiance, rng, noise=p.noise)
        depths[name] = depth
    # which structure every reference pixel centre sees
    from ici_cli.simulate.render import pinhole_rays

    origin, rays = pinhole_rays(camera, poses["reference"])
    geometry = scene.cast(origin, rays).geometry.reshape(p.height, p.width)
    d = {name: disparity_from_depth(depth, p.focal_px, p.baseline_mm) for name, depth in depths.items()}
    sample.maps["ground_truth/depth_reference.tif"] = depths["reference"]
    sample.maps["ground_truth/disparity_horizontal.tif"] = d["reference"]
    sample.maps["ground_truth/disparity_vertical.tif"] = d["reference"]
    nonocc_h = non_occluded(d["reference"], d["right"])
    nonocc_v = non_occluded(d["reference"].T, d["bottom"].T).T
    sample.images["ground_truth/nonocc_horizontal.png"] = nonocc_h.astype(np.uint8) * 255
    sample.images["ground_truth/nonocc_vertical.png"] = nonocc_v.astype(np.uint8) * 255
    h_mask = np.isin(geometry, list(horizontal))
    v_mask = np.isin(geometry, list(vertical))
    sample.images["ground_truth/horizontal_structures.png"] = h_mask.astype(np.uint8) * 255
    sample.images["ground_truth/vertical_structures.png"] = v_mask.astype(np.uint8) * 255

    board = Checkerboard((9, 6), 40.0)
    board_list = board_poses(rng, board, count=p.boards, distance_mm=(550, 950),
                             look_at=[p.baseline_mm / 2, p.baseline_mm / 2, 1000], tilt_deg=40, spread_mm=160)
    sample.images.update(render_board_views(board, board_list, cameras, poses, rng, noise=p.noise,
                                            seed=p.seed + 7))
    sample.documents["ground_truth/scene.json"] = {
        "kind": "orthogonal",
        "parameters": p.__dict__,
        "board": board.to_dict(),
        "board_poses": [{"R": pose.R.tolist(), "t": pose.t.tolist()} for pose in board_list],
        "conventions": {
            "horizontal": "x_right = x_reference - d, d = f*B/Z",
            "vertical": "y_bottom = y_reference - d, d = f*B/Z; transpose both images to match as horizontal",
            "structures": "horizontal_structures.png / vertical_structures.png: 255 where the reference "
                          "pixel sees a uniform thin structure parallel to that pair's baseline",
        },
    }
    sample.summary = {
        "images": 3, "board_views": len(board_list),
        "disparity_range_px": [round(float(np.nanmin(d["reference"])), 2), round(float(np.nanmax(d["reference"])), 2)],
        "horizontal_structure_px": int(h_mask.sum()), "vertical_structure_px": int(v_mask.sum()),
    }
    return sample


def plane_triplet(width: int = 200, height: int = 160, seed: int = 3, noise: float = 1.0):
    """A textured slanted plane (disparity 6 … 13 px, no structures) seen by the reference, a camera to its right
    and one below it with equal baselines: ``right(x − d, y) = bottom(x, y − d) = reference(x, y)``.

    Returns (reference, right, bottom, disparity (H, W) float32 px). The views are Lanczos resamplings of one
    blurred random texture (the disparity at each view pixel solved by fixed-point iteration), rounded to 8 bits
    with Gaussian noise of ``noise`` grey levels. Both pairs see the plane equally well, so a fusion's response
    to one camera made worse (ici_cli.simulate.radiometry.ONE_CAMERA_WORSE) is measured on its own.
    """
    import cv2

    rng = np.random.default_rng(seed)
    pad = 40
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (height + 2 * pad, width + 2 * pad)).astype(np.float32), (0, 0), 1.2)
    texture = np.clip(texture - texture.mean() + 128, 0, 255)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    disparity = (6 + 4 * xx / width + 3 * yy / height).astype(np.float32)

    def render(along_x: bool):
        xs, ys = xx.copy(), yy.copy()
        for _ in range(20):
            if along_x:
                xs = xx + cv2.remap(disparity, xs, yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            else:
                ys = yy + cv2.remap(disparity, xx, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return cv2.remap(texture, xs + pad, ys + pad, cv2.INTER_LANCZOS4)

    def camera(values):
        return np.clip(np.round(values + rng.normal(0, noise, values.shape)), 0, 255).astype(np.uint8)

    return camera(texture[pad:pad + height, pad:pad + width]), camera(render(True)), camera(render(False)), disparity
