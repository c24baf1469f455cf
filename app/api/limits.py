"""A request-body size limit, enforced before anything parses the body.

Pure ASGI: a declared ``Content-Length`` over the limit is refused at once; a body without one
(chunked) is counted as it streams and cut off the moment it passes the limit.
"""

from __future__ import annotations

import json
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send


class _BodyTooLargeError(Exception):
    pass


class BodySizeLimit:
    def __init__(self, app: ASGIApp, *, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                too_big = int(declared) > self.max_bytes
            except ValueError:
                await self._reply(send, 400, "Content-Length is not a number")
                return
            if too_big:
                await self._reply(
                    send, 413, f"request body of {int(declared)} bytes is over the {self.max_bytes} allowed"
                )
                return
        seen = 0
        started = False
        overflow = False

        async def counting_receive() -> Message:
            nonlocal seen, overflow
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    overflow = True
                    raise _BodyTooLargeError
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if overflow:
                # a body parser (multipart) may catch the overflow and answer 400 "error parsing
                # the body": the client sent too much, and is told so, whatever the app said
                if message["type"] == "http.response.start" and not started:
                    started = True
                    await self._reply(send, 413, f"request body is over the {self.max_bytes} bytes allowed")
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except _BodyTooLargeError:
            if not started:
                await self._reply(send, 413, f"request body is over the {self.max_bytes} bytes allowed")

    @staticmethod
    async def _reply(send: Send, status: int, detail: str) -> None:
        body = json.dumps({"detail": detail, "code": "payload_too_large" if status == 413 else "bad_request"}).encode()
        headers: list[Any] = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})
