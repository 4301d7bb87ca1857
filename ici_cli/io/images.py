"""Images and image stacks on disk: multi-page TIFF, folders and globs of PNG/TIFF/JPEG.

Arrays are returned as they are stored: ``uint8``, ``uint16`` or ``float32``, shape (H, W) for grayscale,
(H, W, 3) for colour (RGB order, not OpenCV's BGR), and (N, H, W[, 3]) for stacks.
"""

from __future__ import annotations

import contextlib
import glob as globlib
import logging
import math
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


def _check_ifd_chain(path: Path, size: int) -> None:
    """Walk the chain of image file directories (one per page) and refuse one that loops back on itself.

    tifffile looks for a loop only at its 100th page, and while it gathers a series it can walk a loop for ever
    (five changed bytes in a 512-byte capture were enough). The walk reads a few bytes per page, and stops at the
    end of the file or after as many directories as the file has room for."""
    import struct

    with open(path, "rb") as fh:
        header = fh.read(16)
        order = {b"II": "<", b"MM": ">"}.get(header[:2])
        if order is None or len(header) < 8:
            return  # not a TIFF header: tifffile's own error says so
        version = struct.unpack_from(order + "H", header, 2)[0]
        if version == 42:
            count_format, tag_size, offset_format, first = "H", 12, "I", 4
        elif version == 43 and len(header) >= 16:  # BigTIFF
            count_format, tag_size, offset_format, first = "Q", 20, "Q", 8
        else:
            return
        count_bytes = struct.calcsize(count_format)
        offset_bytes = struct.calcsize(offset_format)
        offset = struct.unpack_from(order + offset_format, header, first)[0]
        seen: set[int] = set()
        while offset:
            if offset in seen:
                raise InputError(f"not a readable TIFF (its chain of page directories loops back to byte {offset} "
                                 f"after {len(seen)} pages: corrupt)", path=path)
            if offset >= size or len(seen) > size // (count_bytes + offset_bytes):
                return  # past the end: tifffile reads the pages it can and the checks below judge them
            seen.add(offset)
            fh.seek(offset)
            head = fh.read(count_bytes)
            if len(head) < count_bytes:
                return
            tags = struct.unpack(order + count_format, head)[0]
            if tags > 4096:
                return  # tifffile ends the chain here too
            # the next offset as tifffile reads it: the last bytes of the tags and offset read in one go, a
            # directory cut short by the end of the file included
            following = fh.read(tags * tag_size + offset_bytes)
            if len(following) < offset_bytes:
                return
            offset = struct.unpack(order + offset_format, following[-offset_bytes:])[0]


def _checked_series(tif, path: Path):
    """The TIFF's first series, once its header is shown to declare no more than its bytes can hold.

    Three ways a corrupt header costs more than an error: a page directory that points back at itself has
    tifffile walk pages for ever; a corrupt width or height would have us allocate (and the kernel kill us for)
    gigabytes; and a corrupt height or rows-per-strip declares millions of strips the file does not hold, which
    tifffile schedules one by one (minutes) and then fills with zeros, a silently wrong image. The strips'
    offsets are stored in the file, so a page holding fewer than it declares is corrupt; checking that before
    any strip is decoded bounds the work by the file's size."""
    size = path.stat().st_size
    _check_ifd_chain(path, size)
    series = tif.series[0]
    declared = float(np.prod(series.shape, dtype=np.float64)) * np.dtype(series.dtype).itemsize
    if declared > max(MAX_EXPANSION * size, 64 << 20):
        shape = "×".join(str(n) for n in series.shape)
        raise InputError(f"not a readable TIFF (its header declares {shape} {series.dtype} pixels, "
                         f"{declared / 2**30:.1f} GiB, more than its {size} bytes can hold: corrupt)", path=path)
    for index, page in enumerate(series.pages):
        if page is None:
            continue
        declared_strips = math.prod(page.chunked)
        held = min(len(page.dataoffsets), len(page.databytecounts))
        if held < declared_strips:
            kind = "tiles" if page.keyframe.is_tiled else "strips"  # a TiffFrame: its key page says
            raise InputError(f"not a readable TIFF (page {index + 1} declares {declared_strips} {kind} of pixels "
                             f"but holds {held}: corrupt or truncated)", path=path)
    return series


@contextlib.contextmanager
def _quiet_tifffile():
    """Silence tifffile's log of what it could not read: the one-line error that follows says it."""
    quiet = logging.getLogger("tifffile")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        quiet.setLevel(level)


def read_tiff(path: Path | str) -> np.ndarray:
    """Every page of a TIFF as one array: (H, W[, C]) for one page, (N, H, W[, C]) for several."""
    import tifffile

    path = Path(path)
    _check_readable(path)
    try:
        with _quiet_tifffile(), tifffile.TiffFile(path) as tif:
            _checked_series(tif, path)
            declared = tif.shaped_metadata[0].get("shape") if tif.shaped_metadata else None
            array = tif.asarray(maxworkers=worker_threads())  # strips decoded in parallel
    except InputError:
        raise
    except Exception as exc:  # tifffile raises many types for corrupt files
        raise InputError(f"not a readable TIFF ({type(exc).__name__}: {exc})", path=path) from exc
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
            with _quiet_tifffile(), tifffile.TiffFile(files[0]) as tif:
                shape = tuple(_checked_series(tif, files[0]).shape)
        except InputError:
            raise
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
