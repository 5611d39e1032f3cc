"""The package contract: protocol imports none of the others, device/monitor/sim are independent."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "device", "monitor", "sim")


def _imports(package: str) -> set[str]:
    """Top-level names imported anywhere in a package (absolute imports)."""
    names: set[str] = set()
    for path in (ROOT / package).rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names


def test_import_linter_contracts_are_kept() -> None:
    run = "import sys; from importlinter.cli import lint_imports_command; sys.exit(lint_imports_command())"
    result = subprocess.run([sys.executable, "-c", run, "--config", str(ROOT / "pyproject.toml")],
                            cwd=ROOT, capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 kept, 0 broken" in result.stdout


def test_protocol_depends_only_on_stdlib_and_pydantic() -> None:
    third_party = _imports("protocol") - set(sys.stdlib_module_names) - {"protocol", "__future__"}
    assert third_party == {"pydantic"}


@pytest.mark.parametrize("package", ["device", "monitor", "sim"])
def test_runtime_packages_never_import_each_other(package: str) -> None:
    others = set(PACKAGES) - {package, "protocol"}
    assert _imports(package) & others == set()
    assert {"tests", "bench"} & _imports(package) == set()


def test_the_device_never_refers_to_the_sims_truth() -> None:
    """The plant's truth (``pin/<robot>/sim_truth``) is for recording and tests: no name of it in the device."""
    names = {"SIM_TRUTH", "SimTruth", "sim_truth", "truth_message"}
    found = []
    for path in (ROOT / "device").rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            text = (node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute)
                    else node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None)
            if text is not None and any(n in text for n in names):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {text}")
    assert found == []


def test_a_running_device_subscribes_to_imaging_but_not_to_the_truth(procs, router, tmp_path: Path) -> None:  # noqa: ANN001
    """Across real processes: a publisher on the truth key has no subscriber while only the device listens;
    one on the imaging key has (the same check, so it can fail)."""
    import time

    from bench.stack import start_stack
    from protocol import keys

    session, endpoint = router
    start_stack(procs, session, endpoint, tmp_path / "s", monitor=False, sim_args=("--truth-rate-hz", "20"))
    truth = session.declare_publisher(keys.topic_key("r1", keys.Topic.SIM_TRUTH))
    imaging = session.declare_publisher(keys.topic_key("r1", keys.Topic.IMAGING))
    truth_seen: list[bytes] = []
    listener = session.declare_subscriber(keys.topic_key("r1", keys.Topic.SIM_TRUTH),
                                          lambda s: truth_seen.append(s.payload.to_bytes()))
    deadline = time.monotonic() + 10
    while not (imaging.matching_status.matching and truth_seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert imaging.matching_status.matching  # the device's imaging subscriber
    listener.undeclare()
    time.sleep(0.5)  # our own listener's undeclaration settles
    assert truth_seen, "the sim published no truth"
    from protocol.codec import decode
    from protocol.messages import SimTruth

    first = decode(SimTruth, truth_seen[0])
    assert first.robot_id == "r1" and first.tip_m.z == pytest.approx(0.0, abs=1e-3)  # at the skin, not inserting
    assert not truth.matching_status.matching  # and nobody else (the device) listens to the truth
