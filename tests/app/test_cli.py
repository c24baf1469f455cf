"""The service's command line: a bad setting is one line naming the variable, not a traceback."""

import os
import subprocess
import sys


def test_a_bad_setting_names_its_environment_variable(tmp_path):
    env = {**os.environ, "ATDN_DATA_DIR": str(tmp_path), "ATDN_CAMERA_HEIGHT_M": "-1"}
    r = subprocess.run(
        [sys.executable, "-m", "app.cli", "serve", "--port", "1"], env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 1
    assert "ATDN_CAMERA_HEIGHT_M='-1': Input should be greater than 0" in r.stderr
    assert "Traceback" not in r.stderr
    assert not list(tmp_path.iterdir())  # nothing half-made: no database file, no index folder


def test_version_is_the_package_version() -> None:
    from importlib.metadata import version

    from typer.testing import CliRunner

    from app.cli import cli

    r = CliRunner().invoke(cli, ["--version"])
    assert r.exit_code == 0, r.output
    assert r.output.strip() == f"atdn {version('atdn')}"


VO_FIELDS = ("vo_weights", "vo_mode", "vo_flow", "camera_height_m", "device")


def test_vo_run_takes_the_services_settings_and_defaults(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from app.cli import vo_settings
    from app.core.config import Settings
    from app.services.container import build_pipeline

    for field in VO_FIELDS:
        monkeypatch.delenv(f"ATDN_{field.upper()}", raising=False)
    service = Settings()  # what `atdn serve` reads
    ours = vo_settings()
    assert ours.vo_mode == "geometric"  # not the net mode the CLI once defaulted to
    assert {f: getattr(ours, f) for f in VO_FIELDS} == {f: getattr(service, f) for f in VO_FIELDS}
    a, b = build_pipeline(ours), build_pipeline(service)  # the VO each would build (nothing loaded)
    assert (a.vo_weights, a.vo_mode, a.vo_flow, a.camera_height_m, a.device) == (
        b.vo_weights,
        b.vo_mode,
        b.vo_flow,
        b.camera_height_m,
        b.device,
    )
    # an operator's setting reaches the CLI as it reaches the service; an option wins over both
    monkeypatch.setenv("ATDN_VO_MODE", "hybrid")
    monkeypatch.setenv("ATDN_CAMERA_HEIGHT_M", "2.1")
    assert (vo_settings().vo_mode, vo_settings().camera_height_m) == ("hybrid", 2.1)
    assert vo_settings(mode="net", camera_height_m=1.2).vo_mode == "net"


def test_vo_run_writes_a_trajectory_in_the_services_mode(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from typer.testing import CliRunner

    from app.cli import cli
    from models.data.kitti import read_kitti_poses
    from tests.utils.drives import tiny_drive

    for field in VO_FIELDS:
        monkeypatch.delenv(f"ATDN_{field.upper()}", raising=False)
    tiny_drive(tmp_path / "kitti", "00", seed=5, frames=6)
    out = tmp_path / "est.txt"
    r = CliRunner().invoke(cli, ["vo", "run", "--data", str(tmp_path / "kitti"), "--sequence", "00", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "6 poses, geometric mode" in r.output
    assert read_kitti_poses(out).shape == (6, 4, 4)
    bad = CliRunner().invoke(cli, ["vo", "run", "--data", ".", "--sequence", "00", "--out", "x", "--mode", "magic"])
    assert bad.exit_code == 2 and "magic" in bad.output
