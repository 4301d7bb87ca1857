"""Disparity, depth and confidence maps on disk.

In memory a map is ``float32`` (H, W) with NaN where it is invalid. On disk:

* float32 TIFF, NaN = invalid (the project's own format, metadata as JSON inside);
* PFM (read and write; rows are stored bottom-up, the scale's sign gives the byte order);
* Middlebury PNG: 8- or 16-bit, disparity = value / scale, 0 = unknown;
* KITTI PNG: uint16, disparity = value / 256, 0 = unknown.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ici_cli.errors import InputError
from ici_cli.io.atomic import atomic_write_bytes
from ici_cli.io.images import read_image, read_tiff, write_image, write_tiff

MAP_FORMATS = ("tiff", "pfm", "middlebury", "kitti")


def read_pfm(path: Path | str) -> np.ndarray:
    """A PFM file as float32 (H, W) or (H, W, 3), top row first."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror})", path=path) from exc
    match = re.match(rb"(P[fF])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", data)
    if match is None:
        raise InputError("not a PFM file (header 'Pf'/'PF', width, height, scale expected)", path=path)
    channels = 3 if match.group(1) == b"PF" else 1
    width, height = int(match.group(2)), int(match.group(3))
    try:
        scale = float(match.group(4))
    except ValueError as exc:
        raise InputError("PFM scale is not a number", path=path) from exc
    if width <= 0 or height <= 0 or scale == 0:
        raise InputError(f"PFM header gives size {width}x{height} and scale {scale}", path=path)
    dtype = "<f4" if scale < 0 else ">f4"
    count = width * height * channels
    body = data[match.end():]
    if len(body) < 4 * count:
        raise InputError(f"PFM is truncated: {len(body)} bytes of pixels, {4 * count} expected", path=path)
    array = np.frombuffer(body, dtype=dtype, count=count).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(np.flipud(array.reshape(shape)))


def write_pfm(path: Path | str, array: np.ndarray, *, overwrite: bool = False) -> Path:
    """Write float (H, W) or (H, W, 3) as little-endian PFM, atomically."""
    array = np.asarray(array, dtype=np.float32)
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
        raise ValueError(f"write_pfm: expected (H, W) or (H, W, 3), got {array.shape}")
    kind = b"PF" if array.ndim == 3 else b"Pf"
    header = kind + b"\n%d %d\n-1.0\n" % (array.shape[1], array.shape[0])
    body = np.flipud(array).astype("<f4").tobytes()
    return atomic_write_bytes(path, header + body, overwrite=overwrite)


def read_map(path: Path | str, *, format: str | None = None, scale: float | None = None) -> np.ndarray:
    """A disparity/depth map as float32 (H, W), NaN = invalid.

    ``format`` is one of :data:`MAP_FORMATS`; by default it follows the suffix (``.tif``/``.tiff`` →
    tiff, ``.pfm`` → pfm, ``.png`` → middlebury with ``scale`` or kitti when ``scale`` is not given and
    the PNG is 16-bit). ``scale`` divides integer PNG values (Middlebury: 16, 8, 4, 4 for Tsukuba,
    Venus, Teddy, Cones).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if format is None:
        format = {".tif": "tiff", ".tiff": "tiff", ".pfm": "pfm"}.get(suffix, "png")
    if format == "tiff":
        array = read_tiff(path).astype(np.float32, copy=False)  # a float32 map as read, not copied
    elif format == "pfm":
        array = read_pfm(path)
    elif format in ("middlebury", "kitti", "png"):
        raw = read_image(path, grayscale=True)
        if format == "png":
            format = "kitti" if raw.dtype == np.uint16 and scale is None else "middlebury"
        if format == "kitti":
            if raw.dtype != np.uint16:
                raise InputError(f"KITTI disparity must be a 16-bit PNG, got {raw.dtype}", path=path)
            scale = 256.0 if scale is None else scale
        elif scale is None:
            raise InputError("a Middlebury PNG needs its scale factor (--scale; see the scene's info.txt)", path=path)
        if scale <= 0:
            raise InputError(f"scale must be positive, got {scale}", path=path)
        array = raw.astype(np.float32) / np.float32(scale)
        array[raw == 0] = np.nan
        return array
    else:
        raise InputError(f"unknown map format {format!r} (expected one of {', '.join(MAP_FORMATS)})", path=path)
    if array.ndim == 3 and array.shape[-1] == 3:
        array = array[..., 0]
    if array.ndim != 2:
        raise InputError(f"expected a single-channel map, got shape {array.shape}", path=path)
    array = array.astype(np.float32, copy=False)
    if scale is not None and format != "pfm":
        array = array / np.float32(scale)
    array[~np.isfinite(array)] = np.nan
    return array


def read_map_metadata(path: Path | str) -> dict:
    """The JSON metadata a float TIFF map carries (``write_map(metadata=...)``); {} where it has none."""
    import tifffile

    import json

    try:
        with tifffile.TiffFile(path) as tif:
            description = tif.pages[0].description  # tifffile keeps write metadata as JSON here
    except (OSError, ValueError, IndexError, tifffile.TiffFileError) as exc:
        raise InputError(f"cannot read the TIFF metadata ({exc})", path=path) from exc
    try:
        data = json.loads(description)
    except ValueError:
        return {}
    return data if isinstance(data, dict) else {}


def write_map(path: Path | str, array: np.ndarray, *, metadata: dict | None = None,
              overwrite: bool = False) -> Path:
    """Write a float map: float32 TIFF (NaN kept, metadata inside) or PFM by suffix, atomically."""
    path = Path(path)
    array = np.asarray(array, dtype=np.float32)
    if array.ndim != 2:
        raise ValueError(f"write_map: expected (H, W), got {array.shape}")
    if path.suffix.lower() == ".pfm":
        return write_pfm(path, array, overwrite=overwrite)
    return write_tiff(path, array, metadata=metadata, overwrite=overwrite)


def write_kitti_png(path: Path | str, disparity: np.ndarray, *, overwrite: bool = False) -> Path:
    """Write disparity as KITTI uint16 PNG (value = d·256, 0 = invalid; negative disparities refused)."""
    disparity = np.asarray(disparity, dtype=np.float64)
    valid = np.isfinite(disparity)
    if np.any(disparity[valid] < 0):
        raise ValueError("KITTI PNG cannot hold negative disparities")
    encoded = np.zeros(disparity.shape, np.uint16)
    encoded[valid] = np.clip(np.round(disparity[valid] * 256.0), 1, 65535).astype(np.uint16)
    return write_image(path, encoded, overwrite=overwrite)


def colorize(values: np.ndarray, *, vmin: float | None = None, vmax: float | None = None,
             colormap: str = "turbo") -> np.ndarray:
    """An RGB uint8 preview (H, W, 3) of a float map; NaN is black. Range: 1st–99th percentile by default."""
    import cv2

    values = np.asarray(values, dtype=np.float32)
    finite = np.isfinite(values)
    everywhere = bool(finite.all())  # the usual case: whole-array passes, no masked copies (8 Mpx maps)
    if vmin is None or vmax is None:
        # the percentiles of at most ~1 M evenly spread values: a preview's range to a fraction of a colour step,
        # without the copy of a whole long map that np.percentile partitions (0.4 s at 8 Mpx in a busy command)
        sample = values.reshape(-1)[::max(1, values.size >> 20)]
        sample = sample[np.isfinite(sample)]
        if not sample.size and not everywhere:  # a sparse map whose few values the stride missed
            sample = values[finite]
        lo, hi = np.percentile(sample, [1, 99]) if sample.size else (0.0, 1.0)
        vmin = lo if vmin is None else vmin
        vmax = hi if vmax is None else vmax
    span = max(float(vmax) - float(vmin), 1e-12)
    level = values - np.float32(vmin)
    level *= np.float32(255.0 / span)
    np.clip(level, 0, 255, out=level)
    if not everywhere:
        level[~finite] = 0
    scaled = level.astype(np.uint8)
    maps = {"turbo": cv2.COLORMAP_TURBO, "viridis": cv2.COLORMAP_VIRIDIS, "gray": None}
    if colormap not in maps:
        raise ValueError(f"unknown colormap {colormap!r}")
    if maps[colormap] is None:
        rgb = cv2.merge([scaled] * 3)
    else:
        # the colour map's table in RGB order, applied once: no BGR → RGB pass over the image
        table = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], maps[colormap])[:, :, ::-1]
        rgb = cv2.applyColorMap(scaled, np.ascontiguousarray(table))
    if not everywhere:
        rgb[~finite] = 0
    return rgb


def write_preview(path: Path | str, values: np.ndarray, *, overwrite: bool = False, **kwargs) -> Path:
    """Write the colour preview of a map (see :func:`colorize`) as PNG."""
    return write_image(path, colorize(values, **kwargs), overwrite=overwrite)


__all__ = [
    "MAP_FORMATS", "read_pfm", "write_pfm", "read_map", "write_map", "write_kitti_png", "colorize",
    "write_preview", "read_map_metadata",
]
