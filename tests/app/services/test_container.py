"""Services: the index of a map is saved in the background every ``index_save_every`` keyframes."""

from __future__ import annotations

import time
from pathlib import Path

from app.core.config import Settings
from app.index.map_index import MapIndex
from app.services.container import build_services
from tests.utils.db import ingest, make_map, make_session


def test_an_index_due_a_save_is_written_by_the_saver_thread_and_close_finishes_it(db_url: str, tmp_path: Path) -> None:
    services = build_services(
        Settings.explicit(data_dir=tmp_path / "data", database_url=db_url, worker=False, index_save_every=3)
    )
    try:
        with services.sessions() as db:
            map_id = make_map(db).id
            sid = make_session(db, map_id=map_id).id
            db.commit()
        result = ingest(services.sessions, session_id=sid, count=4)
        services.index.sync(map_id)  # the index now holds the 4 keyframes (a rebuild writes its file)
        path = services.index.path(map_id)
        path.unlink()
        services.note_added(map_id, 2)
        assert services._saver is None and not path.exists()  # not due yet: no thread, no file
        services.note_added(map_id, len(result.keyframes) - 2)
        deadline = time.monotonic() + 30
        while not path.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert path.exists() and services._saver is not None and services._saver.name == "index-saver"
        index = MapIndex.from_bytes(path.read_bytes(), params=services.index.params)
        assert index.ntotal == 4 and index.high_water_mark == result.keyframes[-1].id
    finally:
        services.close()
    assert services._saver is not None and not services._saver.is_alive()  # close joined it
    services.note_added(map_id, 10)  # after close: counted, never saved, no new thread
    assert not services._saver.is_alive()
