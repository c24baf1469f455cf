from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from app.core import errors
from app.core.config import Settings, get_settings


def test_default_database_is_sqlite_under_data_dir(tmp_path: Path) -> None:
    s = Settings.explicit(data_dir=tmp_path / "d")
    assert s.database_url is None
    assert s.effective_database_url == f"sqlite:///{tmp_path / 'd' / 'atdn.sqlite3'}"
    assert s.index_dir == tmp_path / "d" / "indexes"


def test_environment_is_read_with_the_atdn_prefix(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("ATDN_DATABASE_URL", "postgresql+psycopg://u@h/db")
    monkeypatch.setenv("ATDN_REQUIRE_POSTGRES", "1")
    monkeypatch.setenv("ATDN_INDEX_FLAT_MAX", "7")
    monkeypatch.setenv("ATDN_DATA_DIR", str(tmp_path))
    s = Settings()
    assert (s.effective_database_url, s.require_postgres, s.index_flat_max, s.data_dir) == (
        "postgresql+psycopg://u@h/db",
        True,
        7,
        tmp_path,
    )


def test_explicit_settings_ignore_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ATDN_INDEX_FLAT_MAX", "7")
    monkeypatch.setenv("ATDN_DATABASE_URL", "postgresql+psycopg://u@h/db")
    s = Settings.explicit(hnsw_m=16)
    assert (s.index_flat_max, s.database_url, s.hnsw_m) == (20_000, None, 16)
    assert isinstance(s, Settings)


def test_get_settings_reads_the_environment_once(monkeypatch: pytest.MonkeyPatch) -> None:
    get_settings.cache_clear()
    monkeypatch.setenv("ATDN_MAX_BATCH_FRAMES", "5")
    try:
        first = get_settings()
        monkeypatch.setenv("ATDN_MAX_BATCH_FRAMES", "9")
        assert get_settings() is first and first.max_batch_frames == 5
    finally:
        get_settings.cache_clear()


@pytest.mark.parametrize("field", ["index_flat_max", "max_upload_mb", "max_batch_frames", "hnsw_ef_search"])
def test_limits_must_be_positive(field: str) -> None:
    with pytest.raises(ValidationError):
        Settings.explicit(**{field: 0})


def test_max_upload_bytes_is_mebibytes() -> None:
    assert Settings.explicit(max_upload_mb=3).max_upload_bytes == 3 * 1024 * 1024


def test_every_error_maps_to_its_http_status() -> None:
    expected = {
        errors.ServiceError: 500,
        errors.NotFound: 404,
        errors.Conflict: 409,
        errors.IdempotencyInFlight: 409,
        errors.NoOverlap: 409,
        errors.HeadNotReady: 409,
        errors.InvalidInput: 422,
        errors.IdempotencyMismatch: 422,
        errors.PayloadTooLarge: 413,
        errors.Unauthenticated: 401,
        errors.Forbidden: 403,
        errors.Unavailable: 503,
    }
    defined = {obj for obj in vars(errors).values() if isinstance(obj, type) and issubclass(obj, errors.ServiceError)}
    assert defined == set(expected), "a new error needs a status here and a line in the docstring tree"
    for cls, status in expected.items():
        exc = cls("what went wrong")
        assert (exc.http_status, exc.detail, str(exc)) == (status, "what went wrong", "what went wrong")
        assert cls.__name__ in (errors.__doc__ or "")
    assert len({cls.code for cls in expected}) == len(expected)
    assert issubclass(errors.IdempotencyInFlight, errors.Conflict)
    assert issubclass(errors.IdempotencyMismatch, errors.InvalidInput)


def test_vo_flow_is_checked_when_read_and_reaches_the_pipeline(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from app.services.container import build_pipeline

    monkeypatch.setenv("ATDN_VO_FLOW", "dis-slow")
    with pytest.raises(ValidationError, match="unknown DIS preset in 'dis-slow'"):
        Settings()
    monkeypatch.setenv("ATDN_VO_FLOW", "dis-medium")
    pipeline = build_pipeline(Settings.explicit(data_dir=tmp_path, vo_flow="dis-medium", vo_mode="geometric"))
    assert pipeline.vo.flow.key == "dis-medium"
    assert build_pipeline(Settings.explicit(data_dir=tmp_path, vo_mode="geometric")).vo.flow.key == "dis-fine"
    assert build_pipeline(Settings.explicit(data_dir=tmp_path, vo_mode="net")).vo.flow.key == "dis-medium"


def test_the_warp_pass_is_on_by_default_and_can_be_turned_off(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from app.services.container import build_pipeline

    default = build_pipeline(Settings.explicit(data_dir=tmp_path, vo_mode="geometric"))
    assert default.vo.warp_refine is True
    assert default.versions()["vo"].endswith(":geometric:warp-refine:settled-road-checked:moving-rejected")
    monkeypatch.setenv("ATDN_VO_WARP_REFINE", "false")
    plain = build_pipeline(Settings(data_dir=tmp_path, vo_mode="geometric"))
    assert plain.vo.warp_refine is False
    assert plain.versions()["vo"].endswith(":geometric:settled-road-checked:moving-rejected")
    monkeypatch.setenv("ATDN_VO_WARP_REFINE", "sometimes")
    with pytest.raises(ValidationError, match="vo_warp_refine"):
        Settings()


def test_the_settled_road_is_on_by_default_and_can_be_turned_off(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from app.services.container import build_pipeline

    assert build_pipeline(Settings.explicit(data_dir=tmp_path, vo_mode="geometric")).vo.settle_road > 0
    monkeypatch.setenv("ATDN_VO_SETTLE_ROAD", "false")
    once = build_pipeline(Settings(data_dir=tmp_path, vo_mode="geometric"))
    assert once.vo.settle_road == 0
    assert "settled-road" not in once.versions()["vo"]


def test_moving_points_are_rejected_by_default_and_can_be_kept(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from app.services.container import build_pipeline

    default = build_pipeline(Settings.explicit(data_dir=tmp_path, vo_mode="geometric"))
    assert default.vo.reject_moving and default.versions()["vo"].endswith(":moving-rejected")
    monkeypatch.setenv("ATDN_VO_REJECT_MOVING", "false")
    kept = build_pipeline(Settings(data_dir=tmp_path, vo_mode="geometric"))
    assert not kept.vo.reject_moving
    assert "moving-rejected" not in kept.versions()["vo"]
