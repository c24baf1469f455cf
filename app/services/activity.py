"""Uploads in flight, so that background work can give way to them.

The map-building worker shares the process's two cores with ingest. Measured through HTTP
(``bench.ingest``, BENCHMARKS §11), the worker beside the uploads cost them a quarter of their
rate, most of it the tight heads being retrained as the map grew. With :class:`UploadActivity`
the worker trains heads only once uploads have paused, stops a training that an upload
interrupts, and spends at most a share of the wall time on loop verification while uploads
run. It counts this process's uploads only: a separate ``atdn worker`` process does not see
them, and runs at its own pace.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager


class UploadActivity:
    """How many uploads are in flight, and when the last one ended (monotonic seconds)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._in_flight = 0
        self._last = float("-inf")
        self._started = 0  # uploads begun since start: tells a training that one came and went

    @contextmanager
    def upload(self) -> Iterator[None]:
        with self._lock:
            self._in_flight += 1
            self._started += 1
        try:
            yield
        finally:
            with self._lock:
                self._in_flight -= 1
                self._last = self._clock()

    @property
    def started(self) -> int:
        return self._started

    def busy(self) -> bool:
        return self._in_flight > 0

    def quiet_for(self) -> float:
        """Seconds since the last upload ended; 0 while one is in flight, inf if none ever ran."""
        with self._lock:
            if self._in_flight:
                return 0.0
            return self._clock() - self._last

    def give_way(self, worked_s: float, share: float, stop: threading.Event) -> None:
        """After ``worked_s`` seconds of background work, wait so that it stays ``share`` of the
        time while uploads run: ``worked_s * (1 - share) / share``, cut short when the uploads
        end or ``stop`` is set. No wait when no upload is in flight."""
        if not self.busy() or share >= 1.0 or worked_s <= 0.0:
            return
        deadline = self._clock() + worked_s * (1.0 - share) / max(share, 1e-3)
        while self.busy() and not stop.is_set():
            left = deadline - self._clock()
            if left <= 0:
                return
            stop.wait(min(left, 0.05))


__all__ = ["UploadActivity"]
