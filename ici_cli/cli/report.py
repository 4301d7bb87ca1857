"""``ici report PATH -o report.html``: one self-contained HTML page of an output folder or an ``ici run`` workspace."""

from __future__ import annotations

from pathlib import Path

import click

from ici_cli.cli.common import emit, overwrite_option


@click.command()
@click.argument("path", type=click.Path(file_okay=False))
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False),
              help="The HTML file to write (images embedded: one file to mail or archive).")
@overwrite_option
@click.pass_context
def report(ctx: click.Context, path: str, output: str, overwrite: bool) -> None:
    """Write one HTML page of PATH: an output folder of any ici command, a folder of outputs, or an `ici run`
    workspace (then a row per capture with its status first).

    Per output: its maps with colour bars and units (disparity px, confidence, height above the stage µm, depth
    mm, fault scores, the vacancy overlay), its measured tables (measure, vacancy, the validity of the pixels),
    the parameters with where each came from, and the time of each stage.

    \b
    Examples:
      ici report out/heights -o heights.html
      ici report workspace/ -o workspace/report.html --overwrite
    """
    summary = write_report(Path(path), Path(output), overwrite=overwrite)
    emit(ctx, {"status": "done", "output": output, "results": summary},
         [f"report of {path} written to {output}: {_count(summary['sections'], 'section')}, "
          f"{_count(summary['images'], 'image')}"])


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def write_report(path: Path, output: Path, *, overwrite: bool = False) -> dict:
    """Collect PATH and write the page atomically; the numbers for the summary line."""
    from ici_cli.io.atomic import atomic_write_text
    from ici_cli.io.report import collect
    from ici_cli.report import page

    title, sections, overview = collect(path)
    images = sum(len(s.figures) for s in sections)
    atomic_write_text(output, page(title, sections, overview=overview, subtitle=f"made from {path}"),
                      overwrite=overwrite)
    return {"sections": len(sections), "images": images, "captures": len(overview.rows) if overview else None}
