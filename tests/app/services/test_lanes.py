"""The pipeline's inference lanes: first come first served, re-entrant, their waits recorded."""

from __future__ import annotations

import threading
import time

import pytest

from app.services.lanes import Lane


def _queue_up(lane: Lane, names: list[str], got: list[str], hold_s: float = 0.0) -> list[threading.Thread]:
    """Start one thread per name, each queued on ``lane`` before the next starts."""
    threads = []
    for name in names:
        before = lane.waiting

        def take(name: str = name) -> None:
            with lane:
                got.append(name)
                time.sleep(hold_s)

        t = threading.Thread(target=take, name=name, daemon=True)
        t.start()
        deadline = time.monotonic() + 10
        while lane.waiting == before and time.monotonic() < deadline:
            time.sleep(0.001)
        assert lane.waiting == before + 1, f"{name} never queued"
        threads.append(t)
    return threads


def test_callers_get_the_lane_in_the_order_they_asked() -> None:
    lane = Lane("uploads")
    got: list[str] = []
    names = [f"car-{i}" for i in range(8)]
    with lane:
        threads = _queue_up(lane, names, got)
    for t in threads:
        t.join(10)
    assert got == names
    assert lane.waiting == 0


def test_the_holder_may_take_it_again_and_others_wait_for_the_last_release() -> None:
    lane = Lane("uploads")
    got: list[str] = []
    lane.acquire()
    lane.acquire()  # re-entrant: the worker's verification inside a batch would not deadlock
    (t,) = _queue_up(lane, ["other"], got)
    lane.release()
    time.sleep(0.05)
    assert got == []  # still held once
    lane.release()
    t.join(10)
    assert got == ["other"]
    with pytest.raises(RuntimeError, match="does not hold it"):
        lane.release()


def test_each_wait_is_recorded_under_the_lanes_name() -> None:
    waits: list[tuple[str, float]] = []
    lane = Lane("queries", lambda stage, s: waits.append((stage, s)))
    got: list[str] = []
    with lane:
        (t,) = _queue_up(lane, ["query"], got)
        time.sleep(0.2)
    t.join(10)
    assert [w[0] for w in waits] == ["queries_wait", "queries_wait"]
    assert waits[0][1] < 0.05  # the first found it free
    assert waits[1][1] >= 0.2  # the second waited for the holder


def test_a_caller_that_stops_waiting_does_not_hold_up_those_behind_it(monkeypatch: pytest.MonkeyPatch) -> None:
    lane = Lane("uploads")
    got: list[str] = []
    real_wait = lane._cond.wait

    def wait(timeout: float | None = None) -> bool:
        # called with the lane's own lock held: read its tickets directly (0 the holder, 1 this
        # caller, 2 the one behind it)
        if threading.current_thread().name == "gives-up" and lane._next >= 3:
            raise TimeoutError("gave up")  # as a thread interrupted while queued
        return real_wait(timeout)

    monkeypatch.setattr(lane._cond, "wait", wait)
    errors: list[BaseException] = []

    def gives_up() -> None:
        try:
            with lane:
                got.append("gives-up")
        except TimeoutError as exc:
            errors.append(exc)

    with lane:
        first = threading.Thread(target=gives_up, name="gives-up", daemon=True)
        first.start()
        deadline = time.monotonic() + 10
        while lane.waiting < 1 and time.monotonic() < deadline:
            time.sleep(0.001)
        (behind,) = _queue_up(lane, ["behind"], got)
        lane._cond.acquire()
        lane._cond.notify_all()  # wake the first, which now sees two queued and gives up
        lane._cond.release()
        first.join(10)
    behind.join(10)
    assert len(errors) == 1 and got == ["behind"]
    assert lane.waiting == 0


def test_the_torch_thread_runs_on_one_core_and_leaves_every_other_thread_as_it_was() -> None:
    import torch

    from app.services.lanes import TorchThread

    before = torch.get_num_threads()
    lane = TorchThread("test-torch")
    seen: list[tuple[str, int]] = []
    lane.run(lambda: seen.append((threading.current_thread().name, torch.get_num_threads())))
    name, inside = seen[0]
    assert name.startswith("test-torch") and name != threading.current_thread().name
    assert inside == lane.threads == 1  # torch ships libgomp here, so the setting takes
    assert torch.get_num_threads() == before
    later: list[int] = []
    t = threading.Thread(target=lambda: later.append(torch.get_num_threads()))
    t.start()
    t.join()
    assert later == [before]  # a thread started afterwards has the process default


def test_the_torch_thread_gives_back_the_answer_and_raises_the_callers_errors() -> None:
    import numpy as np

    from app.services.lanes import TorchThread
    from app.services.pipeline import DEFAULT_WEIGHTS_DIR
    from models.mapper import embed_images, load_mapper

    encoder = load_mapper(DEFAULT_WEIGHTS_DIR / "mapper.pt")
    image = np.random.default_rng(3).integers(0, 256, (1, 128, 416, 3), dtype=np.uint8)
    lane = TorchThread("test-torch")
    there = lane.run(lambda: embed_images(encoder, image, "cpu"))
    np.testing.assert_allclose(there, embed_images(encoder, image, "cpu"), atol=1e-5)

    def fail() -> None:
        raise ValueError("from the torch thread")

    with pytest.raises(ValueError, match="from the torch thread"):
        lane.run(fail)
