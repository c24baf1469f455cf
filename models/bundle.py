"""Relocalizing from a map bundle alone, with no server: what a vehicle does offline.

A bundle (see ``app/services/bundles.py`` for how the service writes it) is a zip archive, or
the folder it unpacks to, holding the map's keyframe poses, embeddings, images and the
mapping-encoder weights that made the embeddings. The paper's point (§2.2.2) is that those
weights *are* the map; with them and the keyframes, relocalization needs nothing else.

The search is exact numpy over ``embeddings.npy`` (the service's FAISS file is in the bundle
too, for servers; the vision core does not depend on faiss).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from models.data.kitti import Intrinsics
from models.errors import DataFormatError
from models.geometry import to_homogeneous
from models.loops import pair_motion
from models.mapper import MappingEncoder, embed_images, load_mapper
from models.reloc import KeyframeSet, LooseRelocConfig, PairMotion, RelocResult, relocalize_loose
from models.views import is_canonical, mount_rotation, same_camera
from models.vo import VisualOdometry

BUNDLE_FORMAT = "atdn-map-bundle"
BUNDLE_VERSION = 1


def unpack_bundle(archive: str | Path, dest: str | Path) -> Path:
    """Unpack a bundle zip into ``dest``, refusing any member outside the bundle's names."""
    archive, dest = Path(archive), Path(dest)
    try:
        with zipfile.ZipFile(archive) as z:
            for name in z.namelist():
                parts = Path(name).parts
                if Path(name).is_absolute() or ".." in parts or (len(parts) > 1 and parts[0] != "images"):
                    raise DataFormatError(archive, f"member {name!r} is not part of a map bundle")
            z.extractall(dest)
    except zipfile.BadZipFile as exc:
        raise DataFormatError(archive, f"not a zip archive ({exc})") from None
    return dest


@dataclass
class OfflineMap:
    """A map loaded from an unpacked bundle folder."""

    folder: Path
    manifest: dict[str, Any]
    keyframes: KeyframeSet
    sessions: list[dict[str, Any]]
    session_of: np.ndarray
    encoder: MappingEncoder
    vo: VisualOdometry | None = None

    @classmethod
    def load(cls, folder: str | Path, vo_weights: str | Path | None = None, verify: bool = True) -> OfflineMap:
        """Read and check a bundle folder; with ``vo_weights``, answers are refined by VO."""
        folder = Path(folder)
        manifest_path = folder / "manifest.json"
        if not manifest_path.is_file():
            raise DataFormatError(manifest_path, "bundle manifest not found")
        try:
            manifest = json.loads(manifest_path.read_text())
        except ValueError as exc:
            raise DataFormatError(manifest_path, f"not JSON ({exc})") from None
        if manifest.get("format") != BUNDLE_FORMAT or manifest.get("format_version") != BUNDLE_VERSION:
            raise DataFormatError(manifest_path, f"not a {BUNDLE_FORMAT} v{BUNDLE_VERSION} manifest")
        if verify:
            for name, digest in manifest.get("checksums", {}).items():
                path = folder / name
                if not path.is_file() or hashlib.sha256(path.read_bytes()).hexdigest() != digest:
                    raise DataFormatError(path, "missing or does not match its checksum in manifest.json")
        rows = json.loads((folder / "keyframes.json").read_text())
        sessions = json.loads((folder / "sessions.json").read_text())
        embeddings = np.load(folder / "embeddings.npy", allow_pickle=False)
        if len(embeddings) != len(rows):
            raise DataFormatError(folder / "embeddings.npy", f"{len(embeddings)} embeddings for {len(rows)} keyframes")
        ids = np.array([int(r["id"]) for r in rows], dtype=np.int64)
        poses = to_homogeneous(np.array([r["pose"] for r in rows], dtype=np.float64).reshape(-1, 3, 4))
        session_of = np.array([int(r["session_id"]) for r in rows], dtype=np.int64)

        def image(keyframe_id: int) -> np.ndarray:
            import cv2

            path = folder / "images" / f"{int(keyframe_id)}.jpg"
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise DataFormatError(path, "keyframe image missing or unreadable")
            return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

        encoder = load_mapper(folder / "mapper.pt")
        vo = VisualOdometry.from_checkpoint(vo_weights) if vo_weights is not None else None
        return cls(
            folder=folder,
            manifest=manifest,
            keyframes=KeyframeSet(poses=poses, ids=ids, embeddings=embeddings, images=image),
            sessions=sessions,
            session_of=session_of,
            encoder=encoder,
            vo=vo,
        )

    def camera(self, keyframe_id: int) -> Intrinsics:
        return self._session_camera(keyframe_id)[0]

    def _session_camera(self, keyframe_id: int) -> tuple[Intrinsics, float | None]:
        """The camera of the session a keyframe is of, and its mount height (None: not known)."""
        sid = int(self.session_of[int(self.keyframes.rows(np.array([keyframe_id]))[0])])
        cam = next(s["camera"] for s in self.sessions if int(s["id"]) == sid)
        height = cam.get("mount_height_m")
        intr = Intrinsics(cam["fx"], cam["fy"], cam["cx"], cam["cy"], int(cam["width"]), int(cam["height"]))
        return intr, None if height is None else float(height)

    def mount(self, keyframe_id: int) -> np.ndarray | None:
        """How the camera of the session a keyframe is of is turned on its car (R_car_camera;
        None: straight ahead, or a bundle from before the turn was kept)."""
        sid = int(self.session_of[int(self.keyframes.rows(np.array([keyframe_id]))[0])])
        cam = next(s["camera"] for s in self.sessions if int(s["id"]) == sid)
        return mount_rotation(float(cam.get("mount_yaw_deg") or 0.0), float(cam.get("mount_pitch_deg") or 0.0))

    def relocalize(
        self,
        image: np.ndarray,
        k: int = 5,
        camera_height_m: float = 1.65,
        camera: Intrinsics | None = None,
        mount: np.ndarray | None = None,
    ) -> RelocResult:
        """Loosely coupled relocalization of one RGB image (H, W, 3) uint8 against the bundle.

        ``camera`` is the query's intrinsics and ``mount`` how its camera is turned on its car
        (``models.views.mount_rotation``; the identity declares it straight ahead); without
        them the query is taken to be of the nearest keyframe's camera, and turned as the
        nearest keyframe's session with that camera was, as the service takes it. The image is
        embedded as
        the encoder's camera, looking straight ahead, would see it (``models.views``). With VO
        weights loaded, the pose is refined as the service refines it (``models.reloc``'s
        "Refinement", on VO's flow), and ``camera_height_m`` stands in for a session's unknown
        mount height.
        """
        query = np.asarray(image)
        embedding = embed_images(self.encoder, query[None], camera=camera, mount=mount)[0]
        if camera is None or mount is None:
            nearest = [int(i) for i in self.keyframes.index().search(embedding[None], 8)[1][0] if i >= 0]
            guessed_camera = camera is None
            camera = self.camera(nearest[0]) if camera is None else camera
            if mount is None:  # the turn of the nearest keyframe's session with this camera
                size = (camera.width, camera.height)
                alike = [i for i in nearest if guessed_camera or same_camera(self.camera(i).scaled(*size), camera)]
                mount = self.mount(alike[0]) if alike else None
            if (guessed_camera and not is_canonical(camera)) or mount is not None:
                embedding = embed_images(self.encoder, query[None], camera=camera, mount=mount)[0]
        motion = None
        if self.vo is not None:
            flow, size = self.vo.flow, self.vo.image_size
            query_camera = camera.scaled(*size)

            def motion(
                keyframe_id: int, kf_image: np.ndarray, query_image: np.ndarray, *, equalized: bool = False
            ) -> PairMotion:
                cam, height = self._session_camera(keyframe_id)
                h = camera_height_m if height is None else height
                return pair_motion(flow, kf_image, query_image, cam.scaled(*size), h, query_camera, equalized=equalized)

        return relocalize_loose(
            self.keyframes,
            query_embedding=embedding,
            query_image=query,
            pair_motion_fn=motion,
            conf=LooseRelocConfig(k=k),
        )
