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


@dataclass(frozen=True)
class LineScanSurface:
    """The reference view's points in the separable form a line-scan stack gives them.

    The point at trigger k, column j is ``depth[k, j] · direction[j] + k · along`` (camera frame at trigger 0,
    mm): every column has one ray and every trigger moves the object by one step. Keeping that form instead of
    a (T, W', 3) array lets a height map and the point cloud's bounds be computed from two (T, W') planes.
    """

    depth: np.ndarray      # (T, W') Z' in the virtual frame, mm (NaN = no point)
    direction: np.ndarray  # (W', 3) camera-frame point per mm of Z' for each column
    along: np.ndarray      # (3,) camera-frame shift per trigger, mm (X_0 = X_k − k·s·t)
    heights: np.ndarray    # (T, W') mm above the stage plane (NaN = no point)
    first_trigger: int = 0  # the trigger of the first row (a chunk of a longer capture)

    def points(self, dtype=np.float64) -> np.ndarray:
        """(T, W', 3) points in mm; rows with no point are NaN in all three coordinates."""
        triggers = self.depth.shape[0]
        points = np.empty(self.depth.shape + (3,), dtype)
        # in place: NumPy's broadcast of a length-3 last axis is 8× slower than these two passes
        np.multiply(self.depth[..., None], self.direction[None].astype(dtype), out=points, casting="same_kind")
        k = np.arange(self.first_trigger, self.first_trigger + triggers, dtype=np.float64)
        points += (k[:, None, None] * self.along).astype(dtype)
        return points

    def project(self, vector: np.ndarray) -> np.ndarray:
        """(T, W') coordinate of every point along ``vector`` (3,) (``point · vector``), mm."""
        return _coordinate(self.depth, self.direction, self.along, vector, self.first_trigger)

    def chunks(self, triggers: int):
        """The surface as chunks of ``triggers`` triggers (views of its planes)."""
        for k in range(0, self.depth.shape[0], triggers):
            part = slice(k, k + triggers)
            yield LineScanSurface(self.depth[part], self.direction, self.along, self.heights[part],
                                  self.first_trigger + k)


def _coordinate(depth, direction, along, vector, first_trigger: int = 0) -> np.ndarray:
    """``(depth[k, j] · direction[j] + k · along) · vector`` for every trigger k and column j, without the points
    (``depth`` may be the rows of the triggers from ``first_trigger`` on)."""
    vector = np.asarray(vector, np.float64)
    k = np.arange(first_trigger, first_trigger + depth.shape[0], dtype=np.float64)[:, None]
    # one fresh (T, W') array, then in place: at 8 million points each fresh array costs more than its sums
    out = np.multiply(depth, (direction @ vector)[None, :])
    out += k * float(along @ vector)
    return out


def check_disparity_width(width: int, rectification: LineScanRectification) -> None:
    """ValueError (one line) unless a disparity map ``width`` columns wide is one of this rectification's stacks."""
    if width != rectification.u_virtual.size:
        raise ValueError(f"the disparity map is {width} columns wide but the rectification has "
                         f"{rectification.u_virtual.size}")


def line_scan_surface(disparity: np.ndarray, rectification: LineScanRectification, *,
                      first_trigger: int = 0) -> LineScanSurface:
    """The reference view's points and heights above the stage, from its disparity (T, W').

    ``disparity`` is in triggers per unit baseline (NaN = none), as ``ici match --views rectified.tif
    --vertical`` writes it; ``first_trigger``: the trigger of its first row (a chunk of a longer capture). The
    geometry is the one the rectification assumed (``rectification.camera``): for an uncalibrated rectification
    an ideal rig, so that its heights are what an uncalibrated system would report.
    """
    camera = rectification.camera
    K = camera.camera.K
    f, fy, cu, cv = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    check_disparity_width(disparity.shape[1], rectification)
    width = disparity.shape[1]
    ref = rectification.reference_view
    depth = np.multiply(disparity, fy * camera.step_mm / rectification.unit_px, dtype=np.float64)
    np.subtract(rectification.stage_depth[None, :], depth, out=depth)
    # the point at trigger 0 is depth · Rᵀ(x'_j, y'_j, 1) − k·s·t, linear in depth and k: rotate the column's
    # direction once instead of every point (Rᵀ · p for row vectors is p @ R)
    direction = np.stack([(rectification.u_virtual - cu) / f, (rectification.v_virtual[ref] - cv) / fy,
                          np.ones(width)], axis=-1) @ rectification.rotation
    along = -camera.step_mm * np.asarray(camera.transport_direction, np.float64)
    plane = camera.stage_plane
    heights = _coordinate(depth, direction, along, plane.normal, first_trigger)
    np.subtract(plane.distance_mm, heights, out=heights)
    return LineScanSurface(depth, direction, along, heights, first_trigger)


def line_scan_points(disparity: np.ndarray, rectification: LineScanRectification) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points at trigger 0, (T, W', 3) mm, and heights above the stage, (T, W') mm
    (``line_scan_surface`` with the points spelled out)."""
    surface = line_scan_surface(disparity, rectification)
    return surface.points(), surface.heights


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
    """Average the points' heights (mm) into square stage cells of ``spacing_mm`` (default: the step per trigger)."""
    basis, origin = stage_frame(camera)
    flat = points.reshape(-1, 3)
    # (p − origin) · basis as p · basis − origin · basis: subtracting a 3-vector from N points is slow in NumPy
    ab = flat @ basis[:2].T - origin @ basis[:2].T
    return _grid(lambda: [(ab[:, 0], ab[:, 1], heights.reshape(-1))], camera, spacing_mm, basis, origin)


#: points per chunk of the surface's height map: its float64 stage coordinates and cell indices stay a few MB,
#: where the whole of a 20 000-trigger capture would be five fresh arrays of 67 MB each (on this kind of virtual
#: machine the first touch of fresh memory costs more than the arithmetic on it)
CHUNK_POINTS = 1 << 19


def surface_height_map(surface: LineScanSurface, camera: MultiLineScanCamera, *,
                       spacing_mm: float | None = None) -> HeightMap:
    """``height_map`` of a line-scan surface, from its two stage coordinates without building its points,
    a chunk of triggers at a time (the same cells and means)."""
    rows = max(1, CHUNK_POINTS // max(surface.depth.shape[1], 1))
    return surfaces_height_map(lambda: surface.chunks(rows), camera, spacing_mm=spacing_mm)


def surfaces_height_map(surfaces, camera: MultiLineScanCamera, *, spacing_mm: float | None = None) -> HeightMap:
    """:func:`surface_height_map` of a capture given as chunks: ``surfaces()`` yields its LineScanSurface chunks,
    the same every time it is called (the grid's extent is found in one pass, the cells filled in a second)."""
    basis, origin = stage_frame(camera)
    offsets = [float(origin @ basis[i]) for i in range(2)]

    def chunks():
        for part in surfaces():
            a, b = (part.project(basis[i]) - offsets[i] for i in range(2))
            yield a.reshape(-1), b.reshape(-1), part.heights.reshape(-1)

    return _grid(chunks, camera, spacing_mm, basis, origin)


def _grid(chunks, camera: MultiLineScanCamera, spacing_mm, basis, origin) -> HeightMap:
    """Mean of the values per cell of their (a, b) stage coordinates (mm); NaN in any of the three = no point.

    ``chunks()`` yields (a, b, values) flat arrays, the same every time it is called: a pass over them finds the
    grid's extent, a second bins them."""
    spacing = float(spacing_mm or camera.step_mm)
    low, high = np.full(2, np.inf), np.full(2, -np.inf)
    for a, b, values in chunks():
        ok = np.isfinite(values)
        ok &= np.isfinite(a)
        ok &= np.isfinite(b)
        for i, coordinate in enumerate((a, b)):  # masked reductions: no copy of the valid points
            low[i] = min(low[i], np.min(coordinate, where=ok, initial=np.inf))
            high[i] = max(high[i], np.max(coordinate, where=ok, initial=-np.inf))
    if not np.isfinite(low).all():
        raise ValueError("no point has a height")
    a0, b0 = (np.floor(v / spacing) * spacing for v in low)
    # the nearest cell centre is monotonic in the coordinate: the last cell is the largest coordinate's
    shape = (int(np.rint((high[1] - b0) / spacing)) + 1, int(np.rint((high[0] - a0) / spacing)) + 1)
    cells = shape[0] * shape[1]
    total = np.zeros(cells)
    count = np.zeros(cells, np.int32)  # a cell holds a few points: half the fresh memory of int64 counts
    for a, b, values in chunks():
        ok = np.isfinite(values)
        ok &= np.isfinite(a)
        ok &= np.isfinite(b)
        holes = None if ok.all() else ~ok  # a dense chunk skips the masked passes
        row = _cell(b, b0, spacing, holes)
        row *= shape[1]
        row += _cell(a, a0, spacing, holes)
        # a chunk of triggers covers a band of the grid's rows: its sums over that band's cells only (bins over
        # the whole grid for each chunk were a fresh 8-million-cell array to allocate and add, twice per chunk)
        if holes is None:
            first, last = int(row.min()), int(row.max())
        else:
            if not ok.any():
                continue
            first, last = int(np.min(row, where=ok, initial=cells)), int(np.max(row, where=ok, initial=0))
            row[holes] = first  # counted in the band's first cell with no weight, taken out of its count below
            values = np.where(holes, 0.0, values)
        row -= first
        band = slice(first, last + 1)
        total[band] += np.bincount(row, weights=values, minlength=last + 1 - first)
        counts = np.bincount(row, minlength=last + 1 - first)
        if holes is not None:
            counts[0] -= np.count_nonzero(holes)
        count[band] += counts
    return HeightMap(_means_in_place(total, count).reshape(shape), float(a0), float(b0), spacing, origin, basis)


#: cells per block of :func:`_means_in_place`
MEAN_BLOCK_CELLS = 1 << 16


def _means_in_place(total: np.ndarray, count: np.ndarray) -> np.ndarray:
    """total / count (NaN where count is 0) as float32, written over the front half of ``total``'s own memory.

    A fresh float32 map of 8 million cells (20 000 triggers) was 0.2 s of first touches on this kind of virtual
    machine. Block by block in ascending order, a block's float32 values land on float64 cells that the block,
    or one before it, has already read."""
    out = total.view(np.float32)[: total.size]
    for start in range(0, total.size, MEAN_BLOCK_CELLS):
        block = slice(start, start + MEAN_BLOCK_CELLS)
        n = count[block]
        means = np.divide(total[block], n, out=np.full(n.shape, np.nan), where=n > 0)  # float64, then float32
        out[block] = means
    return out


def _cell(coordinate: np.ndarray, start: float, spacing: float, holes: np.ndarray | None) -> np.ndarray:
    """Index of the nearest cell centre (int64), 0 where ``holes`` (None: nowhere) is True."""
    x = np.subtract(coordinate, start)
    x /= spacing
    np.rint(x, out=x)
    if holes is not None:
        x[holes] = 0
    return x.astype(np.int64)
