"""``pin-monitor report``: a session as one self-contained HTML file, and a folder of sessions as a table.

One file, no network needed to open it: inline CSS, figures as inline SVG (matplotlib), no script.
Per robot it holds the outcome (the final tip error against the tolerance, as the device estimated
it and, where the sim recorded it, the true error), lateral error over depth, the tip path in x/y,
heading, forces and torques, the drives' effort, controller timing, a state timeline, then every
event and alarm of the session and its metadata.

Each headline figure sits in an element with an id (``final-lateral-mm-r1`` ...), so a reader (or a
test) finds it without parsing prose. Figures are drawn from at most ``MAX_POINTS`` samples a series
(evenly decimated); every number in the tables is computed from all of them.
"""

from __future__ import annotations

import html
import io
import json
import math
from collections import defaultdict
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure  # the object API: no pyplot, no global state, no display
from mcap.reader import make_reader

from monitor.errors import RecordingError
from monitor.records import MONITOR_EVENTS_TOPIC, open_session_file, where_damaged
from monitor.sessions import list_sessions
from protocol import keys
from protocol.stats import percentile

MAX_POINTS = 3000
DEFAULT_TOLERANCE_MM = 1.0
_STATE_COLOURS = {"IDLE": "#bbbbbb", "ARMING": "#9ecae1", "ARMED": "#6baed6", "INSERTING": "#3182bd",
                  "TARGET_REACHED": "#31a354", "HOLD": "#fdae6b", "ABORTED": "#e6550d", "FAULT": "#de2d26"}


@dataclass
class RobotData:
    """One robot's series, SI units, times in ns (device clock)."""
    tip: list[tuple[int, float, float, float, float, float | None, float]] = field(default_factory=list)
    truth: list[tuple[int, float, float, float, float, float, float]] = field(default_factory=list)
    heading: list[tuple[int, float, float, float, float]] = field(default_factory=list)
    wrench: list[tuple[int, float, float, float, float, float, float, bool]] = field(default_factory=list)
    effort: list[tuple[int, float, float]] = field(default_factory=list)
    solve: list[tuple[int, float, str]] = field(default_factory=list)
    states: list[tuple[int, str, str]] = field(default_factory=list)  # transitions only
    target: tuple[float, float, float] | None = None  # the last target the device reported (m)
    timing: dict[str, Any] | None = None  # the last LoopTiming
    link: dict[str, Any] | None = None  # the station's last LinkStats for this robot


@dataclass
class SessionData:
    path: Path
    robots: dict[str, RobotData] = field(default_factory=lambda: defaultdict(RobotData))
    events: list[tuple[int, str, str, str, bool]] = field(default_factory=list)  # t, source, kind, detail, alarm
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    t0_ns: int | None = None
    t1_ns: int | None = None
    messages: int = 0


def read_session_data(path: Path) -> SessionData:
    """Every series the report draws, from one pass over the file in log-time order.

    Raises:
        RecordingError: If the file is missing, not a readable MCAP or damaged (the offset named).
    """
    data = SessionData(Path(path))
    try:
        with open_session_file(path) as f:
            reader = make_reader(f)
            data.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                topic = channel.topic
                if topic != MONITOR_EVENTS_TOPIC and not topic.startswith(keys.ROOT + "/") and not (
                        topic.startswith("monitor/") and topic.endswith("/link")):
                    continue  # derived channels (Foxglove's) repeat what their sources say
                data.messages += 1
                data.t0_ns = message.log_time if data.t0_ns is None else min(data.t0_ns, message.log_time)
                data.t1_ns = message.log_time if data.t1_ns is None else max(data.t1_ns, message.log_time)
                _take(data, topic, json.loads(message.data))
    except FileNotFoundError as exc:
        raise RecordingError(f"no such session file: {path}") from exc
    except RecordingError:
        raise
    except Exception as exc:  # McapError, zstd, CRC, JSON: a damaged or foreign file, never a traceback
        raise RecordingError(f"{path} is not a readable PIN session{where_damaged(exc)} ({type(exc).__name__}: "
                             f"{exc}); try pin-monitor recover") from exc
    return data


def _take(data: SessionData, topic: str, body: dict[str, Any]) -> None:
    if topic == MONITOR_EVENTS_TOPIC:
        data.events.append((body["t_ns"], "monitor", body["kind"], body["detail"] + (
            f" ({body['key']})" if body.get("key") else ""), body["kind"] in ("alarm", "gap", "reject")))
        return
    kind = topic.rsplit("/", 1)[-1]
    robot = body.get("robot_id")
    if robot is None:
        return
    r, t = data.robots[robot], body.get("t_ns", 0)
    if topic.startswith("monitor/"):  # the station's link figures (monitor/<robot>/link)
        r.link = body
        return
    if kind == "tip_pose":
        p = body["pose"]["position"]
        r.tip.append((t, p["x"], p["y"], p["z"], body["depth_m"], body.get("target_depth_m"), body["lateral_error_m"]))
    elif kind == "sim_truth":
        tip, goal = body["tip_m"], body["target_m"]
        r.truth.append((t, tip["x"], tip["y"], tip["z"], goal["x"], goal["y"], goal["z"]))
    elif kind == "heading":
        r.heading.append((t, body["deviation_rad"], body["heading_x_rad"], body["heading_y_rad"],
                          body["bevel_angle_rad"]))
    elif kind == "wrench":
        f, tq = body["force_n"], body["torque_nm"]
        r.wrench.append((t, f["x"], f["y"], f["z"], tq["x"], tq["y"], tq["z"], body.get("saturated", False)))
    elif kind == "state":
        drives = {d["name"]: d.get("effort", 0.0) for d in body.get("drives", ())}
        r.effort.append((t, drives.get("rail", 0.0), drives.get("rotation", 0.0)))
        if not r.states or r.states[-1][1] != body["state"]:
            r.states.append((t, body["state"], body.get("reason", "")))
        target = body.get("target_m")
        if target is not None:
            r.target = (target["x"], target["y"], target["z"])
        elif body.get("target_depth_m") is not None:
            r.target = (0.0, 0.0, body["target_depth_m"])
        if body.get("timing"):
            r.timing = body["timing"]
    elif kind == "controller":
        r.solve.append((t, body["compute_time_s"], body["status"]))
    elif kind == "events":
        data.events.append((t, robot, body["kind"], f"[{body['state']}] {body['detail']}", body["kind"] == "alarm"))


# --- figures --------------------------------------------------------------------------------------

def _decimate(rows: list[tuple], n: int = MAX_POINTS) -> list[tuple]:
    step = max(1, math.ceil(len(rows) / n))
    return rows[::step] if step > 1 else rows


def _svg(fig: Figure) -> str:
    buf = io.StringIO()
    fig.savefig(buf, format="svg", bbox_inches="tight")
    text = buf.getvalue()
    text = text[text.index("<svg"):]
    start, end = text.find("<metadata>"), text.find("</metadata>")
    if start >= 0 and end > start:  # its RDF block (namespaces, a date) carries nothing for the reader
        text = text[:start] + text[end + len("</metadata>"):]
    return text


def _figure(title: str, xlabel: str, ylabel: str, size: tuple[float, float] = (7.0, 3.0)) -> tuple[Figure, Any]:
    fig = Figure(figsize=size)
    ax = fig.subplots()
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    return fig, ax


def _time_series(rows: list[tuple], t0_ns: int, title: str, ylabel: str,
                 columns: tuple[tuple[int, str, float], ...], *, style: str = "-") -> str:
    """One time-series figure: each column (its index in the rows, its label, a scale) over time."""
    rows = _decimate(rows)
    ts = (np.array([row[0] for row in rows]) - t0_ns) / 1e9
    fig, ax = _figure(title, "time (s)", ylabel)
    for i, name, scale in columns:
        ax.plot(ts, np.array([row[i] for row in rows], dtype=float) * scale, style, label=name or None, lw=1,
                ms=1.5)
    if any(name for _i, name, _s in columns):
        ax.legend(fontsize=8)
    return _svg(fig)


def _figures(r: RobotData, t0_ns: int) -> dict[str, str]:
    out: dict[str, str] = {}
    target = r.target or (0.0, 0.0, 0.0)
    if r.tip:
        tip = _decimate(r.tip)
        depth = np.array([row[3] for row in tip]) * 1e3
        fig, ax = _figure("Lateral tip error over depth (device estimate)", "depth (mm)", "error (mm)")
        ax.plot(depth, (np.array([row[1] for row in tip]) - target[0]) * 1e3, label="x", lw=1)
        ax.plot(depth, (np.array([row[2] for row in tip]) - target[1]) * 1e3, label="y", lw=1)
        if r.truth:
            truth = _decimate(r.truth)
            tz = np.array([row[3] for row in truth]) * 1e3
            ax.plot(tz, (np.array([row[1] - row[4] for row in truth])) * 1e3, "--", label="x (sim truth)", lw=0.8)
            ax.plot(tz, (np.array([row[2] - row[5] for row in truth])) * 1e3, "--", label="y (sim truth)", lw=0.8)
        ax.legend(fontsize=8)
        out["lateral"] = _svg(fig)
        fig, ax = _figure("Tip path in x/y (template frame)", "x (mm)", "y (mm)", (4.5, 4.5))
        ax.plot(np.array([row[1] for row in tip]) * 1e3, np.array([row[2] for row in tip]) * 1e3, lw=1,
                label="tip (estimate)")
        ax.plot([target[0] * 1e3], [target[1] * 1e3], "o", color="#31a354", label="target")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=8)
        out["path"] = _svg(fig)
    deg = 180.0 / math.pi
    if r.heading:
        out["heading"] = _time_series(r.heading, t0_ns, "Tip heading", "angle (deg)",
                                      ((1, "deviation from the axis", deg), (2, "x-z", deg), (3, "y-z", deg)))
    if r.wrench:
        w = _decimate(r.wrench)
        ts = (np.array([row[0] for row in w]) - t0_ns) / 1e9
        fig = Figure(figsize=(7.0, 4.5))
        ax, ax2 = fig.subplots(2, 1, sharex=True)
        for i, name in ((1, "Fx"), (2, "Fy"), (3, "Fz")):
            ax.plot(ts, [row[i] for row in w], label=name, lw=1)
        for i, name in ((4, "Tx"), (5, "Ty"), (6, "Tz")):
            ax2.plot(ts, np.array([row[i] for row in w]) * 1e3, label=name, lw=1)
        ax.set_title("Forces and torques at the needle base (F/T sensor)", fontsize=10)
        ax.set_ylabel("force (N)")
        ax2.set_ylabel("torque (N mm)")
        ax2.set_xlabel("time (s)")
        for a in (ax, ax2):
            a.grid(True, alpha=0.3)
            a.legend(fontsize=8)
        out["wrench"] = _svg(fig)
    if r.effort:
        out["effort"] = _time_series(r.effort, t0_ns, "Drives' effort", "F_u (N) / M_u (N mm)",
                                     ((1, "rail F_u (N)", 1.0), (2, "rotation M_u (N mm)", 1e3)))
    if r.solve:
        out["solve"] = _time_series(r.solve, t0_ns, "Controller compute time per period", "compute (ms)",
                                    ((1, "", 1e3),), style=".")
    if r.states:
        end = max(r.states[-1][0], r.tip[-1][0] if r.tip else r.states[-1][0]) + 1
        fig = Figure(figsize=(7.0, 1.3))
        ax = fig.subplots()
        for i, (t, state, _reason) in enumerate(r.states):
            t_next = r.states[i + 1][0] if i + 1 < len(r.states) else end
            ax.broken_barh([((t - t0_ns) / 1e9, (t_next - t) / 1e9)], (0, 1), color=_STATE_COLOURS.get(state, "#888"))
            ax.text((t - t0_ns) / 1e9, 1.1, state, fontsize=7, rotation=20)
        ax.set_yticks([])
        ax.set_xlabel("time (s)")
        ax.set_title("State timeline", fontsize=10, pad=18)
        out["states"] = _svg(fig)
    return out


# --- figures of merit ----------------------------------------------------------------------------

def robot_figures(r: RobotData, tolerance_mm: float) -> dict[str, Any]:
    """The numbers the report states for one robot (mm, ms, N), computed from every sample."""
    out: dict[str, Any] = {"final_state": r.states[-1][1] if r.states else "-"}
    target = r.target
    at_target = [row for row in r.tip if row[5] is not None]
    if at_target and target is not None:
        last = at_target[-1]
        dx, dy = (last[1] - target[0]) * 1e3, (last[2] - target[1]) * 1e3
        out.update(final_lateral_mm=math.hypot(dx, dy), final_x_mm=dx, final_y_mm=dy,
                   final_depth_error_mm=(last[3] - target[2]) * 1e3)
        out["within_tolerance"] = out["final_lateral_mm"] <= tolerance_mm
    if r.tip:
        out["max_lateral_mm"] = max(row[6] for row in r.tip) * 1e3
    if r.truth:
        t = r.truth[-1]
        out["true_final_lateral_mm"] = math.hypot(t[1] - t[4], t[2] - t[5]) * 1e3
        out["true_within_tolerance"] = out["true_final_lateral_mm"] <= tolerance_mm
    if r.wrench:
        out["peak_force_n"] = max(math.sqrt(row[1] ** 2 + row[2] ** 2 + row[3] ** 2) for row in r.wrench)
        out["peak_torque_nmm"] = max(math.sqrt(row[4] ** 2 + row[5] ** 2 + row[6] ** 2) for row in r.wrench) * 1e3
        out["saturated_samples"] = sum(1 for row in r.wrench if row[7])
    solves = [row[1] * 1e3 for row in r.solve if row[2] == "ok"]
    if solves:
        out.update(solve_p50_ms=percentile(solves, 0.5), solve_p99_ms=percentile(solves, 0.99),
                   solve_max_ms=max(solves), solve_count=len(solves))
    if r.effort:
        out["peak_rail_force_n"] = max(abs(row[1]) for row in r.effort)
        out["peak_rotation_torque_nmm"] = max(abs(row[2]) for row in r.effort) * 1e3
    return out


# --- HTML ------------------------------------------------------------------------------------------

_CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: .6em 0; font-size: .9em; }
td, th { border: 1px solid #ddd; padding: .25em .6em; text-align: left; vertical-align: top; }
th { background: #f4f4f4; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
.pass { color: #1a7f37; font-weight: bold; } .fail { color: #c62828; font-weight: bold; }
tr.alarm td { background: #fdecea; } .figs { display: flex; flex-wrap: wrap; gap: 1em; }
.figs svg { max-width: 100%; height: auto; } pre { white-space: pre-wrap; font-size: .8em; }
.note { color: #666; font-size: .85em; }
"""


def _e(value: object) -> str:
    return html.escape(str(value))


def _num(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _utc(t_ns: int) -> str:
    return datetime.fromtimestamp(t_ns / 1e9, UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]


def _cell(robot: str, key: str, value: str, cls: str = "num") -> str:
    return f'<td class="{cls}" id="{_e(key)}-{_e(robot)}">{value}</td>'


def _robot_section(robot: str, r: RobotData, figs: dict[str, Any], tolerance_mm: float, t0_ns: int) -> str:
    verdict = figs.get("within_tolerance")
    verdict_html = ('<span class="pass">within tolerance</span>' if verdict else
                    '<span class="fail">OUTSIDE tolerance</span>' if verdict is False else "no insert recorded")
    rows = [
        ("final state", _cell(robot, "final-state", _e(figs["final_state"]), "")),
        ("states visited", _cell(robot, "states-visited", _e(" > ".join(s for _t, s, _r in r.states)), "")),
        ("outcome (device estimate)",
         f'<td id="outcome-{_e(robot)}">{verdict_html} (tolerance {tolerance_mm:g} mm)</td>'),
        ("final lateral tip error, device estimate (mm)",
         _cell(robot, "final-lateral-mm", _num(figs.get("final_lateral_mm")))),
        ("final tip error x / y (mm)", _cell(robot, "final-xy-mm", f"{_num(figs.get('final_x_mm'))} / "
                                                                f"{_num(figs.get('final_y_mm'))}")),
        ("final depth error (mm)", _cell(robot, "final-depth-error-mm", _num(figs.get("final_depth_error_mm")))),
    ]
    if "true_final_lateral_mm" in figs:
        ok = figs["true_within_tolerance"]
        rows.append(("final lateral tip error, sim truth (mm)",
                     _cell(robot, "true-final-lateral-mm", _num(figs["true_final_lateral_mm"]))))
        rows.append(("outcome (sim truth)",
                     f'<td id="true-outcome-{_e(robot)}"><span class="{"pass" if ok else "fail"}">'
                     f'{"within" if ok else "OUTSIDE"} tolerance</span></td>'))
    rows += [
        ("largest lateral error on the way (mm)", _cell(robot, "max-lateral-mm", _num(figs.get("max_lateral_mm")))),
        ("peak force at the needle base (N)", _cell(robot, "peak-force-n", _num(figs.get("peak_force_n")))),
        ("peak torque at the needle base (N mm)",
         _cell(robot, "peak-torque-nmm", _num(figs.get("peak_torque_nmm")))),
        ("F/T samples saturated", _cell(robot, "saturated-samples", _e(figs.get("saturated_samples", "-")))),
        ("peak drive effort: rail F_u (N) / rotation M_u (N mm)",
         _cell(robot, "peak-effort", f"{_num(figs.get('peak_rail_force_n'))} / "
                                     f"{_num(figs.get('peak_rotation_torque_nmm'))}")),
        ("controller compute per period p50 / p99 / max (ms; the MPC solves every few periods)",
         _cell(robot, "solve-ms", f'<span id="solve-p50-ms-{_e(robot)}">{_num(figs.get("solve_p50_ms"))}</span> / '
                                  f'<span id="solve-p99-ms-{_e(robot)}">{_num(figs.get("solve_p99_ms"))}</span> / '
                                  f'{_num(figs.get("solve_max_ms"))} over {figs.get("solve_count", 0)} periods')),
    ]
    if r.link is not None:
        k = r.link
        link = (f'{_num(k.get("latency_p50_ms"), 2)} / {_num(k.get("latency_p99_ms"), 2)}, '
                f'{_num(k.get("clock_offset_ms"), 2)} ± {_num(k.get("clock_uncertainty_ms"), 2)}, {k.get("gaps", "-")}')
        rows.append(("link to the station: latency p50 / p99 (ms), clock offset ± bound (ms), missing",
                     _cell(robot, "link", link)))
    table = "".join(f"<tr><th>{_e(k)}</th>{v}</tr>" for k, v in rows)
    pictures = _figures(r, t0_ns)
    order = ("lateral", "path", "heading", "wrench", "effort", "solve", "states")
    fig_html = "".join(f'<figure id="fig-{k}-{_e(robot)}">{pictures[k]}</figure>' for k in order if k in pictures)
    states = "".join(f"<tr><td>{(t - t0_ns) / 1e9:.3f}</td><td>{_e(s)}</td><td>{_e(reason)}</td></tr>"
                     for t, s, reason in r.states)
    timing = ""
    if r.timing:
        timing = ("<h3>Control loop phases (the device's last p99s, s)</h3><table>" + "".join(
            f"<tr><th>{_e(k)}</th><td class='num'>{v:.6f}</td></tr>" if isinstance(v, float) else
            f"<tr><th>{_e(k)}</th><td class='num'>{_e(v)}</td></tr>" for k, v in r.timing.items()) + "</table>")
    return (f'<section id="robot-{_e(robot)}"><h2>Robot {_e(robot)}</h2><table>{table}</table>'
            f'<div class="figs">{fig_html}</div>'
            f'<h3>State transitions</h3><table id="states-{_e(robot)}"><tr><th>t (s)</th><th>state</th>'
            f'<th>reason</th></tr>{states}</table>{timing}</section>')


def render_report(data: SessionData, *, tolerance_mm: float = DEFAULT_TOLERANCE_MM) -> str:
    """The whole report as one HTML string."""
    t0 = data.t0_ns or 0
    duration_s = ((data.t1_ns or t0) - t0) / 1e9
    session = data.metadata.get("session", {})
    sections = "".join(_robot_section(robot, r, robot_figures(r, tolerance_mm), tolerance_mm, t0)
                       for robot, r in sorted(data.robots.items()))
    events = sorted(data.events)
    alarms = sum(1 for ev in events if ev[4])
    ev_rows = "".join(
        f'<tr class="{"alarm" if alarm else ""}"><td>{(t - t0) / 1e9:.3f}</td><td>{_e(_utc(t))}</td>'
        f"<td>{_e(src)}</td><td>{_e(kind)}</td><td>{_e(detail)}</td></tr>" for t, src, kind, detail, alarm in events)
    meta_rows = ""
    for name in sorted(data.metadata):
        items = data.metadata[name]
        body = "".join(f"<tr><th>{_e(k)}</th><td><pre>{_e(_pretty(v))}</pre></td></tr>"
                       for k, v in sorted(items.items()))
        meta_rows += f"<details><summary>{_e(name)}</summary><table>{body}</table></details>"
    title = f"PIN session {data.path.name}"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>
<meta name="viewport" content="width=device-width, initial-scale=1"><style>{_CSS}</style></head>
<body><h1>{_e(title)}</h1>
<p>Started <span id="started">{_e(session.get("started_utc", "-"))}</span>,
<span id="duration-s">{duration_s:.2f}</span> s, <span id="messages">{data.messages}</span> messages,
robots <span id="robots">{_e(", ".join(sorted(data.robots)) or "-")}</span>,
station {_e(session.get("monitor_id", "-"))}. Note: {_e(session.get("note", "") or "-")}</p>
<p class="note">File: {_e(data.path)}. Errors are against the target the device reported; the sim truth,
where present, is the plant's own state, which the device never saw.</p>
{sections}
<h2>Events and alarms</h2><p><span id="events-count">{len(events)}</span> events,
<span id="alarms-count">{alarms}</span> alarms (alarms, gaps and rejected payloads highlighted).</p>
<table id="events"><tr><th>t (s)</th><th>UTC</th><th>source</th><th>kind</th><th>detail</th></tr>{ev_rows}</table>
<h2>Metadata</h2>{meta_rows}
</body></html>
"""


def _pretty(value: str) -> str:
    try:
        return json.dumps(json.loads(value), indent=1, sort_keys=True)
    except (ValueError, TypeError):
        return value


def write_report(source: Path, out: Path | None = None, *, tolerance_mm: float = DEFAULT_TOLERANCE_MM) -> Path:
    """Write the report of ``source`` to ``out`` (default: beside it, ``.html``); returns the path.

    Raises:
        RecordingError: If the session cannot be read, or the report cannot be written.
    """
    target = out or source.with_suffix(".html")
    text = render_report(read_session_data(source), tolerance_mm=tolerance_mm)
    try:
        target.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise RecordingError(f"cannot write {target}: {exc.strerror or exc}") from exc
    return target


def write_index(directory: Path, out: Path | None = None, *, tolerance_mm: float = DEFAULT_TOLERANCE_MM) -> Path:
    """A report for every session under ``directory`` and one table linking them (``index.html``).

    A session that cannot be read is listed with why, and links to nothing.
    """
    index = out or directory / "index.html"
    rows = []
    for row in list_sessions(directory):
        link = ""
        detail = row.detail
        try:
            report = write_report(row.path, tolerance_mm=tolerance_mm)
            rel = report.relative_to(index.parent) if report.is_relative_to(index.parent) else report
            link = f'<a href="{_e(rel)}">report</a>'
        except RecordingError as exc:
            detail = str(exc)
        errs = [math.hypot(e[0], e[1]) for e in row.final_tip_error_mm.values() if len(e) >= 2]
        rows.append(
            f"<tr><td>{_e(row.path.relative_to(directory))}</td><td>{_e(row.robots)}</td>"
            f"<td>{_e(row.started_utc[:19])}</td><td class='num'>{_num(row.duration_s, 1)}</td>"
            f"<td>{_e(', '.join(f'{k}: {v}' for k, v in sorted(row.final_state.items())) or '-')}</td>"
            f"<td class='num'>{_num(max(errs) if errs else None)}</td><td class='num'>{_e(row.alarms)}</td>"
            f"<td class='num'>{_e(row.gaps)}</td><td>{_e(row.status)} {_e(detail)}</td><td>{link}</td></tr>")
    text = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>PIN sessions in {_e(directory)}</title><style>{_CSS}</style></head>
<body><h1>PIN sessions in {_e(directory)}</h1><p><span id="session-count">{len(rows)}</span> session file(s);
tip error is the device's estimate at the end, tolerance {tolerance_mm:g} mm.</p>
<table id="sessions"><tr><th>file</th><th>robots</th><th>start (UTC)</th><th>s</th><th>final state</th>
<th>tip error (mm)</th><th>alarms</th><th>gaps</th><th>status</th><th></th></tr>{"".join(rows)}</table></body></html>
"""
    try:
        index.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise RecordingError(f"cannot write {index}: {exc.strerror or exc}") from exc
    return index
