"""The CAN side of the ehs-rt command: check-config on the DBC, sim-node, run on socketcan."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys

import pytest

from ehs_rt.apps.cli import main
from ehs_rt.config import DEFAULT_CONFIG_DIR


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ehs_rt.apps.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def _kernel_has_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (OSError, AttributeError):
        return False


def test_check_config_loads_the_dbc(tmp_path, capsys):
    cfg = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, cfg)
    dbc = cfg / "ehs.dbc"
    dbc.write_text(dbc.read_text().replace(" SG_ Force : ", " SG_ Forc : "))
    assert main(["check-config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert f"{dbc}: message LOADCELL_FORCE has no signal Force (has: Forc, Counter)" in err


def test_check_config_names_a_missing_dbc(tmp_path, capsys):
    cfg = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, cfg)
    (cfg / "ehs.dbc").unlink()
    assert main(["check-config", str(cfg)]) == 2
    assert "hardware.yaml: dbc_file: expected a DBC file" in capsys.readouterr().err


def test_sim_node_runs_and_stops_by_itself():
    proc = _cli("sim-node", "--interface", "virtual", "--channel", "cli-sim-node",
                "--duration", "0.5")
    assert proc.returncode == 0, proc.stderr
    assert "sim node on virtual:cli-sim-node, lockstep" in proc.stderr
    assert "sim node stopped after" in proc.stderr
    # Its counters in words, not a dataclass's repr; its stdout is the log only.
    stopped = next(line for line in proc.stderr.splitlines() if "sim node stopped" in line)
    assert "SimNodeStats(" not in stopped and "[" not in stopped and "{" not in stopped
    assert "SYNCs; frames received 0, sent" in stopped and "fail-safe engagements" in stopped
    assert all(line.startswith("{") for line in proc.stdout.splitlines())


@pytest.mark.skipif(_kernel_has_can(), reason="this kernel has SocketCAN: the error path "
                                              "is not reachable here")
@pytest.mark.parametrize("command", [
    ["run", "--backend", "socketcan", "--channel", "vcan0", "--duration", "0.1", "--quiet"],
    ["sim-node", "--interface", "socketcan", "--channel", "vcan0", "--duration", "0.1"],
])
def test_socketcan_without_kernel_support_says_what_to_do(command):
    proc = _cli(*command)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "no SocketCAN support" in proc.stderr
    assert "modprobe can-raw" in proc.stderr and "--backend virtual" in proc.stderr


@pytest.mark.parametrize(("flags", "message"), [
    (["--fifo", "150"], "--fifo takes a SCHED_FIFO priority from 0 to 99"),
    (["--cpus", "one"], "--cpus takes CPU numbers"),
    (["--spin", "-1"], "--spin takes seconds >= 0"),
    (["--rate", "5000"], "--rate must be from 100 to 1000 Hz"),
])
def test_run_rejects_bad_loop_flags(flags, message, capsys):
    assert main(["run", "--backend", "virtual", "--lockstep", "--duration", "0.1", "--quiet",
                 *flags]) == 2
    assert message in capsys.readouterr().err


def test_run_loop_flags_reach_the_rt_setup(capsys):
    assert main(["run", "--backend", "virtual", "--duration", "0.2", "--quiet",
                 "--cpus", "0", "--spin", "0.0005"]) == 0
    out = capsys.readouterr().out  # the log: JSON lines (stdout is not a terminal here)
    steps = [json.loads(line)["step"] for line in out.splitlines()
             if line.startswith("{") and json.loads(line)["event"] == "rt_setup"]
    assert any(step.startswith("CPU affinity [0]") for step in steps), steps
    import os
    os.sched_setaffinity(0, range(os.cpu_count()))  # leave the test process as it was
