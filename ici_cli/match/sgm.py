"""Semi-global aggregation of a cost volume over 4, 8 or 16 paths (Hirschmüller 2008), in NumPy.

For a path direction r the cost along the path is

    L_r(p, d) = C(p, d) + min(L_r(p−r, d), L_r(p−r, d±1) + P1, min_k L_r(p−r, k) + P2) − min_k L_r(p−r, k)

and S(p, d) = Σ_r L_r(p, d).

How it stays fast without compiled code:

* Volumes are stored label-major per row, shape (H, D, W): a row of the image is a contiguous (D, W)
  block and every label plane of a row is contiguous, so the minimum over labels and the ±1-label
  neighbours are whole-row operations on contiguous memory.
* Paths are swept a whole image column (or row) per step. Every path whose step has x-component ±1
  advances one column per step; a diagonal is such a sweep whose predecessor column is shifted by the
  path's y-component (one memory move per step). Paths that advance the same way (shifts −1, 0, 1, …)
  share one contiguous (n, D, N) state array, so each operation is one NumPy call for all of them.
* NumPy's minimum against a scalar does not use its SIMD loop; the constant P2 is a full array.
* Column sweeps read the volume in transposed blocks (B, D, H), where a column is contiguous too, and
  add their sums back one label plane at a time (OpenCV's cache-blocked transpose).

Costs are uint8 (0..127) and so are the path states (they never exceed 127 + P2 ≤ 254, see
``_Sweep``); the sum S stays below 16·254, so it is int16. Narrow types are the speed: every step is
bound by memory traffic, not arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ici_cli.levels import as_uint8

#: per number of paths: (y-shifts of the column sweeps, x-shifts of the row sweeps); each sweep runs
#: forwards and backwards, so 4 paths = 2 column + 2 row sweeps, 8 = 6 + 2, 16 = 10 + 6
PATH_SETS = {
    4: ((0,), (0,)),
    8: ((-1, 0, 1), (0,)),
    16: ((-2, -1, 0, 1, 2), (-2, 0, 2)),
}


@dataclass(frozen=True)
class SgmPenalties:
    """Smoothness penalties in cost units (costs run 0..127).

    ``p1`` for a change of one label, ``p2`` for larger jumps. With ``gamma`` > 0 (grey levels) P2 is
    lowered across intensity edges to ``max(p1 + 1, p2 · γ / (γ + |ΔI|))``, ΔI the intensity step
    along the path, so that depth edges may follow image edges.
    """

    p1: int = 10
    p2: int = 120
    gamma: float = 0.0


def _edge_penalties(image: np.ndarray | None, shifts, along_x: bool, reverse: bool,
                    penalties: SgmPenalties) -> np.ndarray | None:
    """P2 per step, path and pixel, uint8, or None for a constant P2.

    Laid out for the sweep: (W, n, H) for column sweeps, (H, n, W) for row sweeps, so each step reads
    one contiguous (n, N) slice. Path k steps from pixel p − r to p with r = (±1, shift_k) for column
    sweeps (x-component ±1), r = (shift_k, ±1) for row sweeps. ``image`` is uint8 grey: |ΔI| is an
    absolute difference and P2(|ΔI|) a 256-entry table.
    """
    import cv2

    if image is None or penalties.gamma <= 0:
        return None
    sign = -1 if reverse else 1
    h, w = image.shape
    table = np.maximum(penalties.p1 + 1, np.round(penalties.p2 * penalties.gamma
                                                  / (penalties.gamma + np.arange(256)))).astype(np.uint8)
    out = np.empty((w, len(shifts), h) if along_x else (h, len(shifts), w), np.uint8)
    padded = cv2.copyMakeBorder(image, 2, 2, 2, 2, cv2.BORDER_REPLICATE)
    for k, shift in enumerate(shifts):
        dy, dx = (shift, sign) if along_x else (sign, shift)
        predecessor = padded[2 - dy: 2 - dy + h, 2 - dx: 2 - dx + w]
        p2 = cv2.LUT(cv2.absdiff(image, predecessor), table)
        out[:, k, :] = cv2.transpose(p2) if along_x else p2
    return out


class _Sweep:
    """State of the paths that advance together; ``step`` consumes one (D, N) cost slice.

    The state is uint8: with T = min(L − min L, P2) the recurrence is L' = C + min(T(d), T(d±1) + P1),
    where T ≤ P2 ≤ 127 and C ≤ 127, so nothing exceeds 254 — the P2 term is folded into T before P1 is
    added, which is the same minimum since any T(d±1) + P1 above P2 loses to T(d) ≤ P2 anyway.
    The state of all paths is one contiguous (n, D, N) array (strided views run at half speed); after
    each step a diagonal path's state moves by its shift along N, and the row it uncovers starts a new
    path at zero.
    """

    def __init__(self, shifts: tuple[int, ...], n_labels: int, length: int, p1: int, p2: int):
        self.shifts = tuple(int(v) for v in shifts)
        self.n = len(shifts)
        self.state = np.zeros((self.n, n_labels, length), np.uint8)
        self.spread = np.empty_like(self.state)
        self.minimum = np.empty((self.n, 1, length), np.uint8)
        self.p1 = np.uint8(p1)
        # NumPy's minimum against a scalar skips its SIMD loop (10× slower here): use a full array
        self.p2 = np.full(self.state.shape, p2, np.uint8)
        # the paths of each whole shift, moved together: one strided slice where they are evenly spaced (the
        # forward and the backward walk's path of a shift are), else their indices
        self.moves = []
        for shift in sorted(set(self.shifts) - {0}):
            paths = [k for k, v in enumerate(self.shifts) if v == shift]
            gaps = set(np.diff(paths).tolist())
            self.moves.append((shift, slice(paths[0], paths[-1] + 1, gaps.pop()) if len(gaps) == 1 else paths))

    def step(self, costs: tuple[np.ndarray, np.ndarray], p2: np.ndarray | None) -> np.ndarray:
        """Advance every path by one step; returns the (n, D, N) path costs of this step (uint8).

        ``costs``: the (D, N) slices the two halves of the paths consume (the forward and the backward walk,
        advanced together, :func:`_both_ways`). The returned array is the live state: read it before the next
        call to ``advance``.
        """
        state, minimum, spread = self.state, self.minimum, self.spread
        np.min(state, axis=1, keepdims=True, out=minimum)
        np.subtract(state, minimum, out=state)
        np.minimum(state, self.p2 if p2 is None else p2[:, None, :], out=state)
        np.add(state, self.p1, out=spread)
        np.minimum(state[:, 1:], spread[:, :-1], out=state[:, 1:])
        np.minimum(state[:, :-1], spread[:, 1:], out=state[:, :-1])
        half = self.n // 2
        np.add(state[:half], costs[0], out=state[:half])
        np.add(state[half:], costs[1], out=state[half:])
        return state

    def advance(self) -> None:
        """Move each path's state by its shift: the predecessor of pixel i next step is pixel i − shift."""
        state = self.state
        for shift, which in self.moves:
            if shift > 0:
                state[which, :, shift:] = state[which, :, :-shift]
                state[which, :, :shift] = 0
            else:
                state[which, :, :shift] = state[which, :, -shift:]
                state[which, :, shift:] = 0


_BLOCK = 64  # columns transposed at a time for the column sweeps


def _column_block(costs: np.ndarray, x0: int, x1: int) -> np.ndarray:
    """Columns x0..x1 of an (H, D, W) volume as a (x1 − x0, D, H) block, one label plane at a time
    (OpenCV's cache-blocked transpose is 3× NumPy's strided copy)."""
    h, labels, _ = costs.shape
    block = np.empty((x1 - x0, labels, h), costs.dtype)
    for d in range(labels):
        _transpose_into(costs[:, d, x0:x1], block[:, d, :])
    return block


def _transpose_into(plane: np.ndarray, out: np.ndarray) -> None:
    """``out`` = the transpose of ``plane``, both 2-D views whose rows may lie apart in memory (a label plane of
    a volume): OpenCV reads and writes such rows in place, where a contiguous copy of the plane first made the
    column sweeps' transposes 5× slower (3.7 against 0.5 ms per block of 64 columns on Teddy)."""
    import cv2

    written = cv2.transpose(plane, dst=out)
    if not np.shares_memory(written, out):  # an OpenCV that would not write into the view: copy its result
        out[...] = written


def _column_sweeps(costs: np.ndarray, shifts, penalties: SgmPenalties, image: np.ndarray | None) -> np.ndarray:
    """Paths with x-component ±1: sweep the columns forwards and backwards; returns their sum (W, D, H).

    The forward and the backward sweep advance together, one state for both (step i consumes column i forwards
    and column W − 1 − i backwards): each step is then one set of NumPy calls on twice the paths, where two
    sweeps paid each call's fixed cost twice on states of a few thousand cells. The sums are integers and the
    same in either order. The sweeps read the volume in transposed blocks of columns (B, D, H), where a column
    is a contiguous (D, H) slab; a transposed copy of the whole volume would cost another byte per cell.
    """
    h, labels, w = costs.shape
    sums = np.zeros((w, labels, h), np.int16)
    blocks: list[tuple[int, np.ndarray] | None] = [None, None]  # (first column, block) of each direction

    def column(direction: int, x: int) -> np.ndarray:
        x0 = x - x % _BLOCK
        if blocks[direction] is None or blocks[direction][0] != x0:
            blocks[direction] = (x0, _column_block(costs, x0, min(x0 + _BLOCK, w)))
        return blocks[direction][1][x - x0]

    _both_ways(column, sums, shifts, labels, h, penalties,
               [_edge_penalties(image, shifts, True, reverse, penalties) for reverse in (False, True)])
    return sums


def _both_ways(slice_at, sums: np.ndarray, shifts, labels: int, length: int, penalties: SgmPenalties,
               p2: list[np.ndarray | None]) -> None:
    """Walk paths of the given ``shifts`` forwards and backwards together over the ``len(sums)`` slices of a
    volume: step i consumes ``slice_at(0, i)`` forwards and ``slice_at(1, n − 1 − i)`` backwards ((D, ``length``)
    each) and adds each walk's path costs into ``sums`` at the slice it consumed. ``p2``: the edge-adapted P2 of
    each walk ((n_slices, paths, length) uint8, :func:`_edge_penalties`) or None."""
    n = len(shifts)
    count = len(sums)
    sweep = _Sweep(tuple(shifts) + tuple(shifts), labels, length, penalties.p1, penalties.p2)
    # each step's P2 of both walks side by side, laid out once (a concatenation per step cost a call and a copy)
    both = None if p2[0] is None else np.concatenate([p2[0], p2[1][::-1]], axis=1)
    for i in range(count):
        forward, backward = i, count - 1 - i
        penalty = None if both is None else both[i]
        state = sweep.step((slice_at(0, forward), slice_at(1, backward)), penalty)
        sums[forward] += state[0] if n == 1 else state[:n].sum(axis=0, dtype=np.int16)
        sums[backward] += state[n] if n == 1 else state[n:].sum(axis=0, dtype=np.int16)
        sweep.advance()


def _transpose_int16(plane: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.transpose(plane)  # (rows apart in memory are read in place, see _transpose_into)


def _row_sweeps(costs: np.ndarray, total: np.ndarray, shifts, penalties: SgmPenalties,
                image: np.ndarray | None) -> None:
    """Paths with y-component ±1: sweep the rows of (H, D, W) volumes downwards and upwards, the two together in
    one state as the column sweeps do (step i consumes row i downwards and row H − 1 − i upwards)."""
    h, labels, w = costs.shape
    _both_ways(lambda direction, y: costs[y], total, shifts, labels, w, penalties,
               [_edge_penalties(image, shifts, False, reverse, penalties) for reverse in (False, True)])


@dataclass
class Aggregated:
    """The result of :func:`aggregate`.

    ``padded`` (H, D, pad[0] + W + pad[1]) int16: columns pad[0] .. pad[0] + W − 1 hold the sums; the
    padding columns hold the int16 maximum, so that a sheared view over the labels (the right image's
    costs, ``ici_cli.match.refine``) stays inside the array and padding never wins a minimum.
    ``best`` (H, W) the winning label (the first on ties) and ``best_cost`` its sum.
    """

    padded: np.ndarray
    pad: tuple[int, int]
    best: np.ndarray
    best_cost: np.ndarray

    @property
    def total(self) -> np.ndarray:
        """(H, D, W) view of the sums."""
        return self.padded[:, :, self.pad[0]: self.padded.shape[2] - self.pad[1]]


def aggregate(costs: np.ndarray, *, paths: int = 8, penalties: SgmPenalties = SgmPenalties(),
              image: np.ndarray | None = None, pad: tuple[int, int] = (0, 0)) -> Aggregated:
    """Sum over paths of the SGM path costs, and the winner-take-all label of every pixel.

    Parameters
    ----------
    costs : ndarray, shape (H, D, W), uint8
        Matching costs 0..127, label-major per row (``ici_cli.match.costs``).
    paths : {4, 8, 16}
        Number of path directions.
    penalties : SgmPenalties
        P1, P2 and the edge adaptation of P2.
    image : ndarray, shape (H, W), optional
        Reference intensities (grey levels) for the edge-adapted P2 (needed when ``penalties.gamma`` > 0).

    Memory: the result (2 bytes per cell) and the column sweeps' sum (2), besides the input costs (1):
    5 bytes per cell, 2.5× an int16 volume of the same shape.
    """
    if paths not in PATH_SETS:
        raise ValueError(f"paths must be 4, 8 or 16, got {paths}")
    if costs.dtype != np.uint8 or costs.ndim != 3:
        raise ValueError(f"costs must be a (H, D, W) uint8 volume, got {costs.dtype} {costs.shape}")
    if not 0 <= penalties.p1 <= penalties.p2 <= 127:
        raise ValueError(f"need 0 <= P1 <= P2 <= 127, got P1={penalties.p1}, P2={penalties.p2}")
    grey = None
    if penalties.gamma > 0:
        if image is None:
            raise ValueError("an edge-adapted P2 needs the reference image")
        grey = as_uint8(image)
    column_shifts, row_shifts = PATH_SETS[paths]
    h, labels, w = costs.shape
    padded = np.empty((h, labels, pad[0] + w + pad[1]), np.int16)
    padded[:, :, : pad[0]] = np.iinfo(np.int16).max
    padded[:, :, pad[0] + w:] = np.iinfo(np.int16).max
    total = padded[:, :, pad[0]: pad[0] + w]
    total[...] = 0
    _row_sweeps(costs, total, row_shifts, penalties, grey)
    sums = _column_sweeps(costs, column_shifts, penalties, grey)
    # add the column sums one label plane at a time, and pick the winner while the plane is in cache
    best = np.zeros((h, w), np.int16)
    best_cost = np.full((h, w), np.iinfo(np.int16).max, np.int16)
    better = np.empty((h, w), bool)
    for d in range(labels):
        plane = total[:, d, :]
        plane += _transpose_int16(sums[:, d, :])
        np.less(plane, best_cost, out=better)
        np.minimum(plane, best_cost, out=best_cost)
        best[better] = d
    return Aggregated(padded, pad, best.astype(np.int64), best_cost)
