"""Map export (KITTI, TUM, JSON, a COLMAP model, bundle) and bundle import.

A bundle is one zip archive that a vehicle can relocalize from offline, with no server
(``models.bundle.load_bundle``)::

    manifest.json     format and version, the map, counts, model versions, sha256 of every member
    sessions.json     the sessions: vehicle, camera, T_map_session
    keyframes.json    per keyframe, in row order: id, session, frame index, timestamp, pose
    embeddings.npy    (N, D) float32, the keyframes' embeddings in the same order
    index.faiss       the map's FAISS index (app/index format), ids = keyframe ids
    mapper.pt         the mapping-encoder weights that made the embeddings (the map, §2.2.2)
    images/<id>.jpg   every keyframe image

The COLMAP export (``export_colmap``) is a zip of a COLMAP text model, ``cameras.txt``,
``images.txt`` and an empty ``points3D.txt``, beside ``images/<id>.jpg``: what hloc needs to
triangulate a reference model from our poses and localize against it.

Import refuses anything but these names (so no path can escape), checks every size against
the limits before reading, and every checksum before writing; then it creates a new map
whose keyframes, embeddings and encoder are the bundle's. Ids are new; the index is rebuilt
from the database, which stays the source of truth.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import tempfile
import uuid
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np
from sqlalchemy.orm import Session

from app.core.errors import Conflict, InvalidInput, PayloadTooLarge, ServiceError
from app.db import repositories as repo
from app.db.engine import begin_write
from app.db.models import MOUNT_DECLARED, MOUNT_ESTIMATED
from app.services.container import Services
from app.services.images import image_format, image_size
from app.services.mapbuilder import MapBuilder
from app.services.maps import camera_out, delete_map, get_map, graph_fields, map_out, mount_out, pose12
from app.services.merge import merge_maps
from app.services.relocalize import heads_of
from models.bundle import BUNDLE_FORMAT, BUNDLE_VERSION
from models.data.kitti import Intrinsics, format_kitti_poses, format_tum_trajectory
from models.errors import WeightsError
from models.geometry import matrix_to_quaternion, se3_inverse, to_homogeneous
from models.reloc import RELOC_HEAD_FORMAT
from models.views import MAX_MOUNT_TURN_DEG

_IMAGE_NAME = re.compile(r"^images/(\d{1,19})\.jpg$")
HEAD_MEMBER = "reloc_head.pt"  # optional: the map's tight-coupling head, when one is trained
_FIXED = ("manifest.json", "sessions.json", "keyframes.json", "embeddings.npy", "index.faiss", "mapper.pt")


@contextmanager
def _snapshot(services: Services) -> Iterator[Session]:
    """One read transaction that sees one state of the database for an export's every read:
    REPEATABLE READ on Postgres (READ COMMITTED would let an ingest show up between two
    reads); on SQLite a transaction is a snapshot already (WAL readers see the commit they began at)."""
    with services.sessions() as db:
        if services.engine.dialect.name == "postgresql":
            db.connection(execution_options={"isolation_level": "REPEATABLE READ"})
        yield db


def _keyframe_rows(db: Session, map_id: int) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    summary = repo.get_map_summary(db, map_id=map_id)
    sessions = repo.list_sessions(db, map_id=map_id)
    rows = []
    offset = 0
    while True:
        page = repo.keyframe_page(db, map_id=map_id, offset=offset, limit=2000)
        rows.extend(page)
        offset += len(page)
        if len(page) < 2000:
            break
    keyframes = [
        {
            "id": k.id,
            "session_id": k.session_id,
            "frame_index": k.frame_index,
            "timestamp": k.timestamp,
            "pose": pose12(k.pose),
            "pose_session": pose12(k.pose_session),
            "encoder_version": k.encoder_version,
        }
        for k in rows
    ]
    sess = [
        {
            "id": s.id,
            "vehicle_id": s.vehicle_id,
            "camera": camera_out(s),
            **mount_out(s),
            "T_map_session": pose12(s.T_map_session),
            "aligned": bool(s.aligned),
            "frames": s.next_index,
        }
        for s in sessions
    ]
    return {"summary": summary, "sessions": sess, "graph": graph_fields(db, map_id)}, keyframes


def _json_map(m: dict[str, Any]) -> dict[str, Any]:
    """A map's fields as JSON takes them: its times (created, and optimised once the worker has
    run) as ISO 8601 text."""
    return {k: (v.isoformat() if hasattr(v, "isoformat") else v) for k, v in m.items()}


def export_text(services: Services, *, map_id: int, fmt: str) -> tuple[str, str]:
    """(body, filename) of the keyframe poses as ``kitti`` / ``tum`` text or ``json``."""
    with _snapshot(services) as db:
        info, keyframes = _keyframe_rows(db, map_id)
    name = info["summary"].map.name
    poses = np.array([np.asarray(k["pose"]).reshape(3, 4) for k in keyframes]).reshape(-1, 3, 4)
    if fmt == "kitti":
        return (format_kitti_poses(to_homogeneous(poses)) if len(poses) else ""), f"map_{map_id}_keyframes.txt"
    if fmt == "tum":
        stamps = [k["timestamp"] for k in keyframes]
        body = format_tum_trajectory(stamps, to_homogeneous(poses)) if len(poses) else ""
        return body, f"map_{map_id}_keyframes.tum"
    if fmt == "json":
        m = _json_map(map_out(info["summary"], info["graph"]))
        return json.dumps({"map": m, "sessions": info["sessions"], "keyframes": keyframes}), f"map_{map_id}.json"
    raise InvalidInput(f"unknown export format {fmt!r}; use bundle, kitti, tum or json ({name})")


def export_bundle(services: Services, *, map_id: int) -> tuple[IO[bytes], str]:
    """The map bundle as a temporary file (rewound), and its download name; every table, vector
    and image read in one snapshot, so a concurrent ingest is in the bundle whole or not at all."""
    with _snapshot(services) as db:
        return _export_bundle(services, db, map_id)


def _export_bundle(services: Services, db: Session, map_id: int) -> tuple[IO[bytes], str]:
    info, keyframes = _keyframe_rows(db, map_id)
    summary = info["summary"]
    version = summary.map.encoder_version
    if any(k["encoder_version"] != version for k in keyframes):
        raise Conflict(f"map {map_id} holds keyframes of several encoder versions; re-embed it before export")
    vec = repo.keyframes_after(db, map_id=map_id, after_id=-1, limit=len(keyframes) + 1, encoder_version=version)
    wanted = {int(kf["id"]) for kf in keyframes}
    # the bundle's index is built from the snapshot's vectors, not taken from the live index,
    # which may already hold keyframes committed after the snapshot
    index = services.index.build(map_id, vec.ids, vec.embeddings, encoder_version=version) if len(vec) else None
    by_id = {int(i): r for r, i in enumerate(vec.ids)}
    dim = vec.embeddings.shape[1] if len(vec) else 0
    embeddings = np.stack([vec.embeddings[by_id[k["id"]]] for k in keyframes]) if keyframes else np.zeros((0, dim))
    members: dict[str, bytes] = {
        "sessions.json": json.dumps(info["sessions"]).encode(),
        "keyframes.json": json.dumps(
            [{k: v for k, v in kf.items() if k != "encoder_version"} for kf in keyframes]
        ).encode(),
        "embeddings.npy": _npy(embeddings.astype(np.float32)),
        "index.faiss": index.to_bytes() if index is not None else b"",
        "mapper.pt": services.pipeline.encoders.path(version).read_bytes(),
    }
    # the map's tight-coupling head travels with it, if the worker trained one on these poses
    head = heads_of(services).current(map_id, version, int(summary.map.revision))
    if head is not None:
        members[HEAD_MEMBER] = head.path.read_bytes()
    # handed to the response, which closes it when the download is done
    out = tempfile.TemporaryFile()  # noqa: SIM115
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as z:
        checksums = {name: hashlib.sha256(data).hexdigest() for name, data in members.items()}
        for name, data in members.items():
            z.writestr(name, data, compress_type=zipfile.ZIP_STORED if name.endswith((".npy", ".pt")) else None)
        for kid, jpeg in repo.keyframe_images(db, map_id=map_id):
            if kid not in wanted:  # committed after the snapshot's keyframe list: not in this bundle
                continue
            name = f"images/{kid}.jpg"
            checksums[name] = hashlib.sha256(jpeg).hexdigest()
            z.writestr(name, jpeg, compress_type=zipfile.ZIP_STORED)
        m = map_out(summary, info["graph"])
        manifest = {
            "format": BUNDLE_FORMAT,
            "format_version": BUNDLE_VERSION,
            "map": _json_map(m),
            "counts": {"keyframes": len(keyframes), "sessions": len(info["sessions"])},
            "embedding_dim": int(dim),
            "models": {**services.pipeline.versions(), "mapper": version},
            "image_size": list(services.pipeline.image_size),
            "checksums": checksums,
        }
        if head is not None:
            manifest["reloc_head"] = {"file": HEAD_MEMBER, "keyframes": head.keyframes, "format": RELOC_HEAD_FORMAT}
        z.writestr("manifest.json", json.dumps(manifest, indent=1))
    out.seek(0)
    return out, f"map_{map_id}.atdn.zip"


def export_colmap(services: Services, *, map_id: int) -> tuple[IO[bytes], str]:
    """The map's keyframes as a COLMAP text model beside their images: a temporary zip file
    (rewound) and its download name, every pose and image read in one snapshot.

    The poses are those of the other exports (map frame for aligned sessions); COLMAP stores
    the inverse, world to camera. One PINHOLE camera per session and image size.
    """
    with _snapshot(services) as db:
        info, keyframes = _keyframe_rows(db, map_id)
        wanted = {int(kf["id"]) for kf in keyframes}
        sizes: dict[int, tuple[int, int]] = {}
        # handed to the response, which closes it when the download is done
        out = tempfile.TemporaryFile()  # noqa: SIM115
        with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as z:
            for kid, jpeg in repo.keyframe_images(db, map_id=map_id):
                if kid not in wanted:  # committed after the snapshot's keyframe list
                    continue
                size = image_size(jpeg, "jpeg") if image_format(jpeg) == "jpeg" else None
                if size is None:
                    raise ServiceError(f"keyframe {kid}: the stored image is not a JPEG with a size")
                sizes[kid] = size
                z.writestr(f"images/{kid}.jpg", jpeg, compress_type=zipfile.ZIP_STORED)
            for name, text in colmap_text_model(info["sessions"], keyframes, sizes).items():
                z.writestr(name, text)
    out.seek(0)
    return out, f"map_{map_id}.colmap.zip"


def colmap_text_model(
    sessions: list[dict[str, Any]], keyframes: list[dict[str, Any]], sizes: dict[int, tuple[int, int]]
) -> dict[str, str]:
    """The files of the COLMAP text model (name -> text) of the keyframes (``_keyframe_rows``'
    shapes), whose stored images have the (width, height) ``sizes`` by keyframe id.

    A session's camera is scaled from its declared size to its images' and moved to COLMAP's
    pixel convention: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), we (as
    OpenCV and KITTI) at (0, 0), so cx and cy gain half a pixel. An image is named
    ``<keyframe id>.jpg`` (under ``images/``) and posed by ``cam_from_world``, the inverse of
    our ``T_map_camera``: the quaternion qw qx qy qz, then the translation. There are no
    points (hloc triangulates them from the images and these poses).
    """
    declared = {int(s["id"]): s["camera"] for s in sessions}
    camera_ids: dict[tuple[int, int, int], int] = {}
    camera_lines = []
    image_lines = []
    T_map_camera = to_homogeneous(
        np.array([np.asarray(kf["pose"]).reshape(3, 4) for kf in keyframes]).reshape(-1, 3, 4)
    )
    T_camera_map = se3_inverse(T_map_camera)
    q_xyzw = matrix_to_quaternion(T_camera_map[:, :3, :3])
    for kf, T, q in zip(keyframes, T_camera_map, q_xyzw, strict=True):
        kid, sid = int(kf["id"]), int(kf["session_id"])
        width, height = sizes[kid]
        key = (sid, width, height)
        if key not in camera_ids:
            camera_ids[key] = len(camera_ids) + 1
            c = declared[sid]
            k = Intrinsics(c["fx"], c["fy"], c["cx"], c["cy"], c["width"], c["height"]).scaled(width, height)
            params = _floats([k.fx, k.fy, k.cx + 0.5, k.cy + 0.5])
            camera_lines.append(f"{camera_ids[key]} PINHOLE {width} {height} {params}")
        pose = _floats([q[3], q[0], q[1], q[2], *T[:3, 3]])
        image_lines.append(f"{kid} {pose} {camera_ids[key]} {kid}.jpg\n\n")  # no 2D points: an empty second line
    cameras = (
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"# Number of cameras: {len(camera_lines)}\n" + "".join(line + "\n" for line in camera_lines)
    )
    images = (
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        f"# Number of images: {len(image_lines)}, mean observations per image: 0\n" + "".join(image_lines)
    )
    points = (
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n"
    )
    return {"cameras.txt": cameras, "images.txt": images, "points3D.txt": points}


def _floats(values: Any) -> str:
    return " ".join(repr(float(v)) for v in values)


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def import_bundle(
    services: Services,
    *,
    bundle: IO[bytes],
    name: str | None = None,
    max_bytes: int,
    merge_into: int | None = None,
    builder: MapBuilder | None = None,
) -> dict[str, Any]:
    """Create a new map from a bundle, or merge it into ``merge_into``; returns the resulting map.

    A merge imports the bundle as a map of its own first, then merges it (``merge.merge_maps``);
    when the two share no verified overlap the imported map is deleted again and the Conflict
    goes to the caller: nothing is stored.
    """
    if merge_into is None:
        return _import_bundle(services, bundle=bundle, name=name, max_bytes=max_bytes)
    get_map(services, map_id=merge_into)  # 404 before reading anything
    staged = _import_bundle(
        services, bundle=bundle, name=f"{name or 'bundle'} (merging {uuid.uuid4().hex[:8]})", max_bytes=max_bytes
    )
    try:
        return merge_maps(services, target_id=merge_into, source_id=staged["id"], builder=builder)
    except BaseException:
        delete_map(services, map_id=staged["id"])
        raise


def _import_bundle(services: Services, *, bundle: IO[bytes], name: str | None, max_bytes: int) -> dict[str, Any]:
    try:
        z = zipfile.ZipFile(bundle)
    except (zipfile.BadZipFile, OSError) as exc:
        raise InvalidInput(f"bundle is not a zip archive ({exc})") from None
    with z:
        infos = {i.filename: i for i in z.infolist()}
        for fname in infos:
            if fname not in _FIXED and fname != HEAD_MEMBER and not _IMAGE_NAME.match(fname):
                raise InvalidInput(f"bundle member {fname!r} is not part of the bundle format")
        missing = [f for f in _FIXED if f not in infos]
        if missing:
            raise InvalidInput(f"bundle lacks {', '.join(missing)}")
        total = sum(i.file_size for i in infos.values())
        if total > max_bytes:
            raise PayloadTooLarge(f"bundle unpacks to {total} bytes, more than the {max_bytes} allowed")

        def read(fname: str) -> bytes:
            data = z.read(fname)
            if hashlib.sha256(data).hexdigest() != checksums.get(fname):
                raise InvalidInput(f"bundle member {fname} does not match its checksum in manifest.json")
            return data

        checksums: dict[str, str] = {}
        try:
            manifest = json.loads(z.read("manifest.json"))
            checksums = dict(manifest["checksums"])
            if manifest.get("format") != BUNDLE_FORMAT or manifest.get("format_version") != BUNDLE_VERSION:
                raise InvalidInput(
                    f"bundle format {manifest.get('format')!r} v{manifest.get('format_version')!r} is not "
                    f"{BUNDLE_FORMAT!r} v{BUNDLE_VERSION}"
                )
            sessions = json.loads(read("sessions.json"))
            keyframes = json.loads(read("keyframes.json"))
            embeddings = np.load(io.BytesIO(read("embeddings.npy")), allow_pickle=False)
            mapper_bytes = read("mapper.pt")
            head_bytes = read(HEAD_MEMBER) if HEAD_MEMBER in infos else None
            source_map = manifest["map"]
        except (ValueError, KeyError, TypeError) as exc:
            raise InvalidInput(f"bundle manifest or tables are malformed ({exc.__class__.__name__}: {exc})") from None
        _check_tables(manifest, sessions, keyframes)
        if embeddings.ndim != 2 or len(embeddings) != len(keyframes):
            raise InvalidInput(f"embeddings.npy has shape {embeddings.shape} for {len(keyframes)} keyframes")
        images = {}
        for kf in keyframes:
            fname = f"images/{int(kf['id'])}.jpg"
            if fname not in infos:
                raise InvalidInput(f"bundle lacks {fname}")
            data = read(fname)
            if image_format(data) != "jpeg":
                raise InvalidInput(f"{fname} is not a JPEG image")
            images[int(kf["id"])] = data

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mapper.pt"
        path.write_bytes(mapper_bytes)
        try:
            version = services.pipeline.encoders.register(path)
        except WeightsError as exc:  # the client's file, not the service's weights: 422, not 503
            raise InvalidInput(f"the bundle's mapper.pt is not a mapping encoder ({exc})") from None
    if version != manifest["models"].get("mapper"):
        raise InvalidInput(f"mapper.pt has version {version}, the manifest says {manifest['models'].get('mapper')!r}")

    new_name = (name or source_map.get("name") or "imported map").strip()
    with services.sessions() as db:
        begin_write(db)
        row = repo.create_map(
            db, name=new_name, description=str(source_map.get("description", "")), encoder_version=version
        )
        session_ids = {}
        for s in sessions:
            cam = s["camera"]
            try:
                T_map_session = np.asarray(s["T_map_session"], dtype=np.float64)
            except (ValueError, TypeError):
                raise InvalidInput(f"sessions.json: session {s['id']} has a malformed T_map_session") from None
            new = repo.create_session(
                db,
                map_id=row.id,
                vehicle_id=str(s["vehicle_id"]),
                fx=float(cam["fx"]),
                fy=float(cam["fy"]),
                cx=float(cam["cx"]),
                cy=float(cam["cy"]),
                width=int(cam["width"]),
                height=int(cam["height"]),
                mount_height_m=None if cam.get("mount_height_m") is None else float(cam["mount_height_m"]),
                mount_yaw_deg=_optional_float(cam, "mount_yaw_deg"),
                mount_pitch_deg=_optional_float(cam, "mount_pitch_deg"),
                # older bundles lack where the turn came from: a turn given is then taken as declared
                mount_source=s.get("mount_source"),
                mount_since_index=s.get("mount_since_index"),
                mount_pairs=s.get("mount_pairs"),
                T_map_session=T_map_session,
                closed=True,
                next_index=int(s.get("frames", 0)),
                aligned=None if s.get("aligned") is None else bool(s["aligned"]),
            )
            session_ids[int(s["id"])] = new.id
        try:
            items = [
                repo.ImportedKeyframe(
                    session_id=session_ids[int(kf["session_id"])],
                    frame_index=int(kf["frame_index"]),
                    timestamp=float(kf["timestamp"]),
                    pose=np.asarray(kf["pose"], dtype=np.float64),
                    pose_session=None
                    if kf.get("pose_session") is None
                    else np.asarray(kf["pose_session"], dtype=np.float64),
                    embedding=embeddings[r],
                    image_jpeg=images[int(kf["id"])],
                )
                for r, kf in enumerate(keyframes)
            ]
        except (KeyError, ValueError, TypeError) as exc:
            raise InvalidInput(f"keyframes.json is malformed ({exc.__class__.__name__}: {exc})") from None
        repo.import_keyframes(db, map_id=row.id, keyframes=items)
        if head_bytes is not None:
            # before the commit: a head that is not one refuses the whole import
            try:
                heads_of(services).install(row.id, version, int(row.revision), head_bytes)
            except WeightsError as exc:
                raise InvalidInput(f"the bundle's {HEAD_MEMBER} is not a usable relocalization head ({exc})") from None
        try:
            db.commit()
        except BaseException:
            heads_of(services).drop(row.id)
            raise
        map_id = row.id
    services.index.rebuild(map_id)
    return map_out_by_id(services, map_id)


def _optional_float(camera: dict[str, Any], name: str) -> float | None:
    """A camera field that older bundles lack (None there); :func:`_check_tables` checked its type."""
    value = camera.get(name)
    return None if value is None else float(value)


def _check_tables(manifest: Any, sessions: Any, keyframes: Any) -> None:
    """The shapes the import relies on, each refusal naming the table and the field (422)."""
    if not isinstance(manifest, dict) or not isinstance(manifest.get("models"), dict):
        raise InvalidInput("manifest.json has no models object")
    if not isinstance(manifest.get("map"), dict):
        raise InvalidInput("manifest.json has no map object")
    if not isinstance(sessions, list) or not isinstance(keyframes, list):
        raise InvalidInput("sessions.json and keyframes.json must be JSON lists")
    fields = {"id": int, "vehicle_id": str, "camera": dict, "T_map_session": list}
    for i, s in enumerate(sessions):
        for name, kind in fields.items():
            if not isinstance(s, dict) or not isinstance(s.get(name), kind) or isinstance(s.get(name), bool):
                raise InvalidInput(f"sessions.json[{i}]: field {name!r} is missing or not a {kind.__name__}")
        for name in ("fx", "fy", "cx", "cy", "width", "height"):
            value = s["camera"].get(name)
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise InvalidInput(f"sessions.json[{i}].camera: field {name!r} is missing or not a number")
        for name, low, high in (  # optional; older bundles lack the turn
            ("mount_height_m", 0.0, 10.0),  # the height above 0
            ("mount_yaw_deg", -MAX_MOUNT_TURN_DEG, MAX_MOUNT_TURN_DEG),
            ("mount_pitch_deg", -MAX_MOUNT_TURN_DEG, MAX_MOUNT_TURN_DEG),
        ):
            value = s["camera"].get(name)
            if value is None:
                continue
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise InvalidInput(f"sessions.json[{i}].camera: field {name!r} is not a number")
            above_zero = name == "mount_height_m"
            if not low <= value <= high or (above_zero and value == 0):
                span = f"{'(' if above_zero else '['}{low:g}, {high:g}]"
                raise InvalidInput(f"sessions.json[{i}].camera: field {name!r} must lie in {span}, got {value}")
        source = s.get("mount_source")
        if source is not None and source not in (MOUNT_DECLARED, MOUNT_ESTIMATED):
            raise InvalidInput(
                f"sessions.json[{i}]: field 'mount_source' must be {MOUNT_DECLARED!r}, {MOUNT_ESTIMATED!r} or null, "
                f"got {source!r}"
            )
        for name in ("mount_since_index", "mount_pairs"):
            value = s.get(name)
            if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 0):
                raise InvalidInput(f"sessions.json[{i}]: field {name!r} must be a count of 0 or more, got {value!r}")
    known = {s["id"] for s in sessions}
    for i, kf in enumerate(keyframes):
        for name, kinds in (
            ("id", (int,)),
            ("session_id", (int,)),
            ("frame_index", (int,)),
            ("timestamp", (int, float)),
        ):
            value = kf.get(name) if isinstance(kf, dict) else None
            if not isinstance(value, kinds) or isinstance(value, bool):
                raise InvalidInput(f"keyframes.json[{i}]: field {name!r} is missing or not a number")
        if kf["session_id"] not in known:
            raise InvalidInput(f"keyframes.json[{i}]: session {kf['session_id']} is not in sessions.json")
        if not isinstance(kf.get("pose"), list):
            raise InvalidInput(f"keyframes.json[{i}]: field 'pose' is missing or not a list")


def map_out_by_id(services: Services, map_id: int) -> dict[str, Any]:
    with services.sessions() as db:
        return map_out(repo.get_map_summary(db, map_id=map_id), graph_fields(db, map_id))
