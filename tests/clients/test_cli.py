"""``atdn client ...`` against the fake service on a real uvicorn."""

from __future__ import annotations

import json

import httpx
import pytest
from typer.testing import CliRunner

from clients.cli import client_app
from tests.clients.factories import png_bytes, write_kitti_sequence
from tests.clients.fake_service import Fault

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


def _upload_map(live_url, tmp_path, name, sequence, *, other_places=False):
    seq = write_kitti_sequence(tmp_path, sequence, frames=7)  # keyframes at 0, 3, 6
    if other_places:
        for i, path in enumerate(sorted((seq / "image_2").iterdir())):
            path.write_bytes(png_bytes(500 + i))
    result = _run("upload", "--url", live_url, "--map", name, "--no-progress", str(seq))
    assert result.exit_code == 0, result.output


def _map_id(state, name):
    return next(m["id"] for m in state.maps.values() if m["name"] == name)


def test_merge_prints_the_merged_map_and_graph_writes_json(live_url, state, tmp_path):
    _upload_map(live_url, tmp_path, "one", "00")
    _upload_map(live_url, tmp_path, "two", "01")  # the same images: the maps overlap
    one, two = _map_id(state, "one"), _map_id(state, "two")

    result = _run("merge", "--url", live_url, "--map", "one", "--source", str(two))  # a name and an id
    assert result.exit_code == 0, result.output
    assert result.stdout == (
        f"merged map 'two' (id {two}) into 'one' (id {one}): 2 sessions, 6 keyframes, 1 components, 3 loop edges\n"
    )
    assert state.hits["merge"] == 1 and list(state.maps) == [one]

    served = httpx.get(f"{live_url}/v1/maps/{one}/graph").json()
    result = _run("graph", "--url", live_url, "--map", "one")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == served  # the service's JSON, nothing lost or renamed
    assert len(served["nodes"]) == 6 and len(served["edges"]) == 7 and served["components"] == [sorted(state.sessions)]

    out = tmp_path / "graphs" / "one.json"
    result = _run("graph", "--url", live_url, "--map", str(one), "--out", str(out))
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text()) == served
    assert result.stdout == f"wrote {out}: 6 nodes, 7 edges, 1 components (revision 1)\n"


def test_merge_without_overlap_is_one_red_line(live_url, state, tmp_path):
    _upload_map(live_url, tmp_path, "one", "00")
    _upload_map(live_url, tmp_path, "far", "01", other_places=True)
    one, far = _map_id(state, "one"), _map_id(state, "far")
    result = _run("merge", "--url", live_url, "--map", "one", "--source", "far")
    assert result.exit_code == 1
    assert result.stderr == (
        f"error: POST /v1/maps/{one}/merge -> 409: no verified overlap between map {far} and map {one}: "
        "nothing was merged (no_overlap)\n"
    )
    assert result.stdout == "" and len(state.maps) == 2

    result = _run("merge", "--url", live_url, "--map", "one", "--source", "nowhere")
    assert (result.exit_code, result.stderr) == (1, "error: no map named 'nowhere' (the service has 2 maps)\n")
    assert state.hits["merge"] == 1
    result = _run("merge", "--url", live_url, "--map", "one", "--source", "one")
    assert result.exit_code == 1 and "-> 422: a map cannot be merged into itself" in result.stderr


def test_graph_errors_are_one_red_line(live_url, state, tmp_path):
    out = tmp_path / "g.json"
    result = _run("graph", "--url", live_url, "--map", "41", "--out", str(out))
    assert (result.exit_code, result.stderr) == (1, "error: no map named '41' (the service has 0 maps)\n")
    _upload_map(live_url, tmp_path, "one", "00")
    state.faults["graph"].append(Fault(503, "db down", "unavailable"))
    result = _run("graph", "--url", live_url, "--map", "one", "--retries", "0", "--out", str(out))
    one = _map_id(state, "one")
    assert (result.exit_code, result.stderr) == (1, f"error: GET /v1/maps/{one}/graph -> 503: db down (unavailable)\n")
    assert result.stdout == "" and not out.exists()


# --------------------------------------------------------------------------- API keys

KEY = "atdn_1a2b3c4d_q7Xv2-LmN9_pRt4sWz8KbYc3HdF6gJ0aE5uIo1VxQwS"
WRONG_KEY = "atdn_ffffffff_Rk2-wQ9_zT4xLp7VbN3cHy8JdM5fGs1aE6uKo0iXqWe"


def test_api_key_option_and_environment(live_url, state, tmp_path, monkeypatch):
    state.api_keys = {KEY}
    seq = write_kitti_sequence(tmp_path, frames=4)
    result = _run("upload", "--url", live_url, "--map", "m", "--no-progress", "--api-key", KEY, str(seq))
    assert result.exit_code == 0, result.output
    monkeypatch.setenv("ATDN_API_KEY", KEY)
    result = _run("graph", "--url", live_url, "--map", "m")
    assert result.exit_code == 0, result.output
    monkeypatch.setenv("ATDN_API_KEY", WRONG_KEY)
    result = _run("export", "--url", live_url, "--map", "m", "--out", str(tmp_path / "m.zip"), "--api-key", KEY)
    assert result.exit_code == 0, result.output  # the option wins over the environment
    assert state.auth_headers == [f"Bearer {KEY}"] * state.hits.total()


@pytest.mark.parametrize("command", ["upload", "relocalize", "export", "import", "merge", "graph"])
def test_a_refused_key_is_one_red_line_for_every_command(live_url, state, tmp_path, command):
    state.api_keys = {KEY}
    seq = write_kitti_sequence(tmp_path, frames=2)
    bundle = tmp_path / "m.atdn.zip"
    bundle.write_text('{"name": "m"}')
    args = {
        "upload": ["--map", "m", "--no-progress", str(seq)],
        "relocalize": ["--map", "m", str(seq / "image_2" / "000000.png")],
        "export": ["--map", "m", "--out", str(tmp_path / "out.zip")],
        "import": [str(bundle)],
        "merge": ["--map", "m", "--source", "n"],
        "graph": ["--map", "m"],
    }[command]
    result = _run(command, "--url", live_url, "--api-key", WRONG_KEY, *args)
    assert result.exit_code == 1
    first = "POST /v1/maps/import" if command == "import" else "GET /v1/maps"
    assert result.stderr == (
        f"error: {first} -> 401: unknown API key (unauthenticated); the API key sent was atdn_ffffffff…\n"
    )
    assert result.stdout == "" and state.hits.total() == 1  # not retried, though --retries is 5


def test_a_missing_or_malformed_key_is_one_red_line(live_url, state, monkeypatch):
    state.api_keys = {KEY}
    result = _run("graph", "--url", live_url, "--map", "m")
    assert (result.exit_code, result.stderr) == (
        1,
        "error: GET /v1/maps -> 401: missing API key (unauthenticated); no API key was sent (set ATDN_API_KEY or "
        "pass one)\n",
    )
    monkeypatch.setenv("ATDN_API_KEY", f"{KEY} ")
    result = _run("graph", "--url", live_url, "--map", "m")
    assert result.exit_code == 1
    assert result.stderr.startswith("error: $ATDN_API_KEY (atdn_1a2b3c4d…) has whitespace at character 58 of 58")
    assert result.stderr.count("\n") == 1 and KEY[13:21] not in result.output
    assert state.hits.total() == 1  # the malformed key was never sent
