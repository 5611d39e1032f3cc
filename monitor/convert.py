"""``pin-monitor replay FILE --to-rrd OUT.rrd``: a recorded session as a Rerun recording.

Uses Rerun's column API (``send_columns``: under a microsecond a row, middleware.md) at the full
recorded rate, with the live view's entity paths and blueprint, so a converted session looks like
the live one.
"""

from __future__ import annotations

import json
import logging
from collections import defaultdict
from pathlib import Path

import numpy as np
import rerun as rr

from monitor.errors import RecordingError
from monitor.records import MONITOR_EVENTS_TOPIC, open_session_file, where_damaged
from monitor.viewer import blueprint, needle_points_mm
from protocol import keys

logger = logging.getLogger(__name__)


def mcap_to_rrd(source: Path, target: Path) -> dict[str, int]:
    """Convert; returns the rows written per entity.

    Raises:
        RecordingError: If the source is not a readable session.
    """
    from mcap.reader import make_reader

    from protocol.messages import TipPose

    rows: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    texts: list[tuple[int, str, str]] = []
    try:
        with open_session_file(source) as f:
            for _schema, channel, message in make_reader(f, validate_crcs=True).iter_messages(log_time_order=True):
                topic = channel.topic
                if topic != MONITOR_EVENTS_TOPIC and not topic.startswith(keys.ROOT + "/"):
                    continue  # derived channels (Foxglove's): the view is drawn from their sources
                body = json.loads(message.data)
                if topic == MONITOR_EVENTS_TOPIC:
                    texts.append((body["t_ns"], f"[monitor] {body['kind']}: {body['detail']}", "WARN"
                                  if body["kind"] in ("alarm", "gap", "reject") else "INFO"))
                    continue
                robot, kind = body.get("robot_id"), topic.rsplit("/", 1)[-1]
                t = body.get("t_ns", message.log_time)
                r = rows[f"{robot}/{kind}"]
                r["t"].append(t)
                if kind == "tip_pose":
                    p = body["pose"]["position"]
                    tip = TipPose.model_validate(body)
                    r["tip"].append([p["x"] * 1e3, p["y"] * 1e3, p["z"] * 1e3])
                    r["needle"].append(needle_points_mm(tip))
                    r["lateral"].append([p["x"] * 1e3, p["y"] * 1e3])
                    target_depth = body.get("target_depth_m")
                    r["depth"].append([body["depth_m"] * 1e3, (target_depth or 0.0) * 1e3])
                elif kind == "wrench":
                    fz = body["force_n"]
                    r["force"].append([fz["x"], fz["y"], fz["z"]])
                elif kind == "heading":
                    r["heading"].append([np.degrees(body["deviation_rad"]), np.degrees(body["heading_x_rad"]),
                                         np.degrees(body["heading_y_rad"])])
                elif kind == "controller":
                    r["solve"].append([body["compute_time_s"] * 1e3])
                elif kind == "events":
                    texts.append((t, f"[{robot}] {body['kind']}: {body['detail']}",
                                  "ERROR" if body["kind"] == "alarm" else "INFO"))
                elif kind == "state":
                    r["state"].append(body["state"])
    except FileNotFoundError as exc:
        raise RecordingError(f"no such session file: {source}") from exc
    except Exception as exc:  # McapError, zstd, CRC, JSON: a damaged file is an error message, never a traceback
        raise RecordingError(f"{source} is not a readable session{where_damaged(exc)} ({type(exc).__name__}: "
                             f"{exc}); try pin-monitor recover") from exc

    rec = rr.RecordingStream("pin_monitor", recording_id=f"replay-{Path(source).stem}")
    rec.save(str(target), default_blueprint=blueprint())
    written: dict[str, int] = {}

    def cols(entity: str, times: list[int], columns: object) -> None:
        index = rr.TimeColumn("device_time", timestamp=np.array(times, dtype="datetime64[ns]"))
        rec.send_columns(entity, indexes=[index], columns=columns)
        written[entity] = len(times)

    for key, r in rows.items():
        robot, kind = key.split("/")
        t = r["t"]
        if kind == "tip_pose" and t:
            for path, names in ((f"telemetry/lateral_error_mm/{robot}", ["x", "y"]),
                                (f"telemetry/depth_mm/{robot}", ["depth", "target"])):
                rec.log(path, rr.SeriesLines(names=names), static=True)
            cols(f"world/{robot}/tip", t, rr.Points3D.columns(positions=np.array(r["tip"])))
            cols(f"world/{robot}/needle", t, rr.LineStrips3D.columns(strips=np.array(r["needle"])))
            cols(f"telemetry/lateral_error_mm/{robot}", t, rr.Scalars.columns(scalars=np.array(r["lateral"])))
            cols(f"telemetry/depth_mm/{robot}", t, rr.Scalars.columns(scalars=np.array(r["depth"])))
        elif kind == "wrench" and t:
            rec.log(f"telemetry/force_n/{robot}", rr.SeriesLines(names=["Fx", "Fy", "Fz"]), static=True)
            cols(f"telemetry/force_n/{robot}", t, rr.Scalars.columns(scalars=np.array(r["force"])))
        elif kind == "heading" and t:
            rec.log(f"telemetry/heading_deg/{robot}", rr.SeriesLines(names=["deviation", "x", "y"]), static=True)
            cols(f"telemetry/heading_deg/{robot}", t, rr.Scalars.columns(scalars=np.array(r["heading"])))
        elif kind == "controller" and t:
            cols(f"telemetry/solve_ms/{robot}", t, rr.Scalars.columns(scalars=np.array(r["solve"])))
        elif kind == "state" and t:
            changes = [i for i, s in enumerate(r["state"]) if i == 0 or s != r["state"][i - 1]]
            states = rr.StateChange.columns(state=[r["state"][i] for i in changes])
            cols(f"state/{robot}", [t[i] for i in changes], states)
    for t_ns, text, level in texts:
        rec.set_time("device_time", timestamp=np.datetime64(t_ns, "ns"))
        rec.log("events", rr.TextLog(text, level=level))
    written["events"] = len(texts)
    rec.flush()
    rec.disconnect()
    logger.debug("converted %s -> %s: %s", source, target, written)
    return written
