"""Batch processing of capture folders: a pipeline (steps + their options, a TOML file), the wiring of each
step to the outputs of the previous ones in a fixed workspace layout, and one capture processed at a time
by whichever executor (``ici_cli.run.executors``).

Workspace layout (the contract between steps, docs/operations.md)::

    WORKSPACE/<capture>/<step>/...        one folder per step, written atomically by the step itself
    WORKSPACE/<capture>/measure.json      the ``measure`` step's table (it writes no folder)
    WORKSPACE/<capture>/manifest.json     written last: the capture's job hash, steps, outputs
    WORKSPACE/<capture>/failure.json      present while the capture's last attempt failed (one-line reason)

Captures: a folder holding ``capture.tif`` (a multi-line-scan capture and its sidecar) or a pair
``left.*`` / ``right.*`` (names as in the rig's pair, or literally left/right).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ici_cli.errors import InputError

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp")


@dataclass(frozen=True)
class Capture:
    """One capture to process: its name (the workspace folder), kind (``line-scan`` or ``pair``), files."""

    name: str
    kind: str
    folder: Path
    files: dict[str, Path]


def find_capture(path: Path) -> Capture:
    """The capture a folder holds; InputError naming the folder when it is neither kind."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() in (".tif", ".tiff"):
        return Capture(path.stem, "line-scan", path.parent, {"capture": path})
    if not path.is_dir():
        raise InputError("is neither a capture folder nor a capture TIFF", path=path)
    if (path / "capture.tif").is_file():
        return Capture(path.name, "line-scan", path, {"capture": path / "capture.tif"})
    images = {p.stem.lower(): p for p in sorted(path.iterdir()) if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES}
    if "left" in images and "right" in images:
        return Capture(path.name, "pair", path, {"left": images["left"], "right": images["right"]})
    raise InputError("holds no capture.tif and no left/right image pair", path=path)


@dataclass(frozen=True)
class Step:
    """A pipeline step: the ``ici`` command, the kinds of capture it applies to, and its wiring, a function
    (capture, capture workspace, tables) -> the command's arguments before the user's options."""

    command: str
    kinds: tuple[str, ...]
    wiring: Callable[[Capture, Path, dict], list[str]]
    output: str  # the folder (or file) it leaves in the capture workspace


def _rectified_pair(work: Path) -> tuple[Path, Path]:
    """The rectified images `ici rectify` wrote for the rig's only pair (layout: PAIR/CAMERA/FILE)."""
    pairs = [p for p in sorted((work / "rectify").iterdir()) if p.is_dir()]
    if len(pairs) != 1:
        raise InputError("the pipeline handles rigs with one pair", path=work / "rectify")
    cams = [c for c in sorted(pairs[0].iterdir()) if c.is_dir()]
    files = {c.name: next(iter(sorted(c.iterdir()))) for c in cams}
    reference, other = _only_pair(work / "rectify" / "calibration.json")
    return files[reference], files[other]


def _only_pair(calib: Path | str) -> tuple[str, str]:
    """The reference and other camera of the calibration's only rig with its only pair."""
    from ici_cli.io.calibration import read_calibration

    rigs = read_calibration(calib).rigs
    rig = next(iter(rigs.values()), None)
    if len(rigs) != 1 or len(rig.pairs) != 1:
        raise InputError("pair captures need a calibration with one rig of one pair", path=calib)
    pair = next(iter(rig.pairs.values()))
    return pair.reference, pair.other


def _pair_cameras(tables: dict) -> tuple[str, str]:
    return _only_pair(tables["pipeline"]["calib"])


def _rectify(capture: Capture, work: Path, tables: dict) -> list[str]:
    calib = tables["pipeline"]["calib"]
    if capture.kind == "line-scan":
        return [str(capture.files["capture"]), "--calib", calib, "-o", str(work / "rectify")]
    reference, other = _pair_cameras(tables)
    return ["--calib", calib, "--camera", f"{reference}={capture.files['left']}",
            "--camera", f"{other}={capture.files['right']}", "-o", str(work / "rectify")]


def _match(capture: Capture, work: Path, tables: dict) -> list[str]:
    if capture.kind == "line-scan":
        return ["--views", str(work / "rectify" / "rectified.tif"), "--vertical", "-o", str(work / "match")]
    left, right = _rectified_pair(work)
    return [str(left), str(right), "-o", str(work / "match")]


def _export(capture: Capture, work: Path, tables: dict) -> list[str]:
    if capture.kind == "line-scan":
        return [str(work / "match"), "--calib", tables["pipeline"]["calib"], "--stack",
                str(work / "rectify" / "rectified.tif"), "-o", str(work / "export-pointcloud")]
    left, _ = _rectified_pair(work)
    return [str(work / "match"), "--calib", str(work / "rectify" / "calibration.json"), "--image", str(left),
            "-o", str(work / "export-pointcloud")]


def _measure(capture: Capture, work: Path, tables: dict) -> list[str]:
    return [str(work / "export-pointcloud" / "height_map.tif")]


def _vacancy(capture: Capture, work: Path, tables: dict) -> list[str]:
    return ["--pair", str(capture.files["left"]), str(capture.files["right"]), "--calib", tables["pipeline"]["calib"],
            "-o", str(work / "vacancy")]


#: step name -> Step; the order in a pipeline file is the order of execution
STEPS: dict[str, Step] = {
    "rectify": Step("rectify", ("line-scan", "pair"), _rectify, "rectify"),
    "match": Step("match", ("line-scan", "pair"), _match, "match"),
    "export-pointcloud": Step("export-pointcloud", ("line-scan", "pair"), _export, "export-pointcloud"),
    "measure": Step("measure", ("line-scan",), _measure, "measure.json"),
    "vacancy": Step("vacancy", ("pair",), _vacancy, "vacancy"),
}

#: options the wiring sets; a pipeline table may not set them too
WIRED = {"output", "calib_path", "capture", "camera_specs", "views", "vertical", "left", "right", "match_dir", "stack",
         "image", "heightmap", "pair_images"}


@dataclass(frozen=True)
class Pipeline:
    """A parsed pipeline file: the steps in order and, per step, its option table (paths made absolute)."""

    path: Path
    steps: tuple[str, ...]
    tables: dict = field(default_factory=dict)

    @property
    def digest(self) -> str:
        """Hash of what the pipeline computes (steps and options), part of every capture's job hash."""
        return hashlib.sha256(json.dumps({"steps": self.steps, "tables": self.tables}, sort_keys=True,
                                         default=str).encode()).hexdigest()


def _option_arguments(command, table: dict, base: Path, path: Path) -> list[str]:
    """A pipeline table turned into the command's options (booleans as flags, lists repeated or joined)."""
    import click

    params = {}
    for p in command.params:  # a key may be the option's flag (roi-mm) or its parameter name (rois_mm)
        if isinstance(p, click.Option):
            params[p.name] = p
            for opt in p.opts:
                params.setdefault(opt.lstrip("-").replace("-", "_"), p)
    arguments = []
    for key, value in table.items():
        name = key.replace("-", "_")
        if name in WIRED or (name in params and params[name].name in WIRED):
            raise InputError(f"[{command.name}] {key}: set by the pipeline's wiring, not an option here", path=path)
        if name not in params:
            raise InputError(f"[{command.name}] {key}: no such option of `ici {command.name}`", path=path)
        param = params[name]
        flag = param.opts[0]
        if param.is_flag:
            if param.secondary_opts:
                arguments.append(flag if value else param.secondary_opts[0])
            elif value:
                arguments.append(flag)
            continue
        values = value if isinstance(value, list) and (param.multiple or param.nargs != 1) else [value]
        for item in values:
            if isinstance(param.type, click.Path) and isinstance(item, str):
                item = str((base / item).resolve()) if not Path(item).is_absolute() else item
            if isinstance(item, list):
                item = ",".join(str(v) for v in item)
            arguments += [flag, str(item)] if param.nargs == 1 else [flag, *map(str, item)]
    return arguments


def parse_pipeline(path: Path | str) -> Pipeline:
    """Read and validate a pipeline file (TOML); InputError with the file and the table at fault."""
    import tomllib

    from ici_cli.cli.main import cli

    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("no such pipeline file", path=path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read ({exc})", path=path) from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML ({exc})", path=path) from None
    head = data.get("pipeline")
    if not isinstance(head, dict) or not isinstance(head.get("steps"), list) or not head["steps"]:
        raise InputError("needs a [pipeline] table with steps = [\"rectify\", \"match\", ...]", path=path)
    steps = tuple(head["steps"])
    unknown = [s for s in steps if s not in STEPS]
    if unknown:
        raise InputError(f"unknown step {unknown[0]!r} (known: {', '.join(STEPS)})", path=path)
    for name in data:
        if name != "pipeline" and name not in steps:
            raise InputError(f"[{name}] is not a step of this pipeline (steps: {', '.join(steps)})", path=path)
    if "calib" not in head and any(s in ("rectify", "export-pointcloud", "vacancy") for s in steps):
        raise InputError("[pipeline] needs calib = \"calibration.json\"", path=path)
    base = path.resolve().parent
    tables = {"pipeline": dict(head)}
    if "calib" in head:
        calib = Path(head["calib"])
        tables["pipeline"]["calib"] = str(calib if calib.is_absolute() else (base / calib).resolve())
    context = __import__("click").Context(cli)
    for step in steps:
        command = cli.get_command(context, STEPS[step].command)
        table = data.get(step, {})
        if not isinstance(table, dict):
            raise InputError(f"[{step}] must be a table of options", path=path)
        tables[step] = _option_arguments(command, table, base, path)
    return Pipeline(path, steps, tables)


def validate(pipeline: Pipeline, captures: list[Capture]) -> list[str]:
    """Problems found before any compute: the calibration, each capture's kind and files (one line each)."""
    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.images import read_image

    problems = []
    calib = pipeline.tables["pipeline"].get("calib")
    if calib:
        try:
            read_calibration(calib)
        except InputError as exc:
            problems.append(str(exc))
    for capture in captures:
        for step in pipeline.steps:
            if capture.kind not in STEPS[step].kinds:
                problems.append(f"{capture.folder}: step {step!r} does not apply to a {capture.kind} capture")
        try:
            if capture.kind == "line-scan":
                from ici_cli.io.capture import read_capture

                read_capture(capture.files["capture"])
            else:
                shapes = {side: read_image(p).shape[:2] for side, p in capture.files.items()}
                if shapes["left"] != shapes["right"]:
                    problems.append(f"{capture.files['right']}: is {shapes['right'][1]}x{shapes['right'][0]} but "
                                    f"{capture.files['left'].name} is {shapes['left'][1]}x{shapes['left'][0]}")
        except InputError as exc:
            problems.append(str(exc))
    return problems


def capture_hash(pipeline: Pipeline, capture: Capture) -> str:
    """What determines a capture's outputs: the pipeline, the tool's major.minor and the input contents."""
    from ici_cli.io.manifest import job_hash, sha256_file

    inputs = {str(p): sha256_file(p) for p in capture.files.values()}
    if capture.kind == "line-scan":
        sidecar = capture.files["capture"].with_suffix(".json")
        if sidecar.is_file():
            inputs[str(sidecar)] = sha256_file(sidecar)
    calib = pipeline.tables["pipeline"].get("calib")
    if calib and Path(calib).is_file():
        inputs[calib] = sha256_file(calib)
    return job_hash("run", {"pipeline": pipeline.digest}, inputs)


def _invoke(arguments: list[str], *, recompute: bool = False) -> tuple[int, dict | None, str]:
    """Run one ``ici`` command in this process; (exit code, its JSON summary, its one-line error).
    ``recompute``: its outputs are computed again even when up to date."""
    import click

    from ici_cli.cli.main import cli

    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
            code = cli.main(args=["--json", "-q", *(["--recompute"] if recompute else []), *arguments],
                            prog_name="ici", standalone_mode=False)
    except click.ClickException as exc:
        return exc.exit_code or 2, None, exc.format_message()
    except click.exceptions.Exit as exc:
        code = exc.exit_code
    lines = [line for line in out.getvalue().splitlines() if line.startswith("{")]
    summary = json.loads(lines[-1]) if lines else None
    code = 0 if code is None else int(code)
    error = (summary or {}).get("error", "") if code else ""
    return code, summary, error


def _remove_leftovers(work: Path) -> None:
    """Staging folders and temporary files a killed run left behind (``.NAME.tmp-*``, ``.NAME.old-*``). Safe:
    the caller holds the workspace lock, so no other run is writing here."""
    import shutil

    for entry in work.glob(".*"):
        if ".tmp" in entry.name or ".old-" in entry.name:
            if entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)


def process_capture(pipeline: Pipeline, capture: Capture, workspace: Path, *, force: bool = False) -> dict:
    """Run every step of the pipeline on one capture; returns a JSON-able record (status done / skipped /
    failed, the failing step and its one-line reason, timings, outputs). Never raises for a bad capture."""
    from ici_cli.io.atomic import atomic_write_text

    start = time.perf_counter()
    work = Path(workspace) / capture.name
    record = {"capture": capture.name, "folder": str(capture.folder), "status": "done", "steps": {}}
    try:
        expected = capture_hash(pipeline, capture)
    except OSError as exc:
        return {**record, "status": "failed", "step": "read", "error": f"{capture.folder}: {exc}",
                "seconds": round(time.perf_counter() - start, 3)}
    manifest = work / "manifest.json"
    if not force and manifest.is_file():
        try:
            previous = json.loads(manifest.read_text())
        except ValueError:
            previous = {}
        outputs = previous.get("outputs", [])
        if previous.get("job_hash") == expected and all((Path(workspace) / o).exists() for o in outputs):
            return {**record, "status": "skipped", "outputs": outputs, "seconds": round(time.perf_counter() - start, 3)}
    work.mkdir(parents=True, exist_ok=True)
    _remove_leftovers(work)
    outputs = []
    for name in pipeline.steps:
        step = STEPS[name]
        step_start = time.perf_counter()
        try:
            arguments = [step.command, *step.wiring(capture, work, pipeline.tables), *pipeline.tables[name]]
        except (InputError, OSError, KeyError, StopIteration) as exc:
            code, summary, error = 2, None, str(exc)
        else:
            if force and name != "measure":
                arguments.append("--overwrite")  # outputs of an older pipeline are replaced too
            code, summary, error = _invoke(arguments, recompute=force)
        record["steps"][name] = round(time.perf_counter() - step_start, 3)
        if code != 0:
            reason = error or f"`ici {step.command}` exited with {code}"
            atomic_write_text(work / "failure.json", json.dumps({"step": name, "error": reason, "exit_code": code,
                                                                  "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}) + "\n",
                              overwrite=True)
            return {**record, "status": "failed", "step": name, "error": reason, "exit_code": code,
                    "seconds": round(time.perf_counter() - start, 3)}
        if name == "measure":
            atomic_write_text(work / "measure.json", json.dumps(summary, indent=2) + "\n", overwrite=True)
        outputs.append(f"{capture.name}/{step.output}")
    atomic_write_text(manifest, json.dumps({"job_hash": expected, "pipeline": str(pipeline.path),
                                            "steps": list(pipeline.steps), "outputs": outputs,
                                            "inputs": {k: str(v) for k, v in capture.files.items()},
                                            "seconds": record["steps"]}, indent=2) + "\n", overwrite=True)
    (work / "failure.json").unlink(missing_ok=True)
    return {**record, "outputs": outputs, "seconds": round(time.perf_counter() - start, 3)}
