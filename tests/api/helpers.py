"""Shared checks for the API tests."""

from __future__ import annotations

import io
import json
import zipfile

import cv2
import httpx
import numpy as np

from service.api.problems import Problem
from service.api.schemas import PoseResult
from service.geometry import is_rotation, quat_to_matrix


def assert_problem(r: httpx.Response, status: int, field: str | None = None) -> dict:
    """A problem+json reply with `status`, naming `field` (prefix match) when given."""
    assert r.status_code == status, f"{r.status_code} != {status}: {r.text[:600]}"
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    assert "Traceback" not in r.text
    body = r.json()
    Problem.model_validate(body)
    assert body["status"] == status
    assert body["type"].startswith("urn:cas6d:problem:")
    assert body["title"] and body["detail"]
    assert body["errors"], body
    if field is not None:
        fields = [e["field"] for e in body["errors"]]
        assert any(f.startswith(field) for f in fields), (field, fields)
    return body


def check_pose_result(body: dict) -> PoseResult:
    """Schema + internal consistency of a pose reply."""
    res = PoseResult.model_validate(body)
    assert set(body) >= {"found", "score", "pose", "units", "box", "candidates", "timing_ms"}
    assert res.found == (res.pose is not None)
    if res.pose is not None:
        R = np.asarray(res.pose.R)
        t = np.asarray(res.pose.t)
        M = np.asarray(res.pose.matrix)
        assert R.shape == (3, 3) and t.shape == (3,) and M.shape == (4, 4)
        assert is_rotation(R, tol=1e-6)
        assert np.allclose(M[:3, :3], R) and np.allclose(M[:3, 3], t)
        assert np.allclose(M[3], [0, 0, 0, 1])
        q = np.asarray(res.pose.quaternion_wxyz)
        assert abs(np.linalg.norm(q) - 1) < 1e-9 and q[0] >= 0
        assert np.allclose(quat_to_matrix(q), R, atol=1e-9)
    if res.box is not None:
        assert len(res.box) == 4
    for c in res.candidates:
        assert is_rotation(np.asarray(c.pose.R), tol=1e-6)
    assert all(v >= 0 for v in res.timing_ms.values())
    return res


def pose_parts(image: bytes, K, options: dict | None = None, name: str = "query.jpg",
               mime: str = "image/jpeg"):
    data = {"camera": json.dumps({"K": np.asarray(K).tolist()})}
    if options is not None:
        data["options"] = json.dumps(options)
    return data, {"image": (name, image, mime)}


def png_bytes(img_rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def zip_folder(manifest: dict, images: dict[str, bytes], folder: str = "ape") -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        prefix = f"{folder}/" if folder else ""
        zf.writestr(prefix + "manifest.json", json.dumps(manifest))
        for n, b in images.items():
            zf.writestr(prefix + n, b)
    return buf.getvalue()


def raw_multipart(parts: list[tuple[str, bytes | str, str | None]], boundary: str = "xYzZy"):
    """(content, headers) of a multipart body; parts are (name, value, filename or None)."""
    out = b""
    for name, value, filename in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        value = value.encode() if isinstance(value, str) else value
        out += f"--{boundary}\r\nContent-Disposition: {disp}\r\n\r\n".encode() + value + b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    return out, {"content-type": f"multipart/form-data; boundary={boundary}"}
