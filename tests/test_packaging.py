"""The wheel of pyproject.toml, what `pip install .` (and so the Docker image) gets: the bundled
weights, the migrations, and the client's ``py.typed`` marker, without which a type checker treats
``clients`` as untyped."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> zipfile.ZipFile:
    # built from a copy, so that setuptools' build/ and egg-info never land in the checkout
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    for package in ("models", "app", "clients", "migrations"):
        shutil.copytree(REPO / package, src / package, ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "-w",
            str(out),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    (path,) = out.glob("atdn-*.whl")
    return zipfile.ZipFile(path)


def test_the_client_package_is_typed(wheel: zipfile.ZipFile) -> None:
    assert "clients/py.typed" in wheel.namelist()


def test_the_bundled_weights_and_the_migrations_ship(wheel: zipfile.ZipFile) -> None:
    names = set(wheel.namelist())
    for weights in ("vo.pt", "mapper.pt", "manifest.json"):
        assert f"models/weights/{weights}" in names
        assert (
            wheel.getinfo(f"models/weights/{weights}").file_size
            == (REPO / "models" / "weights" / weights).stat().st_size
        )
    versions = {p.name for p in (REPO / "migrations" / "versions").glob("v*.py")}
    assert versions and {f"migrations/versions/{v}" for v in versions} <= names
    assert "migrations/env.py" in names
