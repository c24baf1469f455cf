"""The exceptions of the service, each carrying the HTTP status that one handler maps it to.

    ServiceError                500  root of every error the service raises on purpose
    ├── NotFound                404  no such map, session or keyframe (or not visible to this key)
    ├── Conflict                409  the request clashes with the stored state (a duplicate name, a frame
    │   │                            index that is not the session's next one)
    │   ├── NoOverlap           409  a merge found no verified overlap between the two maps
    │   ├── HeadNotReady        409  method=tight before the worker trained the map's head
    │   └── IdempotencyInFlight 409  the same Idempotency-Key is still being processed
    ├── InvalidInput            422  the request is well formed but its content is not acceptable
    │   └── IdempotencyMismatch 422  an Idempotency-Key reused with a different payload
    ├── PayloadTooLarge         413  the body, an image or a batch is over its limit
    ├── Unauthenticated         401  no API key, or an unknown one
    ├── Forbidden               403  the key is known but its role does not allow this
    └── Unavailable             503  a dependency (the database) is not answering

Every error has a human ``detail`` and a machine-readable ``code``; nothing here imports a web
framework, so domain services raise these and the HTTP layer alone translates them.
"""

# The names follow HTTP (NotFound, Conflict ...), as the handler and the API docs do, not "...Error".
# ruff: noqa: N818

from __future__ import annotations

from typing import ClassVar


class ServiceError(Exception):
    """Root of every error the service raises on purpose."""

    http_status: ClassVar[int] = 500
    code: ClassVar[str] = "internal_error"

    def __init__(self, detail: str) -> None:
        self.detail = detail
        super().__init__(detail)


class NotFound(ServiceError):
    """The resource does not exist (or the caller may not know that it exists)."""

    http_status = 404
    code = "not_found"


class Conflict(ServiceError):
    """The request contradicts what is stored."""

    http_status = 409
    code = "conflict"


class NoOverlap(Conflict):
    """Two maps share no verified stretch of road: a merge would have nothing to join them by."""

    code = "no_overlap"


class HeadNotReady(Conflict):
    """The map's tight-coupling head is not trained yet (the worker trains it off the request path)."""

    code = "head_not_ready"


class IdempotencyInFlight(Conflict):
    """A request with this Idempotency-Key is still in flight; retry later."""

    code = "idempotency_in_flight"


class InvalidInput(ServiceError):
    """The content of the request is not acceptable (a bad image, a malformed pose, ...)."""

    http_status = 422
    code = "invalid_input"


class IdempotencyMismatch(InvalidInput):
    """The Idempotency-Key was first used with a different request payload."""

    code = "idempotency_mismatch"


class PayloadTooLarge(ServiceError):
    """The body, one of its parts or the number of frames exceeds a configured limit."""

    http_status = 413
    code = "payload_too_large"


class Unauthenticated(ServiceError):
    """The request carries no API key, or one the service does not know."""

    http_status = 401
    code = "unauthenticated"


class Forbidden(ServiceError):
    """The API key is valid but its role does not allow the operation."""

    http_status = 403
    code = "forbidden"


class Unavailable(ServiceError):
    """A dependency the service needs is not answering."""

    http_status = 503
    code = "unavailable"
