"""Transient errors are retried with bounded, jittered back-off; other errors are not."""

from __future__ import annotations

import random

import httpx
import pytest

from clients import Camera, ConnectError, MapClient, NotFoundError, ServerError, ValidationError
from clients._base import RetryPolicy
from clients.exceptions import InFlightError, RateLimitError, TransportError, error_for_response
from tests.clients.fake_service import Fault
from tests.clients.transports import DropAnswers, RefuseFirst

CAMERA = Camera(fx=500.0, fy=500.0, cx=16.0, cy=12.0, width=32, height=24)


def test_transient_errors_are_retried_then_succeed(make_client, state):
    client = make_client(retries=3)
    m = client.create_map("m")
    state.faults["get_map"] += [Fault(503, "db down", "unavailable"), Fault(500), Fault(429, "slow down")]
    assert client.get_map(m.id).name == "m"
    assert state.hits["get_map"] == 4


def test_retries_are_bounded(make_client, state):
    client = make_client(retries=2)
    m = client.create_map("m")
    state.faults["get_map"] += [Fault(503)] * 5
    with pytest.raises(ServerError):
        client.get_map(m.id)
    assert state.hits["get_map"] == 3


@pytest.mark.parametrize("status", [400, 404, 409, 413, 422])
def test_client_errors_are_not_retried(make_client, state, status):
    client = make_client(retries=3)
    m = client.create_map("m")
    state.faults["get_map"].append(Fault(status))
    with pytest.raises(Exception) as info:
        client.get_map(m.id)
    assert getattr(info.value, "status_code", None) == status
    assert state.hits["get_map"] == 1


def test_non_idempotent_post_is_not_retried_after_a_5xx(make_client, state):
    client = make_client(retries=3)
    state.faults["create_map"].append(Fault(503))
    with pytest.raises(ServerError):
        client.create_map("m")
    assert state.hits["create_map"] == 1


def test_non_idempotent_post_is_retried_when_the_connection_never_opened(make_client, state):
    refuse = {}

    def wrap(inner):
        refuse["t"] = RefuseFirst(inner, count=2)
        return refuse["t"]

    client = make_client(retries=3, wrap=wrap)
    assert client.create_map("m").name == "m"
    assert refuse["t"].refused == 2
    assert state.hits["create_map"] == 1 and len(state.maps) == 1


def test_nothing_listening_is_a_connect_error(free_port_url):
    client = MapClient(base_url=free_port_url, retries=1, backoff_s=0.001)
    with client, pytest.raises(ConnectError, match=r"GET http://127\.0\.0\.1:\d+/health"):
        client.health()


def test_404_is_not_retried_on_reads(make_client, state):
    client = make_client(retries=3)
    with pytest.raises(NotFoundError):
        client.get_map(42)
    assert state.hits["get_map"] == 1


# --------------------------------------------------------------------------- the policy itself


def _api_error(status: int, code: str | None = None, headers: dict[str, str] | None = None):
    body = {"detail": "x", **({"code": code} if code else {})}
    response = httpx.Response(status, json=body, headers=headers, request=httpx.Request("GET", "http://x/"))
    return error_for_response(response)


def test_backoff_grows_exponentially_with_jitter_and_is_capped():
    policy = RetryPolicy(retries=10, backoff_s=0.1, max_backoff_s=1.0)
    rng = random.Random(0)
    exc = TransportError("boom")
    for retry in range(10):
        step = min(1.0, 0.1 * 2**retry)
        maybe = [policy.delay_s(exc, idempotent=True, retry=retry, rng=rng) for _ in range(200)]
        delays = [d for d in maybe if d is not None]
        assert len(delays) == 200 and all(0.5 * step <= d < step for d in delays)
        assert max(delays) - min(delays) > 0.3 * step  # jitter spreads clients apart
    assert policy.delay_s(exc, idempotent=True, retry=10, rng=rng) is None


def test_retry_after_is_honoured_but_capped():
    policy = RetryPolicy(retries=3, backoff_s=0.01, max_backoff_s=2.0)
    rng = random.Random(0)
    assert policy.delay_s(_api_error(429, headers={"Retry-After": "1.5"}), idempotent=True, retry=0, rng=rng) == 1.5
    assert policy.delay_s(_api_error(503, headers={"Retry-After": "60"}), idempotent=True, retry=0, rng=rng) == 2.0


def test_what_the_policy_retries():
    policy = RetryPolicy(retries=3, backoff_s=0.01)
    rng = random.Random(0)

    def retried(exc, idempotent):
        return policy.delay_s(exc, idempotent=idempotent, retry=0, rng=rng) is not None

    in_flight = _api_error(409, "idempotency_in_flight")
    assert isinstance(in_flight, InFlightError)
    for exc in (TransportError("x"), ConnectError("x"), in_flight, _api_error(429), _api_error(500), _api_error(503)):
        assert retried(exc, idempotent=True), exc
    for exc in (_api_error(404), _api_error(409), _api_error(422), _api_error(413), _api_error(401)):
        assert not retried(exc, idempotent=True), exc
    # Without idempotency only what the service cannot have processed is repeated.
    assert retried(ConnectError("x"), idempotent=False)
    assert retried(_api_error(429), idempotent=False)
    assert isinstance(_api_error(429), RateLimitError)
    for exc in (TransportError("x"), _api_error(503), in_flight):
        assert not retried(exc, idempotent=False), exc
    assert isinstance(_api_error(422, "invalid_input"), ValidationError)


# --------------------------------------------------------------------------- the shared map


def _two_overlapping_maps(client, make_pngs):
    maps = []
    for name in ("one", "two"):
        m = client.create_map(name)
        session = client.create_session(m.id, vehicle_id="v", camera=CAMERA)
        client.upload_sequence(session, make_pngs(4), progress=False)  # the same images: they overlap
        maps.append(m)
    return maps


def test_graph_is_retried_like_a_read(make_client, state, make_pngs):
    client = make_client(retries=3)
    m = client.create_map("m")
    state.faults["graph"] += [Fault(503, "db down", "unavailable"), Fault(500)]
    assert client.graph(m.id).map_id == m.id
    assert state.hits["graph"] == 3


def test_merge_is_not_retried_after_a_5xx(make_client, state, make_pngs):
    client = make_client(retries=3)
    one, two = _two_overlapping_maps(client, make_pngs)
    state.faults["merge"].append(Fault(503))
    with pytest.raises(ServerError):
        client.merge_maps(one.id, source_map_id=two.id)
    assert state.hits["merge"] == 1


def test_a_merge_whose_answer_is_lost_is_not_repeated(make_client, state, make_pngs):
    """Repeating it would meet a 404 for the source the first attempt already removed."""
    client = make_client(retries=3, wrap=lambda inner: DropAnswers(inner, select=_is_merge, nth={1}))
    one, two = _two_overlapping_maps(client, make_pngs)
    with pytest.raises(TransportError):
        client.merge_maps(one.id, source_map_id=two.id)
    assert state.hits["merge"] == 1
    with pytest.raises(NotFoundError):  # how a caller learns that the merge happened
        client.get_map(two.id)
    assert client.get_map(one.id).session_count == 2


def test_a_merge_that_never_reached_the_service_is_retried(make_client, state, make_pngs):
    one, two = _two_overlapping_maps(make_client(), make_pngs)
    refuse = {}

    def wrap(inner):
        refuse["t"] = RefuseFirst(inner, count=2)
        return refuse["t"]

    client = make_client(retries=3, wrap=wrap)
    assert client.merge_maps(one.id, source_map_id=two.id).session_count == 2
    assert refuse["t"].refused == 2 and state.hits["merge"] == 1


def _is_merge(request: httpx.Request) -> bool:
    return request.method == "POST" and request.url.path.endswith("/merge")
