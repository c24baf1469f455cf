"""One map's FAISS index: keyframe embeddings keyed by keyframe id, and its file format.

Which index (after the faiss wiki, "Guidelines to choose an index"):

- ``IndexFlatL2`` while the map holds at most ``flat_max`` vectors (default 20 000). The wiki's
  first rule is that when exact results matter and the set is small, brute force is the
  answer: it is exact, needs no training and adds in O(1). Measured here (d = 128, 2 cores) a
  single query costs about 5.7 ms at 100 k vectors, so about 1 ms at 20 k, and relocalization
  wants the exact distance to every keyframe anyway (paper Fig. 6).
- ``IndexHNSWFlat`` beyond that. For "below 1M vectors" with memory not the constraint, the
  wiki recommends HNSW (M between 4 and 64; we default to 32, efSearch 128): about 0.2 ms per
  query at 100 k, no training (IVF would need one, and retraining as the map grows), and it
  adds incrementally, which a map that only grows needs. It cannot ``remove_ids``; maps only
  grow in this version and deleting a map deletes its index.

Both sit inside ``IndexIDMap2`` so that FAISS returns keyframe ids (int64) directly and can
reconstruct by id. Distances are **squared** L2, as FAISS reports them.

File format (one file, so that one ``os.replace`` swaps data and metadata together):
``MAGIC`` (8 bytes), a little-endian uint32 header length, a UTF-8 JSON header (format, map id,
dim, kind, encoder version, high-water mark, ntotal, payload size and SHA-256), then the
``faiss.serialize_index`` payload. Anything that does not check out raises IndexFileError.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal

import faiss
import numpy as np
import numpy.typing as npt

from app.core.config import Settings
from app.core.errors import InvalidInput

IndexKind = Literal["flat", "hnsw"]
MAGIC = b"ATDNIDX\x01"
FORMAT_VERSION = 1
_HEADER_LEN = struct.Struct("<I")
_MAX_HEADER_BYTES = 1 << 16

Distances = npt.NDArray[np.float32]
Ids = npt.NDArray[np.int64]
# a search of at most this many queries runs on one OpenMP thread (see MapIndex.search)
FEW_QUERIES = 4


class IndexFileError(ValueError):
    """An index file is unreadable, truncated, or not what its header says."""


@dataclass(frozen=True)
class IndexParams:
    """How indexes are built: the Flat-to-HNSW threshold and the HNSW parameters."""

    flat_max: int = 20_000
    hnsw_m: int = 32
    hnsw_ef_search: int = 128

    @classmethod
    def from_settings(cls, settings: Settings) -> IndexParams:
        return cls(flat_max=settings.index_flat_max, hnsw_m=settings.hnsw_m, hnsw_ef_search=settings.hnsw_ef_search)


def _as_queries(query: npt.ArrayLike, dim: int) -> npt.NDArray[np.float32]:
    q = np.asarray(query, dtype=np.float32)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] != dim:
        raise InvalidInput(f"query: expected shape (Q, {dim}) or ({dim},), got {np.shape(query)}")
    return np.ascontiguousarray(q)


@contextlib.contextmanager
def _openmp_threads(n: int | None) -> Iterator[None]:
    """FAISS on ``n`` OpenMP threads in the calling thread for the block (None: as it is).

    OpenMP's count is per thread: the setting reaches no other thread, and is put back after."""
    before = faiss.omp_get_max_threads()
    if n is None or n == before:
        yield
        return
    faiss.omp_set_num_threads(n)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


def empty_search(query: npt.ArrayLike, k: int) -> tuple[Distances, Ids]:
    """What a search of an empty map returns: every neighbour missing (id -1, distance inf)."""
    q = np.asarray(query)
    n = 1 if q.ndim == 1 else int(q.shape[0])
    return np.full((n, k), np.inf, dtype=np.float32), np.full((n, k), -1, dtype=np.int64)


class MapIndex:
    """The embeddings of one map's keyframes, searchable by L2 distance. Thread-safe.

    ``high_water_mark`` is the largest keyframe id added (0 when empty): ids only grow, so
    everything the database holds beyond it is what the index lacks.
    """

    def __init__(
        self,
        *,
        map_id: int,
        dim: int,
        encoder_version: str,
        params: IndexParams,
        kind: IndexKind = "flat",
    ) -> None:
        if dim <= 0:
            raise ValueError(f"dim must be positive, got {dim}")
        self.map_id = map_id
        self.dim = dim
        self.encoder_version = encoder_version
        self.params = params
        self._lock = threading.Lock()
        self._kind: IndexKind = kind
        self._index = self._new_index(kind)
        self._ids: Ids = np.zeros(0, dtype=np.int64)  # in insertion order, which is id order
        self._sq_norms: npt.NDArray[np.float64] = np.zeros(0)  # |x|^2 of the stored vectors, lazily
        # the stride of distances_to_all past max_rows, kept until the index grows:
        # (ntotal, max_rows) -> (vectors, |x|^2, ids) of the sampled rows
        self._stride: tuple[tuple[int, int], npt.NDArray[np.float32], npt.NDArray[np.float64], Ids] | None = None

    # ------------------------------------------------------------------ state

    @property
    def kind(self) -> IndexKind:
        return self._kind

    @property
    def ntotal(self) -> int:
        return int(self._ids.shape[0])

    @property
    def high_water_mark(self) -> int:
        return int(self._ids[-1]) if self._ids.shape[0] else 0

    def ids(self) -> Ids:
        """The keyframe ids held, ascending. Shape: (N,)."""
        with self._lock:
            return self._ids.copy()

    def _new_index(self, kind: IndexKind) -> Any:
        inner: Any
        if kind == "flat":
            inner = faiss.IndexFlatL2(self.dim)
        elif kind == "hnsw":
            inner = faiss.IndexHNSWFlat(self.dim, self.params.hnsw_m, faiss.METRIC_L2)
            inner.hnsw.efSearch = self.params.hnsw_ef_search
        else:
            raise ValueError(f"unknown index kind {kind!r}")
        return faiss.IndexIDMap2(inner)

    def _storage(self) -> Any:
        """The IndexFlatL2 that holds the raw vectors, in insertion order, for either kind."""
        inner: Any = faiss.downcast_index(self._index.index)
        return inner if self._kind == "flat" else faiss.downcast_index(inner.storage)

    # ------------------------------------------------------------------ add and search

    def add(self, ids: npt.ArrayLike, embeddings: npt.ArrayLike) -> int:
        """Add keyframes; ids must ascend and exceed ``high_water_mark``. Returns how many were added.

        Shape: ``ids`` (N,), ``embeddings`` (N, dim). Past ``flat_max`` vectors a flat index is
        rebuilt as HNSW (once; this add then takes the time of an HNSW build).
        """
        ids_arr = np.asarray(ids, dtype=np.int64).reshape(-1)
        emb = np.asarray(embeddings, dtype=np.float32)
        if emb.ndim != 2 or emb.shape != (ids_arr.shape[0], self.dim):
            raise InvalidInput(f"embeddings: expected shape ({ids_arr.shape[0]}, {self.dim}), got {emb.shape}")
        if ids_arr.shape[0] == 0:
            return 0
        if not np.all(np.isfinite(emb)):
            raise InvalidInput("embeddings: values must be finite")
        with self._lock:
            if np.any(np.diff(ids_arr) <= 0) or ids_arr[0] <= self.high_water_mark:
                raise ValueError(
                    f"map {self.map_id}: ids must ascend past the high-water mark {self.high_water_mark}, "
                    f"got {ids_arr[:5].tolist()}..."
                )
            if self._kind == "flat" and self.ntotal + ids_arr.shape[0] > self.params.flat_max:
                self._switch_to_hnsw()
            self._index.add_with_ids(np.ascontiguousarray(emb), ids_arr)
            self._ids = np.concatenate([self._ids, ids_arr])
        return int(ids_arr.shape[0])

    def _switch_to_hnsw(self) -> None:
        vectors = self._storage().reconstruct_n(0, self.ntotal) if self.ntotal else None
        index = self._new_index("hnsw")
        if vectors is not None:
            index.add_with_ids(vectors, self._ids)
        self._index = index
        self._kind = "hnsw"

    def search(self, query: npt.ArrayLike, k: int) -> tuple[Distances, Ids]:
        """The ``k`` nearest keyframes of each query: (squared L2 distances, keyframe ids).

        Shape: ``query`` (Q, dim) or (dim,) -> both (Q, k), nearest first. Missing neighbours
        (k larger than the map) have id -1 and distance inf. Exact for flat, approximate for HNSW.

        A few queries (a relocalization's one) are searched on one OpenMP thread. On two, FAISS
        woke a second thread for each of them, and waited for it most where torch's own OpenMP
        threads had just run: Flat at 20k keyframes, 64 neighbours, 0.78 against 0.13–0.20 ms,
        at 100k 2.4–4.3 against 1.6 ms; HNSW the same either way (BENCHMARKS §11h).
        """
        if k <= 0:
            raise InvalidInput(f"k must be positive, got {k}")
        q = _as_queries(query, self.dim)
        with self._lock, _openmp_threads(1 if q.shape[0] <= FEW_QUERIES else None):
            distances, ids = self._index.search(q, k)
        distances = np.where(ids < 0, np.float32(np.inf), distances).astype(np.float32)
        return distances, ids.astype(np.int64)

    def distances_to_all(self, query: npt.ArrayLike, max_rows: int | None = None) -> tuple[Distances, Ids]:
        """Exact squared L2 distance from each query to every keyframe (the paper's Fig. 6),
        or, past ``max_rows`` keyframes, to an even stride of ``max_rows`` of them.

        Shape: ``query`` (Q, dim) or (dim,) -> distances (Q, M) and ids (M,), in id order,
        M = min(N, max_rows). Brute force over the stored vectors for both kinds (HNSWFlat
        keeps them in a flat storage). The stride keeps a query's cost flat as the map grows:
        the outlier test reads the distribution's median and spread, which a few thousand
        keyframes spread over the whole map give as well as all of them.
        """
        q = _as_queries(query, self.dim)
        with self._lock:
            n = self.ntotal
            if n == 0:
                return np.zeros((q.shape[0], 0), dtype=np.float32), self._ids.copy()
            # one matrix product over FAISS's own vector storage (a view, no copy): |x|^2 - 2 x.q + |q|^2.
            # A search with k = N would sort every distance: measured 10x slower at 100k keyframes.
            vectors = self._vectors()
            if self._sq_norms.shape[0] != n:
                self._sq_norms = np.einsum("nd,nd->n", vectors, vectors, dtype=np.float64)
            sq_norms = self._sq_norms
            if max_rows is not None and n > max_rows:
                if self._stride is None or self._stride[0] != (n, max_rows):
                    # gathered once per size of the index: 16 ms at a million vectors
                    rows = np.linspace(0, n - 1, max(1, max_rows)).round().astype(np.int64)
                    self._stride = ((n, max_rows), vectors[rows], sq_norms[rows], self._ids[rows])
                _, vectors, sq_norms, ids = self._stride
                ids = ids.copy()
            else:
                ids = self._ids.copy()
            cross = vectors @ q.T  # (M, Q) float32
            out = sq_norms[None, :] - 2.0 * cross.T.astype(np.float64)
        out += np.einsum("qd,qd->q", q, q, dtype=np.float64)[:, None]
        return np.maximum(out, 0.0).astype(np.float32), ids

    def _vectors(self) -> npt.NDArray[np.float32]:
        """The stored vectors (N, dim), in insertion order: a view of FAISS's memory, valid under the lock."""
        storage = self._storage()
        flat = faiss.rev_swig_ptr(storage.get_xb(), self.ntotal * self.dim)
        return np.asarray(flat, dtype=np.float32).reshape(self.ntotal, self.dim)

    # ------------------------------------------------------------------ file format

    def to_bytes(self) -> bytes:
        """The index and its metadata in the file format of this module."""
        with self._lock:
            payload = faiss.serialize_index(self._index).tobytes()
            header = {
                "format": FORMAT_VERSION,
                "map_id": self.map_id,
                "dim": self.dim,
                "kind": self._kind,
                "encoder_version": self.encoder_version,
                "high_water_mark": self.high_water_mark,
                "ntotal": self.ntotal,
                "payload_bytes": len(payload),
                "payload_sha256": hashlib.sha256(payload).hexdigest(),
            }
        head = json.dumps(header, sort_keys=True).encode()
        return MAGIC + _HEADER_LEN.pack(len(head)) + head + payload

    @classmethod
    def from_bytes(cls, data: bytes, *, params: IndexParams) -> MapIndex:
        """Read what ``to_bytes`` wrote. Raises IndexFileError if anything does not check out."""
        header, payload = _split(data)
        try:
            map_id = int(header["map_id"])
            dim = int(header["dim"])
            kind = header["kind"]
            encoder_version = str(header["encoder_version"])
            hwm = int(header["high_water_mark"])
            ntotal = int(header["ntotal"])
        except (KeyError, TypeError, ValueError) as exc:
            raise IndexFileError(f"index header is incomplete: {exc}") from exc
        if kind not in ("flat", "hnsw") or dim <= 0:
            raise IndexFileError(f"index header: kind {kind!r}, dim {dim}")
        try:
            index = faiss.deserialize_index(np.frombuffer(payload, dtype=np.uint8).copy())
        except RuntimeError as exc:
            raise IndexFileError(f"faiss cannot read the index: {str(exc).splitlines()[0]}") from exc
        if not isinstance(index, faiss.IndexIDMap2):
            raise IndexFileError(f"expected an IndexIDMap2, got {type(index).__name__}")
        inner: Any = faiss.downcast_index(index.index)
        expected_inner = faiss.IndexFlatL2 if kind == "flat" else faiss.IndexHNSWFlat
        if not isinstance(inner, expected_inner) or inner.metric_type != faiss.METRIC_L2:
            raise IndexFileError(f"header says {kind}, the index is {type(inner).__name__}")
        if index.d != dim or index.ntotal != ntotal:
            raise IndexFileError(f"header says dim {dim}, {ntotal} vectors; index has {index.d}, {index.ntotal}")
        ids = faiss.vector_to_array(index.id_map).astype(np.int64)
        if ids.shape[0] != ntotal or (ntotal and (np.any(np.diff(ids) <= 0) or int(ids[-1]) != hwm)):
            raise IndexFileError(f"ids do not ascend to the high-water mark {hwm}")
        if ntotal == 0 and hwm != 0:
            raise IndexFileError(f"empty index with high-water mark {hwm}")
        loaded = cls(map_id=map_id, dim=dim, encoder_version=encoder_version, params=params, kind=kind)
        loaded._index = index
        loaded._ids = ids
        if kind == "hnsw":  # a search-time parameter: the settings win over what was saved
            hnsw: Any = faiss.downcast_index(index.index)
            hnsw.hnsw.efSearch = params.hnsw_ef_search
        return loaded


def _split(data: bytes) -> tuple[dict[str, Any], bytes]:
    if len(data) < len(MAGIC) + _HEADER_LEN.size or not data.startswith(MAGIC):
        raise IndexFileError("not an atdn index file (bad magic)")
    start = len(MAGIC) + _HEADER_LEN.size
    (head_len,) = _HEADER_LEN.unpack_from(data, len(MAGIC))
    if head_len > _MAX_HEADER_BYTES or start + head_len > len(data):
        raise IndexFileError(f"index header length {head_len} is out of range")
    try:
        header = json.loads(data[start : start + head_len])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise IndexFileError(f"index header is not JSON: {exc}") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT_VERSION:
        raise IndexFileError(f"unknown index format {header.get('format') if isinstance(header, dict) else None}")
    payload = data[start + head_len :]
    if len(payload) != header.get("payload_bytes"):
        raise IndexFileError(f"index payload is {len(payload)} bytes, header says {header.get('payload_bytes')}")
    if hashlib.sha256(payload).hexdigest() != header.get("payload_sha256"):
        raise IndexFileError("index payload checksum does not match")
    return header, payload
