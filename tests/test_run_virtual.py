"""`ehs-rt run` over the virtual CAN bus against the in-process simulated plant."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import can
import cantools
import numpy as np
import pytest

from ehs_rt import runtime
from ehs_rt.metrics import sync_and_tracking
from ehs_rt.record import TEL
from ehs_rt.sim.offline import simulate


def _options(request, **kw) -> runtime.RunOptions:
    defaults = {"case": "sine", "controller": "pid_rise", "backend": "virtual",
                "channel": f"test-{request.node.name}", "lockstep": True, "progress": False}
    defaults.update(kw)
    return runtime.RunOptions(**defaults)


@pytest.fixture(scope="module")
def lockstep_runs(config):
    """Full 50 s lockstep runs of both cases with all three controllers, and their offline
    twins (the same kernels, no bus)."""
    out = {}
    # The square's ideal steps pass run's set-point limiter (runtime.yaml setpoint) only with
    # limits no step exceeds within one period: the offline simulation has none.
    unlimited = replace(config, runtime=replace(config.runtime, setpoint=replace(
        config.runtime.setpoint, velocity_max_m_s=1e3, acceleration_max_m_s2=1e6)))
    for case in ("sine", "square"):
        for controller in ("pid", "pid_prop", "pid_rise"):
            opts = runtime.RunOptions(case=case, controller=controller, backend="virtual",
                                      channel=f"lockstep-{case}-{controller}", lockstep=True,
                                      progress=False)
            bus_run = runtime.run(config if case == "sine" else unlimited, opts)
            offline = simulate(config, case, controller)
            quantized = simulate(config, case, controller, sensors="frame_map")
            out[case, controller] = (bus_run, offline, quantized)
    return out


@pytest.mark.parametrize("case", ["sine", "square"])
@pytest.mark.parametrize("controller", ["pid", "pid_prop", "pid_rise"])
def test_lockstep_over_the_bus_reproduces_the_offline_simulation(config, lockstep_runs, case,
                                                                 controller):
    bus_run, offline, quantized = lockstep_runs[case, controller]
    assert bus_run.cycles == offline.telemetry.shape[0]
    assert not bus_run.faults
    ours = bus_run.metrics(config.runtime.windows_s)["sync_error_max_m"]
    theirs = offline.metrics(config.runtime.windows_s)["sync_error_max_m"]
    assert set(ours) == set(theirs) == {"0-10", "10-30", "30-50"}
    for window, value in theirs.items():
        # The only difference is the frames' quantization (1 um, 0.01 bar, 0.01 N, 1 mV). With
        # errors of 40 um a few position steps are more than 2 %: the blended e_f differences
        # the positions twice, so a 1 um step reads as 0.8 N for one period.
        assert ours[window] == pytest.approx(value, rel=0.02, abs=5e-6), window
    # ... and the offline loop that reads through the same quantization gives the same run,
    # to a few position steps (the bus carries the values the frame map rounds, not bit for bit
    # the same doubles)
    exact = quantized.metrics(config.runtime.windows_s)["sync_error_max_m"]
    for window, value in exact.items():
        assert ours[window] == pytest.approx(value, abs=3.01e-6), window  # 3 steps of 1 um


def test_lockstep_positions_differ_from_offline_by_quantization_only(lockstep_runs):
    bus_run, offline, _quantized = lockstep_runs["sine", "pid"]
    tel = bus_run.result.telemetry
    # First sample: the initial state, read through 1 um frames.
    assert tel[0, TEL["position1_m"]] == offline.telemetry[0, TEL["position1_m"]]
    diff = np.abs(tel[:, TEL["position1_m"]] - offline.telemetry[:, TEL["position1_m"]])
    assert diff[:50].max() < 2e-5  # before the quantization errors have had time to grow
    assert diff.max() < 2e-3


def test_metrics_json_has_the_documented_keys(config, request, tmp_path):
    outcome = runtime.run(config, _options(request, duration_s=12.0))
    metrics = outcome.metrics(config.runtime.windows_s)
    path = tmp_path / "m.json"
    runtime.write_metrics(path, metrics)
    data = json.loads(path.read_text())
    assert set(data["sync_error_max_m"]) == {"0-10", "10-30"}  # 12 s covers two windows
    assert set(data["tracking_error_max_m"]) == {"0-10", "10-30"}
    assert data["cycles"] == 2400
    assert set(data["frames"]) == {"sent", "received", "missing", "rejected"}
    # Per cycle SYNC and two valve frames out; the safe command (two valve frames) on
    # configure, deactivate and shutdown. In: five sensor frames per cycle, plus heartbeats.
    assert data["frames"]["sent"] == 3 * 2400 + 3 * 2
    assert data["frames"]["missing"] == 0 and data["frames"]["rejected"] == 0
    assert data["frames"]["received"] >= 5 * 2400
    assert 0 < data["bus_load_percent"] < 30
    tel = outcome.result.telemetry
    expected = sync_and_tracking(tel[:, TEL["time_s"]], tel[:, TEL["reference_m"]],
                                 tel[:, TEL["position1_m"]], tel[:, TEL["position2_m"]],
                                 config.runtime.windows_s)
    assert data["sync_error_max_m"] == pytest.approx(expected["sync_error_max_m"])


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_recording_decodes_with_the_dbc_and_replays(config, request, tmp_path, suffix):
    path = tmp_path / f"trace{suffix}"
    outcome = runtime.run(config, _options(request, duration_s=1.0, record_path=str(path)))
    assert outcome.cycles == 200
    db = cantools.database.load_file(config.dbc_path)
    known = {m.frame_id for m in db.messages}
    frames = list(can.LogReader(str(path)))
    counts: dict[str, int] = {}
    for msg in frames:
        assert msg.arbitration_id in known, hex(msg.arbitration_id)
        message = db.get_message_by_frame_id(msg.arbitration_id)
        decoded = message.decode(bytes(msg.data), decode_choices=False)
        for sig in message.signals:
            assert sig.minimum <= decoded[sig.name] <= sig.maximum, (message.name, sig.name)
        counts[message.name] = counts.get(message.name, 0) + 1
    assert counts["SYNC"] == 200
    for name in ("AXIS1_POSITION", "AXIS2_POSITION", "AXIS1_PRESSURE", "AXIS2_PRESSURE",
                 "LOADCELL_FORCE"):
        assert counts[name] == 200, name
    assert counts["AXIS1_VALVE"] >= 200 and counts["AXIS2_VALVE"] >= 200
    assert counts["AXIS1_HEARTBEAT"] >= 9  # 100 ms heartbeats over 1 s of simulated time
    # python-can's player: replay the trace onto a bus and receive it all again.
    with can.Bus(interface="virtual", channel=f"replay-{request.node.name}") as sender, \
            can.Bus(interface="virtual", channel=f"replay-{request.node.name}") as receiver:
        replayed = 0
        for msg in can.MessageSync(can.LogReader(str(path)), timestamps=False):
            sender.send(msg)
            got = receiver.recv(1.0)
            assert got is not None and got.arbitration_id == msg.arbitration_id
            assert bytes(got.data) == bytes(msg.data)
            replayed += 1
    assert replayed == len(frames)


def test_realtime_run_holds_together(config, request):
    # Realtime in-process: the loop services the simulated plant, which integrates the
    # elapsed time. Short and loose: this checks function, not timing (the machine is shared
    # and noisy, so deadlines may be skipped: they are counted, and the run goes on).
    outcome = runtime.run(config, _options(request, lockstep=False, duration_s=1.0))
    assert outcome.cycles >= 1
    assert not outcome.faults
    assert outcome.cycles + outcome.timing["missed_cycles"] == 200


def test_missing_sensor_goes_to_safe_state_and_latches(config, request, monkeypatch):
    from ehs_rt.drivers import simnode

    original = simnode.SimNode.handle
    calls = {"n": 0}

    def drop_after(self, msg):
        calls["n"] += 1
        if calls["n"] > 40:  # the plant stops answering: no sensor frames at all
            return None
        return original(self, msg)

    monkeypatch.setattr(simnode.SimNode, "handle", drop_after)
    outcome = runtime.run(config, _options(request, duration_s=2.0, on_fault="exit"))
    assert outcome.cycles < 400
    assert outcome.faults and outcome.faults[0]["cause"] == "sensor_missing"
    assert outcome.faults[0]["signal"] == "position1_m"
    assert outcome.final_state == "fault"


def test_cli_run_writes_metrics_and_exit_code(tmp_path):
    metrics = tmp_path / "m.json"
    proc = subprocess.run(
        [sys.executable, "-m", "ehs_rt.apps.cli", "run", "--backend", "virtual", "--lockstep",
         "--duration", "2", "--case", "square", "--quiet", "--metrics-json", str(metrics)],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "max |y1-y2|" in proc.stderr and "bus load" in proc.stderr
    assert all(line.startswith("{") for line in proc.stdout.splitlines())  # the log only
    data = json.loads(metrics.read_text())
    assert data["cycles"] == 400


def test_unknown_case_is_a_clear_error(config, request):
    with pytest.raises(ValueError, match="known: sine, square"):
        runtime.run(config, _options(request, case="triangle"))


def test_run_with_other_rate(config, request):
    cfg = replace(config, runtime=replace(config.runtime, rate_hz=400.0))
    outcome = runtime.run(cfg, _options(request, duration_s=1.0))
    assert outcome.cycles == 400


def test_metrics_json_is_strict_json_even_in_lockstep(config, request, tmp_path):
    outcome = runtime.run(config, _options(request, duration_s=0.5))
    path = tmp_path / "m.json"
    runtime.write_metrics(path, outcome.metrics(config.runtime.windows_s))

    def reject(constant):
        raise ValueError(f"non-standard JSON constant {constant}")

    data = json.loads(path.read_text(), parse_constant=reject)
    assert data["timing"]["wake_latency_us"]["p99"] is None  # lockstep: no wake-ups
    assert data["timing"]["work_us"]["p50"] > 0
    assert set(data["timing"]) >= {"wake_latency_us", "work_us", "period_us", "overruns",
                                   "overruns_own_work"}
