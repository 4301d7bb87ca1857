"""Calibration boards: a checkerboard mesh in varied poses, rendered into every camera of a rig."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli import progress

from ici_cli.rig import Pose
from ici_cli.simulate.render import Scene, render_box, to_uint8


@dataclass(frozen=True)
class Checkerboard:
    """A printed checkerboard: ``inner_corners`` (columns, rows) as OpenCV counts them, squares in mm.

    Board frame: x along the columns, y along the rows, z into the board (so z = 0 is the printed
    face); the first inner corner is at (square_mm, square_mm); a white margin of one square surrounds
    the (columns + 1) × (rows + 1) squares.
    """

    inner_corners: tuple[int, int] = (9, 6)
    square_mm: float = 30.0

    @property
    def squares(self) -> tuple[int, int]:
        return self.inner_corners[0] + 1, self.inner_corners[1] + 1

    @property
    def size_mm(self) -> tuple[float, float]:
        """Printed size including the margin."""
        return (self.squares[0] + 2) * self.square_mm, (self.squares[1] + 2) * self.square_mm

    def corners(self) -> np.ndarray:
        """Inner corners in the board frame (N, 3), OpenCV's order (row by row), mm."""
        cols, rows = self.inner_corners
        yy, xx = np.mgrid[1 : rows + 1, 1 : cols + 1]
        return np.stack([xx.ravel(), yy.ravel(), np.zeros(cols * rows)], axis=1) * self.square_mm

    def to_dict(self) -> dict:
        return {"type": "chessboard", "inner_corners": list(self.inner_corners), "square_mm": self.square_mm}

    def outline(self, world_from_board: Pose, per_edge: int = 64) -> np.ndarray:
        """Points along the printed board's border (world frame, mm), (4·per_edge, 3)."""
        w, h = self.size_mm
        m = self.square_mm
        corners = np.array([[-m, -m], [w - m, -m], [w - m, h - m], [-m, h - m], [-m, -m]])
        s = np.linspace(0, 1, per_edge, endpoint=False)[:, None]
        edges = [a + s * (b - a) for a, b in zip(corners[:-1], corners[1:])]
        points = np.concatenate(edges)
        return world_from_board.apply(np.column_stack([points, np.zeros(len(points))]))

    def radiance(self, world_from_board: Pose, origin: np.ndarray, directions: np.ndarray,
                 lighting: Scene) -> np.ndarray:
        """Radiance (N,) of world-frame rays from ``origin`` that meet the board alone (0 where they miss it):
        the printed squares (0.08 / 0.92) and their white margin under the ``lighting`` scene's light, the ray
        intersected with the board's plane in closed form (a ray cast per sample would cost several times more)."""
        R, t = world_from_board.R, world_from_board.t
        along = np.asarray(directions, np.float64) @ R  # each ray's direction in the board frame
        start = R.T @ (np.asarray(origin, np.float64) - t)  # the rays' origin in the board frame
        with np.errstate(divide="ignore", invalid="ignore"):
            distance = -start[2] / along[:, 2]  # to the board's face, z = 0
        m = self.square_mm
        x = (start[0] + distance * along[:, 0]) / m  # board coordinates in squares
        y = (start[1] + distance * along[:, 1]) / m
        columns, rows = self.squares
        # the printed board: the squares and a margin of one square around them
        on_board = np.isfinite(distance) & (distance > 0) & (x >= -1) & (x < columns + 1) & (y >= -1) & (y < rows + 1)
        dark = (np.floor(x) + np.floor(y)) % 2 == 0
        dark &= (x >= 0) & (x < columns) & (y >= 0) & (y < rows)
        albedo = np.where(dark, 0.08, 0.92)
        light = lighting.light_direction / np.linalg.norm(lighting.light_direction)
        # Lambertian, two-sided (the normal turned towards the viewer), as Scene.shade
        n_dot_l = float(R[:, 2] @ light)
        diffuse = np.clip(np.where(along[:, 2] > 0, n_dot_l, -n_dot_l), 0, None)
        shade = lighting.ambient + (1 - lighting.ambient) * diffuse
        return np.where(on_board, albedo * shade, 0.0).astype(np.float32)


def _bounding_box(camera, points_camera: np.ndarray, margin: int = 3) -> tuple[int, int, int, int]:
    """Pixel box (x0, y0, x1, y1) that holds the projection of the points (camera frame), clipped."""
    pixels = camera.project(points_camera)
    pixels = pixels[np.all(np.isfinite(pixels), axis=1)]
    width, height = camera.image_size
    if pixels.size == 0:
        return 0, 0, 0, 0
    x0, y0 = np.floor(pixels.min(axis=0)).astype(int) - margin
    x1, y1 = np.ceil(pixels.max(axis=0)).astype(int) + margin + 1
    return max(0, x0), max(0, y0), min(width, x1), min(height, y1)


def rotation(rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
    """Rotation matrix R = Rz · Ry · Rx from angles in degrees."""
    rx, ry, rz = np.radians([rx_deg, ry_deg, rz_deg])
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def board_poses(rng: np.random.Generator, board: Checkerboard, *, count: int, distance_mm: tuple[float, float],
                look_at: np.ndarray, tilt_deg: float = 30.0, spread_mm: float = 0.0) -> list[Pose]:
    """Varied board poses (world_from_board) facing the camera at the world origin.

    The board centre lies near ``look_at`` scaled to a random distance, shifted by up to ``spread_mm``;
    tilts up to ``tilt_deg`` about x and y and any small in-plane turn make the poses informative for
    calibration (not all parallel to the sensor).
    """
    poses = []
    w, h = board.size_mm
    m = board.square_mm
    centre_local = np.array([w / 2 - m, h / 2 - m, 0.0])
    direction = np.asarray(look_at, float) / np.linalg.norm(look_at)
    for _ in range(count):
        distance = rng.uniform(*distance_mm)
        centre = direction * distance + rng.uniform(-spread_mm, spread_mm, 3) * np.array([1, 1, 0.3])
        R = rotation(rng.uniform(-tilt_deg, tilt_deg), rng.uniform(-tilt_deg, tilt_deg), rng.uniform(-15, 15))
        poses.append(Pose(R, centre - R @ centre_local))
    return poses


def render_board_views(board: Checkerboard, poses: list[Pose], cameras: dict, camera_poses: dict[str, Pose],
                       rng: np.random.Generator, *, noise: float, seed: int, samples: int = 2,
                       edge_samples: int = 8,
                       folder: str = "calibration_images") -> dict[str, np.ndarray]:
    """Render each board pose into each camera; returns images keyed ``folder/CAMERA_NN.png``.

    Pixels an edge of the board crosses are rendered with ``edge_samples``² samples (the rest with ``samples``²):
    the corners are what calibration measures, and few point samples per pixel shift them (see render_pinhole).

    ``camera_poses`` are camera_from_world; the board is rendered alone in front of a black
    background (its white margin separates it, as on a real capture against a dark room).
    """
    from concurrent.futures import ThreadPoolExecutor

    lighting = Scene()  # the scenes' default light and ambient share

    def render_one(index: int) -> dict[str, np.ndarray]:
        # the board alone against a black background: only the pixels its outline can reach are cast
        outline = board.outline(poses[index])
        images = {}
        for name, camera in cameras.items():
            box = _bounding_box(camera, camera_poses[name].apply(outline))
            images[name] = render_box(lambda origin, directions: board.radiance(poses[index], origin, directions,
                                                                                lighting),
                                      camera, camera_poses[name], box, samples=samples, edge_samples=edge_samples)
        return images

    # Open3D and most NumPy kernels release the GIL: two threads use both cores
    with ThreadPoolExecutor(max_workers=2) as pool:
        radiances = list(progress.steps(pool.map(render_one, range(len(poses))), what="rendering boards",
                                        unit="view", total=len(poses)))
    images = {}
    for index, per_camera in enumerate(radiances):  # noise drawn in a fixed order: reproducible
        for name, radiance in per_camera.items():
            images[f"{folder}/{name}_{index + 1:02d}.png"] = to_uint8(radiance, rng, noise=noise)
    return images
