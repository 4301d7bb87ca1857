"""Calibrations in other tools' formats: OpenCV FileStorage (stereo_calib's M1 D1 M2 D2 R T …),
Middlebury ``calib.txt`` and KITTI ``calib/*.txt`` (P0..P3). Import to and export from
:class:`~ici_cli.rig.Calibration`; lengths stay in the files' own units (mm for OpenCV's sample when
the board was given in mm, mm for Middlebury, metres for KITTI — see ``info.units_note``)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ici_cli.cameras import PinholeCamera
from ici_cli.errors import InputError
from ici_cli.io.atomic import atomic_write, atomic_write_text
from ici_cli.rig import Calibration, Pose, Rectification, Rig, StereoPair

FORMATS = ("opencv", "middlebury", "kitti")


def guess_format(path: Path | str) -> str:
    path = Path(path)
    if path.suffix.lower() in (".yml", ".yaml", ".xml"):
        return "opencv"
    text = path.read_text(errors="replace")[:4000]
    if re.search(r"^\s*cam0\s*=", text, re.M):
        return "middlebury"
    if re.search(r"^\s*P0\s*:", text, re.M):
        return "kitti"
    raise InputError("unknown calibration format (expected OpenCV YAML/XML, Middlebury calib.txt or KITTI)", path=path)


def _finite(array: np.ndarray, key: str, path) -> np.ndarray:
    if not np.all(np.isfinite(array)):
        raise InputError(f"{key}: contains NaN or infinity", path=path)
    return array


def read_opencv(paths: list[Path], image_size: tuple[int, int] | None) -> Calibration:
    """stereo_calib's intrinsics (M1 D1 M2 D2) and extrinsics (R T [R1 R2 P1 P2 Q]) files, merged."""
    import cv2

    values: dict[str, np.ndarray] = {}
    for path in paths:
        if not Path(path).is_file():
            raise InputError("no such file", path=path)
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        if not storage.isOpened():
            raise InputError("not an OpenCV FileStorage file (YAML/XML)", path=path)
        for key in ("M1", "D1", "M2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q", "image_width", "image_height"):
            node = storage.getNode(key)
            if not node.empty():
                values[key] = _finite(np.asarray(node.mat() if node.isMap() else node.real(), np.float64), key, path)
        storage.release()
    missing = [k for k in ("M1", "D1", "M2", "D2", "R", "T") if k not in values]
    if missing:
        raise InputError(f"missing {', '.join(missing)} (stereo_calib writes M1 D1 M2 D2 to intrinsics.yml and R T "
                         "to extrinsics.yml: give both)", path=", ".join(map(str, paths)))
    if image_size is None:
        if "image_width" not in values:
            raise InputError("the files do not give the image size; pass --image-size WIDTH,HEIGHT",
                             path=", ".join(map(str, paths)))
        image_size = (int(values["image_width"]), int(values["image_height"]))
    left = PinholeCamera(values["M1"], values["D1"].ravel()[:8], image_size)
    right = PinholeCamera(values["M2"], values["D2"].ravel()[:8], image_size)
    rectification = None
    if all(k in values for k in ("R1", "R2", "P1", "P2", "Q")):
        rectification = Rectification(values["R1"], values["R2"], values["P1"], values["P2"], values["Q"], image_size,
                                      transposed=abs(values["P2"][1, 3]) > abs(values["P2"][0, 3]))
    rig = Rig("left", {"left": Pose.identity(), "right": Pose(values["R"], values["T"].ravel())},
              {"main": StereoPair("left", "right", rectification)})
    return Calibration({"left": left, "right": right}, {"rig": rig}, {},
                       {"source": "imported from OpenCV FileStorage", "files": [str(p) for p in paths],
                        "units_note": "lengths in the unit of the board squares used when calibrating"})


def write_opencv(path: Path | str, calibration: Calibration, *, rig: str | None = None, pair: str | None = None,
                 overwrite: bool = False) -> Path:
    """M1 D1 M2 D2 R T (and R1 R2 P1 P2 Q when rectified) of one pair, as stereo_calib writes them."""
    import cv2

    rig_obj, pair_obj = _pick_pair(calibration, rig, pair)
    a, b = calibration.cameras[pair_obj.reference], calibration.cameras[pair_obj.other]
    relative = rig_obj.poses[pair_obj.other].compose(rig_obj.poses[pair_obj.reference].inverse())

    def write(tmp: Path) -> None:
        storage = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE | (cv2.FILE_STORAGE_FORMAT_XML if str(path).endswith(".xml")
                                                                         else cv2.FILE_STORAGE_FORMAT_YAML))
        storage.write("image_width", a.image_size[0])
        storage.write("image_height", a.image_size[1])
        for key, value in (("M1", a.K), ("D1", a.distortion.reshape(1, -1)), ("M2", b.K), ("D2", b.distortion.reshape(1, -1)),
                           ("R", relative.R), ("T", relative.t.reshape(3, 1))):
            storage.write(key, np.asarray(value, np.float64))
        if pair_obj.rectification is not None:
            r = pair_obj.rectification
            for key, value in (("R1", r.R1), ("R2", r.R2), ("P1", r.P1), ("P2", r.P2), ("Q", r.Q)):
                storage.write(key, np.asarray(value, np.float64))
        storage.release()

    return atomic_write(path, write, overwrite=overwrite)


def _pick_pair(calibration: Calibration, rig: str | None, pair: str | None):
    rigs = calibration.rigs
    if not rigs:
        raise InputError("the calibration holds no rig to export")
    rig_name = rig or next(iter(rigs))
    if rig_name not in rigs:
        raise InputError(f"the calibration has no rig {rig_name!r}")
    rig_obj = rigs[rig_name]
    pair_name = pair or next(iter(rig_obj.pairs), None)
    if pair_name not in rig_obj.pairs:
        raise InputError(f"rig {rig_name!r} has no pair {pair_name!r}")
    return rig_obj, rig_obj.pairs[pair_name]


def _matrix(text: str) -> np.ndarray:
    rows = [r.split() for r in text.strip().strip("[]").split(";")]
    return np.array([[float(v) for v in row] for row in rows])


def read_middlebury(path: Path) -> Calibration:
    """Middlebury 2014 ``calib.txt``: cam0, cam1 (rectified K), doffs, baseline (mm), width, height."""
    values = {}
    for line in Path(path).read_text().splitlines():
        if "=" in line:
            key, value = line.split("=", 1)
            values[key.strip()] = value.strip()
    for key in ("cam0", "cam1", "baseline", "width", "height"):
        if key not in values:
            raise InputError(f"{key}: missing", path=path)
    try:
        K0, K1 = _matrix(values["cam0"]), _matrix(values["cam1"])
        baseline = float(values["baseline"])
        size = (int(values["width"]), int(values["height"]))
    except ValueError as exc:
        raise InputError(f"not a Middlebury calib.txt ({exc})", path=path) from exc
    if K0.shape != (3, 3) or K1.shape != (3, 3):
        raise InputError("cam0/cam1: expected 3x3 matrices", path=path)
    _finite(np.concatenate([K0.ravel(), K1.ravel(), [baseline]]), "values", path)
    cams = {"cam0": PinholeCamera(K0, np.zeros(5), size), "cam1": PinholeCamera(K1, np.zeros(5), size)}
    rig = Rig("cam0", {"cam0": Pose.identity(), "cam1": Pose(np.eye(3), [-baseline, 0.0, 0.0])},
              {"main": StereoPair("cam0", "cam1")})
    info = {"source": "imported from Middlebury calib.txt", "file": str(path),
            "doffs_px": float(values.get("doffs", 0.0)), "ndisp": int(float(values.get("ndisp", 0)))}
    return Calibration(cams, {"rig": rig}, {}, info)


def write_middlebury(path: Path | str, calibration: Calibration, *, rig=None, pair=None, overwrite=False) -> Path:
    rig_obj, pair_obj = _pick_pair(calibration, rig, pair)
    a, b = calibration.cameras[pair_obj.reference], calibration.cameras[pair_obj.other]
    relative = rig_obj.poses[pair_obj.other].compose(rig_obj.poses[pair_obj.reference].inverse())

    def fmt(K):
        return "[" + "; ".join(" ".join(f"{v:.10g}" for v in row) for row in K) + "]"

    doffs = float(b.K[0, 2] - a.K[0, 2])
    text = (f"cam0={fmt(a.K)}\ncam1={fmt(b.K)}\ndoffs={doffs:.10g}\nbaseline={np.linalg.norm(relative.t):.10g}\n"
            f"width={a.image_size[0]}\nheight={a.image_size[1]}\nndisp={int(calibration.info.get('ndisp', 0))}\n")
    return atomic_write_text(path, text, overwrite=overwrite)


def read_kitti(path: Path, image_size: tuple[int, int] | None) -> Calibration:
    """KITTI ``calib/*.txt``: rectified projection matrices P0..P3 (cam 0 = reference)."""
    matrices = {}
    for line in Path(path).read_text().splitlines():
        match = re.match(r"\s*(P[0-3])\s*:\s*(.*)", line)
        if match:
            numbers = [float(v) for v in match.group(2).split()]
            if len(numbers) != 12:
                raise InputError(f"{match.group(1)}: expected 12 numbers, got {len(numbers)}", path=path)
            matrices[match.group(1)] = _finite(np.array(numbers).reshape(3, 4), match.group(1), path)
    if "P0" not in matrices or len(matrices) < 2:
        raise InputError("expected at least P0 and P1", path=path)
    size = image_size or (1242, 375)
    cams, poses = {}, {}
    for key in sorted(matrices):
        P = matrices[key]
        K = P[:, :3]
        name = f"cam{key[1]}"
        cams[name] = PinholeCamera(K, np.zeros(5), size)
        poses[name] = Pose(np.eye(3), np.linalg.solve(K, P[:, 3]))  # P = K [I | t]
    reference = "cam0"
    poses = {n: Pose(np.eye(3), p.t - poses[reference].t) for n, p in poses.items()}
    rig = Rig(reference, poses, {f"{reference}-{n}": StereoPair(reference, n) for n in cams if n != reference})
    return Calibration(cams, {"rig": rig}, {}, {"source": "imported from KITTI calib", "file": str(path),
                                                "units_note": "lengths in metres (KITTI)",
                                                "image_size_assumed": image_size is None})


def write_kitti(path: Path | str, calibration: Calibration, *, rig=None, pair=None, overwrite=False) -> Path:
    rig_obj = calibration.rigs[rig or next(iter(calibration.rigs))]
    lines = []
    for index, name in enumerate(sorted(rig_obj.poses, key=lambda n: (n != rig_obj.reference, n))):
        K = calibration.cameras[name].K
        P = K @ np.hstack([np.eye(3), rig_obj.poses[name].t.reshape(3, 1)])
        lines.append(f"P{index}: " + " ".join(f"{v:.12e}" for v in P.ravel()))
    return atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)


def import_calibration(paths: list[Path], *, format: str | None = None, image_size=None) -> Calibration:
    fmt = format or guess_format(paths[0])
    if fmt == "opencv":
        return read_opencv(paths, image_size)
    if len(paths) != 1:
        raise InputError(f"the {fmt} format is one file; got {len(paths)}")
    return read_middlebury(paths[0]) if fmt == "middlebury" else read_kitti(paths[0], image_size)


def export_calibration(path: Path, calibration: Calibration, *, format: str, rig=None, pair=None,
                       overwrite=False) -> Path:
    writer = {"opencv": write_opencv, "middlebury": write_middlebury, "kitti": write_kitti}[format]
    return writer(path, calibration, rig=rig, pair=pair, overwrite=overwrite)
