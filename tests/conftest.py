"""Shared fixtures: free ports, an embedded Zenoh router, and the three processes as real commands.

Every Zenoh config here disables multicast scouting and names its endpoints on 127.0.0.1. Every
process a test starts is stopped (SIGINT, then kill) when the test ends, whatever happened.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar

import pytest
import zenoh

from bench.lockstep import ForgedRun, insert_with_forged_fixes  # noqa: F401 - re-exported for the tests
from bench.stack import (  # noqa: F401 - re-exported for the tests
    STATION_ID,
    Procs,
    command,
    deadline_fault_in,
    free_port,
    liveliness_present,
    start_stack,
    wait_for,
    zenoh_config,
)
from monitor.operator import CommandResult
from monitor.viewer import read_rrd  # noqa: F401 - re-exported for the tests
from protocol.runtime import host_steal_s, steal_share

T = TypeVar("T")

#: The tests that run two robots' whole stacks run them with the PID. Here both share this host's two
#: cores, where each robot has a PC of its own: two MPC stacks, their sims, three routers and a station
#: overran 17-21 % of their periods under 30 % steal, and one MPC solve came 5 periods late (a FAULT,
#: as it must be). Those tests are about the routing, the aborts and the recording; the MPC's deadlines
#: are tested with one robot on the host (test_realtime_stack, the e2e demo)
FLEET_DEVICE_ARGS = ("--controller", "pid")
#: How long a test's arm or insert is sent again while the device's start interlock refuses it
#: (``Operator.send_ready``, as a station does with ``--wait-ready-s``). The interlock refuses a start
#: while more than 5 % of the last second's periods ended late: a steal burst on a shared CI host can
#: do that for a moment, and a test about routing, recording or aborts is not a test of that verdict
#: (test_supervisor, test_realtime and test_fault_injection test it, with plain sends).
READY_WAIT_S = 10.0


#: The start interlock's verdicts on the device's own timing (``device.loop.ControlLoop.not_ready``)
TIMING_REFUSALS = ("control periods ended late", "CAN cycle was incomplete", "CAN cycles were incomplete")


def timing_refusal(not_ready: str | None) -> bool:
    """Whether the start interlock's objection (an ack's detail, ``DeviceStatus.not_ready``) is to the
    device's own timing (:data:`TIMING_REFUSALS`), which a host that held the VM causes."""
    return bool(not_ready) and any(t in not_ready for t in TIMING_REFUSALS)  # type: ignore[operator]


class NotReadyTimeout(TimeoutError):
    """The start interlock still refused a command when the wait ran out; ``timing``: for the
    device's periods or CAN cycles (a host that held the VM does that), not for its tracker or nodes."""

    def __init__(self, message: str, *, timing: bool = False) -> None:
        super().__init__(message)
        self.timing = timing


def accepted(result: CommandResult) -> bool:
    """Whether a command sent with ``Operator.send_ready`` was accepted. One the start interlock still
    refused as not ready when the wait ran out raises :class:`NotReadyTimeout`, with the device's
    reason: a wait that timed out, which :func:`unless_stolen` judges as a missed deadline, and
    :func:`no_verdict` as one when the refusal was for the device's timing, where an AssertionError
    would fail at once (a CI run at 48 % steal failed so on an arm the interlock refused for 10 s)."""
    if result.not_ready:
        raise NotReadyTimeout(f"still refused after {READY_WAIT_S:g} s: {result.describe()}",
                              timing=timing_refusal(result.ack.detail if result.ack is not None else None))
    return result.ok


#: A hung (SIGSTOPped) station: the router drops it on PIN's lease (0.75 s; measured p50 0.63 s by
#: `bench.fault_injection`, 0.75 s under host load, and CI once took 2.07 s to the device's HOLD).
#: Zenoh's default lease (10 s) would take far longer: the tests bound the mechanism, not the figure.
HUNG_STATION_DROPPED_S = 3.0
#: From a lost station's token gone at the router to the device's first HOLD period (its own stamp):
#: a few periods (measured -0.2 to 10 ms), with room for a stall of this platform.
HOLD_AFTER_STATION_GONE_MS = 250.0
#: A whole-stack run that failed while the host stole more than this share of the two vCPUs over it
#: (/proc/stat: 0.4 % here idle, up to 40 % under load, in bursts) is run again, at most
#: STEAL_ATTEMPTS times in all, each after a wait of up to QUIET_WAIT_S for a second the host steals
#: less than that in, if it failed by a missed deadline: the device's watchdogs fault a stack that the
#: host stops, as they must. A run that failed with less steal, or otherwise (a wrong result, a
#: functional assertion), fails the test at once. When every attempt missed a deadline while stolen from,
#: the test has no verdict on this host at this hour: it is reported as an expected failure
#: (``xfail``, with every attempt and its steal), never as a pass. How often a stack passes on this
#: machine kind is a figure, the benches' (`bench.demo_runs`, `bench.loop_phases`), not a test's.
STEAL_RETRY_SHARE = 0.02
STEAL_ATTEMPTS = 3
QUIET_WAIT_S = 10.0
#: A burst counts too: a run that missed a deadline while the host stole at least STEAL_BURST_S (both
#: vCPUs summed) within some STEAL_BURST_WINDOW_S of it is run again, whatever the share over the whole
#: run. The stack's CAN watchdog is 10 periods (96 ms): one CI run's demo faulted on CAN_TIMEOUT after
#: its target, the sim's hub "runnable waiting for a CPU 100.0 ms" while the host stole 100 ms, which
#: was 0.3 % of the attempt's vCPU time. Idle, this host steals about 1 ms in such a window.
STEAL_BURST_S = 0.05
STEAL_BURST_WINDOW_S = 0.25
_STEAL_SAMPLE_S = 0.01  # /proc/stat's steal moves in ticks of 10 ms
#: an attempt's result is shown up to this many characters in a test's message (a soak's holds every
#: solve time: kilobytes per attempt)
ATTEMPT_RESULT_CHARS = 800


def host_stole(share: float, burst_s: float) -> bool:
    """Whether the host took enough to explain a missed deadline: ``share`` of the vCPUs over a run, or
    ``burst_s`` (both vCPUs summed) within one ``STEAL_BURST_WINDOW_S``."""
    return share > STEAL_RETRY_SHARE or burst_s >= STEAL_BURST_S


def stolen_text(share: float, burst_s: float) -> str:
    return f"{share:.1%} steal, at most {burst_s * 1e3:.0f} ms in {STEAL_BURST_WINDOW_S:g} s"


@dataclass(frozen=True)
class Attempt(Generic[T]):
    """One run of :func:`unless_stolen`: its result (None if it raised), what it raised, the share of the
    vCPUs the host stole over it, and the most it stole within any ``STEAL_BURST_WINDOW_S``."""

    result: T | None
    steal_share: float
    error: BaseException | None = None
    steal_burst_s: float = 0.0

    @property
    def stolen(self) -> bool:
        """Whether the host took enough to explain a missed deadline: over the run, or in one burst."""
        return host_stole(self.steal_share, self.steal_burst_s)

    def __str__(self) -> str:
        outcome = f"raised {self.error!r}" if self.error is not None else repr(self.result)
        if len(outcome) > ATTEMPT_RESULT_CHARS:
            outcome = f"{outcome[:ATTEMPT_RESULT_CHARS]}... ({len(outcome)} characters)"
        return f"{outcome} at {stolen_text(self.steal_share, self.steal_burst_s)}"


class StealWatch:
    """What the host steals while it runs: the share of the vCPUs since it began (``share``) and the
    most (both vCPUs summed) within any ``STEAL_BURST_WINDOW_S`` (``burst_s``), sampled every 10 ms on
    a thread of its own; counted from its making, read live or as they stood when it ended. The one
    measure of every no-verdict rule here (:func:`unless_stolen`, :func:`no_verdict_if_stolen`,
    :func:`no_verdict`)."""

    def __init__(self, *, steal0_s: float | None = None, t0: float | None = None) -> None:
        """``steal0_s``, ``t0``: the host's steal counter and the monotonic clock it counts from (default:
        now; a unit test passes a watch as if begun earlier)."""
        self.burst_s = 0.0
        self._steal0 = host_steal_s() if steal0_s is None else steal0_s
        self._t0 = time.monotonic() if t0 is None else t0
        self._share: float | None = None  # frozen at the end
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="steal-watch", daemon=True)

    def __enter__(self) -> StealWatch:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._share = self.share
        self._stop.set()
        self._thread.join()

    @property
    def share(self) -> float:
        if self._share is not None:
            return self._share
        return steal_share(host_steal_s() - self._steal0, time.monotonic() - self._t0)

    @property
    def stolen(self) -> bool:
        return host_stole(self.share, self.burst_s)

    def __str__(self) -> str:
        return stolen_text(self.share, self.burst_s)

    def _run(self) -> None:
        window: deque[tuple[float, float]] = deque()
        while True:
            now, steal = time.monotonic(), host_steal_s()
            window.append((now, steal))
            while now - window[0][0] > STEAL_BURST_WINDOW_S:
                window.popleft()
            self.burst_s = max(self.burst_s, steal - window[0][1])
            if self._stop.wait(_STEAL_SAMPLE_S):
                return


def demo_passed(result: subprocess.CompletedProcess[str]) -> bool:
    """Whether a ``pin-sim demo`` run passed: it exited 0, which it does only when its recording shows no
    fault of its device, after the target either (``sim.demo.faults_in``)."""
    return result.returncode == 0


def _wait_for_a_quiet_host(max_wait_s: float) -> None:
    """Until a second passes with the host stealing at most STEAL_RETRY_SHARE, or ``max_wait_s``."""
    deadline = time.monotonic() + max_wait_s
    while time.monotonic() < deadline:
        second = StealWatch()  # its share alone: a burst needs no thread here
        time.sleep(1.0)
        if second.share <= STEAL_RETRY_SHARE:
            return


@contextlib.contextmanager
def no_verdict_if_stolen(what: str) -> Iterator[None]:
    """Around a stack's start (a fixture's arm and insert, before the test's own verdict): a
    :class:`NotReadyTimeout` for the device's timing while the host stole from it (:attr:`Attempt.stolen`)
    is an expected failure naming both, never a pass; anything else goes through. A CI run at 9 %
    steal had the interlock refuse a CAN-fault test's arm for 10 s with 66 of 100 periods late."""
    with StealWatch() as watch:
        try:
            yield
        except NotReadyTimeout as exc:
            if exc.timing and watch.stolen:
                pytest.xfail(f"no verdict: {what}: {exc}, while the host stole: {watch} (tests/conftest.py)")
            raise


def unless_stolen(run: Callable[[int], T], ok: Callable[[T], bool],
                  missed_a_deadline: Callable[[T], bool]) -> tuple[T, list[Attempt[T]]]:
    """``run(attempt)`` until ``ok(result)``, or a run failed otherwise than by a missed deadline, or
    with at most ``STEAL_RETRY_SHARE`` of the vCPUs stolen over it and no burst of ``STEAL_BURST_S``
    (:attr:`Attempt.stolen`): the last result, and every attempt
    (for the test's message); a failure's error is raised again with every attempt named. Only a
    deadline the host can make the device miss is retried: a result ``missed_a_deadline`` says so of
    (late periods, a watchdog's FAULT: ``bench.stack.is_deadline_fault``), or a wait that timed out (a
    stack that faulted before it got going). An assertion that fails inside ``run`` fails at once.
    When all ``STEAL_ATTEMPTS`` missed a deadline while stolen from, the test is marked an expected
    failure (``pytest.xfail``) with all of them."""
    attempts: list[Attempt[T]] = []
    for k in range(STEAL_ATTEMPTS):
        if k > 0:
            _wait_for_a_quiet_host(QUIET_WAIT_S)
        result: T | None = None
        error: AssertionError | TimeoutError | None = None
        with StealWatch() as watch:
            try:
                result = run(k)
            except (AssertionError, TimeoutError) as exc:
                error = exc
        attempt = Attempt(result, watch.share, error, watch.burst_s)
        attempts.append(attempt)
        passed = error is None and ok(result)  # type: ignore[arg-type]
        deadline = isinstance(error, TimeoutError) or (error is None and missed_a_deadline(result))  # type: ignore[arg-type]
        if passed or not deadline or not attempt.stolen:
            if error is not None:
                again = type(error)(f"{error} (attempts: {'; '.join(map(str, attempts))})")
                again.__dict__.update(vars(error))  # what the error carries (NotReadyTimeout.timing)
                raise again from error
            return result, attempts  # type: ignore[return-value]
    pytest.xfail(f"no verdict: the host stole more than {STEAL_RETRY_SHARE:.0%} of the vCPUs, or "
                 f"{STEAL_BURST_S * 1e3:.0f} ms in {STEAL_BURST_WINDOW_S:g} s, in each of {STEAL_ATTEMPTS} attempts "
                 f"that missed a deadline: {'; '.join(map(str, attempts))}")


_HOST_WATCH = pytest.StashKey[StealWatch]()


@pytest.fixture(autouse=True)
def _host_watch(request: pytest.FixtureRequest) -> Iterator[None]:
    """For a test marked ``host_deadlines``: what the host steals while it runs, its stacks' start included."""
    if request.node.get_closest_marker("host_deadlines") is None:
        yield
        return
    with StealWatch() as watch:
        request.node.stash[_HOST_WATCH] = watch
        yield


def no_verdict(item: pytest.Item, error: BaseException | None = None) -> str | None:
    """Why a failed ``host_deadlines`` test has no verdict on this host at this hour, or None.

    Such a test runs devices on real stacks for a verdict that is not about their deadlines (routing,
    recording, aborts, the viewers), and, unlike the stacks under :func:`unless_stolen`, once. When the
    first safe state of a device its stacks ran (a ``device*.log`` under its ``tmp_path``) is a FAULT on
    a missed deadline (``bench.stack.is_deadline_fault``), or the test failed on a start the interlock
    refused for the device's timing to the end of its wait (``error``, a :class:`NotReadyTimeout`), and
    the host stole from the test as :attr:`Attempt.stolen` counts it, the watchdogs did their work on a
    VM the host stopped: the test is an expected failure with both named, never a pass. A failure
    without both fails the test. CI once faulted the Foxglove test's device on 10 late periods while
    the host stole 250 ms in 162 ms."""
    watch = item.stash.get(_HOST_WATCH, None)
    tmp = getattr(item, "funcargs", {}).get("tmp_path")
    if watch is None or not isinstance(tmp, Path):
        return None
    if not watch.stolen:
        return None
    stolen = f"while the host stole: {watch} (tests/conftest.py, no_verdict)"
    for log in sorted(tmp.rglob("device*.log")):
        safe = deadline_fault_in(log)
        if safe is not None:
            return f"no verdict: {log.relative_to(tmp)} went to FAULT on a missed deadline first ({safe.code}: " \
                   f"{safe.reason}) {stolen}"
    if isinstance(error, NotReadyTimeout) and error.timing:
        return f"no verdict: the start interlock refused for the device's timing to the end of the wait {stolen}"
    return None


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None],
                              ) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    """A failed ``host_deadlines`` test that has :func:`no_verdict` is reported as an xfail that says why."""
    report = yield
    if report.failed and report.when in ("setup", "call"):
        why = no_verdict(item, call.excinfo.value if call.excinfo is not None else None)
        if why is not None:
            lines = report.longreprtext.strip().splitlines()
            failure = next((line[1:].strip() for line in lines if line.startswith("E ")), lines[-1] if lines else "?")
            report.outcome = "skipped"
            report.wasxfail = f"{why}; the failure: {failure}"  # type: ignore[attr-defined]
    return report


@pytest.fixture(scope="session", autouse=True)
def _mpc_compiled() -> None:
    """Compile the default MPC once before any test starts a device (the first compile takes about a
    minute; every process after that loads it from the cache)."""
    from device.config import load_config
    from device.mpc import make_solver

    make_solver(load_config())


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    p = Procs(tmp_path)
    yield p
    p.stop_all()


@pytest.fixture
def router() -> Iterator[tuple[zenoh.Session, str]]:
    """An embedded Zenoh router on a free loopback port: (session, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as session:
        yield session, endpoint


@dataclass
class Stack:
    endpoint: str
    can_port: int
    out: Path
    procs: Procs
    session: zenoh.Session


@pytest.fixture
def stack(procs: Procs, router: tuple[zenoh.Session, str], tmp_path: Path, request: pytest.FixtureRequest,
          ) -> Iterator[Stack]:
    """Monitor, sim hardware and device as three processes on the embedded router (robot r1).

    The station records without its Rerun view unless the test is marked ``rerun_view``: the view's
    process is half the station's CPU (31-33 % of a core against 13-15 %, ``bench.loop_phases``), and
    the less the suite uses of the two cores, the more margin its stacks keep when the host steals
    them (0-35 % here, in bursts). The demo's tests and test_realtime_stack run the whole station."""
    session, endpoint = router
    out = tmp_path / "session"
    view = request.node.get_closest_marker("rerun_view") is not None
    can_port = start_stack(procs, session, endpoint, out, monitor_args=() if view else ("--no-rrd",))
    yield Stack(endpoint, can_port, out, procs, session)
    for name in ("device", "monitor", "sim"):
        procs.stop(name)


def processes_with(text: str) -> list[int]:
    """PIDs of processes whose command line contains ``text`` (to prove none were left behind)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmdline = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmdline:
            pids.append(int(entry))
    return pids


def fleet_tables(store: object) -> list[str]:
    """The fleet tables an .rrd store holds (the view logs its markdown static at ``/fleet``), in the
    order they were logged: the last is the table as the session ended."""
    import pyarrow as pa

    chunks = store.stream().filter(content="/fleet", is_static=True).to_chunks()  # type: ignore[attr-defined]
    return [str(t) for c in chunks for t in pa.Table.from_batches([c.to_record_batch()])
            .column("TextDocument:text").to_pylist()]


def rrd_table(store: object, entity: str) -> object:
    """One entity's non-static rows of an .rrd store (read with Rerun's own reader) as an Arrow table;
    chunks logged on different sets of timelines are unified."""
    import pyarrow as pa

    chunks = store.stream().filter(content=entity, is_static=False).to_chunks()  # type: ignore[attr-defined]
    return pa.concat_tables([pa.Table.from_batches([c.to_record_batch()]) for c in chunks], promote_options="default")
