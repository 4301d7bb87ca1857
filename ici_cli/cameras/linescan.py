"""The multi-line-scan camera over a transport stage (Blaschitz et al., AIT ICI; ``docs/geometry.md``).

An area sensor of which only a few rows v_1..v_L are read out at every trigger. Objects ride a stage
that moves them by ``step_mm`` along the unit vector ``transport_direction`` t (camera frame) per trigger:
a point at X (camera frame, trigger 0) is at X + k·s·t at trigger k. Row i over triggers k = 0..T-1
builds one 2-D image (k down, u across); the L images form the light-field stack.

Frames and units: camera frame x right, y down, z forward, mm. Sensor pixels (u, v) in px. Capture
column c is sensor column c + ``column_offset``. Triggers k are counted from 0 (first recorded line).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli.cameras.pinhole import PinholeCamera, project, unproject


@dataclass(frozen=True, eq=False)
class Plane:
    """The plane {X : normal·X = distance_mm} in the camera frame.

    ``normal`` is a unit vector pointing away from the camera (into the stage), so ``distance_mm`` > 0
    for a plane in front of the camera and the height of a point above the plane (towards the camera)
    is ``distance_mm - normal·X``.
    """

    normal: np.ndarray
    distance_mm: float

    def __post_init__(self) -> None:
        normal = np.asarray(self.normal, dtype=np.float64).ravel()
        if normal.shape != (3,) or not np.all(np.isfinite(normal)):
            raise ValueError("stage plane normal: expected 3 finite numbers")
        if abs(np.linalg.norm(normal) - 1) > 1e-6:
            raise ValueError(f"stage plane normal must be a unit vector (norm {np.linalg.norm(normal):.6f})")
        object.__setattr__(self, "normal", normal / np.linalg.norm(normal))
        object.__setattr__(self, "distance_mm", float(self.distance_mm))

    def height_mm(self, points: np.ndarray) -> np.ndarray:
        """Height (mm) above the plane, towards the camera, of points (N, 3)."""
        return self.distance_mm - np.asarray(points, dtype=np.float64) @ self.normal


def stage_basis(transport_direction: np.ndarray, plane: Plane) -> np.ndarray:
    """Rows (across, along, up): the stage axes in the camera frame, shape (3, 3).

    ``along`` is the transport direction, ``up`` the stage normal towards the camera and ``across`` =
    up × along (≈ +x for an ideal rig with t = +y). Note the triple is left-handed; stage coordinates
    (a, b, h) = basis @ (X - origin) are used for height maps, where that does not matter.
    """
    along = np.asarray(transport_direction, dtype=np.float64)
    up = -plane.normal
    along = along - (along @ up) * up  # numerical safety: the stage plane contains t
    along /= np.linalg.norm(along)
    across = np.cross(up, along)
    return np.stack([across, along, up])


def stage_frame(camera: MultiLineScanCamera) -> tuple[np.ndarray, np.ndarray]:
    """Stage basis rows (across, along, up) and origin: the stage point on the optical axis (camera frame, mm)."""
    plane = camera.stage_plane
    if plane is None:
        raise ValueError("the camera has no stage plane")
    axis = np.array([0.0, 0.0, 1.0])
    return stage_basis(camera.transport_direction, plane), axis * plane.distance_mm / (plane.normal @ axis)


@dataclass(frozen=True, eq=False)
class MultiLineScanCamera:
    """An area camera read out as a few sensor rows, plus its transport.

    Attributes
    ----------
    camera : PinholeCamera
        The area sensor (K, distortion, full sensor size) in px.
    sensor_rows : tuple of float
        v_1..v_L, the sensor rows read out, in px (top = 0).
    transport_direction : ndarray, shape (3,)
        Unit vector t in the camera frame: objects move by ``step_mm``·t per trigger.
    step_mm : float
        Transport per trigger, mm.
    column_offset : int
        Sensor column of capture column 0.
    width : int
        Capture width W in px (0 = sensor width minus the offset).
    stage_plane : Plane or None
        The stage surface in the camera frame (contains t, so it is the same at every trigger).
    """

    camera: PinholeCamera
    sensor_rows: tuple[float, ...]
    transport_direction: np.ndarray
    step_mm: float
    column_offset: int = 0
    width: int = 0
    stage_plane: Plane | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.transport_direction, dtype=np.float64).ravel()
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError("transport_direction: expected 3 finite numbers")
        if abs(np.linalg.norm(t) - 1) > 1e-6:
            raise ValueError(f"transport_direction must be a unit vector (norm {np.linalg.norm(t):.6f})")
        if not (np.isfinite(self.step_mm) and self.step_mm > 0):
            raise ValueError(f"step_mm must be positive, got {self.step_mm}")
        rows = tuple(float(v) for v in self.sensor_rows)
        if len(rows) < 2:
            raise ValueError("sensor_rows: at least two rows are needed")
        if len(set(rows)) != len(rows):
            raise ValueError("sensor_rows: rows must be distinct")
        object.__setattr__(self, "transport_direction", t / np.linalg.norm(t))
        object.__setattr__(self, "sensor_rows", rows)
        object.__setattr__(self, "step_mm", float(self.step_mm))
        width = int(self.width) or self.camera.image_size[0] - int(self.column_offset)
        object.__setattr__(self, "width", width)

    @property
    def n_views(self) -> int:
        return len(self.sensor_rows)

    def sensor_columns(self) -> np.ndarray:
        """Sensor column (px) of each capture column, shape (W,)."""
        return np.arange(self.width, dtype=np.float64) + self.column_offset

    def row_rays(self, view: int) -> np.ndarray:
        """Unit ray directions (W, 3) of capture columns on sensor row ``view`` (camera frame)."""
        columns = self.sensor_columns()
        pixels = np.stack([columns, np.full_like(columns, self.sensor_rows[view])], axis=1)
        return unproject(self.camera, pixels)

    def ray_origin(self, trigger: np.ndarray | float) -> np.ndarray:
        """Camera centre at trigger k in the object frame of trigger 0, shape (..., 3) mm.

        The object moves by +k·s·t, which is the camera moving by -k·s·t relative to the object.
        """
        k = np.asarray(trigger, dtype=np.float64)
        return -k[..., None] * self.step_mm * self.transport_direction

    def image_of(self, points: np.ndarray, trigger: np.ndarray | float) -> np.ndarray:
        """Sensor pixels (N, 2) of object points (N, 3) (camera frame at trigger 0) at trigger k."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        moved = points + np.asarray(trigger, dtype=np.float64).reshape(-1, 1) * self.step_mm * self.transport_direction
        return project(self.camera, moved)

    def track(self, points: np.ndarray, *, iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
        """Where object points are recorded: trigger k and capture column, each shape (L, N).

        For each sensor row v_i solves v(P + k·s·t) = v_i for the (fractional) trigger k by Newton's
        method on the distorted projection, then reads the column there. Points that never cross a row
        come back as NaN.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = points.shape[0]
        fx, fy = self.camera.focal_px
        cx, cy = self.camera.principal_point
        t, s = self.transport_direction, self.step_mm
        triggers = np.full((self.n_views, n), np.nan)
        columns = np.full((self.n_views, n), np.nan)
        h = 1e-3  # triggers; the projection is smooth, a central difference is exact to ~1e-9 px
        for i, row in enumerate(self.sensor_rows):
            # start from the distortion-free solution of (row - cy)(Z + k s tz) = fy (Y + k s ty)
            a = (row - cy) / fy
            denominator = s * (t[1] - a * t[2])
            with np.errstate(divide="ignore", invalid="ignore"):
                k = (a * points[:, 2] - points[:, 1]) / denominator
            for _ in range(iterations):
                v0 = self.image_of(points, k)[:, 1]
                dv = (self.image_of(points, k + h)[:, 1] - self.image_of(points, k - h)[:, 1]) / (2 * h)
                with np.errstate(divide="ignore", invalid="ignore"):
                    step = (v0 - row) / dv
                k = k - step
                if np.nanmax(np.abs(step), initial=0.0) < 1e-10:
                    break
            uv = self.image_of(points, k)
            ok = np.abs(uv[:, 1] - row) < 1e-6
            triggers[i, ok] = k[ok]
            columns[i, ok] = uv[ok, 0] - self.column_offset
        return triggers, columns
