"""Fixtures of the client tests: the fake service, reached for real.

- ``state`` / ``app``: a fresh in-memory fake (``fake_service``) per test.
- ``live_url``: the fake served by a real uvicorn on a loopback port (one server per run,
  switched to each test's app), which is what the sync client talks to.
- ``make_client``: parametrised over ``sync`` (``MapClient`` over TCP to uvicorn) and
  ``async`` (``AsyncMapClient`` over ``httpx.ASGITransport``, driven through a blocking portal),
  so one test body checks both clients. ``make_client(wrap=...)`` puts a fault-injecting
  transport (``transports``) around the real one.
- no test sees the developer's ``$ATDN_API_KEY`` (autouse); a test that wants one sets it.
"""

from __future__ import annotations

import functools
import inspect
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import anyio.from_thread
import httpx
import pytest
import uvicorn

from clients import AsyncMapClient, MapClient
from tests.clients.factories import png_bytes
from tests.clients.fake_service import FakeState, make_app

# Tiny back-off: tests count attempts, they do not wait for them.
FAST = {"retries": 3, "backoff_s": 0.001, "max_backoff_s": 0.005}


@pytest.fixture(autouse=True)
def _no_api_key_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """The clients read ``$ATDN_API_KEY``; a developer's own key must not reach the tests."""
    monkeypatch.delenv("ATDN_API_KEY", raising=False)


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
def state() -> FakeState:
    return FakeState()


@pytest.fixture
def app(state: FakeState) -> Any:
    return make_app(state)


class _SwitchApp:
    """The ASGI app uvicorn serves: it forwards to the current test's fake."""

    target: Any = None

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        assert self.target is not None, "no fake service installed for this test"
        await self.target(scope, receive, send)


@pytest.fixture(scope="session")
def _uvicorn() -> Iterator[tuple[_SwitchApp, str]]:
    switch = _SwitchApp()
    # port=0: the OS picks a free port. (A pre-bound socket passed as sockets= also works, but
    # its connections stall ~40 ms per request on delayed ACKs.)
    config = uvicorn.Config(switch, host="127.0.0.1", port=0, lifespan="off", log_level="warning", access_log=False)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    yield switch, f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(5)


@pytest.fixture
def live_url(_uvicorn: tuple[_SwitchApp, str], app: Any) -> Iterator[str]:
    switch, url = _uvicorn
    switch.target = app
    yield url
    switch.target = None


@pytest.fixture
def free_port_url() -> str:
    """A loopback URL where nothing listens (connections are refused)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}"


class BlockingAsyncClient:
    """``AsyncMapClient`` with its coroutines run to completion on a portal's event loop."""

    def __init__(self, client: AsyncMapClient, portal: anyio.from_thread.BlockingPortal) -> None:
        self._client = client
        self._portal = portal

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._client, name)
        if name == "iter_keyframes":

            def collect(*args: Any, **kwargs: Any) -> Iterator[Any]:
                async def run() -> list[Any]:
                    return [k async for k in attr(*args, **kwargs)]

                return iter(self._portal.call(run))

            return collect
        if inspect.iscoroutinefunction(attr):
            return lambda *a, **kw: self._portal.call(functools.partial(attr, *a, **kw))
        return attr


MakeClient = Callable[..., Any]


@pytest.fixture(params=["sync", "async"])
def client_kind(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture(scope="session")
def portal() -> Iterator[anyio.from_thread.BlockingPortal]:
    """One event loop in a thread for every async client of the run."""
    with anyio.from_thread.start_blocking_portal() as p:
        yield p


@pytest.fixture
def make_client(
    client_kind: str, request: pytest.FixtureRequest, app: Any, portal: anyio.from_thread.BlockingPortal
) -> Iterator[MakeClient]:
    made: list[Any] = []

    def make(*, wrap: Callable[[Any], Any] | None = None, **kwargs: Any) -> Any:
        options = {**FAST, **kwargs}
        if client_kind == "sync":
            url = request.getfixturevalue("live_url")
            transport = wrap(httpx.HTTPTransport()) if wrap else None
            sync_client = MapClient(base_url=url, transport=transport, **options)
            made.append(sync_client)
            return sync_client
        asgi = httpx.ASGITransport(app=app)
        async_client = AsyncMapClient(base_url="http://fake", transport=wrap(asgi) if wrap else asgi, **options)
        made.append(async_client)
        return BlockingAsyncClient(async_client, portal)

    yield make
    for c in made:
        if isinstance(c, AsyncMapClient):
            portal.call(c.close)
        else:
            c.close()


@pytest.fixture
def make_pngs(tmp_path: Any) -> Callable[..., list[Any]]:
    """``make_pngs(n)``: n distinct small PNG files 000000.png ... in a fresh folder.

    Frame i is the same image in every call with the same ``seed`` (the same place, seen again),
    and another one for another seed.
    """
    counter = iter(range(1_000_000))

    def make(n: int, *, folder: str | None = None, width: int = 32, height: int = 24, seed: int = 0) -> list[Any]:
        out = tmp_path / (folder or f"images{next(counter)}")
        out.mkdir(parents=True, exist_ok=True)
        paths = []
        for i in range(n):
            path = out / f"{i:06d}.png"
            path.write_bytes(png_bytes(seed + i, width, height))
            paths.append(path)
        return paths

    return make
