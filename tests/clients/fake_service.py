"""A small in-memory fake of the map service's HTTP contract, for the client's tests.

It implements the contract's shapes and ingest semantics (contiguous frame indices, 409 with
the expected index, Idempotency-Key replay / mismatch / in-flight) and lets a test inject
faults: a queue of error answers per endpoint, a stall after an ingest commits, forgetting
idempotency records, a download that breaks half way. With ``api_keys`` set, every route but
``/health`` asks for ``Authorization: Bearer <one of them>`` and answers 401 without it. Poses
are synthetic (frame i sits at z = i in the map frame, at x = 10, z = i in its session's own
frame); every third frame becomes a keyframe.

The shared map, in miniature: a map's first session is its frame (aligned), later ones are
not; consecutive keyframes of a session are joined by odometry edges; place recognition is
byte equality of images, so a merge finds an overlap where both maps hold the same image, adds
an inter-session edge per such pair, aligns the moved sessions and bumps the revision.
``legacy`` makes it answer as a service from before the shared map did (none of its fields).
"""

from __future__ import annotations

import asyncio
import hashlib
import json
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import FastAPI, File, Form, Header, Query, Request, UploadFile
from fastapi.responses import JSONResponse, PlainTextResponse, Response, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field

KEYFRAME_EVERY = 3
ODOMETRY_SIGMAS = [0.01, 0.01, 0.01, 0.05, 0.05, 0.05]

# What a service from before the shared map did not send, per shape.
SHARED_MAP_FIELDS = {
    "map": ("revision", "optimised_at", "components", "loop_edges", "worker_lag_keyframes"),
    "session": ("aligned",),
    "keyframe": ("pose_session",),
    "relocalize": ("session_id", "aligned"),
    "ingest": ("aligned",),
}


class ServiceFault(Exception):
    def __init__(self, status: int, detail: str, code: str | None = None, headers: dict[str, str] | None = None):
        self.status, self.detail, self.code, self.headers = status, detail, code, headers or {}


@dataclass
class Fault:
    """One injected error answer, given before the endpoint does anything."""

    status: int
    detail: str = "injected fault"
    code: str | None = None
    headers: dict[str, str] = field(default_factory=dict)


@dataclass
class FakeState:
    maps: dict[int, dict[str, Any]] = field(default_factory=dict)
    sessions: dict[int, dict[str, Any]] = field(default_factory=dict)
    frames: dict[int, list[dict[str, Any]]] = field(default_factory=lambda: defaultdict(list))
    keyframes: dict[int, dict[str, Any]] = field(default_factory=dict)
    edges: dict[int, dict[str, Any]] = field(default_factory=dict)
    last_edge_id: int = 0
    idempotency: dict[tuple[str, str], dict[str, Any]] = field(default_factory=dict)
    last_id: int = 0
    # What tests inspect.
    hits: Counter[str] = field(default_factory=Counter)
    ingest_keys: list[str | None] = field(default_factory=list)
    auth_headers: list[str | None] = field(default_factory=list)
    last_headers: dict[str, str] = field(default_factory=dict)
    last_reloc_camera: dict[str, Any] | None = None
    merge_bodies: list[bytes] = field(default_factory=list)
    # What tests inject.
    faults: dict[str, list[Fault]] = field(default_factory=lambda: defaultdict(list))
    stall_after_commit_s: list[float] = field(default_factory=list)
    forget_idempotency: bool = False
    break_export_once: bool = False
    export_padding_bytes: int = 0
    max_batch_frames: int = 8
    # The keys the service accepts (None: it asks for none). ``/health`` stays open either way.
    api_keys: set[str] | None = None
    legacy: bool = False
    worker_lag_keyframes: int = 0

    def new_id(self) -> int:
        self.last_id += 1
        return self.last_id

    def enter(self, endpoint: str, request: Request) -> None:
        self.hits[endpoint] += 1
        self.last_headers = dict(request.headers)
        if endpoint == "ingest":
            self.ingest_keys.append(request.headers.get("idempotency-key"))
        auth = request.headers.get("authorization")
        self.auth_headers.append(auth)
        if self.api_keys is not None and endpoint != "health":
            self.authenticate(auth)
        if self.faults[endpoint]:
            f = self.faults[endpoint].pop(0)
            raise ServiceFault(f.status, f.detail, f.code, f.headers)

    def authenticate(self, auth: str | None) -> None:
        """401 with a bearer challenge unless ``auth`` is ``Bearer <an accepted key>``."""
        scheme, _, key = (auth or "").partition(" ")
        if scheme.lower() == "bearer" and key in (self.api_keys or ()):
            return
        detail = "missing API key" if auth is None else "unknown API key"
        raise ServiceFault(401, detail, "unauthenticated", {"WWW-Authenticate": "Bearer"})

    def map_or_404(self, map_id: int) -> dict[str, Any]:
        if map_id not in self.maps:
            raise ServiceFault(404, f"map {map_id} not found", "not_found")
        return self.maps[map_id]

    def session_or_404(self, session_id: int) -> dict[str, Any]:
        if session_id not in self.sessions:
            raise ServiceFault(404, f"session {session_id} not found", "not_found")
        return self.sessions[session_id]

    def shaped(self, what: str, body: dict[str, Any]) -> dict[str, Any]:
        """``body`` as this service sends it: without the shared-map fields when ``legacy``."""
        if self.legacy:
            return {k: v for k, v in body.items() if k not in SHARED_MAP_FIELDS[what]}
        return body

    def components(self, map_id: int) -> list[list[int]]:
        """Sessions holding keyframes: the aligned ones together first, then each other alone."""
        placed = sorted({k["session_id"] for k in self.keyframes.values() if k["map_id"] == map_id})
        main = [sid for sid in placed if self.sessions[sid]["aligned"]]
        return ([main] if main else []) + [[sid] for sid in placed if sid not in main]

    def map_out(self, m: dict[str, Any]) -> dict[str, Any]:
        sessions = [s for s in self.sessions.values() if s["map_id"] == m["id"]]
        edges = [e for e in self.edges.values() if e["map_id"] == m["id"]]
        return self.shaped(
            "map",
            {
                **m,
                "session_count": len(sessions),
                "frame_count": sum(len(self.frames[s["id"]]) for s in sessions),
                "keyframe_count": sum(1 for k in self.keyframes.values() if k["map_id"] == m["id"]),
                "components": len(self.components(m["id"])),
                "loop_edges": sum(1 for e in edges if e["kind"] != "odometry" and e["status"] == "accepted"),
                "worker_lag_keyframes": self.worker_lag_keyframes,
            },
        )

    def session_out(self, s: dict[str, Any]) -> dict[str, Any]:
        frames = self.frames[s["id"]]
        body = {
            **s,
            "frame_count": len(frames),
            "keyframe_count": sum(1 for f in frames if f["keyframe_id"] is not None),
            "next_index": len(frames),
        }
        return self.shaped("session", body)

    def keyframe_out(self, k: dict[str, Any]) -> dict[str, Any]:
        keys = ("id", "session_id", "frame_index", "timestamp", "pose", "pose_session")
        return self.shaped("keyframe", {key: k[key] for key in keys})

    def add_edge(self, map_id: int, kind: str, source: int, target: int, T: list[float], **stats: float) -> None:
        self.last_edge_id += 1
        self.edges[self.last_edge_id] = {
            "id": self.last_edge_id,
            "map_id": map_id,
            "kind": kind,
            "status": "accepted",
            "source": source,
            "target": target,
            "T": T,
            "sigmas": ODOMETRY_SIGMAS,
            "stats": stats,
        }

    def create_map(self, name: str, description: str) -> dict[str, Any]:
        if any(m["name"] == name for m in self.maps.values()):
            raise ServiceFault(409, f"a map named {name!r} already exists", "conflict")
        m: dict[str, Any] = {
            "id": self.new_id(),
            "name": name,
            "description": description,
            "created_at": datetime.now(UTC).isoformat(),
            "encoder_version": "fake-1",
            "revision": 0,
            "optimised_at": None,
        }
        self.maps[m["id"]] = m
        return m


def synthetic_pose(index: int) -> list[float]:
    return [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, float(index)]


def session_frame_pose(index: int) -> list[float]:
    """The raw VO pose of frame ``index`` in its session's own frame (``pose_session``)."""
    return [1.0, 0.0, 0.0, 10.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, float(index)]


def translation_z(dz: float) -> list[float]:
    return [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, float(dz)]


class MapIn(BaseModel):
    name: Annotated[str, Field(min_length=1)]
    description: str = ""


class CameraIn(BaseModel):
    fx: Annotated[float, Field(gt=0)]
    fy: Annotated[float, Field(gt=0)]
    cx: float
    cy: float
    width: Annotated[int, Field(gt=0)]
    height: Annotated[int, Field(gt=0)]


class SessionIn(BaseModel):
    vehicle_id: Annotated[str, Field(min_length=1)]
    camera: CameraIn


class MergeIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    source_map_id: int


def make_app(state: FakeState) -> FastAPI:
    app = FastAPI()

    @app.exception_handler(ServiceFault)
    async def _fault(request: Request, exc: ServiceFault) -> JSONResponse:
        body: dict[str, Any] = {"detail": exc.detail}
        if exc.code:
            body["code"] = exc.code
        return JSONResponse(body, status_code=exc.status, headers=exc.headers)

    @app.get("/health")
    async def health(request: Request) -> dict[str, Any]:
        state.enter("health", request)
        models = {"vo": "fake", "mapper": "fake", "flow": "fake"}
        return {"status": "ok", "database": "sqlite", "models": models, "maps": len(state.maps)}

    @app.post("/v1/maps", status_code=201)
    async def create_map(body: MapIn, request: Request) -> dict[str, Any]:
        state.enter("create_map", request)
        return state.map_out(state.create_map(body.name, body.description))

    @app.get("/v1/maps")
    async def list_maps(
        request: Request, offset: Annotated[int, Query(ge=0)] = 0, limit: Annotated[int, Query(ge=1)] = 100
    ) -> dict[str, Any]:
        state.enter("list_maps", request)
        data = [state.map_out(m) for m in state.maps.values()]
        return {"data": data[offset : offset + limit], "count": len(data)}

    @app.get("/v1/maps/{map_id}")
    async def get_map(map_id: int, request: Request) -> dict[str, Any]:
        state.enter("get_map", request)
        return state.map_out(state.map_or_404(map_id))

    @app.delete("/v1/maps/{map_id}", status_code=204)
    async def delete_map(map_id: int, request: Request) -> Response:
        state.enter("delete_map", request)
        state.map_or_404(map_id)
        del state.maps[map_id]
        for sid in [s for s, v in state.sessions.items() if v["map_id"] == map_id]:
            del state.sessions[sid]
            state.frames.pop(sid, None)
        for kid in [k for k, v in state.keyframes.items() if v["map_id"] == map_id]:
            del state.keyframes[kid]
        for eid in [e for e, v in state.edges.items() if v["map_id"] == map_id]:
            del state.edges[eid]
        return Response(status_code=204)

    @app.get("/v1/maps/{map_id}/graph")
    async def graph(map_id: int, request: Request) -> dict[str, Any]:
        state.enter("graph", request)
        m = state.map_or_404(map_id)
        nodes = [
            {key: k[key] for key in ("id", "session_id", "frame_index", "pose")}
            for k in state.keyframes.values()
            if k["map_id"] == map_id
        ]
        edges = [{k: v for k, v in e.items() if k != "map_id"} for e in state.edges.values() if e["map_id"] == map_id]
        return {
            "map_id": map_id,
            "revision": m["revision"],
            "components": state.components(map_id),
            "nodes": nodes,
            "edges": edges,
        }

    @app.post("/v1/maps/{map_id}/merge")
    async def merge(map_id: int, body: MergeIn, request: Request) -> dict[str, Any]:
        state.enter("merge", request)
        state.merge_bodies.append(await request.body())
        source_id = body.source_map_id
        if source_id == map_id:
            raise ServiceFault(422, "a map cannot be merged into itself", "invalid_input")
        target, _ = state.map_or_404(map_id), state.map_or_404(source_id)
        tk = [k for k in state.keyframes.values() if k["map_id"] == map_id]
        sk = [k for k in state.keyframes.values() if k["map_id"] == source_id]
        if not tk or not sk:
            raise ServiceFault(
                409, f"nothing to merge: map {map_id if not tk else source_id} has no keyframes", "conflict"
            )
        overlap = [(t, s) for s in sk for t in tk if t["image"] == s["image"]]
        if not overlap:
            raise ServiceFault(
                409, f"no verified overlap between map {source_id} and map {map_id}: nothing was merged", "no_overlap"
            )
        for s in state.sessions.values():
            if s["map_id"] == source_id:
                s["map_id"], s["aligned"] = map_id, True  # the one optimisation aligns them
        for row in (*state.keyframes.values(), *state.edges.values()):
            if row["map_id"] == source_id:
                row["map_id"] = map_id
        for t, s in overlap:
            state.add_edge(map_id, "inter_session", t["id"], s["id"], translation_z(0.0), inliers=120.0, merge=1.0)
        target["revision"] += 1
        target["optimised_at"] = datetime.now(UTC).isoformat()
        del state.maps[source_id]
        return state.map_out(target)

    @app.post("/v1/maps/{map_id}/sessions", status_code=201)
    async def create_session(map_id: int, body: SessionIn, request: Request) -> dict[str, Any]:
        state.enter("create_session", request)
        state.map_or_404(map_id)
        s: dict[str, Any] = {
            "id": state.new_id(),
            "map_id": map_id,
            "vehicle_id": body.vehicle_id,
            "camera": body.camera.model_dump(),
            "created_at": datetime.now(UTC).isoformat(),
            # the map's first drive is its frame; a later one starts in its own
            "aligned": not any(v["map_id"] == map_id for v in state.sessions.values()),
        }
        state.sessions[s["id"]] = s
        out = state.session_out(s)
        del out["next_index"]  # the contract only promises it on GET
        return out

    @app.get("/v1/sessions/{session_id}")
    async def get_session(session_id: int, request: Request) -> dict[str, Any]:
        state.enter("get_session", request)
        return state.session_out(state.session_or_404(session_id))

    @app.post("/v1/sessions/{session_id}/frames")
    async def ingest(
        session_id: int,
        request: Request,
        images: Annotated[list[UploadFile], File()],
        meta: Annotated[str, Form()],
        idempotency_key: Annotated[str | None, Header()] = None,
    ) -> Response:
        state.enter("ingest", request)
        session = state.session_or_404(session_id)
        blobs = [await f.read() for f in images]
        digest = hashlib.sha256(meta.encode() + b"".join(hashlib.sha256(b).digest() for b in blobs)).hexdigest()
        scope = (f"session:{session_id}:frames", idempotency_key or "")
        if idempotency_key is not None:
            record = state.idempotency.get(scope)
            if record is not None:
                if record["hash"] != digest:
                    raise ServiceFault(422, "Idempotency-Key reused with another payload", "idempotency_mismatch")
                if record["status"] == "in_flight":
                    raise ServiceFault(409, "a request with this key is in flight", "idempotency_in_flight")
                return JSONResponse(record["body"], status_code=record["status_code"])
            state.idempotency[scope] = {"hash": digest, "status": "in_flight"}
        try:
            body = _commit(state, session, blobs, meta)
        except ServiceFault:
            state.idempotency.pop(scope, None)
            raise
        if state.stall_after_commit_s:
            await asyncio.sleep(state.stall_after_commit_s.pop(0))
        if idempotency_key is not None:
            if state.forget_idempotency:
                state.idempotency.pop(scope, None)
            else:
                state.idempotency[scope] = {"hash": digest, "status": "completed", "body": body, "status_code": 200}
        return JSONResponse(body)

    @app.get("/v1/sessions/{session_id}/trajectory")
    async def trajectory(session_id: int, request: Request, format: str = "json") -> Response:
        state.enter("trajectory", request)
        state.session_or_404(session_id)
        frames = state.frames[session_id]
        if format == "kitti":
            return PlainTextResponse("".join(" ".join(f"{v:.6e}" for v in f["pose"]) + "\n" for f in frames))
        if format == "tum":
            return PlainTextResponse("".join(f"{f['timestamp']:.6f} 0 0 {f['index']} 0 0 0 1\n" for f in frames))
        if format != "json":
            raise ServiceFault(422, f"unknown format {format!r}", "invalid_input")
        out = [{"index": f["index"], "timestamp": f["timestamp"], "pose": f["pose"]} for f in frames]
        return JSONResponse({"session_id": session_id, "frames": out})

    @app.get("/v1/maps/{map_id}/keyframes")
    async def keyframes(
        map_id: int, request: Request, offset: Annotated[int, Query(ge=0)] = 0, limit: Annotated[int, Query(ge=1)] = 100
    ) -> dict[str, Any]:
        state.enter("keyframes", request)
        state.map_or_404(map_id)
        mine = [state.keyframe_out(k) for k in state.keyframes.values() if k["map_id"] == map_id]
        return {"data": mine[offset : offset + limit], "count": len(mine)}

    @app.get("/v1/keyframes/{keyframe_id}/image")
    async def keyframe_image(keyframe_id: int, request: Request) -> Response:
        state.enter("keyframe_image", request)
        if keyframe_id not in state.keyframes:
            raise ServiceFault(404, f"keyframe {keyframe_id} not found", "not_found")
        return Response(state.keyframes[keyframe_id]["image"], media_type="image/jpeg")

    @app.post("/v1/maps/{map_id}/relocalize")
    async def relocalize(
        map_id: int,
        request: Request,
        image: Annotated[UploadFile, File()],
        k: Annotated[int, Form(ge=1)] = 5,
        method: Annotated[str, Form(pattern="^(loose|tight)$")] = "loose",
        camera: Annotated[str | None, Form()] = None,
    ) -> dict[str, Any]:
        state.enter("relocalize", request)
        state.last_reloc_camera = CameraIn.model_validate_json(camera).model_dump() if camera else None
        state.map_or_404(map_id)
        query = await image.read()
        _check_image(query)
        # place recognition: a keyframe of the very same image comes first
        mine = sorted(
            (kf for kf in state.keyframes.values() if kf["map_id"] == map_id), key=lambda kf: kf["image"] != query
        )
        mine = mine[:k]
        if not mine:
            raise ServiceFault(409, f"map {map_id} has no keyframes yet", "conflict")
        candidates = [{"keyframe_id": kf["id"], "distance": 0.1 * i, "pose": kf["pose"]} for i, kf in enumerate(mine)]
        best = candidates[0]
        body = {
            "pose": best["pose"],
            "keyframe_id": best["keyframe_id"],
            "distance": best["distance"],
            "confidence": 0.9,
            "is_outlier": False,
            "method": method,
            "refined": method == "loose",
            "refinement": "pair" if method == "loose" else "none",
            "session_id": mine[0]["session_id"],
            "aligned": state.sessions[mine[0]["session_id"]]["aligned"],
            "candidates": candidates,
        }
        return state.shaped("relocalize", body)

    @app.get("/v1/maps/{map_id}/export")
    async def export(map_id: int, request: Request, format: str = "bundle") -> Response:
        state.enter("export", request)
        m = state.map_or_404(map_id)
        keyframes = [state.keyframe_out(k) for k in state.keyframes.values() if k["map_id"] == map_id]
        doc = {"name": m["name"], "description": m["description"], "keyframes": keyframes}
        payload = json.dumps(doc).encode() + b" " * state.export_padding_bytes
        broken, state.break_export_once = state.break_export_once, False

        async def chunks() -> Any:
            for start in range(0, len(payload), 65536):
                if broken and start >= len(payload) // 2:
                    raise RuntimeError("injected: connection lost half way")
                yield payload[start : start + 65536]

        disposition = f'attachment; filename="map_{map_id}.atdn.zip"'
        headers = {"Content-Disposition": disposition, "Content-Length": str(len(payload))}
        return StreamingResponse(chunks(), media_type="application/octet-stream", headers=headers)

    @app.post("/v1/maps/import", status_code=201)
    async def import_map(
        request: Request, bundle: Annotated[UploadFile, File()], name: Annotated[str | None, Form()] = None
    ) -> dict[str, Any]:
        state.enter("import", request)
        try:
            doc = json.loads(await bundle.read())
            name = name or doc["name"]
        except (ValueError, KeyError, TypeError):
            raise ServiceFault(422, "not a map bundle", "invalid_input") from None
        while any(m["name"] == name for m in state.maps.values()):
            name += " (imported)"
        return state.map_out(state.create_map(name, doc.get("description", "")))

    return app


def _check_image(data: bytes) -> None:
    if not data.startswith((b"\x89PNG\r\n\x1a\n", b"\xff\xd8")):
        raise ServiceFault(422, "an image is neither PNG nor JPEG", "invalid_input")


def _commit(state: FakeState, session: dict[str, Any], blobs: list[bytes], meta: str) -> dict[str, Any]:
    try:
        entries = json.loads(meta)["frames"]
        indices = [int(e["index"]) for e in entries]
        stamps = [float(e["timestamp"]) for e in entries]
    except (ValueError, KeyError, TypeError):
        raise ServiceFault(422, "meta must be {'frames': [{'index', 'timestamp'}, ...]}", "invalid_input") from None
    if len(entries) != len(blobs):
        raise ServiceFault(422, f"{len(blobs)} images but {len(entries)} meta entries", "invalid_input")
    if len(blobs) > state.max_batch_frames:
        raise ServiceFault(413, f"{len(blobs)} frames, at most {state.max_batch_frames} per batch", "payload_too_large")
    for blob in blobs:
        _check_image(blob)
    frames = state.frames[session["id"]]
    expected = len(frames)
    if indices[0] != expected:
        raise ServiceFault(409, f"session {session['id']} expects frame index {expected}, got {indices[0]}", "conflict")
    if indices != list(range(expected, expected + len(indices))):
        raise ServiceFault(422, "frame indices must be contiguous", "invalid_input")
    out, added = [], 0
    for index, stamp, blob in zip(indices, stamps, blobs, strict=True):
        keyframe_id = None
        if index % KEYFRAME_EVERY == 0:
            keyframe_id = state.new_id()
            state.keyframes[keyframe_id] = {
                "id": keyframe_id,
                "map_id": session["map_id"],
                "session_id": session["id"],
                "frame_index": index,
                "timestamp": stamp,
                "pose": synthetic_pose(index),
                "pose_session": session_frame_pose(index),
                "image": blob,
            }
            previous = next((f for f in reversed(frames) if f["keyframe_id"] is not None), None)
            if previous is not None:
                dz = index - previous["index"]
                state.add_edge(session["map_id"], "odometry", previous["keyframe_id"], keyframe_id, translation_z(dz))
            added += 1
        frame = {"index": index, "timestamp": stamp, "pose": synthetic_pose(index), "keyframe_id": keyframe_id}
        frames.append(frame)
        out.append({"index": index, "pose": frame["pose"], "keyframe_id": keyframe_id})
    return state.shaped("ingest", {"frames": out, "keyframes_added": added, "aligned": session["aligned"]})
