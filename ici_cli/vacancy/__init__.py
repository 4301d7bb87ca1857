"""Parking-space occupancy from 3-D points (Wah 2014): each space is a prism over its ground footprint, and
the points a stereo pair reconstructs inside it decide whether a car stands there.

Frames and units: the spaces' frame (``ground``: x, y on the ground, z up; or ``camera``: the reference
camera frame of the point cloud) and its length unit (mm in this project's samples). Points and the
camera centre are given in the same frame.

Counting uses the camera: every reconstructed point is the end of a ray from the camera centre, and for a
space that ray either ends inside the prism (evidence for a car), passes through the prism and ends
behind or below it (evidence that that part of the prism is empty: the camera saw through it), ends in
front of it (an occluder: no evidence) or misses it. The normalised count is the share of the prism's
evidence that is inside, ``inside / (inside + through)``; the visible fraction ``(inside + through) /
(inside + through + in_front)`` says how much of what the camera aims at the space it actually saw. This
normalises for distance (a far space gets fewer points of both kinds) and for occlusion by other cars.
A logistic model turns the normalised count into a probability; a space with too little evidence is
``unknown``, reported rather than guessed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

FRAMES = ("ground", "camera")
STATUSES = ("vacant", "occupied", "unknown")


@dataclass(frozen=True, eq=False)
class SpacePrism:
    """One parking space: an id, a permit class, four ground corners (4, 3) in order around the footprint,
    the prism height (spaces' length unit) and the unit ``up`` direction of its floor."""

    id: str
    permit: str
    corners: np.ndarray
    height: float
    up: np.ndarray

    def planes(self, clearance: float) -> tuple[np.ndarray, np.ndarray]:
        """Outward normals (6, 3) and offsets (6,): inside ⇔ n·X ≤ d for all six (faces included).

        The floor is raised by ``clearance`` above the footprint so that ground points and their noise
        never count; the top is at ``height``.
        """
        base = float(self.up @ self.corners.mean(axis=0))
        normals = [-self.up, self.up]
        offsets = [-(base + clearance), base + self.height]
        centre = self.corners.mean(axis=0)
        for i in range(4):
            a, b = self.corners[i], self.corners[(i + 1) % 4]
            n = np.cross(b - a, self.up)
            n /= np.linalg.norm(n)
            if n @ (centre - a) > 0:
                n = -n
            normals.append(n)
            offsets.append(float(n @ a))
        return np.array(normals), np.array(offsets)


def _segments_cross(p1, p2, q1, q2) -> bool:
    def side(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    return side(p1, p2, q1) * side(p1, p2, q2) < 0 and side(q1, q2, p1) * side(q1, q2, p2) < 0


def make_prism(space: dict, *, up: np.ndarray | None = None) -> SpacePrism:
    """Validate one space of a spaces document (``id``, ``permit``, ``corners`` 4×3, ``height_mm``) and build its
    prism. ``up`` is the ground normal for spaces in the camera frame; in the ground frame it is the normal of
    the corners' plane (tilted ground allowed), pointing to +z. Raises ValueError with a one-line reason.
    """
    sid = space.get("id")
    if not isinstance(sid, str) or not sid:
        raise ValueError(f"a space has no id (got {sid!r})")
    permit = space.get("permit")
    if not isinstance(permit, str) or not permit:
        raise ValueError(f"space {sid}: no permit class")
    try:
        corners = np.array(space.get("corners"), dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"space {sid}: corners must be four [x, y, z] points") from None
    if corners.shape != (4, 3) or not np.all(np.isfinite(corners)):
        raise ValueError(f"space {sid}: corners must be four finite [x, y, z] points, got shape {corners.shape}")
    height = space.get("height_mm")
    if not isinstance(height, (int, float)) or isinstance(height, bool) or not math.isfinite(height) or height <= 0:
        raise ValueError(f"space {sid}: height must be a positive number, got {height!r}")
    centred = corners - corners.mean(axis=0)
    normal = np.linalg.svd(centred)[2][2]
    if up is None:
        up = normal if normal[2] >= 0 else -normal
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    # the footprint in 2-D coordinates of its plane
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    flat = np.stack([centred @ e1, centred @ e2], axis=1)
    if _segments_cross(flat[0], flat[1], flat[2], flat[3]) or _segments_cross(flat[1], flat[2], flat[3], flat[0]):
        raise ValueError(f"space {sid}: the footprint polygon intersects itself")
    edges = np.roll(flat, -1, axis=0) - flat
    turns = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
    extent = np.abs(flat).max()
    if np.all(np.abs(turns) < 1e-9 * extent**2) or abs(0.5 * np.sum(flat[:, 0] * np.roll(flat[:, 1], -1)
                                                                    - np.roll(flat[:, 0], -1) * flat[:, 1])) < 1e-9 * extent**2:
        raise ValueError(f"space {sid}: the footprint has no area")
    if not (np.all(turns > 0) or np.all(turns < 0)):
        raise ValueError(f"space {sid}: the footprint is not convex")
    off_plane = np.abs(centred @ up).max()
    if off_plane > 0.05 * extent:
        raise ValueError(f"space {sid}: the corners are {off_plane:.3g} off their common plane")
    return SpacePrism(sid, permit, corners, float(height), up)


def parse_spaces(document: dict, *, up: np.ndarray | None = None) -> tuple[str, list[SpacePrism]]:
    """The frame and prisms of a spaces document (format ``ici-spaces`` v1, see docs/vacancy.md)."""
    if not isinstance(document, dict) or document.get("format") != "ici-spaces":
        raise ValueError("not an ici spaces file (\"format\": \"ici-spaces\" missing)")
    if document.get("version") != 1:
        raise ValueError(f"spaces file version {document.get('version')!r} is not supported (expected 1)")
    units = document.get("units", "mm")
    if units != "mm":
        # corners and height_mm are read as mm: a file in metres would make every prism 1000× too small
        raise ValueError(f"units {units!r}: spaces files give corners and height_mm in mm (\"units\": \"mm\")")
    frame = document.get("frame")
    if frame not in FRAMES:
        raise ValueError(f"unknown frame {frame!r} (known: {', '.join(FRAMES)})")
    spaces = document.get("spaces")
    if not isinstance(spaces, list) or not spaces:
        raise ValueError("\"spaces\" must be a non-empty list")
    prisms = [make_prism(s if isinstance(s, dict) else {}, up=up) for s in spaces]
    ids = [p.id for p in prisms]
    repeated = sorted({i for i in ids if ids.count(i) > 1})
    if repeated:
        raise ValueError(f"duplicate space ids: {', '.join(repeated)}")
    return frame, prisms


@dataclass
class RayCounts:
    """Per space (S,): points inside the prism, rays that pass through it and end beyond, rays stopped in
    front of it (occluders)."""

    inside: np.ndarray
    through: np.ndarray
    in_front: np.ndarray


def count_points(points: np.ndarray, camera_centre: np.ndarray, prisms: list[SpacePrism], *,
                 clearance: float | np.ndarray, chunk: int = 65536) -> RayCounts:
    """Classify every point (N, 3) against every prism at once (Cyrus–Beck clipping of the ray from the
    camera centre to the point against the prism's six half-spaces). Non-finite points are ignored.
    ``clearance`` raises each prism's floor (scalar or one per prism)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    clearance = np.broadcast_to(np.asarray(clearance, np.float64), (len(prisms),))
    planes = [p.planes(c) for p, c in zip(prisms, clearance)]
    normals = np.stack([n for n, _ in planes])  # (S, 6, 3)
    offsets = np.stack([d for _, d in planes])  # (S, 6)
    centre = np.asarray(camera_centre, np.float64)
    start = offsets - normals @ centre  # d − n·C, (S, 6): ≥ 0 where the camera is on the inner side
    counts = np.zeros((3, len(prisms)), np.int64)
    for i in range(0, len(points), chunk):
        rays = points[i:i + chunk] - centre  # P(t) = C + t·ray, the point at t = 1
        den = np.einsum("sfk,nk->sfn", normals, rays)  # (S, 6, n)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = start[..., None] / den
        t_enter = np.max(np.where(den < 0, t, -np.inf), axis=1, initial=-np.inf)
        t_exit = np.min(np.where(den > 0, t, np.inf), axis=1, initial=np.inf)
        parallel_out = np.any((den == 0) & (start[..., None] < 0), axis=1)
        t_enter = np.maximum(t_enter, 0.0)
        hit = (t_enter <= t_exit) & ~parallel_out
        inside = np.all(den <= start[..., None], axis=1)  # n·X ≤ d  ⇔  n·ray ≤ d − n·C
        counts[0] += inside.sum(axis=1)
        counts[1] += (hit & ~inside & (t_exit < 1)).sum(axis=1)
        counts[2] += (hit & ~inside & (t_enter > 1)).sum(axis=1)
    return RayCounts(*counts)


@dataclass(frozen=True)
class OccupancyModel:
    """Logistic model p(occupied) = 1 / (1 + exp(−slope·(x − threshold))) of the normalised count x, and the
    rules for ``unknown``. Defaults chosen on simulated lots (docs/vacancy.md); ``ici vacancy fit`` learns
    slope and threshold from labelled captures."""

    slope: float = 40.0
    threshold: float = 0.15
    min_visible: float = 0.25  # below this visible fraction the space is unknown
    min_evidence: int = 20  # fewer inside + through points than this: unknown

    def probability(self, normalised: np.ndarray) -> np.ndarray:
        z = np.clip(self.slope * (np.asarray(normalised, np.float64) - self.threshold), -60, 60)
        return 1.0 / (1.0 + np.exp(-z))


@dataclass
class SpaceDecision:
    """The decision for one space."""

    id: str
    permit: str
    inside: int
    through: int
    in_front: int
    normalised: float  # inside / (inside + through), NaN without evidence
    visible: float  # (inside + through) / all rays into the prism, NaN without rays
    probability: float  # p(occupied), NaN when unknown
    status: str


def decide(prisms: list[SpacePrism], counts: RayCounts, model: OccupancyModel = OccupancyModel()) -> list[SpaceDecision]:
    """Probability and status of every space from its ray counts."""
    evidence = counts.inside + counts.through
    rays = evidence + counts.in_front
    with np.errstate(invalid="ignore", divide="ignore"):
        normalised = np.where(evidence > 0, counts.inside / evidence, np.nan)
        visible = np.where(rays > 0, evidence / rays, np.nan)
    probability = model.probability(np.nan_to_num(normalised))
    decisions = []
    for i, prism in enumerate(prisms):
        unknown = evidence[i] < model.min_evidence or not visible[i] >= model.min_visible
        status = "unknown" if unknown else ("occupied" if probability[i] >= 0.5 else "vacant")
        decisions.append(SpaceDecision(prism.id, prism.permit, int(counts.inside[i]), int(counts.through[i]),
                                       int(counts.in_front[i]), float(normalised[i]), float(visible[i]),
                                       float("nan") if unknown else float(probability[i]), status))
    return decisions


def totals(decisions: list[SpaceDecision]) -> dict[str, dict[str, int]]:
    """Per permit class: how many spaces are vacant, occupied and unknown."""
    out: dict[str, dict[str, int]] = {}
    for d in decisions:
        out.setdefault(d.permit, dict.fromkeys(STATUSES, 0))[d.status] += 1
    return out


def fit_model(normalised: np.ndarray, occupied: np.ndarray, *, base: OccupancyModel = OccupancyModel(),
              regularisation: float = 1e-3) -> OccupancyModel:
    """Logistic regression of the labels on the normalised counts (Newton's method; a small L2 penalty keeps
    the slope finite when the classes separate, as they should). Returns ``base`` with slope and threshold
    replaced. Raises ValueError without both classes."""
    x = np.asarray(normalised, np.float64)
    y = np.asarray(occupied, np.float64)
    keep = np.isfinite(x)
    x, y = x[keep], y[keep]
    if x.size < 2 or y.min() == y.max():
        raise ValueError(f"fitting needs labelled spaces of both classes, got {int(y.sum())} occupied and "
                         f"{int((1 - y).sum())} vacant with evidence")
    A = np.stack([x, np.ones_like(x)], axis=1)
    w = np.array([10.0, -1.0])
    for _ in range(100):
        p = 1.0 / (1.0 + np.exp(-np.clip(A @ w, -60, 60)))
        gradient = A.T @ (p - y) + regularisation * np.array([w[0], 0.0])
        hessian = (A * (p * (1 - p))[:, None]).T @ A + regularisation * np.diag([1.0, 0.0]) + 1e-9 * np.eye(2)
        step = np.linalg.solve(hessian, gradient)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    if w[0] <= 0:
        raise ValueError("the labels do not increase with the normalised count; check the labelled set")
    return OccupancyModel(float(w[0]), float(-w[1] / w[0]), base.min_visible, base.min_evidence)
