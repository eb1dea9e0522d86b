"""ASGI middleware: request body limit (413)."""

from __future__ import annotations

from .problems import BodyTooLarge, FieldError, problem_response


class BodyLimitMiddleware:
    """Rejects bodies over `max_bytes`: at once from Content-Length, else while streaming."""

    def __init__(self, app, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = None
        for k, v in scope.get("headers", ()):
            if k == b"content-length":
                declared = v
                break
        if declared is not None:
            try:
                n = int(declared)
                if n < 0:
                    raise ValueError
            except ValueError:
                msg = "Content-Length is not a non-negative integer"
                resp = problem_response(400, msg, [FieldError(field="header.Content-Length",
                                                              message=msg)],
                                        instance=scope.get("path"))
                return await resp(scope, receive, send)
            if n > self.max_bytes:
                msg = f"request body of {n} bytes is larger than the limit of {self.max_bytes}"
                resp = problem_response(413, msg, [FieldError(field="body", message=msg)],
                                        instance=scope.get("path"),
                                        headers={"Connection": "close"})
                return await resp(scope, receive, send)

        received = 0
        limit = self.max_bytes

        async def limited_receive():
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return message

        await self.app(scope, limited_receive, send)
