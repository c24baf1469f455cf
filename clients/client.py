"""``MapClient`` and ``AsyncMapClient``: one method per endpoint of the map API, over httpx.

Both share ``BaseMapClient`` (request building, parsing, the retry policy and the upload plan)
and differ only in their I/O, as httpx's ``Client`` and ``AsyncClient`` do::

    with MapClient(base_url="http://127.0.0.1:8000") as client:
        m = client.resolve_map("campus", create=True)
        s = client.create_session(m.id, vehicle_id="car-1", camera=Camera(...))
        summary = client.upload_sequence(s, sorted(Path("00/image_2").glob("*.png")))

Tests pass ``transport=`` (``httpx.MockTransport``, ``httpx.ASGITransport`` ...) to avoid the
network. Errors are the ``clients.exceptions`` tree; retries follow ``RetryPolicy``.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Self, TypeVar, overload

import anyio
import httpx

from clients._base import (
    _CHUNK_BYTES,
    DEFAULT_BASE_URL,
    DEFAULT_TIMEOUT_S,
    BaseMapClient,
    Batch,
    Download,
    RequestSpec,
    UploadPlan,
    parse_json,
    progress_bar,
)
from clients.exceptions import (
    ConflictError,
    InFlightError,
    InputError,
    MapClientError,
    NotFoundError,
    error_for_response,
    error_for_transport,
)
from clients.schemas import (
    Camera,
    ExportFormat,
    FrameMeta,
    Health,
    IngestResult,
    Keyframe,
    KeyframePage,
    Map,
    MapGraph,
    RelocMethod,
    RelocResult,
    Session,
    TrajectoryFormat,
    TrajectoryFrame,
    UploadSummary,
    maps_from_json,
    sessions_from_json,
    trajectory_from_json,
)

__all__ = ["AsyncMapClient", "MapClient"]

_T = TypeVar("_T")
OnRetry = Callable[[MapClientError], None]


def _session_id(session: Session | int) -> int:
    return session.id if isinstance(session, Session) else session


def _find_by_name(maps: Sequence[Map], name: str) -> Map | None:
    return next((m for m in maps if m.name == name), None)


def _parse_name_or_id(name_or_id: str | int) -> tuple[str | None, int | None]:
    if isinstance(name_or_id, int):
        return None, name_or_id
    text = name_or_id.strip()
    if not text:
        raise InputError("a map name or id must not be empty")
    return text, int(text) if text.isdigit() else None


def _last_page(got: int, page_size: int, seen: int, count: int) -> bool:
    """A short page, or as many items as ``count`` (the total) says, ends a listing."""
    return got < page_size or seen >= count


def _on_retry_counter(plan: UploadPlan, bar: Any) -> OnRetry:
    def on_retry(exc: MapClientError) -> None:
        plan.retries += 1
        bar.set_postfix(keyframes=plan.keyframes_added, retries=plan.retries, refresh=False)

    return on_retry


class MapClient(BaseMapClient):
    """A blocking client of the map service.

    ``retries`` bounds the repeats of one request (so ``retries + 1`` attempts at most);
    ``backoff_s`` is the first back-off step, doubled per retry up to ``max_backoff_s``.
    ``api_key`` (default: ``$ATDN_API_KEY``; ``""`` sends none) goes on every request as
    ``Authorization: Bearer <key>``, retries and streamed downloads included; a key the service
    refuses is an ``AuthError`` (401, or 403 where its role may not do the thing), never retried.
    Only its id (``atdn_1a2b3c4d…``) ever appears in ``repr`` or a message. ``headers`` go on
    every request too.
    """

    def __init__(
        self,
        *,
        base_url: str = DEFAULT_BASE_URL,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT_S,
        transport: httpx.BaseTransport | None = None,
        api_key: str | None = None,
        retries: int = 5,
        backoff_s: float = 0.5,
        max_backoff_s: float = 8.0,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(
            base_url=base_url,
            api_key=api_key,
            retries=retries,
            backoff_s=backoff_s,
            max_backoff_s=max_backoff_s,
            headers=headers,
        )
        self._http = httpx.Client(base_url=self.base_url, timeout=timeout, transport=transport, headers=self._headers)

    # ---- lifetime

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ---- I/O

    def _attempt(self, spec: RequestSpec) -> httpx.Response:
        with ExitStack() as stack:
            request = self._build(self._http, spec, stack)
            try:
                response = self._http.send(request, stream=spec.stream)
            except httpx.TransportError as exc:
                raise error_for_transport(exc) from exc
        if response.is_error:
            try:
                response.read()
            except httpx.TransportError as exc:
                raise error_for_transport(exc) from exc
            finally:
                response.close()
            raise error_for_response(response)
        return response

    def _retrying(self, spec: RequestSpec, attempt: Callable[[], _T], on_retry: OnRetry | None) -> _T:
        retry = 0
        while True:
            try:
                return attempt()
            except MapClientError as exc:
                delay = self._retry_delay(exc, spec, retry)
                if delay is None:
                    raise
                if on_retry is not None:
                    on_retry(exc)
                retry += 1
                time.sleep(delay)

    def _send(self, spec: RequestSpec, on_retry: OnRetry | None = None) -> httpx.Response:
        return self._retrying(spec, lambda: self._attempt(spec), on_retry)

    def _download_once(self, spec: RequestSpec, download: Download) -> Path:
        try:
            response = self._attempt(spec)
            try:
                download.start(response)
                for chunk in response.iter_bytes(_CHUNK_BYTES):
                    download.write(chunk)
            except httpx.TransportError as exc:
                raise error_for_transport(exc) from exc
            finally:
                response.close()
            return download.finish()
        except BaseException:
            download.abort()
            raise

    # ---- endpoints

    def health(self) -> Health:
        return Health.from_json(parse_json(self._send(self._req_health())))

    def create_map(self, name: str, *, description: str = "") -> Map:
        return Map.from_json(parse_json(self._send(self._req_create_map(name, description))))

    def list_maps(self, *, page_size: int = 100) -> list[Map]:
        """Every map, fetched ``page_size`` at a time."""
        out: list[Map] = []
        while True:
            page, count = maps_from_json(parse_json(self._send(self._req_list_maps(len(out), page_size))))
            out.extend(page)
            if _last_page(len(page), page_size, len(out), count):
                return out

    def get_map(self, map_id: int) -> Map:
        return Map.from_json(parse_json(self._send(self._req_get_map(map_id))))

    def delete_map(self, map_id: int) -> None:
        self._send(self._req_delete_map(map_id))

    def graph(self, map_id: int) -> MapGraph:
        """The map's pose graph: its keyframes as nodes (map-frame poses), every stored edge
        (odometry, loop, inter-session, with status and noise model) and its components."""
        return MapGraph.from_json(parse_json(self._send(self._req_graph(map_id))))

    def merge_maps(self, target_map_id: int, *, source_map_id: int) -> Map:
        """Merge map ``source_map_id`` into ``target_map_id`` and return the target afterwards.

        The service searches every source keyframe among the target's (cross-map place
        recognition), verifies the matches geometrically and for temporal consistency, moves
        the source's sessions, keyframes and edges into the target (keyframe ids are kept),
        stores the verified matches as inter-session edges, runs one pose-graph optimisation
        and removes the source map. It can take a while on large maps: give the client a
        ``timeout`` to match.

        Raises ``ConflictError`` when no verified overlap is found and nothing changed (the
        service answers the same when the maps' encoders differ or one has no keyframes; its
        ``detail`` says which), ``ValidationError`` for a map merged into itself and
        ``NotFoundError`` when either map is missing. It is not retried after a lost answer
        (``TransportError``): the merge may have happened, which a 404 from
        ``get_map(source_map_id)`` then shows.
        """
        spec = self._req_merge(target_map_id, source_map_id)
        return Map.from_json(parse_json(self._send(spec)))

    def resolve_map(self, name_or_id: str | int, *, create: bool = False, description: str = "") -> Map:
        """The map with this id (an int or a string of digits) or, failing that, this name.

        With ``create``, a missing name is created (a concurrent creator's map is returned).
        Raises ``NotFoundError`` for a missing id, ``InputError`` for a missing name.
        """
        name, map_id = _parse_name_or_id(name_or_id)
        if map_id is not None:
            try:
                return self.get_map(map_id)
            except NotFoundError:
                if name is None:
                    raise
        assert name is not None
        maps = self.list_maps()
        if (found := _find_by_name(maps, name)) is not None:
            return found
        if not create:
            raise InputError(f"no map named {name!r} (the service has {len(maps)} maps)")
        try:
            return self.create_map(name, description=description)
        except ConflictError:
            if (found := _find_by_name(self.list_maps(), name)) is not None:
                return found
            raise

    def create_session(self, map_id: int, *, vehicle_id: str, camera: Camera) -> Session:
        return Session.from_json(parse_json(self._send(self._req_create_session(map_id, vehicle_id, camera))))

    def get_session(self, session_id: int) -> Session:
        return Session.from_json(parse_json(self._send(self._req_get_session(session_id))))

    def list_sessions(self, map_id: int, *, page_size: int = 100) -> list[Session]:
        """Every session of the map, by id, fetched ``page_size`` at a time."""
        out: list[Session] = []
        while True:
            spec = self._req_list_sessions(map_id, len(out), page_size)
            page, count = sessions_from_json(parse_json(self._send(spec)))
            out.extend(page)
            if _last_page(len(page), page_size, len(out), count):
                return out

    def upload_frames(
        self,
        session_id: int,
        images: Sequence[bytes | Path],
        frames_meta: Sequence[FrameMeta],
        *,
        idempotency_key: str | None = None,
    ) -> IngestResult:
        """Send one batch; with an ``idempotency_key`` it is also retried (the service replays)."""
        spec = self._req_upload_frames(session_id, images, frames_meta, idempotency_key)
        return IngestResult.from_json(parse_json(self._send(spec)))

    @overload
    def trajectory(self, session_id: int, format: Literal["json"] = "json") -> tuple[TrajectoryFrame, ...]: ...
    @overload
    def trajectory(self, session_id: int, format: Literal["kitti", "tum"]) -> str: ...
    def trajectory(self, session_id: int, format: TrajectoryFormat = "json") -> tuple[TrajectoryFrame, ...] | str:
        """Every frame's pose: parsed for ``json``, the file's text for ``kitti`` and ``tum``."""
        response = self._send(self._req_trajectory(session_id, format))
        return trajectory_from_json(parse_json(response)) if format == "json" else response.text

    def keyframes(self, map_id: int, *, offset: int = 0, limit: int = 100) -> KeyframePage:
        response = self._send(self._req_keyframes(map_id, offset, limit))
        return KeyframePage.from_json(parse_json(response), offset=offset, limit=limit)

    def iter_keyframes(self, map_id: int, *, page_size: int = 100) -> Iterator[Keyframe]:
        """Every keyframe of the map, page by page."""
        offset = 0
        while True:
            page = self.keyframes(map_id, offset=offset, limit=page_size)
            yield from page.data
            offset += len(page.data)
            if _last_page(len(page.data), page_size, offset, page.count):
                return

    def keyframe_image(self, keyframe_id: int) -> bytes:
        """The keyframe's JPEG bytes."""
        return self._send(self._req_keyframe_image(keyframe_id)).content

    def relocalize(
        self,
        map_id: int,
        image: bytes | Path,
        *,
        k: int = 5,
        method: RelocMethod = "loose",
        camera: Camera | None = None,
    ) -> RelocResult:
        """Locate a query image among the map's keyframes (``camera``: its intrinsics, if they
        differ from the map's sessions')."""
        spec = self._req_relocalize(map_id, image, k, method, camera)
        return RelocResult.from_json(parse_json(self._send(spec)))

    @overload
    def export_map(self, map_id: int, format: ExportFormat = "bundle", *, dest: None = None) -> bytes: ...
    @overload
    def export_map(self, map_id: int, format: ExportFormat = "bundle", *, dest: str | Path) -> Path: ...
    def export_map(
        self, map_id: int, format: ExportFormat = "bundle", *, dest: str | Path | None = None
    ) -> Path | bytes:
        """The map's export: streamed to ``dest`` (a file, or a folder to take the service's file
        name) and its path returned, or its bytes when ``dest`` is None. A broken download is
        retried from the start and never leaves a partial file under the final name."""
        if dest is None:
            return self._send(self._req_export(map_id, format, stream=False)).content
        spec = self._req_export(map_id, format, stream=True)
        target = Path(dest)
        return self._retrying(
            spec, lambda: self._download_once(spec, Download(target, map_id=map_id, format=format)), None
        )

    def import_map(self, bundle: str | Path | bytes, *, name: str | None = None) -> Map:
        """Create a map from an exported bundle (a file path, streamed, or the bytes), named
        ``name`` or, by default, as the bundle says."""
        spec = self._req_import(bundle if isinstance(bundle, bytes) else Path(bundle), name)
        return Map.from_json(parse_json(self._send(spec)))

    # ---- uploading a whole sequence

    def upload_sequence(
        self,
        session: Session | int,
        image_paths: Sequence[str | Path],
        *,
        batch_size: int = 16,
        timestamps: Sequence[float] | None = None,
        first_index: int = 0,
        progress: bool = True,
    ) -> UploadSummary:
        """Upload ``image_paths`` (frame ``first_index + j`` is ``image_paths[j]``) in batches.

        Resumes at the session's ``next_index``. Each batch carries an Idempotency-Key derived
        from (session, first index, content), so a batch retried after a lost answer is
        replayed by the service, not stored twice; a 409 that the session's ``next_index``
        explains (the batch was stored, its answer lost and not replayable) skips what is
        stored. Timestamps default to 10 Hz (0.1 s per index).
        """
        sid = _session_id(session)
        plan = UploadPlan(
            self.get_session(sid),
            image_paths,
            batch_size=batch_size,
            timestamps=timestamps,
            first_index=first_index,
        )
        with progress_bar(plan, progress) as bar:
            on_retry = _on_retry_counter(plan, bar)
            while (batch := plan.next_batch()) is not None:
                before = plan.position
                try:
                    result = self._upload_batch(sid, batch, on_retry)
                except ConflictError as exc:
                    if isinstance(exc, InFlightError):
                        raise
                    plan.resync(exc, self._fetch_session(sid, on_retry))
                else:
                    plan.committed(batch, result)
                bar.update(plan.position - before)
                bar.set_postfix(keyframes=plan.keyframes_added, retries=plan.retries, refresh=False)
        return plan.summary(self._fetch_session(sid, on_retry) if plan.recovered else None)

    def _upload_batch(self, session_id: int, batch: Batch, on_retry: OnRetry) -> IngestResult:
        spec = self._req_upload_frames(session_id, batch.images, batch.metas, batch.key, batch.names)
        return IngestResult.from_json(parse_json(self._send(spec, on_retry)))

    def _fetch_session(self, session_id: int, on_retry: OnRetry) -> Session:
        return Session.from_json(parse_json(self._send(self._req_get_session(session_id), on_retry)))


class AsyncMapClient(BaseMapClient):
    """The ``async`` twin of ``MapClient``: the same methods and arguments, awaited."""

    def __init__(
        self,
        *,
        base_url: str = DEFAULT_BASE_URL,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT_S,
        transport: httpx.AsyncBaseTransport | None = None,
        api_key: str | None = None,
        retries: int = 5,
        backoff_s: float = 0.5,
        max_backoff_s: float = 8.0,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(
            base_url=base_url,
            api_key=api_key,
            retries=retries,
            backoff_s=backoff_s,
            max_backoff_s=max_backoff_s,
            headers=headers,
        )
        self._http = httpx.AsyncClient(
            base_url=self.base_url, timeout=timeout, transport=transport, headers=self._headers
        )

    # ---- lifetime

    async def close(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    # ---- I/O

    async def _attempt(self, spec: RequestSpec) -> httpx.Response:
        with ExitStack() as stack:
            request = self._build(self._http, spec, stack)
            try:
                response = await self._http.send(request, stream=spec.stream)
            except httpx.TransportError as exc:
                raise error_for_transport(exc) from exc
        if response.is_error:
            try:
                await response.aread()
            except httpx.TransportError as exc:
                raise error_for_transport(exc) from exc
            finally:
                await response.aclose()
            raise error_for_response(response)
        return response

    async def _retrying(self, spec: RequestSpec, attempt: Callable[[], Awaitable[_T]], on_retry: OnRetry | None) -> _T:
        retry = 0
        while True:
            try:
                return await attempt()
            except MapClientError as exc:
                delay = self._retry_delay(exc, spec, retry)
                if delay is None:
                    raise
                if on_retry is not None:
                    on_retry(exc)
                retry += 1
                await anyio.sleep(delay)

    async def _send(self, spec: RequestSpec, on_retry: OnRetry | None = None) -> httpx.Response:
        return await self._retrying(spec, lambda: self._attempt(spec), on_retry)

    async def _download_once(self, spec: RequestSpec, download: Download) -> Path:
        # File writes stay synchronous: chunks are 64 KiB, far below what would stall a loop.
        try:
            response = await self._attempt(spec)
            try:
                download.start(response)
                async for chunk in response.aiter_bytes(_CHUNK_BYTES):
                    download.write(chunk)
            except httpx.TransportError as exc:
                raise error_for_transport(exc) from exc
            finally:
                await response.aclose()
            return download.finish()
        except BaseException:
            download.abort()
            raise

    # ---- endpoints

    async def health(self) -> Health:
        return Health.from_json(parse_json(await self._send(self._req_health())))

    async def create_map(self, name: str, *, description: str = "") -> Map:
        return Map.from_json(parse_json(await self._send(self._req_create_map(name, description))))

    async def list_maps(self, *, page_size: int = 100) -> list[Map]:
        """See ``MapClient.list_maps``."""
        out: list[Map] = []
        while True:
            page, count = maps_from_json(parse_json(await self._send(self._req_list_maps(len(out), page_size))))
            out.extend(page)
            if _last_page(len(page), page_size, len(out), count):
                return out

    async def get_map(self, map_id: int) -> Map:
        return Map.from_json(parse_json(await self._send(self._req_get_map(map_id))))

    async def delete_map(self, map_id: int) -> None:
        await self._send(self._req_delete_map(map_id))

    async def graph(self, map_id: int) -> MapGraph:
        """See ``MapClient.graph``."""
        return MapGraph.from_json(parse_json(await self._send(self._req_graph(map_id))))

    async def merge_maps(self, target_map_id: int, *, source_map_id: int) -> Map:
        """See ``MapClient.merge_maps``."""
        spec = self._req_merge(target_map_id, source_map_id)
        return Map.from_json(parse_json(await self._send(spec)))

    async def resolve_map(self, name_or_id: str | int, *, create: bool = False, description: str = "") -> Map:
        """See ``MapClient.resolve_map``."""
        name, map_id = _parse_name_or_id(name_or_id)
        if map_id is not None:
            try:
                return await self.get_map(map_id)
            except NotFoundError:
                if name is None:
                    raise
        assert name is not None
        maps = await self.list_maps()
        if (found := _find_by_name(maps, name)) is not None:
            return found
        if not create:
            raise InputError(f"no map named {name!r} (the service has {len(maps)} maps)")
        try:
            return await self.create_map(name, description=description)
        except ConflictError:
            if (found := _find_by_name(await self.list_maps(), name)) is not None:
                return found
            raise

    async def create_session(self, map_id: int, *, vehicle_id: str, camera: Camera) -> Session:
        spec = self._req_create_session(map_id, vehicle_id, camera)
        return Session.from_json(parse_json(await self._send(spec)))

    async def get_session(self, session_id: int) -> Session:
        return Session.from_json(parse_json(await self._send(self._req_get_session(session_id))))

    async def list_sessions(self, map_id: int, *, page_size: int = 100) -> list[Session]:
        """See ``MapClient.list_sessions``."""
        out: list[Session] = []
        while True:
            spec = self._req_list_sessions(map_id, len(out), page_size)
            page, count = sessions_from_json(parse_json(await self._send(spec)))
            out.extend(page)
            if _last_page(len(page), page_size, len(out), count):
                return out

    async def upload_frames(
        self,
        session_id: int,
        images: Sequence[bytes | Path],
        frames_meta: Sequence[FrameMeta],
        *,
        idempotency_key: str | None = None,
    ) -> IngestResult:
        """See ``MapClient.upload_frames``."""
        spec = self._req_upload_frames(session_id, images, frames_meta, idempotency_key)
        return IngestResult.from_json(parse_json(await self._send(spec)))

    @overload
    async def trajectory(self, session_id: int, format: Literal["json"] = "json") -> tuple[TrajectoryFrame, ...]: ...
    @overload
    async def trajectory(self, session_id: int, format: Literal["kitti", "tum"]) -> str: ...
    async def trajectory(self, session_id: int, format: TrajectoryFormat = "json") -> tuple[TrajectoryFrame, ...] | str:
        """See ``MapClient.trajectory``."""
        response = await self._send(self._req_trajectory(session_id, format))
        return trajectory_from_json(parse_json(response)) if format == "json" else response.text

    async def keyframes(self, map_id: int, *, offset: int = 0, limit: int = 100) -> KeyframePage:
        response = await self._send(self._req_keyframes(map_id, offset, limit))
        return KeyframePage.from_json(parse_json(response), offset=offset, limit=limit)

    async def iter_keyframes(self, map_id: int, *, page_size: int = 100) -> AsyncIterator[Keyframe]:
        """See ``MapClient.iter_keyframes``."""
        offset = 0
        while True:
            page = await self.keyframes(map_id, offset=offset, limit=page_size)
            for keyframe in page.data:
                yield keyframe
            offset += len(page.data)
            if _last_page(len(page.data), page_size, offset, page.count):
                return

    async def keyframe_image(self, keyframe_id: int) -> bytes:
        return (await self._send(self._req_keyframe_image(keyframe_id))).content

    async def relocalize(
        self,
        map_id: int,
        image: bytes | Path,
        *,
        k: int = 5,
        method: RelocMethod = "loose",
        camera: Camera | None = None,
    ) -> RelocResult:
        """See ``MapClient.relocalize``."""
        spec = self._req_relocalize(map_id, image, k, method, camera)
        return RelocResult.from_json(parse_json(await self._send(spec)))

    @overload
    async def export_map(self, map_id: int, format: ExportFormat = "bundle", *, dest: None = None) -> bytes: ...
    @overload
    async def export_map(self, map_id: int, format: ExportFormat = "bundle", *, dest: str | Path) -> Path: ...
    async def export_map(
        self, map_id: int, format: ExportFormat = "bundle", *, dest: str | Path | None = None
    ) -> Path | bytes:
        """See ``MapClient.export_map``."""
        if dest is None:
            return (await self._send(self._req_export(map_id, format, stream=False))).content
        spec = self._req_export(map_id, format, stream=True)
        target = Path(dest)
        return await self._retrying(
            spec, lambda: self._download_once(spec, Download(target, map_id=map_id, format=format)), None
        )

    async def import_map(self, bundle: str | Path | bytes, *, name: str | None = None) -> Map:
        """See ``MapClient.import_map``."""
        spec = self._req_import(bundle if isinstance(bundle, bytes) else Path(bundle), name)
        return Map.from_json(parse_json(await self._send(spec)))

    # ---- uploading a whole sequence

    async def upload_sequence(
        self,
        session: Session | int,
        image_paths: Sequence[str | Path],
        *,
        batch_size: int = 16,
        timestamps: Sequence[float] | None = None,
        first_index: int = 0,
        progress: bool = True,
    ) -> UploadSummary:
        """See ``MapClient.upload_sequence``."""
        sid = _session_id(session)
        plan = UploadPlan(
            await self.get_session(sid),
            image_paths,
            batch_size=batch_size,
            timestamps=timestamps,
            first_index=first_index,
        )
        with progress_bar(plan, progress) as bar:
            on_retry = _on_retry_counter(plan, bar)
            while (batch := plan.next_batch()) is not None:
                before = plan.position
                try:
                    result = await self._upload_batch(sid, batch, on_retry)
                except ConflictError as exc:
                    if isinstance(exc, InFlightError):
                        raise
                    plan.resync(exc, await self._fetch_session(sid, on_retry))
                else:
                    plan.committed(batch, result)
                bar.update(plan.position - before)
                bar.set_postfix(keyframes=plan.keyframes_added, retries=plan.retries, refresh=False)
        return plan.summary(await self._fetch_session(sid, on_retry) if plan.recovered else None)

    async def _upload_batch(self, session_id: int, batch: Batch, on_retry: OnRetry) -> IngestResult:
        spec = self._req_upload_frames(session_id, batch.images, batch.metas, batch.key, batch.names)
        return IngestResult.from_json(parse_json(await self._send(spec, on_retry)))

    async def _fetch_session(self, session_id: int, on_retry: OnRetry) -> Session:
        return Session.from_json(parse_json(await self._send(self._req_get_session(session_id), on_retry)))
