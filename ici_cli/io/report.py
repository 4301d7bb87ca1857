"""Read output folders and ``ici run`` workspaces into the sections of an HTML report (``ici_cli.report``).

Any folder with a ``manifest.json`` written by an ici command is an output; a workspace is a folder of capture
folders, each with step folders (and ``manifest.json`` / ``failure.json`` for the capture). A map the page
shows is read here; nothing is written.
"""

from __future__ import annotations

import json
from pathlib import Path

from ici_cli.errors import InputError
from ici_cli.report import Section, Table, image_figure, map_figure
from ici_cli.words import in_words


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _is_output(folder: Path) -> bool:
    manifest = _read_json(folder / "manifest.json") if folder.is_dir() else None
    return bool(manifest) and manifest.get("tool") == "ici"


def _plain(value) -> str:
    return in_words(value, mapping_separator="; ")  # a table cell: "; " between a mapping's entries


def _maps(folder: Path, command: str) -> list:
    """The figures of an output folder, by the files it holds."""
    from ici_cli.io.images import read_image, read_tiff
    from ici_cli.io.maps import read_map

    figures = []

    def add_map(name, title, unit, scale=1.0, **limits):
        if (folder / name).is_file():
            figures.append(map_figure(title, read_map(folder / name) * scale, unit, **limits))

    if command.startswith("export-pointcloud") and (folder / "height_map.tif").is_file():
        add_map("height_map.tif", "Height above the stage", "µm", 1000.0)
    add_map("disparity.tif", "Disparity", "px")
    add_map("depth.tif", "Depth", "mm")
    add_map("confidence.tif", "Confidence", "(0 … 1)", low=0.0, high=1.0)
    for fault in sorted(folder.glob("fault_*.tif")):
        add_map(fault.name, f"Fault score of the {fault.stem[len('fault_'):]} pair (Meier et al. 2014)", "")
    for texture in sorted(folder.glob("texture_*.tif")):
        add_map(texture.name, f"Share of the texture along the {texture.stem[len('texture_'):]} pair's baseline",
                "(0 … 1)", low=0.0, high=1.0)
    for risk in sorted(folder.glob("risk_*.tif")):
        add_map(risk.name, f"Risk of the {risk.stem[len('risk_'):]} pair (lower is better)", "")
    for name, title in (("overlay.png", "Spaces on the reference image (green vacant, red occupied, yellow "
                                        "unknown)"), ("all_in_focus.png", "All-in-focus texture")):
        if (folder / name).is_file():
            figures.append(image_figure(title, read_image(folder / name)))
    if command.startswith("rectify") and (folder / "rectified.tif").is_file():
        stack = read_tiff(folder / "rectified.tif")
        sidecar = _read_json(folder / "rectified.json") or {}
        reference = int(sidecar.get("reference_view", stack.shape[0] // 2)) if stack.ndim == 3 else 0
        view = stack[reference] if stack.ndim == 3 else stack
        from ici_cli.levels import as_uint8, grey_levels, on_8bit_scale

        figures.append(image_figure("Rectified reference view", as_uint8(on_8bit_scale(view, grey_levels([view])))))
    return figures


def _tables(folder: Path, manifest: dict) -> list[Table]:
    tables = []
    results = manifest.get("results") or {}
    vacancy = _read_json(folder / "vacancy.json")
    if vacancy:
        rows = [[str(s.get("id")), str(s.get("permit", "")), str(s.get("status")),
                 _plain(s.get("probability")), _plain(s.get("inside"))] for s in vacancy.get("spaces", [])]
        tables.append(Table("Spaces (Wah 2014)", ["space", "permit", "status", "probability", "points inside"], rows))
    validity = results.get("validity_percent")
    if validity:
        tables.append(Table("Validity of the pixels (validity.tif)", ["reason", "% of the pixels"],
                            [[k.replace("_", " "), _plain(v)] for k, v in validity.items()]))
    shown = {k: v for k, v in results.items() if k not in ("validity_percent", "spaces", "regions")}
    if shown:
        tables.append(Table("Results", ["", ""], [[k.replace("_", " "), _plain(v)] for k, v in shown.items()]))
    parameters = manifest.get("parameters") or {}
    sources = manifest.get("parameter_sources") or {}
    if parameters:
        tables.append(Table("Parameters", ["parameter", "value", "from"],
                            [[k.replace("_", "-"), _plain(v), sources.get(k, "")] for k, v in parameters.items()]))
    timings = manifest.get("timings_s") or {}
    if timings:
        tables.append(Table("Time", ["stage", "seconds"], [[k, f"{v:.2f}"] for k, v in timings.items()]))
    return tables


def output_section(folder: Path, title: str | None = None) -> Section:
    """The section of one output folder (its manifest says which command made it)."""
    manifest = _read_json(folder / "manifest.json") or {}
    command = str(manifest.get("command", ""))
    section = Section(title or f"{folder.name}: ici {command}", status="done",
                      note=f"{folder} · made {manifest.get('created', '?')} by ici {manifest.get('version', '?')}")
    try:
        section.figures = _maps(folder, command)
    except InputError as exc:  # a damaged map is reported on the page, not a reason to give no page
        section.note += f" · a map could not be read: {exc}"
    section.tables = _tables(folder, manifest)
    return section


def _measure_table(path: Path) -> Table | None:
    document = _read_json(path)
    if not document or "regions" not in document:
        return None
    rows = [[str(r.get("name")), _plain(r.get("median_um")), _plain(r.get("mean_um")), _plain(r.get("count"))]
            for r in document["regions"]]
    return Table("Measured regions (ici measure)", ["region", "median µm", "mean µm", "cells"], rows)


def collect(path: Path) -> tuple[str, list[Section], Table | None]:
    """(title, sections, overview) of an output folder, a workspace, or a folder of outputs."""
    path = Path(path)
    if not path.is_dir():
        raise InputError("is not a folder (give an output folder or an `ici run` workspace)", path=path)
    if _is_output(path):
        return f"ici report: {path.name}", [output_section(path)], None
    children = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
    captures = [c for c in children if _is_capture(c)]
    if captures or (path / ".ici-run.lock").is_file():
        # a workspace: folders with step outputs but no record yet are captures the last run did not finish
        captures = [c for c in children if _is_capture(c) or any(_is_output(s) for s in c.iterdir() if s.is_dir())]
        return f"ici report: workspace {path.name}", [_capture_section(c) for c in captures], _overview(captures)
    # a folder of outputs, and of folders of outputs (one level down)
    sections = []
    for child in children:
        if _is_output(child):
            sections.append(output_section(child))
        else:
            sections += [output_section(o, f"{child.name}/{o.name}: ici {(_read_json(o / 'manifest.json') or {}).get('command', '')}")
                         for o in sorted(p for p in child.iterdir() if p.is_dir()) if _is_output(o)]
    if sections:
        return f"ici report: {path.name}", sections, None
    raise InputError("holds no ici output (no manifest.json of an ici command) and no `ici run` captures", path=path)


def _is_capture(folder: Path) -> bool:
    """A capture folder of an `ici run` workspace: its record (job hash and steps) or its failure.json."""
    record = _read_json(folder / "manifest.json")
    return (folder / "failure.json").is_file() or bool(record and "job_hash" in record and "steps" in record
                                                       and record.get("tool") != "ici")


#: the chain's order, for the step folders of a capture
CHAIN = ("rectify", "match", "fuse", "export-pointcloud", "vacancy")


def _steps(capture: Path) -> list[Path]:
    """The capture's step outputs in the order of the chain."""
    found = [s for s in capture.iterdir() if _is_output(s)]
    return sorted(found, key=lambda s: (CHAIN.index(s.name) if s.name in CHAIN else len(CHAIN), s.name))


def _status(capture: Path) -> str:
    return ("failed" if (capture / "failure.json").is_file() else
            "done" if _is_capture(capture) else "unfinished")


def _capture_section(capture: Path) -> Section:
    failure = _read_json(capture / "failure.json")
    status = _status(capture)
    section = Section(f"Capture {capture.name}", status=status,
                      note=(f"failed at {failure['step']}: {failure['error']}" if failure else ""))
    for step in _steps(capture):
        part = output_section(step, f"{capture.name} · {step.name}")
        section.figures += [type(f)(f"{step.name}: {f.title}", f.png, f.caption, f.colour_bar) for f in part.figures]
        section.tables += [Table(f"{step.name}: {t.title}", t.header, t.rows) for t in part.tables
                           if t.title != "Parameters"]
    measured = _measure_table(capture / "measure.json")
    if measured:
        section.tables.insert(0, measured)
    return section


def _overview(captures: list[Path]) -> Table:
    rows = []
    for capture in captures:
        record = _read_json(capture / "manifest.json")
        failure = _read_json(capture / "failure.json")
        steps = [s.name for s in _steps(capture)]
        seconds = sum(record.get("seconds", {}).values()) if record and not failure else None
        rows.append([capture.name, _status(capture), ", ".join(steps),
                     f"{seconds:.1f}" if seconds is not None else "",
                     f"{failure['step']}: {failure['error']}" if failure else ""])
    return Table("Captures", ["capture", "status", "steps", "seconds", "failure"], rows)


__all__ = ["collect", "output_section"]
