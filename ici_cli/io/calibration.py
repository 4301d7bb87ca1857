"""The calibration file: one versioned JSON schema for every rig ``ici`` knows.

::

    {
      "format": "ici-calibration", "version": 1,
      "units": {"length": "mm", "image": "px"},
      "cameras": {"left": {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "distortion": [k1, k2, p1, p2, k3],
                           "image_size": [width, height]}},
      "rigs": {"stereo": {"reference": "left",
                          "poses": {"left": {"R": I, "t": [0, 0, 0]}, "right": {"R": ..., "t": [...]}},
                          "pairs": {"main": {"reference": "left", "other": "right",
                                             "rectification": {"R1", "R2", "P1", "P2", "Q", "image_size",
                                                               "transposed"} or null}},
                          "frames": {"ground": {"R": ..., "t": ...}}}},
      "line_scan_cameras": {"ici": {"K", "distortion", "image_size", "sensor_rows": [v1, ...],
                                    "transport_direction": [t1, t2, t3], "step_mm": s,
                                    "column_offset": 0, "width": W,
                                    "stage_plane": {"normal": [n1, n2, n3], "distance_mm": d} or null}},
      "info": {...}
    }

Poses: X_camera = R · X_reference + t (mm). Reading validates every key and reports the first problem
as ``FILE: key.path: what is wrong``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ici_cli.cameras import MultiLineScanCamera, PinholeCamera, Plane
from ici_cli.errors import InputError
from ici_cli.io.atomic import atomic_write_text
from ici_cli.rig import Calibration, Pose, Rectification, Rig, StereoPair

FORMAT = "ici-calibration"
VERSION = 1


class _Reader:
    """Walks the JSON tree and raises InputError naming the file and the key path."""

    def __init__(self, path: Path | str) -> None:
        self.path = path

    def fail(self, key: str, message: str) -> None:
        raise InputError(f"{key}: {message}", path=self.path)

    def get(self, obj: dict, key: str, where: str, *, optional: bool = False) -> Any:
        if not isinstance(obj, dict):
            self.fail(where, f"expected an object, got {type(obj).__name__}")
        if key not in obj:
            if optional:
                return None
            self.fail(f"{where}.{key}" if where else key, "missing")
        return obj[key]

    def number(self, value: Any, key: str, *, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"expected a number, got {json.dumps(value)[:40]}")
        if not math.isfinite(value):
            self.fail(key, f"must be finite, got {value}")
        if positive and value <= 0:
            self.fail(key, f"must be positive, got {value}")
        return float(value)

    def array(self, value: Any, key: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
        try:
            array = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            self.fail(key, "expected an array of numbers")
        if array.dtype == object or (value is not None and not isinstance(value, list)):
            self.fail(key, "expected an array of numbers")
        if shape is not None and array.shape != shape:
            self.fail(key, f"expected shape {list(shape)}, got {list(array.shape)}")
        if not np.all(np.isfinite(array)):
            self.fail(key, "contains NaN or infinity")
        return array

    def mapping(self, value: Any, key: str) -> dict:
        if not isinstance(value, dict):
            self.fail(key, f"expected an object, got {type(value).__name__}")
        return value

    def image_size(self, value: Any, key: str) -> tuple[int, int]:
        size = self.array(value, key, (2,))
        if np.any(size <= 0) or np.any(size != np.round(size)):
            self.fail(key, f"expected two positive whole numbers [width, height], got {value}")
        return int(size[0]), int(size[1])

    def pinhole(self, obj: dict, key: str) -> PinholeCamera:
        obj = self.mapping(obj, key)
        K = self.array(self.get(obj, "K", key), f"{key}.K", (3, 3))
        distortion = self.array(self.get(obj, "distortion", key), f"{key}.distortion")
        size = self.image_size(self.get(obj, "image_size", key), f"{key}.image_size")
        try:
            return PinholeCamera(K, distortion, size)
        except ValueError as exc:
            self.fail(key, str(exc))
            raise  # unreachable

    def pose(self, obj: dict, key: str) -> Pose:
        obj = self.mapping(obj, key)
        R = self.array(self.get(obj, "R", key), f"{key}.R", (3, 3))
        t = self.array(self.get(obj, "t", key), f"{key}.t", (3,))
        try:
            return Pose(R, t)
        except ValueError as exc:
            self.fail(key, str(exc))
            raise

    def rectification(self, obj: Any, key: str) -> Rectification | None:
        if obj is None:
            return None
        obj = self.mapping(obj, key)
        arrays = {
            name: self.array(self.get(obj, name, key), f"{key}.{name}", shape)
            for name, shape in (("R1", (3, 3)), ("R2", (3, 3)), ("P1", (3, 4)), ("P2", (3, 4)), ("Q", (4, 4)))
        }
        size = self.image_size(self.get(obj, "image_size", key), f"{key}.image_size")
        transposed = obj.get("transposed", False)
        if not isinstance(transposed, bool):
            self.fail(f"{key}.transposed", "expected true or false")
        return Rectification(image_size=size, transposed=transposed, **arrays)


def calibration_from_dict(data: Any, *, path: Path | str = "calibration") -> Calibration:
    """Validate a parsed calibration JSON document and build the :class:`Calibration`."""
    r = _Reader(path)
    data = r.mapping(data, "(top level)")
    if r.get(data, "format", "") != FORMAT:
        r.fail("format", f"expected {FORMAT!r}, got {json.dumps(data.get('format'))}")
    version = r.get(data, "version", "")
    if version != VERSION:
        r.fail("version", f"this ici reads version {VERSION}, the file has {json.dumps(version)}")
    units = data.get("units", {"length": "mm", "image": "px"})
    if units != {"length": "mm", "image": "px"}:
        r.fail("units", f'expected {{"length": "mm", "image": "px"}}, got {json.dumps(units)}')

    cameras = {}
    for name, obj in r.mapping(data.get("cameras", {}), "cameras").items():
        cameras[name] = r.pinhole(obj, f"cameras.{name}")

    rigs = {}
    for rig_name, obj in r.mapping(data.get("rigs", {}), "rigs").items():
        key = f"rigs.{rig_name}"
        obj = r.mapping(obj, key)
        reference = r.get(obj, "reference", key)
        poses = {}
        for cam, pose in r.mapping(r.get(obj, "poses", key), f"{key}.poses").items():
            if cam not in cameras:
                r.fail(f"{key}.poses.{cam}", "names no camera in 'cameras'")
            poses[cam] = r.pose(pose, f"{key}.poses.{cam}")
        if reference not in poses:
            r.fail(f"{key}.reference", f"{json.dumps(reference)} has no pose in {key}.poses")
        pairs = {}
        for pair_name, pair in r.mapping(obj.get("pairs", {}), f"{key}.pairs").items():
            pkey = f"{key}.pairs.{pair_name}"
            pair = r.mapping(pair, pkey)
            ends = []
            for end in ("reference", "other"):
                cam = r.get(pair, end, pkey)
                if cam not in poses:
                    r.fail(f"{pkey}.{end}", f"{json.dumps(cam)} is not a camera of {key}")
                ends.append(cam)
            if ends[0] == ends[1]:
                r.fail(pkey, "a pair needs two different cameras")
            pairs[pair_name] = StereoPair(ends[0], ends[1], r.rectification(pair.get("rectification"),
                                                                           f"{pkey}.rectification"))
        frames = {name: r.pose(pose, f"{key}.frames.{name}")
                  for name, pose in r.mapping(obj.get("frames", {}), f"{key}.frames").items()}
        rigs[rig_name] = Rig(reference, poses, pairs, frames)

    line_scan = {}
    for name, obj in r.mapping(data.get("line_scan_cameras", {}), "line_scan_cameras").items():
        key = f"line_scan_cameras.{name}"
        camera = r.pinhole(obj, key)
        rows = r.array(r.get(obj, "sensor_rows", key), f"{key}.sensor_rows")
        if rows.ndim != 1 or rows.size < 2:
            r.fail(f"{key}.sensor_rows", "expected a list of at least two row numbers")
        if np.any(rows < 0) or np.any(rows > camera.image_size[1] - 1):
            r.fail(f"{key}.sensor_rows", f"rows must lie on the sensor (0..{camera.image_size[1] - 1})")
        t = r.array(r.get(obj, "transport_direction", key), f"{key}.transport_direction", (3,))
        if abs(np.linalg.norm(t) - 1) > 1e-6:
            r.fail(f"{key}.transport_direction", f"must be a unit vector, its norm is {np.linalg.norm(t):.6g}")
        step = r.number(r.get(obj, "step_mm", key), f"{key}.step_mm", positive=True)
        offset = r.number(obj.get("column_offset", 0), f"{key}.column_offset")
        width = r.number(obj.get("width", 0), f"{key}.width")
        plane = None
        if obj.get("stage_plane") is not None:
            pkey = f"{key}.stage_plane"
            pobj = r.mapping(obj["stage_plane"], pkey)
            normal = r.array(r.get(pobj, "normal", pkey), f"{pkey}.normal", (3,))
            if abs(np.linalg.norm(normal) - 1) > 1e-6:
                r.fail(f"{pkey}.normal", f"must be a unit vector, its norm is {np.linalg.norm(normal):.6g}")
            plane = Plane(normal, r.number(r.get(pobj, "distance_mm", pkey), f"{pkey}.distance_mm"))
        try:
            line_scan[name] = MultiLineScanCamera(camera, tuple(rows), t, step, int(offset), int(width), plane)
        except ValueError as exc:
            r.fail(key, str(exc))
    info = data.get("info", {})
    if not isinstance(info, dict):
        r.fail("info", "expected an object")
    if not (cameras or line_scan):
        r.fail("cameras", "the file holds no camera at all")
    return Calibration(cameras, rigs, line_scan, info)


def read_calibration(path: Path | str) -> Calibration:
    """Read and validate a calibration file."""
    from ici_cli.io.documents import read_json

    return calibration_from_dict(read_json(path, "calibration"), path=Path(path))


def _list(array: np.ndarray) -> list:
    return np.asarray(array, dtype=np.float64).tolist()


def _pinhole_dict(camera: PinholeCamera) -> dict:
    return {"K": _list(camera.K), "distortion": _list(camera.distortion), "image_size": list(camera.image_size)}


def _pose_dict(pose: Pose) -> dict:
    return {"R": _list(pose.R), "t": _list(pose.t)}


def calibration_to_dict(calibration: Calibration) -> dict:
    """The JSON document of a calibration (inverse of :func:`calibration_from_dict`)."""
    rigs = {}
    for name, rig in calibration.rigs.items():
        pairs = {}
        for pair_name, pair in rig.pairs.items():
            rect = pair.rectification
            pairs[pair_name] = {
                "reference": pair.reference,
                "other": pair.other,
                "rectification": None if rect is None else {
                    "R1": _list(rect.R1), "R2": _list(rect.R2), "P1": _list(rect.P1), "P2": _list(rect.P2),
                    "Q": _list(rect.Q), "image_size": list(rect.image_size), "transposed": rect.transposed,
                },
            }
        rigs[name] = {
            "reference": rig.reference,
            "poses": {cam: _pose_dict(pose) for cam, pose in rig.poses.items()},
            "pairs": pairs,
            "frames": {frame: _pose_dict(pose) for frame, pose in rig.frames.items()},
        }
    line_scan = {}
    for name, cam in calibration.line_scan_cameras.items():
        line_scan[name] = {
            **_pinhole_dict(cam.camera),
            "sensor_rows": list(cam.sensor_rows),
            "transport_direction": _list(cam.transport_direction),
            "step_mm": cam.step_mm,
            "column_offset": cam.column_offset,
            "width": cam.width,
            "stage_plane": None if cam.stage_plane is None else {
                "normal": _list(cam.stage_plane.normal), "distance_mm": cam.stage_plane.distance_mm},
        }
    return {
        "format": FORMAT,
        "version": VERSION,
        "units": {"length": "mm", "image": "px"},
        "cameras": {name: _pinhole_dict(cam) for name, cam in calibration.cameras.items()},
        "rigs": rigs,
        "line_scan_cameras": line_scan,
        "info": calibration.info,
    }


def write_calibration(path: Path | str, calibration: Calibration, *, overwrite: bool = False) -> Path:
    """Write a calibration file atomically (validated by reading the document back first)."""
    document = calibration_to_dict(calibration)
    calibration_from_dict(json.loads(json.dumps(document)), path=path)
    return atomic_write_text(path, json.dumps(document, indent=2) + "\n", overwrite=overwrite)
