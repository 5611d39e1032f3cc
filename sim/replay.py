"""Recorded forces as the plant's axial input: ``pin-sim hardware --forces SESSION.mcap``.

The paper simulated "under the influence of the recorded forces". This reads a recorded session's
F/T wrench and the device's depth, keeps the advancing part of the insertion, and gives the axial
resistance F_w = -F_z and the resistant torque M_w = -T_z as functions of depth, which then replace the
tissue's axial model (puncture, cutting, friction). The lateral tissue model stays.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from sim.errors import ScenarioError


def forces_from_session(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth_m, F_w_n, M_w_nm), depth increasing.

    Raises:
        ScenarioError: If the file is unreadable or holds no insertion with forces.
    """
    import json

    depth_now: float | None = None
    rows: list[tuple[float, float, float]] = []
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                topic = channel.topic
                if topic.endswith("/state"):
                    depth_now = json.loads(message.data)["depth_m"]
                elif topic.endswith("/wrench") and depth_now is not None:
                    body = json.loads(message.data)
                    rows.append((depth_now, -body["force_n"]["z"], -body["torque_nm"]["z"]))
    except (OSError, McapError, ValueError, KeyError) as exc:
        raise ScenarioError(f"cannot read recorded forces from {path}: {exc}") from exc
    advancing: list[tuple[float, float, float]] = []
    for depth, f_w, m_w in rows:
        if depth > 0 and (not advancing or depth > advancing[-1][0] + 1e-6):
            advancing.append((depth, f_w, m_w))
    if len(advancing) < 10:
        raise ScenarioError(f"{path} holds no insertion with F/T data ({len(advancing)} advancing samples)")
    data = np.array(advancing)
    return data[:, 0], np.maximum(data[:, 1], 0.0), np.abs(data[:, 2])
