"""Request parsing and input checks: multipart parts, JSON parts, images, archives, intrinsics."""

from __future__ import annotations

import io
import json
import struct
import zipfile
from pathlib import PurePosixPath

import numpy as np
from fastapi import Request
from starlette.datastructures import FormData, UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..support import decode_image
from .problems import ApiProblem, BodyTooLarge

MiB = 1024 * 1024
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"IEND\xaeB`\x82"
JPEG_MAGIC = b"\xff\xd8\xff"


# ----------------------------------------------------------------------------------- multipart
def require_multipart(request: Request) -> None:
    ctype = request.headers.get("content-type", "")
    if ctype.split(";")[0].strip().lower() != "multipart/form-data":
        shown = ctype.split(";")[0].strip() or "none"
        raise ApiProblem(415, f"expected multipart/form-data, got {shown}",
                         [("header.Content-Type", f"{shown} is not multipart/form-data")])


async def read_form(request: Request, *, max_files: int, max_fields: int = 16) -> FormData:
    try:
        return await request.form(max_files=max_files, max_fields=max_fields,
                                  max_part_size=16 * MiB)
    except (BodyTooLarge, ApiProblem):
        raise
    except StarletteHTTPException as exc:
        raise ApiProblem(400, f"malformed multipart body: {exc.detail}",
                         [("body", str(exc.detail))]) from exc
    except Exception as exc:  # python-multipart edge cases
        raise ApiProblem(400, "malformed multipart body", [("body", str(exc) or "invalid")]
                         ) from exc


def check_part_names(form: FormData, allowed: set[str]) -> None:
    unknown = sorted({k for k in form if k not in allowed})
    if unknown:
        raise ApiProblem(400, f"unexpected parts {unknown}; allowed: {sorted(allowed)}",
                         [(k, "unexpected part") for k in unknown])


def single(form: FormData, name: str, *, required: bool):
    values = form.getlist(name)
    if len(values) > 1:
        raise ApiProblem(400, f"part {name!r} given {len(values)} times", [(name, "duplicated")])
    if not values:
        if required:
            raise ApiProblem(400, f"missing part {name!r}", [(name, "required part missing")])
        return None
    return values[0]


async def part_bytes(value) -> bytes:
    if isinstance(value, UploadFile):
        return await value.read()
    return value.encode("utf-8") if isinstance(value, str) else bytes(value)


async def json_part(value, name: str):
    raw = await part_bytes(value)
    try:
        return json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise ApiProblem(400, f"part {name!r} is not valid JSON: {exc}",
                         [(name, f"invalid JSON: {exc}")]) from exc


def file_part(value, name: str) -> UploadFile:
    if not isinstance(value, UploadFile):
        raise ApiProblem(400, f"part {name!r} must be a file part (with a filename)",
                         [(name, "not a file part")])
    return value


# ----------------------------------------------------------------------------------- images
class InputError(ValueError):
    """A problem with one input; `field` names it in the problem document."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field
        self.message = message


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i = 2
    n = len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (seg_len,) = struct.unpack(">H", data[i + 2:i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return int(w), int(h)
        if marker == 0xDA:  # start of scan before any frame header
            return None
        i += 2 + seg_len
    return None


def image_header(data: bytes, field: str) -> tuple[str, int, int]:
    """(format, width, height) from the header, without decoding; rejects truncated files."""
    if not data:
        raise InputError(field, "empty file")
    if data.startswith(PNG_MAGIC):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise InputError(field, "truncated or corrupt PNG header")
        w, h = struct.unpack(">II", data[16:24])
        if data.rfind(PNG_IEND) < 0:
            raise InputError(field, "truncated PNG (no IEND chunk)")
        return "png", int(w), int(h)
    if data.startswith(JPEG_MAGIC):
        size = _jpeg_size(data)
        if size is None:
            raise InputError(field, "truncated or corrupt JPEG header (no frame header)")
        sos = data.find(b"\xff\xda")
        if sos < 0 or data.rfind(b"\xff\xd9") < sos:
            raise InputError(field, "truncated JPEG (no end-of-image marker after the scan)")
        return "jpeg", size[0], size[1]
    raise InputError(field, "not a PNG or JPEG image")


def decode_checked(data: bytes, field: str, max_pixels: int) -> np.ndarray:
    """Encoded PNG/JPEG -> RGB uint8, with the pixel limit checked before decoding."""
    _, w, h = image_header(data, field)
    if w <= 0 or h <= 0:
        raise InputError(field, f"image has zero size ({w}x{h})")
    if w * h > max_pixels:
        raise InputError(field, f"image is {w}x{h} = {w * h} pixels; the limit is {max_pixels}")
    try:
        img = decode_image(data)
    except ValueError as exc:
        raise InputError(field, "image is not decodable") from exc
    if img.shape[0] != h or img.shape[1] != w:
        raise InputError(field, "image is corrupt (decoded size differs from its header)")
    return img


def check_principal_point(K, width: int, height: int, tol: float, field: str) -> None:
    """Sane-K rule: the principal point lies inside the image and within `tol` of the
    image size from its centre (catches K of another resolution, or swapped cx/cy)."""
    K = np.asarray(K, float)
    cx, cy = float(K[0, 2]), float(K[1, 2])
    inside = 0.0 < cx < width and 0.0 < cy < height
    near = abs(cx - width / 2) <= tol * width and abs(cy - height / 2) <= tol * height
    if not (inside and near):
        raise InputError(field, (
            f"principal point (cx, cy) = ({cx:g}, {cy:g}) does not fit a {width}x{height} image:"
            f" expected inside the image and within {tol:g} x size of its centre"
            f" ({width / 2:g}, {height / 2:g}); is K for this image's resolution?"))


# ----------------------------------------------------------------------------------- archives
def read_archive(data: bytes, max_total: int) -> tuple[object, dict[str, bytes]]:
    """A zip of a support-set folder -> (manifest JSON, {image name: bytes}).

    `manifest.json` may sit at the root or inside one folder; images are looked up next to it.
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = [i for i in zf.infolist() if not i.is_dir()]
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, OSError) as exc:
        raise ApiProblem(422, "archive is not a readable zip file",
                         [("archive", f"not a zip archive: {exc}")]) from exc
    manifests = [i for i in infos if PurePosixPath(i.filename).name == "manifest.json"
                 and not i.filename.startswith("__MACOSX/")]
    if not manifests:
        raise ApiProblem(422, "archive has no manifest.json",
                         [("archive", "no manifest.json in the archive")])
    depth = min(len(PurePosixPath(i.filename).parts) for i in manifests)
    top = [i for i in manifests if len(PurePosixPath(i.filename).parts) == depth]
    if len(top) > 1:
        raise ApiProblem(422, "archive has several manifest.json files at the same level",
                         [("archive", f"ambiguous manifests: {[i.filename for i in top]}")])
    base = PurePosixPath(top[0].filename).parent
    budget = [max_total]

    def read(info: zipfile.ZipInfo, field: str) -> bytes:
        if info.file_size > budget[0]:
            raise BodyTooLarge(max_total)
        try:
            with zf.open(info) as f:
                out = f.read(budget[0] + 1)
        except (zipfile.BadZipFile, RuntimeError, OSError, EOFError, ValueError) as exc:
            raise ApiProblem(422, f"cannot read {info.filename} from the archive",
                             [(field, f"unreadable archive member: {exc}")]) from exc
        except Exception as exc:  # zlib.error and friends
            raise ApiProblem(422, f"cannot read {info.filename} from the archive",
                             [(field, f"unreadable archive member: {exc}")]) from exc
        if len(out) > budget[0]:
            raise BodyTooLarge(max_total)
        budget[0] -= len(out)
        return out

    raw = read(top[0], "archive.manifest.json")
    try:
        manifest = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise ApiProblem(422, "manifest.json in the archive is not valid JSON",
                         [("archive.manifest.json", f"invalid JSON: {exc}")]) from exc
    by_name = {i.filename: i for i in infos}
    images: dict[str, bytes] = {}
    views = manifest.get("views") if isinstance(manifest, dict) else None
    if isinstance(views, list):
        for v in views:
            name = v.get("image") if isinstance(v, dict) else None
            if not isinstance(name, str) or "/" in name or "\\" in name or name in images:
                continue
            key = str(base / name) if str(base) != "." else name
            if key in by_name:
                images[name] = read(by_name[key], f"archive.{name}")
    return manifest, images
