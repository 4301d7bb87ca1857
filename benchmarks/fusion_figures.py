"""The pictures of docs/fusion.md: every intermediate map of both fusion methods, on the simulated orthogonal rig
(thin structures) and on HCI antinous with the down view out of focus (a pair worse as a whole).

Run: .venv/bin/python benchmarks/fusion_figures.py   (writes docs/images/fusion_*.jpg; HCI skipped when absent)
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.bench_fuse import DATA, REPO, light_field_pairs, orthogonal_pairs  # noqa: E402

IMAGES = os.path.join(REPO, "docs", "images")


def _tile(title: str, rgb: np.ndarray, width: int = 256) -> np.ndarray:
    """The picture scaled to ``width`` px with its title in a white band above."""
    import cv2

    h, w = rgb.shape[:2]
    small = cv2.resize(rgb, (width, round(h * width / w)), interpolation=cv2.INTER_AREA)
    band = np.full((22, width, 3), 255, np.uint8)
    cv2.putText(band, title, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([band, small])


def _grid(tiles: list[np.ndarray], columns: int = 4) -> np.ndarray:
    blank = np.full_like(tiles[0], 255)
    rows = [tiles[i:i + columns] + [blank] * (columns - len(tiles[i:i + columns])) for i in range(0, len(tiles), columns)]
    return np.vstack([np.hstack(row) for row in rows])


def _figure(path: str, reference, pairs, truth, error_scale: float) -> None:
    from ici_cli.fuse import fuse
    from ici_cli.io.maps import colorize

    grey = reference if reference.ndim == 3 else np.repeat(reference[..., None], 3, axis=2)
    evidence, fault = fuse(pairs, reference=reference), fuse(pairs, method="fault")
    low, high = np.nanpercentile(truth, [1, 99])
    disparity = lambda d: colorize(d, vmin=low, vmax=high)  # noqa: E731
    error = lambda d: colorize(np.abs(d - truth), vmin=0, vmax=error_scale)  # noqa: E731
    tiles = [_tile("reference image", grey), _tile("ground truth", disparity(truth))]
    for p in pairs:
        tiles += [_tile(f"{p.name} pair: disparity", disparity(p.disparity)),
                  _tile(f"{p.name} pair: score m", colorize(p.score, vmin=0, vmax=0.5))]
    for p in pairs:
        tiles += [_tile(f"fault f, {p.name}", colorize(evidence.fault_scores[p.name], vmin=0, vmax=0.4)),
                  _tile(f"texture share, {p.name}", colorize(evidence.maps[f"texture_{p.name}"], vmin=0, vmax=1)),
                  _tile(f"risk, {p.name}", colorize(evidence.maps[f"risk_{p.name}"]))]
    source = lambda f: colorize(np.where(f.source < 0, np.nan, f.source.astype(np.float32)),  # noqa: E731
                                vmin=0, vmax=len(pairs), colormap="viridis")
    tiles += [_tile("evidence: source (avg = yellow)", source(evidence)), _tile("evidence: fused", disparity(evidence.disparity)),
              _tile("fault (Meier): source", source(fault)), _tile("fault (Meier): fused", disparity(fault.disparity))]
    tiles += [_tile(f"|error| {p.name} (0..{error_scale:g})", error(p.disparity)) for p in pairs]
    tiles += [_tile("|error| evidence", error(evidence.disparity)), _tile("|error| fault (Meier)", error(fault.disparity))]
    import cv2

    from ici_cli.io.atomic import atomic_write_bytes

    # JPEG at quality 80: the textured scenes make PNGs of 1.5–2.4 MB for pictures read on a screen
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(_grid(tiles), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])
    atomic_write_bytes(path, encoded.tobytes(), overwrite=True)
    print(f"wrote {path}")


def orthogonal() -> None:
    reference, pairs, truth = orthogonal_pairs()
    _figure(os.path.join(IMAGES, "fusion_orthogonal.jpg"), reference, pairs, truth, error_scale=3.0)


def light_field_blurred() -> None:
    from ici_cli.simulate.radiometry import defocus

    truth, reference, pair = light_field_pairs()
    pairs = [pair("right", 42, 2, "horizontal"), pair("down", 58, 2, "vertical", lambda im: defocus(im, 2.0))]
    _figure(os.path.join(IMAGES, "fusion_antinous_down_blurred.jpg"), reference, pairs, truth, error_scale=0.3)


if __name__ == "__main__":
    orthogonal()
    if os.path.isdir(os.path.join(DATA, "hci_4d_lf")):
        light_field_blurred()
    else:
        print(f"HCI light field skipped: no data at {DATA}")
