"""A photo's pose from the ChArUco board in it.

`cv2.aruco.CharucoDetector` finds the markers and interpolates the chessboard corners
(sub-pixel); PnP on the corners (IPPE, the planar solution), corners that reproject worse
than `max_px` (and 3x the median) dropped, then `cv2.solvePnPRefineLM` on the rest.  With
the intrinsics fixed and the board's geometry known exactly, the joint least-squares
problem over all views separates into one such problem per view, so this per-view
refinement is the joint one.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import make_pose
from .spec import BoardSpec

MIN_CORNERS = 6


@dataclass(frozen=True)
class BoardView:
    pose: np.ndarray  # 3x4 board frame -> camera (units of the board)
    corners: int  # chessboard corners used
    rms_px: float  # their reprojection error after refinement


def to_board_frame(spec: BoardSpec) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) with x_board = A x_cv + b: OpenCV's board frame (origin at the first corner,
    y down the rows, z into the board) to the service's (centre, y up, z out)."""
    w, h = spec.size
    return np.diag([1.0, -1.0, -1.0]), np.array([-w / 2, h / 2, 0.0])


def board_pose(image: np.ndarray, K: np.ndarray, spec: BoardSpec, *, max_px: float = 2.0,
               detector: cv2.aruco.CharucoDetector | None = None) -> BoardView | None:
    """The pose of the board frame in an RGB photo, or None when fewer than MIN_CORNERS
    corners are found."""
    board = spec.cv_board()
    detector = detector or cv2.aruco.CharucoDetector(board)
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    corners, ids, _, _ = detector.detectBoard(grey)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    obj = board.getChessboardCorners()[ids.ravel()].astype(np.float64)
    uv = corners.reshape(-1, 2).astype(np.float64)
    K = np.asarray(K, float)
    ok, rvec, tvec = cv2.solvePnP(obj, uv, K, None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    err = _errors(obj, uv, K, rvec, tvec)
    keep = err <= max(max_px, 3.0 * float(np.median(err)))
    if keep.sum() < MIN_CORNERS:
        return None
    obj, uv = obj[keep], uv[keep]
    rvec, tvec = cv2.solvePnPRefineLM(obj, uv, K, None, rvec, tvec)
    rms = float(np.sqrt(np.mean(_errors(obj, uv, K, rvec, tvec) ** 2)))
    R = cv2.Rodrigues(rvec)[0]
    A, b = to_board_frame(spec)
    # x_cam = R x_cv + t with x_cv = A (x_board - b) (A is its own inverse)
    return BoardView(make_pose(R @ A, tvec.ravel() - R @ A @ b), int(keep.sum()), rms)


def _errors(obj, uv, K, rvec, tvec) -> np.ndarray:
    proj = cv2.projectPoints(obj, rvec, tvec, K, None)[0].reshape(-1, 2)
    return np.linalg.norm(proj - uv, axis=1)
