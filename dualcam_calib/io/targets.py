"""Calibration-target specifications and their OpenCV boards.

A target spec is a small frozen dataclass read from YAML (inline in ``rig.yaml`` or a file);
unknown keys, missing keys and non-positive sizes are rejected with a :class:`TargetError`.
Board coordinates: origin at the board's top-left outer corner, x along the squares_x
direction, y down the squares_y direction, z = 0 on the printed surface (OpenCV's convention),
all in metres.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import TargetError
from .fileio import load_yaml

ARUCO_DICTIONARIES = tuple(name for name in dir(cv2.aruco) if name.startswith("DICT_"))
MAX_SQUARES = 200


class _SquareGrid:
    """The geometry both boards share: ``squares_x`` by ``squares_y`` squares of a side."""

    squares_x: int
    squares_y: int
    square_size_m: float

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_size_m, self.squares_y * self.square_size_m

    @property
    def inner_corners(self) -> tuple[int, int]:
        return self.squares_x - 1, self.squares_y - 1


@dataclass(frozen=True)
class CharucoSpec(_SquareGrid):
    """A ChArUco board: ``squares_x`` by ``squares_y`` squares, markers in the white ones."""

    squares_x: int
    squares_y: int
    square_size_m: float
    marker_size_m: float
    dictionary: str = "DICT_5X5_250"
    type: str = "charuco"
    flat: bool = False  # the board is known flat: its shape is not estimated (calib.board_shape)

    def board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_size_m, self.marker_size_m, dictionary
        )

    def corner_points_m(self) -> np.ndarray:
        """Inner chessboard corners in board coordinates, (N, 3) float64, index = ChArUco id."""
        return np.asarray(self.board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)


@dataclass(frozen=True)
class ChessboardSpec(_SquareGrid):
    """A plain chessboard with ``squares_x`` by ``squares_y`` squares."""

    squares_x: int
    squares_y: int
    square_size_m: float
    type: str = "chessboard"
    flat: bool = False  # the board is known flat: its shape is not estimated (calib.board_shape)

    def corner_points_m(self) -> np.ndarray:
        """Inner corners row by row (OpenCV's order), (N, 3) float64."""
        nx, ny = self.inner_corners
        jj, ii = np.mgrid[0:ny, 0:nx]
        pts = np.stack([(ii + 1) * self.square_size_m, (jj + 1) * self.square_size_m], -1)
        return np.concatenate([pts.reshape(-1, 2), np.zeros((nx * ny, 1))], axis=1)


TargetSpec = CharucoSpec | ChessboardSpec
_SPEC_TYPES: dict[str, type] = {"charuco": CharucoSpec, "chessboard": ChessboardSpec}


def _finite(value: float) -> bool:
    try:
        return math.isfinite(float(value))
    except OverflowError:  # an integer beyond float range
        return False


def _dictionary_size(name: str) -> int:
    """Number of markers in the predefined ArUco dictionary ``name``."""
    return int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0])


#: the sizes a target's squares and markers may have (metres)
MIN_SIZE_M, MAX_SIZE_M = 1e-7, 1e4


def target_from_dict(data: Any, source: str | Path | None = None) -> TargetSpec:
    """Build a target spec from parsed YAML, rejecting unknown keys and bad values."""
    if not isinstance(data, dict):
        raise TargetError("target spec must be a mapping", source)
    kind = data.get("type")
    if not isinstance(kind, str) or kind not in _SPEC_TYPES:
        raise TargetError(
            f"target type must be one of {sorted(_SPEC_TYPES)}, got {kind!r}", source
        )
    cls = _SPEC_TYPES[kind]
    allowed = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise TargetError(
            f"unknown key(s) {unknown} in {kind} target (allowed: {sorted(allowed)})", source
        )
    missing = sorted(
        name for name, f in allowed.items()
        if name not in data and f.default is MISSING
    )
    if missing:
        raise TargetError(f"missing key(s) {missing} in {kind} target", source)
    values: dict[str, Any] = {}
    for name, value in data.items():
        if name in ("squares_x", "squares_y"):
            # more than a few hundred squares a side is no printable board, and would make
            # arrays of corners (and OpenCV boards) of any size
            if isinstance(value, bool) or not isinstance(value, int) or not 2 <= value <= MAX_SQUARES:
                raise TargetError(f"{name} must be an integer from 2 to {MAX_SQUARES}, got {value!r}",
                                  source)
        elif name.endswith("_m"):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                _finite(value) and value > 0
            ):
                raise TargetError(f"{name} must be a positive number of metres, got {value!r}",
                                  source)
            # beyond these no computation holds (OpenCV's float32 corners overflow or vanish);
            # sizes in other units within them are calibrated and fail the verdict's
            # plausibility checks, with the files written (what a user can then inspect)
            if not MIN_SIZE_M <= value <= MAX_SIZE_M:
                raise TargetError(f"{name} must be from {MIN_SIZE_M:g} to {MAX_SIZE_M:g} m, got "
                                  f"{value!r}", source)
            value = float(value)
        elif name == "dictionary" and value not in ARUCO_DICTIONARIES:
            raise TargetError(f"unknown ArUco dictionary {value!r}", source)
        elif name == "flat" and not isinstance(value, bool):
            raise TargetError(f"flat must be true or false, got {value!r}", source)
        values[name] = value
    spec = cls(**values)
    if isinstance(spec, CharucoSpec):
        # compared as OpenCV stores them (float32), which would refuse the board itself
        if np.float32(spec.marker_size_m) >= np.float32(spec.square_size_m):
            raise TargetError(
                f"marker_size_m ({spec.marker_size_m}) must be smaller than square_size_m "
                f"({spec.square_size_m})", source
            )
        n_markers = (spec.squares_x * spec.squares_y) // 2
        # the dictionary's own count: names do not say it (DICT_APRILTAG_36h11 has 587)
        dict_size = _dictionary_size(spec.dictionary)
        if n_markers > dict_size:
            raise TargetError(
                f"{n_markers} markers needed but {spec.dictionary} has only {dict_size}", source
            )
    return spec


def load_target(path: str | Path) -> TargetSpec:
    """Read a target spec YAML file."""
    return target_from_dict(load_yaml(path, TargetError), path)


def target_to_dict(spec: TargetSpec) -> dict[str, Any]:
    """Plain-data form of a spec (the inverse of :func:`target_from_dict`); ``flat`` only when
    true (files written before it existed stay as they were)."""
    data = {f.name: getattr(spec, f.name) for f in fields(spec)}
    if not data["flat"]:
        del data["flat"]
    return {"type": data.pop("type"), **data}
