"""Multi-line-scan captures: a multi-page TIFF (L, T, W) plus a sidecar JSON.

Page i is the image of sensor row i over T triggers, W pixels across. The sidecar ``NAME.json`` beside
``NAME.tif`` holds ``{"sensor_rows": [v_1, ..., v_L]}`` (px, sensor rows read out) and optionally
``"column_offset"`` (sensor column of capture column 0) and ``"step_mm"``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ici_cli.errors import InputError
from ici_cli.io.atomic import atomic_write_text
from ici_cli.io.images import read_tiff, write_tiff


@dataclass(frozen=True, eq=False)
class LineScanCapture:
    """A light-field stack: ``images`` (L, T, W), one per sensor row, with its row numbers (px)."""

    images: np.ndarray
    sensor_rows: tuple[float, ...]
    column_offset: int = 0

    @property
    def n_views(self) -> int:
        return self.images.shape[0]

    @property
    def n_triggers(self) -> int:
        return self.images.shape[1]

    @property
    def width(self) -> int:
        return self.images.shape[2]


def sidecar_path(path: Path | str) -> Path:
    """The sidecar JSON of a capture TIFF: same name, ``.json`` suffix."""
    return Path(path).with_suffix(".json")


def read_sidecar(path: Path | str) -> dict:
    """Read and validate a capture sidecar; returns ``sensor_rows`` (list) and ``column_offset`` (int)."""
    path = Path(path)
    if not path.exists():
        raise InputError("capture sidecar is missing (expected {\"sensor_rows\": [...]})", path=path)
    from ici_cli.io.documents import read_json

    data = read_json(path, "capture sidecar")
    if not isinstance(data, dict) or "sensor_rows" not in data:
        raise InputError("capture sidecar: sensor_rows: missing", path=path)
    rows = data["sensor_rows"]
    if (not isinstance(rows, list) or len(rows) < 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in rows)):
        raise InputError("capture sidecar: sensor_rows: expected a list of at least two finite numbers", path=path)
    if len(set(rows)) != len(rows):
        raise InputError("capture sidecar: sensor_rows: rows must be distinct", path=path)
    offset = data.get("column_offset", 0)
    if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0:
        raise InputError("capture sidecar: column_offset: expected a whole number >= 0", path=path)
    return {"sensor_rows": [float(v) for v in rows], "column_offset": offset}


def read_rectified_sidecar(stack: Path | str) -> tuple[Path, dict] | None:
    """(path, contents) of the ``rectified.json`` `ici rectify` writes beside a rectified stack, or None.

    Checked where present: ``baselines`` (numbers, one per view), ``reference_view`` (int), ``calibrated`` (bool).
    """
    from ici_cli.io.documents import read_json

    stack = Path(stack)
    if stack.suffix.lower() not in (".tif", ".tiff"):
        return None
    sidecar = stack.with_suffix(".json")
    if not sidecar.is_file():
        return None
    data = read_json(sidecar, "rectified stack sidecar")
    if not isinstance(data, dict):
        raise InputError("expected a JSON object", path=sidecar)
    if "baselines" in data and (not isinstance(data["baselines"], list)
                                or not all(isinstance(v, (int, float)) for v in data["baselines"])
                                or not isinstance(data.get("reference_view"), int)):
        raise InputError("baselines / reference_view: expected numbers", path=sidecar)
    if "calibrated" in data and not isinstance(data["calibrated"], bool):
        raise InputError("calibrated: expected true or false", path=sidecar)
    return sidecar, data


def read_capture(path: Path | str) -> LineScanCapture:
    """Read a capture TIFF and its sidecar; the page count must equal the number of sensor rows."""
    path = Path(path)
    sidecar = read_sidecar(sidecar_path(path))
    images = read_tiff(path)
    if images.ndim != 3:
        raise InputError(f"a capture must be a multi-page TIFF (L, T, W), got shape {images.shape}", path=path)
    rows = sidecar["sensor_rows"]
    if images.shape[0] != len(rows):
        raise InputError(f"has {images.shape[0]} pages but its sidecar names {len(rows)} sensor rows", path=path)
    return LineScanCapture(images, tuple(rows), sidecar["column_offset"])


def write_capture(path: Path | str, capture: LineScanCapture, *, overwrite: bool = False,
                  extra: dict | None = None) -> tuple[Path, Path]:
    """Write the capture TIFF (page by page, zlib) and its sidecar, both atomically."""
    path = Path(path)
    images = np.asarray(capture.images)
    if images.ndim != 3 or images.shape[0] != len(capture.sensor_rows):
        raise ValueError("write_capture: images must be (L, T, W) with one page per sensor row")
    sidecar = {"sensor_rows": list(capture.sensor_rows), "column_offset": int(capture.column_offset), **(extra or {})}
    tif = write_tiff(path, images, overwrite=overwrite)
    js = atomic_write_text(sidecar_path(path), json.dumps(sidecar, indent=2) + "\n", overwrite=overwrite)
    return tif, js
