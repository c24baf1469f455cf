"""The exceptions of the map client, and the one place that maps HTTP answers onto them.

    MapClientError                     root of everything the client raises on purpose
    ├── InputError                     the caller's input was refused before anything was sent
    │   └── SequenceFormatError        a KITTI-format folder that cannot be read (names the file)
    ├── TransportError          retry  no answer: the connection failed, timed out or dropped
    │   └── ConnectError        retry  the request never reached the service (safe for any method)
    ├── ResponseFormatError            a 2xx answer that does not follow the API contract
    └── APIError                       the service answered 4xx/5xx: status_code, detail, code, response
        ├── AuthError                  401 no or unknown API key, 403 the key may not do this
        ├── NotFoundError              404 no such map, session or keyframe (or one outside the key's scope)
        ├── ConflictError              409 clashes with the stored state (e.g. not the next frame index)
        │   └── InFlightError   retry  409 idempotency_in_flight: the same key is still being processed
        ├── PayloadTooLargeError       413 the body, an image or the batch is over the service's limit
        ├── ValidationError            422 well formed, but the content is not acceptable
        │   └── IdempotencyMismatchError  422 an Idempotency-Key reused with another payload
        ├── RateLimitError      retry  429 too many requests (honours Retry-After)
        └── ServerError         retry  5xx the service failed or is unavailable

``retry`` marks the classes whose ``retriable`` is true: the client retries those, with back-off,
on requests that are safe to repeat (see ``clients.client``). Every ``APIError`` keeps the
``httpx.Response`` it came from; every ``TransportError`` chains the ``httpx`` exception. No
message shows more of an API key than its id (``atdn_1a2b3c4d…``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import httpx

from clients._keys import API_KEY_ENV, redact_api_key

__all__ = [
    "APIError",
    "AuthError",
    "ConflictError",
    "ConnectError",
    "IdempotencyMismatchError",
    "InFlightError",
    "InputError",
    "MapClientError",
    "NotFoundError",
    "PayloadTooLargeError",
    "RateLimitError",
    "ResponseFormatError",
    "SequenceFormatError",
    "ServerError",
    "TransportError",
    "ValidationError",
    "error_for_response",
    "error_for_transport",
]


class MapClientError(Exception):
    """Root of every error the map client raises on purpose."""

    retriable: ClassVar[bool] = False


class InputError(MapClientError, ValueError):
    """The caller's input is unusable (e.g. 3 images for 2 frame entries); nothing was sent."""


class SequenceFormatError(InputError):
    """A KITTI-format sequence folder is missing a part or has a malformed file."""

    def __init__(self, path: str | Path, problem: str, *, line: int | None = None) -> None:
        self.path = Path(path)
        self.problem = problem
        self.line = line
        where = f"{self.path}:{line}" if line is not None else str(self.path)
        super().__init__(f"{where}: {problem}")


class TransportError(MapClientError):
    """No HTTP answer arrived: connect or read failure, timeout, or a dropped connection.

    The request may or may not have been processed; only requests that are safe to repeat are
    retried after one of these.
    """

    retriable = True


class ConnectError(TransportError):
    """The connection could not be opened, so the service never saw the request."""


class ResponseFormatError(MapClientError):
    """A successful answer whose body does not follow the API contract (not JSON, a key missing)."""


class APIError(MapClientError):
    """The service answered with an error status.

    ``detail`` is the human message of the ``{"detail": ..., "code": ...}`` body (a FastAPI list
    of validation errors is joined into one line); ``code`` the machine-readable code, if any.
    """

    def __init__(self, response: httpx.Response, detail: str, code: str | None) -> None:
        self.response = response
        self.status_code = response.status_code
        self.detail = detail
        self.code = code
        request = response.request
        suffix = f" ({code})" if code else ""
        hint = self._hint()
        super().__init__(
            f"{request.method} {request.url.path} -> {response.status_code}: {detail}{suffix}"
            + (f"; {hint}" if hint else "")
        )

    def _hint(self) -> str | None:
        """What the client knows that the service's detail does not say (none by default)."""
        return None


class AuthError(APIError):
    """401: no or an unknown API key; 403: the key's role does not allow the operation.

    One class for both: ``status_code`` tells them apart, ``code`` is the service's
    (``unauthenticated`` / ``forbidden``). The message adds which key was sent, as its id only.
    """

    def _hint(self) -> str | None:
        sent = self.response.request.headers.get("authorization")
        if sent is None:
            return f"no API key was sent (set {API_KEY_ENV} or pass one)" if self.status_code == 401 else None
        scheme, _, key = sent.partition(" ")
        return f"the API key sent was {redact_api_key(key)}" if scheme.lower() == "bearer" else None


class NotFoundError(APIError):
    """404: the map, session or keyframe does not exist, or is outside the vehicle key's scope."""


class ConflictError(APIError):
    """409: the request contradicts the stored state (a frame index that is not the next one)."""


class InFlightError(ConflictError):
    """409 ``idempotency_in_flight``: a request with the same Idempotency-Key is still running."""

    retriable = True


class PayloadTooLargeError(APIError):
    """413: the request body, one image or the number of frames is over the service's limit."""


class ValidationError(APIError):
    """422: the request is well formed but its content is not acceptable."""


class IdempotencyMismatchError(ValidationError):
    """422 ``idempotency_mismatch``: the Idempotency-Key was first used with another payload."""


class RateLimitError(APIError):
    """429: too many requests; ``retry_after_s`` is the service's Retry-After, if it sent one."""

    retriable = True

    @property
    def retry_after_s(self) -> float | None:
        return retry_after_s(self.response)


class ServerError(APIError):
    """5xx: the service failed or a dependency of it is unavailable."""

    retriable = True

    @property
    def retry_after_s(self) -> float | None:
        return retry_after_s(self.response)


_BY_STATUS: dict[int, type[APIError]] = {
    401: AuthError,
    403: AuthError,
    404: NotFoundError,
    409: ConflictError,
    413: PayloadTooLargeError,
    422: ValidationError,
    429: RateLimitError,
}
_BY_STATUS_AND_CODE: dict[tuple[int, str], type[APIError]] = {
    (409, "idempotency_in_flight"): InFlightError,
    (422, "idempotency_mismatch"): IdempotencyMismatchError,
}


def error_for_response(response: httpx.Response) -> APIError:
    """The exception for an error answer (status >= 400); the body must have been read."""
    detail, code = _detail_and_code(response)
    cls = _BY_STATUS_AND_CODE.get((response.status_code, code or ""))
    if cls is None:
        cls = ServerError if response.status_code >= 500 else _BY_STATUS.get(response.status_code, APIError)
    return cls(response, detail, code)


def error_for_transport(exc: httpx.TransportError) -> TransportError:
    """Wrap an httpx transport failure, keeping the request's method and path in the message."""
    cls = ConnectError if isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout) else TransportError
    try:
        where = f"{exc.request.method} {exc.request.url}: "
    except RuntimeError:  # httpx raises this when the exception carries no request
        where = ""
    return cls(f"{where}{type(exc).__name__}: {exc or 'no details'}")


def retry_after_s(response: httpx.Response) -> float | None:
    """The Retry-After header in seconds (only the delta-seconds form; dates are ignored)."""
    value = response.headers.get("retry-after")
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        return None
    return seconds if seconds >= 0 else None


def _detail_and_code(response: httpx.Response) -> tuple[str, str | None]:
    try:
        body: Any = response.json()
    except ValueError:
        text = response.text.strip()
        return (text[:500] if text else response.reason_phrase or f"HTTP {response.status_code}"), None
    if not isinstance(body, dict):
        return str(body)[:500], None
    code = body.get("code")
    return _format_detail(body.get("detail", body)), code if isinstance(code, str) else None


def _format_detail(detail: object) -> str:
    """A FastAPI validation list (``[{"loc": [...], "msg": ...}]``) becomes ``loc: msg; ...``."""
    if isinstance(detail, str):
        return detail
    if isinstance(detail, list):
        parts = []
        for item in detail:
            if isinstance(item, dict) and "msg" in item:
                loc = ".".join(str(p) for p in item.get("loc", ()))
                parts.append(f"{loc}: {item['msg']}" if loc else str(item["msg"]))
            else:
                parts.append(str(item))
        return "; ".join(parts)
    return str(detail)
