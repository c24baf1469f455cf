"""First come, first served: the pipeline's inference lanes, and the queries' torch thread.

An upload batch holds the cores for seconds. With Python's own lock, whoever asks at the moment
of release wins, so under a fleet's load one vehicle's batch can wait behind many others' while
those others go round again (the upload p99 was 2.4x its p50 in BENCHMARKS §9a's first row). A
:class:`Lane` serves its callers in the order they asked, is re-entrant for its holder, and
adds each caller's wait to the pipeline's stage times (``<name>_wait``), which ``/metrics``
exports as ``atdn_stage_seconds_total`` and ``atdn_stage_frames_total`` (the count of waits).
"""

from __future__ import annotations

import ctypes
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import TracebackType
from typing import TypeVar

T = TypeVar("T")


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


def _one_openmp_thread() -> int:
    """Give the calling thread one OpenMP thread for torch, and no other thread; returns the
    number torch now runs this thread's work on.

    ``torch.set_num_threads`` cannot do it: it also sets the default that every thread started
    later takes on its first parallel call, the upload batches' included. OpenMP's own
    ``omp_set_num_threads`` sets the count of the calling thread alone; torch reads it back
    (``torch.get_num_threads``) and so do its convolutions. So torch's lazy per-thread set-up
    runs first (it would set the count back), and then libgomp, the OpenMP runtime that torch
    ships with, is told. Where torch has no libgomp of its own nothing is changed."""
    import torch

    torch.get_num_threads()  # torch's per-thread set-up, which applies the process default
    runtime = Path(torch.__file__).parent / "lib" / "libgomp.so.1"
    if runtime.exists():
        ctypes.CDLL(str(runtime)).omp_set_num_threads(1)
    return int(torch.get_num_threads())


class TorchThread:
    """A thread of its own that runs small torch calls on one core.

    A lone query's embedding is a batch of one. Handed to a server thread with torch's two
    threads, it waits to wake the second one whenever it has gone to sleep between requests:
    4.5 ms p50 against 2.1 ms on one thread from a pool of 40 (BENCHMARKS §11b). Alternated in
    one service, 3.42 against 3.06 ms p50, and the p99 through HTTP halved (§11h). The uploads
    keep both threads.
    """

    def __init__(self, name: str) -> None:
        self._pool = ThreadPoolExecutor(1, thread_name_prefix=name)
        self._threads: int | None = None

    @property
    def threads(self) -> int:
        """The torch threads the calls run on (1 where the OpenMP runtime took the setting)."""
        if self._threads is None:
            self._threads = self._pool.submit(_one_openmp_thread).result()
        return self._threads

    def run(self, fn: Callable[[], T]) -> T:
        """``fn()`` on the thread; its exceptions are raised here."""
        self.threads  # noqa: B018 - the thread set up before its first call
        return self._pool.submit(fn).result()


__all__ = ["Lane", "TorchThread"]
