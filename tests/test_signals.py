"""A stop signal never deadlocks a process (protocol.runtime.stop_on_signals, used by every CLI).

A Python signal handler runs on the main thread between two bytecodes, and that thread may hold the
lock of the very event the handler would set (``Event.wait`` holds it from waking up until it
returns): ``Event.set()`` in the handler then deadlocks. In CI that left a station, told to stop
with SIGINT, killed 10 s later with its file unfinished.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import threading
import time

from protocol.runtime import stop_on_signals


def test_the_handler_returns_while_the_main_thread_holds_the_events_lock_and_the_stop_follows() -> None:
    stop, seen = threading.Event(), []
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        stop_on_signals(stop, on_signal=seen.append)
        handler = signal.getsignal(signal.SIGTERM)
        with stop._cond:  # where Event.wait has this thread between waking up and returning
            done = threading.Event()

            def call() -> None:  # on another thread, so that a handler that waits cannot hang the test
                handler(signal.SIGTERM, None)  # type: ignore[operator]
                done.set()

            threading.Thread(target=call, daemon=True).start()
            assert done.wait(2.0), "the handler waited for the lock the main thread holds"
        assert stop.wait(2.0) and seen == [signal.SIGTERM]  # once the lock is free, the stop follows
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


CHILD = textwrap.dedent("""
    import threading
    from protocol.runtime import stop_on_signals
    stop = threading.Event()
    stop_on_signals(stop)
    print("ready", flush=True)
    while not stop.wait(0.0001):  # many wake-ups a second: many chances to be signalled in the window
        pass
""")


def test_sigint_stops_a_tight_wait_loop_every_time() -> None:
    """With the handler calling ``stop.set()`` itself, 2 of 200 such children hung (measured)."""
    hung = 0
    for i in range(100):
        with subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, text=True) as child:
            assert child.stdout is not None and child.stdout.readline() == "ready\n"
            time.sleep(0.001 + (i % 10) * 0.002)
            child.send_signal(signal.SIGINT)
            try:
                child.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                hung += 1
                child.kill()
    assert hung == 0
