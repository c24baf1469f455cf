"""upload_sequence: batching, idempotency keys, resume, the lost-response cases, progress."""

from __future__ import annotations

import pytest

from clients import Camera, FrameMeta, InputError, MapClient, PayloadTooLargeError, TransportError
from clients._base import UploadPlan
from clients.schemas import Session
from tests.clients.fake_service import KEYFRAME_EVERY, Fault, synthetic_pose
from tests.clients.transports import DropAnswers, is_ingest

CAMERA = Camera(fx=500.0, fy=500.0, cx=16.0, cy=12.0, width=32, height=24)


def _session(client):
    m = client.create_map("drive")
    return client.create_session(m.id, vehicle_id="car-1", camera=CAMERA)


def _stored_indices(state, session_id):
    return [f["index"] for f in state.frames[session_id]]


def _keyframes_for(n):
    return len([i for i in range(n) if i % KEYFRAME_EVERY == 0])


def test_uploads_every_frame_in_batches(make_client, state, make_pngs):
    client = make_client()
    session = _session(client)
    paths = make_pngs(10)
    summary = client.upload_sequence(
        session, paths, batch_size=4, timestamps=[0.5 * i for i in range(10)], progress=False
    )

    assert _stored_indices(state, session.id) == list(range(10))
    assert [f["timestamp"] for f in state.frames[session.id]] == [0.5 * i for i in range(10)]
    assert state.hits["ingest"] == 3
    assert (summary.frames_sent, summary.batches, summary.retries, summary.frames_skipped) == (10, 3, 0, 0)
    assert summary.keyframes_added == _keyframes_for(10) == 4
    assert [r.index for r in summary.results] == list(range(10))
    assert summary.results[3].pose == tuple(synthetic_pose(3))
    assert [r.keyframe_id is not None for r in summary.results] == [i % 3 == 0 for i in range(10)]
    assert summary.next_index == 10 and summary.frames_per_s > 0
    # The stored images are the files, byte for byte, in order.
    kf = state.keyframes[summary.results[9].keyframe_id]
    assert kf["image"] == paths[9].read_bytes()
    keys = state.ingest_keys
    assert all(keys) and len(set(keys)) == 3
    assert keys[1].startswith(f"atdn-ingest-{session.id}-4-")


def test_resumes_at_the_sessions_next_index(make_client, state, make_pngs):
    client = make_client()
    session = _session(client)
    paths = make_pngs(12)
    client.upload_frames(session.id, paths[:5], [FrameMeta(i, 0.1 * i) for i in range(5)])
    assert client.get_session(session.id).next_index == 5

    summary = client.upload_sequence(session, paths, batch_size=4, progress=False)
    assert _stored_indices(state, session.id) == list(range(12))
    assert (summary.frames_skipped, summary.frames_sent, summary.batches) == (5, 7, 2)
    assert [r.index for r in summary.results] == list(range(5, 12))
    # Uploading again sends nothing.
    again = client.upload_sequence(session.id, paths, batch_size=4, progress=False)
    assert (again.frames_sent, again.frames_skipped, again.batches) == (0, 12, 0)
    assert state.hits["ingest"] == 1 + 2


def test_transient_errors_retry_with_the_same_key(make_client, state, make_pngs):
    client = make_client(retries=4)
    session = _session(client)
    state.faults["ingest"] += [Fault(503, "busy", "unavailable"), Fault(429, "slow down")]
    summary = client.upload_sequence(session, make_pngs(6), batch_size=3, progress=False)

    assert _stored_indices(state, session.id) == list(range(6))
    assert summary.retries == 2 and summary.batches == 2
    first, second = state.ingest_keys[0], state.ingest_keys[-1]
    assert state.ingest_keys == [first, first, first, second]


def test_lost_answer_is_replayed_not_duplicated(make_client, state, make_pngs):
    """The service stores batch 2, the answer is lost; the retry with the same key is replayed."""
    client = make_client(wrap=lambda inner: DropAnswers(inner, select=is_ingest, nth={2}))
    session = _session(client)
    summary = client.upload_sequence(session, make_pngs(9), batch_size=3, progress=False)

    assert _stored_indices(state, session.id) == list(range(9))
    assert state.ingest_keys[1] == state.ingest_keys[2]
    assert summary.retries == 1 and summary.frames_recovered == 0
    assert [r.index for r in summary.results] == list(range(9))
    assert summary.keyframes_added == _keyframes_for(9)


def test_lost_answer_without_replay_resolves_from_next_index(make_client, state, make_pngs):
    """Same, but the service kept no idempotency record: the retry gets 409 "expects frame
    index 6"; the client re-reads next_index and carries on without re-sending."""
    state.forget_idempotency = True
    client = make_client(wrap=lambda inner: DropAnswers(inner, select=is_ingest, nth={2}))
    session = _session(client)
    summary = client.upload_sequence(session, make_pngs(10), batch_size=3, progress=False)

    assert _stored_indices(state, session.id) == list(range(10))
    assert summary.frames_recovered == 3 and summary.frames_sent == 10 and summary.next_index == 10
    assert [r.index for r in summary.results] == [0, 1, 2, 6, 7, 8, 9]
    assert summary.keyframes_added == _keyframes_for(10)  # counted from the session, not the answers
    assert state.hits["ingest"] == 5  # 4 batches + the one retry that met the 409


def test_lost_answer_then_a_fresh_run_resumes(make_client, state, make_pngs):
    """Retries exhausted after a lost answer: a second run picks up after what was stored."""
    client = make_client(retries=0, wrap=lambda inner: DropAnswers(inner, select=is_ingest, nth={2}))
    session = _session(client)
    paths = make_pngs(8)
    with pytest.raises(TransportError):
        client.upload_sequence(session, paths, batch_size=3, progress=False)
    assert _stored_indices(state, session.id) == list(range(6))
    summary = client.upload_sequence(session, paths, batch_size=3, progress=False)
    assert _stored_indices(state, session.id) == list(range(8))
    assert (summary.frames_skipped, summary.frames_sent) == (6, 2)


def test_timeout_after_commit_waits_out_the_in_flight_request(live_url, state, make_pngs):
    """A real read timeout over TCP (so the sync client only: ASGITransport has no timeouts):
    the service commits, then answers too late. The retry finds the key in flight (409
    idempotency_in_flight), backs off, and gets the stored answer."""
    with MapClient(base_url=live_url) as setup:
        session = _session(setup)
    state.stall_after_commit_s.append(1.0)
    with MapClient(base_url=live_url, timeout=0.3, retries=15, backoff_s=0.02, max_backoff_s=0.1) as client:
        summary = client.upload_sequence(session, make_pngs(4), batch_size=2, progress=False)

    assert _stored_indices(state, session.id) == list(range(4))
    assert [r.index for r in summary.results] == list(range(4))
    assert summary.retries >= 2  # the timeout, then at least one in-flight 409
    assert len(set(state.ingest_keys)) == 2 and state.ingest_keys.count(state.ingest_keys[0]) >= 3


def test_too_large_batch_is_not_retried(make_client, state, make_pngs):
    state.max_batch_frames = 4
    client = make_client(retries=3)
    session = _session(client)
    with pytest.raises(PayloadTooLargeError, match="at most 4 per batch"):
        client.upload_sequence(session, make_pngs(6), batch_size=6, progress=False)
    assert state.hits["ingest"] == 1 and _stored_indices(state, session.id) == []


def test_progress_bar_shows_frames_per_second(make_client, make_pngs, capsys):
    client = make_client()
    session = _session(client)
    client.upload_sequence(session, make_pngs(4), batch_size=2, progress=False)
    assert capsys.readouterr().err == ""
    paths = make_pngs(8)
    client.upload_sequence(session, paths, batch_size=2, progress=True)
    err = capsys.readouterr().err
    assert "8/8" in err and "frame/s" in err


def test_inputs_are_checked_before_sending(make_client, state, make_pngs):
    client = make_client()
    session = _session(client)
    paths = make_pngs(3)
    with pytest.raises(InputError, match="2 timestamps for 3 images"):
        client.upload_sequence(session, paths, timestamps=[0.0, 0.1], progress=False)
    with pytest.raises(InputError, match="expects frame index 0, but the sequence starts at 5"):
        client.upload_sequence(session, paths, first_index=5, progress=False)
    with pytest.raises(InputError, match="3 images but 2 frame entries"):
        client.upload_frames(session.id, paths, [FrameMeta(0, 0.0), FrameMeta(1, 0.1)])
    assert state.hits["ingest"] == 0


def _plan(paths, session_id=7, next_index=0, batch_size=2):
    session = Session(
        id=session_id,
        map_id=1,
        vehicle_id="v",
        camera=CAMERA,
        frame_count=next_index,
        keyframe_count=0,
        created_at=None,  # type: ignore[arg-type]
        next_index=next_index,
    )
    return UploadPlan(session, paths, batch_size=batch_size, timestamps=None, first_index=0)


def test_idempotency_keys_are_deterministic_across_runs(make_pngs):
    paths = make_pngs(4)
    a, b = _plan(paths).next_batch(), _plan(paths).next_batch()
    assert a is not None and b is not None and a.key == b.key
    assert _plan(paths, session_id=8).next_batch().key != a.key
    assert _plan(paths, next_index=1).next_batch().key != a.key
    paths[1].write_bytes(paths[1].read_bytes() + b"\0")
    assert _plan(paths).next_batch().key != a.key


def test_retried_body_is_byte_identical(make_pngs):
    """The multipart boundary follows the key, so a replayed request has the same bytes."""
    import httpx

    bodies = []

    def handler(request):
        bodies.append(request.read())
        return httpx.Response(503, json={"detail": "busy"})

    client = MapClient(base_url="http://mock", transport=httpx.MockTransport(handler), retries=1, backoff_s=0.001)
    paths = make_pngs(2)
    with client, pytest.raises(Exception, match="busy"):
        client.upload_frames(3, paths, [FrameMeta(0, 0.0), FrameMeta(1, 0.1)], idempotency_key="k1")
    assert len(bodies) == 2 and bodies[0] == bodies[1]
