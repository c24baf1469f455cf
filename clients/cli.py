"""``atdn client ...``: the vehicle's commands, each a thin shell over a ``clients`` call.

Mount with ``cli.add_typer(client_app, name="client")``. Known client errors (the
``MapClientError`` tree, a refused API key included) become one red line on stderr and exit
code 1; the commands handle that themselves, so the group behaves the same mounted or run alone
(``python -m clients.cli``). Every command takes ``--api-key`` (default: ``$ATDN_API_KEY``).
"""

from __future__ import annotations

import dataclasses
import json
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from clients._base import DEFAULT_BASE_URL
from clients._keys import API_KEY_ENV
from clients.client import MapClient
from clients.exceptions import MapClientError

client_app = typer.Typer(
    help="Talk to a map service: upload a drive, relocalize an image, export, import and merge maps.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

UrlOpt = Annotated[str, typer.Option("--url", envvar="ATDN_URL", help="Base URL of the map service.")]
MapOpt = Annotated[str, typer.Option("--map", help="Map name, or numeric id.")]
ApiKeyOpt = Annotated[
    str | None,
    # Not typer's envvar=: the client reads the variable itself, and names it when it is malformed.
    typer.Option("--api-key", help=f"API key, sent as a bearer token (default: ${API_KEY_ENV}).", show_default=False),
]
TimeoutOpt = Annotated[float, typer.Option("--timeout", help="Seconds to wait for each answer.")]
RetriesOpt = Annotated[int, typer.Option("--retries", help="Retries of a failed request that is safe to repeat.")]


class Method(StrEnum):
    loose = "loose"
    tight = "tight"


class ExportFormatChoice(StrEnum):
    bundle = "bundle"
    kitti = "kitti"
    tum = "tum"
    json = "json"
    colmap = "colmap"


@contextmanager
def _client(url: str, api_key: str | None, timeout: float, retries: int) -> Iterator[MapClient]:
    """A client whose known errors end the command with one red line and exit code 1."""
    try:
        with MapClient(base_url=url, api_key=api_key, timeout=timeout, retries=retries) as client:
            yield client
    except MapClientError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        raise typer.Exit(1) from None


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(dataclasses.asdict(value), default=str))


@client_app.command("upload")
def upload(
    sequence: Annotated[Path, typer.Argument(help="A KITTI-format sequence folder, ROOT/sequences/NN.")],
    map_: MapOpt,
    url: UrlOpt = DEFAULT_BASE_URL,
    vehicle: Annotated[str | None, typer.Option("--vehicle", help="Vehicle id (default: this host's name).")] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, help="Frames per request.")] = 16,
    session: Annotated[
        int | None, typer.Option("--session", help="Resume this session instead of creating one.")
    ] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    api_key: ApiKeyOpt = None,
    timeout: TimeoutOpt = 60.0,
    retries: RetriesOpt = 5,
) -> None:
    """Upload a drive: find or create the map, create (or resume) a session, send every frame."""
    from clients.kitti import upload_kitti_sequence

    with _client(url, api_key, timeout, retries) as client:
        done = upload_kitti_sequence(
            client,
            sequence,
            map_name_or_id=map_,
            vehicle_id=vehicle or socket.gethostname(),
            batch_size=batch_size,
            session_id=session,
            progress=progress,
        )
    s = done.summary
    typer.echo(
        f"map {done.map.name!r} (id {done.map.id}), session {s.session_id}: sent {s.frames_sent} frames "
        f"in {s.batches} batches ({s.keyframes_added} keyframes, {s.retries} retries, {s.frames_skipped} already "
        f"stored) in {s.seconds:.1f} s, {s.frames_per_s:.1f} frames/s; next index {s.next_index}"
    )


@client_app.command("relocalize")
def relocalize(
    image: Annotated[Path, typer.Argument(help="The query image (PNG or JPEG).")],
    map_: MapOpt,
    url: UrlOpt = DEFAULT_BASE_URL,
    k: Annotated[int, typer.Option("--k", min=1, help="Candidate keyframes to consider.")] = 5,
    method: Annotated[Method, typer.Option("--method", help="Relocalization method.")] = Method.loose,
    api_key: ApiKeyOpt = None,
    timeout: TimeoutOpt = 60.0,
    retries: RetriesOpt = 5,
) -> None:
    """Locate an image in a map; prints the answer as JSON."""
    with _client(url, api_key, timeout, retries) as client:
        the_map = client.resolve_map(map_)
        result = client.relocalize(the_map.id, image, k=k, method="tight" if method is Method.tight else "loose")
    typer.echo(json.dumps(_jsonable(result), indent=2))


@client_app.command("export")
def export(
    map_: MapOpt,
    out: Annotated[Path, typer.Option("--out", help="File to write, or a folder to use the service's file name.")],
    url: UrlOpt = DEFAULT_BASE_URL,
    format: Annotated[ExportFormatChoice, typer.Option("--format", help="What to export.")] = ExportFormatChoice.bundle,
    api_key: ApiKeyOpt = None,
    timeout: TimeoutOpt = 300.0,
    retries: RetriesOpt = 5,
) -> None:
    """Download a map's export, streamed to a file."""
    with _client(url, api_key, timeout, retries) as client:
        the_map = client.resolve_map(map_)
        path = client.export_map(the_map.id, format.value, dest=out)
    typer.echo(f"wrote {path} ({path.stat().st_size} bytes)")


@client_app.command("import")
def import_(
    bundle: Annotated[Path, typer.Argument(help="A map bundle written by `export --format bundle`.")],
    url: UrlOpt = DEFAULT_BASE_URL,
    name: Annotated[str | None, typer.Option("--name", help="Name of the new map (default: the bundle's).")] = None,
    api_key: ApiKeyOpt = None,
    timeout: TimeoutOpt = 300.0,
    retries: RetriesOpt = 5,
) -> None:
    """Create a map from an exported bundle."""
    with _client(url, api_key, timeout, retries) as client:
        the_map = client.import_map(bundle, name=name)
    typer.echo(f"imported map {the_map.name!r} (id {the_map.id}): {the_map.keyframe_count} keyframes")


@client_app.command("merge")
def merge(
    map_: Annotated[str, typer.Option("--map", help="The map to merge into (it is kept): name, or numeric id.")],
    source: Annotated[str, typer.Option("--source", help="The map merged in, then removed: name, or numeric id.")],
    url: UrlOpt = DEFAULT_BASE_URL,
    api_key: ApiKeyOpt = None,
    timeout: TimeoutOpt = 600.0,
    retries: RetriesOpt = 5,
) -> None:
    """Merge one map into another where they overlap; refused (nothing changes) where they do not."""
    with _client(url, api_key, timeout, retries) as client:
        target = client.resolve_map(map_)
        src = client.resolve_map(source)
        merged = client.merge_maps(target.id, source_map_id=src.id)
    typer.echo(
        f"merged map {src.name!r} (id {src.id}) into {merged.name!r} (id {merged.id}): {merged.session_count} "
        f"sessions, {merged.keyframe_count} keyframes, {merged.components} components, {merged.loop_edges} loop edges"
    )


@client_app.command("graph")
def graph(
    map_: MapOpt,
    url: UrlOpt = DEFAULT_BASE_URL,
    out: Annotated[
        Path | None, typer.Option("--out", help="File to write the JSON to (default: stdout).", show_default=False)
    ] = None,
    api_key: ApiKeyOpt = None,
    timeout: TimeoutOpt = 120.0,
    retries: RetriesOpt = 5,
) -> None:
    """A map's pose graph (nodes, edges, components) as JSON."""
    with _client(url, api_key, timeout, retries) as client:
        the_graph = client.graph(client.resolve_map(map_).id)
    text = json.dumps(_jsonable(the_graph), indent=2)
    if out is None:
        typer.echo(text)
        return
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    except OSError as exc:
        typer.secho(f"error: {out}: cannot write ({exc.strerror})", err=True, fg=typer.colors.RED)
        raise typer.Exit(1) from None
    typer.echo(
        f"wrote {out}: {len(the_graph.nodes)} nodes, {len(the_graph.edges)} edges, "
        f"{len(the_graph.components)} components (revision {the_graph.revision})"
    )


if __name__ == "__main__":
    client_app()
