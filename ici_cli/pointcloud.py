"""3-D points from disparity: rectified pinhole pairs (OpenCV's Q matrix) and rectified line-scan stacks
(``ici_cli.heights``), plus Open3D writing with the checks Open3D itself does not make."""

from __future__ import annotations

import numpy as np

from ici_cli.rig import Rectification


def pinhole_points(disparity: np.ndarray, rectification: Rectification) -> np.ndarray:
    """Points (H, W, 3) in mm in the reference camera frame (NaN where the disparity is invalid or ≤ 0).

    ``disparity`` is in the orientation the matcher saw (transposed for a transposed, vertical pair); the
    points are per pixel of the rectified reference image in its own orientation (H × W).
    Q maps (x, y, d, 1) to homogeneous points in the rectified reference frame; R1ᵀ turns them back into
    the reference camera frame. Z = f·B/d.
    """
    d = np.asarray(disparity, np.float64)
    if rectification.transposed:
        d = d.T
    h, w = d.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    Q = rectification.Q
    homogeneous = np.stack([xx, yy, d, np.ones_like(d)], axis=-1) @ Q.T
    with np.errstate(divide="ignore", invalid="ignore"):
        points = homogeneous[..., :3] / homogeneous[..., 3:4]
    bad = ~np.isfinite(d) | (d <= 0) | ~np.all(np.isfinite(points), axis=-1)
    points[bad] = np.nan
    return points @ rectification.R1  # R1ᵀ · p for row vectors: rectified → reference camera frame


def write_point_cloud(path, points: np.ndarray, colours: np.ndarray | None = None, *, ascii: bool = False,
                      voxel_mm: float = 0.0, outliers: tuple[int, float] | None = None) -> int:
    """Write finite points (N, 3) mm with optional colours (N, 3) 0..1 as PLY or PCD (by suffix).

    Optional voxel downsampling and statistical outlier removal (neighbours, std ratio). Returns the
    number of points written; raises ValueError for an empty cloud and OSError when Open3D reports a
    failed write (it returns False instead of raising).
    """
    from pathlib import Path

    from ici_cli.simulate.render import import_open3d

    points = np.asarray(points).reshape(-1, 3)
    keep = np.all(np.isfinite(points), axis=1)
    if colours is not None:
        colours = np.asarray(colours).reshape(-1, 3)
    if not keep.all():  # (a copy of 8 million points costs a tenth of a second)
        points = points[keep]
        colours = None if colours is None else colours[keep]
    if points.shape[0] == 0:
        raise ValueError("no valid point to write (every disparity is invalid or below the confidence threshold)")
    if Path(path).suffix.lower() == ".ply" and not ascii and voxel_mm <= 0 and outliers is None:
        # nothing for Open3D to do: a binary PLY straight from the arrays is 5× faster than filling Open3D's
        # vectors point by point (a 20 000-trigger capture is 8 million points)
        return _write_binary_ply(Path(path), points, colours)
    o3d = import_open3d()
    points = np.asarray(points, np.float64)
    colours = None if colours is None else np.asarray(colours, np.float64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if colours is not None:
        cloud.colors = o3d.utility.Vector3dVector(np.clip(colours, 0, 1))
    if voxel_mm > 0:
        cloud = cloud.voxel_down_sample(voxel_mm)
    if outliers is not None:
        cloud, _ = cloud.remove_statistical_outlier(nb_neighbors=int(outliers[0]), std_ratio=float(outliers[1]))
    if len(cloud.points) == 0:
        raise ValueError("no point is left after downsampling and outlier removal")
    if not o3d.io.write_point_cloud(str(path), cloud, write_ascii=ascii):
        raise OSError(f"Open3D could not write {path}")
    return len(cloud.points)


def _write_binary_ply(path, points: np.ndarray, colours: np.ndarray | None) -> int:
    """Binary little-endian PLY: float32 x, y, z in mm (0.03 µm steps at 300 mm) and uint8 RGB if given."""
    return write_binary_ply_chunks(path, int(points.shape[0]), [(points, colours)], colours=colours is not None)


def write_binary_ply_chunks(path, count: int, chunks, *, colours: bool) -> int:
    """Binary little-endian PLY of ``count`` points given as chunks: (points (n, 3) mm, finite, and colours (n, 3)
    0..1 or None) each; float32 x, y, z (0.03 µm steps at 300 mm) and uint8 RGB with ``colours``. A long capture's
    points are written without ever being one array. Raises ValueError when the chunks hold another count."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colours:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    kinds = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment ici: points in mm", f"element vertex {count}"]
    header += [f"property {kinds[kind]} {name}" for name, kind in fields] + ["end_header"]
    written = 0
    with open(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        for points, rgb in chunks:
            if not colours and points.dtype == np.dtype("<f4") and points.flags.c_contiguous:
                vertices = points  # already the records' layout: three little-endian float32 per point
            else:
                vertices = np.empty(points.shape[0], np.dtype(fields))
                for axis, name in enumerate("xyz"):
                    vertices[name] = points[:, axis]
            if colours:
                rgb = np.clip(np.round(np.asarray(rgb, np.float32) * 255), 0, 255).astype(np.uint8)
                for axis, name in enumerate(("red", "green", "blue")):
                    vertices[name] = rgb[:, axis]
            vertices.tofile(handle)
            written += int(points.shape[0])
    if written != count:
        raise ValueError(f"{path}: {written} points written, the header says {count}")
    return count


def read_point_cloud(path) -> np.ndarray:
    """Points (N, 3) of a PLY/PCD file; an unreadable or empty file is an error (Open3D returns an empty cloud)."""
    from ici_cli.simulate.render import import_open3d

    o3d = import_open3d()
    cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points)
    if points.shape[0] == 0:
        raise ValueError(f"{path}: no points (unreadable, empty or not a point cloud)")
    return points
