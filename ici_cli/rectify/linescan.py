"""Virtual-image-plane rectification of a multi-line-scan stack (Blaschitz et al., AIT ICI slides 9–14; docs/geometry.md).

Rotate the camera about its centre onto a virtual image plane I' parallel to the transport t, with
the least rotation and the same focal length: rows of R are x' = y' × z', y' = t,
z' = normalize(e_z − (e_z·t)·t). In I' a point's track has constant u' and v' growing linearly with
the trigger count. For each recorded sensor row v_i, its pixels are undistorted and mapped into I';
the rectified view samples equidistant u' shared by all views and pulls each back to a sub-pixel
column of the recorded row. Each view is then shifted along the trigger axis by its offset for the
stage plane, so that the stage is at disparity 0 in every view and the remaining disparity between
views is proportional to the height above the stage.

Rectified view i, trigger k, column j shows capture view i at trigger k + offset_i(j), sub-pixel
column c_i(j); one separable Lanczos resampling per view does both steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli.cameras import MultiLineScanCamera, PinholeCamera, Plane, unproject


def virtual_rotation(transport_direction: np.ndarray) -> np.ndarray:
    """Rows x', y', z' of the rotation from the camera frame onto the virtual plane parallel to t.

    y' = ±t, the sign that keeps x' = y' × z' along the sensor's +u: a belt running towards −v would
    otherwise mirror the virtual image across the belt (and no recorded row would map onto it in order)."""
    t = np.asarray(transport_direction, np.float64)
    t = t / np.linalg.norm(t)
    z = np.array([0.0, 0.0, 1.0]) - t[2] * t
    z /= np.linalg.norm(z)
    y = t if np.cross(t, z)[0] >= 0 else -t
    return np.stack([np.cross(y, z), y, z])


@dataclass
class LineScanRectification:
    """Everything needed to rectify a stack and to turn its disparities into heights.

    ``columns`` (L, W') sub-pixel capture column sampled by each rectified column; ``offsets`` (L, W')
    trigger offset of each rectified column (stage at disparity 0); ``u_virtual`` (W',) the virtual u'
    of each rectified column (px); ``v_virtual`` (L, W') where each view's row lies in I' there;
    ``stage_depth`` (W',) Z' of the stage seen by each column (mm); ``baselines`` (L,) each view's
    baseline relative to the reference view in units of ``unit_px`` of v' (nominal row spacing);
    ``height_per_disparity`` (W',) mm of height per px of disparity of a unit baseline.
    """

    reference_view: int
    columns: np.ndarray
    offsets: np.ndarray
    u_virtual: np.ndarray
    v_virtual: np.ndarray
    stage_depth: np.ndarray
    baselines: np.ndarray
    unit_px: float
    height_per_disparity: np.ndarray
    rotation: np.ndarray
    calibrated: bool
    camera: MultiLineScanCamera  # the geometry this rectification assumes (an ideal rig when uncalibrated)

    def to_dict(self) -> dict:
        return {
            "reference_view": self.reference_view, "baselines": self.baselines.tolist(), "unit_px": self.unit_px,
            "calibrated": self.calibrated, "rotation": self.rotation.tolist(),
            "u_virtual_px": self.u_virtual.tolist(), "stage_depth_mm": self.stage_depth.tolist(),
            "height_per_disparity_mm": self.height_per_disparity.tolist(),
            "convention": "rectified view i, trigger k, column j = capture view i at trigger k + offsets[i][j], "
                          "column columns[i][j]; match the stack with --vertical: x_view = x_ref − d·baseline; "
                          "height above the stage (mm) = d × height_per_disparity_mm[j]",
        }


#: the largest angle between the transport and the sensor's columns that the rectification takes (beyond it the
#: rows see the objects slide along them; 45° already costs half the parallax)
MAX_TRANSPORT_ANGLE_DEG = 45.0


def plan(cam: MultiLineScanCamera, *, reference_view: int | None = None, calibrated: bool = True) -> LineScanRectification:
    """Compute the rectification of a line-scan camera (once per calibration; cheap to store).

    With ``calibrated=False`` the rig is taken as ideal (no distortion, t = (0, 1, 0)): the comparison
    of Blaschitz et al.'s 'uncalibrated' result.
    """
    if cam.stage_plane is None:
        raise ValueError("the calibration has no stage plane; calibrate the transport first")
    views = cam.n_views
    along_columns = abs(float(np.asarray(cam.transport_direction)[1]))
    if along_columns < np.cos(np.radians(MAX_TRANSPORT_ANGLE_DEG)):
        # the rows only see a point at different times when it crosses them; a belt along the rows moves it
        # along each row instead, and there is no time disparity to measure
        angle = float(np.degrees(np.arccos(min(along_columns, 1.0))))
        raise ValueError(f"the transport runs {angle:.0f}° from the sensor's columns (t = "
                         f"{np.round(cam.transport_direction, 4).tolist()}): the belt must cross the sensor rows; "
                         "mount the camera with its rows across the belt, or check the calibration's positions")
    ref = views // 2 if reference_view is None else reference_view
    if calibrated:
        camera, t = cam.camera, cam.transport_direction
        assumed = cam
    else:
        camera = PinholeCamera(cam.camera.K, np.zeros(5), cam.camera.image_size)
        t = np.array([0.0, 1.0, 0.0]) if cam.transport_direction[1] >= 0 else np.array([0.0, -1.0, 0.0])
        # the ideal rig also has a stage parallel to the sensor, at the calibrated distance on the axis
        plane = Plane(np.array([0.0, 0.0, 1.0]), cam.stage_plane.distance_mm / cam.stage_plane.normal[2])
        assumed = MultiLineScanCamera(camera, cam.sensor_rows, t, cam.step_mm, cam.column_offset, cam.width, plane)
    R = virtual_rotation(t)
    K = cam.camera.K
    f, cu, cv = K[0, 0], K[0, 2], K[1, 2]
    fy = K[1, 1]
    columns = cam.sensor_columns()
    mapped_u, mapped_v = [], []
    for row in cam.sensor_rows:
        rays = unproject(camera, np.stack([columns, np.full(columns.size, row)], axis=1)) @ R.T
        mapped_u.append(f * rays[:, 0] / rays[:, 2] + cu)
        mapped_v.append(fy * rays[:, 1] / rays[:, 2] + cv)
    mapped_u, mapped_v = np.array(mapped_u), np.array(mapped_v)
    if np.any(np.diff(mapped_u, axis=1) <= 0):
        raise ValueError("a recorded row does not map monotonically onto the virtual plane")
    # the u' range every view covers, one rectified column per px
    start = np.ceil(mapped_u[:, 0].max())
    stop = np.floor(mapped_u[:, -1].min())
    u_virtual = np.arange(start, stop + 1)
    sample_columns = np.array([np.interp(u_virtual, mapped_u[i], columns - cam.column_offset) for i in range(views)])
    v_virtual = np.array([np.interp(u_virtual, mapped_u[i], mapped_v[i]) for i in range(views)])
    # stage depth in the virtual frame along each rectified column (the stage contains t = y')
    normal = R @ (cam.stage_plane.normal if calibrated else np.array([0.0, 0.0, 1.0]))
    distance = cam.stage_plane.distance_mm if calibrated else float(cam.stage_plane.distance_mm
                                                                   / cam.stage_plane.normal[2])
    x_over_z = (u_virtual - cu) / f
    stage_depth = distance / (normal[0] * x_over_z + normal[2])
    step = cam.step_mm
    sign = 1.0 if (R @ t)[1] > 0 else -1.0
    offsets = sign * (v_virtual - v_virtual[ref]) * stage_depth[None, :] / (fy * step)
    spacing = np.array(cam.sensor_rows)
    unit = float(np.median(np.abs(np.diff(spacing)))) if views > 1 else 1.0
    # signed by the belt's direction in the virtual frame, so that a positive disparity (x_view = x_ref − d·b)
    # is a point above the stage whichever way the belt runs
    baselines = sign * (v_virtual - v_virtual[ref]).mean(axis=1) / unit
    # a unit-baseline disparity d (triggers) means Z'_stage − Z' = d · fy · s / unit, and the height above the
    # stage is h = (Z'_stage − Z') · distance / Z'_stage (the stage plane in the virtual frame)
    height_per_disparity = fy * step / unit * (distance / stage_depth)
    return LineScanRectification(ref, sample_columns, offsets, u_virtual, v_virtual, stage_depth, baselines, unit,
                                 height_per_disparity, R, calibrated, assumed)


def lanczos4_weights(fractions: np.ndarray) -> np.ndarray:
    """(8, n) float32 weights of the Lanczos kernel (a = 4) for samples at ``floor + fractions`` (n,), taps at
    floor − 3 … floor + 4, normalised to sum 1 as OpenCV's INTER_LANCZOS4 does."""
    from ici_cli.lanczos import lanczos_weights

    return lanczos_weights(fractions, 4).astype(np.float32)


@dataclass
class _ViewResampler:
    """One view's rectification as two 1-D Lanczos passes: along each trigger's row, output column j is
    Σ_k wx[k, j] · capture[column floor(c_j) − 3 + k]; along the triggers, output trigger t of column j is
    Σ_k wy[k, j] · row-resampled[t + n_j − 3 + k], with n_j and wy the integer part and the fraction's weights of
    the column's trigger offset. Both passes read slices, not gathers: the row pass one per run of output columns
    whose floor(c_j) rise by one column each (a few runs per view), the trigger pass one per distinct n_j.
    Element-wise sums in a fixed order: the same result for any block of triggers (a BLAS product's rounding
    would depend on its size)."""

    runs: list[tuple[slice, int, np.ndarray]]  # (output columns, padded capture column of their first tap 0,
    #                                             their (8, m) weights): floor(c_j) rises by one along a run
    shifts: list[tuple[int, slice | np.ndarray, np.ndarray]]  # (n, its output columns, their (8, m) weights)
    lowest: int  # the smallest and largest n: the rows of the row-resampled block a block of output needs
    highest: int


#: zero columns each side of a block of the capture, so that a tap beyond its edge reads 0 (OpenCV's
#: BORDER_CONSTANT) without a test per tap
PAD_COLUMNS = 4


def _view_resampler(columns: np.ndarray, offsets: np.ndarray, width: int) -> _ViewResampler:
    ix = np.floor(columns).astype(np.int64)
    if ix.min() - 3 < -PAD_COLUMNS or ix.max() + 4 > width + PAD_COLUMNS - 1:
        raise ValueError("a rectified column samples beyond the capture's columns")  # plan() keeps them inside
    wx = lanczos4_weights(columns - ix)
    breaks = np.flatnonzero(np.diff(ix) != 1) + 1
    runs = [(slice(int(a), int(b)), int(ix[a]) - 3 + PAD_COLUMNS, np.ascontiguousarray(wx[:, a:b]))
            for a, b in zip(np.r_[0, breaks], np.r_[breaks, ix.size])]
    n = np.floor(offsets).astype(np.int64)
    wy = lanczos4_weights(offsets - n)
    shifts = []
    for value in np.unique(n):
        where = np.flatnonzero(n == value)
        contiguous = where[-1] - where[0] + 1 == where.size
        chosen = slice(int(where[0]), int(where[-1]) + 1) if contiguous else where
        shifts.append((int(value), chosen, np.ascontiguousarray(wy[:, chosen])))
    return _ViewResampler(runs, shifts, int(n.min()), int(n.max()))


def _eight_taps(tap, weights: np.ndarray, out: np.ndarray, scratch: np.ndarray) -> np.ndarray:
    """``out`` = Σ_k tap(k) · weights[k] over the 8 taps, summed in that order (``scratch``: ``out``'s shape)."""
    np.multiply(tap(0), weights[0], out=out)
    for k in range(1, 8):
        np.multiply(tap(k), weights[k], out=scratch)
        np.add(out, scratch, out=out)
    return out


def _rectify_view(source: np.ndarray, resampler: _ViewResampler, out: np.ndarray, rows: int,
                  clip: tuple[float, float] | None) -> None:
    """Rectify one view (T, W) into ``out`` (T, W'), a block of ``rows`` output triggers at a time: the block's
    row pass covers the triggers its shifts read (block + spread of n + 7), so both passes stay in cache.
    ``clip``: the capture's (min, max), which the result is clipped to except where it is 0 (beyond the capture)."""
    triggers, width = source.shape
    integer = np.issubdtype(out.dtype, np.integer)
    limits = (np.iinfo(out.dtype).min, np.iinfo(out.dtype).max) if integer else None
    span = rows + resampler.highest - resampler.lowest + 7
    piece = np.zeros((span, width + 2 * PAD_COLUMNS), np.float32)
    resampled = np.empty((span, out.shape[1]), np.float32)
    scratch = np.empty_like(resampled)  # each pass's products before they are summed
    total = np.empty((rows, out.shape[1]), np.float32)
    for t0 in range(0, triggers, rows):
        t1 = min(triggers, t0 + rows)
        first = t0 + resampler.lowest - 3  # the capture trigger in the row-resampled block's row 0
        needed = t1 - t0 + resampler.highest - resampler.lowest + 7
        a, b = max(first, 0), min(first + needed, triggers)  # triggers beyond the capture read 0
        piece[:needed] = 0
        if a < b:
            piece[a - first: b - first, PAD_COLUMNS: PAD_COLUMNS + width] = source[a:b]
        for chosen, tap, wx in resampler.runs:
            m = chosen.stop - chosen.start
            _eight_taps(lambda k: piece[:needed, tap + k: tap + k + m], wx, resampled[:needed, chosen],
                        scratch[:needed, chosen])
        block = total[: t1 - t0]
        for n, chosen, wy in resampler.shifts:
            base = n - resampler.lowest  # row of the block for output t0, tap k = 0
            if isinstance(chosen, slice):
                _eight_taps(lambda k: resampled[base + k: base + k + t1 - t0, chosen], wy, block[:, chosen],
                            scratch[: t1 - t0, chosen])
            else:  # columns apart (a fancy index copies: the sums go to their own arrays)
                sums = np.empty((t1 - t0, chosen.size), np.float32)
                block[:, chosen] = _eight_taps(lambda k: resampled[base + k: base + k + t1 - t0][:, chosen], wy,
                                               sums, np.empty_like(sums))
        if integer:  # rounded and saturated as OpenCV's remap does
            np.rint(block, out=block)
            np.clip(block, limits[0], limits[1], out=block)
        if clip is not None:
            low, high = clip
            if low <= 0:  # a 0 (beyond the capture) stays 0 within [low, high]
                np.clip(block, low, high, out=block)
            else:  # 0 marks "beyond the capture", which the clip must not lift
                np.clip(block, low, high, out=block, where=block != 0)
        out[t0:t1] = block


def rectify_stack(images: np.ndarray, rectification: LineScanRectification) -> np.ndarray:
    """Rectify a capture (L, T, W) into (L, T, W') with a Lanczos (a = 4, 8 taps per axis) resampling per view.

    Every view is shifted by a fraction of a trigger that differs per view and column, and the heights come
    from sub-pixel disparities between the views: an interpolation kernel whose phase depends on the
    fraction moves them. Bilinear and OpenCV's bicubic remaps do (a narrow-field rig, 5 mm of height per
    disparity: steps −14 and +25 µm RMS with the true calibration), Lanczos far less (7.7 µm; on the sample
    and the sweep's rigs 1–5 µm either way).

    The resampling is separable: output column j reads capture column c_j at every trigger, and output trigger t
    of column j reads trigger t + offset_j, so one pass along the rows and one along the triggers (16 taps per
    pixel) do what OpenCV's 2-D remap does with 64, and at the exact fraction, where the remap rounds every
    sample position to 1/32 px. Views are rectified on the worker threads, each view whole by one thread, so the
    stack is the same for any thread count.

    Samples outside the capture (at the start and end of the trigger range, where a view's offset
    reaches beyond the recording) are 0. Lanczos rings at sharp edges; the result is clipped to the capture's
    range of values, since a value beyond it is no grey level the camera recorded (and a 12-bit capture would
    read as a deeper one).
    """
    from concurrent.futures import ThreadPoolExecutor

    from ici_cli.threads import worker_threads

    views, triggers, capture_width = images.shape
    low, high = images.min(), images.max()
    # an integer capture that spans its type's whole range needs no clip: the resampling saturates to that range
    unclipped = (np.issubdtype(images.dtype, np.integer) and low == np.iinfo(images.dtype).min
                 and high == np.iinfo(images.dtype).max)
    width = rectification.u_virtual.size
    out = np.empty((views, triggers, width), images.dtype)
    rows = min(triggers, max(1, RECTIFY_BLOCK_PIXELS // max(width, 1)))

    def one(i: int) -> None:
        resampler = _view_resampler(rectification.columns[i], rectification.offsets[i], capture_width)
        # a block's row pass also covers the spread of the whole-trigger shifts and the taps: at least 4 × that
        # many rows keep the extra rows under a quarter (a wide, skewed sensor's shifts spread over more triggers)
        extra = resampler.highest - resampler.lowest + 7
        _rectify_view(images[i], resampler, out[i], min(triggers, max(rows, 4 * extra)),
                      None if unclipped else (low, high))

    with ThreadPoolExecutor(worker_threads()) as pool:
        list(pool.map(one, range(views)))
    return out


#: output pixels per block of triggers that :func:`rectify_stack` resamples at a time (both passes in cache)
RECTIFY_BLOCK_PIXELS = 1 << 17


def rectified_position(rectification: LineScanRectification, view: int, trigger: np.ndarray,
                       column: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where a capture sample (view, trigger, column) lands in the rectified stack: (trigger', column')."""
    j = np.interp(column, rectification.columns[view], np.arange(rectification.u_virtual.size))
    offset = np.interp(j, np.arange(rectification.u_virtual.size), rectification.offsets[view])
    return trigger - offset, j
