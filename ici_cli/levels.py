"""Grey levels of images of any bit depth on one scale: that of an 8-bit image (0..255).

Industrial cameras write 10-, 12- or 16-bit values into 16-bit files, and tools write float images in
0..1. Every constant of the matcher that is measured in grey levels (the AD term's λ, P2's edge γ, the
census' 8-bit comparison) assumes 0..255, so a 12-bit image read as it is stored saturates everything
above 255. Images are therefore put on the 8-bit scale first: value × 2^(8 − bits) for integer depths
(a 12-bit camera's 8-bit output drops its 4 lowest bits, so that is its 8-bit equivalent), × 255 for a
float image in 0..1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: the integer depths a camera writes; the detected depth is the smallest that holds every value
DEPTHS = (8, 10, 12, 14, 16)


@dataclass(frozen=True)
class GreyLevels:
    """How stored values map onto 8-bit grey levels: ``level = value × scale``.

    ``bits`` is the depth the values were taken to have (8 for uint8 and for floats in 0..1), ``how``
    says whether it was detected from the values or given by the user, in words for a report.
    """

    bits: int
    scale: float
    how: str

    def describe(self) -> str:
        return f"{self.bits}-bit ({self.how})"


def grey_levels(images, *, bits: int = 0) -> GreyLevels:
    """The grey-level scale shared by ``images`` (arrays of one capture or pair).

    Parameters
    ----------
    images : sequence of ndarray
        uint8, uint16 or float images (any shape); they are taken to share one depth.
    bits : int
        The depth of the stored values (8..16), or 0 to detect it: uint8 is 8 bits; uint16 and float
        values above 1 take the smallest of 8, 10, 12, 14, 16 bits that holds the largest value; floats
        whose values all lie in 0..1 are unit-range images (× 255).
    """
    images = [np.asarray(image) for image in images]
    if bits:
        if not 8 <= bits <= 16:
            raise ValueError(f"bit depth must be 8 to 16, got {bits}")
        return GreyLevels(int(bits), 2.0 ** (8 - bits), "given")
    if all(image.dtype == np.uint8 for image in images):
        return GreyLevels(8, 1.0, "uint8")
    largest = max(float(np.max(image)) for image in images)
    kinds = sorted({str(image.dtype) for image in images})
    if all(np.issubdtype(image.dtype, np.floating) for image in images) and largest <= 1.0:
        return GreyLevels(8, 255.0, "float values in 0..1")
    for depth in DEPTHS:
        if largest < 2 ** depth:
            return GreyLevels(depth, 2.0 ** (8 - depth), f"{'/'.join(kinds)} values up to {largest:g}")
    # floats beyond 16 bits: the largest value becomes 255
    return GreyLevels(16, 255.0 / largest, f"{'/'.join(kinds)} values up to {largest:g}, scaled to 255")


def on_8bit_scale(image: np.ndarray, levels: GreyLevels) -> np.ndarray:
    """``image`` in 8-bit grey levels: uint8 unchanged, otherwise float32 values × ``levels.scale``."""
    if image.dtype == np.uint8 and levels.scale == 1.0:
        return image
    return np.asarray(image, np.float32) * np.float32(levels.scale)


def as_uint8(image: np.ndarray) -> np.ndarray:
    """Grey levels already on the 8-bit scale as uint8 (rounded, clipped; uint8 unchanged): for OpenCV's
    8-bit kernels (census comparisons, look-up tables, StereoSGBM)."""
    if image.dtype == np.uint8:
        return np.ascontiguousarray(image)
    return np.clip(np.round(np.asarray(image, np.float32)), 0, 255).astype(np.uint8)
