"""Spaces files (``ici-spaces`` v1), control points and occupancy models on disk (docs/vacancy.md)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ici_cli.errors import InputError
from ici_cli.io.documents import read_json


def read_spaces(path: Path | str, *, up: np.ndarray | None = None):
    """(frame, prisms) of a spaces file, validated; InputError naming the file and the problem."""
    from ici_cli.vacancy import parse_spaces

    try:
        return parse_spaces(read_json(path, "spaces"), up=up)
    except ValueError as exc:
        raise InputError(str(exc), path=path) from exc


def read_control_points(path: Path | str, left: str, right: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels in the left and right raw images (N, 2) and 3-D positions (N, 3) of the control points.

    Format: ``{"points": [{"id": 1, "ground_mm": [x, y, z], "pixels": {"left": [u, v], "right": [u, v]}}, ...]}``
    (what ``ici simulate parking`` writes to ground_truth/control_points.json).
    """
    data = read_json(path, "control points")
    points = data.get("points") if isinstance(data, dict) else None
    if not isinstance(points, list) or not points:
        raise InputError("\"points\" must be a non-empty list", path=path)
    try:
        xyz = np.array([p["ground_mm"] for p in points], np.float64)
        pl = np.array([p["pixels"][left] for p in points], np.float64)
        pr = np.array([p["pixels"][right] for p in points], np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"every point needs ground_mm and pixels of {left!r} and {right!r} ({exc!r})", path=path) from None
    if xyz.shape != (len(points), 3) or pl.shape != (len(points), 2) or pr.shape != pl.shape \
            or not all(np.all(np.isfinite(a)) for a in (xyz, pl, pr)):
        raise InputError("control points must be finite [x, y, z] with [u, v] pixels", path=path)
    return pl, pr, xyz


def read_model(path: Path | str):
    """An occupancy model written by ``ici vacancy fit``."""
    from ici_cli.vacancy import OccupancyModel

    data = read_json(path, "occupancy model")
    if not isinstance(data, dict) or data.get("format") != "ici-occupancy-model":
        raise InputError("not an occupancy model (\"format\": \"ici-occupancy-model\" missing)", path=path)
    values = {}
    for key in ("slope", "threshold", "min_visible", "min_evidence"):
        value = data.get(key)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            raise InputError(f"{key}: expected a number, got {value!r}", path=path)
        values[key] = value
    if values["slope"] <= 0:
        raise InputError(f"slope must be positive, got {values['slope']}", path=path)
    return OccupancyModel(float(values["slope"]), float(values["threshold"]), float(values["min_visible"]),
                          int(values["min_evidence"]))


def model_document(model, *, trained_on: dict) -> str:
    from dataclasses import asdict

    return json.dumps({"format": "ici-occupancy-model", "version": 1, **asdict(model), "trained_on": trained_on},
                      indent=2) + "\n"
