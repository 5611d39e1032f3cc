"""Sharing one GIL with a real-time thread: the gate, and a worker that runs jobs through it.

Python hands the GIL round fairly, whatever the threads' OS priorities: a helper thread that runs
Python while the control loop works takes the GIL from it every switch interval, half the time
(measured on this machine kind: the estimator's p99 doubled). So the helpers (the telemetry
publisher, the MPC's solver) run their Python only while the gate is open, which the loop keeps
closed for the length of each tick: they use the time the control thread sleeps until its next
deadline. Compiled code that releases the GIL (the MPC's generated C) runs whenever it likes.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

from protocol.runtime import set_realtime

logger = logging.getLogger(__name__)

T = TypeVar("T")

#: The longest a helper waits at a closed gate: a loop that stopped ticking (stop, fault) must not stall it.
GATE_TIMEOUT_S = 0.05


class RealtimeGate:
    """Open between ticks, closed during one (the control loop closes and opens it)."""

    def __init__(self) -> None:
        self._open = threading.Event()
        self._open.set()

    def close(self) -> None:
        self._open.clear()

    def open(self) -> None:
        self._open.set()

    def wait(self) -> float:
        """Return once the control thread is between ticks (or after ``GATE_TIMEOUT_S``): the seconds waited."""
        if self._open.is_set():
            return 0.0
        t0 = time.perf_counter()
        self._open.wait(GATE_TIMEOUT_S)
        return time.perf_counter() - t0


class Job(Generic[T]):
    """A job handed to a :class:`SolveWorker`: done once its result (or its exception) is in."""

    def __init__(self, fn: Callable[[], T]) -> None:
        self.fn = fn
        self.result: T | None = None
        self.error: BaseException | None = None
        self._done = threading.Event()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout_s: float) -> bool:
        return self._done.wait(timeout_s)

    def run(self) -> None:
        try:
            self.result = self.fn()
        except Exception as exc:  # noqa: BLE001 - handed to the caller, who takes the safe path
            self.error = exc
        finally:
            self._done.set()


class SolveWorker:
    """One thread that runs one job at a time, under SCHED_FIFO below the control loop.

    Example::

        worker = SolveWorker(gate, realtime_priority=15).start()
        job = worker.submit(lambda: solve(x0))      # control thread: returns at once
        ...
        if job.done: use(job.result)                # a later period
        worker.close()
    """

    def __init__(self, gate: RealtimeGate, *, realtime_priority: int | None = None, name: str = "mpc-solver") -> None:
        self.gate = gate
        self._priority = realtime_priority
        self._job: Job[object] | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> SolveWorker:
        self._thread.start()
        return self

    def submit(self, fn: Callable[[], T]) -> Job[T]:
        """Queue ``fn``; the caller must not submit again before the last job is done."""
        job: Job[T] = Job(fn)
        self._job = job  # type: ignore[assignment]
        self._wake.set()
        return job

    def _run(self) -> None:
        set_realtime(self._priority, self._thread.name)
        while not self._stop.is_set():
            self._wake.wait(0.1)
            self._wake.clear()
            job, self._job = self._job, None
            if job is not None:
                self.gate.wait()
                job.run()

    def close(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
