from __future__ import annotations

from pathlib import Path

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, inspect

from app.db import migrate
from app.db.base import Base
from app.db.engine import make_engine

TABLES = {
    "maps",
    "sessions",
    "frames",
    "keyframes",
    "idempotency_records",
    "graph_edges",
    "map_builder_state",
    "api_keys",
    "api_key_maps",
}


def _diffs(url: str, metadata: sa.MetaData) -> list[object]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            context = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": True})
            return list(compare_metadata(context, metadata))
    finally:
        engine.dispose()


def test_upgrade_creates_the_schema_and_records_head(db_url: str) -> None:
    assert migrate.current_revision(db_url) is None
    migrate.upgrade(db_url)
    assert migrate.current_revision(db_url) == migrate.head_revision()
    engine = make_engine(db_url)
    try:
        assert set(inspect(engine).get_table_names()) == TABLES | {"alembic_version"}
    finally:
        engine.dispose()


def test_upgrade_twice_is_a_no_op_that_keeps_data(db_url: str) -> None:
    migrate.upgrade(db_url)
    engine: Engine = make_engine(db_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                sa.text(
                    "INSERT INTO maps (name, description, created_at, encoder_version) "
                    "VALUES ('kept', '', CURRENT_TIMESTAMP, 'v1')"
                )
            )
        migrate.upgrade(db_url)
        with engine.connect() as conn:
            assert conn.execute(sa.text("SELECT name FROM maps")).scalars().all() == ["kept"]
    finally:
        engine.dispose()
    assert migrate.current_revision(db_url) == migrate.head_revision()


def test_migrated_schema_matches_the_models(db_url: str) -> None:
    migrate.upgrade(db_url)
    assert _diffs(db_url, Base.metadata) == []


def test_schema_comparison_would_notice_a_drift(db_url: str) -> None:
    # Guards the test above: the comparison really looks at columns, types and indexes.
    migrate.upgrade(db_url)
    drifted = sa.MetaData(naming_convention=Base.metadata.naming_convention)
    for table in Base.metadata.tables.values():
        table.to_metadata(drifted)
    drifted.tables["maps"].append_column(sa.Column("extra", sa.Integer, nullable=True))
    sa.Index("ix_frames_timestamp", drifted.tables["frames"].c.timestamp)
    kinds = {diff[0] for diff in _diffs(db_url, drifted) if isinstance(diff, tuple)}
    assert {"add_column", "add_index"} <= kinds


def test_downgrade_to_base_and_back(db_url: str) -> None:
    migrate.upgrade(db_url)
    migrate.downgrade(db_url, "base")
    engine = make_engine(db_url)
    try:
        assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    finally:
        engine.dispose()
    assert migrate.current_revision(db_url) is None
    migrate.upgrade(db_url)
    assert migrate.current_revision(db_url) == migrate.head_revision()


def test_upgrade_needs_neither_the_repo_as_cwd_nor_an_ini_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # no alembic.ini, no migrations/ here
    url = f"sqlite:///{tmp_path / 'elsewhere.sqlite3'}"
    migrate.upgrade(url)
    assert migrate.current_revision(url) == migrate.head_revision()
    assert migrate.MIGRATIONS_DIR.is_absolute() and (migrate.MIGRATIONS_DIR / "env.py").is_file()


def test_0007_takes_a_turn_declared_before_it_as_declared(db_url: str) -> None:
    """Sessions that declared a turn before revision 0007 keep it as declared; those that declared
    none are left to be estimated from their next batch; a source other than the two is refused."""
    migrate.upgrade(db_url, "0006")
    engine = make_engine(db_url)
    identity = b"\x00" * 96
    try:
        with engine.begin() as conn:
            map_id = conn.execute(
                sa.text(
                    "INSERT INTO maps (name, description, created_at, encoder_version) "
                    "VALUES ('m', '', CURRENT_TIMESTAMP, 'v1') RETURNING id"
                )
            ).scalar_one()
            for vehicle, yaw in (("turned", 4.0), ("plain", None)):
                conn.execute(
                    sa.text(
                        "INSERT INTO sessions (map_id, vehicle_id, fx, fy, cx, cy, width, height, mount_yaw_deg, "
                        "created_at, t_map_session, aligned, next_index, closed) VALUES (:m, :v, 1, 1, 0, 0, 8, 8, "
                        ":yaw, CURRENT_TIMESTAMP, :t, true, 0, false)"
                    ),
                    {"m": map_id, "v": vehicle, "yaw": yaw, "t": identity},
                )
        migrate.upgrade(db_url)
        with engine.connect() as conn:
            rows = conn.execute(sa.text("SELECT vehicle_id, mount_source, mount_yaw_deg FROM sessions")).all()
        assert sorted(rows) == [("plain", None, None), ("turned", "declared", 4.0)]
        with pytest.raises(sa.exc.IntegrityError), engine.begin() as conn:
            conn.execute(sa.text("UPDATE sessions SET mount_source = 'guessed'"))
    finally:
        engine.dispose()
