"""GET /boards/{spec}.png: a printable ChArUco board for uploads with `board` in the manifest."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Path, Query, Request, Response
from pydantic import ValidationError

from ..board import BoardSpec, render_board
from ..board.spec import SPEC_PATTERN
from ..overlay import encode_png
from .deps import require_api_key, svc_of
from .openapi_doc import errors
from .problems import ApiProblem, pydantic_errors

router = APIRouter(dependencies=[Depends(require_api_key)], tags=["boards"])
MAX_PIXELS = 20_000_000  # an A3 sheet at 300 dpi is 17.4 million
MM_PER_INCH = 25.4


def _png(spec: BoardSpec, px: int) -> bytes:
    import cv2

    return encode_png(cv2.cvtColor(render_board(spec, px, px), cv2.COLOR_GRAY2RGB))


@router.get(
    "/boards/{spec}.png", summary="A printable ChArUco board", response_class=Response,
    description="The board `{squares_x}x{squares_y}-{square}-{marker}-{dictionary}` (e.g. "
                "`7x5-30-22-DICT_5X5_100`) with a white margin of one square. With `square` "
                "and `marker` in millimetres, printed at `dpi` (no scaling) the squares have "
                "the stated size: measure one after printing and put the measured lengths in "
                "the manifest's `board` (units mm).",
    responses={200: {"content": {"image/png": {"schema": {"type": "string",
                                                          "format": "binary"}}},
                     "description": "the board, greyscale PNG"},
               **errors(401, 422, 503)})
async def board_png(request: Request,
                    spec: str = Path(max_length=64, pattern=SPEC_PATTERN,
                                     examples=["7x5-30-22-DICT_5X5_100"]),
                    dpi: int = Query(300, ge=50, le=1200, description="print resolution")
                    ) -> Response:
    try:
        board = BoardSpec.parse(spec)
    except ValidationError as exc:
        errs = [("path.spec", m) for _, m in pydantic_errors(exc, "")]
        raise ApiProblem(422, f"invalid board {spec!r}", errs) from exc
    except ValueError as exc:
        raise ApiProblem(422, f"invalid board {spec!r}: {exc}", [("path.spec", str(exc))]
                         ) from exc
    px = max(8, round(board.square / MM_PER_INCH * dpi))
    pixels = (board.squares_x + 2) * (board.squares_y + 2) * px * px
    if pixels > MAX_PIXELS:
        raise ApiProblem(422, f"the board would be {pixels} pixels at {dpi} dpi; at most "
                         f"{MAX_PIXELS}", [("query.dpi", "too large for this board")])
    png = await svc_of(request).queue.run(_png, board, px)
    return Response(png, media_type="image/png",
                    headers={"Content-Disposition": f'inline; filename="board-{spec}.png"'})
