"""What real cameras do to the grey levels of one view and not the other: exposure (gain), black level
(offset), tone curve (gamma), lens vignetting and uneven lighting; and what makes one camera of a rig worse as a
whole: defocus, a noisier sensor, aliasing. Used to perturb a view of a real pair or a rendered one by a known
amount, so that a matcher's (or a fusion's) robustness to each can be measured.

Every function takes grey levels on the 8-bit scale (uint8 or float) and returns uint8, clipped at 0 and 255
as a camera clips.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _to_camera(values: np.ndarray) -> np.ndarray:
    return np.clip(np.round(values), 0, 255).astype(np.uint8)


def _radius(shape) -> np.ndarray:
    """Distance from the image centre, 1 at the corners, shape (H, W)."""
    h, w = shape[:2]
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.hypot((x - (w - 1) / 2) / ((w - 1) / 2), (y - (h - 1) / 2) / ((h - 1) / 2)) / np.sqrt(2)


def _per_pixel(image: np.ndarray, factor: np.ndarray) -> np.ndarray:
    image = np.asarray(image, np.float32)
    return image * (factor[..., None] if image.ndim == 3 else factor)


def gain(image: np.ndarray, factor: float) -> np.ndarray:
    """Exposure × ``factor`` (0.5 = one stop darker)."""
    return _to_camera(np.asarray(image, np.float32) * factor)


def offset(image: np.ndarray, levels: float) -> np.ndarray:
    """Black level shifted by ``levels`` grey levels."""
    return _to_camera(np.asarray(image, np.float32) + levels)


def gamma(image: np.ndarray, exponent: float) -> np.ndarray:
    """Tone curve 255 · (I / 255)^exponent."""
    return _to_camera(255.0 * (np.asarray(image, np.float32) / 255.0) ** exponent)


def vignetting(image: np.ndarray, loss: float) -> np.ndarray:
    """cos⁴-like fall-off: the corners lose ``loss`` (0.3 = 30 %) of their light, the centre none."""
    return _to_camera(_per_pixel(image, 1.0 - loss * _radius(image.shape) ** 2))


def lighting_gradient(image: np.ndarray, change: float) -> np.ndarray:
    """Light that grows linearly across the image, from 1 − change/2 on the left to 1 + change/2 on the right."""
    w = image.shape[1]
    ramp = np.linspace(1.0 - change / 2, 1.0 + change / 2, w, dtype=np.float32)
    return _to_camera(_per_pixel(image, np.broadcast_to(ramp[None, :], image.shape[:2])))


def defocus(image: np.ndarray, sigma: float) -> np.ndarray:
    """Out of focus: a Gaussian blur of σ px."""
    import cv2

    return _to_camera(cv2.GaussianBlur(np.asarray(image, np.float32), (0, 0), sigma))


def sensor_noise(image: np.ndarray, sigma: float, seed: int = 9) -> np.ndarray:
    """A noisier sensor or a shorter exposure: Gaussian noise of σ grey levels (seeded, so tables repeat)."""
    rng = np.random.default_rng(seed)
    return _to_camera(np.asarray(image, np.float32) + rng.normal(0, sigma, image.shape).astype(np.float32))


def aliasing(image: np.ndarray, factor: float) -> np.ndarray:
    """A sensor ``factor`` times coarser without an optical low-pass: every factor-th pixel kept, interpolated
    back (bilinear) onto the same pixel grid, so the view is aliased but not shifted."""
    import cv2

    step = int(round(factor))
    small = np.asarray(image, np.float32)[::step, ::step]
    h, w = image.shape[:2]
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32) / step, np.arange(h, dtype=np.float32) / step)
    return _to_camera(cv2.remap(small, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))


@dataclass(frozen=True)
class Perturbation:
    """One named change of a view's grey levels, for tables."""

    name: str
    function: object
    amount: float

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return self.function(image, self.amount)


#: the changes between two real cameras a matcher must survive (gain 0.5…2, offset ±40, gamma 0.7…1.4, 30 %
#: vignetting, a smooth lighting gradient)
BETWEEN_VIEWS = (
    Perturbation("gain 0.5", gain, 0.5), Perturbation("gain 2", gain, 2.0),
    Perturbation("offset −40", offset, -40.0), Perturbation("offset +40", offset, 40.0),
    Perturbation("gamma 0.7", gamma, 0.7), Perturbation("gamma 1.4", gamma, 1.4),
    Perturbation("vignetting 30 %", vignetting, 0.3), Perturbation("lighting gradient ±25 %", lighting_gradient, 0.5),
)

#: one camera of a rig worse as a whole: out of focus (σ 2 px), a noisier sensor (σ 10 grey levels), aliased
#: (half the resolution, no low-pass)
ONE_CAMERA_WORSE = (
    Perturbation("blurred", defocus, 2.0), Perturbation("noisier", sensor_noise, 10.0),
    Perturbation("aliased", aliasing, 2.0),
)
