"""The canopen profile's data path: EDS files -> PDO layout -> the frame map and the frame
kernel's tables, the generated DBC, counterless freshness, the CiA 301 SYNC counter, and the
simulated devices' PDOs (issue 15, items 1, 3 and 5)."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from ehs_rt import hal, runtime, signals
from ehs_rt.apps import cli
from ehs_rt.apps.bench_loop import GOALS, PROFILE_GOALS, bench_loop
from ehs_rt.apps.safety_table import SCENARIOS, run_scenario
from ehs_rt.config import ConfigError, load_config
from ehs_rt.config.loader import DEFAULT_CONFIG_DIR
from ehs_rt.drivers import frame_kernel as fk
from ehs_rt.drivers.can_backend import CanBackend, sensor_table
from ehs_rt.drivers.canopen_protocol import emcy_frame
from ehs_rt.drivers.codec import (
    CONTROLWORD_FRAMES,
    SENSOR_FRAMES,
    VALVE_FRAMES,
    FrameMap,
    frame_map,
)
from ehs_rt.drivers.inprocess import InProcessBus
from ehs_rt.drivers.simnode import SimNode
from ehs_rt.safety import CAUSE, SafetyMonitor

CANOPEN = ["hardware.profile=canopen"]


def _config_dir(tmp_path: Path, edit) -> Path:
    """A copy of the package's config with canopen/profile.yaml's text edited."""
    directory = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, directory)
    profile = directory / "canopen" / "profile.yaml"
    profile.write_text(edit(profile.read_text()))
    return directory


def test_the_profile_reads_seven_nodes_and_their_pdos_from_the_eds_files(co_config):
    profile = co_config.hardware.canopen
    types = {name: node.device_type & 0xFFFF for name, node in profile.nodes.items()}
    assert types == {"valve1": 408, "valve2": 408, "position1": 406, "position2": 406,
                     "pressure1": 404, "pressure2": 404, "loadcell": 404}
    ids = {name: node.node_id for name, node in profile.nodes.items()}
    assert len(set(ids.values())) == 7
    for frame in profile.frames.values():
        node_id = ids[frame.node]
        # The EDS's $NODEID+0x180 / +0x200 / +0x300 (TPDO1, RPDO1, RPDO2), resolved for
        # this node.
        base = {"tpdo1": 0x180, "rpdo1": 0x200, "rpdo2": 0x300}[frame.pdo]
        assert frame.cob_id == base + node_id
        assert frame.receive == (frame.name in VALVE_FRAMES + CONTROLWORD_FRAMES)
    pressure = profile.frames["AXIS1_PRESSURE"]
    assert [(e.index, e.subindex, e.length_bits) for e in pressure.entries] == [
        (0x7130, 1, 16), (0x7130, 2, 16)]
    assert profile.frames["AXIS1_POSITION"].entries[0].index == 0x6004
    assert profile.frames["AXIS1_VALVE"].entries[0].index == 0x6300


def test_the_frame_map_follows_the_eds_mapping_and_the_profile_scaling(co_map):
    position = co_map["AXIS1_POSITION"]
    assert position.frame_id == 0x183 and position.dlc == 4 and "Counter" not in position.index
    sig = position.signals[position.signal("Position")]
    assert (sig.length_bits, sig.signed, sig.scale) == (32, True, 1e-6)
    valve = co_map["AXIS1_VALVE"]
    command = valve.signals[valve.signal("Command")]
    # 0x4000 = 100 % = 10 V: a full-scale command is 0x4000 on the bus.
    out = bytearray(valve.dlc)
    valve.encode([10.0], out)
    assert int.from_bytes(out, "little", signed=True) == 0x4000
    assert command.raw_min == -0x4000 and command.raw_max == 0x4000
    assert co_map.heartbeats and all(co_map[n].cycle_time_s == 0.1 for n in co_map.heartbeats)
    assert len(co_map.heartbeats) == 7
    assert co_map.sync_counts == tuple(range(1, 241))


def _codec_layout(fm: FrameMap) -> dict:
    return {name: (c.frame_id, c.is_extended, c.dlc, c.big_endian,
                   tuple((s.name, s.shift, s.length_bits, s.signed, s.scale, s.offset,
                          s.raw_min, s.raw_max) for s in c.signals))
            for name, c in fm.by_name.items()}


def test_the_generated_dbc_round_trips_the_same_frames(co_config, co_map, tmp_path):
    out = tmp_path / "canopen.dbc"
    assert cli.main(["dbc", "--profile", "canopen", "--out", str(out)]) == 0
    from_dbc = FrameMap(out)
    assert _codec_layout(from_dbc) == _codec_layout(co_map)
    assert from_dbc.heartbeats == co_map.heartbeats
    assert from_dbc.sync_counts == co_map.sync_counts
    rng = np.random.default_rng(3)
    for name in (*SENSOR_FRAMES, *VALVE_FRAMES):
        ours, theirs = co_map[name], from_dbc[name]
        for _ in range(50):
            values = [rng.uniform(s.minimum, s.maximum) for s in ours.signals]
            a, b = bytearray(ours.dlc), bytearray(theirs.dlc)
            ours.encode(values, a)
            theirs.encode(values, b)
            assert a == b
            # ... and cantools, as a candump decoder would, reads the same values.
            decoded = from_dbc.database.decode_message(theirs.frame_id, bytes(b))
            back = [0.0] * len(ours.signals)
            ours.decode(a, back)
            for s, value in zip(ours.signals, back, strict=True):
                assert decoded[s.name] == pytest.approx(value)


def test_the_ehs_profile_is_the_dbc_as_before(config):
    assert config.hardware.profile == "ehs" and config.hardware.canopen is None
    fm = frame_map(config)
    assert _codec_layout(fm) == _codec_layout(FrameMap(config.dbc_path))
    assert fm.sync_counts == tuple(range(256))


@pytest.mark.parametrize("value", [1, 241, 255, -1])
def test_the_sync_overflow_outside_2_to_240_is_refused_naming_the_key(tmp_path, value):
    directory = _config_dir(tmp_path, lambda t: t.replace("counter_overflow: 240",
                                                          f"counter_overflow: {value}"))
    with pytest.raises(ConfigError) as err:
        load_config(directory, overrides=CANOPEN)
    assert any("profile.yaml: sync.counter_overflow: expected 0 (a SYNC without counter) or "
               "an overflow value from 2 to 240 (CiA 301, object 0x1019)" in p
               and f"got {value}" in p for p in err.value.problems), err.value.problems


def _syncs_sent(config, n: int) -> list[bytes]:
    """The payloads of the SYNCs a backend sends in its first n cycles."""
    channel = f"sync-{id(config)}"
    ours = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    tap = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        backend = CanBackend(config.hardware, frame_map(config), config.period_s, bus=ours)
        backend.window_s = 0.0
        with backend:
            for k in range(n):
                backend.read(k, 0.0)
        sync_id = frame_map(config)["SYNC"].frame_id
        out = []
        while (msg := tap.recv(0.0)) is not None:
            if msg.arbitration_id == sync_id:
                out.append(bytes(msg.data))
        return out
    finally:
        ours.shutdown()
        tap.shutdown()


@pytest.mark.parametrize(("overflow", "expected"), [
    (3, [b"\x01", b"\x02", b"\x03", b"\x01", b"\x02", b"\x03", b"\x01"]),
    (0, [b""] * 7)])
def test_the_sync_counter_runs_1_to_the_overflow_value_or_is_absent(tmp_path, overflow,
                                                                      expected):
    directory = _config_dir(tmp_path, lambda t: t.replace("counter_overflow: 240",
                                                          f"counter_overflow: {overflow}"))
    config = load_config(directory, overrides=CANOPEN)
    assert _syncs_sent(config, 7) == expected


def test_the_ehs_sync_counter_still_runs_0_to_255(config):
    sent = _syncs_sent(config, 258)
    assert [s[0] for s in sent] == [*range(256), 0, 1]


# --- the frame kernel without counters ---------------------------------------------------

class _Kernel:
    """The canopen sensor table and the kernel's state, fed by hand."""

    def __init__(self, fm: FrameMap):
        self.codecs = [fm[n] for n in SENSOR_FRAMES]
        self.tab = sensor_table(self.codecs)
        self.st = fk.new_state(len(self.codecs))
        self.rej = np.zeros(len(fk.REJECT_CAUSES), dtype=np.int64)
        self.m = hal.Measurements()

    def cycle(self, syncs: int, frames: list[tuple[int, float, int]]) -> int:
        """frames: (sensor j, position value, flags); every other sensor sends nothing."""
        batch = np.zeros((fk.BATCH_FRAMES, fk.FRAME_BYTES), dtype=np.uint8)
        for k, (j, value, flags) in enumerate(frames):
            codec = self.codecs[j]
            out = bytearray(codec.dlc)
            codec.encode([value] * len(codec.signals), out)
            batch[k, 0] = j | flags
            batch[k, 1] = 1
            batch[k, 8:8 + codec.dlc] = list(out)
        return fk.accept_frames(self.tab, self.st, self.rej, batch,
                                np.arange(fk.BATCH_FRAMES, dtype=np.float64), len(frames),
                                True, syncs, True, self.m.float_rows, self.m.int_rows,
                                self.m.valid)

    def status(self, slot: int) -> int:
        return int(self.m.int_rows[hal.ROW_STATUS, slot])


def test_a_counterless_frame_counts_for_the_sync_it_follows(co_map):
    k = _Kernel(co_map)
    slot = signals.POSITION1_M
    taken = k.cycle(5, [(0, 0.125, 0)])
    assert taken & 1 and k.m.valid[slot] and k.m.float_rows[hal.ROW_VALUES, slot] == 0.125
    assert k.m.int_rows[hal.ROW_COUNTER, slot] == 5  # the SYNC it counts for
    # The same value again on the next SYNC is taken: a frozen value is the value checks'.
    k.cycle(6, [(0, 0.125, 0)])
    assert k.m.valid[slot] and k.status(slot) == signals.OK
    # No frame: missing, nothing carried over.
    k.cycle(7, [])
    assert not k.m.valid[slot] and k.status(slot) == signals.MISSING
    assert np.isnan(k.m.float_rows[hal.ROW_VALUES, slot])
    # A frame queued from the last window (it came after that window closed): late.
    k.cycle(8, [(0, 0.2, fk.DRAINED)])
    assert not k.m.valid[slot] and k.status(slot) == signals.LATE
    assert k.rej[fk.R_LATE] == 1
    # Two frames in one window (a late one and this SYNC's, in either order): neither used.
    taken = k.cycle(9, [(0, 0.2, 0), (0, 0.3, 0)])
    assert taken & 1  # nothing more to wait for
    assert not k.m.valid[slot] and k.status(slot) == signals.LATE
    assert k.rej[fk.R_DUPLICATE] == 1
    # A value outside its range is rejected as with a counter.
    k.cycle(10, [(0, 0.125, 0)])
    assert k.m.valid[slot]
    codec = k.codecs[0]
    batch = np.zeros((fk.BATCH_FRAMES, fk.FRAME_BYTES), dtype=np.uint8)
    batch[0, 1] = 1
    batch[0, 8:12] = list((3_000_000).to_bytes(4, "little"))  # 3 m: beyond [-2, 2]
    fk.accept_frames(k.tab, k.st, k.rej, batch, np.zeros(fk.BATCH_FRAMES), 1, True, 11,
                     True, k.m.float_rows, k.m.int_rows, k.m.valid)
    assert k.status(slot) == signals.OUT_OF_RANGE and codec.dlc == 4


def test_counterless_valve_frames_carry_only_the_set_point(co_map):
    valves = [co_map[n] for n in VALVE_FRAMES]
    tab = fk.frame_table(valves)
    values = np.zeros((2, tab.shape[1] - 1))
    outs = [np.zeros(c.dlc, dtype=np.uint8) for c in valves]
    fk.encode_valves(tab, values, np.array([5.0, -10.0]), 77, outs[0], outs[1])
    assert int.from_bytes(bytes(outs[0]), "little", signed=True) == 0x2000
    assert int.from_bytes(bytes(outs[1]), "little", signed=True) == -0x4000


# --- missing, late and frozen frames of counterless devices, in the loop --------------------

COUNTERLESS = {s.title: s for s in SCENARIOS if s.title in (
    "position frames stop", "position frames 4 ms late",
    "both positions stuck, counters running", "load cell stuck, counter running")}


@pytest.mark.parametrize("title", sorted(COUNTERLESS))
def test_counterless_devices_keep_their_faults_within_the_bounds(co_config, title):
    scenario = COUNTERLESS[title]
    r = run_scenario(co_config, scenario, channel=f"co-{title}")
    assert r.fault is not None and r.fault["cause"] == scenario.cause
    if r.bound_cycles is not None:  # docs/safety.md's bound for the cause
        assert 1 <= r.detection_cycles <= r.bound_cycles
    assert r.safe_from_fault and r.latched
    assert r.ok


def test_a_stuck_counterless_sensor_is_found_by_the_frozen_value_check(co_config):
    # With a counter the whole frame repeating is sensor_stale; without one the value
    # checks see a position that no longer moves while its valve is driven.
    scenario = replace(COUNTERLESS["both positions stuck, counters running"],
                       inject=("freeze:position1@1.0:counter=stop",
                               "freeze:position2@1.0:counter=stop"))
    r = run_scenario(co_config, scenario, channel="co-stuck")
    assert r.fault["cause"] == "position_frozen"
    assert 1 <= r.detection_cycles <= r.bound_cycles


# --- the loop and the simulated devices ------------------------------------------------------

def _sync_table(config, name: str) -> dict[str, float]:
    opts = runtime.RunOptions(case="sine", controller="pid_rise", backend="virtual",
                              channel=name, lockstep=True, progress=False, announce=False)
    out = runtime.run(config, opts)
    assert not out.faults
    return out.metrics(config.runtime.windows_s)["sync_error_max_m"]


def test_the_canopen_loop_has_the_default_profiles_sync_table(config, co_config):
    ours = _sync_table(co_config, "co-table")
    theirs = _sync_table(config, "ehs-table")
    assert set(ours) == set(theirs) == {"0-10", "10-30", "30-50"}
    for window, value in theirs.items():
        # The frames' quantization aside (0x6300's 10 V / 16384 against 1 mV): the abs
        # allowance is test_run_virtual's, a few 1 um position steps.
        assert ours[window] == pytest.approx(value, rel=0.02, abs=5e-6), window


def _node(config, fm: FrameMap, channel: str) -> tuple[SimNode, can.BusABC, can.BusABC]:
    node_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    ctl = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    sim = replace(config.hardware.sim_node, timing="lockstep")
    return SimNode(node_bus, fm, config.plant, sim, config.period_s), node_bus, ctl


def _valve_frame(fm: FrameMap, name: str, command_v: float) -> can.Message:
    codec = fm[name]
    out = bytearray(codec.dlc)
    codec.encode([command_v], out)
    return can.Message(arbitration_id=codec.frame_id, data=out, is_extended_id=False)


def _sync(fm: FrameMap) -> can.Message:
    return can.Message(arbitration_id=fm["SYNC"].frame_id, data=b"\x01", is_extended_id=False)


@pytest.mark.parametrize(("ttype", "at_next_sync"), [(1, True), (255, False)])
def test_a_synchronous_rpdo_is_actuated_at_the_next_sync(tmp_path, ttype, at_next_sync):
    directory = _config_dir(tmp_path, lambda t: t.replace("transmission_type: 255",
                                                          f"transmission_type: {ttype}"))
    config = load_config(directory, overrides=CANOPEN)
    fm = frame_map(config)
    assert fm.synchronous == (set(VALVE_FRAMES) if at_next_sync else set())
    node, node_bus, ctl = _node(config, fm, f"rpdo-{ttype}")
    try:
        node.handle(_sync(fm))
        node.handle(_valve_frame(fm, "AXIS1_VALVE", 2.5))
        failsafe = config.hardware.sim_node.failsafe_command_v
        assert node.valve_input_v[0] == (failsafe if at_next_sync else pytest.approx(2.5, abs=1e-3))
        node.handle(_sync(fm))
        assert node.valve_input_v[0] == pytest.approx(2.5, abs=1e-3)
    finally:
        node_bus.shutdown()
        ctl.shutdown()


def test_a_node_not_operational_sends_no_pdo_and_applies_no_set_point(co_config, co_map):
    node, node_bus, ctl = _node(co_config, co_map, "nmt-seam")
    try:
        assert all(node.operational.values()) and len(node.operational) == 7
        node.operational["position1"] = False
        node.operational["valve2"] = False
        node.handle(_sync(co_map))
        ids = set()
        while (msg := ctl.recv(0.0)) is not None:
            ids.add(msg.arbitration_id)
        sensors = {co_map[n].frame_id for n in SENSOR_FRAMES}
        assert ids & sensors == sensors - {co_map["AXIS1_POSITION"].frame_id}
        node.handle(_valve_frame(co_map, "AXIS1_VALVE", 1.0))
        node.handle(_valve_frame(co_map, "AXIS2_VALVE", 1.0))
        assert node.valve_input_v[0] == pytest.approx(1.0, abs=1e-3)
        assert node.valve_input_v[1] == co_config.hardware.sim_node.failsafe_command_v
    finally:
        node_bus.shutdown()
        ctl.shutdown()


def test_bench_loop_measures_a_profile_against_the_ehs_one_in_the_same_run(co_config,
                                                                             tmp_path):
    path = tmp_path / "loop.json"
    assert bench_loop(co_config, rate_hz=200.0, duration_s=0.5, block_s=0.25,
                      json_path=str(path), startup=False) == 0
    f = json.loads(path.read_text())
    pr = f["profile"]
    assert pr["name"] == "canopen" and pr["reference"] == "ehs"
    for q in ("p50", "p99"):
        assert pr["work_over_reference"][q] == f["runtime"]["work_us"][q] / pr[
            "reference_work_us"][q]
    assert set(f["goals"]) == {*GOALS, *PROFILE_GOALS, "overruns_own_work"} - {
        "startup_warm_s", "peak_rss_warm_mb"}


def test_profile_is_a_set_of_hardware_profile_wherever_set_is_taken():
    import argparse
    sub = next(a for a in cli.build_parser()._actions
               if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        if name in ("export", "ctl"):  # load no config: a run's file, a running run
            continue  # (test_overrides.py's NO_CONFIG)
        options = {o for a in parser._actions for o in a.option_strings}
        assert "--set" in options and "--profile" in options, name
    for command in ("run", "sim-node", "dbc", "bench"):
        args = cli.build_parser().parse_args([command, "--set", "runtime.rate_hz=300",
                                              "--profile", "canopen"])
        assert args.overrides == ["runtime.rate_hz=300", "hardware.profile=canopen"], command
    # The default list is never changed in place.
    assert cli.build_parser().parse_args(["run"]).overrides == []


def test_an_emcy_of_a_profile_node_is_a_latched_fault_naming_it(co_config, co_map,
                                                                request):
    """A node's EMCY (0x080 + node ID): counted with its device, code and CiA 301 meaning,
    and the fault `emcy` in the cycle it arrives, the monitor latched; an EMCY of a node the
    profile does not have is an unknown ID, as before."""
    channel = f"emcy-{request.node.name}"
    node_bus, bus, third = (InProcessBus(channel=channel) for _ in range(3))
    sim = replace(co_config.hardware.sim_node, timing="lockstep")
    node = SimNode(node_bus, co_map, co_config.plant, sim, co_config.period_s)
    backend = CanBackend(co_config.hardware, co_map, co_config.period_s, bus=bus,
                         peer=lambda: node.poll(0.0), lockstep=True)
    monitor = SafetyMonitor(co_config.safety, co_config.period_s, backend.heartbeat_names)
    valve = co_config.hardware.canopen.nodes["valve2"]
    try:
        backend.configure()
        backend.activate()
        codes = []
        for k in range(6):
            if k == 2:
                third.send(emcy_frame(127, 0x1000, 0x01))  # no such node: unknown
            if k == 4:
                third.send(emcy_frame(valve.node_id, 0x2310, 0x03))
            m = backend.read(k, k * co_config.period_s)
            codes.append(monitor.check_frames(k, m, backend.heartbeat_cycle, backend.stats))
            backend.write(backend.commands)
        assert backend.stats.rejected_by_cause.get("unknown_id", 0) >= 1
        assert backend.stats.emcy == 1
        assert codes[:4] == [0, 0, 0, 0] and codes[4] == CAUSE["emcy"].code
        assert monitor.fault == {**monitor.fault, "cause": "emcy", "device": "valve2",
                                 "node_id": valve.node_id, "error_code": "0x2310",
                                 "error_register": "0x03"}
        assert "current" in monitor.fault["meaning"].lower()
    finally:
        backend.shutdown()
        for b in (node_bus, bus, third):
            b.shutdown()
