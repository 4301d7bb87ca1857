"""``ici rectify``: rectified images for the named pairs of a rig, or a rectified line-scan stack.

Pinhole pairs::

    ici rectify --calib calib.json --camera left=GLOB --camera right=GLOB [--pair main] -o OUTDIR

writes OUTDIR/PAIR/CAMERA/NAME for every input image (multi-page TIFFs stay stacks) and
OUTDIR/calibration.json: the input calibration with each pair's rectification (R1 R2 P1 P2 Q, size,
``transposed``). A vertical pair's images are written transposed so that ``ici match`` sees a
horizontal pair.
"""

from __future__ import annotations

from pathlib import Path

import click

from ici_cli.cli.common import emit, overwrite_option, run_into_folder


@click.command(context_settings={"show_default": True})
@click.argument("capture", required=False, type=click.Path(dir_okay=False))
@click.option("--calib", "calib_path", required=True, type=click.Path(dir_okay=False), help="Calibration file.")
@click.option("--camera", "camera_specs", multiple=True, help="NAME=GLOB: images of one camera of the rig (repeat).")
@click.option("--pair", "pair_names", multiple=True, help="Pairs to rectify (default: every pair of the rig).")
@click.option("--rig", "rig_name", default=None, help="Rig of the calibration file (default: its only rig).")
@click.option("--alpha", type=float, default=0.0, help="0: only valid pixels; 1: every source pixel (OpenCV).")
@click.option("--line-scan", "line_scan_name", default=None,
              help="Line-scan camera of the calibration (default: its only one) for a CAPTURE.")
@click.option("--uncalibrated", is_flag=True, help="Line-scan: skip the lens and transport correction (comparison).")
@click.option("-o", "--output", "outdir", required=True, type=click.Path(file_okay=False), help="Output folder.")
@overwrite_option
@click.pass_context
def rectify(ctx, capture, calib_path, camera_specs, pair_names, rig_name, alpha, line_scan_name, uncalibrated, outdir,
            overwrite):
    """Rectify images of a calibrated rig, or a multi-line-scan CAPTURE (TIFF + sidecar).

    \b
    Examples:
      ici rectify part/capture.tif --calib calib.json -o out/rectified
      ici rectify --calib rig.json --camera left=left.png --camera right=right.png -o out/rect
    """
    if capture:
        from ici_cli.cli.rectify_ici import rectify_capture

        return rectify_capture(ctx, capture, calib_path, line_scan_name, uncalibrated, outdir, overwrite)
    from ici_cli.cli.calibrate import _camera_specs
    from ici_cli.errors import InputError
    from ici_cli.io.calibration import read_calibration, write_calibration
    from ici_cli.io.images import TIFF_SUFFIXES, read_image, read_tiff, write_image, write_tiff
    from ici_cli.rectify.pinhole import rectify_pair, remap
    from ici_cli.rig import Calibration, Rig, StereoPair

    if not camera_specs:
        raise click.UsageError("give --camera NAME=GLOB for the cameras to rectify, or a line-scan CAPTURE")
    calibration = read_calibration(calib_path)
    if rig_name is None:
        if len(calibration.rigs) != 1:
            raise InputError(f"holds {len(calibration.rigs)} rigs; name one with --rig", path=calib_path)
        rig_name = next(iter(calibration.rigs))
    if rig_name not in calibration.rigs:
        raise InputError(f"has no rig {rig_name!r}", path=calib_path)
    rig = calibration.rigs[rig_name]
    pairs = list(pair_names) or list(rig.pairs)
    for name in pairs:
        if name not in rig.pairs:
            raise InputError(f"rig {rig_name!r} has no pair {name!r} (it has: {', '.join(rig.pairs) or 'none'})",
                             path=calib_path)
    cameras = _camera_specs(camera_specs)
    for name in pairs:
        for cam in (rig.pairs[name].reference, rig.pairs[name].other):
            if cam not in cameras:
                raise click.UsageError(f"pair {name} needs images of camera {cam}: add --camera {cam}=GLOB")
    inputs = [Path(calib_path)] + [p for files in cameras.values() for p in files]

    def work(out, manifest):
        updated = dict(rig.pairs)
        written = 0
        for name in pairs:
            pair = rig.pairs[name]
            relative = rig.poses[pair.other].compose(rig.poses[pair.reference].inverse())
            with manifest.stage(f"maps {name}"):
                rectification, maps = rectify_pair(calibration.cameras[pair.reference],
                                                   calibration.cameras[pair.other], relative, alpha=alpha)
            updated[name] = StereoPair(pair.reference, pair.other, rectification)
            with manifest.stage(f"remap {name}"):
                for cam, cam_maps in ((pair.reference, maps.reference), (pair.other, maps.other)):
                    expected = calibration.cameras[cam].image_size
                    for path in cameras[cam]:
                        tiff = path.suffix.lower() in TIFF_SUFFIXES
                        image = read_tiff(path) if tiff else read_image(path)
                        stack = image if (tiff and image.ndim == 3 and image.shape[-1] not in (3, 4)) else None
                        frames = list(stack) if stack is not None else [image]
                        if (frames[0].shape[1], frames[0].shape[0]) != tuple(expected):
                            raise InputError(f"image is {frames[0].shape[1]}x{frames[0].shape[0]} but camera {cam} "
                                             f"was calibrated at {expected[0]}x{expected[1]}", path=path)
                        rectified = [remap(f, cam_maps, transposed=rectification.transposed) for f in frames]
                        # rectified images are written losslessly: PNG, or TIFF for TIFF inputs
                        target = out.path(f"{name}/{cam}/{path.name if tiff else path.stem + '.png'}")
                        if stack is not None:
                            import numpy as np

                            write_tiff(target, np.stack(rectified))
                        else:
                            write_image(target, rectified[0])
                        written += 1
        rigs = dict(calibration.rigs)
        rigs[rig_name] = Rig(rig.reference, rig.poses, updated, rig.frames)
        write_calibration(out.path("calibration.json"), Calibration(calibration.cameras, rigs,
                                                                    calibration.line_scan_cameras, calibration.info))
        from ici_cli.rectify.pinhole import baseline_px_mm

        return {"pairs": {n: {"transposed": updated[n].rectification.transposed,
                              "focal_px": round(baseline_px_mm(updated[n].rectification)[0], 3),
                              "baseline_mm": round(baseline_px_mm(updated[n].rectification)[1], 4)} for n in pairs},
                "images": written}

    summary = run_into_folder(ctx, outdir=Path(outdir), overwrite=overwrite,
                              parameters={"rig": rig_name, "pairs": pairs, "alpha": alpha}, inputs=inputs, work=work)
    if summary["status"] == "skipped":
        lines = [f"{outdir}: up to date (same inputs and parameters); nothing rectified"]
    else:
        res = summary["results"]
        lines = [f"rectified {res['images']} images into {outdir}"] + [
            f"  pair {n}: f = {p['focal_px']} px, baseline {p['baseline_mm']} mm" + (" (stored transposed)" if p["transposed"] else "")
            for n, p in res["pairs"].items()]
    emit(ctx, summary, lines)
