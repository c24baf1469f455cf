"""Fault-injecting transports that wrap a real one (sync or async alike)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import httpx

Select = Callable[[httpx.Request], bool]


def is_ingest(request: httpx.Request) -> bool:
    return request.method == "POST" and request.url.path.endswith("/frames")


class DropAnswers(httpx.BaseTransport, httpx.AsyncBaseTransport):
    """Forwards every request, but throws away the answer of the ``nth`` (1-based) ones that
    ``select`` picks and raises ``httpx.ReadError``: the service did the work, the client never
    hears of it, which is the lost-response case of an upload."""

    def __init__(self, inner: Any, *, select: Select, nth: set[int]) -> None:
        self.inner, self.select, self.nth = inner, select, nth
        self.seen = 0

    def _should_drop(self, request: httpx.Request) -> bool:
        if not self.select(request):
            return False
        self.seen += 1
        return self.seen in self.nth

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        drop = self._should_drop(request)
        response = self.inner.handle_request(request)
        if drop:
            response.read()
            response.close()
            raise httpx.ReadError("injected: connection reset before the answer arrived", request=request)
        return response

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        drop = self._should_drop(request)
        response = await self.inner.handle_async_request(request)
        if drop:
            await response.aread()
            await response.aclose()
            raise httpx.ReadError("injected: connection reset before the answer arrived", request=request)
        return response

    def close(self) -> None:
        self.inner.close()

    async def aclose(self) -> None:
        await self.inner.aclose()


class RefuseFirst(httpx.BaseTransport, httpx.AsyncBaseTransport):
    """Raises ``httpx.ConnectError`` for the first ``count`` requests without sending them."""

    def __init__(self, inner: Any, *, count: int) -> None:
        self.inner, self.count = inner, count
        self.refused = 0

    def _refuse(self, request: httpx.Request) -> None:
        if self.refused < self.count:
            self.refused += 1
            raise httpx.ConnectError("injected: connection refused", request=request)

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        self._refuse(request)
        return self.inner.handle_request(request)

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        self._refuse(request)
        return await self.inner.handle_async_request(request)

    def close(self) -> None:
        self.inner.close()

    async def aclose(self) -> None:
        await self.inner.aclose()
