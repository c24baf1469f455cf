"""MapIndex on its own: search, the Flat-to-HNSW switch, the file format and its validation."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from app.core.errors import InvalidInput
from app.index.map_index import MAGIC, IndexFileError, IndexParams, MapIndex

DIM = 8
PARAMS = IndexParams(flat_max=40, hnsw_m=16, hnsw_ef_search=64)


def _vectors(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, DIM)).astype(np.float32)


def _index(n: int, *, first_id: int = 1, step: int = 3, params: IndexParams = PARAMS) -> tuple[MapIndex, np.ndarray]:
    index = MapIndex(map_id=7, dim=DIM, encoder_version="enc-v1", params=params)
    vectors = _vectors(n)
    index.add(np.arange(n) * step + first_id, vectors)  # gaps, as ids shared by many maps have
    return index, vectors


def _brute_force(queries: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    return ((queries[:, None, :].astype(np.float64) - vectors[None].astype(np.float64)) ** 2).sum(-1)


def test_flat_search_is_exact_and_returns_keyframe_ids() -> None:
    index, vectors = _index(30)
    ids = np.arange(30) * 3 + 1
    queries = _vectors(5, seed=1)
    distances, found = index.search(queries, k=4)
    expected = _brute_force(queries, vectors)
    order = np.argsort(expected, axis=1)[:, :4]
    assert distances.shape == found.shape == (5, 4) and found.dtype == np.int64
    np.testing.assert_array_equal(found, ids[order])
    np.testing.assert_allclose(distances, np.take_along_axis(expected, order, 1), rtol=1e-5)  # squared L2
    assert (index.kind, index.ntotal, index.high_water_mark) == ("flat", 30, 88)


def test_a_stored_vector_finds_itself_at_distance_zero() -> None:
    index, vectors = _index(10)
    distances, found = index.search(vectors[4], k=1)  # a (d,) query is one query
    assert found.tolist() == [[13]] and distances[0, 0] == pytest.approx(0.0, abs=1e-6)


def test_k_beyond_the_map_pads_with_minus_one_and_inf() -> None:
    index, _ = _index(3)
    distances, found = index.search(_vectors(2, seed=5), k=5)
    assert (found[:, 3:] == -1).all() and np.isinf(distances[:, 3:]).all()
    assert np.isfinite(distances[:, :3]).all() and set(found[0, :3]) == {1, 4, 7}


def test_add_refuses_ids_at_or_below_the_high_water_mark() -> None:
    index, _ = _index(3)  # ids 1, 4, 7
    with pytest.raises(ValueError, match="high-water mark 7"):
        index.add([7], _vectors(1))
    with pytest.raises(ValueError, match="ascend"):
        index.add([9, 8], _vectors(2))
    assert index.ntotal == 3


def test_shapes_are_checked_and_reported() -> None:
    index, _ = _index(3)
    with pytest.raises(InvalidInput, match=r"\(Q, 8\).*\(2, 5\)"):
        index.search(np.zeros((2, 5)), k=1)
    with pytest.raises(InvalidInput, match=r"\(2, 8\).*\(2, 7\)"):
        index.add([10, 11], np.zeros((2, 7)))
    with pytest.raises(InvalidInput, match="finite"):
        index.add([10], np.full((1, DIM), np.nan))


@pytest.mark.parametrize("n", [30, 100], ids=["flat", "hnsw"])
def test_distances_to_all_are_exact_and_in_id_order(n: int) -> None:
    index, vectors = _index(n)
    assert index.kind == ("flat" if n <= PARAMS.flat_max else "hnsw")
    queries = _vectors(3, seed=2)
    distances, ids = index.distances_to_all(queries)
    assert distances.shape == (3, n)
    np.testing.assert_array_equal(ids, np.arange(n) * 3 + 1)
    np.testing.assert_allclose(distances, _brute_force(queries, vectors), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("n", [30, 100], ids=["flat", "hnsw"])
def test_distances_past_max_rows_are_an_even_exact_stride(n: int) -> None:
    index, vectors = _index(n)
    queries = _vectors(2, seed=4)
    distances, ids = index.distances_to_all(queries, max_rows=10)
    rows = (ids - 1) // 3
    assert distances.shape == (2, 10) and rows[0] == 0 and rows[-1] == n - 1  # first to last
    assert np.ptp(np.diff(rows)) <= 1  # evenly spaced over the map
    np.testing.assert_allclose(distances, _brute_force(queries, vectors[rows]), rtol=1e-4, atol=1e-5)
    everything, all_ids = index.distances_to_all(queries, max_rows=n)  # at the limit: every keyframe
    assert everything.shape == (2, n) and len(all_ids) == n
    more = _vectors(5, seed=9)
    index.add(np.arange(5) * 3 + all_ids[-1] + 3, more)  # the kept stride follows the index as it grows
    grown, grown_ids = index.distances_to_all(queries, max_rows=10)
    assert grown_ids[-1] == all_ids[-1] + 15
    np.testing.assert_allclose(grown[:, -1], _brute_force(queries, more[-1:])[:, 0], rtol=1e-4, atol=1e-5)


def test_the_index_switches_to_hnsw_past_flat_max_and_still_finds_exact_matches() -> None:
    index = MapIndex(map_id=1, dim=DIM, encoder_version="v", params=PARAMS)
    vectors = _vectors(120, seed=3)
    for start in range(0, 120, 20):  # the switch happens inside one of these adds
        index.add(np.arange(start, start + 20) + 1, vectors[start : start + 20])
        assert index.kind == ("flat" if start + 20 <= PARAMS.flat_max else "hnsw")
    assert index.ntotal == 120 and index.high_water_mark == 120
    distances, found = index.search(vectors, k=1)
    np.testing.assert_array_equal(found[:, 0], np.arange(120) + 1)
    np.testing.assert_allclose(distances[:, 0], 0.0, atol=1e-5)


@pytest.mark.parametrize("n", [0, 30, 100], ids=["empty", "flat", "hnsw"])
def test_file_format_round_trips(n: int) -> None:
    index, _ = _index(n) if n else (MapIndex(map_id=7, dim=DIM, encoder_version="enc-v1", params=PARAMS), None)
    data = index.to_bytes()
    assert data.startswith(MAGIC)
    other_params = IndexParams(flat_max=40, hnsw_m=16, hnsw_ef_search=99)
    loaded = MapIndex.from_bytes(data, params=other_params)
    assert (loaded.map_id, loaded.dim, loaded.kind, loaded.encoder_version) == (7, DIM, index.kind, "enc-v1")
    assert (loaded.ntotal, loaded.high_water_mark) == (index.ntotal, index.high_water_mark)
    np.testing.assert_array_equal(loaded.ids(), index.ids())
    if n:
        queries = _vectors(4, seed=9)
        np.testing.assert_array_equal(loaded.search(queries, 3)[1], index.search(queries, 3)[1])
        loaded.add([10_000], _vectors(1, seed=10))  # and it keeps growing after a reload
        assert loaded.high_water_mark == 10_000


def _flip(data: bytes, at: int) -> bytes:
    return data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1 :]


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        (lambda d: d[: len(d) // 2], "payload"),
        (lambda d: d[:5], "magic"),
        (lambda d: b"\x00" * len(d), "magic"),
        (lambda d: np.random.default_rng(0).bytes(len(d)), "magic"),
        (lambda d: _flip(d, len(d) - 10), "checksum"),
        (lambda d: _flip(d, 20), "header"),
        (lambda d: MAGIC + b"\xff\xff\xff\x7f" + d[12:], "header length"),
    ],
    ids=["truncated", "stub", "zeros", "garbage", "payload-bit", "header-bit", "header-length"],
)
def test_damaged_files_raise_index_file_error(damage: Callable[[bytes], bytes], match: str) -> None:
    index, _ = _index(30)
    with pytest.raises(IndexFileError, match=match):
        MapIndex.from_bytes(damage(index.to_bytes()), params=PARAMS)


def test_a_payload_that_faiss_cannot_read_is_reported_not_crashed() -> None:
    import hashlib
    import json
    import struct

    payload = b"\x00" * 64
    header = json.dumps(
        {
            "format": 1,
            "map_id": 1,
            "dim": DIM,
            "kind": "flat",
            "encoder_version": "v",
            "high_water_mark": 0,
            "ntotal": 0,
            "payload_bytes": len(payload),
            "payload_sha256": hashlib.sha256(payload).hexdigest(),
        }
    ).encode()
    with pytest.raises(IndexFileError, match="faiss cannot read"):
        MapIndex.from_bytes(MAGIC + struct.pack("<I", len(header)) + header + payload, params=PARAMS)


def test_a_few_queries_search_on_one_openmp_thread_and_the_threads_count_is_put_back() -> None:
    import faiss

    index, vectors = _index(30)
    inner, seen = index._index, []

    class Spy:  # records the OpenMP count FAISS is called with, and searches as before
        def search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
            seen.append(faiss.omp_get_max_threads())
            return inner.search(q, k)

    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(2)
    try:
        index._index = Spy()
        one = index.search(vectors[3], k=2)
        many = index.search(_vectors(8, seed=2), k=2)
        assert seen == [1, 2]  # a relocalization's query on one thread; a batch as configured
        assert faiss.omp_get_max_threads() == 2
        index._index = inner
        np.testing.assert_array_equal(one[1], index.search(vectors[3], k=2)[1])
        assert int(one[1][0, 0]) == 3 * 3 + 1 and many[1].shape == (8, 2)
    finally:
        index._index = inner
        faiss.omp_set_num_threads(before)
