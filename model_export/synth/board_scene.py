"""Renders of an object standing on a printed ChArUco board over real photos (board captures).

`board_captures` places a textured asset mesh (HOPE) at the centre of a board lying in the
board frame's z = 0 plane (`service.board`: origin at the board's centre, z up), and
renders it from upright cameras on a ring above the board, over BSDS500 photos.  Every
capture keeps its true board -> camera pose, so the board path of onboarding can be
measured against the truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service.board import BoardSpec, render_board
from service.geometry import look_at_pose, make_pose

from .augment import composite
from .mesh import Mesh
from .objects import load_mesh_object
from .photos import BACKGROUND_DIR, PhotoBank
from .render import Instance, Lights, render


@dataclass(frozen=True)
class BoardCapture:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    K: np.ndarray  # (3, 3)
    pose: np.ndarray  # 3x4 board frame -> camera, the board's units
    object_box: tuple[np.ndarray, np.ndarray]  # (lowest, highest) corner, board frame


def board_mesh(spec: BoardSpec, px_per_square: int = 64) -> Mesh:
    """The printed sheet: the board with a one-square white margin, as a textured quad."""
    margin = px_per_square
    tex = cv2.cvtColor(render_board(spec, px_per_square, margin), cv2.COLOR_GRAY2RGB)
    w, h = spec.size
    hw, hh = w / 2 + spec.square, h / 2 + spec.square
    v = np.array([[-hw, -hh, 0], [hw, -hh, 0], [hw, hh, 0], [-hw, hh, 0]], float)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)  # v = 0: the bottom row
    return Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]), np.tile([0, 0, 1], (4, 1)), uv,
                texture=tex, name="board")


def board_captures(spec: BoardSpec, n_views: int, *, size: tuple[int, int] = (640, 480),
                   focal: float = 600.0, object_id: str | None = "hope:obj_000001",
                   object_size: float | None = None, distance: float | None = None,
                   seed: int = 0) -> list[BoardCapture]:
    """`n_views` renders of the board (and the object on it, unless `object_id` is None)
    from cameras at 35-60 degrees elevation all round, `distance` from the board's centre
    (default: 2.2 board widths), over photos chosen by `seed`."""
    rng = np.random.default_rng(seed)
    w, h = size
    K = np.array([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]])
    distance = distance or 2.2 * max(spec.size)
    instances = [Instance(board_mesh(spec), np.eye(3, 4))]
    box = (np.zeros(3), np.zeros(3))
    if object_id is not None:
        obj = load_mesh_object(object_id).mesh
        scale = (object_size or 0.35 * min(spec.size)) / 2  # the mesh spans the unit sphere
        lift = -scale * float(obj.vertices[:, 2].min())  # stand it on the board
        place = make_pose(np.eye(3), [0.0, 0.0, lift])
        instances.append(Instance(obj, place, scale))
        pts = scale * obj.vertices + place[:, 3]
        box = (pts.min(0), pts.max(0))
    photos = PhotoBank(list(BACKGROUND_DIR.glob("*.jpg")))
    out = []
    for i, az in enumerate(np.linspace(0, 2 * np.pi, n_views, endpoint=False)):
        el = np.radians(rng.uniform(35, 60))
        az = az + rng.uniform(-0.2, 0.2)
        eye = distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        target = rng.uniform(-0.05, 0.05, 3) * [spec.size[0], spec.size[1], 0]
        pose = look_at_pose(eye, target, (0, 0, 1))
        scene = [Instance(inst.mesh, _compose(pose, inst.pose), inst.scale)
                 for inst in instances]
        r = render(K, size, scene, Lights())
        bg = cv2.resize(photos.get(int(rng.integers(len(photos)))), size,
                        interpolation=cv2.INTER_AREA)
        out.append(BoardCapture(composite(r.rgb, r.ids, bg), K, pose, box))
        del i
    return out


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return make_pose(a[:, :3] @ b[:, :3], a[:, :3] @ b[:, 3] + a[:, 3])
