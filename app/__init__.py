"""The map service: the FastAPI app, its domain services, the database and the indexes."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("atdn")  # one version, pyproject.toml's; the CLI and the OpenAPI document show it
except PackageNotFoundError:  # a checkout on sys.path that was never installed
    __version__ = "0+unknown"
