"""The one place where errors become HTTP responses: ``{"detail": ..., "code": ...}``."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.core.errors import ServiceError, Unauthenticated
from models.errors import AtdnError, DataFormatError, WeightsError

log = logging.getLogger("atdn.api")


def _json(status: int, detail: object, code: str) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": detail, "code": code})


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service(_: Request, exc: ServiceError) -> JSONResponse:
        if exc.http_status >= 500:
            log.error("service error: %s", exc.detail)
        response = _json(exc.http_status, exc.detail, exc.code)
        if isinstance(exc, Unauthenticated):
            response.headers["WWW-Authenticate"] = 'Bearer realm="atdn"'
        return response

    @app.exception_handler(AtdnError)
    async def _core(_: Request, exc: AtdnError) -> JSONResponse:
        # the vision core's errors reach HTTP only through bad client data (a malformed bundle,
        # an image the core cannot use); a missing weights file is the server's own fault
        if isinstance(exc, WeightsError) and not isinstance(exc, DataFormatError):
            log.error("weights error: %s", exc)
            return _json(503, str(exc), "models_unavailable")
        return _json(422, str(exc), "invalid_input")

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        problems = [
            {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
            for e in exc.errors()
        ]
        return _json(422, problems, "request_validation")

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        response = _json(exc.status_code, exc.detail, "http_error")
        for name, value in (exc.headers or {}).items():  # Allow on a 405, WWW-Authenticate on a 401
            response.headers[name] = value
        return response

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        # a bug, not the client's fault: logged with its traceback, answered in the API's shape
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _json(500, "internal error; the service logged it", "internal_error")
