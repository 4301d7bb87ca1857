"""Measurements on a height map: per region mean height, robust plane, flatness, and differences to a
reference region — how a user checks a step height or a coin's thickness.

Height maps are float (H, W) in mm, NaN where unknown; regions are pixel boxes (x0, y0, x1, y1),
x1 and y1 exclusive. Results are in µm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Plane2D:
    """z = a + b·x + c·y over pixel coordinates (mm)."""

    a: float
    b: float
    c: float

    def at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.a + self.b * x + self.c * y


@dataclass(frozen=True)
class RegionStats:
    """One region: pixels used, mean/median height, robust plane and flatness (µm; tilt in µm per px)."""

    name: str
    pixels: int
    mean_um: float
    median_um: float
    flatness_rms_um: float
    flatness_p2v_um: float  # 1st to 99th percentile of the residuals about the robust plane
    tilt_um_per_px: tuple[float, float]
    plane: Plane2D
    difference_um: float | None = None  # mean of (region − reference plane) where a reference is given


def robust_plane(x: np.ndarray, y: np.ndarray, z: np.ndarray, *, iterations: int = 20) -> Plane2D:
    """Least-squares plane re-weighted with Tukey's biweight (outliers — dust, a speck of glare — get no say).

    Residuals are taken from their median (the first, unweighted fit is pulled towards the outliers) and
    scaled by 4.685 × 1.4826 × their median absolute deviation, floored so an exact plane converges.
    """
    A = np.column_stack([np.ones_like(x), x, y]).astype(np.float64)
    z = np.asarray(z, np.float64)
    weights = np.ones_like(z)
    coefficients = np.zeros(3)
    for _ in range(iterations):
        sw = np.sqrt(weights)
        coefficients, *_ = np.linalg.lstsq(A * sw[:, None], z * sw, rcond=None)
        residual = z - A @ coefficients
        centre = float(np.median(residual))  # outliers bias the first fit's offset: measure from the median
        scale = 4.685 * max(1.4826 * float(np.median(np.abs(residual - centre))), 1e-9)
        u = (residual - centre) / scale
        new = np.where(np.abs(u) < 1, (1 - u**2) ** 2, 0.0)
        if new.sum() < 3:
            break
        if np.allclose(new, weights, atol=1e-6):
            weights = new
            break
        weights = new
    return Plane2D(*map(float, coefficients))


def region_stats(heights_mm: np.ndarray, name: str, box: tuple[int, int, int, int]) -> RegionStats:
    """Statistics of one region of a height map (mm in, µm out)."""
    x0, y0, x1, y1 = box
    h, w = heights_mm.shape
    if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
        raise ValueError(f"region {name} ({x0},{y0},{x1},{y1}) is not inside the {w}x{h} map")
    patch = np.asarray(heights_mm[y0:y1, x0:x1], np.float64)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    ok = np.isfinite(patch)
    if ok.sum() < 3:
        raise ValueError(f"region {name} has {int(ok.sum())} pixels with a height; at least 3 are needed")
    x, y, z = xx[ok].astype(np.float64), yy[ok].astype(np.float64), patch[ok]
    plane = robust_plane(x, y, z)
    residual = (z - plane.at(x, y)) * 1000.0
    lo, hi = np.percentile(residual, [1, 99])
    return RegionStats(name, int(ok.sum()), float(z.mean() * 1000), float(np.median(z) * 1000),
                       float(np.sqrt(np.mean(residual**2))), float(hi - lo), (plane.b * 1000, plane.c * 1000), plane)


def measure(heights_mm: np.ndarray, regions: dict[str, tuple[int, int, int, int]],
            reference: str | None = None) -> list[RegionStats]:
    """Statistics of every region; with ``reference``, each region's mean height above the reference
    region's robust plane extended under it (a step height, a coin's thickness)."""
    stats = {name: region_stats(heights_mm, name, box) for name, box in regions.items()}
    if reference is None:
        return list(stats.values())
    if reference not in stats:
        raise ValueError(f"reference region {reference!r} is not among the regions ({', '.join(regions)})")
    plane = stats[reference].plane
    out = []
    for name, s in stats.items():
        x0, y0, x1, y1 = regions[name]
        patch = np.asarray(heights_mm[y0:y1, x0:x1], np.float64)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        ok = np.isfinite(patch)
        difference = float(np.mean(patch[ok] - plane.at(xx[ok], yy[ok])) * 1000)
        out.append(RegionStats(s.name, s.pixels, s.mean_um, s.median_um, s.flatness_rms_um, s.flatness_p2v_um,
                               s.tilt_um_per_px, s.plane, difference))
    return out
