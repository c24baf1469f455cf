"""The web map viewer: one static page at ``/`` and its assets, shipped inside the package.

The page itself needs no key. Every ``/v1`` call it makes carries the key the user gives it
(kept in the browser's ``sessionStorage``), so the viewer can do exactly what that key may.
"""

from __future__ import annotations

from importlib import resources

from fastapi import APIRouter, Response

from app.core.errors import NotFound

router = APIRouter(include_in_schema=False)

_ASSETS = resources.files("app") / "static" / "viewer"
_MEDIA = {"index.html": "text/html", "viewer.css": "text/css", "viewer.js": "text/javascript"}
# the page loads nothing from elsewhere, and the browser holds it to that
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob:; connect-src 'self'; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)


def _asset(name: str) -> Response:
    # read per request (a few kB): an edited asset shows without a restart
    body = (_ASSETS / name).read_bytes()
    headers = {"Cache-Control": "no-cache", "Content-Security-Policy": _CSP, "X-Content-Type-Options": "nosniff"}
    return Response(body, media_type=_MEDIA[name], headers=headers)


@router.get("/")
def viewer_page() -> Response:
    return _asset("index.html")


@router.get("/viewer/{name}")
def viewer_asset(name: str) -> Response:
    if name not in _MEDIA:
        raise NotFound(f"the viewer has no asset {name!r}")
    return _asset(name)
