"""The device's supervisor: the state machine, with every allowed transition in one table.

    IDLE -> ARMING -> ARMED -> INSERTING -> TARGET_REACHED
                        \\          |  ^          |
                         +-------> HOLD ---------+       (monitor lost: stop and hold, resumable)
    any moving state -> ABORTED | FAULT                   (latched until RESET; drives quick-stopped)
                     -> RETRACTING -> ABORTED | FAULT     (if that cause's safe action is "retract")

ABORTED, FAULT and RETRACTING are latched: only RESET leaves them. Abort from the monitor, from a
signal on the device and from the supervisor's own checks all go through :meth:`Supervisor.abort`
and :meth:`Supervisor.fault`, which change the state at once (under a lock, from any thread); the
control loop sees the new state at its next period and commands the safe action. The safe action of
each cause is "hold" (stop and hold in place, the conservative default: a needle is not moved
inside a patient without a clinician) or "retract" (stop, then withdraw slowly to the skin), set by
``safety.retract_on`` in the device config. Every transition is logged once and queued once for
publication, with its reason code.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from protocol.messages import NOT_READY, CommandKind, DeviceState, EventKind, ReasonCode

logger = logging.getLogger(__name__)

S = DeviceState
R = ReasonCode


def _no_interlock() -> str | None:
    return None


#: Allowed transitions. Anything else is refused (commands) or is a bug (raises).
TRANSITIONS: dict[DeviceState, frozenset[DeviceState]] = {
    S.IDLE: frozenset({S.ARMING, S.ABORTED, S.FAULT, S.RETRACTING}),
    S.ARMING: frozenset({S.ARMED, S.ABORTED, S.FAULT, S.RETRACTING}),
    S.ARMED: frozenset({S.INSERTING, S.HOLD, S.IDLE, S.ABORTED, S.FAULT, S.RETRACTING}),
    S.INSERTING: frozenset({S.TARGET_REACHED, S.HOLD, S.ABORTED, S.FAULT, S.RETRACTING}),
    S.HOLD: frozenset({S.INSERTING, S.IDLE, S.ABORTED, S.FAULT, S.RETRACTING}),
    S.TARGET_REACHED: frozenset({S.INSERTING, S.HOLD, S.IDLE, S.ABORTED, S.FAULT, S.RETRACTING}),
    S.RETRACTING: frozenset({S.ABORTED, S.FAULT, S.IDLE}),
    S.ABORTED: frozenset({S.IDLE, S.FAULT, S.RETRACTING}),
    S.FAULT: frozenset({S.IDLE}),
}

#: States in which the drives are commanded to a quick stop every period.
STOPPED_STATES = frozenset({S.ABORTED, S.FAULT})
#: States only RESET leaves.
LATCHED_STATES = frozenset({S.ABORTED, S.FAULT, S.RETRACTING})
#: States in which the drives are enabled.
ENABLED_STATES = frozenset({S.ARMING, S.ARMED, S.INSERTING, S.HOLD, S.TARGET_REACHED, S.RETRACTING})
#: States in which a lost monitor makes the device hold.
MOVING_STATES = frozenset({S.ARMED, S.INSERTING, S.TARGET_REACHED})


@dataclass(frozen=True)
class QueuedEvent:
    kind: EventKind
    state: DeviceState
    detail: str
    code: ReasonCode = ReasonCode.NONE
    command_id: str | None = None


@dataclass(frozen=True)
class View:
    """The supervisor's state as one consistent read: what a control period acts on and reports."""

    state: DeviceState
    reason: str
    code: ReasonCode
    target_depth_m: float | None
    target_lateral_m: tuple[float, float]  # the planned target's (x, y), template frame


@dataclass(frozen=True)
class Decision:
    accepted: bool
    state: DeviceState
    detail: str


class Supervisor:
    def __init__(self, *, max_depth_m: float, retract_on: Iterable[ReasonCode] = (),
                 max_target_offset_m: float = 0.0025) -> None:
        self._max_depth_m = max_depth_m
        self._max_target_offset_m = max_target_offset_m
        self._retract_on = frozenset(retract_on)
        self._cond = threading.Condition()
        self._state = S.IDLE
        self._reason = "started"
        self._code = R.STARTED
        self._latched_as: DeviceState | None = None  # where RETRACTING ends
        self._target_depth_m: float | None = None
        self._target_lateral_m = (0.0, 0.0)  # the planned target's (x, y), template frame, from the insert
        self._events: deque[QueuedEvent] = deque(maxlen=1000)
        self._stop_generation = 0  # bumped on entering a safe (latched) state
        self._stop_sent_generation = 0  # set by the loop after it sent the safe action
        self._closing = False  # the device is shutting down: every command but abort is refused
        self._interlock: Callable[[], str | None] = _no_interlock

    def set_interlock(self, check: Callable[[], str | None]) -> None:
        """Refuse an arm, and an insert that starts the needle moving, while ``check()`` gives a reason
        (the control loop's :meth:`~device.loop.ControlLoop.readiness`). A re-plan while INSERTING and
        every stop are never refused by it. ``check`` is called under the supervisor's lock: it must
        not call back into the supervisor."""
        self._interlock = check

    @property
    def closing(self) -> bool:
        """:meth:`close` was called: the device is shutting down (a plain read: the flag only ever goes on)."""
        return self._closing

    def not_ready(self) -> str | None:
        """What the start interlock objects to now (None: an arm would pass it)."""
        return self._interlock()

    # --- read -----------------------------------------------------------------------------

    @property
    def state(self) -> DeviceState:
        with self._cond:
            return self._state

    @property
    def code(self) -> ReasonCode:
        with self._cond:
            return self._code

    def view(self) -> View:
        """State, reason, code and targets under one lock: no transition falls between them."""
        with self._cond:
            return View(self._state, self._reason, self._code, self._target_depth_m, self._target_lateral_m)

    def drain_events(self) -> list[QueuedEvent]:
        with self._cond:
            events = list(self._events)
            self._events.clear()
            return events

    def note(self, kind: EventKind, detail: str, *, command_id: str | None = None,
             code: ReasonCode = ReasonCode.NONE) -> None:
        """Queue an event that is not a state change (a command and its answer, an alarm)."""
        with self._cond:
            self._events.append(QueuedEvent(kind, self._state, detail, code, command_id))

    # --- change ---------------------------------------------------------------------------

    def _transition(self, new: DeviceState, reason: str, code: ReasonCode) -> None:
        old = self._state
        if new is old:
            return
        if new not in TRANSITIONS[old]:
            raise RuntimeError(f"supervisor bug: transition {old} -> {new} is not allowed ({reason})")
        self._state, self._reason, self._code = new, reason, code
        if new in LATCHED_STATES:
            self._stop_generation += 1
        log = logger.warning if new in LATCHED_STATES or new is S.HOLD else logger.info
        log("state %s -> %s [%s] (%s)", old.value, new.value, code.value, reason)
        self._events.append(QueuedEvent(EventKind.STATE_CHANGE, new, f"{old.value} -> {new.value}: {reason}", code))
        self._cond.notify_all()

    def _safe(self, latched: DeviceState, reason: str, code: ReasonCode) -> None:
        if code in self._retract_on and self._state is not S.RETRACTING and S.RETRACTING in TRANSITIONS[self._state]:
            self._latched_as = latched
            self._transition(S.RETRACTING, reason, code)
        else:
            self._transition(latched, reason, code)

    def abort(self, reason: str, code: ReasonCode = ReasonCode.OPERATOR_ABORT) -> Decision:
        """Latch ABORTED (or RETRACTING towards it) now, from any thread. Already latched: nothing changes."""
        with self._cond:
            if self._state in LATCHED_STATES:
                return Decision(True, self._state, f"already {self._state.value}")
            self._safe(S.ABORTED, reason, code)
            return Decision(True, self._state, reason)

    def close(self, reason: str, code: ReasonCode = ReasonCode.LOCAL_SIGNAL) -> bool:
        """Before the device exits: from now on every command but abort is refused. In IDLE the drives
        are off, so there is nothing to stop: no state change, returns False. In any other state this
        is :meth:`abort` (the drives quick-stopped first), returns True; a retraction is stopped where
        it is (ABORTED): it needs the loop that is about to end, and leaving would leave the drives
        enabled at its speed."""
        with self._cond:
            self._closing = True
            if self._state is S.IDLE:
                logger.info("%s in IDLE (drives off): no abort needed", reason)
                return False
            if self._state is S.RETRACTING:
                self._transition(S.ABORTED, f"{reason}: the retraction stops where it is", code)
                return True
        self.abort(reason, code)
        return True

    def announce_shutdown(self, reason: str) -> None:
        """Queue the device's last event before an orderly exit (after :meth:`close`, once the loop has
        stopped): an INFO with code ``DEVICE_SHUTDOWN`` and the state it ends in, so that a station takes
        the liveliness token's end that follows for a shutdown, not for a lost device."""
        with self._cond:
            drives = "the drives are off" if self._state is S.IDLE else "the drives were sent a stop"
            self._events.append(QueuedEvent(
                EventKind.INFO, self._state, f"shutting down ({reason}) in {self._state.value}: {drives}; "
                "the device's liveliness token goes next", R.DEVICE_SHUTDOWN))

    def fault(self, reason: str, code: ReasonCode) -> None:
        """Latch FAULT (or RETRACTING towards it) now, from any thread, unless already in FAULT."""
        with self._cond:
            if self._state is S.FAULT:
                return
            if self._state is S.RETRACTING:  # a fault while retracting: stop where we are
                self._transition(S.FAULT, reason, code)
                return
            self._safe(S.FAULT, reason, code)

    def hold(self, reason: str, code: ReasonCode) -> None:
        """Stop and hold in place (resumable by a new insert), if moving or ready to move."""
        with self._cond:
            if self._state in MOVING_STATES:
                self._transition(S.HOLD, reason, code)

    def advance(self, new: DeviceState, reason: str, code: ReasonCode = ReasonCode.NONE) -> None:
        """A transition decided by the control loop (ARMING -> ARMED, INSERTING -> TARGET_REACHED)."""
        with self._cond:
            if self._state is not new and new in TRANSITIONS[self._state]:
                self._transition(new, reason, code)

    def retracted(self, reason: str) -> None:
        """RETRACTING reached the skin: settle in the latched state it stands for."""
        with self._cond:
            if self._state is S.RETRACTING:
                self._transition(self._latched_as or S.FAULT, reason, ReasonCode.RETRACTED)

    def handle_command(self, kind: CommandKind, *, target_depth_m: float | None, issuer: str,
                       monitor_present: bool = True, target_lateral_m: tuple[float, float] = (0.0, 0.0)) -> Decision:
        """Apply an operator command; refused commands leave the state unchanged.

        An insert while INSERTING re-plans: the new target replaces the old (a moving target is a station
        command, never an imaging input). Reset is refused while anything moves (ARMING, INSERTING,
        RETRACTING): the drives would power off with the needle moving in tissue. A retraction ends by
        itself in ABORTED or FAULT, and reset is accepted there.
        """
        if kind is CommandKind.ABORT:
            return self.abort(f"abort from {issuer}")
        with self._cond:
            st = self._state
            if self._closing:
                return Decision(False, st, f"{kind.value} refused: the device is shutting down")
            if kind is CommandKind.ARM:
                if st is not S.IDLE:
                    return Decision(False, st, f"arm needs IDLE, state is {st.value}")
                if not monitor_present:
                    return Decision(False, st, "arm refused: no monitoring station is connected")
                not_ready = self._interlock()
                if not_ready is not None:
                    return Decision(False, st, f"arm refused: {NOT_READY}: {not_ready}")
                self._transition(S.ARMING, f"arm from {issuer}", R.OPERATOR)
            elif kind is CommandKind.INSERT:
                if st not in (S.ARMED, S.TARGET_REACHED, S.HOLD, S.INSERTING):
                    return Decision(False, st, f"insert needs ARMED, HOLD, TARGET_REACHED or INSERTING, "
                                               f"state is {st.value}")
                if target_depth_m is None or not 0.0 < target_depth_m <= self._max_depth_m:
                    return Decision(
                        False, st, f"target depth {target_depth_m!r} m outside (0, {self._max_depth_m}] m"
                    )
                lateral = math.hypot(*target_lateral_m)
                if not lateral <= self._max_target_offset_m:
                    return Decision(False, st, f"target {lateral * 1e3:.2f} mm off the planned line, "
                                               f"beyond {self._max_target_offset_m * 1e3:.2f} mm")
                if not monitor_present:
                    return Decision(False, st, "insert refused: no monitoring station is connected")
                not_ready = None if st is S.INSERTING else self._interlock()
                if not_ready is not None:
                    return Decision(False, st, f"insert refused: {NOT_READY}: {not_ready}")
                self._target_depth_m = target_depth_m
                self._target_lateral_m = (float(target_lateral_m[0]), float(target_lateral_m[1]))
                x_mm, y_mm = (v * 1e3 for v in self._target_lateral_m)
                what = f"insert to {target_depth_m * 1e3:.2f} mm ({x_mm:+.2f}, {y_mm:+.2f}) from {issuer}"
                if st is S.INSERTING:
                    self._reason = what + " (re-planned)"
                    self._events.append(QueuedEvent(EventKind.INFO, st, self._reason, R.OPERATOR))
                else:
                    self._transition(S.INSERTING, what, R.OPERATOR)
            elif kind is CommandKind.RESET:
                if st in (S.ARMING, S.INSERTING):
                    return Decision(False, st, f"reset refused while {st.value}: abort first")
                if st is S.RETRACTING:
                    return Decision(False, st, "reset refused while RETRACTING: the needle is moving in tissue; "
                                               "the retraction ends in ABORTED or FAULT, reset then")
                self._target_depth_m = None
                self._target_lateral_m = (0.0, 0.0)
                self._latched_as = None
                self._transition(S.IDLE, f"reset from {issuer}", R.OPERATOR)
            return Decision(True, self._state, self._reason)

    # --- stop acknowledgement ---------------------------------------------------------------

    def stop_sent(self) -> None:
        """Called by the control loop after it sent the drives the safe action of a latched state."""
        with self._cond:
            if self._stop_sent_generation != self._stop_generation:
                self._stop_sent_generation = self._stop_generation
                self._cond.notify_all()

    def wait_stop_sent(self, timeout_s: float) -> bool:
        """Wait until the safe action for the current latched state has gone out to the drives."""
        with self._cond:
            return self._cond.wait_for(
                lambda: self._state in LATCHED_STATES and self._stop_sent_generation == self._stop_generation,
                timeout=timeout_s,
            )
