"""``atdn client ...`` against the fake service on a real uvicorn."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from clients.cli import client_app
from tests.clients.factories import write_kitti_sequence

runner = CliRunner()


def _run(*args: str):
    return runner.invoke(client_app, list(args), catch_exceptions=False)


def test_upload_creates_the_map_and_a_session(live_url, state, tmp_path):
    seq = write_kitti_sequence(tmp_path, frames=7)
    result = _run(
        "upload",
        "--url",
        live_url,
        "--map",
        "campus",
        "--vehicle",
        "car-9",
        "--batch-size",
        "3",
        "--no-progress",
        str(seq),
    )
    assert result.exit_code == 0, result.output
    assert "map 'campus'" in result.stdout and "sent 7 frames in 3 batches" in result.stdout
    assert "3 keyframes" in result.stdout and "next index 7" in result.stdout
    [m] = state.maps.values()
    [s] = state.sessions.values()
    assert m["name"] == "campus" and s["map_id"] == m["id"] and s["vehicle_id"] == "car-9"
    assert s["camera"] == {"fx": 700.0, "fy": 710.0, "cx": 16.0, "cy": 12.0, "width": 32, "height": 24}
    assert [f["index"] for f in state.frames[s["id"]]] == list(range(7))
    assert state.frames[s["id"]][5]["timestamp"] == pytest.approx(0.518)

    # The same map by name (or id) again: reused, with a new session.
    assert _run("upload", "--url", live_url, "--map", str(m["id"]), "--no-progress", str(seq)).exit_code == 0
    assert len(state.maps) == 1 and len(state.sessions) == 2


def test_upload_resumes_a_session(live_url, state, tmp_path):
    seq = write_kitti_sequence(tmp_path, frames=5)
    assert _run("upload", "--url", live_url, "--map", "m", "--no-progress", str(seq)).exit_code == 0
    [sid] = state.sessions
    result = _run("upload", "--url", live_url, "--map", "m", "--session", str(sid), "--no-progress", str(seq))
    assert result.exit_code == 0, result.output
    assert "sent 0 frames" in result.stdout and "5 already stored" in result.stdout
    assert len(state.frames[sid]) == 5


def test_missing_folder_is_one_red_line(live_url, tmp_path):
    missing = tmp_path / "sequences" / "07"
    result = _run("upload", "--url", live_url, "--map", "m", str(missing))
    assert result.exit_code == 1
    assert result.stderr == f"error: {missing}: sequence folder not found\n"
    assert result.stdout == ""


def test_malformed_calib_names_the_file(live_url, state, tmp_path):
    seq = write_kitti_sequence(tmp_path, frames=2)
    (seq / "calib.txt").write_text("P2: 1 2 3\n")
    result = _run("upload", "--url", live_url, "--map", "m", str(seq))
    assert result.exit_code == 1
    assert result.stderr.strip() == f"error: {seq / 'calib.txt'}:1: P2 has 3 numbers, expected 12"
    assert state.hits.total() == 0  # checked before anything is sent


def test_unreachable_service_is_one_red_line(free_port_url, tmp_path):
    seq = write_kitti_sequence(tmp_path, frames=2)
    result = _run("upload", "--url", free_port_url, "--map", "m", "--retries", "0", str(seq))
    assert result.exit_code == 1
    assert result.stderr.startswith("error: GET ") and "ConnectError" in result.stderr
    assert result.stderr.count("\n") == 1


def test_relocalize_export_import(live_url, state, tmp_path):
    seq = write_kitti_sequence(tmp_path, frames=7)
    assert _run("upload", "--url", live_url, "--map", "m", "--no-progress", str(seq)).exit_code == 0

    result = _run(
        "relocalize",
        "--url",
        live_url,
        "--map",
        "m",
        "--k",
        "2",
        "--method",
        "tight",
        str(seq / "image_2" / "000004.png"),
    )
    assert result.exit_code == 0, result.output
    answer = json.loads(result.stdout)
    assert answer["method"] == "tight" and len(answer["candidates"]) == 2 and len(answer["pose"]) == 12

    out = tmp_path / "exports"
    out.mkdir()
    result = _run("export", "--url", live_url, "--map", "m", "--format", "bundle", "--out", str(out))
    assert result.exit_code == 0, result.output
    [bundle] = out.iterdir()
    assert bundle.name.endswith(".atdn.zip") and f"wrote {bundle}" in result.stdout

    result = _run("import", "--url", live_url, str(bundle))
    assert result.exit_code == 0, result.output
    assert "imported map 'm (imported)'" in result.stdout and len(state.maps) == 2
    result = _run("import", "--url", live_url, "--name", "copy", str(bundle))
    assert result.exit_code == 0 and "imported map 'copy'" in result.stdout


def test_unknown_map_is_one_red_line(live_url, tmp_path):
    image = tmp_path / "q.png"
    image.write_bytes(b"\x89PNG\r\n\x1a\n")
    result = _run("relocalize", "--url", live_url, "--map", "nowhere", str(image))
    assert result.exit_code == 1
    assert result.stderr == "error: no map named 'nowhere' (the service has 0 maps)\n"
