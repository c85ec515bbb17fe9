"""The installed service with an untouched config does not move the rig (issue 16, item 2).

The unit's own command line (systemd/ehs-rt.service with the shipped ehs-rt.env, as systemd
expands it) and a copy of config/ as tools/install.sh installs it, against the simulated
plant in its own process (``ehs-rt sim-node``, as ehs-sim.service runs it). This kernel has
no SocketCAN, so the one change is the bus: socketcan can0 becomes udp_multicast inside a
loopback-only namespace (tests/test_two_process.py); to runtime.yaml's ``setpoint.source:
auto`` both are a bus that may reach a rig, so both hold.
"""

from __future__ import annotations

import os
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from test_deploy_files import (
    SYSTEMD,
    SYSTEMD_ENV,
    command_line,
    env_file,
    environment,
    one,
    parse_unit,
)
from test_two_process import CLI, EXIT_LIMIT_S, REPO, Scenario, _wait_for_line

from ehs_rt import runtime
from ehs_rt.telemetry import read_telemetry

pytestmark = pytest.mark.skipif(shutil.which("nsenter") is None or os.geteuid() != 0,
                                reason="needs nsenter and root (tools/lo-netns)")
HOLD_S = 10.0
GROUP = "239.74.163.16"
PORT = 43116


def service_argv(state_dir: Path, config_dir: Path) -> list[str]:
    """ExecStart= of the installed unit, with the shipped env file, as systemd runs it."""
    unit = parse_unit(SYSTEMD / "ehs-rt.service")
    # EHS_RT_RT_ARGS empty (the env file's "the scheduler and memory as they are"): SCHED_FIFO
    # 80 on CPU 1 of this shared 2-core machine starves the sim node, whose frames then come
    # late (sensor_late) -- a fault, safe command, no motion either, but not what is tested.
    env = {**environment(unit), **SYSTEMD_ENV, **env_file(SYSTEMD / "ehs-rt.env"),
           "STATE_DIRECTORY": str(state_dir), "RUNTIME_DIRECTORY": str(state_dir),
           "EHS_RT_RT_ARGS": ""}
    argv = command_line(one(unit, "Service", "ExecStart"), env)
    assert argv[0] == "/opt/ehs-rt/venv/bin/ehs-rt"
    assert "--setpoint" not in argv and "--case" not in argv  # the default decides
    argv = [*CLI, *argv[1:]]
    argv[argv.index("--config") + 1] = str(config_dir)
    backend = argv.index("--backend")
    assert argv[backend + 1: backend + 4] == ["socketcan", "--channel", "can0"]
    argv[backend + 1: backend + 4] = ["udp_multicast", "--channel", GROUP]
    return argv


def test_the_installed_service_holds_the_rods_with_an_untouched_config(tmp_path):
    config_dir = tmp_path / "etc" / "ehs-rt"
    shutil.copytree(REPO / "config", config_dir)
    state = tmp_path / "state"
    argv = service_argv(state, config_dir)
    # A loaded shared machine stalls cycles and delays the sim node's UDP frames: faults
    # (sensor_late, cycle_stall: the safe command, no motion either) that would hide what
    # this test is about. A late frame holds instead (no step, no valve frame).
    for override in ("safety.max_stall_s=1.0", "safety.max_missing_cycles=1000",
                     "safety.max_frames_lost_fraction=1.0", "hardware.receive_window=0.9"):
        argv += ["--set", override]
    with Scenario(tmp_path / "work", PORT) as scenario:
        sim = scenario.start("sim", [*CLI, "sim-node", "--config", str(config_dir),
                                     "--interface", "udp_multicast", "--channel", GROUP,
                                     "--timing", "realtime"])
        _wait_for_line(scenario.work / "sim.err", "sim node on", sim)
        controller = scenario.start("controller", argv)
        _wait_for_line(scenario.work / "controller.out", '"to": "active"', controller)
        time.sleep(HOLD_S + 1.0)
        assert controller.poll() is None, (scenario.work / "controller.err").read_text()
        controller.send_signal(signal.SIGTERM)
        faults = [line for line in (scenario.work / "controller.out").read_text().splitlines()
                  if '"event": "fault"' in line]
        assert controller.wait(EXIT_LIMIT_S) == 0, faults
        sim.send_signal(signal.SIGTERM)
        sim.wait(EXIT_LIMIT_S)
    err = (scenario.work / "controller.err").read_text()
    assert "set-point hold" in err, err
    runs = list((state / "runs").iterdir())
    data = read_telemetry(runs[0] / runtime.TELEMETRY_FILE)
    assert data.meta["case"] == "hold"
    active = np.flatnonzero(data["state"] == runtime.ACTIVE)
    assert active.size, "never active"
    t = data["time_s"][active]
    first = active[t - t[0] <= HOLD_S]
    assert data["time_s"][first[-1]] - data["time_s"][first[0]] >= HOLD_S - 0.1
    assert not np.any(data["state"] == runtime.FAULT)
    for column in ("position1_m", "position2_m"):
        values = data[column][first]
        seen = np.isfinite(values)  # a cycle whose frame came late records NaN (and holds)
        assert seen.mean() > 0.9, seen.mean()
        moved = np.ptp(values[seen])
        print(f"{column}: moved {moved * 1e3:.3f} mm in the first {HOLD_S:g} s")
        assert moved < 1e-3
