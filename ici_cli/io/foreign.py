"""Calibrations in other tools' formats: OpenCV FileStorage (stereo_calib's M1 D1 M2 D2 R T …),
Middlebury ``calib.txt`` and KITTI ``calib/*.txt`` (P0..P3). Import to and export from
:class:`~ici_cli.rig.Calibration`, whose lengths are mm: OpenCV's files are in the unit of the board's squares
(``info.units_note``), Middlebury's in mm, KITTI's in metres (converted both ways).

Middlebury and KITTI describe *rectified* cameras (no distortion, P matrices of the rectified views): a pair is
exported with its rectification (the calibration.json ``ici rectify`` writes), or as it is when it needs none
(an ideal parallel rig); anything else is refused in one line rather than written wrong."""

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
    # the views are rectified already: Z = f·B / (d + doffs), Middlebury's own formula, as OpenCV's Q
    doffs = float(values.get("doffs", K1[0, 2] - K0[0, 2]))
    P1 = np.hstack([K0, np.zeros((3, 1))])
    P2 = np.hstack([K1, np.array([[-K1[0, 0] * baseline], [0.0], [0.0]])])
    Q = np.array([[1, 0, 0, -K0[0, 2]], [0, 1, 0, -K0[1, 2]], [0, 0, 0, K0[0, 0]], [0, 0, 1 / baseline,
                                                                                   doffs / baseline]], np.float64)
    rig = Rig("cam0", {"cam0": Pose.identity(), "cam1": Pose(np.eye(3), [-baseline, 0.0, 0.0])},
              {"main": StereoPair("cam0", "cam1", Rectification(np.eye(3), np.eye(3), P1, P2, Q, size))})
    info = {"source": "imported from Middlebury calib.txt", "file": str(path),
            "doffs_px": float(values.get("doffs", 0.0)), "ndisp": int(float(values.get("ndisp", 0)))}
    return Calibration(cams, {"rig": rig}, {}, info)


def _rectified(calibration: Calibration, rig: str | None, pair: str | None, fmt: str) -> Rectification:
    """The pair's rectification for a format of rectified cameras, or a one-line refusal."""
    rig_name = rig or next(iter(calibration.rigs), None)
    rig_obj, pair_obj = _pick_pair(calibration, rig, pair)
    pair_name = pair or next(iter(rig_obj.pairs))
    rect = calibration.pair_rectification(rig_name, pair_name)
    if rect is None:
        raise InputError(f"pair {pair_name!r} is not rectified and {fmt} files hold rectified cameras only: export "
                         "the calibration.json that `ici rectify` wrote for it")
    if rect.transposed:
        raise InputError(f"pair {pair_name!r} is vertical (stored transposed) and {fmt} files hold horizontal pairs")
    return rect


def write_middlebury(path: Path | str, calibration: Calibration, *, rig=None, pair=None, overwrite=False,
                     ndisp: int | None = None) -> Path:
    """Middlebury 2014 ``calib.txt`` of a rectified pair: the rectified K of both views, doffs (the principal
    points' difference), the baseline in mm, the rectified size and ``ndisp`` (the disparity bound Middlebury's
    matchers search; given, or the one an imported file had)."""
    rect = _rectified(calibration, rig, pair, "Middlebury")
    ndisp = ndisp if ndisp is not None else calibration.info.get("ndisp")
    if not ndisp:
        raise InputError("Middlebury's calib.txt needs ndisp, the bound of the disparities to search: pass --ndisp")
    K0, K1 = rect.P1[:, :3], rect.P2[:, :3]
    baseline = abs(float(rect.P2[0, 3]) / float(rect.P2[0, 0]))  # P2 = K1 [I | (−B, 0, 0)]: mm

    def fmt(K):
        return "[" + "; ".join(" ".join(f"{v:.10g}" for v in row) for row in K) + "]"

    doffs = float(K1[0, 2] - K0[0, 2])
    text = (f"cam0={fmt(K0)}\ncam1={fmt(K1)}\ndoffs={doffs:.10g}\nbaseline={baseline:.10g}\n"
            f"width={rect.image_size[0]}\nheight={rect.image_size[1]}\nndisp={int(ndisp)}\nisint=0\n")
    return atomic_write_text(path, text, overwrite=overwrite)


def read_kitti(path: Path, image_size: tuple[int, int] | None) -> Calibration:
    """KITTI ``calib/*.txt``: rectified projection matrices P0..P3 in metres (cam 0 = reference), converted to mm.

    Pairs: ``cam0-cam1`` (the grey pair) and ``cam2-cam3`` (the colour pair) where present, else ``cam0-camN``;
    each with its rectification (the files' cameras are rectified already), so their disparities export as
    points. KITTI files do not say the image size: it must be given."""
    if image_size is None:
        raise InputError("KITTI calib files do not give the image size: pass --image-size WIDTH,HEIGHT (1242,375 "
                         "for most of KITTI stereo 2015)", path=path)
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
    cams, offsets, projections = {}, {}, {}
    for key in sorted(matrices):
        P = matrices[key].copy()
        P[:, 3] *= 1000.0  # metres → mm
        name = f"cam{key[1]}"
        cams[name] = PinholeCamera(P[:, :3], np.zeros(5), tuple(image_size))
        offsets[name] = np.linalg.solve(P[:, :3], P[:, 3])  # P = K [I | t]: t = the rectified frame's offset
        projections[name] = P
    reference = "cam0"
    poses = {n: Pose(np.eye(3), t - offsets[reference]) for n, t in offsets.items()}
    chosen = [(a, b) for a, b in (("cam0", "cam1"), ("cam2", "cam3")) if a in cams and b in cams] or \
        [(reference, n) for n in cams if n != reference]
    pairs = {}
    for a, b in chosen:
        K = projections[a][:, :3]
        shift = offsets[b] - offsets[a]  # in the common rectified frame, mm
        P1 = np.hstack([K, np.zeros((3, 1))])
        P2 = np.hstack([projections[b][:, :3], (projections[b][:, :3] @ shift).reshape(3, 1)])
        B = -float(shift[0])
        Q = np.array([[1, 0, 0, -K[0, 2]], [0, 1, 0, -K[1, 2]], [0, 0, 0, K[0, 0]],
                      [0, 0, 1 / B, (projections[b][0, 2] - K[0, 2]) / B]], np.float64)
        pairs[f"{a}-{b}"] = StereoPair(a, b, Rectification(np.eye(3), np.eye(3), P1, P2, Q, tuple(image_size)))
    rig = Rig(reference, poses, pairs)
    return Calibration(cams, {"rig": rig}, {}, {"source": "imported from KITTI calib", "file": str(path),
                                                "units_note": "converted from KITTI's metres to mm"})


def write_kitti(path: Path | str, calibration: Calibration, *, rig=None, pair=None, overwrite=False) -> Path:
    """KITTI ``calib/*.txt`` of one rectified pair: P0 (reference) and P1 (other), in metres."""
    rect = _rectified(calibration, rig, pair, "KITTI")
    lines = []
    for index, P in enumerate((rect.P1, rect.P2)):
        P = np.asarray(P, np.float64).copy()
        P[:, 3] /= 1000.0  # mm → metres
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
                       overwrite=False, ndisp: int | None = None) -> Path:
    if format == "middlebury":
        return write_middlebury(path, calibration, rig=rig, pair=pair, overwrite=overwrite, ndisp=ndisp)
    writer = {"opencv": write_opencv, "kitti": write_kitti}[format]
    return writer(path, calibration, rig=rig, pair=pair, overwrite=overwrite)
