"""``ici calibrate``: pinhole rigs from board images, the multi-line-scan transport, foreign formats.

* ``ici calibrate stereo|rig --camera NAME=GLOB ... -o calib.json``
* ``ici calibrate ici --intrinsics GLOB --transport positions.json ... -o calib.json``
* ``ici calibrate import FILE -o calib.json`` / ``ici calibrate export calib.json -o FILE``
"""

from __future__ import annotations

import dataclasses
import logging
import re
from pathlib import Path

import click

from ici_cli.cli.common import ListOf, emit, overwrite_option

log = logging.getLogger(__name__)


def board_options(function):
    """The board geometry options shared by every subcommand that detects a board."""
    options = [
        click.option("--board", type=click.Choice(["chessboard", "charuco"]), default="chessboard",
                     show_default=True, help="Board type."),
        click.option("--inner-corners", type=ListOf(int), default="9,6", show_default=True,
                     help="Chessboard inner corners, columns,rows (e.g. 9x6)."),
        click.option("--square-mm", type=float, default=30.0, show_default=True, help="Square size, mm."),
        click.option("--squares", type=ListOf(int), default="5,7", show_default=True,
                     help="ChArUco squares, columns,rows."),
        click.option("--marker-mm", type=float, default=20.0, show_default=True, help="ChArUco marker size, mm."),
        click.option("--dictionary", default="DICT_6X6_250", show_default=True, help="ChArUco ArUco dictionary."),
        click.option("--legacy/--no-legacy", default=False, show_default=True,
                     help="ChArUco boards with an even row count in the layout before OpenCV 4.6."),
    ]
    for option in reversed(options):
        function = option(function)
    return function


def make_board(board, inner_corners, square_mm, squares, marker_mm, dictionary, legacy):
    from ici_cli.calibrate.boards import CharucoBoard, Chessboard

    if board == "chessboard":
        if len(inner_corners) != 2 or min(inner_corners) < 2:
            raise click.BadParameter("expected two numbers of at least 2, e.g. 9x6", param_hint="--inner-corners")
        return Chessboard(tuple(inner_corners), square_mm)
    if len(squares) != 2 or min(squares) < 2:
        raise click.BadParameter("expected two numbers of at least 2, e.g. 5x7", param_hint="--squares")
    return CharucoBoard(tuple(squares), square_mm, marker_mm, dictionary, legacy)


def frame_of(path: Path) -> str:
    """The frame a file belongs to: the last number in its name (left07.png and right07.png → '7')."""
    numbers = re.findall(r"\d+", path.stem)
    return str(int(numbers[-1])) if numbers else path.stem


def detect_all(board, files: list[Path], label: str):
    """Detect the board in every file; returns (detections by frame, list of files where it was not found)."""
    from ici_cli import progress
    from ici_cli.errors import InputError
    from ici_cli.io.images import read_image

    found, missed, sizes = {}, [], {}
    for path in progress.steps(files, what=f"finding the board ({label})", unit="image", total=len(files)):
        image = read_image(path)
        size = (image.shape[1], image.shape[0])
        if sizes and size not in sizes:
            first = next(iter(sizes.values()))
            raise InputError(f"image is {size[0]}x{size[1]} but {first.name} is "
                             f"{next(iter(sizes))[0]}x{next(iter(sizes))[1]}", path=path)
        sizes.setdefault(size, path)
        frame = frame_of(path)
        if frame in found:
            raise InputError(f"two images of camera {label} belong to frame {frame}", path=path)
        try:
            detection = board.detect(image)
        except ValueError as exc:
            raise InputError(str(exc), path=path) from exc
        if detection is None:
            missed.append(str(path))
        else:
            found[frame] = detection
    return found, missed


def _camera_specs(specs: tuple[str, ...]) -> dict[str, list[Path]]:
    from ici_cli.io.images import expand_inputs

    cameras = {}
    for spec in specs:
        if "=" not in spec:
            raise click.BadParameter(f"{spec!r}: expected NAME=GLOB", param_hint="--camera")
        name, pattern = spec.split("=", 1)
        if name in cameras:
            raise click.BadParameter(f"camera {name!r} given twice", param_hint="--camera")
        cameras[name] = expand_inputs(pattern)
    return cameras


def _pair_specs(specs: tuple[str, ...], cameras: list[str]) -> dict[str, tuple[str, str]] | None:
    if not specs:
        return None
    pairs = {}
    for spec in specs:
        match = re.fullmatch(r"([\w-]+)=([\w-]+),([\w-]+)", spec)
        if not match or match.group(2) not in cameras or match.group(3) not in cameras:
            raise click.BadParameter(f"{spec!r}: expected NAME=REFERENCE,OTHER with cameras from --camera",
                                     param_hint="--pair")
        pairs[match.group(1)] = (match.group(2), match.group(3))
    return pairs


@click.group()
def calibrate() -> None:
    """Calibrate rigs from board images, or import / export calibrations in other formats."""


def _rig_command(kind: str):
    @click.command(kind, context_settings={"show_default": True})
    @click.option("--camera", "camera_specs", multiple=True, required=True,
                  help="NAME=GLOB: the board images of one camera (repeat; the first is the reference). "
                       "Images are matched across cameras by the last number in their file names.")
    @click.option("--pair", "pair_specs", multiple=True,
                  help="NAME=REFERENCE,OTHER (repeat). Default: 'main' for two cameras; 'horizontal' and "
                       "'vertical' for cameras named reference, right, bottom.")
    @board_options
    @click.option("--joint/--no-joint", default=False,
                  help="Refine the intrinsics in the stereo step too (kept only if it passes a sanity check).")
    @click.option("--reject-factor", type=float, default=3.0,
                  help="Reject views whose reprojection error exceeds this × the median (and 1 px).")
    @click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Calibration file (JSON).")
    @overwrite_option
    @click.pass_context
    def command(ctx, camera_specs, pair_specs, board, inner_corners, square_mm, squares, marker_mm, dictionary,
                legacy, joint, reject_factor, output, overwrite):
        from ici_cli.calibrate.pinhole import CalibrationFailed, calibrate_rig, default_pairs
        from ici_cli.errors import InputError, OutputExists, ProcessingError
        from ici_cli.io.calibration import write_calibration
        from ici_cli.io.manifest import sha256_file
        from ici_cli.rig import Calibration

        if Path(output).exists() and not overwrite:
            raise OutputExists("exists; pass --overwrite to replace it", path=output)
        cameras = _camera_specs(camera_specs)
        if kind == "stereo" and len(cameras) != 2:
            raise click.UsageError("calibrate stereo needs exactly two --camera options (use 'rig' for more)")
        if len(cameras) < 2:
            raise click.UsageError("a rig needs at least two --camera options")
        pairs = _pair_specs(pair_specs, list(cameras)) or default_pairs(list(cameras))
        board_model = make_board(board, inner_corners, square_mm, squares, marker_mm, dictionary, legacy)
        detections, missed = {}, {}
        for name, files in cameras.items():
            detections[name], missed[name] = detect_all(board_model, files, name)
        if not any(detections.values()):
            raise ProcessingError("the board was found in no image; check --board and its geometry")
        try:
            result = calibrate_rig(detections, pairs, joint=joint, reject_factor=reject_factor)
        except CalibrationFailed as exc:
            raise ProcessingError(str(exc)) from exc
        report = {
            "board": board_model.describe(),
            "cameras": {n: {"rms_px": round(c.rms_px, 4), "views": len(c.per_view_rms_px),
                            "distortion_model": c.distortion_model,
                            "coverage": c.coverage.describe() if c.coverage else None,
                            "per_view_rms_px": {k: round(v, 4) for k, v in c.per_view_rms_px.items()},
                            "rejected": c.rejected, "not_found": missed[n]} for n, c in result.cameras.items()},
            "pairs": {n: {"rms_px": round(p.rms_px, 4), "baseline_mm": round(p.baseline_mm, 4), "frames": len(p.frames),
                          "joint": p.joint, "rejected": result.rejected_pairs[n],
                          "per_view_rms_px": {k: round(v, 4) for k, v in p.per_view_rms_px.items()}}
                      for n, p in result.pairs.items()},
        }
        inputs = [{"path": str(p), "sha256": sha256_file(p)} for files in cameras.values() for p in files]
        calibration = Calibration(result.final_cameras, {"rig": result.rig}, {},
                                  {"source": f"ici calibrate {kind}", "report": report, "inputs": inputs})
        try:
            write_calibration(output, calibration, overwrite=overwrite)
        except OSError as exc:
            raise InputError(f"cannot write ({exc.strerror})", path=output) from exc
        lines = [f"calibrated {len(cameras)} cameras into {output}"]
        for name, c in report["cameras"].items():
            lines.append(f"  {name}: RMS {c['rms_px']} px over {c['views']} views"
                         + (f", rejected {len(c['rejected'])}" if c["rejected"] else "")
                         + (f", board not found in {len(c['not_found'])}" if c["not_found"] else ""))
        for name, p in report["pairs"].items():
            lines.append(f"  pair {name}: RMS {p['rms_px']} px over {p['frames']} frames, baseline {p['baseline_mm']} mm")
        emit(ctx, {"output": output, "report": report}, lines)

    # the decorator read the (empty) docstring already: the help is set on the command itself
    example = ("ici calibrate stereo --camera left='calib/left_*.png' --camera right='calib/right_*.png' "
               "--square-mm 25 -o calib.json" if kind == "stereo" else
               "ici calibrate rig --camera reference='c/reference_*.png' --camera right='c/right_*.png' "
               "--camera bottom='c/bottom_*.png' --square-mm 40 -o rig.json")
    command.help = (f"Calibrate a {'stereo pair' if kind == 'stereo' else 'rig of N cameras'} from board images."
                    "\n\nEach camera is calibrated alone (outlier views rejected), then each pair with "
                    f"stereoCalibrate and the intrinsics fixed.\n\n\b\nExample:\n  {example}")
    return command


calibrate.add_command(_rig_command("stereo"))
calibrate.add_command(_rig_command("rig"))


@calibrate.command("ici", context_settings={"show_default": True})
@click.option("--intrinsics", "intrinsics_glob", required=True,
              help="Area-mode images of the board in varied poses (glob or folder).")
@click.option("--transport", "positions_path", required=True, type=click.Path(dir_okay=False),
              help="positions.json: image name → trigger count of each image of the board lying on the stage "
                   "(names relative to the file's folder).")
@board_options
@click.option("--capture", "capture_path", type=click.Path(dir_okay=False), default=None,
              help="A capture whose sidecar gives the sensor rows, column offset and width.")
@click.option("--sensor-rows", type=ListOf(float), default=None, help="Sensor rows read out (instead of --capture).")
@click.option("--column-offset", type=int, default=0, help="Sensor column of capture column 0 (with --sensor-rows).")
@click.option("--width", type=int, default=0, help="Capture width in px (with --sensor-rows; 0 = to the sensor edge).")
@click.option("--board-thickness-mm", type=float, default=0.0, help="Board thickness: the stage lies this far below its face.")
@click.option("--reject-factor", type=float, default=3.0, help="Reject intrinsics views above this × the median error.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Calibration file (JSON).")
@overwrite_option
@click.pass_context
def calibrate_ici(ctx, intrinsics_glob, positions_path, board, inner_corners, square_mm, squares, marker_mm, dictionary,
                  legacy, capture_path, sensor_rows, column_offset, width, board_thickness_mm, reject_factor, output,
                  overwrite):
    """Calibrate a multi-line-scan camera: intrinsics, transport direction, step per trigger, stage plane.

    Intrinsics and distortion come from area-mode images of a board in varied poses; the transport
    from area-mode images of a board lying on the stage after known trigger counts.

    \b
    Examples:
      ici calibrate ici --intrinsics 'calib/intrinsics/*.png' --transport calib/transport/positions.json \
          --square-mm 8 --capture part/capture.tif -o calib.json
    """
    import numpy as np

    from ici_cli.calibrate.linescan import calibrate_transport, transport_uncertainty
    from ici_cli.calibrate.pinhole import CalibrationFailed, calibrate_camera
    from ici_cli.cameras import MultiLineScanCamera
    from ici_cli.errors import InputError, OutputExists, ProcessingError
    from ici_cli.io.calibration import write_calibration
    from ici_cli.io.capture import read_capture
    from ici_cli.io.images import expand_inputs
    from ici_cli.io.manifest import sha256_file
    from ici_cli.rig import Calibration

    if Path(output).exists() and not overwrite:
        raise OutputExists("exists; pass --overwrite to replace it", path=output)
    if (capture_path is None) == (sensor_rows is None):
        raise click.UsageError("give either --capture or --sensor-rows")
    positions_file = Path(positions_path)
    from ici_cli.io.documents import read_json

    document = read_json(positions_file, "positions")
    positions = document.get("positions", document) if isinstance(document, dict) else None
    if not isinstance(positions, dict) or not positions:
        raise InputError('expected {"positions": {"IMAGE": TRIGGERS, ...}}', path=positions_file)
    for name, value in positions.items():
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"positions.{name}: expected a whole number of triggers, got {value!r}", path=positions_file)
        if not (positions_file.parent / name).is_file():
            raise InputError(f"names {name}, which does not exist in {positions_file.parent}", path=positions_file)
    if len(positions) < 3:
        raise InputError(f"names {len(positions)} positions; at least 3 are needed", path=positions_file)
    if len(set(positions.values())) == 1:
        raise InputError("every position has the same trigger count: the transport cannot be measured",
                         path=positions_file)
    board_model = make_board(board, inner_corners, square_mm, squares, marker_mm, dictionary, legacy)
    from ici_cli.calibrate.boards import Chessboard

    if isinstance(board_model, Chessboard):
        # the transport's depth component rests on sub-tenth-pixel corners: the sector-based fit (0.013 px RMS
        # against cornerSubPix's 0.072 on the sample's boards) took the transport RMS from 0.071 to 0.010 px;
        # the rig calibrations keep cornerSubPix (with it the orthogonal rig's baselines are within 0.06 %,
        # with the sector-based fit one is 0.15 % off)
        board_model = dataclasses.replace(board_model, corner_fit="sector")
    intrinsics_files = expand_inputs(intrinsics_glob)
    views, missed = detect_all(board_model, intrinsics_files, "intrinsics")
    if not views:
        raise ProcessingError(f"the board was found in none of the {len(intrinsics_files)} intrinsics images")
    transport_files = [positions_file.parent / n for n in positions]
    stage, stage_missed = detect_all(board_model, transport_files, "transport")
    by_name = {path.name: stage.get(frame_of(path)) for path in transport_files}
    found = {n: d for n, d in by_name.items() if d is not None}
    try:
        # the stage images are board views too: calibrating the intrinsics with them ties the principal
        # point (which sets the direction of t) to the very images the transport is measured from
        intrinsics_views = {f"pose {k}": d for k, d in views.items()} | {f"stage {k}": d for k, d in found.items()}
        single = calibrate_camera(intrinsics_views, reject_factor=reject_factor)
        triggers = {n: positions[n] for n in found}
        transport = calibrate_transport(single.camera, found, triggers, board_thickness_mm=board_thickness_mm)
        uncertainty = transport_uncertainty(single, {f"pose {k}": d for k, d in views.items()}, found, triggers,
                                            transport)
    except CalibrationFailed as exc:
        raise ProcessingError(str(exc)) from exc
    if capture_path is not None:
        capture = read_capture(capture_path)
        rows, offset, capture_width = capture.sensor_rows, capture.column_offset, capture.width
    else:
        rows, offset, capture_width = tuple(sensor_rows), column_offset, width
    try:
        line_scan = MultiLineScanCamera(single.camera, rows, transport.transport_direction, transport.step_mm, offset,
                                        capture_width, transport.stage_plane)
    except ValueError as exc:
        raise InputError(str(exc)) from exc
    angle = float(np.degrees(np.arccos(np.clip(abs(transport.transport_direction[1]), -1, 1))))
    report = {
        "board": board_model.describe(),
        "intrinsics": {"rms_px": round(single.rms_px, 4), "views": len(single.per_view_rms_px),
                       "rejected": single.rejected, "not_found": missed,
                       "distortion_model": single.distortion_model, "coverage": single.coverage.describe(),
                       "principal_point_sigma_px": [round(v, 3) for v in uncertainty.principal_point_px],
                       "focal_sigma_percent": round(uncertainty.focal_percent, 4),
                       # a few px past the outermost corner the model holds: 5 % of the sensor's height
                       "covers_sensor_rows": single.coverage.covers_rows(
                           rows, margin_px=0.05 * single.camera.image_size[1])},
        "transport": {"direction": [round(float(v), 7) for v in transport.transport_direction],
                      "angle_to_sensor_columns_deg": round(angle, 4), "step_mm": round(transport.step_mm, 7),
                      "direction_sigma_deg": round(uncertainty.direction_deg, 4),
                      "rms_px": round(transport.rms_px, 4), "line_residual_mm": round(transport.line_residual_mm, 4),
                      "per_image_rms_px": {k: round(v, 4) for k, v in transport.per_image_rms_px.items()},
                      "not_found": stage_missed},
        "stage_plane": {"normal": [round(float(v), 7) for v in transport.stage_plane.normal],
                        "distance_mm": round(transport.stage_plane.distance_mm, 4)},
    }
    inputs = [{"path": str(p), "sha256": sha256_file(p)} for p in [*intrinsics_files, positions_file, *transport_files]]
    write_calibration(output, Calibration({}, {}, {"ici": line_scan},
                                          {"source": "ici calibrate ici", "report": report, "inputs": inputs}),
                      overwrite=overwrite)
    lines = [f"calibrated the line-scan camera into {output}",
             f"  intrinsics: RMS {report['intrinsics']['rms_px']} px over {report['intrinsics']['views']} views, "
             f"distortion {single.distortion_model}; {single.coverage.describe()}",
             f"  transport: t = {report['transport']['direction']} (±{uncertainty.direction_deg:.4f}° 1σ), "
             f"{report['transport']['step_mm']} mm/trigger, RMS {report['transport']['rms_px']} px over {len(found)} "
             "positions",
             f"  stage plane: n = {report['stage_plane']['normal']}, {report['stage_plane']['distance_mm']} mm"]
    if not report["intrinsics"]["covers_sensor_rows"]:
        # the lens model is extrapolated on the rows the capture reads: say so, it is the user's to fix
        message = (f"the board's corners reached rows {single.coverage.rows[0]:.0f}–{single.coverage.rows[1]:.0f} "
                   f"only, but the capture reads rows {min(rows):g}–{max(rows):g}: add intrinsics views with the board "
                   "near those rows")
        log.warning(message)
        lines.append(f"  warning: {message}")
    if uncertainty.direction_deg > TRANSPORT_SIGMA_WARNING_DEG:
        # the views, not the fit, limit t: say what would determine it better
        message = (f"these views determine the transport direction to ±{uncertainty.direction_deg:.3f}° (1σ; the "
                   f"principal point to ±{max(uncertainty.principal_point_px):.1f} px): for "
                   f"{TRANSPORT_SIGMA_WARNING_DEG}° take the intrinsics from a wider view of the lens (a larger "
                   "board filling the field at the working distance, or the lens calibrated once on a bench)")
        log.warning(message)
        lines.append(f"  warning: {message}")
    emit(ctx, {"output": output, "report": report}, lines)


#: the 1σ of the transport direction (°) above which `ici calibrate ici` warns: the heights' tilt error grows with it
TRANSPORT_SIGMA_WARNING_DEG = 0.01


@calibrate.command("import")
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(["opencv", "middlebury", "kitti"]), default=None,
              help="Input format (default: by suffix and content).")
@click.option("--image-size", type=ListOf(int), default=None, help="WIDTH,HEIGHT where the files do not say.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Calibration file (JSON).")
@overwrite_option
@click.pass_context
def import_command(ctx, files, fmt, image_size, output, overwrite):
    """Convert an OpenCV (stereo_calib: intrinsics.yml + extrinsics.yml), Middlebury calib.txt or KITTI
    calibration into an ici calibration file.

    \b
    Examples:
      ici calibrate import intrinsics.yml extrinsics.yml -o calib.json
      ici calibrate import calib_cam_to_cam.txt --format kitti --image-size 1242,375 -o kitti.json
    """
    from ici_cli.io.calibration import write_calibration
    from ici_cli.io.foreign import import_calibration

    calibration = import_calibration([Path(f) for f in files], format=fmt,
                                     image_size=tuple(image_size) if image_size else None)
    write_calibration(output, calibration, overwrite=overwrite)
    emit(ctx, {"output": output, "cameras": list(calibration.cameras)},
         [f"imported {len(calibration.cameras)} cameras into {output}"])


@calibrate.command("export")
@click.argument("calibration_file", type=click.Path(dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(["opencv", "middlebury", "kitti"]), required=True,
              help="opencv (stereo_calib's YAML/XML), middlebury (calib.txt, mm) or kitti (calib/*.txt, metres).")
@click.option("--rig", default=None, help="Rig to export (default: the first).")
@click.option("--pair", default=None, help="Pair to export (default: the rig's first).")
@click.option("--ndisp", type=click.IntRange(1), default=None,
              help="middlebury: the bound of the disparities to search, px (calib.txt's ndisp; default: the one an "
                   "imported calib.txt had).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output file.")
@overwrite_option
@click.pass_context
def export_command(ctx, calibration_file, fmt, rig, pair, ndisp, output, overwrite):
    """Write a pair of an ici calibration in another tool's format.

    opencv: stereo_calib's M1 D1 M2 D2 R T (and R1 R2 P1 P2 Q when rectified). middlebury and kitti hold rectified
    cameras: the pair's rectification is written (export the calibration.json `ici rectify` wrote; a pair that
    needs no rectification is written as it is); KITTI in metres, Middlebury in mm.

    \b
    Examples:
      ici calibrate export out/rect/calibration.json --format middlebury --ndisp 256 -o calib.txt
      ici calibrate export out/rect/calibration.json --format kitti -o calib_cam_to_cam.txt
    """
    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.foreign import export_calibration

    export_calibration(Path(output), read_calibration(calibration_file), format=fmt, rig=rig, pair=pair,
                       overwrite=overwrite, ndisp=ndisp)
    emit(ctx, {"output": output, "format": fmt}, [f"exported {calibration_file} as {fmt} to {output}"])
