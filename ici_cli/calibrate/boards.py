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
    # how the found corners are placed: "subpix" (cornerSubPix) or "sector" (the sector-based detector's fit,
    # see detect); the line-scan calibration takes "sector", the rig calibrations "subpix" (docs/calibration.md)
    corner_fit: str = "subpix"

    def points(self) -> np.ndarray:
        columns, rows = self.inner_corners
        yy, xx = np.mgrid[0:rows, 0:columns]
        return np.stack([xx.ravel(), yy.ravel(), np.zeros(columns * rows)], axis=1) * self.square_mm

    def detect(self, image: np.ndarray) -> Detection | None:
        """The corners of the board: found by the classic detector, placed by cornerSubPix or, with
        ``corner_fit="sector"``, by the sector-based detector (Duda and Frese 2018), whose corner fit is closer to
        the truth on rendered boards (0.013 px RMS against 0.072 px for cornerSubPix on the line-scan sample's
        64 px squares, 0.066 against 0.096 px on the orthogonal rig's 13–26 px squares; cornerSubPix is biased
        by the pixel grid along the squares' edges, which alone put the transport direction 0.017° off with
        the true intrinsics).

        The sector-based detector runs on the board's bounding box only (it costs 0.35 s on a whole 1280×1024
        image) and its corners are matched one by one to the classic ones, so the order is the classic
        detector's in every image. Where it fails there, the classic corners are refined by cornerSubPix;
        where the classic detector finds nothing, the sector-based one searches the whole image (it misses two
        of the 13 views of OpenCV's stereo set the classic one finds, and finds some the classic one misses).
        """
        import cv2

        grey = _grey_uint8(image)
        size = tuple(self.inner_corners)
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(grey, size, flags=flags)
        if not found:
            found, corners = cv2.findChessboardCornersSB(grey, size,
                                                         flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
            if not found:
                return None
        else:
            classic = corners.reshape(-1, 2)
            spacing = float(np.min(np.linalg.norm(np.diff(classic.reshape(size[1], size[0], 2), axis=1), axis=2)))
            placed = self._sector_based(grey, classic, spacing) if self.corner_fit == "sector" else None
            if placed is not None:
                corners = placed
            else:
                # the refinement window must stay inside a square: about half the smallest corner spacing
                half = int(np.clip(spacing * 0.4, 2, 11))
                criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
                corners = cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), criteria)
        pixels = corners.reshape(-1, 2).astype(np.float64)
        return Detection(pixels, self.points(), np.arange(len(pixels)), (grey.shape[1], grey.shape[0]))

    def _sector_based(self, grey: np.ndarray, classic: np.ndarray, spacing: float) -> np.ndarray | None:
        """The sector-based corners in the classic ones' order (N, 1, 2) float32, or None where it does not find
        the board around them or a corner has no partner within a quarter of the corner spacing."""
        import cv2

        margin = 2.0 * spacing  # the board's outer squares and its white border
        x0, y0 = np.maximum(np.floor(classic.min(axis=0) - margin), 0).astype(int)
        x1, y1 = np.minimum(np.ceil(classic.max(axis=0) + margin), [grey.shape[1], grey.shape[0]]).astype(int)
        found, sector = cv2.findChessboardCornersSB(np.ascontiguousarray(grey[y0:y1, x0:x1]), tuple(self.inner_corners),
                                                    flags=cv2.CALIB_CB_ACCURACY)
        if not found:
            return None
        sector = sector.reshape(-1, 2).astype(np.float64) + [x0, y0]
        distance = np.linalg.norm(classic[:, None, :] - sector[None, :, :], axis=2)
        partner = distance.argmin(axis=1)
        if len(set(partner.tolist())) != len(partner) or distance.min(axis=1).max() > 0.25 * spacing:
            return None
        return sector[partner].reshape(-1, 1, 2).astype(np.float32)

    def describe(self) -> dict:
        return {"type": "chessboard", "inner_corners": list(self.inner_corners), "square_mm": self.square_mm,
                "corner_fit": self.corner_fit}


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
