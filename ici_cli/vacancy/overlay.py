"""The overlay picture: each space's footprint on the reference image, coloured by its status."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

#: BGR-free RGB colours per status
COLOURS = {"vacant": (40, 200, 60), "occupied": (220, 40, 40), "unknown": (240, 200, 0)}


def overlay(image: np.ndarray, prisms, decisions, project: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """RGB uint8 (H, W, 3): ``image`` with every footprint filled half-transparently in its status colour and
    labelled with its id. ``project`` maps points (N, 3) in the spaces' frame to pixels (N, 2)."""
    import cv2

    base = image if image.ndim == 3 else np.repeat(image[..., None], 3, axis=2)
    base = base.astype(np.uint8)
    layer = base.copy()
    outlines = []
    for prism, decision in zip(prisms, decisions):
        pixels = np.asarray(project(prism.corners), np.float64)
        if not np.all(np.isfinite(pixels)):
            continue
        polygon = np.round(pixels).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(layer, [polygon], COLOURS[decision.status])
        outlines.append((polygon, decision))
    out = cv2.addWeighted(layer, 0.45, base, 0.55, 0)
    for polygon, decision in outlines:
        cv2.polylines(out, [polygon], True, COLOURS[decision.status], 2, cv2.LINE_AA)
        x, y = polygon.reshape(-1, 2).mean(axis=0).astype(int)
        cv2.putText(out, decision.id, (int(x) - 10, int(y) + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 2,
                    cv2.LINE_AA)
        cv2.putText(out, decision.id, (int(x) - 10, int(y) + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return out
