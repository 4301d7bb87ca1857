"""``ici rectify CAPTURE --calib calib.json -o OUTDIR``: the virtual-image-plane rectification of a
multi-line-scan capture. Writes OUTDIR/rectified.tif (L, T, W') with its sidecar rectified.json
(sensor rows, reference view, baselines, per-column height per disparity) and the manifest."""

from __future__ import annotations

import json
from pathlib import Path

from ici_cli.cli.common import emit, run_into_folder


def rectify_capture(ctx, capture_path, calib_path, line_scan_name, uncalibrated, outdir, overwrite):
    from ici_cli.errors import InputError
    from ici_cli.io.atomic import atomic_write_text
    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.capture import read_capture, read_sidecar, sidecar_path
    from ici_cli.io.images import write_tiff
    from ici_cli.rectify.linescan import plan, rectify_stack

    calibration = read_calibration(calib_path)
    cameras = calibration.line_scan_cameras
    if line_scan_name is None:
        if len(cameras) != 1:
            raise InputError(f"holds {len(cameras)} line-scan cameras; name one with --line-scan", path=calib_path)
        line_scan_name = next(iter(cameras))
    if line_scan_name not in cameras:
        raise InputError(f"has no line-scan camera {line_scan_name!r}", path=calib_path)
    cam = cameras[line_scan_name]
    read_sidecar(sidecar_path(capture_path))  # a missing or broken sidecar is refused before any work
    inputs = [Path(capture_path), sidecar_path(capture_path), Path(calib_path)]

    def work(out, manifest):
        with manifest.stage("read"):
            capture = read_capture(capture_path)
        if tuple(capture.sensor_rows) != tuple(cam.sensor_rows):
            raise InputError(f"sensor rows {list(capture.sensor_rows)} differ from the calibration's "
                             f"{list(cam.sensor_rows)}", path=sidecar_path(capture_path))
        if capture.column_offset != cam.column_offset or capture.width != cam.width:
            raise InputError(f"columns {capture.column_offset}..{capture.column_offset + capture.width - 1} differ "
                             f"from the calibration's {cam.column_offset}..{cam.column_offset + cam.width - 1}",
                             path=capture_path)
        with manifest.stage("maps"):
            try:
                rectification = plan(cam, calibrated=not uncalibrated)
            except ValueError as exc:
                raise InputError(str(exc), path=calib_path) from exc
        with manifest.stage("remap"):
            rectified = rectify_stack(capture.images, rectification)
        with manifest.stage("write"):
            write_tiff(out.path("rectified.tif"), rectified)
            sidecar = {"sensor_rows": list(cam.sensor_rows), "column_offset": 0, "line_scan_camera": line_scan_name,
                       "step_mm": cam.step_mm, **rectification.to_dict()}
            atomic_write_text(out.path("rectified.json"), json.dumps(sidecar, indent=1) + "\n")
        return {"views": int(rectified.shape[0]), "triggers": int(rectified.shape[1]), "width": int(rectified.shape[2]),
                "calibrated": not uncalibrated, "reference_view": rectification.reference_view,
                "baselines": [round(float(b), 4) for b in rectification.baselines]}

    summary = run_into_folder(ctx, outdir=Path(outdir), overwrite=overwrite,
                              parameters={"line_scan": line_scan_name, "uncalibrated": uncalibrated},
                              inputs=inputs, work=work)
    res = summary["results"]
    lines = ([f"{outdir}: up to date (same inputs and parameters)"] if summary["status"] == "skipped" else
             [f"rectified {res['views']} views × {res['triggers']} triggers × {res['width']} px into {outdir}"
              + ("" if res["calibrated"] else " (uncalibrated: no lens or transport correction)")])
    emit(ctx, summary, lines)
