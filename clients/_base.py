"""What the sync and the async client share: request building, response parsing, the retry
policy, downloads to a file and the batch plan of ``upload_sequence``. Only I/O lives in
``clients.client``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import random
import re
import time
from collections.abc import Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import httpx

from clients._keys import API_KEY_ENV, api_key_from_env, key_problem, redact_api_key
from clients.exceptions import (
    ConflictError,
    ConnectError,
    InFlightError,
    InputError,
    MapClientError,
    RateLimitError,
    ResponseFormatError,
    ServerError,
)
from clients.schemas import (
    Camera,
    ExportFormat,
    FrameMeta,
    FrameResult,
    IngestResult,
    Session,
    TrajectoryFormat,
    UploadSummary,
)

logger = logging.getLogger("clients")

DEFAULT_BASE_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT_S = 30.0
USER_AGENT = "atdn-client/0.1"

# An Idempotency-Key scope is the session; the service bounds keys to 255 characters.
IDEMPOTENCY_PREFIX = "atdn-ingest"
_IMAGE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}
_TRAJECTORY_FORMATS = ("kitti", "tum", "json")
_EXPORT_FORMATS = ("bundle", "kitti", "tum", "json", "colmap")
_EXPORT_SUFFIX = {"bundle": ".atdn.zip", "kitti": ".txt", "tum": ".txt", "json": ".json", "colmap": ".colmap.zip"}
_CHUNK_BYTES = 1 << 16


# --------------------------------------------------------------------------- retries


@dataclass(frozen=True)
class RetryPolicy:
    """Bounded exponential back-off with jitter.

    Retry ``n`` (0-based) waits ``min(max_backoff_s, backoff_s * 2**n)`` times a uniform factor in
    [0.5, 1) ("equal jitter": clients that failed together spread out, and none retries at
    once), or the service's Retry-After when that is longer (capped at ``max_backoff_s``).

    What is retried: errors whose ``retriable`` is true (transport failures, 409 in-flight, 429,
    5xx), on requests that are safe to repeat: reads, deletes, relocalization and uploads that
    carry an Idempotency-Key. Other requests (creating a map, a session, an import, a merge) are
    retried only when the service cannot have seen them (``ConnectError``) or refused them
    unprocessed (429), since repeating them after a lost answer could create a duplicate (or,
    for a merge, meet a 404 for the source map it already deleted).
    """

    retries: int = 5
    backoff_s: float = 0.5
    max_backoff_s: float = 8.0

    def __post_init__(self) -> None:
        if self.retries < 0 or self.backoff_s < 0 or self.max_backoff_s < 0:
            raise InputError(
                f"retries, backoff_s and max_backoff_s must be >= 0, got {self.retries}, "
                f"{self.backoff_s}, {self.max_backoff_s}"
            )

    def delay_s(self, exc: MapClientError, *, idempotent: bool, retry: int, rng: random.Random) -> float | None:
        """Seconds to wait before retry number ``retry`` (0-based), or None to give up."""
        if retry >= self.retries or not exc.retriable:
            return None
        if not idempotent and not isinstance(exc, ConnectError | RateLimitError):
            return None
        delay = min(self.max_backoff_s, self.backoff_s * 2.0 ** min(retry, 32)) * (0.5 + 0.5 * rng.random())
        hint = exc.retry_after_s if isinstance(exc, RateLimitError | ServerError) else None
        if hint is not None:
            delay = max(delay, min(hint, self.max_backoff_s))
        return delay


# --------------------------------------------------------------------------- requests

FilePart = tuple[str, tuple[str, bytes | Path, str]]


@dataclass(frozen=True)
class RequestSpec:
    """Everything needed to (re)build one request; built afresh on every attempt."""

    method: str
    path: str
    idempotent: bool
    params: Mapping[str, str | int] | None = None
    json: Any = None
    data: Mapping[str, str] | None = None
    files: Sequence[FilePart] = ()
    headers: Mapping[str, str] = field(default_factory=dict)
    stream: bool = False


def _check_id(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise InputError(f"{name} must be a non-negative integer id, got {value!r}")
    return value


def _image_part(field_name: str, image: bytes | Path, fallback_name: str) -> FilePart:
    """A multipart file part; the content type comes from the bytes' signature or the suffix."""
    if isinstance(image, Path):
        if not image.is_file():
            raise InputError(f"{image}: image file not found")
        return field_name, (image.name, image, _IMAGE_TYPES.get(image.suffix.lower(), "application/octet-stream"))
    if not isinstance(image, bytes | bytearray):
        raise InputError(f"an image must be bytes or a Path, got {type(image).__name__}")
    return field_name, (fallback_name, bytes(image), _sniff_image_type(image))


def _sniff_image_type(data: bytes) -> str:
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "image/png"
    if data.startswith(b"\xff\xd8"):
        return "image/jpeg"
    return "application/octet-stream"


def _open_parts(files: Sequence[FilePart], stack: ExitStack) -> list[tuple[str, tuple[str, bytes | IO[bytes], str]]]:
    """Open the Path parts (closed with ``stack``), so large files stream instead of loading."""
    opened: list[tuple[str, tuple[str, bytes | IO[bytes], str]]] = []
    for name, (filename, content, ctype) in files:
        if isinstance(content, Path):
            try:
                fh: IO[bytes] = stack.enter_context(content.open("rb"))
            except OSError as exc:
                raise InputError(f"{content}: cannot read ({exc.strerror})") from exc
            opened.append((name, (filename, fh, ctype)))
        else:
            opened.append((name, (filename, content, ctype)))
    return opened


def parse_json(response: httpx.Response) -> Any:
    try:
        return response.json()
    except ValueError:
        request = response.request
        raise ResponseFormatError(
            f"{request.method} {request.url.path}: expected JSON, got {response.headers.get('content-type')!r} "
            f"({response.text[:80]!r})"
        ) from None


# --------------------------------------------------------------------------- downloads


_FILENAME_STAR = re.compile(r"filename\*\s*=\s*[^']*'[^']*'([^;]+)", re.IGNORECASE)
_FILENAME = re.compile(r'filename\s*=\s*(?:"([^"]*)"|([^;]+))', re.IGNORECASE)


def filename_from_disposition(header: str | None) -> str | None:
    """The file name of a Content-Disposition header, reduced to a bare, safe name."""
    if not header:
        return None
    from urllib.parse import unquote

    match = _FILENAME_STAR.search(header)
    name = unquote(match.group(1).strip()) if match else None
    if name is None and (match := _FILENAME.search(header)):
        name = (match.group(1) if match.group(1) is not None else match.group(2)).strip()
    if not name:
        return None
    name = Path(name.replace("\\", "/")).name
    return None if name in ("", ".", "..") else name


class Download:
    """Writes a streamed body next to its destination and moves it into place when complete,
    so that a broken download never leaves a truncated file under the final name."""

    def __init__(self, dest: Path, *, map_id: int, format: str) -> None:
        self.dest = dest
        self.map_id = map_id
        self.format = format
        self.path: Path | None = None
        self._part: Path | None = None
        self._fh: IO[bytes] | None = None

    def start(self, response: httpx.Response) -> None:
        if self.dest.is_dir():
            name = filename_from_disposition(response.headers.get("content-disposition"))
            self.path = self.dest / (name or f"map-{self.map_id}{_EXPORT_SUFFIX.get(self.format, '')}")
        else:
            self.path = self.dest
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._part = self.path.with_name(f".{self.path.name}.part")
        self._fh = self._part.open("wb")

    def write(self, chunk: bytes) -> None:
        assert self._fh is not None
        self._fh.write(chunk)

    def finish(self) -> Path:
        assert self._fh is not None and self._part is not None and self.path is not None
        self._fh.close()
        self._part.replace(self.path)
        return self.path

    def abort(self) -> None:
        if self._fh is not None:
            self._fh.close()
        if self._part is not None:
            self._part.unlink(missing_ok=True)
        self._fh = self._part = None


# --------------------------------------------------------------------------- upload plan


def idempotency_key(session_id: int, first_index: int, content_digest: str) -> str:
    """Deterministic for (session, first frame index, batch content), as the retry design needs."""
    return f"{IDEMPOTENCY_PREFIX}-{session_id}-{first_index}-{content_digest[:40]}"


def batch_digest(images: Sequence[bytes], metas: Sequence[FrameMeta]) -> str:
    """SHA-256 over the frames' meta and every image's bytes."""
    h = hashlib.sha256()
    h.update(json.dumps([m.to_json() for m in metas], sort_keys=True, separators=(",", ":")).encode())
    for data in images:
        h.update(len(data).to_bytes(8, "big"))
        h.update(hashlib.sha256(data).digest())
    return h.hexdigest()


@dataclass(frozen=True)
class Batch:
    first_index: int
    images: tuple[bytes, ...]
    names: tuple[str, ...]
    metas: tuple[FrameMeta, ...]
    key: str

    @property
    def end_index(self) -> int:
        return self.first_index + len(self.metas)


class UploadPlan:
    """The state of one ``upload_sequence`` call: which frame goes next and what came back.

    ``image_paths[j]`` is frame index ``first_index + j``. The plan starts at the session's
    ``next_index``; ``resync`` moves it to a later ``next_index`` when a batch is found to have
    been stored although its answer was lost.
    """

    def __init__(
        self,
        session: Session,
        image_paths: Sequence[str | Path],
        *,
        batch_size: int,
        timestamps: Sequence[float] | None,
        first_index: int,
    ) -> None:
        if batch_size < 1:
            raise InputError(f"batch_size must be >= 1, got {batch_size}")
        if timestamps is not None and len(timestamps) != len(image_paths):
            raise InputError(f"{len(timestamps)} timestamps for {len(image_paths)} images")
        if session.next_index < first_index:
            raise InputError(
                f"session {session.id} expects frame index {session.next_index}, "
                f"but the sequence starts at {first_index}"
            )
        self.session_id = session.id
        self.paths = [Path(p) for p in image_paths]
        # Without timestamps, frames are spaced at KITTI's 10 Hz.
        self.timestamps = (
            [float(t) for t in timestamps]
            if timestamps is not None
            else [0.1 * (first_index + j) for j in range(len(self.paths))]
        )
        self.batch_size = batch_size
        self.first_index = first_index
        self.end_index = first_index + len(self.paths)
        self.start_index = min(session.next_index, self.end_index)
        self.position = self.start_index
        self.start_keyframe_count = session.keyframe_count
        self.results: list[FrameResult] = []
        self.keyframes_added = 0
        self.batches = 0
        self.recovered = 0
        self.retries = 0
        self.started = time.perf_counter()

    @property
    def total(self) -> int:
        return len(self.paths)

    @property
    def skipped(self) -> int:
        return self.start_index - self.first_index

    def next_batch(self) -> Batch | None:
        if self.position >= self.end_index:
            return None
        first = self.position
        stop = min(first + self.batch_size, self.end_index)
        paths = self.paths[first - self.first_index : stop - self.first_index]
        images = []
        for path in paths:
            try:
                images.append(path.read_bytes())
            except OSError as exc:
                raise InputError(f"{path}: cannot read image ({exc.strerror})") from exc
        metas = tuple(FrameMeta(i, self.timestamps[i - self.first_index]) for i in range(first, stop))
        key = idempotency_key(self.session_id, first, batch_digest(images, metas))
        return Batch(first, tuple(images), tuple(p.name for p in paths), metas, key)

    def committed(self, batch: Batch, result: IngestResult) -> None:
        got = [f.index for f in result.frames]
        want = [m.index for m in batch.metas]
        if got != want:
            raise ResponseFormatError(f"ingest answered frames {got[:3]}... for a batch of frames {want[:3]}...")
        self.results.extend(result.frames)
        self.keyframes_added += result.keyframes_added
        self.batches += 1
        self.position = batch.end_index

    def resync(self, conflict: ConflictError, session: Session) -> int:
        """After a 409 (not in-flight): skip what the session already stored; frames skipped.

        Raises the 409 again when the session's ``next_index`` does not explain it.
        """
        if isinstance(conflict, InFlightError) or session.next_index <= self.position:
            raise conflict
        new_position = min(session.next_index, self.end_index)
        skipped = new_position - self.position
        logger.warning(
            "session %d already holds frames %d..%d (an answer was lost); continuing at %d",
            self.session_id,
            self.position,
            new_position - 1,
            new_position,
        )
        self.recovered += skipped
        self.batches += 1
        self.position = new_position
        return skipped

    def summary(self, final_session: Session | None) -> UploadSummary:
        keyframes = self.keyframes_added
        if self.recovered and final_session is not None:
            # The lost answers' keyframes are only visible in the session's count.
            keyframes = final_session.keyframe_count - self.start_keyframe_count
        return UploadSummary(
            session_id=self.session_id,
            frames_sent=self.position - self.start_index,
            frames_skipped=self.skipped,
            frames_recovered=self.recovered,
            keyframes_added=keyframes,
            batches=self.batches,
            retries=self.retries,
            seconds=time.perf_counter() - self.started,
            next_index=self.position,
            results=tuple(self.results),
        )


# --------------------------------------------------------------------------- the shared base


class BaseMapClient:
    """Request building and response checking for ``MapClient`` and ``AsyncMapClient``."""

    def __init__(
        self,
        *,
        base_url: str,
        api_key: str | None,
        retries: int,
        backoff_s: float,
        max_backoff_s: float,
        headers: Mapping[str, str] | None,
    ) -> None:
        url = httpx.URL(base_url)
        if url.scheme not in ("http", "https") or not url.host:
            raise InputError(f"base_url must be an http(s) URL such as {DEFAULT_BASE_URL}, got {base_url!r}")
        self.base_url = str(url).rstrip("/")
        self.retry_policy = RetryPolicy(retries=retries, backoff_s=backoff_s, max_backoff_s=max_backoff_s)
        self._rng = random.Random()
        self._headers = httpx.Headers({"User-Agent": USER_AGENT, **(headers or {})})
        key = _api_key(api_key, explicit_header="authorization" in self._headers)
        # On the httpx client, so every request carries it: streamed ones and retries alike.
        if key is not None:
            self._headers["Authorization"] = f"Bearer {key}"
        self._key_hint = redact_api_key(key) if key is not None else None

    def __repr__(self) -> str:
        key = f", api_key={self._key_hint!r}" if self._key_hint is not None else ""
        return f"{type(self).__name__}(base_url={self.base_url!r}{key})"

    # ---- building

    def _build(self, http: httpx.Client | httpx.AsyncClient, spec: RequestSpec, stack: ExitStack) -> httpx.Request:
        return http.build_request(
            spec.method,
            spec.path,
            params=spec.params,
            json=spec.json,
            data=spec.data,
            files=_open_parts(spec.files, stack) if spec.files else None,
            headers=spec.headers,
        )

    def _retry_delay(self, exc: MapClientError, spec: RequestSpec, retry: int) -> float | None:
        delay = self.retry_policy.delay_s(exc, idempotent=spec.idempotent, retry=retry, rng=self._rng)
        if delay is not None:
            logger.info("%s %s: %s; retry %d in %.2f s", spec.method, spec.path, exc, retry + 1, delay)
        return delay

    # ---- one spec per endpoint

    @staticmethod
    def _req_health() -> RequestSpec:
        return RequestSpec("GET", "/health", idempotent=True)

    @staticmethod
    def _req_create_map(name: str, description: str) -> RequestSpec:
        if not isinstance(name, str) or not name.strip():
            raise InputError(f"a map name must be a non-empty string, got {name!r}")
        return RequestSpec("POST", "/v1/maps", idempotent=False, json={"name": name, "description": description})

    @staticmethod
    def _req_list_maps(offset: int, limit: int) -> RequestSpec:
        return RequestSpec("GET", "/v1/maps", idempotent=True, params={"offset": offset, "limit": limit})

    @staticmethod
    def _req_get_map(map_id: int) -> RequestSpec:
        return RequestSpec("GET", f"/v1/maps/{_check_id(map_id, 'map_id')}", idempotent=True)

    @staticmethod
    def _req_delete_map(map_id: int) -> RequestSpec:
        return RequestSpec("DELETE", f"/v1/maps/{_check_id(map_id, 'map_id')}", idempotent=True)

    @staticmethod
    def _req_graph(map_id: int) -> RequestSpec:
        return RequestSpec("GET", f"/v1/maps/{_check_id(map_id, 'map_id')}/graph", idempotent=True)

    @staticmethod
    def _req_merge(target_map_id: int, source_map_id: int) -> RequestSpec:
        """``POST /v1/maps/{target}/merge``: not idempotent. The service deletes the source map in
        the merge's transaction, so a retry after a lost answer would meet a 404 for a merge that
        succeeded; it is repeated only when the service cannot have seen it (``RetryPolicy``)."""
        target = _check_id(target_map_id, "target_map_id")
        source = _check_id(source_map_id, "source_map_id")
        return RequestSpec("POST", f"/v1/maps/{target}/merge", idempotent=False, json={"source_map_id": source})

    @staticmethod
    def _req_create_session(map_id: int, vehicle_id: str, camera: Camera) -> RequestSpec:
        if not isinstance(camera, Camera):
            raise InputError(f"camera must be a clients.Camera, got {type(camera).__name__}")
        return RequestSpec(
            "POST",
            f"/v1/maps/{_check_id(map_id, 'map_id')}/sessions",
            idempotent=False,
            json={"vehicle_id": vehicle_id, "camera": camera.to_json()},
        )

    @staticmethod
    def _req_list_sessions(map_id: int, offset: int, limit: int) -> RequestSpec:
        return RequestSpec(
            "GET",
            f"/v1/maps/{_check_id(map_id, 'map_id')}/sessions",
            idempotent=True,
            params={"offset": offset, "limit": limit},
        )

    @staticmethod
    def _req_get_session(session_id: int) -> RequestSpec:
        return RequestSpec("GET", f"/v1/sessions/{_check_id(session_id, 'session_id')}", idempotent=True)

    @staticmethod
    def _req_upload_frames(
        session_id: int,
        images: Sequence[bytes | Path],
        frames_meta: Sequence[FrameMeta],
        idempotency_key: str | None,
        names: Sequence[str] | None = None,
    ) -> RequestSpec:
        if len(images) == 0:
            raise InputError("upload_frames needs at least one image")
        if len(images) != len(frames_meta):
            raise InputError(f"{len(images)} images but {len(frames_meta)} frame entries in frames_meta")
        if not all(isinstance(m, FrameMeta) for m in frames_meta):
            raise InputError("frames_meta must hold clients.FrameMeta values")
        files = [
            _image_part("images", img, names[j] if names else f"{meta.index:06d}{_suffix_of(img)}")
            for j, (img, meta) in enumerate(zip(images, frames_meta, strict=True))
        ]
        meta_json = json.dumps({"frames": [m.to_json() for m in frames_meta]}, separators=(",", ":"))
        headers: dict[str, str] = {}
        if idempotency_key is not None:
            headers["Idempotency-Key"] = idempotency_key
            # A boundary derived from the key makes a retried body byte-identical to the first.
            digest = hashlib.sha256(idempotency_key.encode()).hexdigest()[:32]
            headers["Content-Type"] = f"multipart/form-data; boundary=atdn{digest}"
        return RequestSpec(
            "POST",
            f"/v1/sessions/{_check_id(session_id, 'session_id')}/frames",
            idempotent=idempotency_key is not None,
            data={"meta": meta_json},
            files=files,
            headers=headers,
        )

    @staticmethod
    def _req_trajectory(session_id: int, format: TrajectoryFormat) -> RequestSpec:
        if format not in _TRAJECTORY_FORMATS:
            raise InputError(f"trajectory format must be one of {', '.join(_TRAJECTORY_FORMATS)}, got {format!r}")
        return RequestSpec(
            "GET",
            f"/v1/sessions/{_check_id(session_id, 'session_id')}/trajectory",
            idempotent=True,
            params={"format": format},
        )

    @staticmethod
    def _req_keyframes(map_id: int, offset: int, limit: int) -> RequestSpec:
        if offset < 0 or limit < 1:
            raise InputError(f"keyframes: offset must be >= 0 and limit >= 1, got {offset}, {limit}")
        return RequestSpec(
            "GET",
            f"/v1/maps/{_check_id(map_id, 'map_id')}/keyframes",
            idempotent=True,
            params={"offset": offset, "limit": limit},
        )

    @staticmethod
    def _req_keyframe_image(keyframe_id: int) -> RequestSpec:
        return RequestSpec("GET", f"/v1/keyframes/{_check_id(keyframe_id, 'keyframe_id')}/image", idempotent=True)

    @staticmethod
    def _req_relocalize(map_id: int, image: bytes | Path, k: int, method: str, camera: Camera | None) -> RequestSpec:
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise InputError(f"k must be an integer >= 1, got {k!r}")
        if method not in ("loose", "tight"):
            raise InputError(f"method must be 'loose' or 'tight', got {method!r}")
        data = {"k": str(k), "method": method}
        if camera is not None:
            data["camera"] = json.dumps(camera.to_json())
        # A read: repeating it is harmless, so it retries like a GET.
        return RequestSpec(
            "POST",
            f"/v1/maps/{_check_id(map_id, 'map_id')}/relocalize",
            idempotent=True,
            data=data,
            files=[_image_part("image", image, f"query{_suffix_of(image)}")],
        )

    @staticmethod
    def _req_export(map_id: int, format: ExportFormat, stream: bool) -> RequestSpec:
        if format not in _EXPORT_FORMATS:
            raise InputError(f"export format must be one of {', '.join(_EXPORT_FORMATS)}, got {format!r}")
        return RequestSpec(
            "GET",
            f"/v1/maps/{_check_id(map_id, 'map_id')}/export",
            idempotent=True,
            params={"format": format},
            stream=stream,
        )

    @staticmethod
    def _req_import(bundle: bytes | Path, name: str | None) -> RequestSpec:
        if isinstance(bundle, Path):
            if not bundle.is_file():
                raise InputError(f"{bundle}: bundle file not found")
            part: FilePart = ("bundle", (bundle.name, bundle, "application/octet-stream"))
        else:
            part = ("bundle", ("map.atdn.zip", bytes(bundle), "application/octet-stream"))
        data = {"name": name} if name is not None else None
        return RequestSpec("POST", "/v1/maps/import", idempotent=False, data=data, files=[part])


def _api_key(api_key: str | None, *, explicit_header: bool) -> str | None:
    """The key to send: ``api_key``; when that is None, ``$ATDN_API_KEY`` (unless ``headers``
    already carry an Authorization); ``""`` or an empty variable means none."""
    if api_key is not None and explicit_header:
        raise InputError("give an api_key or an Authorization header in headers, not both")
    if api_key is None and explicit_header:
        return None
    if api_key is not None and not isinstance(api_key, str):
        raise InputError(f"api_key must be a string, got {type(api_key).__name__}")
    source = "api_key" if api_key is not None else f"${API_KEY_ENV}"
    key = api_key if api_key is not None else api_key_from_env()
    if not key:
        return None
    if (problem := key_problem(key)) is not None:
        raise InputError(f"{source} ({redact_api_key(key)}) {problem}")
    return key


def _suffix_of(image: bytes | Path) -> str:
    if isinstance(image, Path):
        return image.suffix
    return {"image/png": ".png", "image/jpeg": ".jpg"}.get(_sniff_image_type(image), "")


def progress_bar(plan: UploadPlan, enabled: bool) -> Any:
    """A tqdm bar over the plan's frames (frames/s), starting at the frames already stored."""
    from tqdm import tqdm

    return tqdm(
        total=plan.total,
        initial=plan.skipped,
        unit="frame",
        desc=f"session {plan.session_id}",
        disable=not enabled,
        dynamic_ncols=True,
    )
