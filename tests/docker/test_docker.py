"""docker/: the compose file, and the image's entrypoint against a real Postgres.

This machine (and CI's) has the Docker client but no daemon, so the entrypoint runs here
outside Docker, with the checkout's ``atdn``: it migrates a fresh database, then becomes its
command. Where a daemon and an image built from docker/Dockerfile exist, name the image in
``ATDN_TEST_DOCKER_IMAGE`` and the last test runs it (host network, loopback only).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from importlib.metadata import version
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml

from app.core.config import Settings
from app.db import migrate
from tests.utils.db import (
    create_postgres_database,
    drop_postgres_database,
    postgres_unavailable_reason,
    postgres_url,
)

REPO = Path(__file__).resolve().parents[2]
ENTRYPOINT = REPO / "docker" / "entrypoint.sh"
COMPOSE = REPO / "docker" / "compose.yml"


@pytest.fixture
def database() -> Iterator[str]:
    """A fresh, unmigrated Postgres database (skipped, saying why, with no server; failed in CI)."""
    reason = postgres_unavailable_reason()
    if reason is not None:
        if Settings().require_postgres:
            pytest.fail(f"ATDN_REQUIRE_POSTGRES is set but {reason}")
        pytest.skip(f"Postgres test skipped: {reason}")
    name = create_postgres_database()
    try:
        yield postgres_url(name)
    finally:
        drop_postgres_database(name)


def _env(database_url: str, data_dir: Path, **more: str) -> dict[str, str]:
    """The environment of a container of docker/compose.yml, with the checkout's atdn on PATH."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ATDN_")}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.update(ATDN_DATABASE_URL=database_url, ATDN_DATA_DIR=str(data_dir), ATDN_WORKER="false", **more)
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_for_health(url: str, alive: Any, timeout_s: float = 180.0) -> httpx.Response:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert alive(), "the service exited before it answered /health"
        try:
            r = httpx.get(f"{url}/health", timeout=5)
            if r.status_code == 200:
                return r
        except httpx.TransportError:
            pass
        time.sleep(0.5)
    raise AssertionError(f"{url}/health did not answer within {timeout_s} s")


# --------------------------------------------------------------------------- compose


def _compose() -> list[str] | None:
    """The compose command: the docker CLI's plugin, else the standalone docker-compose."""
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        return [docker, "compose"]
    standalone = shutil.which("docker-compose")
    return [standalone] if standalone else None


def _published(ports: list[Any]) -> set[tuple[str, str]]:
    # compose v2 prints the long syntax, v1 the short one
    out = set()
    for p in ports:
        if isinstance(p, dict):
            out.add((str(p["published"]), str(p["target"])))
        else:
            host, _, target = str(p).rpartition(":")
            out.add((host.rpartition(":")[2], target.split("/")[0]))
    return out


def _mounts(volumes: list[Any]) -> set[tuple[str, str]]:
    out = set()
    for v in volumes:
        if isinstance(v, dict):
            out.add((v["source"], v["target"]))
        else:
            source, target = str(v).split(":")[:2]
            out.add((source, target))
    return out


def test_the_compose_file_is_valid_compose() -> None:
    compose = _compose()
    if compose is None:
        pytest.skip(
            "neither the `docker compose` plugin nor `docker-compose` is installed (apt-get install docker-compose)"
        )
    env = {**os.environ, "POSTGRES_PASSWORD": "s3cret", "ATDN_PORT": "18000"}
    r = subprocess.run([*compose, "-f", str(COMPOSE), "config"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    config = yaml.safe_load(r.stdout)
    services = config["services"]
    assert set(services) == {"postgres", "api", "worker"}
    assert set(config["volumes"]) == {"postgres-data", "atdn-data"}
    for name, service in services.items():
        assert service["healthcheck"]["test"], f"{name} has no health check"
        assert service["restart"] == "unless-stopped"
    assert ("postgres-data", "/var/lib/postgresql/data") in _mounts(services["postgres"]["volumes"])

    api, worker = services["api"], services["worker"]
    assert api["command"][:2] == ["atdn", "serve"] and worker["command"] == ["atdn", "worker"]
    assert "/health" in " ".join(api["healthcheck"]["test"])
    assert _published(api["ports"]) == {("18000", "8000")}
    for service in (api, worker):
        assert service["build"]["dockerfile"] == "docker/Dockerfile"
        assert Path(service["build"]["context"]).resolve() == REPO
        assert ("atdn-data", "/data") in _mounts(service["volumes"])
        env_of = service["environment"]
        assert env_of["ATDN_DATABASE_URL"] == "postgresql+psycopg://atdn:s3cret@postgres:5432/atdn"
        # keys on; the worker in its own container, not inside the service
        assert (env_of["ATDN_AUTH"], env_of["ATDN_WORKER"], env_of["ATDN_DATA_DIR"]) == ("true", "false", "/data")
        # every variable the file sets is a setting of the service (a typo would be ignored silently)
        assert {k.removeprefix("ATDN_").lower() for k in env_of} <= set(Settings.model_fields)
    assert api["depends_on"]["postgres"]["condition"] == "service_healthy"
    # the worker starts once the service is healthy: by then its entrypoint has migrated the database
    assert worker["depends_on"]["api"]["condition"] == "service_healthy"


# --------------------------------------------------------------------------- the entrypoint, outside Docker


def test_the_entrypoint_migrates_a_fresh_database_then_runs_its_command(database: str, tmp_path: Path) -> None:
    assert os.access(ENTRYPOINT, os.X_OK), "the image's ENTRYPOINT runs the script itself: it must be executable"
    assert migrate.current_revision(database) is None
    env = _env(database, tmp_path / "data")
    for _ in range(2):  # the second start finds the database migrated already
        r = subprocess.run(["sh", str(ENTRYPOINT), "atdn", "--version"], env=env, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip().splitlines()[-1] == f"atdn {version('atdn')}"
        assert migrate.current_revision(database) == migrate.head_revision()


def test_the_entrypoint_serves_as_pid_of_its_command_and_stops_on_sigterm(database: str, tmp_path: Path) -> None:
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    command = ["sh", str(ENTRYPOINT), "atdn", "serve", "--host", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(
        command, env=_env(database, tmp_path / "data"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    try:
        health = _wait_for_health(url, lambda: proc.poll() is None).json()
        assert health["database"] == "postgresql" and health["worker"] == "external"
        assert migrate.current_revision(database) == migrate.head_revision()
        # the shell exec'd the server: the process the container would signal is uvicorn itself
        cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes().split(b"\0")
        assert b"serve" in cmdline and not any(part.endswith(b"entrypoint.sh") for part in cmdline)
        r = httpx.get(f"{url}/v1/maps", timeout=10)
        assert r.status_code == 401  # API keys are on unless said otherwise
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=60)
        log = proc.stderr.read() if proc.stderr else ""
        # a graceful stop: uvicorn finishes the lifespan (indexes saved), then re-raises the signal
        assert "Application shutdown complete" in log and code in (0, -signal.SIGTERM), (code, log[-2000:])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_the_entrypoint_gives_up_on_a_database_that_never_answers(tmp_path: Path) -> None:
    env = _env("postgresql+psycopg://postgres@127.0.0.1:1/nothing", tmp_path / "data")
    env.update(PRESTART_TRIES="2", PRESTART_WAIT_S="0")
    marker = tmp_path / "ran"
    r = subprocess.run(
        ["sh", str(ENTRYPOINT), "touch", str(marker)], env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 1
    assert "retrying" in r.stderr and "giving up" in r.stderr
    assert not marker.exists(), "the command ran on a database that was never migrated"


# --------------------------------------------------------------------------- the image, where a daemon is


def _docker(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)


def test_the_image_migrates_serves_and_runs_the_worker(database: str) -> None:
    image = os.environ.get("ATDN_TEST_DOCKER_IMAGE")
    if not image:
        pytest.skip("no image to test: build docker/Dockerfile and name it in ATDN_TEST_DOCKER_IMAGE (needs a daemon)")
    if shutil.which("docker") is None or _docker("info").returncode != 0:
        pytest.skip(f"ATDN_TEST_DOCKER_IMAGE={image} is set but no Docker daemon answers")
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = ["-e", f"ATDN_DATABASE_URL={database}", "-e", "ATDN_WORKER=false"]
    # the host's network, to reach the local Postgres; the service listens on loopback only
    run = _docker(
        "run", "-d", "--network", "host", *env, image, "atdn", "serve", "--host", "127.0.0.1", "--port", str(port)
    )
    assert run.returncode == 0, run.stderr
    container = run.stdout.strip()
    try:
        running = lambda: _docker("inspect", "-f", "{{.State.Running}}", container).stdout.strip() == "true"  # noqa: E731
        assert _wait_for_health(url, running).json()["database"] == "postgresql"
        assert _docker("exec", container, "id", "-u").stdout.strip() == "10001"  # not root
        weights = (
            "from app.services.pipeline import DEFAULT_WEIGHTS_DIR as d; print(sorted(p.name for p in d.iterdir()))"
        )
        assert "'vo.pt'" in _docker("exec", container, "python", "-c", weights).stdout
        assert httpx.get(f"{url}/v1/maps", timeout=10).status_code == 401
        # the first key, as the compose file's header says to make it
        made = _docker("exec", container, "atdn", "keys", "create", "--role", "admin", "--name", "ops")
        assert made.returncode == 0, made.stderr
        key = made.stdout.strip().splitlines()[-1]
        assert httpx.get(f"{url}/v1/maps", headers={"Authorization": f"Bearer {key}"}, timeout=10).status_code == 200
        assert _docker("stop", "-t", "60", container).returncode == 0  # SIGTERM, then SIGKILL after 60 s
        assert _docker("inspect", "-f", "{{.State.ExitCode}}", container).stdout.strip() in ("0", "143")
        assert "Application shutdown complete" in _docker("logs", container).stderr
        worker = _docker("run", "--rm", "--network", "host", *env, image, "atdn", "worker", "--once", timeout=300)
        assert worker.returncode == 0, worker.stderr
        assert "jobs" in worker.stdout
    finally:
        _docker("rm", "-f", container)
