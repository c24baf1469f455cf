"""IndexManager against the real databases: every way an index file can be found at load."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from app.core.errors import NotFound
from app.db import repositories as repo
from app.db.models import Keyframe
from app.index import IndexManager, IndexParams, MapIndex
from app.index import manager as manager_module
from tests.utils.db import ingest

DIM = 16
PARAMS = IndexParams(flat_max=25, hnsw_m=16, hnsw_ef_search=64)
NewManager = Callable[..., IndexManager]


@pytest.fixture
def index_dir(tmp_path: Path) -> Path:
    return tmp_path / "indexes"


@pytest.fixture
def new_manager(index_dir: Path, session_factory: sessionmaker[Session]) -> NewManager:
    """A factory of managers over the same files and database: a new one is a restarted process."""

    def make(page_size: int = 7) -> IndexManager:
        return IndexManager(index_dir=index_dir, session_factory=session_factory, params=PARAMS, page_size=page_size)

    return make


def _db_vectors(factory: sessionmaker[Session], map_id: int) -> tuple[np.ndarray, np.ndarray]:
    with factory() as db:
        page = repo.keyframes_after(db, map_id=map_id, after_id=0, limit=10_000)
    return page.ids, page.embeddings


def _assert_index_matches_db(manager: IndexManager, factory: sessionmaker[Session], map_id: int) -> None:
    ids, embeddings = _db_vectors(factory, map_id)
    index = manager.index(map_id)
    assert index is not None
    np.testing.assert_array_equal(index.ids(), ids)
    _, found = manager.search(map_id, embeddings, k=1)
    np.testing.assert_array_equal(found[:, 0], ids)  # every keyframe is its own nearest neighbour


def test_a_map_without_keyframes_has_no_index_until_the_first_add(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int], index_dir: Path
) -> None:
    map_id, sid = empty_session
    manager = new_manager()
    assert manager.index(map_id) is None
    assert manager.report(map_id).outcome == "created"  # type: ignore[union-attr]
    distances, found = manager.search(map_id, np.zeros((2, DIM)), k=3)
    assert found.shape == (2, 3) and (found == -1).all() and np.isinf(distances).all()
    assert manager.distances_to_all(map_id, np.zeros(DIM))[0].shape == (1, 0)
    assert manager.save(map_id) is None and not index_dir.exists()

    result = ingest(session_factory, session_id=sid, count=5)
    ids = [kf.id for kf in result.keyframes]
    embeddings = np.stack([np.frombuffer(kf.embedding, dtype="<f4") for kf in result.keyframes])
    assert manager.add(map_id, ids, embeddings) == 5
    _assert_index_matches_db(manager, session_factory, map_id)


def test_add_then_search_returns_the_nearest_keyframes(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    manager = new_manager()
    manager.index(map_id)
    result = ingest(session_factory, session_id=sid, count=12)
    embeddings = np.stack([np.frombuffer(kf.embedding, dtype="<f4") for kf in result.keyframes])
    ids = np.array([kf.id for kf in result.keyframes])
    assert manager.add(map_id, ids, embeddings) == 12
    query = embeddings[[3, 8]] + 1e-3
    distances, found = manager.search(map_id, query, k=2)
    assert found[:, 0].tolist() == [ids[3], ids[8]]
    assert (distances[:, 0] < distances[:, 1]).all()
    all_distances, all_ids = manager.distances_to_all(map_id, query[0])
    np.testing.assert_array_equal(all_ids, ids)
    assert int(np.argmin(all_distances[0])) == 3
    assert manager.add(map_id, ids, embeddings) == 0  # already there: skipped, not duplicated
    assert manager.index(map_id).ntotal == 12  # type: ignore[union-attr]


def test_save_and_reload(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=10)
    first = new_manager()
    first.sync(map_id)
    path = first.save(map_id)
    assert path == first.path(map_id) and path is not None and path.is_file()
    second = new_manager()
    _assert_index_matches_db(second, session_factory, map_id)
    assert second.report(map_id).outcome == "loaded" and second.report(map_id).added == 0  # type: ignore[union-attr]


def test_reload_catches_up_on_keyframes_committed_after_the_save(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=6)
    first = new_manager()
    first.index(map_id)
    first.save(map_id)
    ingest(session_factory, session_id=sid, count=17, seed=1)  # never added: the process "died"
    second = new_manager(page_size=5)  # several pages
    _assert_index_matches_db(second, session_factory, map_id)
    report = second.report(map_id)
    assert report is not None and (report.outcome, report.added) == ("loaded", 17)


def test_a_missing_file_is_rebuilt_from_the_database(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=9)
    manager = new_manager()
    _assert_index_matches_db(manager, session_factory, map_id)
    report = manager.report(map_id)
    assert report is not None and (report.outcome, report.reason, report.added) == ("rebuilt", "no index file", 9)
    assert manager.path(map_id).is_file()  # saved straight away, so the next start just loads


def _saved(new_manager: NewManager, map_id: int) -> Path:
    manager = new_manager()
    manager.index(map_id)
    path = manager.save(map_id)
    assert path is not None
    return path


@pytest.mark.parametrize(
    "damage",
    [
        lambda data: data[: len(data) // 3],
        lambda data: np.random.default_rng(1).bytes(len(data)),
        lambda data: data[:-1] + bytes([data[-1] ^ 0x01]),
        lambda data: b"",
    ],
    ids=["truncated", "garbage", "one-bit", "empty"],
)
def test_a_corrupt_file_is_rebuilt(
    new_manager: NewManager,
    session_factory: sessionmaker[Session],
    empty_session: tuple[int, int],
    damage: Callable[[bytes], bytes],
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=8)
    path = _saved(new_manager, map_id)
    path.write_bytes(damage(path.read_bytes()))
    manager = new_manager()
    _assert_index_matches_db(manager, session_factory, map_id)
    report = manager.report(map_id)
    assert report is not None and report.outcome == "rebuilt" and "corrupt" in (report.reason or "")
    assert MapIndex.from_bytes(path.read_bytes(), params=PARAMS).ntotal == 8  # the rebuild replaced it


def _write_foreign_index(manager: IndexManager, map_id: int, *, dim: int, ids: list[int], version: str) -> None:
    foreign = MapIndex(map_id=map_id, dim=dim, encoder_version=version, params=PARAMS)
    foreign.add(ids, np.ones((len(ids), dim), dtype=np.float32))
    manager.index_dir.mkdir(parents=True, exist_ok=True)
    manager.path(map_id).write_bytes(foreign.to_bytes())


def _kf_ids(factory: sessionmaker[Session], map_id: int) -> list[int]:
    return _db_vectors(factory, map_id)[0].tolist()


@pytest.mark.parametrize(
    ("forge", "reason"),
    [
        (lambda ids: {"dim": 8, "ids": ids, "version": "enc-v1"}, "dim 8"),
        (lambda ids: {"dim": DIM, "ids": ids, "version": "enc-v0"}, "encoder version 'enc-v0'"),
        (lambda ids: {"dim": DIM, "ids": [*ids, ids[-1] + 50], "version": "enc-v1"}, "above the database"),
        (lambda ids: {"dim": DIM, "ids": ids[1:], "version": "enc-v1"}, "holds 5 vectors"),
    ],
    ids=["wrong-dim", "other-encoder", "hwm-above-db", "row-missing-below-hwm"],
)
def test_a_file_that_disagrees_with_the_database_is_rebuilt(
    new_manager: NewManager,
    session_factory: sessionmaker[Session],
    empty_session: tuple[int, int],
    forge: Callable[[list[int]], dict[str, Any]],
    reason: str,
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=6)
    manager = new_manager()
    _write_foreign_index(manager, map_id, **forge(_kf_ids(session_factory, map_id)))
    _assert_index_matches_db(manager, session_factory, map_id)
    report = manager.report(map_id)
    assert report is not None and report.outcome == "rebuilt" and reason in (report.reason or "")


def test_a_file_of_another_map_is_rebuilt(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=3)
    manager = new_manager()
    other = MapIndex(map_id=map_id + 1, dim=DIM, encoder_version="enc-v1", params=PARAMS)
    manager.index_dir.mkdir(parents=True)
    manager.path(map_id).write_bytes(other.to_bytes())
    _assert_index_matches_db(manager, session_factory, map_id)
    assert "of map" in (manager.report(map_id).reason or "")  # type: ignore[union-attr]


def test_a_large_rebuild_goes_straight_to_hnsw_and_stays_exact_on_stored_vectors(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=40)  # > flat_max = 25
    manager = new_manager()
    index = manager.index(map_id)
    assert index is not None and index.kind == "hnsw"
    _assert_index_matches_db(manager, session_factory, map_id)


def test_adds_past_the_threshold_switch_a_loaded_index_to_hnsw(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    manager = new_manager()
    for seed in range(4):
        result = ingest(session_factory, session_id=sid, count=10, seed=seed)
        embeddings = np.stack([np.frombuffer(kf.embedding, dtype="<f4") for kf in result.keyframes])
        manager.add(map_id, [kf.id for kf in result.keyframes], embeddings)
    assert manager.index(map_id).kind == "hnsw"  # type: ignore[union-attr]
    _assert_index_matches_db(manager, session_factory, map_id)
    manager.save(map_id)
    reloaded = new_manager()
    assert reloaded.index(map_id).kind == "hnsw" and reloaded.report(map_id).outcome == "loaded"  # type: ignore[union-attr]


def test_an_out_of_order_add_catches_up_instead_of_skipping(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    """Two ingest threads: batch A commits first, but batch B reaches ``add`` first."""
    map_id, sid = empty_session
    manager = new_manager()
    manager.index(map_id)
    a = ingest(session_factory, session_id=sid, count=3, seed=1)
    b = ingest(session_factory, session_id=sid, count=3, seed=2)
    emb_b = np.stack([np.frombuffer(kf.embedding, dtype="<f4") for kf in b.keyframes])
    manager.add(map_id, [kf.id for kf in b.keyframes], emb_b)
    emb_a = np.stack([np.frombuffer(kf.embedding, dtype="<f4") for kf in a.keyframes])
    assert manager.add(map_id, [kf.id for kf in a.keyframes], emb_a) == 0  # already caught up from the DB
    _assert_index_matches_db(manager, session_factory, map_id)


def test_add_before_commit_adds_nothing_that_the_database_lacks(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, _ = empty_session
    manager = new_manager()
    manager.index(map_id)
    assert manager.add(map_id, [10_000], np.ones((1, DIM))) == 0  # no such committed row
    assert manager.index(map_id) is None


def test_sync_sees_what_another_replica_committed(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=4)
    replica = new_manager()
    replica.index(map_id)
    ingest(session_factory, session_id=sid, count=5, seed=3)  # written through another process
    report = replica.sync(map_id)
    assert (report.outcome, report.added) == ("loaded", 5)
    _assert_index_matches_db(replica, session_factory, map_id)


def test_sync_rebuilds_when_the_map_changes_encoder(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=4)
    manager = new_manager()
    assert manager.index(map_id).encoder_version == "enc-v1"  # type: ignore[union-attr]
    with session_factory() as db:  # what the encoder swap will do: re-embed, then switch the map
        rng = np.random.default_rng(5)
        for kf in db.scalars(sa.select(Keyframe).where(Keyframe.map_id == map_id)):
            kf.embedding = rng.normal(size=8).astype("<f4").tobytes()
            kf.embedding_dim, kf.encoder_version = 8, "enc-v2"
        repo.get_map(db, map_id=map_id).encoder_version = "enc-v2"
        db.commit()
    report = manager.sync(map_id)
    assert report.outcome == "rebuilt" and "enc-v2" in (report.reason or "")
    index = manager.index(map_id)
    assert index is not None and (index.encoder_version, index.dim, index.ntotal) == ("enc-v2", 8, 4)
    _assert_index_matches_db(manager, session_factory, map_id)


def test_rebuild_on_request(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=4)
    manager = new_manager()
    manager.index(map_id)
    report = manager.rebuild(map_id)
    assert (report.outcome, report.added) == ("rebuilt", 4)
    _assert_index_matches_db(manager, session_factory, map_id)


def test_save_is_atomic_and_leaves_no_temp_files(
    new_manager: NewManager,
    session_factory: sessionmaker[Session],
    empty_session: tuple[int, int],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=5)
    manager = new_manager()
    manager.index(map_id)
    manager.save(manager.index(map_id).map_id)  # type: ignore[union-attr]
    assert sorted(p.name for p in manager.index_dir.iterdir()) == [f"map_{map_id}.faiss"]
    before = manager.path(map_id).read_bytes()

    result = ingest(session_factory, session_id=sid, count=5, seed=9)
    embeddings = np.stack([np.frombuffer(kf.embedding, dtype="<f4") for kf in result.keyframes])
    manager.add(map_id, [kf.id for kf in result.keyframes], embeddings)

    def crash(src: object, dst: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(manager_module.os, "replace", crash)
    with pytest.raises(OSError, match="disk full"):
        manager.save(map_id)
    assert manager.path(map_id).read_bytes() == before  # the old file is intact
    assert sorted(p.name for p in manager.index_dir.iterdir()) == [f"map_{map_id}.faiss"]
    monkeypatch.undo()
    assert manager.save_all() == [manager.path(map_id)]  # still dirty, so save_all writes it
    assert MapIndex.from_bytes(manager.path(map_id).read_bytes(), params=PARAMS).ntotal == 10
    assert manager.save_all() == []


def test_drop_removes_the_index_and_its_files(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=3)
    manager = new_manager()
    manager.index(map_id)
    manager.save(map_id)
    stray = manager.index_dir / f".map_{map_id}.faiss.123.abc.tmp"  # a save killed mid-way
    stray.write_bytes(b"partial")
    keep = manager.index_dir / f"map_{map_id + 1}.faiss"
    keep.write_bytes(b"another map's file")
    manager.drop(map_id)
    assert sorted(p.name for p in manager.index_dir.iterdir()) == [keep.name]
    assert manager.report(map_id) is None


def test_a_deleted_map_is_not_found_and_its_file_goes(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=3)
    manager = new_manager()
    manager.index(map_id)
    manager.save(map_id)
    with session_factory() as db:
        repo.delete_map(db, map_id=map_id)
        db.commit()
    with pytest.raises(NotFound):
        manager.sync(map_id)
    assert not manager.path(map_id).exists()
    with pytest.raises(NotFound):
        new_manager().index(map_id)


def test_concurrent_adds_and_searches_from_threads(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    manager = new_manager()
    manager.index(map_id)
    batches = [ingest(session_factory, session_id=sid, count=4, seed=s) for s in range(6)]
    errors: list[BaseException] = []

    def add(batch: repo.AppendResult) -> None:
        try:
            emb = np.stack([np.frombuffer(kf.embedding, dtype="<f4") for kf in batch.keyframes])
            manager.add(map_id, [kf.id for kf in batch.keyframes], emb)
            manager.search(map_id, emb, k=3)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=add, args=(b,)) for b in reversed(batches)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    _assert_index_matches_db(manager, session_factory, map_id)


def test_from_settings_puts_indexes_under_the_data_dir(tmp_path: Path, session_factory: sessionmaker[Session]) -> None:
    from app.core.config import Settings

    settings = Settings.explicit(data_dir=tmp_path, index_flat_max=5, hnsw_m=8, hnsw_ef_search=20)
    manager = IndexManager.from_settings(settings, session_factory)
    assert manager.path(3) == tmp_path / "indexes" / "map_3.faiss"
    assert manager.params == IndexParams(flat_max=5, hnsw_m=8, hnsw_ef_search=20)
    assert os.fspath(manager.index_dir) == os.fspath(tmp_path / "indexes")


def test_a_save_that_races_a_drop_does_not_bring_the_file_back(
    new_manager: NewManager, session_factory: sessionmaker[Session], empty_session: tuple[int, int], monkeypatch
) -> None:
    """A periodic save that read the entry just before the map was deleted must not rewrite it."""
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=3)
    manager = new_manager()
    manager.index(map_id)
    entry = manager._entries[map_id]
    real_lock = manager._save_lock
    dropped: list[int] = []

    def drop_first(mid: int):  # type: ignore[no-untyped-def]
        if mid == map_id and not dropped:
            dropped.append(mid)
            manager.drop(map_id)  # the delete lands between the save's read and its write
        return real_lock(mid)

    monkeypatch.setattr(manager, "_save_lock", drop_first)
    assert entry.index is not None
    assert manager.save(map_id) is None
    assert not manager.path(map_id).exists()
