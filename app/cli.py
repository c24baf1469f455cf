"""The ``atdn`` launcher: one typer app, with the command groups of each package mounted on it.

Known errors (the ``AtdnError`` tree of ``models``, the service's ``ServiceError`` and the
client's ``MapClientError``) become one clear line on stderr and exit code 1, the way evo's
launcher does it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    from sqlalchemy.orm import Session, sessionmaker

    from app.db.repositories.keys import KeyRecord

from app.core.config import Settings, VOMode
from models.cli import register as register_models

cli = typer.Typer(
    name="atdn",
    help="ATDN keyframe map database: synthetic data, networks, evaluation and the map service.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
register_models(cli)
db_app = typer.Typer(help="The service's database.", no_args_is_help=True)
cli.add_typer(db_app, name="db")
vo_app = typer.Typer(help="Run visual odometry, as the service does.", no_args_is_help=True)
cli.add_typer(vo_app, name="vo")


def _print_version(value: bool) -> None:
    if value:
        from app import __version__

        typer.echo(f"atdn {__version__}")
        raise typer.Exit()


@cli.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_print_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    pass


keys_app = typer.Typer(help="API keys (on the database ATDN_DATA_DIR / ATDN_DATABASE_URL name).", no_args_is_help=True)
cli.add_typer(keys_app, name="keys")


@cli.command("serve")
def serve(
    host: Annotated[str, typer.Option(help="Address to bind.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port to bind.")] = 8000,
    log_level: Annotated[str, typer.Option(help="uvicorn log level.")] = "info",
    insecure_dev: Annotated[
        bool, typer.Option("--insecure-dev", help="No API keys: anyone who reaches the port is an admin.")
    ] = False,
    log_format: Annotated[str, typer.Option(help="json: one JSON object a line; text: for people.")] = "json",
) -> None:
    """Run the map service under uvicorn (settings from ATDN_* variables; docs at /docs).

    API keys are required on /v1 unless --insecure-dev (or ATDN_AUTH=off); make one with
    `atdn keys create --role admin`.
    """
    import uvicorn

    from app.api.observability import configure_logging
    from app.core.config import get_settings
    from app.main import create_app

    if log_format not in ("json", "text"):
        raise typer.BadParameter(f"--log-format must be json or text, got {log_format!r}")
    settings = get_settings()
    if insecure_dev:
        settings = settings.model_copy(update={"auth": False})
    configure_logging(log_format, log_level if log_level != "trace" else "debug")
    # our request log replaces uvicorn's access log, and our handler its log config
    uvicorn.run(create_app(settings), host=host, port=port, log_level=log_level, log_config=None, access_log=False)


def _default(field: str) -> str:
    """How a command-line option that a setting backs says its default (the setting's, one place)."""
    return f"default: ATDN_{field.upper()}, else {Settings.model_fields[field].default}"


def vo_settings(
    *,
    weights: Path | None = None,
    mode: VOMode | None = None,
    flow: str | None = None,
    camera_height_m: float | None = None,
    device: str | None = None,
) -> Settings:
    """The service's settings (``ATDN_*``, then their defaults) with the options given on top."""
    given: dict[str, Any] = {
        "vo_weights": weights,
        "vo_mode": mode,
        "vo_flow": flow,
        "camera_height_m": camera_height_m,
        "device": device,
    }
    return Settings(**{k: v for k, v in given.items() if v is not None})


@vo_app.command("run")
def vo_run(
    data: Annotated[Path, typer.Option(help="KITTI-format root.")],
    sequence: Annotated[str, typer.Option(help="Sequence to run on.")],
    out: Annotated[Path, typer.Option(help="Estimated trajectory, KITTI pose file.")],
    weights: Annotated[
        Path | None, typer.Option(help="VO checkpoint (default: ATDN_VO_WEIGHTS, else the bundled one).")
    ] = None,
    mode: Annotated[VOMode | None, typer.Option(help=f"net, hybrid or geometric ({_default('vo_mode')}).")] = None,
    flow: Annotated[
        str | None, typer.Option(help="Flow estimator, e.g. dis-fine (default: ATDN_VO_FLOW, else the mode's own).")
    ] = None,
    camera_height_m: Annotated[
        float | None,
        typer.Option(help=f"Camera height above the road, geometric scale ({_default('camera_height_m')})."),
    ] = None,
    device: Annotated[str | None, typer.Option(help=f"cpu or cuda ({_default('device')}).")] = None,
) -> None:
    """Compose a sequence's trajectory with VO and write it as a KITTI pose file.

    The VO is the service's: the same settings and defaults (ATDN_VO_MODE, ATDN_VO_FLOW,
    ATDN_CAMERA_HEIGHT_M, ...), built the same way, so that its figures are the service's.
    """
    from app.services.container import build_pipeline
    from models.data.kitti import KittiSequence, write_kitti_poses
    from models.train.vo import load_grey_images

    settings = vo_settings(weights=weights, mode=mode, flow=flow, camera_height_m=camera_height_m, device=device)
    vo = build_pipeline(settings).vo
    seq = KittiSequence.open(data, sequence)
    images = load_grey_images(seq, vo.image_size, progress=True)
    traj = vo.run(images, seq.intrinsics.scaled(*vo.image_size), progress=True, times=seq.times)
    write_kitti_poses(out, traj)
    typer.echo(f"wrote {out} ({len(traj)} poses, {settings.vo_mode} mode)")


def _key_sessions() -> sessionmaker[Session]:
    from app.core.config import get_settings
    from app.db import migrate
    from app.db.engine import engine_from_settings, session_factory

    settings = get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    migrate.upgrade(settings.effective_database_url)
    return session_factory(engine_from_settings(settings))


def _key_line(k: KeyRecord) -> str:
    scope = "all maps" if k.role == "admin" else "maps " + ",".join(str(m) for m in sorted(k.map_ids))
    state = "revoked" if k.revoked else "active"
    return f"{k.id:>5}  atdn_{k.prefix}_…  {k.role:<8} {state:<8} {scope}  {k.name}"


@keys_app.command("create")
def keys_create(
    role: Annotated[str, typer.Option(help="admin: everything; vehicle: sessions, uploads, reads on its maps.")],
    map_ids: Annotated[list[int] | None, typer.Option("--map", help="A map a vehicle key may use (repeat).")] = None,
    name: Annotated[str, typer.Option(help="What the key is for.")] = "",
) -> None:
    """Make an API key. It is printed once, alone on the last line; only its hash is stored."""
    from app.services import access

    made = access.create_key(_key_sessions(), role=role, map_ids=map_ids or [], name=name)
    typer.echo(f"created: {_key_line(made.record)}", err=True)
    typer.echo(made.key)


@keys_app.command("list")
def keys_list() -> None:
    """Every key: id, shown prefix, role, state, scope (never the key)."""
    from app.services import access

    for k in access.list_keys(_key_sessions()):
        typer.echo(_key_line(k))


@keys_app.command("revoke")
def keys_revoke(key_id: Annotated[int, typer.Argument(help="The key's id (atdn keys list).")]) -> None:
    """Revoke a key: every request with it gets 401 from now on."""
    from app.services import access

    typer.echo(_key_line(access.revoke_key(_key_sessions(), key_id=key_id)))


@cli.command("worker")
def worker(
    once: Annotated[bool, typer.Option(help="Run jobs until no map has work left, then exit.")] = False,
) -> None:
    """Run the map-building worker (loop closure, pose graph, alignment) on its own process.

    It works on the database ATDN_DATABASE_URL / ATDN_DATA_DIR name, beside any number of
    `atdn serve` replicas; per-map work is claimed in the database, so workers never collide.
    """
    import logging
    import signal
    import threading

    from app.core.config import get_settings
    from app.services.container import build_services
    from app.services.mapbuilder import MapBuilder
    from app.services.replicas import ReplicaSync

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    services = build_services(get_settings())
    builder = MapBuilder(services)
    try:
        if once:
            reports = builder.run_until_idle()
            heads = 0
            while builder.train_one_head():
                heads += 1
            typer.echo(f"{len(reports)} jobs, {sum(r.keyframes for r in reports)} keyframes, {heads} heads trained")
            return
        done = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: done.set())
        # place recognition searches this process's indexes: keep them current with what the
        # `atdn serve` replicas ingest, as a replica does
        replicas = ReplicaSync(services)
        replicas.start()
        builder.start()
        done.wait()
        builder.stop()
        replicas.stop()
    finally:
        services.close()


@db_app.command("upgrade")
def db_upgrade(revision: Annotated[str, typer.Option(help="Target revision.")] = "head") -> None:
    """Run the Alembic migrations on ATDN_DATABASE_URL (or the SQLite file in ATDN_DATA_DIR)."""
    from app.core.config import get_settings
    from app.db import migrate

    settings = get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    url = settings.effective_database_url
    migrate.upgrade(url, revision)
    typer.echo(f"{migrate.current_revision(url)} at {url.split('@')[-1]}")


def _mount_client() -> None:
    try:
        from clients.cli import client_app
    except ImportError:  # the client package is optional for the server
        return
    cli.add_typer(client_app, name="client")


_mount_client()


def main() -> None:
    from models.errors import AtdnError

    known: tuple[type[BaseException], ...] = (AtdnError,)
    try:
        from app.core.errors import ServiceError

        known += (ServiceError,)
        from clients.exceptions import MapClientError

        known += (MapClientError,)
    except ImportError:
        pass
    from pydantic import ValidationError

    try:
        cli()
    except known as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        sys.exit(1)
    except ValidationError as exc:
        if exc.title != "Settings":
            raise
        for err in exc.errors():
            name = "ATDN_" + "_".join(str(part) for part in err["loc"]).upper()
            typer.secho(f"error: {name}={err.get('input')!r}: {err['msg']}", err=True, fg=typer.colors.RED)
        sys.exit(1)


if __name__ == "__main__":
    main()
