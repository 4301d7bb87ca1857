"""From the disparity of a rectified multi-line-scan stack to 3-D points and a height map (docs/geometry.md).

The rectified reference view at (trigger k, column j) sees a point at depth Z' (virtual frame) with
Z' = Z'_stage(j) − d · fy · s / unit, d the disparity in triggers per unit baseline. Across the belt the
image is perspective: X' = Z' · (u'_j − cu) / f; along it the sampling is the step s per trigger: the
point at trigger k is at Y' = Z' · (v'_ref(j) − cv) / fy and was at X_k − k·s·t at trigger 0 (the object
moves by s along t per trigger; y' = ±t, whichever keeps the virtual image unmirrored). Camera-frame points
are Rᵀ · (X', Y', Z'); heights are measured from the stage plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli.cameras import MultiLineScanCamera, stage_frame
from ici_cli.rectify.linescan import LineScanRectification


def line_scan_points(disparity: np.ndarray, rectification: LineScanRectification) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points at trigger 0, (T, W', 3) mm, and heights above the stage, (T, W') mm.

    ``disparity`` is the reference view's disparity (T, W') in triggers per unit baseline (NaN = none),
    as ``ici match --views rectified.tif --vertical`` writes it. The geometry is the one the
    rectification assumed (``rectification.camera``): for an uncalibrated rectification an ideal rig,
    so that its heights are what an uncalibrated system would report.
    """
    camera = rectification.camera
    K = camera.camera.K
    f, fy, cu, cv = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    triggers, width = disparity.shape
    if width != rectification.u_virtual.size:
        raise ValueError(f"the disparity map is {width} columns wide but the rectification has "
                         f"{rectification.u_virtual.size}")
    ref = rectification.reference_view
    depth = rectification.stage_depth[None, :] - disparity * (fy * camera.step_mm / rectification.unit_px)
    # the point at trigger 0 is depth · Rᵀ(x'_j, y'_j, 1) − k·s·t, linear in depth and k: rotate the column's
    # direction once instead of every point (Rᵀ · p for row vectors is p @ R)
    direction = np.stack([(rectification.u_virtual - cu) / f, (rectification.v_virtual[ref] - cv) / fy,
                          np.ones(width)], axis=-1) @ rectification.rotation
    along = -camera.step_mm * np.asarray(camera.transport_direction, np.float64)  # X_0 = X_k − k·s·t
    k = np.arange(triggers, dtype=np.float64)[:, None, None]
    # in place: NumPy's broadcast of a length-3 last axis is 8× slower than these two passes
    points = np.empty((triggers, width, 3))
    np.multiply(depth[..., None], direction[None], out=points)
    points += k * along
    plane = camera.stage_plane
    heights = plane.distance_mm - (depth * (direction @ plane.normal)[None, :]
                                   + k[..., 0] * float(along @ plane.normal))
    return points, heights


@dataclass(frozen=True)
class HeightMap:
    """Heights (mm, NaN = no point) on a regular stage grid.

    Row r, column c is the cell centred at stage coordinates a = a0 + c·spacing (across),
    b = b0 + r·spacing (along the transport), in mm from ``origin`` (camera frame) along ``basis``.
    """

    heights: np.ndarray
    a0_mm: float
    b0_mm: float
    spacing_mm: float
    origin: np.ndarray
    basis: np.ndarray

    def metadata(self) -> dict:
        return {"units": "mm", "a0_mm": self.a0_mm, "b0_mm": self.b0_mm, "spacing_mm": self.spacing_mm,
                "origin_mm": self.origin.tolist(), "basis_rows_across_along_up": self.basis.tolist(),
                "grid_axes": "row = along the transport (b), column = across (a); value = height above the stage"}


def height_map(points: np.ndarray, heights: np.ndarray, camera: MultiLineScanCamera, *,
               spacing_mm: float | None = None) -> HeightMap:
    """Average the points' heights into square cells of ``spacing_mm`` (default: the step per trigger)."""
    spacing = float(spacing_mm or camera.step_mm)
    basis, origin = stage_frame(camera)
    flat = points.reshape(-1, 3)
    values = heights.reshape(-1)
    ok = np.isfinite(values) & np.isfinite(flat[:, 0]) & np.isfinite(flat[:, 1]) & np.isfinite(flat[:, 2])
    if not ok.any():
        raise ValueError("no point has a height")
    # (p − origin) · basis as p · basis − origin · basis: subtracting a 3-vector from N points is slow in NumPy
    ab = (flat @ basis[:2].T)[ok] - origin @ basis[:2].T
    a0 = np.floor(ab[:, 0].min() / spacing) * spacing
    b0 = np.floor(ab[:, 1].min() / spacing) * spacing
    column = np.round((ab[:, 0] - a0) / spacing).astype(np.int64)
    row = np.round((ab[:, 1] - b0) / spacing).astype(np.int64)
    shape = (int(row.max()) + 1, int(column.max()) + 1)
    index = row * shape[1] + column
    total = np.bincount(index, weights=values[ok], minlength=shape[0] * shape[1])
    count = np.bincount(index, minlength=shape[0] * shape[1])
    with np.errstate(invalid="ignore", divide="ignore"):
        grid = np.where(count > 0, total / count, np.nan).reshape(shape)
    return HeightMap(grid.astype(np.float32), float(a0), float(b0), spacing, origin, basis)
