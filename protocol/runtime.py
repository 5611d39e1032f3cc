"""Process settings every PIN process that drives or emulates hardware shares."""

from __future__ import annotations

import ctypes
import gc
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable

logger = logging.getLogger(__name__)


def host_steal_s() -> float:
    """The time the hypervisor has taken the machine's vCPUs away, all CPUs summed (``/proc/stat``'s
    steal, at the kernel's tick resolution: 10 ms at 100 Hz); 0.0 where the kernel does not report it."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return 0.0
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


def steal_share(steal_s: float, wall_s: float) -> float:
    """The share of the machine's vCPUs the host took over ``wall_s`` seconds, from the steal
    (:func:`host_steal_s`'s difference) over them."""
    return steal_s / max(wall_s, 1e-3) / (os.cpu_count() or 1)


_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


def lock_memory(what: str) -> bool:
    """Keep every page this process touches in RAM (``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``,
    as cyclictest's ``-m`` and real-time Linux guides do); logs and carries on where not permitted.

    Without it the kernel may evict a page of this process's code while it is cold, and the next thread
    to run that code waits for the disk, holding the GIL if it has it. This project's VMs run DAMON's
    ``pageout`` scheme on every page cold for a minute (90 GB paged out in 19 hours of one machine, its
    page cache under 1 GB). ``ONFAULT`` locks pages as they are first touched, so the process does not
    pull in whole libraries it never uses.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) != 0:
            err = ctypes.get_errno()
            raise OSError(err, os.strerror(err))
    except (OSError, AttributeError) as exc:
        logger.warning("%s: memory not locked (mlockall: %s); its pages may be evicted and re-read", what, exc)
        return False
    logger.info("%s: memory locked (mlockall, on fault)", what)
    return True


def set_realtime(priority: int | None, what: str) -> bool:
    """Run the calling thread under SCHED_FIFO at ``priority`` (as drive firmware and the robot PC's
    control thread do); logs and carries on with normal scheduling where that is not permitted."""
    if priority is None:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        logger.warning("%s: SCHED_FIFO %d not permitted (%s); normal scheduling", what, priority, exc)
        return False
    logger.info("%s: SCHED_FIFO priority %d", what, priority)
    return True


def realtime_other_threads(priority: int | None, what: str) -> int:
    """Give every thread of this process still under normal scheduling SCHED_FIFO ``priority``.

    The GIL has no priority inheritance: a thread that holds it and is preempted by an ordinary
    process (a compiler, another program on the core) keeps a SCHED_FIFO thread waiting for a whole
    timeslice, several milliseconds. Zenoh's runtime threads take the GIL too (Python callbacks, log
    forwarding), so in a process that drives or emulates hardware they run under SCHED_FIFO as well,
    below its time-critical threads. Returns how many threads were changed.
    """
    if priority is None:
        return 0
    changed = 0
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return 0
    for tid in tids:
        try:
            if os.sched_getscheduler(tid) == os.SCHED_OTHER:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
                changed += 1
        except (OSError, AttributeError) as exc:
            logger.warning("%s: SCHED_FIFO %d for thread %d not permitted (%s)", what, priority, tid, exc)
            return changed
    logger.info("%s: %d more threads under SCHED_FIFO priority %d", what, changed, priority)
    return changed


class CollectorPacing:
    """Garbage collection where a real-time process chooses, never in the middle of its work.

    :meth:`freeze` moves everything allocated at start-up (libraries, object dictionaries, compiled
    code) out of the collector's sight and turns automatic collection off: a full collection of
    such a heap pauses every thread of the process for milliseconds, and CPython starts one
    whenever its counters say so. :meth:`maybe_collect`, called at a moment of slack, collects the
    young generations at most every ``every_s`` (cheap: only objects allocated since; reference
    cycles are rare here, refcounting frees the rest).
    """

    def __init__(self, every_s: float = 1.0) -> None:
        self._every_s = every_s
        self._next = 0.0
        self.collections = 0
        self.longest_s = 0.0

    def freeze(self) -> None:
        gc.collect()
        gc.freeze()
        gc.disable()

    def maybe_collect(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if now < self._next:
            return
        self._next = now + self._every_s
        t0 = time.perf_counter()
        gc.collect(1)
        self.collections += 1
        self.longest_s = max(self.longest_s, time.perf_counter() - t0)


def stop_on_signals(stop: threading.Event, signals: Iterable[signal.Signals] = (signal.SIGINT, signal.SIGTERM),
                    on_signal: Callable[[signal.Signals], None] | None = None) -> None:
    """Set ``stop`` (after ``on_signal(signum)``) when one of ``signals`` arrives; call from the main thread.

    The handler takes no lock. A Python signal handler runs on the main thread between two bytecodes,
    possibly while that thread holds the lock of the very event it would set: ``Event.wait`` holds it
    from waking up until it returns. ``Event.set()`` in the handler then waits for itself and the
    process never stops (a loop on ``stop.wait(0.0001)`` hung in 2 of 200 SIGINTs; with ``wait(0.1)``
    it is rarer, and it left a station killed with its file unfinished in CI). So the handler writes
    the signal's number to a pipe, and a daemon thread reads it and sets the event.
    """
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)

    def relay() -> None:
        while data := os.read(read_fd, 64):
            for signum in data:
                if on_signal is not None:
                    on_signal(signal.Signals(signum))
            stop.set()

    threading.Thread(target=relay, name="signal relay", daemon=True).start()

    def handler(signum: int, _frame: object) -> None:
        try:
            os.write(write_fd, bytes([signum]))
        except BlockingIOError:  # the pipe is full of earlier signals: the stop is on its way already
            pass

    for sig in signals:
        signal.signal(sig, handler)
