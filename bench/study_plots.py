"""The study's figures, like the paper's Figs 4-7, from representative runs (seed 0) and the records.

- ``fig4_deflection.png``: tip deflection over depth (a) with and (b) without rotation (MPC, M_u = 0)
- ``fig5_heading.png``: tip heading over depth (MPC and PID)
- ``fig6_wrench.png``: the forces and torques at the needle base over depth (world axes), MPC
- ``fig7_mpc_vs_pid.png``: (a) lateral error over depth, (b) the response to a 0.5 mm step of the
  target at half depth
- ``fig8_swing.png``: why the tip swings in flight: the true tip (x), the device's estimate of it,
  and the bevel's direction (cos phi, scaled by the elastic share of the deflection it loads the tip
  with while cutting), over depth, MPC and PID
- ``accuracy_by_depth.png``: (a) the error at rest, (b) the cut path's max deviation over the second
  half, per controller and depth: the mean over the runs that succeeded, its bootstrap 95 % CI
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display on a bench machine
import matplotlib.pyplot as plt  # noqa: E402

from bench.lockstep import Run, run_once  # noqa: E402
from device.config import DeviceConfig  # noqa: E402
from sim.scenario import Scenario  # noqa: E402

STEP_M = 5e-4
#: the tip's elastic deflection per newton of bevel force while cutting at 100 mm (bench.calibration:
#: 2.75 mm cutting against 2.48 mm at rest at 0.1 N)
ELASTIC_SHARE_MM_PER_N = 2.7
_TRACE_EVERY = 10


def _lateral(run: Run) -> list[float]:
    t = run.trace
    return [math.hypot(x - rx, y - ry) for x, y, rx, ry in zip(t["x_mm"], t["y_mm"], t["ref_x_mm"], t["ref_y_mm"],
                                                               strict=True)]


def plot_study(scenario: Scenario, records: list[dict[str, object]], config: DeviceConfig, out: Path, *,
               depth_m: float, controllers: list[str], seed: int = 0) -> list[Path]:
    """Write the figures into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    runs = {c: run_once(scenario, c, depth_m, seed, config, trace_every=_TRACE_EVERY)
            for c in ("mpc", "mpc-no-rotation", "pid") if c in controllers}
    written: list[Path] = []
    title = f"scenario {scenario.name}, seed {seed}, target {depth_m * 1e3:.0f} mm"

    def save(fig: plt.Figure, name: str) -> None:
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    if "mpc" in runs and "mpc-no-rotation" in runs:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
        for ax, name, label in ((axes[0], "mpc", "(a) with rotation (MPC)"),
                                (axes[1], "mpc-no-rotation", "(b) without rotation (M_u = 0)")):
            t = runs[name].trace
            ax.plot(t["depth_mm"], t["x_mm"], label="x")
            ax.plot(t["depth_mm"], t["y_mm"], label="y")
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set(title=label, xlabel="depth (mm)", ylabel="tip deflection (mm)")
            ax.legend()
        fig.suptitle(f"Fig. 4: needle deflection, {title}")
        save(fig, "fig4_deflection.png")
    if runs:
        fig, ax = plt.subplots(figsize=(7, 4))
        for name, run in runs.items():
            t = run.trace
            ax.plot(t["depth_mm"], [math.hypot(a, b) for a, b in zip(t["heading_x_deg"], t["heading_y_deg"],
                                                                      strict=True)], label=name)
        ax.set(title=f"Fig. 5: heading angle, {title}", xlabel="depth (mm)", ylabel="tip heading off the axis (deg)")
        ax.legend()
        save(fig, "fig5_heading.png")
    if "mpc" in runs:
        t = runs["mpc"].trace
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for key, label in (("fx_n", "x"), ("fy_n", "y"), ("fz_n", "z")):
            axes[0].plot(t["depth_mm"], t[key], label=label)
        for key, label in (("mx_nmm", "x"), ("my_nmm", "y"), ("mz_nmm", "z")):
            axes[1].plot(t["depth_mm"], t[key], label=label)
        axes[0].set(title="(a) forces at the needle base", xlabel="depth (mm)", ylabel="N")
        axes[1].set(title="(b) torques at the needle base", xlabel="depth (mm)", ylabel="N mm")
        for ax in axes:
            ax.legend()
        fig.suptitle(f"Fig. 6: recomputed insertion forces and torques (MPC), {title}")
        save(fig, "fig6_wrench.png")
    if "mpc" in runs and "pid" in runs:
        steps = {c: run_once(scenario, c, depth_m, seed, config, trace_every=_TRACE_EVERY, target_step_m=STEP_M)
                 for c in ("mpc", "pid")}
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for name in ("mpc", "pid"):
            axes[0].plot(runs[name].trace["depth_mm"], _lateral(runs[name]), label=name)
            t = steps[name].trace
            axes[1].plot(t["depth_mm"], t["x_mm"], label=name)
        t = steps["mpc"].trace
        axes[1].plot(t["depth_mm"], t["ref_x_mm"], "k--", lw=1, label="target")
        axes[0].set(title="(a) lateral tip error", xlabel="depth (mm)", ylabel="mm")
        axes[1].set(title=f"(b) step of the target by {STEP_M * 1e3:.1f} mm at half depth", xlabel="depth (mm)",
                    ylabel="tip x (mm)")
        for ax in axes:
            ax.legend()
        fig.suptitle(f"Fig. 7: MPC and PID, {title}")
        save(fig, "fig7_mpc_vs_pid.png")
    swing = [c for c in ("mpc", "pid") if c in runs]
    if swing:
        fig, axes = plt.subplots(len(swing), 1, figsize=(11, 3.2 * len(swing)), sharex=True, squeeze=False)
        share_mm = ELASTIC_SHARE_MM_PER_N * scenario.tip.bevel_force_n
        for ax, name in zip(axes[:, 0], swing, strict=True):
            t = runs[name].trace
            ax.plot(t["depth_mm"], t["x_mm"], label="true tip x")
            ax.plot(t["depth_mm"], t["est_x_mm"], lw=0.8, label="estimated tip x")
            ax.plot(t["depth_mm"], [share_mm * math.cos(p) for p in t["phi_rad"]], lw=0.8, color="grey",
                    label=f"bevel direction x {share_mm:.2f} mm (elastic share)")
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set(title=f"{name}: {runs[name].revolutions:.1f} revolutions", ylabel="mm")
            ax.legend(fontsize=8, loc="upper right")
        axes[-1, 0].set(xlabel="depth (mm)")
        fig.suptitle(f"Fig. 8: the swing in flight, {title}")
        save(fig, "fig8_swing.png")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, key, ci_key, label in ((axes[0], "mean_abs_lateral_mm", "mean_abs_lateral_ci95_mm", "(a) error at rest"),
                                   (axes[1], "cut_path_max_lateral_mm", "cut_path_max_ci95_mm",
                                    "(b) cut path, max deviation over the second half")):
        for name in controllers:
            rows = [r for r in records if r["controller"] == name and key in r]
            means = [float(r[key]) for r in rows]  # type: ignore[arg-type]
            lo = [m - float(r[ci_key][0]) for m, r in zip(means, rows, strict=True)]  # type: ignore[index]
            hi = [float(r[ci_key][1]) - m for m, r in zip(means, rows, strict=True)]  # type: ignore[index]
            ax.errorbar([float(r["depth_mm"]) for r in rows], means, yerr=[lo, hi], marker="o", capsize=3,  # type: ignore[arg-type]
                        label=name)
        ax.set_yscale("log")
        ax.set(title=label, xlabel="target depth (mm)", ylabel="mm (mean, 95 % CI)")
        ax.legend(fontsize=8)
    fig.suptitle(f"Accuracy by depth, scenario {scenario.name} (runs that succeeded)")
    save(fig, "accuracy_by_depth.png")
    return written
