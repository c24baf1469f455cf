from __future__ import annotations

import threading
import time
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from app.core.errors import Conflict, IdempotencyInFlight, IdempotencyMismatch, InvalidInput, NotFound
from app.db import repositories as repo
from app.db.engine import begin_write
from app.db.models import IDEMPOTENCY_COMPLETED, IDEMPOTENCY_IN_FLIGHT, DriveSession, Frame, IdempotencyRecord, Keyframe
from app.db.repositories import NewFrame, NewKeyframe
from tests.utils.db import embeddings_of, ingest, make_frames, make_map, make_session

# --------------------------------------------------------------------------- maps


def test_map_crud(db: Session) -> None:
    m = repo.create_map(db, name="kitti-00", encoder_version="enc-a", description="first drive")
    db.commit()
    got = repo.get_map(db, map_id=m.id)
    assert (got.name, got.description, got.encoder_version) == ("kitti-00", "first drive", "enc-a")
    repo.delete_map(db, map_id=m.id)
    db.commit()
    with pytest.raises(NotFound):
        repo.get_map(db, map_id=m.id)
    with pytest.raises(NotFound):
        repo.delete_map(db, map_id=m.id)


def test_duplicate_map_name_is_a_conflict_that_keeps_the_transaction(db: Session) -> None:
    repo.create_map(db, name="dup", encoder_version="v1")
    other = repo.create_map(db, name="other", encoder_version="v1")  # same transaction, before the clash
    with pytest.raises(Conflict, match="dup"):
        repo.create_map(db, name="dup", encoder_version="v1")
    db.commit()  # the savepoint rolled back only the failed insert
    assert [s.map.name for s in repo.list_maps(db)] == ["dup", "other"]
    assert repo.get_map(db, map_id=other.id).name == "other"


def test_list_maps_counts_sessions_frames_and_keyframes_in_one_query(
    session_factory: sessionmaker[Session], engine: sa.Engine
) -> None:
    with session_factory() as db:
        a, b, empty = make_map(db, name="a"), make_map(db, name="b"), make_map(db, name="empty")
        a1, a2 = make_session(db, map_id=a.id).id, make_session(db, map_id=a.id).id
        b1 = make_session(db, map_id=b.id).id
        db.commit()
    ingest(session_factory, session_id=a1, count=5, keyframe_every=2)  # 3 keyframes
    ingest(session_factory, session_id=a2, count=2, keyframe_every=1)  # 2 keyframes
    ingest(session_factory, session_id=b1, count=4, keyframe_every=4)  # 1 keyframe

    statements: list[str] = []

    def count(conn: object, cursor: object, statement: str, *args: object) -> None:
        statements.append(statement)

    sa.event.listen(engine, "before_cursor_execute", count)
    try:
        with session_factory() as db:
            summaries = repo.list_maps(db)
    finally:
        sa.event.remove(engine, "before_cursor_execute", count)
    got = {s.map.name: (s.session_count, s.frame_count, s.keyframe_count) for s in summaries}
    assert got == {"a": (2, 7, 5), "b": (1, 4, 1), "empty": (0, 0, 0)}
    assert len([s for s in statements if s.lstrip().upper().startswith("SELECT")]) == 1
    with session_factory() as db:
        assert [s.map.name for s in repo.list_maps(db, offset=1, limit=1)] == ["b"]
        assert repo.get_map_summary(db, map_id=empty.id).session_count == 0
        with pytest.raises(NotFound):
            repo.get_map_summary(db, map_id=empty.id + 100)


def test_over_long_or_empty_names_are_invalid_on_both_backends(db: Session) -> None:
    # Postgres would raise a DataError for VARCHAR(200) and SQLite would store it: both must say 422.
    for name in ("", "x" * 201):
        with pytest.raises(InvalidInput, match="map name"):
            repo.create_map(db, name=name, encoder_version="v1")
    m = repo.create_map(db, name="x" * 200, encoder_version="v1")
    with pytest.raises(InvalidInput, match="vehicle id"):
        repo.create_session(db, map_id=m.id, vehicle_id="v" * 201, fx=1, fy=1, cx=0, cy=0, width=1, height=1)
    with pytest.raises(InvalidInput, match="idempotency key"):
        repo.idempotency_begin(db, scope="s", key="k" * 256, request_hash="h")
    db.commit()


# --------------------------------------------------------------------------- sessions


def test_sessions_belong_to_their_map(db: Session) -> None:
    m, other = make_map(db), make_map(db)
    s = repo.create_session(db, map_id=m.id, vehicle_id="car-7", fx=1.0, fy=2.0, cx=3.0, cy=4.0, width=640, height=192)
    db.commit()
    assert repo.get_session(db, session_id=s.id, map_id=m.id).vehicle_id == "car-7"
    with pytest.raises(NotFound):
        repo.get_session(db, session_id=s.id, map_id=other.id)
    with pytest.raises(NotFound):
        repo.create_session(db, map_id=9999, vehicle_id="x", fx=1, fy=1, cx=0, cy=0, width=1, height=1)
    with pytest.raises(InvalidInput):
        repo.create_session(db, map_id=m.id, vehicle_id="x", fx=1, fy=1, cx=0, cy=0, width=0, height=1)
    assert [x.id for x in repo.list_sessions(db, map_id=m.id)] == [s.id]
    assert repo.list_sessions(db, map_id=other.id) == []


def test_session_alignment_round_trips(session_factory: sessionmaker[Session]) -> None:
    T = np.array([[0.0, -1.0, 0.0, 5.5], [1.0, 0.0, 0.0, -2.25], [0.0, 0.0, 1.0, 0.125]])
    with session_factory() as db:
        sid = make_session(db, map_id=make_map(db).id).id
        repo.set_session_alignment(db, session_id=sid, T_map_session=T)
        db.commit()
    with session_factory() as db:
        np.testing.assert_array_equal(repo.session_trajectory(db, session_id=sid).T_map_session, T)


# --------------------------------------------------------------------------- ingest


def test_append_frames_stores_frames_keyframes_and_tail(
    session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    frames = make_frames(start=0, count=5, dim=8, keyframe_every=2)
    with session_factory() as db:
        begin_write(db)
        result = repo.append_frames(db, session_id=sid, frames=frames, tail_image=b"tail-png")
        db.commit()
    assert [kf.frame_index for kf in result.keyframes] == [0, 2, 4]
    assert all(kf.encoder_version == "enc-v1" and kf.map_id == map_id for kf in result.keyframes)
    with session_factory() as db:
        s = repo.get_session(db, session_id=sid)
        assert s.next_index == 5 and s.tail_image == b"tail-png"
        np.testing.assert_array_equal(s.tail_pose, np.asarray(frames[-1].pose))
        traj = repo.session_trajectory(db, session_id=sid)
        kf_ids = [kf.id for kf in result.keyframes]
        assert traj.index.tolist() == [0, 1, 2, 3, 4]
        assert traj.keyframe_id.tolist() == [kf_ids[0], -1, kf_ids[1], -1, kf_ids[2]]
        np.testing.assert_array_equal(traj.pose, np.stack([np.asarray(f.pose) for f in frames]))
        np.testing.assert_allclose(traj.timestamp, [0.0, 0.1, 0.2, 0.3, 0.4])
        stored = repo.keyframes_by_ids(db, map_id=map_id, ids=kf_ids)
        np.testing.assert_array_equal(stored[1].pose, np.asarray(frames[2].pose))
        assert stored[2].image_jpeg == frames[4].keyframe.image_jpeg  # type: ignore[union-attr]


def test_append_frames_continues_across_batches(
    session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    _, sid = empty_session
    ingest(session_factory, session_id=sid, count=3)
    ingest(session_factory, session_id=sid, count=2)
    with session_factory() as db:
        assert repo.get_session(db, session_id=sid).next_index == 5
        assert len(repo.session_trajectory(db, session_id=sid)) == 5


@pytest.mark.parametrize(
    ("frames", "error", "match"),
    [
        (make_frames(start=1, count=2), Conflict, "expects frame index 0"),
        ([*make_frames(start=0, count=2), *make_frames(start=3, count=1)], InvalidInput, "consecutive"),
        ([], InvalidInput, "at least one"),
    ],
    ids=["gap-before", "gap-inside", "empty"],
)
def test_append_frames_rejects_batches_that_do_not_continue_the_session(
    session_factory: sessionmaker[Session],
    empty_session: tuple[int, int],
    frames: list[NewFrame],
    error: type,
    match: str,
) -> None:
    _, sid = empty_session
    with session_factory() as db, pytest.raises(error, match=match):
        repo.append_frames(db, session_id=sid, frames=frames, tail_image=None)


def test_a_failed_batch_stores_nothing(session_factory: sessionmaker[Session], empty_session: tuple[int, int]) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=2, dim=8)
    frames = make_frames(start=2, count=3, dim=8)
    bad = NewKeyframe(embedding=np.zeros(9, dtype=np.float32), image_jpeg=b"j")
    frames[2] = NewFrame(index=4, timestamp=0.4, pose=np.eye(3, 4), keyframe=bad)  # wrong dim, last in batch
    with session_factory() as db:
        begin_write(db)
        with pytest.raises(InvalidInput, match="dim 9"):
            repo.append_frames(db, session_id=sid, frames=frames, tail_image=b"t")
        db.rollback()
    with session_factory() as db:
        assert repo.get_session(db, session_id=sid).next_index == 2
        assert repo.get_map_summary(db, map_id=map_id).frame_count == 2
        assert repo.get_map_summary(db, map_id=map_id).keyframe_count == 2


def test_keyframes_take_the_maps_current_encoder_version(
    session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=2, dim=8)
    with session_factory() as db:
        repo.get_map(db, map_id=map_id).encoder_version = "enc-v2"
        db.commit()
    ingest(session_factory, session_id=sid, count=2, dim=4)  # a new encoder may have a new dim
    with session_factory() as db:
        versions = db.execute(sa.select(Keyframe.encoder_version, Keyframe.embedding_dim).order_by(Keyframe.id)).all()
        assert versions == [("enc-v1", 8), ("enc-v1", 8), ("enc-v2", 4), ("enc-v2", 4)]
        assert len(repo.keyframes_after(db, map_id=map_id, after_id=0, limit=10, encoder_version="enc-v2")) == 2


# --------------------------------------------------------------------------- keyframe reads


def test_keyframes_after_pages_in_id_order_with_exact_embeddings(
    session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    frames_a = make_frames(start=0, count=5, dim=6, seed=1)
    frames_b = make_frames(start=5, count=4, dim=6, seed=2)
    with session_factory() as db:
        repo.append_frames(db, session_id=sid, frames=frames_a, tail_image=None)
        db.commit()
        repo.append_frames(db, session_id=sid, frames=frames_b, tail_image=None)
        other = make_session(db, map_id=make_map(db).id)
        db.commit()
    ingest(session_factory, session_id=other.id, count=3, dim=6)  # another map: never returned
    expected = embeddings_of([*frames_a, *frames_b])
    with session_factory() as db:
        seen_ids: list[int] = []
        seen_emb: list[np.ndarray] = []
        after = 0
        while len(page := repo.keyframes_after(db, map_id=map_id, after_id=after, limit=4)):
            assert len(page) <= 4 and page.embeddings.dtype == np.float32
            seen_ids += page.ids.tolist()
            seen_emb.append(page.embeddings)
            after = int(page.ids[-1])
        assert seen_ids == sorted(seen_ids) and len(seen_ids) == 9
        np.testing.assert_array_equal(np.concatenate(seen_emb), expected)
        empty = repo.keyframes_after(db, map_id=map_id, after_id=seen_ids[-1], limit=4)
        assert empty.ids.shape == (0,) and empty.ids.dtype == np.int64
        stats = repo.keyframe_stats(db, map_id=map_id, encoder_version="enc-v1", up_to_id=seen_ids[3])
        assert (stats.count, stats.max_id, stats.dim, stats.count_up_to) == (9, seen_ids[-1], 6, 4)
        assert (
            repo.count_keyframes(
                db, map_id=map_id, encoder_version="enc-v1", after_id=seen_ids[1], up_to_id=seen_ids[4]
            )
            == 3
        )
        with pytest.raises(ValueError, match="limit"):
            repo.keyframes_after(db, map_id=map_id, after_id=0, limit=0)


def test_keyframe_page_and_lookups(session_factory: sessionmaker[Session], empty_session: tuple[int, int]) -> None:
    map_id, sid = empty_session
    result = ingest(session_factory, session_id=sid, count=6)
    ids = [kf.id for kf in result.keyframes]
    with session_factory() as db:
        assert [kf.id for kf in repo.keyframe_page(db, map_id=map_id, offset=2, limit=3)] == ids[2:5]
        assert repo.keyframe_page(db, map_id=map_id + 1000) == []
        # FAISS pads with -1; order of the ids asked for is kept; other maps' ids are left out
        assert [kf.id for kf in repo.keyframes_by_ids(db, map_id=map_id, ids=[ids[3], -1, ids[0]])] == [
            ids[3],
            ids[0],
        ]
        assert repo.keyframes_by_ids(db, map_id=map_id + 1000, ids=ids) == []
        assert repo.get_keyframe(db, keyframe_id=ids[1], map_id=map_id).frame_index == 1
        with pytest.raises(NotFound):
            repo.get_keyframe(db, keyframe_id=ids[1], map_id=map_id + 1000)


def test_keyframe_pages_do_not_load_images(
    session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=2)
    with session_factory() as db:
        page = repo.keyframe_page(db, map_id=map_id)
        assert "image_jpeg" not in page[0].__dict__  # deferred: a map viewer page stays small
        assert page[0].image_jpeg.startswith(b"\xff\xd8")


def test_keyframe_stats_read_an_index_not_the_rows(
    session_factory: sessionmaker[Session], engine: sa.Engine, empty_session: tuple[int, int]
) -> None:
    """Every index load checks these counts; read from the rows, a 100k-keyframe map's JPEGs
    made it 3 s of start-up. The plan must name an index that covers the query (SQLite says
    so; Postgres plans by its statistics, so only the answer is checked there)."""
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=4, keyframe_every=2)
    statements: list[tuple[str, object]] = []

    def keep(conn: object, cursor: object, statement: str, parameters: object, *args: object) -> None:
        statements.append((statement, parameters))

    with session_factory() as db:
        version = repo.get_map(db, map_id=map_id).encoder_version
        sa.event.listen(engine, "before_cursor_execute", keep)
        try:
            stats = repo.keyframe_stats(db, map_id=map_id, encoder_version=version, up_to_id=10**9)
        finally:
            sa.event.remove(engine, "before_cursor_execute", keep)
        assert (stats.count, stats.count_up_to) == (2, 2)
        if engine.dialect.name == "sqlite":
            ((statement, parameters),) = statements
            plan = db.connection().exec_driver_sql("EXPLAIN QUERY PLAN " + statement, parameters).fetchall()
            assert any("COVERING INDEX ix_keyframes_map_encoder" in str(row) for row in plan), plan


def test_trajectory_of_an_unknown_session_is_not_found(db: Session) -> None:
    with pytest.raises(NotFound):
        repo.session_trajectory(db, session_id=424242)


def test_empty_trajectory_has_the_documented_shapes(db: Session) -> None:
    s = make_session(db, map_id=make_map(db).id)
    traj = repo.session_trajectory(db, session_id=s.id)
    assert (len(traj), traj.pose.shape, traj.keyframe_id.shape) == (0, (0, 3, 4), (0,))


# --------------------------------------------------------------------------- idempotency


def test_idempotency_lifecycle(session_factory: sessionmaker[Session]) -> None:
    scope = "session:1:frames"
    with session_factory() as db:
        record = repo.idempotency_begin(db, scope=scope, key="k1", request_hash="h1")
        assert record.status == IDEMPOTENCY_IN_FLIGHT
        db.commit()
    with session_factory() as db:
        with pytest.raises(IdempotencyInFlight):
            repo.idempotency_begin(db, scope=scope, key="k1", request_hash="h1")
        with pytest.raises(IdempotencyMismatch):
            repo.idempotency_begin(db, scope=scope, key="k1", request_hash="other")
        # the same key in another scope is another request
        assert repo.idempotency_begin(db, scope="session:2:frames", key="k1", request_hash="x").status == "in_flight"
        db.commit()
    with session_factory() as db:
        stored = repo.idempotency_get(db, scope=scope, key="k1")
        assert stored is not None
        repo.idempotency_complete(db, record=stored, status_code=201, response_json='{"frames": 3}')
        db.commit()
        with pytest.raises(Conflict):
            repo.idempotency_complete(db, record=stored, status_code=201, response_json="{}")
    with session_factory() as db:
        replay = repo.idempotency_begin(db, scope=scope, key="k1", request_hash="h1")
        assert (replay.status, replay.status_code, replay.response_json) == (
            IDEMPOTENCY_COMPLETED,
            201,
            '{"frames": 3}',
        )
        assert replay.completed_at is not None
        with pytest.raises(IdempotencyMismatch):
            repo.idempotency_begin(db, scope=scope, key="k1", request_hash="other")
    with session_factory() as db:
        assert repo.idempotency_get(db, scope=scope, key="missing") is None


def test_idempotency_conflict_keeps_the_rest_of_the_transaction(db: Session) -> None:
    repo.idempotency_begin(db, scope="s", key="k", request_hash="h")
    db.commit()
    m = make_map(db)
    with pytest.raises(IdempotencyInFlight):
        repo.idempotency_begin(db, scope="s", key="k", request_hash="h")
    db.commit()  # on Postgres a failed INSERT outside a savepoint would have aborted this
    assert repo.get_map(db, map_id=m.id).id == m.id


def test_idempotency_release_lets_the_key_be_retried(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as db:
        record = repo.idempotency_begin(db, scope="s", key="k", request_hash="h")
        db.commit()
        repo.idempotency_release(db, record=record)
        db.commit()
    with session_factory() as db:
        assert repo.idempotency_begin(db, scope="s", key="k", request_hash="h2").request_hash == "h2"


def test_a_stale_in_flight_claim_is_taken_over(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as db:
        record = repo.idempotency_begin(db, scope="s", key="k", request_hash="h")
        db.commit()
        db.execute(
            sa.update(IdempotencyRecord)
            .where(IdempotencyRecord.id == record.id)
            .values(created_at=record.created_at - timedelta(hours=1))
        )
        db.commit()
    with session_factory() as db:
        with pytest.raises(IdempotencyInFlight):  # not stale by this measure
            repo.idempotency_begin(db, scope="s", key="k", request_hash="h", stale_after=timedelta(hours=2))
        taken = repo.idempotency_begin(db, scope="s", key="k", request_hash="h", stale_after=timedelta(minutes=5))
        db.commit()
        assert taken.id == record.id and taken.status == IDEMPOTENCY_IN_FLIGHT
        with pytest.raises(IdempotencyInFlight):  # the takeover refreshed the claim
            repo.idempotency_begin(db, scope="s", key="k", request_hash="h", stale_after=timedelta(minutes=5))


# --------------------------------------------------------------------------- concurrency


def test_concurrent_ingests_never_hide_a_keyframe_below_a_seen_high_water_mark(
    session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    """A reader that catches up by high-water mark while writers ingest must end up with every row."""
    map_id, _ = empty_session
    with session_factory() as db:
        sessions = [make_session(db, map_id=map_id).id for _ in range(2)]
        db.commit()
    errors: list[BaseException] = []
    done = threading.Event()

    def write(sid: int) -> None:
        try:
            for batch in range(3):
                ingest(session_factory, session_id=sid, count=3, seed=sid * 10 + batch)
        except BaseException as exc:
            errors.append(exc)

    seen: list[int] = []

    def read() -> None:
        after = 0
        with session_factory() as db:
            while True:
                finished = done.is_set()
                page = repo.keyframes_after(db, map_id=map_id, after_id=after, limit=5)
                db.rollback()  # a new snapshot per page, as a replica's sync would take
                if len(page):
                    seen.extend(page.ids.tolist())
                    after = int(page.ids[-1])
                elif finished:
                    return
                else:
                    # a replica's sync polls; a reader spinning on an empty page with no pause
                    # kept SQLite's writers from their lock past the busy timeout on a slow
                    # machine (2 runs of 5 ended in "database is locked", 24 December)
                    time.sleep(0.001)

    reader = threading.Thread(target=read)
    writers = [threading.Thread(target=write, args=(sid,)) for sid in sessions]
    reader.start()
    for w in writers:
        w.start()
    for w in writers:
        w.join()
    done.set()
    reader.join()
    assert errors == []
    with session_factory() as db:
        all_ids = db.scalars(sa.select(Keyframe.id).where(Keyframe.map_id == map_id).order_by(Keyframe.id)).all()
        assert len(all_ids) == 2 * 3 * 3
        assert seen == list(all_ids)
        counts = db.execute(sa.select(Frame.session_id, sa.func.count()).group_by(Frame.session_id)).all()
        assert sorted(n for _, n in counts) == [9, 9]
        assert {s.next_index for s in db.scalars(sa.select(DriveSession).where(DriveSession.id.in_(sessions)))} == {9}


def test_old_idempotency_records_are_purged_and_live_ones_kept(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as db:
        old = repo.idempotency_begin(db, scope="s", key="old", request_hash="h")
        repo.idempotency_complete(db, record=old, status_code=200, response_json="{}")
        dead = repo.idempotency_begin(db, scope="s", key="dead", request_hash="h")
        fresh = repo.idempotency_begin(db, scope="s", key="fresh", request_hash="h")
        repo.idempotency_complete(db, record=fresh, status_code=200, response_json="{}")
        alive = repo.idempotency_begin(db, scope="s", key="alive", request_hash="h")
        db.commit()
        long_ago = datetime.now(UTC) - timedelta(days=3)
        db.execute(sa.update(IdempotencyRecord).where(IdempotencyRecord.id == old.id).values(completed_at=long_ago))
        db.execute(sa.update(IdempotencyRecord).where(IdempotencyRecord.id == dead.id).values(created_at=long_ago))
        db.execute(
            sa.update(IdempotencyRecord)
            .where(IdempotencyRecord.id == alive.id)
            .values(created_at=long_ago, heartbeat_at=datetime.now(UTC))
        )
        db.commit()
        assert repo.idempotency_purge(db, older_than=timedelta(hours=24)) == 2
        db.commit()
        left = {r.key for r in db.scalars(sa.select(IdempotencyRecord))}
    assert left == {"fresh", "alive"}  # an old claim whose heartbeat still beats is a live request
