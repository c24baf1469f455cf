"""Ingest: one upload batch of a session becomes frames, poses, keyframes and embeddings.

One function, :func:`ingest_frames`, owns the whole operation and its transaction:

1. The batch is checked (meta, counts, indices, sizes) and every image decoded before any
   model runs; a bad batch stores nothing.
2. With an ``Idempotency-Key`` the request is claimed first (Stripe / IETF draft): a replay
   returns the stored response, the same key with another payload is 422, the same key while
   the first request runs is 409. The claim is a lease: a heartbeat renews it every
   ``HEARTBEAT`` while the request runs, and a claim whose heartbeat stopped for
   ``STALE_CLAIM`` (its process was killed) is taken over, so a vehicle's retry after a crash
   succeeds within seconds.
3. Flow and VO run on the whole batch at once, the encoder on its keyframes. VO continues across batches from
   the session's tail frame and speed track, which the database keeps, so it also continues
   across restarts. A session that declared no camera turn has it read from its drive
   (``models.mount``) once enough of its frame pairs tell it: that batch's frames and every
   later one's embed turned back by it, the earlier keyframes stay as they were embedded.
4. Frames, keyframes, the new tail, the estimated turn and the stored response are written in
   one transaction: a batch is all or nothing.
5. Only after the commit are the new keyframes added to the map's FAISS index; an index that
   misses them (a crash just here) catches up from the database at the next start.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np
from pydantic import ValidationError

from app.core.errors import Conflict, InvalidInput, PayloadTooLarge
from app.db import repositories as repo
from app.db.engine import begin_write
from app.db.models import IDEMPOTENCY_COMPLETED, IdempotencyRecord
from app.schemas import FramesMeta
from app.services.container import Services
from app.services.images import decode_image, encode_jpeg, encode_png
from app.services.maps import pose12
from app.services.pipeline import resize_for_network
from models.data.kitti import Intrinsics
from models.geometry import to_homogeneous
from models.keyframes import KeyframeSelector
from models.mount import heading_of_motion, mount_from_heading
from models.speed import SpeedTrack
from models.views import MAX_MOUNT_TURN_DEG, mount_rotation

log = logging.getLogger(__name__)

STALE_CLAIM = timedelta(seconds=15)
HEARTBEAT = timedelta(seconds=4)
# a session's turn is estimated over at most its last this many frames
MOUNT_WINDOW_FRAMES = 1000


@dataclass(frozen=True)
class Upload:
    """One uploaded file: its form filename (for error messages) and bytes."""

    filename: str
    data: bytes


@dataclass
class TurnEstimate:
    """A camera's turn on its car, read from its session's drive so far and one more batch.

    Called with the batch's poses (``Pipeline.process_batch``'s ``mount_of_poses``), it joins
    them to ``prior`` (the session's last frames, which end at the batch's first pose) and answers
    the turn's R_car_camera once ``min_pairs`` moving, nearly straight pairs tell it
    (``models.mount``), else None; ``yaw_deg``, ``pitch_deg`` and ``pairs`` then say what it was.
    """

    prior: np.ndarray  # (M, 3, 4) poses in the session frame
    min_pairs: int
    yaw_deg: float | None = None
    pitch_deg: float | None = None
    pairs: int = 0

    def __call__(self, poses: np.ndarray) -> np.ndarray | None:
        heading = heading_of_motion(np.concatenate([to_homogeneous(self.prior), np.asarray(poses)]))
        if heading is None or heading.pairs < self.min_pairs:
            return None
        yaw, pitch = mount_from_heading(heading)
        if max(abs(yaw), abs(pitch)) >= MAX_MOUNT_TURN_DEG:  # not a camera looking ahead: left as it is
            return None
        self.yaw_deg, self.pitch_deg = yaw, pitch
        self.pairs = heading.pairs
        return mount_rotation(self.yaw_deg, self.pitch_deg)

    @property
    def settled(self) -> bool:
        return self.yaw_deg is not None


def parse_meta(meta: str) -> FramesMeta:
    try:
        return FramesMeta.model_validate_json(meta)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'meta'}: {e['msg']}" for e in exc.errors()[:5])
        raise InvalidInput(f"meta is not valid: {problems}") from None


def request_fingerprint(meta: FramesMeta, uploads: Sequence[Upload]) -> str:
    """What makes two requests "the same" for an Idempotency-Key: the meta and the image bytes."""
    h = hashlib.sha256(json.dumps(meta.model_dump(), sort_keys=True).encode())
    for u in uploads:
        h.update(hashlib.sha256(u.data).digest())
    return h.hexdigest()


def ingest_frames(
    services: Services,
    *,
    session_id: int,
    uploads: Sequence[Upload],
    meta: str,
    idempotency_key: str | None = None,
) -> tuple[int, dict[str, Any]]:
    """Process and store one batch; returns (HTTP status, response body)."""
    settings = services.settings
    parsed = parse_meta(meta)
    if not uploads:
        raise InvalidInput("no images in the batch")
    if len(uploads) > settings.max_batch_frames:
        raise PayloadTooLarge(f"{len(uploads)} images in one batch; at most {settings.max_batch_frames} are allowed")
    if len(parsed.frames) != len(uploads):
        raise InvalidInput(f"meta lists {len(parsed.frames)} frames but {len(uploads)} images were sent")
    indices = [f.index for f in parsed.frames]
    if indices != list(range(indices[0], indices[0] + len(indices))):
        raise InvalidInput(f"frame indices must be consecutive and ascending, got {indices[:8]}")

    record: IdempotencyRecord | None = None
    if idempotency_key is not None:
        with services.sessions() as db:
            begin_write(db)
            repo.get_session(db, session_id=session_id)  # 404 before claiming anything
            record = repo.idempotency_begin(
                db,
                scope=f"session:{session_id}:frames",
                key=idempotency_key,
                request_hash=request_fingerprint(parsed, uploads),
                stale_after=STALE_CLAIM,
            )
            db.commit()
            if record.status == IDEMPOTENCY_COMPLETED:
                return int(record.status_code or 200), json.loads(record.response_json or "{}")
    try:
        with services.activity.upload(), _heartbeat(services, record):
            return _ingest(services, session_id=session_id, uploads=uploads, meta=parsed, record=record)
    except BaseException:
        if record is not None:
            with services.sessions() as db:
                begin_write(db)
                repo.idempotency_release(db, record=record)
                db.commit()
        raise


@contextmanager
def _heartbeat(services: Services, record: IdempotencyRecord | None) -> Iterator[None]:
    """Renew the request's idempotency claim every ``HEARTBEAT`` until the block ends."""
    if record is None:
        yield
        return
    stop = threading.Event()
    record_id = record.id

    def beat() -> None:
        while not stop.wait(HEARTBEAT.total_seconds()):
            try:
                with services.sessions() as db:
                    begin_write(db)
                    alive = repo.idempotency_heartbeat(db, record_id=record_id)
                    db.commit()
            except Exception:  # a missed beat only shortens the lease; the request goes on
                log.warning("idempotency heartbeat failed", exc_info=True)
                continue
            if not alive:
                return

    thread = threading.Thread(target=beat, name="idempotency-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def _ingest(
    services: Services,
    *,
    session_id: int,
    uploads: Sequence[Upload],
    meta: FramesMeta,
    record: IdempotencyRecord | None,
) -> tuple[int, dict[str, Any]]:
    pipeline = services.pipeline
    with services.sessions() as db:
        drive = repo.get_session(db, session_id=session_id)
        first = meta.frames[0].index
        if first != drive.next_index:
            raise Conflict(f"session {session_id} expects frame index {drive.next_index} next, got {first}")
        map_row = repo.get_map(db, map_id=drive.map_id)
        encoder_version = map_row.encoder_version
        camera = Intrinsics(drive.fx, drive.fy, drive.cx, drive.cy, drive.width, drive.height)
        mount_height_m = drive.mount_height_m
        mount = drive.mount_rotation
        turn = None
        if drive.mount_source is None and services.settings.mount_estimate_pairs > 0:
            prior = repo.recent_session_poses(db, session_id=session_id, limit=MOUNT_WINDOW_FRAMES)
            turn = TurnEstimate(prior, services.settings.mount_estimate_pairs)
        tail_png = drive.tail_image
        tail_pose = drive.tail_pose
        speed_track = SpeedTrack.from_bytes(drive.speed_track)
        last_kf = repo.last_keyframe_of_session(db, session_id=session_id)
        map_id = drive.map_id
        next_index = drive.next_index

    size = (camera.width, camera.height)
    t_decode = time.perf_counter()
    rgb = [
        decode_image(
            u.data, name=f"image {k} ({u.filename})", max_pixels=services.settings.max_image_pixels, expect_size=size
        )
        for k, u in enumerate(uploads)
    ]
    net_size = pipeline.image_size
    images = resize_for_network(rgb, net_size)
    pipeline.times.add("decode", time.perf_counter() - t_decode, len(images))
    tail = None
    if tail_png is not None and tail_pose is not None:
        tail = decode_image(bytes(tail_png), name="session tail", max_pixels=net_size[0] * net_size[1])
    selector = KeyframeSelector.from_state(
        {
            "config": pipeline.keyframe_config.to_dict(),
            "frames_seen": next_index,
            "keyframes_selected": 0,
            "last_pose": None if last_kf is None else to_homogeneous(last_kf.pose_session).tolist(),
            "last_embedding": None if last_kf is None else last_kf.embedding.tolist(),
        }
    )
    out = pipeline.process_batch(
        images=images,
        intrinsics=camera.scaled(*net_size),
        camera_height_m=mount_height_m,
        mount=mount,
        mount_of_poses=turn,
        tail_image=tail,
        tail_pose=None if tail_pose is None else to_homogeneous(tail_pose),
        selector=selector,
        encoder_version=encoder_version,
        timestamps=np.array([f.timestamp for f in meta.frames]),
        speed_track=speed_track,
    )
    embedding_of = {int(k): out.embeddings[j] for j, k in enumerate(out.keyframes)}
    new_frames = [
        repo.NewFrame(
            index=f.index,
            timestamp=f.timestamp,
            pose=out.poses[k],
            keyframe=repo.NewKeyframe(
                embedding=embedding_of[k],
                image_jpeg=encode_jpeg(images[k]),
            )
            if k in embedding_of
            else None,
        )
        for k, f in enumerate(meta.frames)
    ]
    t_db = time.perf_counter()
    with services.sessions() as db:
        begin_write(db)
        result = repo.append_frames(
            db,
            session_id=session_id,
            frames=new_frames,
            tail_image=encode_png(images[-1]),
            tail_pose=out.poses[-1],
            speed_track=out.speed_track.to_bytes(),
        )
        if turn is not None and turn.settled and result.session.mount_source is None:
            assert turn.yaw_deg is not None and turn.pitch_deg is not None
            repo.set_estimated_mount(
                db,
                session_id=session_id,
                yaw_deg=turn.yaw_deg,
                pitch_deg=turn.pitch_deg,
                since_index=first,
                pairs=turn.pairs,
            )
            log.info(
                "session %d: camera turn estimated from %d frame pairs: yaw %.2f, pitch %.2f degrees",
                session_id,
                turn.pairs,
                turn.yaw_deg,
                turn.pitch_deg,
            )
        kf_of = {k.frame_index: k.id for k in result.keyframes}
        # poses in the map frame as of this commit (the session's own frame while unaligned)
        T_map_session = to_homogeneous(result.session.T_map_session)
        body = {
            "frames": [
                {"index": f.index, "pose": pose12(T_map_session @ out.poses[k]), "keyframe_id": kf_of.get(f.index)}
                for k, f in enumerate(meta.frames)
            ],
            "keyframes_added": len(result.keyframes),
            "aligned": bool(result.session.aligned),
        }
        if record is not None:
            # the claim was made (and committed) in another session: complete it in this one,
            # so that the stored response commits together with the frames
            live = repo.idempotency_get(db, scope=record.scope, key=record.key)
            if live is None or live.id != record.id:
                raise Conflict(f"idempotency key {record.key!r} was released while its request ran; retry")
            repo.idempotency_complete(db, record=live, status_code=200, response_json=json.dumps(body))
        db.commit()
        kf_ids = np.array([k.id for k in result.keyframes], dtype=np.int64)
    t_index = time.perf_counter()
    pipeline.times.add("database", t_index - t_db, len(new_frames))
    if len(kf_ids):
        services.index.add(map_id, kf_ids, out.embeddings)  # the keyframes' in frame order, as their ids
        services.note_added(map_id, len(kf_ids))
        services.worker_wake.set()
    pipeline.times.add("index", time.perf_counter() - t_index, len(new_frames))
    services.counters.ingested(len(new_frames), len(kf_ids))
    return 200, body
