"""``ici measure HEIGHTMAP --roi NAME=x0,y0,x1,y1 ... [--reference NAME]``: heights of regions in µm."""

from __future__ import annotations

from pathlib import Path

import re

import click

from ici_cli.cli.common import emit


def _roi(spec: str) -> tuple[str, tuple[int, int, int, int]]:
    match = re.fullmatch(r"([\w.-]+)=(\d+),(\d+),(\d+),(\d+)", spec.strip())
    if not match:
        raise click.BadParameter(f"{spec!r}: expected NAME=x0,y0,x1,y1 (px; x1, y1 exclusive)", param_hint="--roi")
    return match.group(1), tuple(int(match.group(i)) for i in range(2, 6))


def _roi_mm(spec: str, grid: dict, path) -> tuple[str, tuple[int, int, int, int]]:
    """A region in stage mm (a across, b along the transport) → the cells it covers entirely."""
    import math

    from ici_cli.errors import InputError

    number = r"(-?\d+(?:\.\d*)?)"
    match = re.fullmatch(rf"([\w.-]+)={number},{number},{number},{number}", spec.strip())
    if not match:
        raise click.BadParameter(f"{spec!r}: expected NAME=a0,b0,a1,b1 (stage mm)", param_hint="--roi-mm")
    if not all(k in grid for k in ("a0_mm", "b0_mm", "spacing_mm")):
        raise InputError("has no stage grid in its metadata (a0_mm, b0_mm, spacing_mm): use --roi in px", path=path)
    a0, b0, a1, b1 = (float(match.group(i)) for i in range(2, 6))
    s = float(grid["spacing_mm"])
    box = (math.ceil((a0 - grid["a0_mm"]) / s), math.ceil((b0 - grid["b0_mm"]) / s),
           math.floor((a1 - grid["a0_mm"]) / s), math.floor((b1 - grid["b0_mm"]) / s))
    return match.group(1), tuple(max(0, v) for v in box)


@click.command()
@click.argument("heightmap", type=click.Path(dir_okay=False))
@click.option("--roi", "rois", multiple=True,
              help="NAME=x0,y0,x1,y1: a region in px of the height map (x1, y1 exclusive); repeat.")
@click.option("--roi-mm", "rois_mm", multiple=True,
              help="NAME=a0,b0,a1,b1: a region in stage mm (a across, b along the transport), for height maps "
                   "written by `ici export-pointcloud`; repeat.")
@click.option("--reference", default=None, help="Region whose robust plane the others are measured from.")
@click.pass_context
def measure(ctx, heightmap, rois, rois_mm, reference):
    """Mean height, robust plane, flatness and the height above a reference region, per region, in µm.

    HEIGHTMAP is a float TIFF (or PFM) of heights in mm, NaN where unknown. The plane is a least-squares
    fit re-weighted with Tukey's biweight, so specks and glare do not tilt it; flatness is the RMS and
    the 1st–99th percentile spread of the residuals about it.

    \b
    Examples:
      ici measure out/points/height_map.tif --roi-mm step=-17,-85,17,-81 --roi-mm stage=-17,-79,17,-75 --reference stage
    """
    from ici_cli.errors import InputError
    from ici_cli.io.maps import read_map
    from ici_cli.measure import measure as run_measure

    from ici_cli.io.maps import read_map_metadata

    if not rois and not rois_mm:
        raise click.UsageError("give at least one --roi or --roi-mm")
    if Path(heightmap).suffix.lower() not in (".tif", ".tiff", ".pfm"):
        # a PNG would be read as a Middlebury disparity and the error would advise a --scale measure lacks
        raise InputError("not a height map: expected a float TIFF or PFM of heights in mm (the height_map.tif "
                         "`ici export-pointcloud` writes)", path=heightmap)
    grid = read_map_metadata(heightmap) if rois_mm else {}
    regions = dict([_roi(spec) for spec in rois] + [_roi_mm(spec, grid, heightmap) for spec in rois_mm])
    if len(regions) != len(rois) + len(rois_mm):
        raise click.BadParameter("a region name is given twice", param_hint="--roi")
    heights = read_map(heightmap)
    try:
        stats = run_measure(heights, regions, reference)
    except ValueError as exc:
        raise InputError(str(exc), path=heightmap) from exc
    header = f"{'region':<12}{'pixels':>8}{'mean µm':>11}{'median µm':>11}{'flat rms':>10}{'flat p2v':>10}"
    header += f"{'above ' + reference + ' µm':>16}" if reference else ""
    lines = [header]
    for s in stats:
        row = (f"{s.name:<12}{s.pixels:>8}{s.mean_um:>11.1f}{s.median_um:>11.1f}{s.flatness_rms_um:>10.2f}"
               f"{s.flatness_p2v_um:>10.2f}")
        if reference:
            row += f"{s.difference_um:>16.1f}"
        lines.append(row)
    document = {"heightmap": heightmap, "units": "µm", "reference": reference, "regions": [
        {"name": s.name, "box_px": list(regions[s.name]), "pixels": s.pixels, "mean_um": s.mean_um,
         "median_um": s.median_um, "flatness_rms_um": s.flatness_rms_um, "flatness_p2v_um": s.flatness_p2v_um,
         "tilt_um_per_px": list(s.tilt_um_per_px), "above_reference_um": s.difference_um} for s in stats]}
    emit(ctx, document, lines)
