"""The OpenAPI document: every operation has a summary of its own, a tag and the errors it can give."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.routing import APIRoute

from app.core.config import Settings
from app.main import create_app

ERROR = {"$ref": "#/components/schemas/ErrorOut"}


@pytest.fixture(scope="module")
def app_and_spec(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, dict[str, Any]]:
    # the document needs no lifespan: no database, no models
    app = create_app(Settings.explicit(data_dir=tmp_path_factory.mktemp("openapi")))
    return app, app.openapi()


def _api_routes(routes: list[Any]) -> list[APIRoute]:
    """Every APIRoute of the app; FastAPI 0.16x keeps an included router whole, as one route."""
    out = []
    for r in routes:
        if isinstance(r, APIRoute):
            out.append(r)
        elif (router := getattr(r, "original_router", None)) is not None:
            out.extend(_api_routes(router.routes))
    return out


def _operations(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [(verb, path, op) for path, item in spec["paths"].items() for verb, op in item.items()]


def test_every_route_is_documented_and_only_those_in_the_schema(app_and_spec: tuple[Any, dict[str, Any]]) -> None:
    app, spec = app_and_spec
    routes = _api_routes(app.routes)
    shown = {(verb.lower(), r.path) for r in routes if r.include_in_schema for verb in r.methods}
    hidden = {r.path for r in routes if not r.include_in_schema}
    assert {(verb, path) for verb, path, _ in _operations(spec)} == shown
    assert not hidden & set(spec["paths"]), "routes with include_in_schema=False leaked into the document"


def test_every_operation_has_a_summary_a_tag_and_its_errors(app_and_spec: tuple[Any, dict[str, Any]]) -> None:
    app, spec = app_and_spec
    names = {(verb.lower(), r.path): r.name for r in _api_routes(app.routes) for verb in r.methods}
    problems = []
    for verb, path, op in _operations(spec):
        where = f"{verb.upper()} {path}"
        # FastAPI makes "Create Map" of create_map when a route gives none: that is not a summary
        if not op.get("summary") or op["summary"] == names[(verb, path)].replace("_", " ").title():
            problems.append(f"{where}: no summary of its own")
        if not op.get("tags"):
            problems.append(f"{where}: no tag")
        responses = op["responses"]
        errors = {code: r for code, r in responses.items() if int(code) >= 400}
        if not errors:
            problems.append(f"{where}: no error responses")
        for code, r in errors.items():
            schema = r.get("content", {}).get("application/json", {}).get("schema")
            if schema != ERROR or not r.get("description"):
                problems.append(f"{where}: {code} is not the ErrorOut shape with a description")
        wanted = set()
        if path.startswith("/v1"):
            wanted |= {"401", "422"}  # every /v1 route needs a key and parses its input
        if "{" in path:
            wanted.add("404")  # an id that names nothing
        if "requestBody" in op:
            wanted.add("413")  # the body limit
        if missing := wanted - set(responses):
            problems.append(f"{where}: undocumented {sorted(missing)}")
        if "201" in responses and "Location" not in responses["201"].get("headers", {}):
            problems.append(f"{where}: a 201 without its Location header")
    assert not problems, "\n".join(problems)


def test_the_document_carries_the_package_version(app_and_spec: tuple[Any, dict[str, Any]]) -> None:
    from importlib.metadata import version

    assert app_and_spec[1]["info"]["version"] == version("atdn")


def test_a_201_is_documented_where_one_is_made(app_and_spec: tuple[Any, dict[str, Any]]) -> None:
    made = {(verb, path) for verb, path, op in _operations(app_and_spec[1]) if "201" in op["responses"]}
    assert made == {("post", "/v1/maps"), ("post", "/v1/maps/{map_id}/sessions"), ("post", "/v1/maps/import")}
