import threading
import time

from app.services.activity import UploadActivity


def test_quiet_for_counts_from_the_end_of_the_last_upload() -> None:
    now = [100.0]
    activity = UploadActivity(clock=lambda: now[0])
    assert activity.quiet_for() == float("inf") and not activity.busy()
    with activity.upload():
        now[0] = 130.0
        assert activity.busy() and activity.quiet_for() == 0.0
        with activity.upload():  # two at once: still busy when the first ends
            pass
        assert activity.busy() and activity.quiet_for() == 0.0
    now[0] = 132.5
    assert not activity.busy() and activity.quiet_for() == 2.5
    assert activity.started == 2


def test_an_upload_that_fails_still_ends() -> None:
    activity = UploadActivity()
    try:
        with activity.upload():
            raise ValueError("bad image")
    except ValueError:
        pass
    assert not activity.busy() and activity.quiet_for() < 1.0


def test_give_way_waits_only_while_uploads_run() -> None:
    activity, stop = UploadActivity(), threading.Event()
    t0 = time.perf_counter()
    activity.give_way(10.0, 0.1, stop)  # no upload: no wait at all
    assert time.perf_counter() - t0 < 0.5
    with activity.upload():
        t0 = time.perf_counter()
        activity.give_way(0.02, 0.5, stop)  # worked 20 ms at a share of a half: waits about 20 ms
        assert time.perf_counter() - t0 >= 0.015
        # an upload that ends cuts a long wait short, and so does a stop
        stop_thread = threading.Timer(0.1, stop.set)
        stop_thread.start()
        t0 = time.perf_counter()
        activity.give_way(100.0, 0.1, stop)
        assert time.perf_counter() - t0 < 5.0
        stop_thread.join()
    stop.clear()
    holder = activity.upload()
    holder.__enter__()
    threading.Timer(0.1, lambda: holder.__exit__(None, None, None)).start()
    t0 = time.perf_counter()
    activity.give_way(100.0, 0.1, stop)
    assert time.perf_counter() - t0 < 5.0 and not activity.busy()
