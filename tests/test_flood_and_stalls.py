"""Bounded work per cycle (issue 14, items 4 and 5): floods, stalls, the wall clock, and a
bus-off before activation.

1. CanBackend.read() on an in-process bus: it stops at its bound of frames however many are
   queued, and at its window however fast they come (a clock that advances per reading);
   python-can's wall-clock recv timeout does not reach it.
2. ``runtime.run`` (virtual backend): a flood of the controller's bus is babbling_bus within
   100 ms, no cycle's own work above 2 periods; a single 200 ms stall is cycle_stall; a
   bus-off before activation refuses it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from ehs_rt import runtime
from ehs_rt.apps.cli import main
from ehs_rt.config import ConfigError, load_config
from ehs_rt.drivers import can_backend
from ehs_rt.drivers.can_backend import INPROCESS, CanBackend, make_bus
from ehs_rt.drivers.codec import FrameMap
from ehs_rt.loop.stats import WORK
from ehs_rt.runtime import kernel as runtime_kernel


@pytest.fixture
def frame_map(config):
    return FrameMap(config.dbc_path)


def _backend(config, frame_map, channel: str, clock=time.monotonic) -> CanBackend:
    backend = CanBackend(config.hardware, frame_map, config.period_s, interface=INPROCESS,
                         channel=channel, clock=clock)
    backend.configure()
    backend.activate()
    return backend


def _frames(arbitration_id: int, n: int) -> list[can.Message]:
    msg = can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=bytes(4))
    return [msg] * n


# === 1. read() ===================================================================================


def test_the_expected_frames_are_the_sensors_echoes_and_heartbeats(config, frame_map):
    backend = CanBackend(config.hardware, frame_map, config.period_s, interface=INPROCESS,
                         channel="flood-expected")
    # 5 sensor frames, SYNC and 2 valve frames echoed, 3 heartbeats every 100 ms.
    assert backend.expected_frames_per_cycle == pytest.approx(5 + 3 + 3 * 0.005 / 0.1)


@pytest.mark.parametrize("flood_id", [0x181, 0x123])  # a sensor's ID, an unknown one
def test_read_takes_at_most_its_bound_however_many_frames_are_queued(config, frame_map,
                                                                     flood_id):
    backend = _backend(config, frame_map, f"flood-bound-{flood_id}")
    try:
        backend.max_frames_per_read = 40
        backend.bus._queue.extend(_frames(flood_id, 100_000))
        for k in range(3):
            before = backend.stats.bus_frames
            backend.read(k, k * config.period_s)
            assert backend.stats.bus_frames - before == 40
        assert len(backend.bus._queue) == 100_000 - 3 * 40
    finally:
        backend.shutdown()


class StepClock:
    """A monotonic clock that advances ``step_s`` at every reading: frames that keep coming
    cannot hold a read open past its window."""

    def __init__(self, step_s: float):
        self.now_s = 0.0
        self.step_s = step_s
        self.readings = 0

    def __call__(self) -> float:
        self.now_s += self.step_s
        self.readings += 1
        return self.now_s


def test_read_stops_at_its_window_while_frames_keep_coming(config, frame_map):
    """Issue 14, item 10: read() did not stop at its window while frames kept arriving (880
    ms cycles in a flood)."""
    clock = StepClock(1e-4)  # 0.1 ms per reading; the window is 2 ms
    backend = _backend(config, frame_map, "flood-window", clock=clock)
    try:
        backend.max_frames_per_read = 10**9  # only the window bounds it
        backend.bus._queue.extend(_frames(0x123, 100_000))
        backend.read(0, 0.0)
        taken = backend.stats.bus_frames
        # One clock reading per frame taken: the late-frame drain before SYNC takes a
        # window's worth of readings, the window after it as many; not 100 000.
        window_readings = backend.window_s / clock.step_s
        assert window_readings == pytest.approx(20)
        assert abs(taken - 2 * window_readings) <= 3, taken
        assert len(backend.bus._queue) == 100_000 - taken
    finally:
        backend.shutdown()


class SteppedWallClock:
    """``time.time`` that steps back ``step_s`` after its first reading (an NTP step, an
    operator setting the date)."""

    def __init__(self, step_s: float):
        self.step_s = step_s
        self.readings = 0

    def __call__(self) -> float:
        self.readings += 1
        return time.monotonic() - (self.step_s if self.readings > 1 else 0.0)


def test_a_wall_clock_step_back_does_not_hold_read(config, frame_map, monkeypatch):
    """Issue 14, item 12: python-can's recv() times out on the wall clock; a 3 s step back
    blocked read() for 3 s. Here the step is 0.5 s: python-can's own recv waits it out, read()
    returns within its window."""
    import can.bus

    backend = _backend(config, frame_map, "flood-wall-clock")
    try:
        # A filter makes the in-process bus go through BusABC.recv, as other interfaces do.
        backend.bus.set_filters([{"can_id": 0x7FF, "can_mask": 0x7FF}])
        step_s = 0.5
        monkeypatch.setattr(can.bus, "time", SteppedWallClock(step_s))
        t0 = time.monotonic()
        assert backend.bus.recv(0.002) is None
        python_can_s = time.monotonic() - t0
        assert python_can_s >= 0.8 * step_s  # the step held it (only ever longer if loaded)
        monkeypatch.setattr(can.bus, "time", SteppedWallClock(step_s))
        t0 = time.monotonic()
        backend.read(0, 0.0)
        read_s = time.monotonic() - t0
        assert read_s < 0.5 * python_can_s, (read_s, python_can_s)
        assert backend.stats.missing == 5  # no sensors here: every one missing, window closed
    finally:
        backend.shutdown()


def test_receiver_applies_the_bus_filters(config):
    bus = make_bus(INPROCESS, "flood-filters")
    sender = make_bus(INPROCESS, "flood-filters")
    try:
        bus.set_filters([{"can_id": 0x181, "can_mask": 0x7FF}])
        receive = can_backend.receiver(bus)
        for i in (0x100, 0x181, 0x200):
            sender.send(can.Message(arbitration_id=i, is_extended_id=False, data=b"\x01"))
        # 0x100 is filtered out, 0x181 taken; 0x200 filtered out, and nothing else comes.
        assert receive(0.05, time.monotonic() + 0.05).arbitration_id == 0x181
        assert receive(0.0, time.monotonic() + 0.05) is None
        assert not bus._queue
    finally:
        bus.shutdown()
        sender.shutdown()


# === 2. runtime.run ===============================================================================


def _flooding(monkeypatch, from_cycle: int, frames: list[can.Message]) -> dict:
    """The virtual backend's bus flooded with ``frames`` every cycle from ``from_cycle`` on,
    queued by its peer (the simulated plant's calls, whose time the cycle's own work leaves
    out) after the valve frames, so that they are waiting at the next read."""
    seen = {"backend": None}
    build = runtime.build_backend

    def build_flooded(config, options):
        backend = build(config, options)
        plant = backend.peer
        calls = [0]

        def peer() -> None:
            plant()
            calls[0] += 1
            if calls[0] % 2 == 0 and calls[0] // 2 > from_cycle:  # after cycle k's valves
                backend.bus._queue.extend(frames)

        backend.peer = peer
        seen["backend"] = backend
        return backend

    monkeypatch.setattr(runtime, "build_backend", build_flooded)
    return seen


@pytest.mark.parametrize("flood_id", [0x181, 0x123])  # a sensor's ID, an unknown one
def test_a_flood_is_babbling_bus_within_100_ms_and_no_cycle_works_over_2_periods(
        config, monkeypatch, flood_id):
    """Issue 14, item 10: 20 000 frames a cycle (4 million a second, more than any CAN bus
    carries; the in-process bus takes what it is given), from cycle 100 on."""
    flood_from = 100
    seen = _flooding(monkeypatch, flood_from, _frames(flood_id, 20_000))
    outcome = runtime.run(config, runtime.RunOptions(
        case="sine", controller="pid_rise", backend="virtual", channel=f"flood-run-{flood_id}",
        lockstep=True, duration_s=2.0, progress=False, announce=False, on_fault="exit"))
    assert [f["cause"] for f in outcome.faults] == ["babbling_bus"]
    fault = outcome.faults[0]
    # Cycle flood_from + 1 is the first to read the flood.
    cycles_to_detect = fault["cycle"] - flood_from
    assert 1 <= cycles_to_detect <= 0.1 / config.period_s  # within 100 ms
    assert cycles_to_detect <= 3
    work = outcome.timing_log.column(WORK)
    assert np.all(work <= 2 * config.period_s), work.max()
    print(f"flood on {flood_id:#x}: babbling_bus {cycles_to_detect} cycles after it began; "
          f"own work max {work.max() * 1e3:.3f} ms, of the flooded cycles "
          f"{work[flood_from + 1:].max() * 1e3:.3f} ms")
    backend = seen["backend"]
    assert backend.stats.bus_frames < outcome.cycles * backend.max_frames_per_read


def test_a_single_200_ms_stall_is_cycle_stall(config, monkeypatch):
    """Issue 14, item 11: a single 205 ms stall ended with exit 0 (only 10 overruns in a row
    counted). Realtime: on a loaded machine another stall may come first, so up to 3 runs."""
    stall_at_s = 0.5
    phase = runtime_kernel.control_phase
    seen = []
    for attempt in range(3):
        stalled = []

        def control_phase(*args, stalled=stalled):
            if not stalled and args[7] >= stall_at_s:  # t_s
                stalled.append(round(args[7] / config.period_s))
                time.sleep(0.2)
            return phase(*args)

        monkeypatch.setattr(runtime_kernel, "control_phase", control_phase)
        outcome = runtime.run(config, runtime.RunOptions(
            case="sine", controller="pid_rise", backend="virtual",
            channel=f"flood-stall-{attempt}", lockstep=False, duration_s=1.0, progress=False,
            announce=False))
        seen.append([(f["cause"], f["cycle"], f.get("stall_ms")) for f in outcome.faults])
        if seen[-1] and seen[-1][0][:2] == ("cycle_stall", stalled[0]):
            break
    fault = outcome.faults[0]
    assert (fault["cause"], fault["cycle"]) == ("cycle_stall", stalled[0]), seen
    assert fault["stall_ms"] >= 200 and fault["limit_ms"] == 50
    assert outcome.final_state == "fault"
    assert outcome.states[fault["cycle"], 0] == runtime.FAULT  # the safe command from then


def test_a_bus_off_before_activation_refuses_it(config):
    """Issue 14, item 13: a bus-off before activation was forgotten (arm() took the count as
    its baseline)."""
    outcome = runtime.run(config, runtime.RunOptions(
        case="sine", controller="pid_rise", backend="virtual", channel="flood-busoff-early",
        lockstep=True, duration_s=0.5, progress=False, announce=False,
        inject=("busoff:bus@0.0",)))
    assert [f["cause"] for f in outcome.faults] == ["bus_off"]
    assert outcome.final_state == "fault"
    assert runtime.ACTIVE not in outcome.states[:, 0]  # never activated


# === 3. udp_multicast, in a loopback-only namespace ===============================================

LO_NETNS = Path(__file__).resolve().parents[1] / "tools" / "lo-netns"

FLOODER = """
import sys
import can
bus = can.Bus(interface="udp_multicast", channel=sys.argv[1], receive_own_messages=False)
msg = can.Message(arbitration_id=int(sys.argv[2], 0), is_extended_id=False, data=bytes(4))
print("ready", flush=True)
sys.stdin.readline()
while True:  # as fast as the bus takes them, until killed
    bus.send(msg)
"""

# The controller's side of a cycle, without a plant: SYNC, the receive window, the valve
# frames, the bus checks; the flood begins at cycle FLOOD_FROM.
UDP_CYCLES = """
import json, subprocess, sys, time
from ehs_rt.config import load_config
from ehs_rt.drivers.can_backend import CanBackend
from ehs_rt.drivers.codec import FrameMap
from ehs_rt.safety import SafetyMonitor
group, flood_id, flooder_src, flood_from = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
config = load_config()
period = config.period_s
backend = CanBackend(config.hardware, FrameMap(config.dbc_path), period,
                     interface="udp_multicast", channel=group)
monitor = SafetyMonitor(config.safety, period)
backend.max_frames_per_read = monitor.watch_frame_rate(backend.expected_frames_per_cycle)
backend.configure()
backend.activate()
flooder = subprocess.Popen([sys.executable, "-c", flooder_src, group, flood_id],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
assert flooder.stdout.readline().strip() == "ready"
work, frames, fault = [], [], None
start = time.monotonic()
try:
    for k in range(flood_from + 200):
        delay = start + k * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if k == flood_from:
            flooder.stdin.write("go\\n")
            flooder.stdin.flush()
        cpu = time.thread_time()
        before = backend.stats.bus_frames
        backend.read(k, k * period)
        backend.write_safe()
        code = monitor.check_bus(k, backend.stats)
        work.append(time.thread_time() - cpu)
        frames.append(backend.stats.bus_frames - before)
        if code and fault is None:
            fault = dict(monitor.fault)
        if fault is not None and k >= fault["cycle"] + 20:
            break
finally:
    flooder.kill()
    backend.shutdown()
print(json.dumps({"work_s": work, "frames": frames, "fault": fault, "period_s": period,
                  "bound": backend.max_frames_per_read}))
"""


def _lo_netns_or_skip() -> None:
    pytest.importorskip("msgpack", reason="python-can's udp_multicast bus needs msgpack")
    if shutil.which("nsenter") is None or shutil.which("ip") is None:
        pytest.skip("nsenter or ip is not installed")
    probe = subprocess.run([str(LO_NETNS), "true"], capture_output=True, text=True, timeout=30)
    if probe.returncode != 0:
        pytest.skip(f"no loopback-only network namespace here (tools/lo-netns: "
                    f"{probe.stderr.strip() or probe.returncode})")


@pytest.mark.slow
@pytest.mark.parametrize("flood_id", ["0x181", "0x123"])
def test_a_udp_multicast_flood_is_babbling_bus_within_100_ms(flood_id):
    """A second process sends as fast as python-can's udp_multicast lets it; the controller's
    cycle keeps its own work under 2 periods and faults babbling_bus within 20 cycles."""
    _lo_netns_or_skip()
    flood_from = 40
    done = subprocess.run([str(LO_NETNS), sys.executable, "-c", UDP_CYCLES, "239.74.163.2",
                           flood_id, FLOODER, str(flood_from)], capture_output=True,
                          text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    fault, period_s = out["fault"], out["period_s"]
    work = np.array(out["work_s"])
    flooded = np.array(out["frames"][flood_from:])
    print(f"udp_multicast flood on {flood_id}: frames per cycle before "
          f"{max(out['frames'][:flood_from])}, during (max, median) {flooded.max()}, "
          f"{np.median(flooded):g} (bound {out['bound']}); own work max before "
          f"{work[:flood_from].max() * 1e3:.3f} ms, during {work[flood_from:].max() * 1e3:.3f}"
          f" ms; fault {fault}")
    assert fault is not None and fault["cause"] == "babbling_bus", out["frames"]
    assert fault["cycle"] - flood_from <= 0.1 / period_s  # within 100 ms of the flood
    assert np.all(work <= 2 * period_s), work.max()
    assert flooded.max() <= out["bound"]


# === 4. the keys refused ========================================================================


@pytest.mark.parametrize(("key", "value", "message"), [
    ("babbling_margin", 1, "expected a number > 1 (at 1 or less a healthy bus"),
    ("babbling_margin", 0, "expected a number > 0"),
    ("max_stall_s", 0.01, "expected more than two periods (0.01 s at runtime.yaml rate_hz "
                          "200), got 0.01"),
    ("max_stall_s", -1, "expected a number > 0"),
    ("frames_lost_window_s", 0.001, "expected at least one period (0.005 s at runtime.yaml "
                                    "rate_hz 200), got 0.001"),
    ("max_frames_lost_fraction", 1.5, "expected a number in (0, 1]"),
    ("frozen_pressure_cycles", 0, "expected an integer from 1 to 1000000"),
    ("frames_lost_window_s", 1e308, "expected a number <= 60"),
    ("frozen_force_cycles", 2.5, "expected an integer"),
])
def test_the_new_safety_keys_are_refused_naming_the_key(key, value, message):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[f"safety.{key}={value}"])
    [problem] = info.value.problems
    assert "safety.yaml" in problem and f"{key}: {message}" in problem, problem
    assert main(["check-config", "--set", f"safety.{key}={value}"]) == 2


def test_a_stall_bound_of_the_valve_timeout_at_1_khz_is_accepted():
    config = load_config(overrides=["runtime.rate_hz=1000"])
    assert config.safety.max_stall_s == config.hardware.sim_node.valve_timeout_s
