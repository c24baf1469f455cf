"""API keys: sent as a bearer token on every request, read from ``$ATDN_API_KEY`` by default,
refused keys surfacing as ``AuthError`` without retries, and never shown past their id."""

from __future__ import annotations

import logging
from collections.abc import Callable

import pytest

from clients import AsyncMapClient, AuthError, Camera, InputError, MapClient, MapClientError
from tests.clients.fake_service import Fault
from tests.clients.transports import DropAnswers, is_ingest

SECRET = "q7Xv2-LmN9_pRt4sWz8KbYc3HdF6gJ0aE5uIo1VxQwS"
KEY = f"atdn_1a2b3c4d_{SECRET}"
OTHER_KEY = "atdn_0badcafe_Rk2-wQ9_zT4xLp7VbN3cHy8JdM5fGs1aE6uKo0iXqWe"
WRONG_KEY = f"atdn_ffffffff_{SECRET[::-1]}"
CAMERA = Camera(fx=500.0, fy=500.0, cx=16.0, cy=12.0, width=32, height=24)


def test_the_key_goes_on_every_kind_of_request(make_client, state, make_pngs, tmp_path):
    state.api_keys = {KEY}
    client = make_client(api_key=KEY, wrap=lambda inner: DropAnswers(inner, select=is_ingest, nth={1}))
    m = client.create_map("m")  # a JSON body
    session = client.create_session(m.id, vehicle_id="v", camera=CAMERA)
    paths = make_pngs(4)
    summary = client.upload_sequence(session, paths, batch_size=2, progress=False)  # multipart; batch 1 retried
    assert client.relocalize(m.id, paths[0]).keyframe_id is not None  # a multipart read
    state.faults["export"].append(Fault(503, "db down", "unavailable"))
    path = client.export_map(m.id, dest=tmp_path / "m.atdn.zip")  # streamed, and retried after the 503
    assert summary.retries == 1 and state.hits["ingest"] == 3
    assert state.hits["export"] == 2 and path.stat().st_size > 0
    assert {"create_map", "create_session", "get_session", "relocalize"} <= set(state.hits)
    assert state.auth_headers == [f"Bearer {KEY}"] * state.hits.total()


def test_the_environment_gives_the_default_key_and_an_explicit_one_wins(make_client, state, monkeypatch):
    state.api_keys = {KEY, OTHER_KEY}
    monkeypatch.setenv("ATDN_API_KEY", KEY)
    make_client().list_maps()
    make_client(api_key=OTHER_KEY).list_maps()
    assert state.auth_headers == [f"Bearer {KEY}", f"Bearer {OTHER_KEY}"]


def test_an_empty_key_sends_none(make_client, state, monkeypatch):
    monkeypatch.setenv("ATDN_API_KEY", "")
    make_client().health()
    monkeypatch.setenv("ATDN_API_KEY", KEY)
    make_client(api_key="").health()  # an explicit "" means no key, not "ask the environment"
    assert state.auth_headers == [None, None]


def test_an_authorization_header_in_headers_is_kept(make_client, state, monkeypatch):
    monkeypatch.setenv("ATDN_API_KEY", KEY)
    make_client(headers={"authorization": f"Bearer {OTHER_KEY}"}).health()
    assert state.auth_headers == [f"Bearer {OTHER_KEY}"]  # not replaced by the environment's key
    with pytest.raises(InputError, match="not both"):
        MapClient(api_key=KEY, headers={"Authorization": f"Bearer {OTHER_KEY}"})


@pytest.mark.parametrize(
    ("key", "detail", "hint"),
    [
        (None, "missing API key", "no API key was sent (set ATDN_API_KEY or pass one)"),
        (WRONG_KEY, "unknown API key", "the API key sent was atdn_ffffffff…"),
    ],
)
def test_a_refused_key_is_a_401_auth_error_and_is_not_retried(make_client, state, key, detail, hint):
    state.api_keys = {KEY}
    client = make_client(api_key=key, retries=3)
    assert client.health().status == "ok"  # /health stays open
    with pytest.raises(AuthError) as info:
        client.get_map(1)  # a read: it would be retried if the error were retriable
    exc = info.value
    assert (exc.status_code, exc.code, exc.detail) == (401, "unauthenticated", detail)
    assert str(exc) == f"GET /v1/maps/1 -> 401: {detail} (unauthenticated); {hint}"
    assert state.hits["get_map"] == 1


def test_a_forbidden_operation_is_a_403_auth_error_and_is_not_retried(make_client, state):
    state.api_keys = {KEY}
    client = make_client(api_key=KEY, retries=3)
    m = client.create_map("m")
    state.faults["delete_map"].append(Fault(403, "a vehicle key may not delete maps", "forbidden"))
    with pytest.raises(AuthError) as info:
        client.delete_map(m.id)
    exc = info.value
    assert (exc.status_code, exc.code, exc.detail) == (403, "forbidden", "a vehicle key may not delete maps")
    assert str(exc) == (
        f"DELETE /v1/maps/{m.id} -> 403: a vehicle key may not delete maps (forbidden); "
        "the API key sent was atdn_1a2b3c4d…"
    )
    assert state.hits["delete_map"] == 1 and m.id in state.maps


@pytest.mark.parametrize("cls", [MapClient, AsyncMapClient])
def test_repr_shows_the_key_id_only(cls):
    name = cls.__name__
    assert repr(cls(api_key=KEY)) == f"{name}(base_url='http://127.0.0.1:8000', api_key='atdn_1a2b3c4d…')"
    # A key of another format may begin with its secret: none of it shows.
    assert repr(cls(api_key=SECRET)) == f"{name}(base_url='http://127.0.0.1:8000', api_key='…')"
    assert repr(cls()) == f"{name}(base_url='http://127.0.0.1:8000')"


def _error_of(call: Callable[[], object]) -> MapClientError:
    with pytest.raises(MapClientError) as info:
        call()
    return info.value


def test_no_error_or_log_line_shows_the_secret(make_client, state, free_port_url, caplog):
    caplog.set_level(logging.DEBUG)
    state.api_keys = {KEY}
    client = make_client(api_key=KEY, retries=1)
    state.faults["get_map"] += [Fault(503), Fault(503), Fault(403, "no", "forbidden")]
    offline = MapClient(base_url=free_port_url, api_key=KEY, retries=0)
    errors = [
        _error_of(lambda: client.get_map(7)),  # 503, logged and retried, 503 again
        _error_of(lambda: client.get_map(7)),  # 403
        _error_of(lambda: client.get_map(7)),  # 404
        _error_of(lambda: make_client(api_key=WRONG_KEY).get_map(7)),  # 401
        _error_of(offline.health),
        _error_of(lambda: MapClient(api_key=KEY + " ")),
    ]
    offline.close()
    assert [type(e).__name__ for e in errors] == [
        "ServerError",
        "AuthError",
        "NotFoundError",
        "AuthError",
        "ConnectError",
        "InputError",
    ]
    assert any("retry 1" in r.getMessage() for r in caplog.records)
    for text in [*map(str, errors), *map(repr, errors), caplog.text]:
        assert SECRET[:8] not in text and SECRET[::-1][:8] not in text


MALFORMED = [
    (KEY + "\n", f"(atdn_1a2b3c4d…) has whitespace at character {len(KEY) + 1} of {len(KEY) + 1}"),
    (f"{KEY[:20]} {KEY[20:]}", f"(atdn_1a2b3c4d…) has whitespace at character 21 of {len(KEY) + 1}"),
    (" " + KEY, f"(…) has whitespace at character 1 of {len(KEY) + 1}"),
    (KEY[:-1] + "é", f"(atdn_1a2b3c4d…) has a non-ASCII character at character {len(KEY)} of {len(KEY)}"),
    (KEY[:-1] + "\x00", f"(atdn_1a2b3c4d…) has a control character at character {len(KEY)} of {len(KEY)}"),
]


@pytest.mark.parametrize(("key", "problem"), MALFORMED)
@pytest.mark.parametrize("cls", [MapClient, AsyncMapClient])
def test_a_malformed_key_is_refused_at_construction(cls, key, problem):
    with pytest.raises(InputError) as info:
        cls(api_key=key)
    assert str(info.value) == f"api_key {problem}; an API key is visible ASCII only"
    assert SECRET[:8] not in str(info.value)


def test_a_malformed_key_in_the_environment_names_the_variable(monkeypatch):
    monkeypatch.setenv("ATDN_API_KEY", KEY + "\n")
    with pytest.raises(InputError, match=r"^\$ATDN_API_KEY \(atdn_1a2b3c4d…\) has whitespace at character 58"):
        MapClient()
