"""Images and image stacks on disk: multi-page TIFF, folders and globs of PNG/TIFF/JPEG.

Arrays are returned as they are stored: ``uint8``, ``uint16`` or ``float32``, shape (H, W) for grayscale,
(H, W, 3) for colour (RGB order, not OpenCV's BGR), and (N, H, W[, 3]) for stacks.
"""

from __future__ import annotations

import glob as globlib
import logging
import re
from pathlib import Path

import numpy as np

from ici_cli.errors import InputError, NoInputMatched
from ici_cli.io.atomic import atomic_write
from ici_cli.threads import worker_threads

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp")
TIFF_SUFFIXES = (".tif", ".tiff")
STORED_DTYPES = (np.uint8, np.uint16, np.float32)


def natural_key(path: Path | str) -> list[object]:
    """Sort key that orders ``img2`` before ``img10`` (what a user numbering captures expects)."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", str(path))]


def expand_inputs(spec: str | Path) -> list[Path]:
    """Files named by ``spec``: one file, every image in a folder, or a glob; naturally sorted.

    Raises :class:`NoInputMatched` when nothing matches, so that a cron job sees a distinct exit code.
    """
    text = str(spec)
    path = Path(text)
    if path.is_dir():
        files = [p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
        if not files:
            raise NoInputMatched("folder holds no image (png, tif, jpg)", path=path)
        return sorted(files, key=natural_key)
    if any(ch in text for ch in "*?["):
        files = [Path(p) for p in globlib.glob(text) if Path(p).is_file()]
        if not files:
            raise NoInputMatched("pattern matched no file", path=text)
        return sorted(files, key=natural_key)
    if not path.exists():
        raise InputError("no such file or folder", path=path)
    return [path]


def _check_readable(path: Path) -> None:
    if not path.exists():
        raise InputError("no such file", path=path)
    if path.is_dir():
        raise InputError("is a folder, expected an image file", path=path)
    try:
        size = path.stat().st_size
        with open(path, "rb"):
            pass
    except PermissionError as exc:
        raise InputError("permission denied", path=path) from exc
    if size == 0:
        raise InputError("file is empty (0 bytes)", path=path)


def _normalise_dtype(array: np.ndarray, path: Path) -> np.ndarray:
    if array.dtype in (np.uint8, np.uint16, np.float32):
        return array
    if array.dtype == np.float64:
        return array.astype(np.float32)
    if array.dtype == bool:
        return array.astype(np.uint8) * 255
    raise InputError(f"unsupported pixel type {array.dtype} (expected uint8, uint16 or float32)", path=path)


#: how much larger than its file a TIFF's pixels may be: deflate compresses at most about 1030:1
MAX_EXPANSION = 2048


def _check_declared_size(tif, path: Path) -> None:
    """Refuse a TIFF whose header declares more pixels than its bytes can hold (a corrupt width or height would
    otherwise have us allocate, and the kernel kill us for, gigabytes)."""
    series = tif.series[0]
    declared = float(np.prod(series.shape, dtype=np.float64)) * np.dtype(series.dtype).itemsize
    size = path.stat().st_size
    if declared > max(MAX_EXPANSION * size, 64 << 20):
        shape = "×".join(str(n) for n in series.shape)
        raise InputError(f"not a readable TIFF (its header declares {shape} {series.dtype} pixels, "
                         f"{declared / 2**30:.1f} GiB, more than its {size} bytes can hold: corrupt)", path=path)


def read_tiff(path: Path | str) -> np.ndarray:
    """Every page of a TIFF as one array: (H, W[, C]) for one page, (N, H, W[, C]) for several."""
    import tifffile

    path = Path(path)
    _check_readable(path)
    quiet = logging.getLogger("tifffile")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)  # it logs what it could not read; the one-line error below says it
    try:
        with tifffile.TiffFile(path) as tif:
            declared = tif.shaped_metadata[0].get("shape") if tif.shaped_metadata else None
            _check_declared_size(tif, path)
            array = tif.asarray(maxworkers=worker_threads())  # strips decoded in parallel
    except InputError:
        raise
    except Exception as exc:  # tifffile raises many types for corrupt files
        raise InputError(f"not a readable TIFF ({type(exc).__name__}: {exc})", path=path) from exc
    finally:
        quiet.setLevel(level)
    if declared is not None and tuple(declared) != array.shape:
        # a truncated file still yields its first pages
        raise InputError(f"not a readable TIFF (truncated or corrupt: it declares shape {tuple(declared)}, "
                         f"only {array.shape} could be read)", path=path)
    if array.size == 0:
        raise InputError("TIFF holds no pixels", path=path)
    return _normalise_dtype(np.asarray(array), path)


def read_image(path: Path | str, *, grayscale: bool = False) -> np.ndarray:
    """One image, (H, W) or (H, W, 3) RGB; ``grayscale=True`` converts colour to luma.

    Palette PNGs are read as the grey values they display, not as palette indices (OpenCV does this).
    """
    import cv2

    path = Path(path)
    if path.suffix.lower() in TIFF_SUFFIXES:
        array = read_tiff(path)
        if array.ndim == 3 and array.shape[-1] not in (3, 4):
            raise InputError(f"TIFF has {array.shape[0]} pages, expected a single image", path=path)
    else:
        _check_readable(path)
        flags = cv2.IMREAD_UNCHANGED if not grayscale else cv2.IMREAD_ANYDEPTH | cv2.IMREAD_GRAYSCALE
        array = cv2.imread(str(path), flags)
        if array is None:
            raise InputError("not a readable image (corrupt, truncated or not an image format)", path=path)
        if array.ndim == 3:
            array = cv2.cvtColor(array, cv2.COLOR_BGRA2RGB if array.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if array.ndim == 3 and array.shape[-1] == 4:
        array = array[..., :3]
    if grayscale and array.ndim == 3:
        array = cv2.cvtColor(np.ascontiguousarray(array), cv2.COLOR_RGB2GRAY)
    return _normalise_dtype(array, path)


def read_stack(spec: str | Path, *, grayscale: bool = True) -> tuple[np.ndarray, list[Path]]:
    """An image stack (N, H, W[, 3]) from a multi-page TIFF, a folder or a glob, and the files it came from.

    All images must share size and pixel type; the error names the first file that differs.
    """
    files = expand_inputs(spec)
    if len(files) == 1 and files[0].suffix.lower() in TIFF_SUFFIXES:
        stack = read_tiff(files[0])
        if stack.ndim == 2:
            stack = stack[None]
        if grayscale and stack.ndim == 4:
            stack = np.mean(stack, axis=-1).astype(stack.dtype)
        return stack, files
    images = []
    for path in files:
        image = read_image(path, grayscale=grayscale)
        if images and (image.shape != images[0].shape or image.dtype != images[0].dtype):
            raise InputError(
                f"image is {image.shape} {image.dtype} but {files[0].name} is {images[0].shape} {images[0].dtype}",
                path=path,
            )
        images.append(image)
    return np.stack(images), files


def read_stack_shape(spec: str | Path) -> tuple[int, ...]:
    """The shape (N, H, W[, 3]) of the stack ``read_stack`` would read, from the headers alone."""
    import tifffile

    files = expand_inputs(spec)
    if len(files) == 1 and files[0].suffix.lower() in TIFF_SUFFIXES:
        _check_readable(files[0])
        try:
            with tifffile.TiffFile(files[0]) as tif:
                shape = tuple(tif.series[0].shape)
        except Exception as exc:  # tifffile raises many types for corrupt files
            raise InputError(f"not a readable TIFF ({type(exc).__name__}: {exc})", path=files[0]) from exc
        single_page = len(shape) == 2 or (len(shape) == 3 and shape[-1] == 3)  # (H, W) grey or (H, W, 3) colour
        return (1, *shape) if single_page else shape
    return (len(files),)


def write_tiff(path: Path | str, array: np.ndarray, *, metadata: dict | None = None, overwrite: bool = False,
               compress: bool = True) -> Path:
    """Write an image (H, W[, 3]) or a stack (N, H, W) as (multi-page) TIFF, atomically.

    ``metadata`` travels inside the file as JSON (tifffile's ImageDescription); stacks are written page
    by page so that readers can memory-map one page at a time.
    """
    import tifffile

    array = np.asarray(array)
    if array.dtype not in STORED_DTYPES:
        raise ValueError(f"write_tiff: dtype {array.dtype} not in uint8/uint16/float32")

    def write(tmp: Path) -> None:
        # zlib level 1: the same size as the default level 6 on images and maps, 2.4× faster to write;
        # strips compressed in parallel (zlib releases the GIL): half the time of a long stack's write on 2 cores
        kwargs = ({"compression": "zlib", "predictor": True, "compressionargs": {"level": 1},
                   "maxworkers": worker_threads()} if compress else {})
        if array.dtype == np.float32 and compress:
            kwargs["predictor"] = False  # horizontal differencing does not help float noise
        tifffile.imwrite(tmp, array, metadata=metadata or {}, photometric="minisblack"
                         if array.ndim == 2 or (array.ndim == 3 and array.shape[-1] != 3) else "rgb", **kwargs)

    return atomic_write(path, write, overwrite=overwrite)


def write_image(path: Path | str, array: np.ndarray, *, overwrite: bool = False) -> Path:
    """Write one uint8/uint16 image as PNG (or TIFF by suffix), RGB order for colour, atomically."""
    import cv2

    path = Path(path)
    if path.suffix.lower() in TIFF_SUFFIXES:
        return write_tiff(path, array, overwrite=overwrite)
    array = np.asarray(array)
    if array.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"write_image: PNG needs uint8 or uint16, got {array.dtype}")
    if array.ndim == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)

    def write(tmp: Path) -> None:
        ok, encoded = cv2.imencode(path.suffix.lower() or ".png", array)
        if not ok:
            raise OSError(f"OpenCV could not encode {path.name}")
        tmp.write_bytes(encoded.tobytes())

    return atomic_write(path, write, overwrite=overwrite)
