"""``ici run PIPELINE.toml CAPTURES... -o WORKSPACE``: process every capture once, survive bad ones.

CAPTURES are capture folders (or globs of them, e.g. ``/data/incoming/*``). Each capture gets
WORKSPACE/<name>/ with one folder per step and a manifest; a capture whose inputs and pipeline hash the same
as its manifest is skipped (``--force`` recomputes). A failing capture is recorded (failure.json, the JSON line)
and the others go on; the exit code is 4 when some failed, 0 when none did. docs/operations.md.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import click

from ici_cli.cli.common import settings

log = logging.getLogger("ici_cli")


@click.command(context_settings={"show_default": True})
@click.argument("pipeline_path", metavar="PIPELINE.toml", type=click.Path(dir_okay=False))
@click.argument("capture_specs", metavar="CAPTURES...", nargs=-1)
@click.option("-o", "--output", "workspace", required=True, type=click.Path(file_okay=False), help="Workspace folder.")
@click.option("--executor", type=click.Choice(["serial", "process", "dask"]), default="serial",
              help="serial (this process), process (a pool of --workers processes), dask (Dask distributed).")
@click.option("--workers", type=click.IntRange(1), default=2, help="Worker processes (process, local dask).")
@click.option("--scheduler", default=None, help="dask: a scheduler address (tcp://host:8786) or scheduler file.")
@click.option("--force", is_flag=True, help="Recompute captures that are up to date.")
@click.option("--validate", "validate_only", is_flag=True, help="Check the pipeline and every capture, compute nothing.")
@click.option("--watch", "incoming", type=click.Path(file_okay=False), default=None,
              help="Process each capture folder as it arrives in this folder (instead of CAPTURES), until stopped.")
@click.option("--settle", "settle_s", type=click.FloatRange(0), default=2.0,
              help="--watch: a folder is complete when its files did not change for this many seconds.")
@click.option("--idle-exit", "idle_exit_s", type=click.FloatRange(0), default=None,
              help="--watch: exit 0 after this many seconds without a new capture (default: watch until stopped).")
@click.option("--report", "write_page", is_flag=True,
              help="At the end, write WORKSPACE/report.html: a row per capture and its maps and tables (ici report).")
@click.option("--wait", "wait_s", type=float, default=0.0,
              help="Seconds to wait for the workspace when another run holds it (0 = exit at once with code 2).")
@click.pass_context
def run(ctx, pipeline_path, capture_specs, workspace, executor, workers, scheduler, force, validate_only, incoming,
        settle_s, idle_exit_s, write_page, wait_s):
    """Run a pipeline (steps and their options, a TOML file) over capture folders into a workspace.

    With --watch INCOMING it processes each capture folder that appears there (one at a time, as it arrives;
    the JSON line of each says its latency from arrival to its manifest) and keeps the workspace lock while it
    watches; SIGTERM stops it with nothing half-written.

    \b
    Examples:
      ici run pipeline.toml 'incoming/*' -o workspace --executor process --report
      ici --json run pipeline.toml --watch incoming -o workspace --idle-exit 600
    """
    import glob

    from ici_cli.errors import InputError, NoInputMatched, PartialFailure
    from ici_cli.run import find_capture, parse_pipeline, validate
    from ici_cli.run.executors import EXECUTORS
    from ici_cli.run.workspace import WorkspaceLock

    pipeline = parse_pipeline(pipeline_path)
    if incoming is not None:
        if capture_specs or validate_only:
            raise click.UsageError("--watch takes the captures from its folder: give no CAPTURES (and no --validate)")
        if executor != "serial" or scheduler:  # it was ignored before: a user asking for Dask must hear it
            raise click.UsageError("--watch processes each capture in this process as it arrives (its match on this "
                                   "machine's cores): give no --executor or --scheduler")
        return _watch(ctx, pipeline, Path(incoming), Path(workspace), force=force, settle_s=settle_s,
                      idle_exit_s=idle_exit_s, write_page=write_page, wait_s=wait_s)
    if not capture_specs:
        raise click.UsageError("give CAPTURES (folders, capture TIFFs or patterns), or --watch INCOMING")
    paths = []  # (path, whether a pattern found it)
    for spec in capture_specs:
        if any(ch in spec for ch in "*?["):
            matched = sorted(glob.glob(spec))
            if not matched:
                raise NoInputMatched("pattern matched no capture", path=spec)
            paths += [(Path(p), True) for p in matched]
        else:
            paths.append((Path(spec), False))
    if not paths:
        raise NoInputMatched("no capture given")
    captures = []
    for path, found_by_pattern in paths:
        if not path.exists():
            raise InputError("no such capture folder", path=path)
        try:
            captures.append(find_capture(path))
        except InputError as exc:
            if not found_by_pattern:  # named on the command line: the user meant it
                raise
            # a stray folder or file beside the captures (notes, an export) must not stop a cron job
            log.warning("%s; skipped", exc)
    if not captures:
        raise NoInputMatched("no capture among the matched paths", path=", ".join(capture_specs))
    names = [c.name for c in captures]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise InputError(f"two captures share the name {repeated[0]!r} (one workspace folder each)")
    if validate_only:
        _emit_validation(ctx, pipeline, captures, validate(pipeline, captures))
        return
    calib = pipeline.tables["pipeline"].get("calib")
    if calib:  # a bad calibration fails every capture: refuse the run instead (a bad capture fails alone)
        from ici_cli.io.calibration import read_calibration

        read_calibration(calib)

    json_lines = settings(ctx).json
    summary = {"done": 0, "skipped": 0, "failed": 0}
    start = time.perf_counter()
    with WorkspaceLock(Path(workspace), wait_s=wait_s):
        tasks = [(pipeline, c, Path(workspace), force) for c in captures]
        bar = _progress(ctx, len(tasks))
        try:
            for record in EXECUTORS[executor](tasks, workers=workers, scheduler=scheduler):
                summary[record["status"]] += 1
                bar.update(1)
                if json_lines:
                    click.echo(json.dumps(record))
                elif record["status"] == "failed":
                    bar.write(f"failed  {record['capture']}: {record['error']}", file=sys.stderr)
                elif settings(ctx).verbosity > 0:
                    bar.write(f"{record['status']:<7} {record['capture']} ({record['seconds']:.1f} s)",
                              file=sys.stderr)
        finally:
            bar.close()
        if write_page:  # still under the lock: the page shows one consistent state of the workspace
            from ici_cli.cli.report import write_report

            write_report(Path(workspace), Path(workspace) / "report.html", overwrite=True)
    elapsed = time.perf_counter() - start
    final = {"ok": summary["failed"] == 0, "summary": summary, "captures": len(captures), "executor": executor,
             "workers": workers if executor != "serial" else 1, "seconds": round(elapsed, 2),
             "captures_per_minute": round(60 * len(captures) / elapsed, 2) if elapsed > 0 else None,
             "workspace": str(workspace), "report": str(Path(workspace) / "report.html") if write_page else None}
    if json_lines:
        click.echo(json.dumps({"final": True, **final}))
    else:
        click.echo(f"{len(captures)} captures: {summary['done']} done, {summary['skipped']} skipped, "
                   f"{summary['failed']} failed in {elapsed:.1f} s ({executor}) → {workspace}")
    if summary["failed"]:
        # exit code 4; its message is the last line on stderr (the per-capture reasons were printed above)
        settings(ctx).json = False  # the JSON summary line is already out
        raise PartialFailure(f"{summary['failed']} of {len(captures)} captures failed; see failure.json in their "
                             "workspace folders")


def _watch(ctx, pipeline, incoming: Path, workspace: Path, *, force, settle_s, idle_exit_s, write_page, wait_s):
    """Process captures as they arrive in ``incoming`` (one JSON line each under --json), holding the lock."""
    from ici_cli.run import process_capture
    from ici_cli.run.watch import arrivals
    from ici_cli.run.workspace import WorkspaceLock

    calib = pipeline.tables["pipeline"].get("calib")
    if calib:  # a bad calibration would fail every capture that arrives: refuse to start
        from ici_cli.io.calibration import read_calibration

        read_calibration(calib)
    json_lines = settings(ctx).json
    summary = {"done": 0, "skipped": 0, "failed": 0}
    start = time.perf_counter()
    with WorkspaceLock(workspace, wait_s=wait_s):
        if not json_lines:
            click.echo(f"watching {incoming} → {workspace} (settle {settle_s:g} s"
                       + (f", exit after {idle_exit_s:g} s idle)" if idle_exit_s is not None else ")"), err=True)
        for arrival in arrivals(incoming, settle_s=settle_s, idle_exit_s=idle_exit_s):
            record = process_capture(pipeline, arrival.capture, workspace, force=force)
            record["latency_s"] = round(time.monotonic() - arrival.first_seen, 3)  # arrival → its manifest
            summary[record["status"]] += 1
            if json_lines:
                click.echo(json.dumps(record))
            else:
                reason = f": {record['error']}" if record["status"] == "failed" else ""
                click.echo(f"{record['status']:<7} {record['capture']} ({record['latency_s']:.1f} s after it "
                           f"arrived){reason}")
            if write_page:
                from ici_cli.cli.report import write_report

                write_report(workspace, workspace / "report.html", overwrite=True)
    final = {"ok": True, "summary": summary, "watched": str(incoming), "seconds": round(time.perf_counter() - start, 2),
             "workspace": str(workspace)}
    if json_lines:
        click.echo(json.dumps({"final": True, **final}))
    else:
        click.echo(f"watched {incoming} for {final['seconds']:.0f} s: {summary['done']} done, {summary['skipped']} "
                   f"skipped, {summary['failed']} failed → {workspace}")


def _progress(ctx, total: int):
    from tqdm import tqdm

    s = settings(ctx)
    return tqdm(total=total, unit="capture", desc="ici run", file=sys.stderr,
                disable=True if s.verbosity < 0 or s.json else None, leave=False)  # None: off when not a terminal


def _emit_validation(ctx, pipeline, captures, problems) -> None:
    from ici_cli.errors import InputError

    document = {"pipeline": str(pipeline.path), "steps": list(pipeline.steps), "captures": [c.name for c in captures],
                "problems": problems}
    if settings(ctx).json:
        click.echo(json.dumps({"ok": not problems, **document}))
    else:
        for problem in problems:
            click.echo(problem)
        click.echo(f"{pipeline.path}: {len(pipeline.steps)} steps, {len(captures)} captures, "
                   f"{len(problems)} problem{'' if len(problems) == 1 else 's'}")
    if problems:
        settings(ctx).json = False
        raise InputError(f"{len(problems)} problem{'' if len(problems) == 1 else 's'} found; nothing was computed", path=pipeline.path)
