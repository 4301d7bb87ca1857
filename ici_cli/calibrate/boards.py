"""Calibration boards and their detection: checkerboards and ChArUco boards, chosen by name.

A detection is the board's inner corners found in one image: pixels (N, 2) float64 with sub-pixel
refinement, the matching board points (N, 3) in mm (board frame, z = 0 on the printed face), and the
corner ids (ChArUco; all corners 0..N−1 for a checkerboard, which is found whole or not at all).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: name -> board class; each has ``from_options(**options)`` and ``detect(image)``
BOARDS: dict[str, type] = {}


def register_board(name: str) -> Callable[[type], type]:
    def decorate(cls: type) -> type:
        BOARDS[name] = cls
        return cls

    return decorate


@dataclass(frozen=True)
class Detection:
    """The board as seen in one image."""

    pixels: np.ndarray  # (N, 2) px
    points: np.ndarray  # (N, 3) mm, board frame
    ids: np.ndarray  # (N,) corner ids
    image_size: tuple[int, int]  # (width, height)


def _grey_uint8(image: np.ndarray) -> np.ndarray:
    import cv2

    if image.ndim == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    if image.dtype != np.uint8:
        image = np.asarray(image, np.float32)
        lo, hi = float(image.min()), float(image.max())
        image = np.clip((image - lo) / max(hi - lo, 1e-12) * 255, 0, 255).astype(np.uint8)
    return image


@register_board("chessboard")
@dataclass(frozen=True)
class Chessboard:
    """A checkerboard with ``inner_corners`` (columns, rows) as OpenCV counts them, squares in mm."""

    inner_corners: tuple[int, int] = (9, 6)
    square_mm: float = 30.0

    def points(self) -> np.ndarray:
        columns, rows = self.inner_corners
        yy, xx = np.mgrid[0:rows, 0:columns]
        return np.stack([xx.ravel(), yy.ravel(), np.zeros(columns * rows)], axis=1) * self.square_mm

    def detect(self, image: np.ndarray) -> Detection | None:
        """The classic detector + cornerSubPix, falling back to the sector-based detector.

        The classic one finds the board in every image of OpenCV's stereo set where the sector-based
        one misses two of 13; the fallback catches what the classic one misses.
        """
        import cv2

        grey = _grey_uint8(image)
        size = tuple(self.inner_corners)
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(grey, size, flags=flags)
        if found:
            # the refinement window must stay inside a square: about half the smallest corner spacing
            spacing = np.min(np.linalg.norm(np.diff(corners.reshape(size[1], size[0], 2), axis=1), axis=2))
            half = int(np.clip(spacing * 0.4, 2, 11))
            criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
            corners = cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), criteria)
        else:
            found, corners = cv2.findChessboardCornersSB(grey, size, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
            if not found:
                return None
        pixels = corners.reshape(-1, 2).astype(np.float64)
        return Detection(pixels, self.points(), np.arange(len(pixels)), (grey.shape[1], grey.shape[0]))

    def describe(self) -> dict:
        return {"type": "chessboard", "inner_corners": list(self.inner_corners), "square_mm": self.square_mm}


@register_board("charuco")
@dataclass(frozen=True)
class CharucoBoard:
    """A ChArUco board: ``squares`` (columns, rows), square and marker sizes in mm, ArUco dictionary name.

    ``legacy`` selects the pre-4.6 layout of boards with an even number of rows (OpenCV changed it).
    """

    squares: tuple[int, int] = (5, 7)
    square_mm: float = 40.0
    marker_mm: float = 20.0
    dictionary: str = "DICT_6X6_250"
    legacy: bool = False

    def _board(self):
        import cv2

        if not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard(tuple(self.squares), self.square_mm, self.marker_mm, dictionary)
        if self.legacy:
            board.setLegacyPattern(True)
        return board

    def detect(self, image: np.ndarray) -> Detection | None:
        import cv2

        grey = _grey_uint8(image)
        board = self._board()
        detector = cv2.aruco.CharucoDetector(board)
        corners, ids, _, _ = detector.detectBoard(grey)
        if ids is None or len(ids) < 4:
            return None
        ids = ids.ravel().astype(np.int64)
        all_points = np.asarray(board.getChessboardCorners(), np.float64).reshape(-1, 3)
        return Detection(corners.reshape(-1, 2).astype(np.float64), all_points[ids], ids,
                         (grey.shape[1], grey.shape[0]))

    def describe(self) -> dict:
        return {"type": "charuco", "squares": list(self.squares), "square_mm": self.square_mm,
                "marker_mm": self.marker_mm, "dictionary": self.dictionary, "legacy": self.legacy}
