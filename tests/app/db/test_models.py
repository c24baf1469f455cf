"""The schema's guarantees, checked on the real databases: constraints, cascades, round trips, ids."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.core.errors import InvalidInput
from app.db import repositories
from app.db.models import DriveSession, Frame, IdempotencyRecord, Keyframe, Map
from app.db.types import pack_embedding, pack_pose, pose_to_3x4, unpack_embedding, unpack_pose
from tests.utils.db import ingest, make_map, make_session


def _awkward_floats(rng: np.random.Generator, n: int) -> np.ndarray:
    """Doubles that a lossy encoding would change: random bit patterns, subnormals, -0.0, extremes."""
    bits = rng.integers(0, 2**63, size=n, dtype=np.int64).view(np.float64)
    special = np.array([-0.0, 5e-324, np.finfo(np.float64).max, -np.finfo(np.float64).tiny, 1 / 3, 0.1])
    values = np.concatenate([special, bits])[:n]
    return np.where(np.isfinite(values), values, 1.0)


def test_pose_and_embedding_round_trip_bit_exactly(session_factory: sessionmaker[Session]) -> None:
    rng = np.random.default_rng(7)
    pose = _awkward_floats(rng, 12).reshape(3, 4)
    embedding = rng.integers(0, 2**31, size=64, dtype=np.int32).view(np.float32)
    embedding = np.where(np.isfinite(embedding), embedding, np.float32(-0.0))
    timestamp = float(rng.uniform(0, 1e9))  # a REAL column: SQLite stores -0.0 as 0, so no signed zero here
    with session_factory() as db:
        m = make_map(db)
        s = make_session(db, map_id=m.id)
        kf = Keyframe(
            map_id=m.id,
            session_id=s.id,
            frame_index=0,
            timestamp=timestamp,
            pose=pose,
            pose_session=pose,
            embedding=pack_embedding(embedding),
            embedding_dim=64,
            image_jpeg=b"\x00\xffjpeg",
            encoder_version="v1",
        )
        db.add(kf)
        db.commit()
        kf_id = kf.id
    with session_factory() as db:
        row = db.get(Keyframe, kf_id)
        assert row is not None
        assert row.pose.shape == (3, 4) and row.pose.dtype == np.float64
        assert row.pose.tobytes() == pose.tobytes()  # bits, so -0.0 and subnormals count
        assert unpack_embedding(row.embedding, row.embedding_dim).tobytes() == embedding.tobytes()
        assert row.timestamp == timestamp
        assert row.image_jpeg == b"\x00\xffjpeg"


def test_session_alignment_defaults_to_identity(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as db:
        s = make_session(db, map_id=make_map(db).id)
        db.commit()
        sid = s.id
    with session_factory() as db:
        row = db.get(DriveSession, sid)
        assert row is not None
        np.testing.assert_array_equal(row.T_map_session, np.eye(3, 4))
        assert row.tail_pose is None and row.tail_image is None and row.next_index == 0


def test_timestamps_come_back_timezone_aware_utc(session_factory: sessionmaker[Session]) -> None:
    before = datetime.now(UTC)
    with session_factory() as db:
        m = make_map(db)
        db.commit()
        map_id = m.id
    with session_factory() as db:
        created = db.get(Map, map_id).created_at  # type: ignore[union-attr]
    assert created.tzinfo is not None and created.utcoffset().total_seconds() == 0  # type: ignore[union-attr]
    assert abs((created - before).total_seconds()) < 60


def test_pose_packing_accepts_the_three_layouts_and_rejects_others() -> None:
    T = np.arange(12, dtype=np.float64).reshape(3, 4)
    homogeneous = np.vstack([T, [0, 0, 0, 1]])
    for layout in (T, T.reshape(12), homogeneous):
        np.testing.assert_array_equal(unpack_pose(pack_pose(layout)), T)
    assert len(pack_pose(T)) == 96
    for bad in (np.zeros((4, 4)), np.zeros((3, 3)), np.full((3, 4), np.nan)):
        with pytest.raises(InvalidInput):
            pose_to_3x4(bad)
    with pytest.raises(InvalidInput, match=r"\(d,\)"):
        pack_embedding(np.zeros((2, 3)))


def _raw_insert(db: Session, table: str, **values: object) -> None:
    columns = ", ".join(f'"{c}"' for c in values)
    params = ", ".join(f":{c}" for c in values)
    db.execute(sa.text(f"INSERT INTO {table} ({columns}) VALUES ({params})"), values)


def test_frame_index_is_unique_per_session(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as db:
        m = make_map(db)
        a, b = make_session(db, map_id=m.id), make_session(db, map_id=m.id)
        pose = np.eye(3, 4)
        db.add_all([Frame(session_id=a.id, index=0, timestamp=0.0, pose=pose)])
        db.add_all([Frame(session_id=b.id, index=0, timestamp=0.0, pose=pose)])  # other session: fine
        db.commit()
        db.add(Frame(session_id=a.id, index=0, timestamp=1.0, pose=pose))
        with pytest.raises(IntegrityError):
            db.commit()


def test_map_name_is_unique(db: Session) -> None:
    db.add(Map(name="same", encoder_version="v1"))
    db.commit()
    db.add(Map(name="same", encoder_version="v2"))
    with pytest.raises(IntegrityError):
        db.commit()


def test_idempotency_scope_and_key_are_unique_together(db: Session) -> None:
    db.add_all(
        [
            IdempotencyRecord(scope="session:1:frames", key="k", request_hash="h"),
            IdempotencyRecord(scope="session:2:frames", key="k", request_hash="h"),
        ]
    )
    db.commit()
    db.add(IdempotencyRecord(scope="session:1:frames", key="k", request_hash="other"))
    with pytest.raises(IntegrityError):
        db.commit()


def test_check_constraints_reject_malformed_blobs(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as db:
        m = make_map(db)
        s = make_session(db, map_id=m.id)
        db.commit()
        map_id, session_id = m.id, s.id
    good = {
        "map_id": map_id,
        "session_id": session_id,
        "frame_index": 0,
        "timestamp": 0.0,
        "pose": pack_pose(np.eye(3, 4)),
        "pose_session": pack_pose(np.eye(3, 4)),
        "embedding": pack_embedding(np.ones(8)),
        "embedding_dim": 8,
        "image_jpeg": b"j",
        "encoder_version": "v1",
        "created_at": datetime.now(UTC),
    }
    for bad in ({"embedding_dim": 9}, {"pose": b"\x00" * 95}, {"pose_session": b"\x00" * 97}):
        with session_factory() as db, pytest.raises(IntegrityError, match="ck_keyframes"):
            _raw_insert(db, "keyframes", **{**good, **bad})
    with session_factory() as db:
        _raw_insert(db, "keyframes", **good)
        db.commit()


def test_foreign_keys_are_enforced(db: Session) -> None:
    db.add(DriveSession(map_id=12345, vehicle_id="v", fx=1, fy=1, cx=0, cy=0, width=1, height=1))
    with pytest.raises(IntegrityError):
        db.commit()


def test_deleting_a_map_cascades_to_its_sessions_frames_and_keyframes(
    session_factory: sessionmaker[Session],
) -> None:
    with session_factory() as db:
        doomed, kept = make_map(db), make_map(db)
        ids = {"doomed": doomed.id, "kept": kept.id}
        s_doomed = make_session(db, map_id=doomed.id).id
        s_kept = make_session(db, map_id=kept.id).id
        db.commit()
    ingest(session_factory, session_id=s_doomed, count=4)
    ingest(session_factory, session_id=s_kept, count=3)
    with session_factory() as db:
        repositories.delete_map(db, map_id=ids["doomed"])
        db.commit()
    with session_factory() as db:
        assert db.scalars(sa.select(DriveSession.map_id)).all() == [ids["kept"]]
        assert db.scalar(sa.select(sa.func.count()).select_from(Frame)) == 3
        assert set(db.scalars(sa.select(Keyframe.map_id))) == {ids["kept"]}
        assert db.scalar(sa.select(sa.func.count()).select_from(Frame).where(Frame.session_id == s_doomed)) == 0


def test_deleting_a_keyframe_unlinks_its_frame(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as db:
        sid = make_session(db, map_id=make_map(db).id).id
        db.commit()
    result = ingest(session_factory, session_id=sid, count=2)
    with session_factory() as db:
        db.execute(sa.delete(Keyframe).where(Keyframe.id == result.keyframes[0].id))
        db.commit()
        links = db.execute(sa.select(Frame.index, Frame.keyframe_id).order_by(Frame.index)).all()
    assert links == [(0, None), (1, result.keyframes[1].id)]


def test_ids_are_never_reused_after_deleting_the_newest_row(session_factory: sessionmaker[Session]) -> None:
    # SQLite without AUTOINCREMENT would hand out max(rowid) + 1 again, and an index file or an
    # idempotency scope naming the old id would then describe a new row.
    with session_factory() as db:
        m = make_map(db)
        sid = make_session(db, map_id=m.id).id
        db.commit()
        old_map = m.id
    newest_kf = ingest(session_factory, session_id=sid, count=3).keyframes[-1].id
    with session_factory() as db:
        db.execute(sa.delete(Keyframe).where(Keyframe.id == newest_kf))
        repositories.delete_map(db, map_id=old_map)
        db.commit()
    with session_factory() as db:
        m = make_map(db)
        sid = make_session(db, map_id=m.id).id
        db.commit()
        assert m.id > old_map
    assert ingest(session_factory, session_id=sid, count=1).keyframes[0].id > newest_kf


def test_keyframe_ids_grow_with_commit_order_across_sessions(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as db:
        m = make_map(db)
        a, b = make_session(db, map_id=m.id).id, make_session(db, map_id=m.id).id
        db.commit()
    batches = [ingest(session_factory, session_id=sid, count=3, seed=i) for i, sid in enumerate([a, b, a, b])]
    ids = [kf.id for batch in batches for kf in batch.keyframes]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    for batch in batches:  # within a batch, ids follow the frame order
        assert [kf.frame_index for kf in batch.keyframes] == sorted(kf.frame_index for kf in batch.keyframes)
