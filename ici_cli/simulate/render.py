"""A small ray-casting renderer on Open3D's RaycastingScene: triangle meshes, solid-noise texture, Lambert.

Why solid noise: a 3-D value-noise texture indexed by the surface point needs no UV maps, is the same
seen from every camera (what stereo needs), and is fixed by a seed (no downloads, reproducible).
Everything is in mm; the world frame is whatever the caller's scene uses.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ici_cli.rig import Pose

log = logging.getLogger(__name__)

_CHUNK = 1 << 21  # rays per cast: bounds the temporary memory to ~150 MB


def import_open3d():
    """Import Open3D quietly: it logs to stdout, which would corrupt ``--json`` output."""
    try:
        import open3d as o3d
    except OSError as exc:  # the wheel needs libusb-1.0 from the system
        raise RuntimeError(f"Open3D cannot load ({exc}); install the system library: "
                           "apt-get install libusb-1.0-0") from exc
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


@dataclass(frozen=True)
class Material:
    """Surface appearance.

    ``albedo`` is the mean reflectance (0..1); ``contrast`` the amplitude of the solid noise around it
    (0 = uniform, which is what makes a thin structure unmatchable along its length); ``feature_mm``
    the size of the finest noise feature. ``pattern`` adds a deterministic layer drawn in the
    material's local frame (``local_from_world``): ``lines`` (paint stripes: ``segments`` as
    (x0, y0, x1, y1) in local mm, ``line_width_mm`` wide). (Calibration boards are rendered apart, in closed
    form: ``ici_cli.simulate.boards``.)
    """

    albedo: float = 0.5
    contrast: float = 0.3
    feature_mm: float = 1.0
    pattern: str = "none"
    local_from_world: Pose | None = None
    segments: tuple[tuple[float, float, float, float], ...] = ()
    line_width_mm: float = 0.0
    paint_albedo: float = 0.9


class SolidNoise:
    """Band-limited 3-D value noise, 3 octaves, values in about [-1, 1]."""

    def __init__(self, seed: int, *, lattice: int = 64) -> None:
        rng = np.random.default_rng(seed)
        self.size = lattice
        values = (rng.random((lattice,) * 3, dtype=np.float32) * 2 - 1).astype(np.float32)
        # one extra layer on each axis (periodic copy) so the +1 corner needs no modulo
        self.values = np.pad(values, ((0, 1), (0, 1), (0, 1)), mode="wrap").ravel()
        self.offsets = (rng.random((3, 3)) * lattice).astype(np.float32)

    def __call__(self, points: np.ndarray, feature_mm: float) -> np.ndarray:
        out = np.zeros(points.shape[0], np.float32)
        size = self.size
        stride_y, stride_x = size + 1, (size + 1) ** 2
        points32 = np.asarray(points, np.float32)
        weights = (0.6, 0.8, 1.0)
        for octave, weight in enumerate(weights):
            cell = np.float32(feature_mm * 2.0 ** (2 - octave))  # finest octave has cells of feature_mm
            p = points32 / cell + self.offsets[octave]
            base = np.floor(p)
            frac = p - base
            frac = frac * frac * (3 - 2 * frac)  # smoothstep: continuous gradient, no lattice ridges
            ib = (base.astype(np.int64) % size).astype(np.int32)
            index = ib[:, 0] * stride_x + ib[:, 1] * stride_y + ib[:, 2]
            fx, fy, fz = frac[:, 0], frac[:, 1], frac[:, 2]
            v = self.values
            c00 = v[index] * (1 - fz) + v[index + 1] * fz
            c01 = v[index + stride_y] * (1 - fz) + v[index + stride_y + 1] * fz
            c10 = v[index + stride_x] * (1 - fz) + v[index + stride_x + 1] * fz
            c11 = v[index + stride_x + stride_y] * (1 - fz) + v[index + stride_x + stride_y + 1] * fz
            out += weight * ((c00 * (1 - fy) + c01 * fy) * (1 - fx) + (c10 * (1 - fy) + c11 * fy) * fx)
        return out * np.float32(1.7 / sum(weights))  # a sum of octaves spreads less than one; rescale


@dataclass
class Hits:
    """What the rays hit: distance along the (unit) ray (inf = miss), geometry id, normal, 3-D point."""

    t: np.ndarray
    geometry: np.ndarray
    normals: np.ndarray
    points: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)


@dataclass
class Scene:
    """Triangle meshes with materials, rendered by casting rays."""

    seed: int = 0
    light_direction: np.ndarray = field(default_factory=lambda: np.array([0.3, -0.4, 1.0]))
    ambient: float = 0.45
    meshes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    materials: list[Material] = field(default_factory=list)
    _raycaster: object = None

    def add(self, vertices: np.ndarray, triangles: np.ndarray, material: Material) -> int:
        """Add a mesh (vertices (N, 3) mm, triangles (M, 3) indices); returns its geometry id."""
        self.meshes.append((np.asarray(vertices, np.float32), np.asarray(triangles, np.uint32)))
        self.materials.append(material)
        self._raycaster = None
        return len(self.meshes) - 1

    def _scene(self):
        if self._raycaster is None:
            o3d = import_open3d()
            scene = o3d.t.geometry.RaycastingScene()
            for vertices, triangles in self.meshes:
                scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
            self._raycaster = scene
            self._noise = SolidNoise(self.seed)
        return self._raycaster

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Cast rays: origins (N, 3) or (3,) and unit directions (N, 3), chunked through Open3D.

        Open3D works in float32; hit points are float32 too (1e-5 mm at 250 mm, far below a pixel).
        """
        o3d = import_open3d()
        scene = self._scene()
        n = directions.shape[0]
        origins = np.asarray(origins, np.float32)
        t = np.empty(n, np.float32)
        geometry = np.empty(n, np.int32)
        normals = np.empty((n, 3), np.float32)
        points = np.empty((n, 3), np.float32)
        rays = np.empty((min(_CHUNK, n), 6), np.float32)
        for start in range(0, n, _CHUNK):
            stop = min(start + _CHUNK, n)
            chunk = rays[: stop - start]
            chunk[:, :3] = origins if origins.ndim == 1 else origins[start:stop]
            chunk[:, 3:] = directions[start:stop]
            result = scene.cast_rays(o3d.core.Tensor(chunk))
            t_hit = result["t_hit"].numpy()
            t[start:stop] = t_hit
            ids = result["geometry_ids"].numpy().astype(np.int32)
            ids[~np.isfinite(t_hit)] = -1
            geometry[start:stop] = ids
            normals[start:stop] = result["primitive_normals"].numpy()
            points[start:stop] = chunk[:, :3] + np.where(np.isfinite(t_hit), t_hit, 0)[:, None] * chunk[:, 3:]
        return Hits(t, geometry, normals, points)

    def albedo(self, hits: Hits) -> np.ndarray:
        """Reflectance (N,) of every hit point; 0 for misses (black sky)."""
        self._scene()
        out = np.zeros(hits.t.shape[0], np.float32)
        for gid, material in enumerate(self.materials):
            sel = np.flatnonzero(hits.geometry == gid)
            if sel.size == 0:
                continue
            points = hits.points[sel]
            value = np.full(sel.size, material.albedo, np.float32)
            if material.contrast:
                value += np.float32(material.contrast * material.albedo) * self._noise(points, material.feature_mm)
            if material.pattern != "none":
                pose = material.local_from_world
                local = points @ pose.R.T.astype(np.float32) + pose.t.astype(np.float32) if pose else points
                if material.pattern == "lines":
                    paint = np.zeros(sel.size, bool)
                    for x0, y0, x1, y1 in material.segments:
                        paint |= _near_segment(local[:, 0], local[:, 1], x0, y0, x1, y1,
                                               material.line_width_mm / 2)
                    value[paint] = material.paint_albedo * (1 + 0.05 * self._noise(points[paint],
                                                                                 material.feature_mm))
            out[sel] = value
        return np.clip(out, 0.0, 1.0, out=out)

    def shade(self, hits: Hits, directions: np.ndarray) -> np.ndarray:
        """Radiance (N,) in 0..1: albedo × (ambient + diffuse), Lambertian so every view agrees."""
        light = (self.light_direction / np.linalg.norm(self.light_direction)).astype(np.float32)
        # two-sided: |n·l| with the normal turned towards the viewer, i.e. sign(n·d) flips n·l
        facing = np.einsum("ij,ij->i", hits.normals, np.asarray(directions, np.float32))
        n_dot_l = hits.normals @ light
        diffuse = np.clip(np.where(facing > 0, n_dot_l, -n_dot_l), 0, None)
        return self.albedo(hits) * (np.float32(self.ambient) + np.float32(1 - self.ambient) * diffuse)

    def render(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, Hits]:
        hits = self.cast(origins, directions)
        return self.shade(hits, directions), hits


def _near_segment(x, y, x0, y0, x1, y1, half_width):
    dx, dy = x1 - x0, y1 - y0
    length2 = dx * dx + dy * dy
    s = np.clip(((x - x0) * dx + (y - y0) * dy) / length2, 0, 1)
    return (x - x0 - s * dx) ** 2 + (y - y0 - s * dy) ** 2 <= half_width**2


# --- meshes -------------------------------------------------------------------------------------------

def quad(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A planar quadrilateral from 4 corners (in order), as two triangles."""
    return np.asarray(corners, np.float64), np.array([[0, 1, 2], [0, 2, 3]])


def box(centre, size, rotation: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box of ``size`` (sx, sy, sz) around ``centre``, optionally rotated about it."""
    signs = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    vertices = signs * np.asarray(size, np.float64)
    if rotation is not None:
        vertices = vertices @ np.asarray(rotation).T
    vertices = vertices + np.asarray(centre, np.float64)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return vertices, faces


def cylinder(base_centre, axis, radius: float, height: float, *, segments: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder (a disc when short) from ``base_centre`` along unit ``axis``."""
    axis = np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    angles = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = radius * (np.cos(angles)[:, None] * e1 + np.sin(angles)[:, None] * e2)
    base = np.asarray(base_centre, np.float64)
    bottom = base + ring
    top = base + height * axis + ring
    vertices = np.concatenate([bottom, top, [base, base + height * axis]])
    b_centre, t_centre = 2 * segments, 2 * segments + 1
    faces = []
    for i in range(segments):
        j = (i + 1) % segments
        faces += [[i, j, segments + j], [i, segments + j, segments + i],
                  [b_centre, j, i], [t_centre, segments + i, segments + j]]
    return vertices, np.array(faces)


_RAY_CACHE: dict[tuple[int, int], tuple[object, np.ndarray]] = {}


def _cubic_weights(positions: np.ndarray, n_nodes: int) -> np.ndarray:
    """Dense (len(positions), n_nodes) matrix of Keys' cubic-convolution weights (a = -0.5)."""
    base = np.floor(positions).astype(int)
    weights = np.zeros((positions.size, n_nodes))
    rows = np.arange(positions.size)
    for offset in (-1, 0, 1, 2):
        x = np.abs(positions - (base + offset))
        w = np.where(x <= 1, 1.5 * x**3 - 2.5 * x**2 + 1, -0.5 * x**3 + 2.5 * x**2 - 4 * x + 2)
        np.add.at(weights, (rows, np.clip(base + offset, 0, n_nodes - 1)), w)
    return weights


def camera_rays(camera, *, samples: int = 1) -> np.ndarray:
    """Camera-frame unit rays of every pixel, ``samples`` × ``samples`` per pixel, (H·W·samples², 3).

    Ordered pixel-major so that a reshape to (H, W, samples²) averages per pixel. The distortion is
    inverted exactly (Newton) on a grid every 4 px and interpolated by separable cubic convolution in
    between: the field is smooth, so this is accurate to ~1e-4 px at a fraction of the cost of
    inverting millions of samples, and area renders (boards) need no more. Cached per camera object.
    """
    from ici_cli.cameras.pinhole import pixels_to_normalized

    key = (id(camera), samples)
    cached = _RAY_CACHE.get(key)
    if cached is not None and cached[0] is camera:
        return cached[1]
    width, height = camera.image_size
    step, margin = 4, 8
    nodes_u = np.arange(-margin, width + margin + step, step, dtype=np.float64)
    nodes_v = np.arange(-margin, height + margin + step, step, dtype=np.float64)
    gu, gv = np.meshgrid(nodes_u, nodes_v)
    grid = pixels_to_normalized(camera, np.stack([gu.ravel(), gv.ravel()], axis=1)).reshape(*gu.shape, 2)
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    su = (np.arange(width)[:, None] + offsets[None, :]).ravel()  # sample columns, pixel-major
    sv = (np.arange(height)[:, None] + offsets[None, :]).ravel()
    wu = _cubic_weights((su + margin) / step, nodes_u.size)
    wv = _cubic_weights((sv + margin) / step, nodes_v.size)
    # (H·s, W·s) per coordinate, then reorder to pixel-major (v, u, ov, ou)
    x = (wv @ grid[..., 0] @ wu.T).reshape(height, samples, width, samples).transpose(0, 2, 1, 3).ravel()
    y = (wv @ grid[..., 1] @ wu.T).reshape(height, samples, width, samples).transpose(0, 2, 1, 3).ravel()
    rays = np.stack([x, y, np.ones_like(x)], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    if len(_RAY_CACHE) > 8:
        _RAY_CACHE.clear()
    _RAY_CACHE[key] = (camera, rays)
    return rays


def pinhole_rays(camera, pose: Pose, *, samples: int = 1):
    """World-frame rays of a pinhole camera at ``pose`` (camera_from_world): (origin (3,), directions)."""
    return pose.centre, camera_rays(camera, samples=samples) @ pose.R  # R^T d, row-vector form


def pixel_rays(camera, columns: np.ndarray, rows: np.ndarray, samples: int) -> np.ndarray:
    """Camera-frame unit rays of ``samples`` × ``samples`` points spread over each given pixel (column, row),
    pixel-major (N·samples², 3).

    Within a pixel the undistorted coordinates are the pixel centre's (:func:`camera_rays`) plus the local
    derivative of the map (central differences to the neighbouring centres) times the offset: the distortion
    field is smooth, so the rays reproject within 2e-5 px of their points (the sample's lens and one with strong
    k2), where inverting the distortion at every point (Newton) would cost more than the rendering."""
    width, height = camera.image_size
    centre = camera_rays(camera, samples=1).reshape(height, width, 3)
    xy = centre[..., :2] / centre[..., 2:]
    c = np.asarray(columns, np.intp)
    r = np.asarray(rows, np.intp)
    left, right = np.maximum(c - 1, 0), np.minimum(c + 1, width - 1)
    up, down = np.maximum(r - 1, 0), np.minimum(r + 1, height - 1)
    per_u = (xy[r, right] - xy[r, left]) / (right - left)[:, None]
    per_v = (xy[down, c] - xy[up, c]) / (down - up)[:, None]
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    du, dv = (a.ravel() for a in np.meshgrid(offsets, offsets))
    points = xy[r, c][:, None, :] + du[None, :, None] * per_u[:, None, :] + dv[None, :, None] * per_v[:, None, :]
    rays = np.concatenate([points.reshape(-1, 2), np.ones((points.shape[0] * points.shape[1], 1))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays


#: radiance difference (0..1) between a pixel's samples, or between it and a neighbour, that marks an edge
EDGE_SPREAD = 0.02


def render_box(radiance, camera, pose: Pose, box: tuple[int, int, int, int], *, samples: int = 2,
               edge_samples: int = 0) -> np.ndarray:
    """Radiance image (H, W) of the pixels inside ``box`` = (x0, y0, x1, y1), black outside it, averaged over
    samples² points per pixel; ``radiance(origin, directions)`` gives the radiance (N,) of world-frame rays.

    ``edge_samples``: pixels near an edge (their samples disagree, or a neighbour's mean differs from their own:
    an edge running between the samples' rows shows only so) are rendered again with edge_samples² points. A
    sensor integrates light over the pixel; a few point samples place an edge in steps of 1/samples px, which
    moves each corner of a calibration board by a few hundredths of a pixel in a pattern that follows the
    board's pose (a board lying on a stage at 1–3° to the sensor came out tilted by 0.02°, its transport 0.018°).
    """
    width, height = camera.image_size
    x0, y0, x1, y1 = box
    image = np.zeros((height, width), np.float32)
    if x1 <= x0 or y1 <= y0:
        return image
    s2 = samples * samples
    rays = camera_rays(camera, samples=samples).reshape(height, width, s2, 3)[y0:y1, x0:x1].reshape(-1, 3)
    per_sample = np.asarray(radiance(pose.centre, rays @ pose.R), np.float32).reshape(y1 - y0, x1 - x0, s2)
    image[y0:y1, x0:x1] = per_sample.mean(axis=2)
    if edge_samples > samples:
        import cv2

        block = np.ones((3, 3), np.uint8)
        mean = image[y0:y1, x0:x1]
        edge = ((per_sample.max(axis=2) - per_sample.min(axis=2) > EDGE_SPREAD)
                | (cv2.dilate(mean, block) - cv2.erode(mean, block) > EDGE_SPREAD))
        rows, columns = np.nonzero(edge)
        e2 = edge_samples * edge_samples
        chunk = max(1, (1 << 21) // e2)  # pixels per batch of rays (~50 MB)
        for start in range(0, rows.size, chunk):
            r, c = rows[start: start + chunk] + y0, columns[start: start + chunk] + x0
            fine = radiance(pose.centre, pixel_rays(camera, c, r, edge_samples) @ pose.R)
            image[r, c] = np.asarray(fine, np.float32).reshape(-1, e2).mean(axis=1)
    return image


def render_pinhole(scene: Scene, camera, pose: Pose, *, samples: int = 2,
                   with_depth: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Radiance (H, W) in 0..1 (averaged over samples²) and depth Z (H, W) in mm along the optical axis.

    Depth is cast once through each pixel centre (NaN where nothing is hit); None without ``with_depth``.
    """
    width, height = camera.image_size
    s2 = samples * samples
    origin, directions = pinhole_rays(camera, pose, samples=samples)
    radiance, _ = scene.render(origin, directions)
    image = radiance.reshape(height, width, s2).mean(axis=2)
    if not with_depth:
        return image.astype(np.float32), None
    origin, centre_rays = pinhole_rays(camera, pose, samples=1)
    hits = scene.cast(origin, centre_rays)
    z_camera = (centre_rays @ pose.R.T)[:, 2]  # direction's z in the camera frame
    depth = np.where(hits.hit, hits.t * z_camera, np.nan).reshape(height, width)
    return image.astype(np.float32), depth.astype(np.float32)


def to_uint8(radiance: np.ndarray, rng: np.random.Generator, *, noise: float, gain: float = 255.0) -> np.ndarray:
    """Sensor model: gain, additive Gaussian noise of ``noise`` grey levels, 8-bit quantisation."""
    signal = radiance * gain + rng.normal(0.0, noise, radiance.shape) if noise > 0 else radiance * gain
    return np.clip(np.round(signal), 0, 255).astype(np.uint8)
