"""A stack of views along one axis: which view is the reference, each view's baseline, and heights.

A rectified line-scan stack (``ici rectify`` writes ``rectified.json`` beside it) knows its views'
baselines in units of its row spacing (uneven with a skewed transport) and the height above the stage
per unit disparity of every column; a light-field row or column is regular (view i at i − reference).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StackGeometry:
    """The views of a stack along its matching axis.

    ``offsets`` : the position of each view along the axis (px of the unit disparity: view i sees the
    reference pixel x at x − d·(offsets[i] − offsets[reference])).
    ``height_per_disparity_mm`` : mm of height above the stage per px of unit disparity, per column of a
    rectified line-scan stack (across the belt); None for stacks without a stage.
    """

    offsets: tuple[float, ...]
    reference_view: int
    height_per_disparity_mm: tuple[float, ...] | None = None

    @property
    def baselines(self) -> list[float]:
        """Baselines of the views other than the reference, in stack order."""
        ref = self.offsets[self.reference_view]
        return [b - ref for i, b in enumerate(self.offsets) if i != self.reference_view]

    def split(self, stack: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """(reference view, the other views in stack order) of a (N, H, W[, 3]) stack."""
        return stack[self.reference_view], [stack[i] for i in range(len(stack)) if i != self.reference_view]


def stack_geometry(n_views: int, sidecar: dict | None = None, *, offsets: list[float] | None = None,
                   reference_view: int | None = None) -> StackGeometry:
    """The geometry of a stack of ``n_views``: given offsets, else the sidecar's, else regular.

    Raises ValueError (one line) for a reference outside the stack or offsets that do not name every view.
    """
    sidecar = sidecar or {}
    if offsets is None and "baselines" in sidecar:
        offsets = [float(v) for v in sidecar["baselines"]]
        if reference_view is None:
            reference_view = int(sidecar["reference_view"])
    ref = n_views // 2 if reference_view is None else int(reference_view)
    if not 0 <= ref < n_views:
        raise ValueError(f"reference view {ref} is outside the stack of {n_views} views")
    if offsets is None:
        offsets = [float(i - ref) for i in range(n_views)]
    if len(offsets) != n_views:
        raise ValueError(f"the baselines name {len(offsets)} views but the stack has {n_views}")
    per_disparity = sidecar.get("height_per_disparity_mm")
    return StackGeometry(tuple(float(v) for v in offsets), ref,
                         tuple(float(v) for v in per_disparity) if per_disparity else None)


def disparity_range_for_heights(geometry: StackGeometry, heights_mm: tuple[float, float],
                                step_um: float) -> tuple[float, float, float]:
    """(min, max, step) of the unit disparity, px, for heights ``heights_mm`` above the stage in labels of
    ``step_um`` µm of height.

    The height per unit disparity varies a little across the belt (the stage's depth does, with t3);
    the range is widened to hold every column's heights and the step is the finest column's.
    """
    if geometry.height_per_disparity_mm is None:
        raise ValueError("heights need a rectified line-scan stack (its rectified.json gives the height per "
                         "disparity); give --min-disparity/--max-disparity instead")
    low, high = sorted(heights_mm)
    if step_um <= 0:
        raise ValueError(f"the height step must be positive, got {step_um:g} µm")
    per = np.asarray(geometry.height_per_disparity_mm, np.float64)
    if not np.all(np.isfinite(per)) or np.any(per == 0):
        raise ValueError("the stack's height per disparity has zero or non-finite values")
    ends = np.concatenate([low / per, high / per])
    step = float(step_um / 1000.0 / np.max(np.abs(per)))
    return float(np.floor(ends.min() / step) * step), float(np.ceil(ends.max() / step) * step), step
