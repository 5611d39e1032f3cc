"""Process settings every PIN process that drives or emulates hardware shares."""

from __future__ import annotations

import logging
import os

logger = logging.getLogger(__name__)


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
