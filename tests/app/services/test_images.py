"""The decoded keyframe images kept in memory: least recently used out, read-only, loaded once."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from app.services.images import DecodedImages


def _loader(calls: list[int], key: int):
    def load() -> np.ndarray:
        calls.append(key)
        return np.full((4, 6, 3), key, np.uint8)

    return load


def test_an_image_is_loaded_once_and_the_least_recently_used_goes_first() -> None:
    cache = DecodedImages(2)
    calls: list[int] = []
    for key in (1, 2, 1, 3):  # 1 asked again before 3 arrives: 2 is the one to go
        assert int(cache.get(key, _loader(calls, key))[0, 0, 0]) == key
    assert calls == [1, 2, 3] and len(cache) == 2
    cache.get(1, _loader(calls, 1))
    cache.get(2, _loader(calls, 2))
    assert calls == [1, 2, 3, 2]
    assert (cache.hits, cache.misses) == (2, 4)


def test_the_images_handed_out_cannot_be_changed_by_a_caller() -> None:
    cache = DecodedImages(4)
    image = cache.get(7, _loader([], 7))
    with pytest.raises(ValueError, match="read-only"):
        image[0, 0, 0] = 0
    assert int(cache.get(7, _loader([], 7))[0, 0, 0]) == 7


def test_a_cache_of_none_keeps_nothing() -> None:
    cache = DecodedImages(0)
    calls: list[int] = []
    cache.get(1, _loader(calls, 1))
    cache.get(1, _loader(calls, 1))
    assert calls == [1, 1] and len(cache) == 0


def test_a_failed_load_keeps_nothing_and_raises() -> None:
    cache = DecodedImages(4)

    def fail() -> np.ndarray:
        raise OSError("gone")

    with pytest.raises(OSError, match="gone"):
        cache.get(5, fail)
    assert len(cache) == 0


def test_threads_asking_at_once_all_get_the_image() -> None:
    cache = DecodedImages(8)
    got: list[int] = []
    threads = [
        threading.Thread(target=lambda k=k: got.append(int(cache.get(k % 3, _loader([], k % 3))[0, 0, 0])))
        for k in range(30)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got) == sorted(k % 3 for k in range(30)) and len(cache) == 3
