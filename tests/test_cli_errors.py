"""Bad configuration and unreachable hardware fail at start, with the field or the node named."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.stack import Procs
from sim.canhub import CanHub
from tests.conftest import command, free_port


def _run(argv: list[str], timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL, check=False)


def test_device_config_with_an_unknown_field_names_it(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[loop]\nperiod_s = 0.002\n[can]\nbaudrate = 500000\n')
    r = _run([*command("pin-device"), "--config", str(cfg), "--connect", "tcp/127.0.0.1:1"])
    assert r.returncode == 2
    assert "can.baudrate" in r.stderr and "Extra inputs are not permitted" in r.stderr


def test_device_config_out_of_range_names_the_field(tmp_path: Path) -> None:
    r = _run([*command("pin-device"), "--period-ms", "500", "--connect", "tcp/127.0.0.1:1"])
    assert r.returncode == 2 and "loop.period_s" in r.stderr
    cfg = tmp_path / "broken.toml"
    cfg.write_text("robot_id = [")
    r = _run([*command("pin-device"), "--config", str(cfg), "--connect", "tcp/127.0.0.1:1"])
    assert r.returncode == 2 and "not valid TOML" in r.stderr
    cfg.write_text("[can]\ndrive_master_timeout_s = 0.15\n")  # the drives would stop between two heartbeats
    r = _run([*command("pin-device"), "--config", str(cfg), "--connect", "tcp/127.0.0.1:1"])
    assert r.returncode == 2 and "can.drive_master_timeout_s (0.15 s) must be at least twice" in r.stderr, r.stderr
    robot = Path(__file__).resolve().parents[1] / "device" / "configs" / "robot.toml"
    r = _run([*command("pin-device"), "--config", str(robot), "--period-ms", "1", "--connect", "tcp/127.0.0.1:1"])
    assert r.returncode == 2 and "loop.period_s 1 ms at can.bitrate 1000000 bit/s" in r.stderr, r.stderr


def test_a_client_without_an_endpoint_is_refused() -> None:
    for argv in ([*command("pin-device")], [*command("pin-monitor"), "abort", "--robot", "r1"],
                 [*command("pin-sim"), "hardware"]):
        r = _run(argv)
        assert r.returncode == 2, argv
        assert "--connect" in r.stderr


def test_a_negative_wait_for_readiness_is_refused_before_anything_is_sent() -> None:
    r = _run([*command("pin-monitor"), "command", "arm", "--robot", "r1", "--wait-ready-s", "-1",
              "--connect", "tcp/127.0.0.1:1"])
    assert r.returncode == 2 and "--wait-ready-s must be 0 or more" in r.stderr, r.stderr


def test_device_names_the_silent_nodes_and_exits(tmp_path: Path) -> None:
    cfg = tmp_path / "fast.toml"
    cfg.write_text("[can]\nnode_start_timeout_s = 0.5\n")
    with CanHub(port=0) as hub:  # a bus with nobody on it
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        r = _run([*command("pin-device"), "--config", str(cfg), "--can-port", str(hub.port), "--listen", endpoint])
    assert r.returncode == 3
    for node in ("rail drive", "rotation drive", "F/T sensor"):
        assert node in r.stderr


def test_info_on_a_file_that_is_not_a_session(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    r = _run([*command("pin-monitor"), "info", str(junk)])
    assert r.returncode == 3 and "not a readable PIN session" in r.stderr
    r = _run([*command("pin-monitor"), "info", str(tmp_path / "missing.mcap")])
    assert r.returncode == 3 and "no such session file" in r.stderr


def test_a_process_that_exits_before_it_is_ready_fails_the_wait_at_once(tmp_path: Path) -> None:
    """A bench's or test's stack names the process that could not start and shows its log, instead of
    timing out on what it never did."""
    procs = Procs(tmp_path)
    procs.start("broken", [sys.executable, "-c", "import sys; print('no such module: monitor'); sys.exit(3)"])
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"broken exited with 3 before the router: .*no such module: monitor"):
        procs.ready("broken", lambda: False, 30, "the router")
    assert time.monotonic() - t0 < 10
