"""First come, first served: the pipeline's inference lanes.

An upload batch holds the cores for seconds. With Python's own lock, whoever asks at the moment
of release wins, so under a fleet's load one vehicle's batch can wait behind many others' while
those others go round again (the upload p99 was 2.4x its p50 in BENCHMARKS §9a's first row). A
:class:`Lane` serves its callers in the order they asked, is re-entrant for its holder, and
adds each caller's wait to the pipeline's stage times (``<name>_wait``), which ``/metrics``
exports as ``atdn_stage_seconds_total`` and ``atdn_stage_frames_total`` (the count of waits).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from types import TracebackType


class Lane:
    """A re-entrant lock that admits its callers in the order they asked.

    ``record(name, seconds)`` is told how long each first acquisition waited.
    """

    def __init__(self, name: str, record: Callable[[str, float], None] | None = None) -> None:
        self.name = name
        self._record = record
        self._cond = threading.Condition(threading.Lock())
        self._next = 0  # the next ticket to hand out
        self._serving = 0  # the ticket whose turn it is
        self._gone: set[int] = set()  # tickets whose callers stopped waiting
        self._owner: int | None = None
        self._depth = 0

    def acquire(self) -> None:
        me = threading.get_ident()
        t0 = time.perf_counter()
        with self._cond:
            if self._owner == me:
                self._depth += 1
                return
            ticket = self._next
            self._next += 1
            try:
                while self._serving != ticket or self._owner is not None:
                    self._cond.wait()
            except BaseException:  # interrupted while queued: never hold up those behind
                self._gone.add(ticket)
                self._skip_gone()
                self._cond.notify_all()
                raise
            self._owner, self._depth = me, 1
        if self._record is not None:
            self._record(f"{self.name}_wait", time.perf_counter() - t0)

    def release(self) -> None:
        with self._cond:
            if self._owner != threading.get_ident():
                raise RuntimeError(f"lane {self.name!r} released by a thread that does not hold it")
            self._depth -= 1
            if self._depth:
                return
            self._owner = None
            self._serving += 1
            self._skip_gone()
            self._cond.notify_all()

    def _skip_gone(self) -> None:
        while self._serving in self._gone:
            self._gone.discard(self._serving)
            self._serving += 1

    @property
    def waiting(self) -> int:
        """Callers queued now, behind the holder."""
        with self._cond:
            return self._next - self._serving - len(self._gone) - (1 if self._owner is not None else 0)

    def __enter__(self) -> Lane:
        self.acquire()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()


__all__ = ["Lane"]
