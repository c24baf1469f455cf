"""What the routes declare beyond their schema: the errors each can answer with, and a 201's ``Location``.

Every error is the one ``ErrorOut`` shape of ``app.api.errors``; a route lists the statuses it
can give (its router adds 401 and 422, which every ``/v1`` route can), with a word on when, so
that a client generated from the OpenAPI document knows them all.
"""

from __future__ import annotations

from typing import Any

from fastapi import Request, Response

from app.schemas import ErrorOut

Responses = dict[int | str, dict[str, Any]]

_WHEN = {
    401: "no API key, or one the service does not know (with WWW-Authenticate)",
    403: "the key's role may not do this",
    404: "no such map, session or keyframe (or outside a vehicle key's maps)",
    409: "clashes with the stored state",
    413: "the body, an image or a batch is over its limit",
    422: "the request is malformed, or well formed but not acceptable",
    500: "an unexpected error (the service logged it), e.g. the database does not answer",
}


def errors(*statuses: int | tuple[int, str]) -> Responses:
    """The OpenAPI ``responses`` of these error statuses; ``(status, "when")`` words one for this route."""
    out: Responses = {}
    for item in statuses:
        status, when = item if isinstance(item, tuple) else (item, _WHEN[item])
        out[status] = {"model": ErrorOut, "description": when}
    return out


def created(what: str) -> Responses:
    """The 201 answer of a route that makes ``what``: the ``Location`` header it carries."""
    header = {"description": f"the path of the new {what}", "schema": {"type": "string"}}
    return {201: {"description": f"the new {what}", "headers": {"Location": header}}}


def set_location(request: Request, response: Response, route: str, **path: int) -> None:
    """Point a 201's ``Location`` at the route ``route`` (by name) that reads the new resource."""
    response.headers["Location"] = str(request.app.url_path_for(route, **{k: str(v) for k, v in path.items()}))
