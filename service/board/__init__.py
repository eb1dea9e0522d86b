"""ChArUco boards: the printable board, and camera poses of photos with the board in view.

`BoardSpec` is the manifest's `board` (squares, square and marker lengths in the
manifest's units, ArUco dictionary); `render_board` draws it for printing; `board_pose`
finds a photo's pose from the board's corners (`cv2.aruco.CharucoDetector` + PnP, then
Levenberg-Marquardt).  Poses are of the board frame: origin at the board's centre, x along
its columns, y towards its top edge (the first row), z up out of the printed side.
"""

from .poses import BoardView, board_pose
from .spec import DICTIONARIES, BoardSpec, render_board

__all__ = ["DICTIONARIES", "BoardSpec", "BoardView", "board_pose", "render_board"]
