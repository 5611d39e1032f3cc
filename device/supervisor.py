"""The device's supervisor: the state machine, with every allowed transition in one table.

ABORTED and FAULT are latched: only RESET leaves them. Abort from the monitor, from a signal on the
device and from the supervisor's own checks all go through :meth:`Supervisor.abort` / :meth:`fault`,
which change the state at once (under a lock, from any thread); the control loop sees the new state
at its next period and commands the drives to a quick stop. Every transition is logged once and
queued once as an event for publication.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from dataclasses import dataclass

from protocol.messages import CommandKind, DeviceState, EventKind

logger = logging.getLogger(__name__)

S = DeviceState

#: Allowed transitions. Anything else is refused (commands) or is a bug (raises).
TRANSITIONS: dict[DeviceState, frozenset[DeviceState]] = {
    S.IDLE: frozenset({S.ARMING, S.ABORTED, S.FAULT}),
    S.ARMING: frozenset({S.ARMED, S.ABORTED, S.FAULT}),
    S.ARMED: frozenset({S.INSERTING, S.IDLE, S.ABORTED, S.FAULT}),
    S.INSERTING: frozenset({S.TARGET_REACHED, S.ABORTED, S.FAULT}),
    S.TARGET_REACHED: frozenset({S.INSERTING, S.IDLE, S.ABORTED, S.FAULT}),
    S.ABORTED: frozenset({S.IDLE, S.FAULT}),
    S.FAULT: frozenset({S.IDLE}),
}

#: States in which the drives are commanded to a quick stop every period.
STOPPED_STATES = frozenset({S.ABORTED, S.FAULT})
#: States in which the drives are enabled.
ENABLED_STATES = frozenset({S.ARMING, S.ARMED, S.INSERTING, S.TARGET_REACHED})


@dataclass(frozen=True)
class QueuedEvent:
    kind: EventKind
    state: DeviceState
    detail: str
    command_id: str | None = None


@dataclass(frozen=True)
class Decision:
    accepted: bool
    state: DeviceState
    detail: str


class Supervisor:
    def __init__(self, *, max_depth_m: float) -> None:
        self._max_depth_m = max_depth_m
        self._cond = threading.Condition()
        self._state = S.IDLE
        self._reason = "started"
        self._target_depth_m: float | None = None
        self._events: deque[QueuedEvent] = deque(maxlen=1000)
        self._stop_generation = 0  # bumped on entering a stopped state
        self._stop_sent_generation = 0  # set by the loop after it sent the stop

    # --- read -----------------------------------------------------------------------------

    @property
    def state(self) -> DeviceState:
        with self._cond:
            return self._state

    def snapshot(self) -> tuple[DeviceState, str, float | None]:
        with self._cond:
            return self._state, self._reason, self._target_depth_m

    def drain_events(self) -> list[QueuedEvent]:
        with self._cond:
            events = list(self._events)
            self._events.clear()
            return events

    def note(self, kind: EventKind, detail: str, *, command_id: str | None = None) -> None:
        """Queue an event that is not a state change (a command and its answer, an alarm)."""
        with self._cond:
            self._events.append(QueuedEvent(kind, self._state, detail, command_id))

    # --- change ---------------------------------------------------------------------------

    def _transition(self, new: DeviceState, reason: str) -> None:
        old = self._state
        if new is old:
            return
        if new not in TRANSITIONS[old]:
            raise RuntimeError(f"supervisor bug: transition {old} -> {new} is not allowed ({reason})")
        self._state, self._reason = new, reason
        if new in STOPPED_STATES:
            self._stop_generation += 1
        log = logger.warning if new in STOPPED_STATES else logger.info
        log("state %s -> %s (%s)", old.value, new.value, reason)
        self._events.append(QueuedEvent(EventKind.STATE_CHANGE, new, f"{old.value} -> {new.value}: {reason}"))
        self._cond.notify_all()

    def abort(self, reason: str) -> Decision:
        """Latch ABORTED now (from any thread). Already ABORTED or FAULT: nothing changes."""
        with self._cond:
            if self._state in STOPPED_STATES:
                return Decision(True, self._state, f"already {self._state.value}")
            self._transition(S.ABORTED, reason)
            return Decision(True, self._state, reason)

    def fault(self, reason: str) -> None:
        """Latch FAULT now (from any thread), unless already in FAULT."""
        with self._cond:
            if self._state is not S.FAULT:
                self._transition(S.FAULT, reason)

    def advance(self, new: DeviceState, reason: str) -> None:
        """A transition decided by the control loop (ARMING -> ARMED, INSERTING -> TARGET_REACHED)."""
        with self._cond:
            if self._state is not new and new in TRANSITIONS[self._state]:
                self._transition(new, reason)

    def handle_command(self, kind: CommandKind, *, target_depth_m: float | None, issuer: str) -> Decision:
        """Apply an operator command; refused commands leave the state unchanged."""
        if kind is CommandKind.ABORT:
            return self.abort(f"abort from {issuer}")
        with self._cond:
            st = self._state
            if kind is CommandKind.ARM:
                if st is not S.IDLE:
                    return Decision(False, st, f"arm needs IDLE, state is {st.value}")
                self._transition(S.ARMING, f"arm from {issuer}")
            elif kind is CommandKind.INSERT:
                if st not in (S.ARMED, S.TARGET_REACHED):
                    return Decision(False, st, f"insert needs ARMED or TARGET_REACHED, state is {st.value}")
                if target_depth_m is None or not 0.0 < target_depth_m <= self._max_depth_m:
                    return Decision(
                        False, st, f"target depth {target_depth_m!r} m outside (0, {self._max_depth_m}] m"
                    )
                self._target_depth_m = target_depth_m
                self._transition(S.INSERTING, f"insert to {target_depth_m * 1e3:.2f} mm from {issuer}")
            elif kind is CommandKind.RESET:
                if st in (S.ARMING, S.INSERTING):
                    return Decision(False, st, f"reset refused while {st.value}: abort first")
                self._target_depth_m = None
                self._transition(S.IDLE, f"reset from {issuer}")
            return Decision(True, self._state, self._reason)

    # --- stop acknowledgement ---------------------------------------------------------------

    def stop_sent(self) -> None:
        """Called by the control loop after it sent the drives a stop in a stopped state."""
        with self._cond:
            if self._stop_sent_generation != self._stop_generation:
                self._stop_sent_generation = self._stop_generation
                self._cond.notify_all()

    def wait_stop_sent(self, timeout_s: float) -> bool:
        """Wait until the stop for the current stopped state has gone out to the drives."""
        with self._cond:
            return self._cond.wait_for(
                lambda: self._state in STOPPED_STATES and self._stop_sent_generation == self._stop_generation,
                timeout=timeout_s,
            )
