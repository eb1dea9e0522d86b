"""The board's description (the manifest's `board`, and `GET /boards/{spec}.png`)."""

from __future__ import annotations

import re

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

DICTIONARIES = {name: getattr(cv2.aruco, name) for name in dir(cv2.aruco)
                if name.startswith("DICT_") and "APRILTAG" not in name}
SPEC_PATTERN = r"^(\d{1,2})x(\d{1,2})-(\d+(?:\.\d+)?)-(\d+(?:\.\d+)?)-(DICT_[A-Z0-9_]+)$"
_NAME = re.compile(SPEC_PATTERN)


class BoardSpec(BaseModel):
    """A ChArUco board: `squares_x` x `squares_y` squares of side `square`, with ArUco
    markers of side `marker` from `dictionary` in the white squares (lengths in the
    manifest's units, as printed)."""

    model_config = ConfigDict(extra="forbid")
    squares_x: int = Field(ge=3, le=64, description="squares along the board's width")
    squares_y: int = Field(ge=3, le=64, description="squares along the board's height")
    square: float = Field(gt=0, allow_inf_nan=False, description="side of a square, units")
    marker: float = Field(gt=0, allow_inf_nan=False, description="side of a marker, units")
    dictionary: str = Field("DICT_5X5_100", description="OpenCV ArUco dictionary name")

    @model_validator(mode="after")
    def _consistent(self) -> BoardSpec:
        if self.marker >= self.square:
            raise ValueError("board.marker must be smaller than board.square")
        if self.dictionary not in DICTIONARIES:
            raise ValueError(f"board.dictionary {self.dictionary!r} is not one of OpenCV's "
                             f"ArUco dictionaries ({', '.join(sorted(DICTIONARIES)[:4])}, ...)")
        size = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary]).bytesList.shape[0]
        if self.squares_x * self.squares_y // 2 > size:
            raise ValueError(f"a {self.squares_x}x{self.squares_y} board needs "
                             f"{self.squares_x * self.squares_y // 2} markers; "
                             f"{self.dictionary} has {size}")
        return self

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square,
                                      self.marker, d)

    @property
    def size(self) -> tuple[float, float]:
        """(width, height) of the squares' area, units."""
        return self.squares_x * self.square, self.squares_y * self.square

    def name(self) -> str:
        """The path form `{squares_x}x{squares_y}-{square}-{marker}-{dictionary}`."""
        return (f"{self.squares_x}x{self.squares_y}-{self.square:g}-{self.marker:g}-"
                f"{self.dictionary}")

    @staticmethod
    def parse(name: str) -> BoardSpec:
        """The spec of a path form such as `5x7-40-30-DICT_5X5_100`; ValueError when it is not
        one (pydantic's ValidationError, a ValueError, for inconsistent values)."""
        m = _NAME.match(name)
        if m is None:
            raise ValueError("expected {squares_x}x{squares_y}-{square}-{marker}-{dictionary}, "
                             "e.g. 5x7-40-30-DICT_5X5_100")
        sx, sy, sq, mk, d = m.groups()
        return BoardSpec(squares_x=int(sx), squares_y=int(sy), square=float(sq),
                         marker=float(mk), dictionary=d)


def render_board(spec: BoardSpec, px_per_square: int, margin_px: int = 0) -> np.ndarray:
    """The board as a greyscale uint8 image, `px_per_square` pixels per square, with a white
    margin of `margin_px`."""
    w = spec.squares_x * px_per_square + 2 * margin_px
    h = spec.squares_y * px_per_square + 2 * margin_px
    return spec.cv_board().generateImage((w, h), marginSize=margin_px, borderBits=1)
