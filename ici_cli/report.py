"""One self-contained HTML page of results: previews with colour bars and units, tables, parameters and timings.

The page is what a line engineer opens in the morning: per output (or per capture of an ``ici run`` workspace)
its maps, its measured table and how it was made. Everything is embedded (PNG as data URIs, CSS inline), so the
file can be mailed or archived alone. This module builds the page from arrays and tables (``ici_cli.io.report``
reads them from the folders).
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field

import numpy as np

#: longest side of an embedded preview, px: a 20 000-trigger height map is shown shrunk, not as 8 Mpx
PREVIEW_PX = 1400


@dataclass(frozen=True)
class ColourBar:
    """What the colours of a figure mean: ``low`` … ``high`` in ``unit`` along the turbo colour map."""

    low: float
    high: float
    unit: str


@dataclass(frozen=True)
class Figure:
    title: str
    png: bytes
    caption: str = ""
    colour_bar: ColourBar | None = None


@dataclass(frozen=True)
class Table:
    title: str
    header: list[str]
    rows: list[list[str]]


@dataclass
class Section:
    """One output folder or one capture: its figures and tables; ``status`` done / failed / skipped / …"""

    title: str
    status: str = ""
    note: str = ""
    figures: list[Figure] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)


def _png(rgb: np.ndarray) -> bytes:
    import cv2

    image = np.ascontiguousarray(rgb)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("OpenCV could not encode a preview")
    return encoded.tobytes()


def shrunk(image: np.ndarray) -> tuple[np.ndarray, bool]:
    """``image`` with its longest side at most PREVIEW_PX (area averaging), and whether it was laid on its side:
    a long line-scan map (rows along the transport) is shown with the transport running left to right."""
    import cv2

    turned = image.shape[0] > 3 * image.shape[1]
    if turned:
        image = np.swapaxes(image, 0, 1)
    scale = PREVIEW_PX / max(image.shape[:2])
    if scale >= 1:
        return np.ascontiguousarray(image), turned
    size = (max(1, int(round(image.shape[1] * scale))), max(1, int(round(image.shape[0] * scale))))
    return cv2.resize(np.ascontiguousarray(image), size, interpolation=cv2.INTER_AREA), turned


def _turned(turned: bool) -> str:
    return "; shown on its side (rows of the file run left to right)" if turned else ""


def map_figure(title: str, values: np.ndarray, unit: str, *, caption: str = "", low: float | None = None,
               high: float | None = None) -> Figure:
    """A float map as a turbo preview (NaN black) with its colour bar: 1st … 99th percentile unless given."""
    from ici_cli.io.maps import colorize

    values = np.asarray(values, np.float32)
    finite = values[np.isfinite(values)]
    if low is None or high is None:
        lo, hi = (np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0))
        low = float(lo) if low is None else low
        high = float(hi) if high is None else high
    if high <= low:
        high = low + 1e-6
    nan_free = np.where(np.isfinite(values), values, np.nan)
    small, turned = shrunk(np.nan_to_num(nan_free, nan=np.float32(-1e30)))
    small = np.where(small < -1e29, np.nan, small)  # black stays black after shrinking
    invalid = 100 * (1 - finite.size / max(values.size, 1))
    text = (caption or f"{values.shape[1]}×{values.shape[0]} px; black: no value ({invalid:.1f} %)") + _turned(turned)
    return Figure(title, _png(colorize(small, vmin=low, vmax=high)), text, ColourBar(low, high, unit))


def image_figure(title: str, image: np.ndarray, caption: str = "") -> Figure:
    """An 8-bit grey or RGB image as it is (shrunk to the preview size)."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    small, turned = shrunk(image)
    return Figure(title, _png(small), (caption or f"{image.shape[1]}×{image.shape[0]} px") + _turned(turned))


def _colour_bar_png() -> bytes:
    from ici_cli.io.maps import colorize

    ramp = np.tile(np.linspace(0.0, 1.0, 256, dtype=np.float32), (12, 1))
    return _png(colorize(ramp, vmin=0.0, vmax=1.0))


def _number(value: float) -> str:
    return f"{value:.4g}"


def _data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em; color: #222; max-width: 1500px; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 2em; border-bottom: 1px solid #ccc; }
h3 { font-size: 1em; margin: 1em 0 0.3em; }
table { border-collapse: collapse; margin: 0.4em 0 1em; font-size: 0.9em; }
td, th { border: 1px solid #ccc; padding: 2px 8px; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
figure { display: inline-block; margin: 0 1.5em 1.2em 0; vertical-align: top; }
figure img.map { max-width: 100%; image-rendering: pixelated; border: 1px solid #999; }
figcaption { font-size: 0.85em; color: #555; }
.bar { display: flex; align-items: center; gap: 0.5em; font-size: 0.85em; }
.bar img { width: 256px; height: 12px; }
.done { color: #1a7f37; } .failed { color: #c62828; font-weight: bold; } .skipped { color: #666; }
"""

# the page checks its own images once loaded (a headless browser test reads the result from the DOM)
CHECK = """
<script>
window.addEventListener('load', function () {
  var images = Array.prototype.slice.call(document.images);
  var decoded = images.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  document.body.setAttribute('data-images', decoded + '/' + images.length);
});
</script>
"""


def page(title: str, sections: list[Section], *, overview: Table | None = None, subtitle: str = "") -> str:
    """The HTML page (a string): ``overview`` (e.g. one row per capture) first, then every section."""
    e = html.escape
    bar = _data_uri(_colour_bar_png())
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">', f"<title>{e(title)}</title>",
           f"<style>{CSS}</style></head><body>", f"<h1>{e(title)}</h1>"]
    if subtitle:
        out.append(f"<p>{e(subtitle)}</p>")
    if overview is not None:
        out.append(_table(overview, status_column=True))
    for section in sections:
        status = f' <span class="{e(section.status)}">{e(section.status)}</span>' if section.status else ""
        out.append(f"<h2>{e(section.title)}{status}</h2>")
        if section.note:
            out.append(f"<p>{e(section.note)}</p>")
        for figure in section.figures:
            out.append("<figure>")
            out.append(f"<h3>{e(figure.title)}</h3>")
            out.append(f'<img class="map" alt="{e(figure.title)}" src="{_data_uri(figure.png)}">')
            if figure.colour_bar is not None:
                cb = figure.colour_bar
                out.append(f'<div class="bar"><span>{_number(cb.low)}</span><img alt="colour bar" src="{bar}">'
                           f"<span>{_number(cb.high)} {e(cb.unit)}</span></div>")
            if figure.caption:
                out.append(f"<figcaption>{e(figure.caption)}</figcaption>")
            out.append("</figure>")
        for table in section.tables:
            out.append(_table(table))
    out.append(CHECK)
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def _table(table: Table, *, status_column: bool = False) -> str:
    e = html.escape
    rows = [f"<h3>{e(table.title)}</h3>", "<table><tr>" + "".join(f"<th>{e(h)}</th>" for h in table.header)
            + "</tr>"]
    for row in table.rows:
        cells = []
        for i, cell in enumerate(row):
            kind = f' class="{e(cell)}"' if status_column and table.header[i] == "status" else ""
            cells.append(f"<td{kind}>{e(str(cell))}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    rows.append("</table>")
    return "\n".join(rows)
