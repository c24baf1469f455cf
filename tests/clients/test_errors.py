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
