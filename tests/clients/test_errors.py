"""Error answers become the right exception, with the service's detail and code."""

from __future__ import annotations

import httpx
import pytest

from clients import (
    APIError,
    AuthError,
    Camera,
    ConflictError,
    IdempotencyMismatchError,
    InFlightError,
    MapClient,
    NotFoundError,
    PayloadTooLargeError,
    RateLimitError,
    ResponseFormatError,
    ServerError,
    ValidationError,
)
from tests.clients.fake_service import Fault


@pytest.mark.parametrize(
    ("status", "code", "cls"),
    [
        (401, "unauthenticated", AuthError),
        (403, "forbidden", AuthError),
        (404, "not_found", NotFoundError),
        (409, "conflict", ConflictError),
        (409, "idempotency_in_flight", InFlightError),
        (413, "payload_too_large", PayloadTooLargeError),
        (422, "invalid_input", ValidationError),
        (422, "idempotency_mismatch", IdempotencyMismatchError),
        (429, None, RateLimitError),
        (500, "internal_error", ServerError),
        (503, "unavailable", ServerError),
        (418, None, APIError),
    ],
)
def test_status_maps_to_exception(make_client, state, status, code, cls):
    client = make_client(retries=0)
    m = client.create_map("m")
    state.faults["get_map"].append(Fault(status, f"detail of {status}", code))
    with pytest.raises(APIError) as info:
        client.get_map(m.id)
    exc = info.value
    assert type(exc) is cls
    assert exc.status_code == status and exc.response.status_code == status
    assert exc.detail == f"detail of {status}"
    assert exc.code == code
    assert f"GET /v1/maps/{m.id} -> {status}: detail of {status}" in str(exc)


def test_real_404_carries_the_service_detail(make_client):
    client = make_client()
    with pytest.raises(NotFoundError) as info:
        client.get_session(999)
    assert info.value.detail == "session 999 not found"
    assert info.value.code == "not_found"


def test_fastapi_validation_list_becomes_one_readable_detail(make_client):
    client = make_client()
    m = client.create_map("m")
    with pytest.raises(ValidationError) as info:
        client.create_session(m.id, vehicle_id="car", camera=Camera(fx=-1, fy=500, cx=16, cy=12, width=32, height=24))
    assert "body.camera.fx" in info.value.detail
    assert "greater than 0" in info.value.detail
    assert info.value.code is None


def test_duplicate_map_name_is_a_conflict(make_client):
    client = make_client()
    client.create_map("same")
    with pytest.raises(ConflictError, match="already exists"):
        client.create_map("same")


def _mock_client(handler) -> MapClient:
    return MapClient(base_url="http://mock", transport=httpx.MockTransport(handler), retries=0)


def test_non_json_error_body_keeps_its_text():
    client = _mock_client(lambda r: httpx.Response(502, text="<html>bad gateway</html>"))
    with client, pytest.raises(ServerError) as info:
        client.health()
    assert info.value.detail == "<html>bad gateway</html>"
    assert info.value.code is None


def test_malformed_success_body_names_the_field():
    body = {"id": "seven", "name": "m", "created_at": "2024-01-01T00:00:00Z"}
    client = _mock_client(lambda r: httpx.Response(200, json=body))
    with client, pytest.raises(ResponseFormatError, match=r"map: field 'id' should be an integer"):
        client.get_map(7)
    client = _mock_client(lambda r: httpx.Response(200, text="not json"))
    with client, pytest.raises(ResponseFormatError, match="expected JSON"):
        client.get_map(7)


def test_pose_of_wrong_length_is_refused():
    body = {"frames": [{"index": 0, "pose": [0.0] * 11, "keyframe_id": None}], "keyframes_added": 0}
    with _mock_client(lambda r: httpx.Response(200, json=body)) as client:
        from clients import FrameMeta

        with pytest.raises(ResponseFormatError, match=r"frames\[0\]: field 'pose' should be a list of 12"):
            client.upload_frames(1, [b"\x89PNG\r\n\x1a\nxx"], [FrameMeta(0, 0.0)])


def _graph_body() -> dict:
    node = {"id": 11, "session_id": 1, "frame_index": 0, "pose": [0.0] * 12}
    edge = {
        "id": 5,
        "kind": "loop",
        "status": "accepted",
        "source": 11,
        "target": 12,
        "T": [0.0] * 12,
        "sigmas": [0.01, 0.01, 0.01, 0.05, 0.05, 0.05],
        "stats": {"inliers": 88},
    }
    return {"map_id": 7, "revision": 2, "components": [[1, 2], [3]], "nodes": [node], "edges": [edge]}


def _set(path: tuple, value: object) -> dict:
    body = _graph_body()
    *parents, last = path
    target = body
    for key in parents:
        target = target[key]
    if value is KeyError:
        del target[last]
    else:
        target[last] = value
    return body


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (("revision",), KeyError, r"^graph: missing field 'revision'$"),
        (("components",), [[1, "2"]], r"^graph: field 'components' should be a list of lists of integers"),
        (("components",), [1, 2], r"^graph: field 'components' should be a list of lists of integers"),
        (("nodes", 0, "pose"), [0.0] * 11, r"^graph\.nodes\[0\]: field 'pose' should be a list of 12 numbers"),
        (("nodes", 0, "session_id"), None, r"^graph\.nodes\[0\]: field 'session_id' should be an integer"),
        (("edges",), {}, r"^graph: field 'edges' should be a list"),
        (("edges", 0, "T"), KeyError, r"^graph\.edges\[0\]: missing field 'T'$"),
        (("edges", 0, "kind"), 3, r"^graph\.edges\[0\]: field 'kind' should be a string"),
        (("edges", 0, "target"), True, r"^graph\.edges\[0\]: field 'target' should be an integer"),
        (("edges", 0, "sigmas"), [0.1, "x"], r"^graph\.edges\[0\]: field 'sigmas' should be a list of numbers"),
        (("edges", 0, "stats"), {"inliers": "88"}, r"^graph\.edges\[0\]: field 'stats' should be an object of num"),
        (("edges", 0, "stats"), [88], r"^graph\.edges\[0\]: field 'stats' should be an object of numbers"),
    ],
)
def test_malformed_graph_names_the_field(path, value, message):
    client = _mock_client(lambda r: httpx.Response(200, json=_set(path, value)))
    with client, pytest.raises(ResponseFormatError, match=message):
        client.graph(7)


def test_a_well_formed_graph_parses():
    with _mock_client(lambda r: httpx.Response(200, json=_graph_body())) as client:
        graph = client.graph(7)
    assert graph.components == ((1, 2), (3,))
    [edge] = graph.edges
    assert (edge.kind, edge.source, edge.target, edge.stats) == ("loop", 11, 12, {"inliers": 88.0})
    assert isinstance(edge.stats["inliers"], float) and len(edge.sigmas) == 6


@pytest.mark.parametrize(
    ("body", "call", "message"),
    [
        ({"optimised_at": "yesterday"}, "get_map", r"^map: field 'optimised_at' should be an ISO 8601 date-time"),
        ({"components": "1"}, "get_map", r"^map: field 'components' should be an integer"),
        ({"worker_lag_keyframes": 1.5}, "get_map", r"^map: field 'worker_lag_keyframes' should be an integer"),
        ({"revision": None}, "merge_maps", r"^map: field 'revision' should be an integer"),
        ({"aligned": "yes"}, "get_session", r"^session: field 'aligned' should be a boolean"),
    ],
)
def test_malformed_shared_map_field_names_it(body, call, message):
    valid_map = {"id": 7, "name": "m", "created_at": "2024-01-01T00:00:00+00:00"}
    valid_map |= {"session_count": 1, "frame_count": 3, "keyframe_count": 1}
    camera = {"fx": 1.0, "fy": 1.0, "cx": 0.0, "cy": 0.0, "width": 2, "height": 2}
    valid_session = {"id": 1, "map_id": 7, "vehicle_id": "v", "camera": camera, "frame_count": 0}
    valid_session |= {"keyframe_count": 0, "created_at": "2024-01-01T00:00:00+00:00"}
    base = valid_session if call == "get_session" else valid_map
    client = _mock_client(lambda r: httpx.Response(200, json={**base, **body}))
    method = getattr(client, call)
    with client, pytest.raises(ResponseFormatError, match=message):
        method(7, source_map_id=8) if call == "merge_maps" else method(7)
