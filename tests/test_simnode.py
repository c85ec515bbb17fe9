"""The sim node (drivers/simnode.py) driven by hand over python-can virtual buses.

Each test has its own virtual channel (named after the test) with two buses on it: the
node's and the "controller's", which sends SYNC and valve frames and reads what comes back.
Timing is never asserted in wall-clock terms: lockstep is driven frame by frame, realtime
with an injected fake clock (plus one smoke test of the thread).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import replace

import can
import numpy as np
import pytest

from ehs_rt.config import Config
from ehs_rt.config.schema import SimNodeConfig
from ehs_rt.drivers.codec import FrameMap
from ehs_rt.drivers.simnode import NMT_OPERATIONAL, SimNode
from ehs_rt.plant import model as pm
from ehs_rt.plant.params import initial_state
from ehs_rt.plant.stability import substeps_for
from ehs_rt.sim.offline import open_loop

SENSOR_FRAMES = ("AXIS1_POSITION", "AXIS2_POSITION", "AXIS1_PRESSURE", "AXIS2_PRESSURE",
                 "LOADCELL_FORCE")
HEARTBEATS = ("AXIS1_HEARTBEAT", "AXIS2_HEARTBEAT", "LOADCELL_HEARTBEAT")
# Power-of-two period and fake-clock steps: every time difference is exact, so the realtime
# node's step count and step size are known and its state can be checked bit for bit.
RT_PERIOD_S = 2.0**-8
RT_CLOCK0_S = 1000.0


class FakeClock:
    def __init__(self, t_s: float = RT_CLOCK0_S):
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


@pytest.fixture(scope="module")
def frame_map(config: Config) -> FrameMap:
    return FrameMap(config.dbc_path)


@pytest.fixture
def buses(request: pytest.FixtureRequest) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(node bus, controller bus) on a channel of this test's own."""
    channel = f"simnode-{request.node.name}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    ctl_bus = can.Bus(interface="virtual", channel=channel)
    try:
        yield node_bus, ctl_bus
    finally:
        node_bus.shutdown()
        ctl_bus.shutdown()


def sim_config(config: Config, **changes: object) -> SimNodeConfig:
    """The configured sim node, with every value the tests rely on pinned down."""
    base = replace(config.hardware.sim_node, timing="lockstep", valve_timeout_s=0.05,
                   failsafe_command_v=0.0, heartbeat_period_s=0.1, latency_s=0.0,
                   position_noise_m=0.0, pressure_noise_pa=0.0, force_noise_n=0.0, seed=0)
    return replace(base, **changes)


def make_node(bus: can.BusABC, frame_map: FrameMap, config: Config, period_s: float | None = None,
              clock=time.monotonic, **changes: object) -> SimNode:
    return SimNode(bus, frame_map, config.plant, sim_config(config, **changes),
                   config.period_s if period_s is None else period_s, clock=clock)


def frame(frame_map: FrameMap, name: str, **signals: float) -> can.Message:
    codec = frame_map[name]
    values = [0.0] * len(codec.signals)
    for sig, value in signals.items():
        values[codec.signal(sig)] = value
    data = bytearray(codec.dlc)
    assert codec.encode(values, data) == 0
    return can.Message(arbitration_id=codec.frame_id, is_extended_id=codec.is_extended, data=data)


def send_sync(bus: can.BusABC, frame_map: FrameMap, k: int) -> None:
    bus.send(frame(frame_map, "SYNC", Counter=k & 0xFF))


def send_valve(bus: can.BusABC, frame_map: FrameMap, axis: int, command_v: float,
               counter: int) -> None:
    bus.send(frame(frame_map, f"AXIS{axis + 1}_VALVE", Command=command_v, Counter=counter & 0xFF))


def receive(bus: can.BusABC, frame_map: FrameMap) -> list[tuple[str, dict[str, float]]]:
    """Every frame queued on bus, decoded: (message name, {signal: value})."""
    names = {codec.frame_id: name for name, codec in frame_map.by_name.items()}
    out = []
    while (msg := bus.recv(0)) is not None:
        name = names[msg.arbitration_id]
        codec = frame_map[name]
        assert msg.dlc == codec.dlc
        values = [0.0] * len(codec.signals)
        assert codec.decode(msg.data, values) == 0
        out.append((name, {s.name: values[i] for i, s in enumerate(codec.signals)}))
    return out


def sensors(frames: list[tuple[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """The sensor frames of one SYNC by name (each exactly once)."""
    got = [(name, values) for name, values in frames if name in SENSOR_FRAMES]
    assert sorted(name for name, _ in got) == sorted(SENSOR_FRAMES)
    return dict(got)


def measured(s: dict[str, dict[str, float]]) -> np.ndarray:
    """y1, y2, P1a, P2a, P1b, P2b, F from one SYNC's sensor frames."""
    return np.array([s["AXIS1_POSITION"]["Position"], s["AXIS2_POSITION"]["Position"],
                     s["AXIS1_PRESSURE"]["PressureCap"], s["AXIS1_PRESSURE"]["PressureRod"],
                     s["AXIS2_PRESSURE"]["PressureCap"], s["AXIS2_PRESSURE"]["PressureRod"],
                     s["LOADCELL_FORCE"]["Force"]])


def true_values(p: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.array([x[0], x[4], x[2], x[3], x[6], x[7], pm.coupling_force_n(p, x)])


def quantized(frame_map: FrameMap, p: np.ndarray, x: np.ndarray) -> np.ndarray:
    """What ideal sensors on this frame map report for state x."""
    slots = (("AXIS1_POSITION", "Position"), ("AXIS2_POSITION", "Position"),
             ("AXIS1_PRESSURE", "PressureCap"), ("AXIS1_PRESSURE", "PressureRod"),
             ("AXIS2_PRESSURE", "PressureCap"), ("AXIS2_PRESSURE", "PressureRod"),
             ("LOADCELL_FORCE", "Force"))
    true = true_values(p, x)
    return np.array([frame_map[m].quantize(frame_map[m].signal(s), v)
                     for (m, s), v in zip(slots, true, strict=True)])


def sync_step(node: SimNode, ctl: can.BusABC, frame_map: FrameMap, k: int
              ) -> list[tuple[str, dict[str, float]]]:
    send_sync(ctl, frame_map, k)
    node.poll(0.0)
    return receive(ctl, frame_map)


# --- lockstep ---------------------------------------------------------------------------------

def test_lockstep_closed_loop_reproduces_offline_plant(config, frame_map, buses):
    node_bus, ctl = buses
    node = make_node(node_bus, frame_map, config)
    period = config.period_s
    valve = frame_map["AXIS1_VALVE"]
    n = 200
    commands = np.zeros((n, 2))
    reported = np.zeros((n, 7))
    node_states = np.zeros((n, pm.N_STATES))
    kp_v_m = (150.0, 100.0)  # unequal gains: the rods drift apart and load the coupling
    for k in range(n):
        s = sensors(sync_step(node, ctl, frame_map, k))
        reported[k] = measured(s)
        node_states[k] = node.state
        if k == 0:  # the first SYNC reports the initial state
            np.testing.assert_array_equal(node.state, initial_state(config.plant))
            np.testing.assert_array_equal(
                reported[0], quantized(frame_map, node.plant_vec, initial_state(config.plant)))
        reference_m = 0.02 * math.sin(2 * math.pi * 2.0 * k * period)
        for axis, y in enumerate((reported[k, 0], reported[k, 1])):
            u = max(-10.0, min(10.0, kp_v_m[axis] * (reference_m - y)))
            commands[k, axis] = valve.quantize(valve.signal("Command"), u)
            send_valve(ctl, frame_map, axis, u, k)
        node.poll(0.0)
        np.testing.assert_array_equal(node.valve_input_v, commands[k])
    states = open_loop(config.plant, commands, period, substeps_for(config.plant, period))
    # The plant itself is the offline plant, bit for bit ...
    np.testing.assert_array_equal(node_states, states[:n])
    assert node.time_s == (n - 1) * period
    # ... and what the sensors report differs from it by the frames' resolution only.
    true = np.array([true_values(node.plant_vec, x) for x in states[:n]])
    tiny = 1e-9
    assert np.max(np.abs(reported[:, :2] - true[:, :2])) <= 0.5e-6 * (1 + tiny)
    assert np.max(np.abs(reported[:, 2:6] - true[:, 2:6])) <= 500.0 * (1 + tiny)
    assert np.max(np.abs(reported[:, 6] - true[:, 6])) <= 0.005 * (1 + 1e-6)
    # Not a trivial run: the rods moved and the coupling carried a force.
    assert np.max(np.abs(true[:, 0])) > 5e-3
    assert np.max(np.abs(true[:, 6])) > 10.0
    assert node.stats.rejected == 0 and node.stats.failsafe_engagements == [0, 0]
    assert node.stats.syncs == n and node.stats.valve_accepted == [n, n]


def test_reported_values_are_the_codec_quantization_of_the_state(config, frame_map, buses):
    node_bus, ctl = buses
    node = make_node(node_bus, frame_map, config)
    for k in range(30):
        frames = sync_step(node, ctl, frame_map, k)
        send_valve(ctl, frame_map, 0, 0.731, k)
        send_valve(ctl, frame_map, 1, -0.377, k)
        node.poll(0.0)
    s = sensors(frames)
    x = node.state
    # At this point nothing is a round number: quantization does something.
    true = true_values(node.plant_vec, x)
    assert np.all(quantized(frame_map, node.plant_vec, x) != true)
    # Sampled before the last valve frames, but those only act from the next SYNC on.
    np.testing.assert_array_equal(measured(s), quantized(frame_map, node.plant_vec, x))


def test_sensor_counters_increment_and_wrap(config, frame_map, buses):
    node_bus, ctl = buses
    node = make_node(node_bus, frame_map, config)
    n = 300
    counters: dict[str, list[int]] = {name: [] for name in SENSOR_FRAMES}
    for k in range(n):
        for name, values in sensors(sync_step(node, ctl, frame_map, k)).items():
            counters[name].append(int(values["Counter"]))
    expected = [k % 256 for k in range(n)]
    for name in SENSOR_FRAMES:
        assert counters[name] == expected, name
    assert node.stats.frames_sent >= 5 * n


def test_bad_valve_frames_are_rejected_and_counted(config, frame_map, buses):
    import cantools

    node_bus, ctl = buses
    node = make_node(node_bus, frame_map, config)
    send_sync(ctl, frame_map, 0)
    send_valve(ctl, frame_map, 0, 1.234, 5)
    node.poll(0.0)
    accepted = node.valve_input_v.copy()
    assert accepted[0] == pytest.approx(1.234) and node.failsafe_active == (False, True)

    good = frame(frame_map, "AXIS1_VALVE", Command=2.0, Counter=6)
    short = can.Message(arbitration_id=good.arbitration_id, is_extended_id=good.is_extended_id,
                        data=good.data[:-1])
    long = can.Message(arbitration_id=good.arbitration_id, is_extended_id=good.is_extended_id,
                       data=good.data + b"\0")
    # Out of the DBC range [-10, 10] V: built by cantools, which does not saturate.
    db = cantools.database.load_file(str(frame_map.path))
    over = can.Message(arbitration_id=good.arbitration_id, is_extended_id=good.is_extended_id,
                       data=db.encode_message("AXIS1_VALVE", {"Command": 12.0, "Counter": 7},
                                              strict=False))
    stale = frame(frame_map, "AXIS1_VALVE", Command=-3.0, Counter=5)  # repeats counter 5
    for msg in (short, long, over, stale):
        ctl.send(msg)
    node.poll(0.0)
    np.testing.assert_array_equal(node.valve_input_v, accepted)
    assert node.stats.rejected_by_cause == {"dlc": 2, "range": 1, "counter": 1}
    assert node.stats.rejected == 4
    assert node.stats.valve_accepted == [1, 0]

    # Frames that are not the node's are ignored, not rejected; an extended ID is another frame.
    ctl.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\1"))
    ctl.send(can.Message(arbitration_id=frame_map["SYNC"].frame_id, is_extended_id=True,
                         data=b"\1"))
    node.poll(0.0)
    assert node.stats.ignored == 2 and node.stats.syncs == 1

    # The rejected short frame did not use up counter 6.
    ctl.send(good)
    node.poll(0.0)
    assert node.valve_input_v[0] == pytest.approx(2.0)
    assert node.stats.valve_accepted == [2, 0]


@pytest.mark.parametrize(("timeout_s", "failsafe_v"), [(0.05, 0.0), (0.012, -0.5), (0.001, 0.25)])
def test_valve_timeout_in_lockstep(config, frame_map, buses, timeout_s, failsafe_v):
    node_bus, ctl = buses
    node = make_node(node_bus, frame_map, config, valve_timeout_s=timeout_s,
                     failsafe_command_v=failsafe_v)
    period = config.period_s
    n_timeout = max(1, math.ceil(timeout_s / period - 1e-9))  # 10, 3, 1
    assert node.timeout_periods == n_timeout
    # Before any valve frame the amplifier is fail-safe (power-up), without an engagement.
    assert node.failsafe_active == (True, True)
    np.testing.assert_array_equal(node.valve_input_v, [failsafe_v, failsafe_v])
    k = 0
    for _ in range(5):
        sync_step(node, ctl, frame_map, k)
        if k > 0:  # a frame every period: never fail-safe, not even for a moment (N = 1)
            assert node.failsafe_active == (False, False)
        send_valve(ctl, frame_map, 0, 1.0, k)
        send_valve(ctl, frame_map, 1, -1.0, k)
        node.poll(0.0)
        k += 1
    assert node.failsafe_active == (False, False)
    assert node.stats.failsafe_engagements == [0, 0]
    commanded = node.valve_input_v.copy()
    last_counter = k - 1
    # The controller goes silent; axis 1 still gets stale frames, which keep nothing alive.
    # SYNCs 1 .. n_timeout after the last frame integrate with the command, so it is applied
    # for n_timeout periods in all, its own included.
    substeps = substeps_for(config.plant, period)
    for missed in range(1, n_timeout + 2):
        x = node.state
        sync_step(node, ctl, frame_map, k)
        send_valve(ctl, frame_map, 0, 1.0, last_counter)
        node.poll(0.0)
        if missed <= n_timeout:
            assert node.failsafe_active == (False, False), missed
            np.testing.assert_array_equal(node.valve_input_v, commanded)
            applied = commanded
        else:  # the (n_timeout + 1)-th SYNC engages the fail-safe, then integrates with it
            assert node.failsafe_active == (True, True)
            np.testing.assert_array_equal(node.valve_input_v, [failsafe_v, failsafe_v])
            applied = np.array([failsafe_v, failsafe_v])
        pm.rk4_advance(node.plant_vec, x, applied, (k - 1) * period, period, substeps,
                       pm.new_work())
        np.testing.assert_array_equal(node.state, x)
        k += 1
    assert node.stats.failsafe_engagements == [1, 1]
    assert node.stats.rejected_by_cause["counter"] == n_timeout + 1

    # A new valid frame restores axis 1 at once; axis 2 stays fail-safe.
    send_valve(ctl, frame_map, 0, 0.5, last_counter + 1)
    node.poll(0.0)
    assert node.failsafe_active == (False, True)
    assert node.valve_input_v[0] == pytest.approx(0.5) and node.valve_input_v[1] == failsafe_v
    for j in range(2 * n_timeout):  # and it stays restored while frames keep coming
        sync_step(node, ctl, frame_map, k)
        send_valve(ctl, frame_map, 0, 0.5, last_counter + 2 + j)
        node.poll(0.0)
        k += 1
    assert node.failsafe_active == (False, True)
    assert node.stats.failsafe_engagements == [1, 1]


@pytest.mark.parametrize("heartbeat_period_s", [0.1, 0.02, 0.0125])
def test_heartbeats_in_lockstep(config, frame_map, buses, heartbeat_period_s):
    node_bus, ctl = buses
    node = make_node(node_bus, frame_map, config, heartbeat_period_s=heartbeat_period_s)
    period = config.period_s
    n = 100
    seen: dict[str, list[int]] = {name: [] for name in HEARTBEATS}
    for k in range(n):
        for name, values in sync_step(node, ctl, frame_map, k):
            if name in seen:
                assert values["State"] == NMT_OPERATIONAL
                seen[name].append(k)
    # Sent at the first SYNC whose time t_k = k T is at or past j * heartbeat_period_s.
    expected = [math.ceil(j * heartbeat_period_s / period - 1e-9)
                for j in range(math.floor((n - 1) * period / heartbeat_period_s + 1e-9) + 1)]
    for name in HEARTBEATS:
        assert seen[name] == expected, name
    assert node.stats.heartbeats_sent == 3 * len(expected)


def test_sensor_noise_has_its_deviation_and_follows_the_seed(config, frame_map, buses, request):
    node_bus, ctl = buses
    sigma = np.array([2e-4, 2e-4, 2e4, 2e4, 2e4, 2e4, 5.0])
    noisy = {"position_noise_m": 2e-4, "pressure_noise_pa": 2e4, "force_noise_n": 5.0}
    node = make_node(node_bus, frame_map, config, seed=1234, **noisy)
    n = 400
    reported = np.zeros((n, 7))
    errors = np.zeros((n, 7))
    for k in range(n):
        reported[k] = measured(sensors(sync_step(node, ctl, frame_map, k)))
        errors[k] = reported[k] - true_values(node.plant_vec, node.state)
    std = errors.std(axis=0, ddof=1)
    assert np.all(std > 0.8 * sigma) and np.all(std < 1.2 * sigma), std / sigma
    assert np.all(np.abs(errors.mean(axis=0)) < 4 * sigma / math.sqrt(n))
    # Independent channels: the two positions are not the same draw.
    assert abs(np.corrcoef(errors[:, 0], errors[:, 1])[0, 1]) < 0.3

    def run(seed: int) -> np.ndarray:
        channel = f"simnode-{request.node.name}-seed{seed}-{time.monotonic_ns()}"
        bus_a = can.Bus(interface="virtual", channel=channel)
        bus_b = can.Bus(interface="virtual", channel=channel)
        try:
            other = make_node(bus_a, frame_map, config, seed=seed, **noisy)
            return np.array([measured(sensors(sync_step(other, bus_b, frame_map, k)))
                             for k in range(50)])
        finally:
            bus_a.shutdown()
            bus_b.shutdown()

    first = run(1234)
    np.testing.assert_array_equal(first, reported[:50])
    np.testing.assert_array_equal(first, run(1234))
    assert np.mean(first != run(4321)) > 0.8  # quantized values may coincide by chance


def test_zero_noise_reports_exact_quantized_values(config, frame_map, buses):
    node_bus, ctl = buses
    node = make_node(node_bus, frame_map, config, seed=99)
    for k in range(20):
        s = sensors(sync_step(node, ctl, frame_map, k))
        np.testing.assert_array_equal(measured(s),
                                      quantized(frame_map, node.plant_vec, node.state))
        send_valve(ctl, frame_map, 0, 0.4, k)
        send_valve(ctl, frame_map, 1, 0.3, k)
        node.poll(0.0)


def test_plant_vec_overrides_the_configured_plant(config, frame_map, buses):
    node_bus, ctl = buses
    p = make_node(node_bus, frame_map, config).plant_vec.copy()
    p[pm.COUPLING_STIFFNESS_N_M] = 0.0  # independent axes: the load cell reads nothing
    node = SimNode(node_bus, frame_map, config.plant, sim_config(config), config.period_s,
                   plant_vec=p)
    for k in range(20):
        s = sensors(sync_step(node, ctl, frame_map, k))
        assert s["LOADCELL_FORCE"]["Force"] == 0.0
        send_valve(ctl, frame_map, 0, 1.0, k)
        node.poll(0.0)
    assert node.state[0] > node.state[4] + 1e-3


# --- realtime -----------------------------------------------------------------------------------

def rt_node(bus, frame_map, config, clock, **changes) -> SimNode:
    return make_node(bus, frame_map, config, period_s=RT_PERIOD_S, clock=clock,
                     timing="realtime", **changes)


def test_realtime_plant_advances_by_the_elapsed_clock_time(config, frame_map, buses):
    node_bus, ctl = buses
    clock = FakeClock()
    node = rt_node(node_bus, frame_map, config, clock, valve_timeout_s=1.0)
    node.poll(0.0)
    assert node.time_s == 0.0
    send_valve(ctl, frame_map, 0, 1.0, 0)
    send_valve(ctl, frame_map, 1, -0.5, 0)
    node.poll(0.0)
    u = node.valve_input_v
    np.testing.assert_array_equal(node.state, initial_state(config.plant))  # no time passed
    receive(ctl, frame_map)

    substeps = substeps_for(config.plant, RT_PERIOD_S)
    x = initial_state(config.plant)
    work = pm.new_work()
    t_s = 0.0
    for periods in (3, 1, 7):  # elapsed clock time between SYNCs, in periods
        dt_s = periods * RT_PERIOD_S
        clock.t_s += dt_s
        send_sync(ctl, frame_map, 0)
        node.poll(0.0)
        pm.rk4_advance(node.plant_vec, x, u, t_s, dt_s, periods * substeps, work)
        t_s += dt_s
        assert node.time_s == t_s
        np.testing.assert_array_equal(node.state, x)
        np.testing.assert_array_equal(measured(sensors(receive(ctl, frame_map))),
                                      quantized(frame_map, node.plant_vec, x))
    assert x[0] > 1e-4 and x[4] < -1e-4  # it did move


def test_realtime_valve_timeout_switches_at_the_deadline(config, frame_map, buses):
    node_bus, ctl = buses
    clock = FakeClock()
    timeout_s = 2.0**-4
    node = rt_node(node_bus, frame_map, config, clock, valve_timeout_s=timeout_s,
                   failsafe_command_v=-0.25)
    send_valve(ctl, frame_map, 0, 1.0, 0)
    send_valve(ctl, frame_map, 1, 1.0, 0)
    node.poll(0.0)
    u = node.valve_input_v
    clock.t_s += timeout_s  # exactly the timeout: not longer, so not yet
    node.poll(0.0)
    assert node.failsafe_active == (False, False)
    clock.t_s += 3 * timeout_s
    node.poll(0.0)
    assert node.failsafe_active == (True, True)
    assert node.stats.failsafe_engagements == [1, 1]
    np.testing.assert_array_equal(node.valve_input_v, [-0.25, -0.25])
    # The plant saw the command up to t_rx + timeout and the fail-safe input after it.
    steps = round(timeout_s / RT_PERIOD_S) * substeps_for(config.plant, RT_PERIOD_S)
    x = initial_state(config.plant)
    work = pm.new_work()
    pm.rk4_advance(node.plant_vec, x, u, 0.0, timeout_s, steps, work)
    pm.rk4_advance(node.plant_vec, x, np.array([-0.25, -0.25]), timeout_s, 3 * timeout_s,
                   3 * steps, work)
    np.testing.assert_array_equal(node.state, x)
    assert node.time_s == 4 * timeout_s
    send_valve(ctl, frame_map, 1, 0.5, 1)
    node.poll(0.0)
    assert node.failsafe_active == (True, False)


def test_realtime_latency_delays_frames_without_blocking(config, frame_map, buses):
    node_bus, ctl = buses
    clock = FakeClock()
    latency_s = 2.5 * RT_PERIOD_S  # longer than a period: several SYNCs in flight
    node = rt_node(node_bus, frame_map, config, clock, latency_s=latency_s)
    send_valve(ctl, frame_map, 0, 2.0, 0)
    send_valve(ctl, frame_map, 1, 1.0, 0)
    node.poll(0.0)
    receive(ctl, frame_map)  # the t = 0 heartbeats
    expected = []
    for k in range(3):
        send_sync(ctl, frame_map, k)
        assert node.poll(0.0) == 1
        expected.append(quantized(frame_map, node.plant_vec, node.state))
        assert [f for f in receive(ctl, frame_map) if f[0] in SENSOR_FRAMES] == []
        clock.t_s += RT_PERIOD_S
    # t = 3 T: the SYNC at 0 is due (2.5 T), the ones at T and 2 T are not yet.
    got = [f for f in receive(ctl, frame_map) if f[0] in SENSOR_FRAMES]
    assert got == []
    node.poll(0.0)
    batches = [receive(ctl, frame_map)]
    clock.t_s += 2 * RT_PERIOD_S
    node.poll(0.0)
    batches.append(receive(ctl, frame_map))
    first = sensors(batches[0])
    assert measured(first).tolist() == expected[0].tolist()
    later = [(n, v) for n, v in batches[1] if n in SENSOR_FRAMES]
    assert len(later) == 10  # two SYNCs' worth, in order, each with its own sample
    for j, k in enumerate((1, 2)):
        s = sensors(later[5 * j: 5 * j + 5])
        assert all(values["Counter"] == k for values in s.values())
        np.testing.assert_array_equal(measured(s), expected[k])
    assert not np.array_equal(expected[1], expected[2])


def test_realtime_heartbeats_follow_the_clock(config, frame_map, buses):
    node_bus, ctl = buses
    clock = FakeClock()
    node = rt_node(node_bus, frame_map, config, clock, heartbeat_period_s=0.25)

    def heartbeats() -> int:
        node.poll(0.0)
        return sum(1 for name, _ in receive(ctl, frame_map) if name in HEARTBEATS)

    assert heartbeats() == 3  # at start
    clock.t_s += 0.125
    assert heartbeats() == 0
    clock.t_s += 0.125
    assert heartbeats() == 3
    clock.t_s += 10.0  # a stall: one round, not a burst of the missed ones
    assert heartbeats() == 3
    clock.t_s += 0.125
    assert heartbeats() == 0


def test_realtime_thread_answers_sync(config, frame_map, buses):
    node_bus, ctl = buses
    node = make_node(node_bus, frame_map, config, timing="realtime", latency_s=0.001)
    node.start_thread()
    try:
        send_valve(ctl, frame_map, 0, 0.5, 0)
        send_sync(ctl, frame_map, 0)
        names = []
        deadline = time.monotonic() + 5.0
        while len([n for n in names if n in SENSOR_FRAMES]) < 5 and time.monotonic() < deadline:
            msg = ctl.recv(0.1)
            if msg is not None:
                names.append(frame_map.by_id[msg.arbitration_id].name)
        assert sorted(n for n in names if n in SENSOR_FRAMES) == sorted(SENSOR_FRAMES)
        assert node.stats.valve_accepted == [1, 0]  # handled before the SYNC behind it
    finally:
        node.stop()
    assert node.thread_error is None
    assert node.time_s > 0.0
