"""Scenario files and recorded-force replay."""

from __future__ import annotations

import json
import math
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from device.config import DeviceConfig
from sim.errors import ScenarioError
from sim.needle import NeedleTissue
from sim.replay import forces_from_session
from sim.scenario import SHIPPED, load_scenario
from tests.conftest import command

STUDY_FIELDS = ("tissue.stiffness_n_per_mm2", "tissue.damping_n_s_per_mm2", "tissue.relaxation_s", "tissue.layers",
                "tissue.inclusions", "needle.modes", "tip.bevel_force_n", "friction.n_per_mm", "target.depth_mm",
                "target.motion_mm", "noise.ft_sigma_n", "noise.imaging_sigma_mm", "noise.seed", "imaging.rate_hz",
                "imaging.latency_ms", "template.offset_mm")


def test_every_field_a_study_varies_exists_with_a_default() -> None:
    sc = load_scenario(None)
    for dotted in STUDY_FIELDS:
        section, field = dotted.split(".")
        assert hasattr(getattr(sc, section), field), dotted


def test_shipped_scenarios_load_and_differ_as_physics_md_says() -> None:
    paper, realistic, stress, dense = (load_scenario(n) for n in SHIPPED)
    assert paper.noise.imaging_sigma_mm == 0.02 and paper.imaging.latency_ms == 0 and paper.noise.ft_sigma_n == 0
    assert (realistic.imaging.rate_hz, realistic.imaging.latency_ms) == (20, 50)
    assert stress.target.motion_mm == 2.0 and stress.tissue.inclusions
    assert all(s.randomize.enabled for s in (paper, realistic, stress, dense))
    # the dense gland: shaft friction at the top of physics.md's range, and a share that grows with the speed
    assert dense.friction.n_per_mm == 0.03 and dense.friction.viscous_n_s_per_mm2 > 0
    assert all(s.friction.viscous_n_s_per_mm2 == 0 for s in (paper, realistic, stress))


@pytest.mark.parametrize("name", ["realistic", "stress", "dense"])
def test_the_realistic_worlds_differ_from_the_devices_calibration(name: str) -> None:
    """The amounts realistic.toml documents: every one the device could have wrong, it has wrong."""
    world, device = load_scenario(name), DeviceConfig()
    assert world.noise.imaging_sigma_mm * 1e-3 == pytest.approx(1.17 * device.estimator.imaging_sigma_m, rel=0.01)
    assert world.imaging.latency_jitter_ms == 20 and world.noise.imaging_outlier_rate == 0.01
    walk_per_sqrt_min = device.estimator.ft_bias_walk_n_per_sqrt_s * math.sqrt(60.0)
    assert world.noise.ft_drift_n == pytest.approx(1.45 * walk_per_sqrt_min, rel=0.02)
    assert world.tip.cutting_speed_mm_s * 1e-3 == pytest.approx(1.6 * device.needle.cutting_speed_m_s)
    assert world.tip.bevel_force_n == pytest.approx(1.13 * device.needle.bevel_force_n, rel=0.01)
    assert world.tissue.stiffness_n_per_mm2 * 1e6 == pytest.approx(0.87 * device.needle.tissue_stiffness_n_per_m2,
                                                                   rel=0.01)
    assert world.tissue.relaxation_s == 0.75 * device.needle.tissue_relaxation_s


def test_the_default_world_is_the_devices_calibration() -> None:
    """The sim's nominal tissue is what the device is calibrated to (both calibrated to physics.md)."""
    world, device = load_scenario(None), DeviceConfig()
    assert world.tissue.stiffness_n_per_mm2 * 1e6 == device.needle.tissue_stiffness_n_per_m2
    assert world.tissue.relaxation_s == device.needle.tissue_relaxation_s
    assert world.tip.cutting_speed_mm_s * 1e-3 == device.needle.cutting_speed_m_s


def test_a_scenario_names_only_what_it_changes(tmp_path: Path) -> None:
    f = tmp_path / "soft.toml"
    f.write_text('[tissue]\nstiffness_n_per_mm2 = 0.003\nlayers = [{ depth_mm = 0, stiffness_factor = 1.0 }]\n')
    sc = load_scenario(f)
    assert sc.tissue.stiffness_n_per_mm2 == 0.003 and sc.needle.modes == 6 and sc.name == "soft"


@pytest.mark.parametrize(("text", "field"), [
    ("[tissue]\nstifness_n_per_mm2 = 0.01\n", "tissue.stifness_n_per_mm2"),
    ("[needle]\nmodes = 0\n", "needle.modes"),
    ("[imaging]\nrate_hz = -5\n", "imaging.rate_hz"),
    ("[tissue]\ninclusions = [{ depth_mm = 40, length_mm = 5 }]\n", "tissue.inclusions.0.stiffness_factor"),
])
def test_bad_fields_fail_with_the_field_named(tmp_path: Path, text: str, field: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        load_scenario(f)
    r = subprocess.run([*command("pin-sim"), "hardware", "--scenario", str(f), "--connect", "tcp/127.0.0.1:1"],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2 and field in r.stderr


def test_unknown_shipped_name_says_which_exist() -> None:
    with pytest.raises(ScenarioError, match="paper, realistic, stress"):
        load_scenario("papr")


def _session(path: Path, depths: np.ndarray, f_w: np.ndarray, m_w: np.ndarray) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        state = w.register_channel("pin/r1/state", "json", sid)
        wrench = w.register_channel("pin/r1/wrench", "json", sid)
        t = time.time_ns()
        for i, (d, fw, mw) in enumerate(zip(depths, f_w, m_w, strict=True)):
            w.add_message(state, log_time=t + 2 * i, publish_time=t, data=json.dumps({"depth_m": float(d)}).encode())
            body = {"force_n": {"x": 0, "y": 0, "z": -float(fw)}, "torque_nm": {"x": 0, "y": 0, "z": -float(mw)}}
            w.add_message(wrench, log_time=t + 2 * i + 1, publish_time=t, data=json.dumps(body).encode())
        w.finish()


def test_recorded_forces_drive_the_axial_load(tmp_path: Path) -> None:
    depths = np.linspace(0.0005, 0.08, 200)
    f_w = 0.5 + 40.0 * depths  # a recorded profile unlike the model's (0.6 N + 20 N/m)
    m_w = 1e-4 + 0.02 * depths
    _session(tmp_path / "s.mcap", depths, f_w, m_w)
    table = forces_from_session(tmp_path / "s.mcap")
    assert table[0][0] == pytest.approx(0.0005) and len(table[0]) == 200
    plant = NeedleTissue(load_scenario(None), forces_by_depth=table)
    kp = plant.m_rail * 300
    integ = 0.0
    while plant.st.s < 0.05:
        err = 0.01 - plant.st.v
        integ += err * plant.dt
        plant.step(force_u_n=max(-20, min(20, kp * err + 9000 * integ)), torque_u_nm=0.0)
    assert plant.outputs.axial_resistance_n == pytest.approx(0.5 + 40.0 * plant.st.s, rel=0.02)


def test_forces_from_a_file_without_an_insertion_is_refused(tmp_path: Path) -> None:
    _session(tmp_path / "empty.mcap", np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ScenarioError, match="no insertion"):
        forces_from_session(tmp_path / "empty.mcap")
    with pytest.raises(ScenarioError, match="cannot read"):
        forces_from_session(tmp_path / "missing.mcap")


def test_a_creeping_registration_grows_in_proportion_to_the_depth_and_a_slip_comes_at_once() -> None:
    creep = load_scenario("realistic", {"imaging.slip_mm": 1.0, "imaging.slip_at_depth_mm": 30.0,
                                        "imaging.slip_over_mm": 20.0}).imaging
    assert [creep.slip_at_m(d * 1e-3) * 1e3 for d in (0.0, 29.9, 30.0, 40.0, 45.0, 50.0, 90.0)] == \
        pytest.approx([0.0, 0.0, 0.0, 0.5, 0.75, 1.0, 1.0])
    step = load_scenario("realistic", {"imaging.slip_mm": -2.0, "imaging.slip_at_depth_mm": 20.0}).imaging
    assert [step.slip_at_m(d * 1e-3) * 1e3 for d in (19.9, 20.0, 60.0)] == pytest.approx([0.0, -2.0, -2.0])
    assert load_scenario("realistic").imaging.slip_at_m(0.05) == 0.0  # shipped worlds: the tracker stays put
