"""``ici export-pointcloud MATCH_DIR --calib calib.json -o OUTDIR``: points from a match output.

Pinhole pairs (a calibration written by ``ici rectify``, with the pair's Q): OUTDIR/points.ply (binary, or
``--ascii``; ``.pcd`` with ``--format pcd``) in the reference camera frame (or a rig frame, ``--frame``), mm,
coloured from
``--image`` (the rectified reference as matched), and depth.tif (Z, mm) in the reference's orientation.
Line-scan stacks (a calibration with a line-scan camera, the match of ``rectified.tif --vertical``):
points at trigger 0 in the camera frame, height_map.tif on a regular stage grid (mm per cell in its
metadata and the manifest) and, with ``--stack``, the all-in-focus texture as colours and as a PNG.
"""

from __future__ import annotations

from pathlib import Path

import click

from ici_cli.cli.common import ListOf, choose_rig, emit, overwrite_option, run_into_folder


def _bounds(reduce, points) -> list[float]:
    """``reduce`` (np.fmin or np.fmax, which skip NaN) of each coordinate of points (N, 3), mm to 3 decimals:
    one pass per column, where nanmin copies the points to replace their NaN."""
    return [round(float(reduce.reduce(points[:, axis])), 3) for axis in range(points.shape[1])]


def _rectified_calibrated(match: Path, stack: str | None) -> bool:
    """Whether the matched stack was rectified with the calibration (False for `ici rectify --uncalibrated`):
    from the stack's rectified.json (--stack, or the one the match took its baselines from)."""
    from ici_cli.io.capture import read_rectified_sidecar
    from ici_cli.io.manifest import read_manifest

    candidates = [Path(stack)] if stack else []
    source = ((read_manifest(match) or {}).get("parameters") or {}).get("baselines_from")
    if source:
        candidates.append(Path(source).with_suffix(".tif"))
    for candidate in candidates:
        found = read_rectified_sidecar(candidate)
        if found is not None and "calibrated" in found[1]:
            return found[1]["calibrated"]
    return True


@click.command("export-pointcloud", context_settings={"show_default": True})
@click.argument("match_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--calib", "calib_path", required=True, type=click.Path(dir_okay=False), help="Calibration file.")
@click.option("--pair", default=None, help="Pinhole: the rectified pair (default: the rig's only pair).")
@click.option("--rig", "rig_name", default=None, help="Pinhole: the rig (default: the only one).")
@click.option("--frame", default=None,
              help="Pinhole: give the points in this frame of the rig (e.g. ground) instead of the reference camera's.")
@click.option("--image", type=click.Path(dir_okay=False), default=None,
              help="Pinhole: the rectified reference image the match used (colours).")
@click.option("--stack", type=click.Path(dir_okay=False), default=None,
              help="Line-scan: the rectified stack the match used (all-in-focus colours).")
@click.option("--format", "fmt", type=click.Choice(["ply", "pcd"]), default="ply", help="Point cloud format.")
@click.option("--ascii", "ascii_", is_flag=True, help="Write ASCII instead of binary.")
@click.option("--min-confidence", type=float, default=0.0, help="Drop points whose confidence is below this (0..1).")
@click.option("--keep-filled", is_flag=True,
              help="Also export the pixels the match filled from their neighbours (0 in its valid.tif): guesses "
                   "where the views disagreed or one of them did not see the point, not measurements.")
@click.option("--voxel-mm", type=float, default=0.0, help="Voxel downsampling size in mm (0 = off).")
@click.option("--outliers", type=ListOf(float), default=None,
              help="Statistical outlier removal: NEIGHBOURS,STD_RATIO (e.g. 20,2).")
@click.option("--spacing-mm", type=float, default=0.0,
              help="Line-scan: height map cell size in mm (0 = the step per trigger).")
@click.option("-o", "--output", "outdir", required=True, type=click.Path(file_okay=False), help="Output folder.")
@overwrite_option
@click.pass_context
def export_pointcloud(ctx, match_dir, calib_path, pair, rig_name, frame, image, stack, fmt, ascii_, min_confidence, keep_filled, voxel_mm,
                      outliers, spacing_mm, outdir, overwrite):
    """Turn a disparity map (an `ici match` output folder) into a point cloud and a depth or height map.

    \b
    Examples:
      ici export-pointcloud out/heights --calib calib.json --stack out/rectified/rectified.tif -o out/points
      ici export-pointcloud out/match --calib out/rect/calibration.json --voxel-mm 2 -o out/cloud
    """
    import numpy as np

    from ici_cli.errors import InputError, ProcessingError
    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.images import read_image, read_tiff, write_image
    from ici_cli.io.maps import read_map, write_map
    from ici_cli.pointcloud import pinhole_points, write_binary_ply_chunks, write_point_cloud

    match = Path(match_dir)
    for name in ("disparity.tif", "confidence.tif"):
        if not (match / name).is_file():
            raise InputError(f"has no {name}: not an `ici match` output", path=match)
    calibration = read_calibration(calib_path)
    line_scan = bool(calibration.line_scan_cameras) and pair is None and not calibration.rigs
    if outliers is not None and len(outliers) != 2:
        raise click.BadParameter("expected NEIGHBOURS,STD_RATIO", param_hint="--outliers")
    # a match that wrote valid.tif filled its invalid pixels from their neighbours: those are not exported unless
    # asked for (a point cloud of guesses at occlusions and mismatches is silently wrong geometry)
    validity = None if keep_filled or not (match / "valid.tif").is_file() else match / "valid.tif"
    inputs = [match / "disparity.tif", match / "confidence.tif", Path(calib_path)] + \
        [Path(p) for p in (image, stack, validity) if p]

    def work(out, manifest):
        disparity = read_map(match / "disparity.tif")
        confidence = read_map(match / "confidence.tif")
        if confidence.shape != disparity.shape:
            raise InputError(f"confidence is {confidence.shape} but disparity is {disparity.shape}", path=match)
        # a NaN confidence counts as 0 (kept at the default threshold 0): one comparison, no NaN-free copy
        keep = ~(confidence < min_confidence) if min_confidence <= 0 else confidence >= min_confidence
        results = {}
        if validity is not None:
            measured = read_map(validity) > 0
            if measured.shape != disparity.shape:
                raise InputError(f"valid.tif is {measured.shape} but disparity is {disparity.shape}", path=match)
            results["filled_left_out"] = int(np.count_nonzero(keep & ~measured))
            keep &= measured
        with manifest.stage("points"):
            if line_scan:
                from ici_cli.heights import CHUNK_POINTS, check_disparity_width, line_scan_surface, surfaces_height_map
                from ici_cli.rectify.linescan import plan

                if len(calibration.line_scan_cameras) != 1:
                    raise InputError("holds several line-scan cameras", path=calib_path)
                camera = next(iter(calibration.line_scan_cameras.values()))
                rect = plan(camera, calibrated=_rectified_calibrated(match, stack))
                try:  # before any chunk is made (they are made lazily, inside the passes below)
                    check_disparity_width(disparity.shape[1], rect)
                except ValueError as exc:
                    raise InputError(f"{exc} (was the capture rectified with this calibration?)", path=match) from exc
                # NaN where no point is kept: it carries through to the depths and heights
                kept = np.where(keep, disparity, np.float32(np.nan))
                texture = None
                if stack:
                    from ici_cli.texture import all_in_focus

                    views = read_tiff(stack)
                    if views.ndim != 3 or views.shape[1:] != disparity.shape:
                        raise InputError(f"stack is {views.shape} but the disparity is {disparity.shape}", path=stack)
                    from ici_cli.levels import as_uint8, grey_levels, on_8bit_scale

                    # a 12- or 16-bit capture's texture on the 8-bit scale, as the matcher saw it
                    texture = on_8bit_scale(all_in_focus(views, disparity, list(rect.baselines), rect.reference_view),
                                            grey_levels([views]))
                    del views
                    write_image(out.path("all_in_focus.png"), as_uint8(texture))
                # the capture a chunk of triggers at a time: a 20 000-trigger capture's surface, points and colours
                # would be 600 MB of fresh arrays (slow to touch on this kind of virtual machine)
                rows = max(1, CHUNK_POINTS // disparity.shape[1])

                def surfaces():
                    for k in range(0, disparity.shape[0], rows):
                        yield line_scan_surface(kept[k: k + rows], rect, first_trigger=k)

                def cloud():  # (finite points float32, colours 0..1 or None) per chunk
                    for part in surfaces():
                        chunk = part.points(np.float32).reshape(-1, 3)
                        finite = np.isfinite(part.depth).reshape(-1)
                        colour = None
                        if texture is not None:
                            grey = np.clip(texture[part.first_trigger: part.first_trigger + part.depth.shape[0]]
                                           / 255.0, 0, 1).reshape(-1)
                            colour = np.repeat(grey[finite][:, None], 3, axis=1)
                        yield (chunk if finite.all() else chunk[finite]), colour

                grid = surfaces_height_map(surfaces, rect.camera, spacing_mm=spacing_mm or None)
                write_map(out.path("height_map.tif"), grid.heights, metadata=grid.metadata())
                results["height_map"] = {"size": [int(grid.heights.shape[1]), int(grid.heights.shape[0])],
                                         "spacing_mm": grid.spacing_mm,
                                         "valid_percent": round(100 * float(np.isfinite(grid.heights).mean()), 2)}
                count = int(np.isfinite(kept).sum())
                points = colours = None
                if not (fmt == "ply" and not ascii_ and voxel_mm <= 0 and outliers is None):  # Open3D's: in one piece
                    parts = list(cloud())
                    points = np.concatenate([c for c, _ in parts]) if parts else np.empty((0, 3), np.float32)
                    colours = None if texture is None else np.concatenate([c for _, c in parts])
            else:
                name, rig = choose_rig(calibration, rig_name, calib_path)
                pair_name = pair or (next(iter(rig.pairs)) if len(rig.pairs) == 1 else None)
                if pair_name not in rig.pairs:
                    raise InputError(f"rig {name!r} has pairs {', '.join(rig.pairs)}: name one with --pair",
                                     path=calib_path)
                rect = calibration.pair_rectification(name, pair_name)
                if rect is None:
                    raise InputError(f"pair {pair_name!r} has no rectification: use the calibration.json "
                                     "that `ici rectify` wrote", path=calib_path)
                expected = rect.image_size[::-1] if not rect.transposed else rect.image_size
                if disparity.shape != tuple(expected):
                    raise InputError(f"disparity is {disparity.shape[1]}x{disparity.shape[0]} but pair "
                                     f"{pair_name!r} was rectified at {rect.image_size[0]}x{rect.image_size[1]}"
                                     + (" (transposed)" if rect.transposed else ""), path=match)
                points = pinhole_points(np.where(keep, disparity, np.nan), rect)
                depth = points[..., 2].copy()
                if frame is not None:
                    if frame not in rig.frames:
                        raise InputError(f"rig {name!r} has no frame {frame!r} (it has "
                                         f"{', '.join(rig.frames) or 'none'})", path=calib_path)
                    # rig frames map frame coordinates into the reference camera's: invert for points
                    points = rig.frames[frame].inverse().apply(points.reshape(-1, 3)).reshape(points.shape)
                colours = None
                if image:
                    picture = read_image(image)
                    picture = np.swapaxes(picture, 0, 1) if rect.transposed else picture
                    if picture.shape[:2] != points.shape[:2]:
                        raise InputError(f"image is {picture.shape[1]}x{picture.shape[0]}, the points "
                                         f"{points.shape[1]}x{points.shape[0]}", path=image)
                    rgb = picture if picture.ndim == 3 else np.repeat(picture[..., None], 3, axis=2)
                    from ici_cli.levels import grey_levels, on_8bit_scale

                    colours = np.clip(on_8bit_scale(rgb, grey_levels([rgb])) / 255.0, 0, 1).astype(np.float64)
                write_map(out.path("depth.tif"), depth.astype(np.float32),
                          metadata={"units": "mm", "frame": "reference camera", "invalid": "NaN"})
        with manifest.stage("write"):
            try:
                if points is None:  # a line-scan capture's binary PLY, written a chunk of triggers at a time
                    if count == 0:
                        raise ValueError("no valid point to write (every disparity is invalid or below the "
                                         "confidence threshold)")
                    low, high = np.full(3, np.inf), np.full(3, -np.inf)

                    def bounded():
                        for chunk, colour in cloud():
                            if chunk.shape[0]:
                                np.minimum(low, _bounds(np.fmin, chunk), out=low)
                                np.maximum(high, _bounds(np.fmax, chunk), out=high)
                            yield chunk, colour

                    count = write_binary_ply_chunks(out.path(f"points.{fmt}"), count, bounded(),
                                                    colours=texture is not None)
                    bounds = [[float(v) for v in low], [float(v) for v in high]]
                else:
                    count = write_point_cloud(out.path(f"points.{fmt}"), points, colours, ascii=ascii_,
                                              voxel_mm=voxel_mm, outliers=tuple(outliers) if outliers else None)
                    # a point with no disparity is NaN in all three coordinates: NaN-aware bounds are the points'
                    flat = points.reshape(-1, 3)
                    bounds = [_bounds(np.fmin, flat), _bounds(np.fmax, flat)]
            except ValueError as exc:
                raise ProcessingError(str(exc)) from exc
            except OSError as exc:
                raise ProcessingError(str(exc)) from exc
        results.update({"points": count, "mode": "line-scan" if line_scan else "pinhole",
                        "frame": "camera at trigger 0" if line_scan else (frame or "reference camera"),
                        "bounds_mm": bounds})
        return results

    summary = run_into_folder(ctx, outdir=Path(outdir), overwrite=overwrite,
                              parameters={"pair": pair, "rig": rig_name, "frame": frame, "format": fmt, "ascii": ascii_,
                                          "min_confidence": min_confidence, "keep_filled": keep_filled,
                                          "voxel_mm": voxel_mm,
                                          "outliers": outliers, "spacing_mm": spacing_mm}, inputs=inputs, work=work)
    res = summary["results"]
    lines = ([f"{outdir}: up to date (same inputs and parameters)"] if summary["status"] == "skipped" else
             [f"exported {res['points']} points ({res['mode']}) into {outdir}"
              + (f", {res['filled_left_out']} pixels the match filled left out (--keep-filled keeps them)"
                 if res.get("filled_left_out") else "")]
             + ([f"  height map {res['height_map']['size'][0]}×{res['height_map']['size'][1]} cells of "
                 f"{res['height_map']['spacing_mm']:.4g} mm"] if "height_map" in res else []))
    emit(ctx, summary, lines)
