"""The safety layer piece by piece, beside the scenario table of ehs_rt/apps/safety_table.py.

1. SafetyMonitor fed by hand-made Measurements and FrameStats (no bus): limits, warnings and
   their rate limit, hold-then-fault, stale counters, the leaky bucket, heartbeats, the latch,
   activation plausibility, frozen positions.
2. ehs_rt.config.inject.parse_injection: the documented examples and every kind of bad spec,
   from the command line and from hardware.yaml.
3. ``ehs-rt run`` as a process: state events, exit status, metrics, telemetry, log renderer.
4. Signals on a realtime run: SIGTERM while holding a fault, SIGUSR1 reset.
5. Injection in realtime mode, in-process; sensor frames two SYNCs late at the backend.
6. ``ehs-rt sim-node --inject``.
"""

from __future__ import annotations

import io
import json
import math
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import structlog

from ehs_rt import hal, log, runtime, signals
from ehs_rt.config import ConfigError, load_config
from ehs_rt.config import inject as inject_mod
from ehs_rt.config.inject import InjectionError, parse_injection
from ehs_rt.safety import CAUSE, HOLD, SafetyMonitor, describe
from ehs_rt.telemetry import read_telemetry

PERIOD_S = 0.005
NAN = math.nan
# Plausible values for every slot: rods at 0 m, 1 MPa in every chamber, no force; the
# optional velocities and the PLC set-point are not sent.
GOOD = (0.0, 0.0, 1e6, 1e6, 1e6, 1e6, 0.0) + (NAN,) * (signals.N_SIGNALS - signals.N_CONTROL)
IDX = {name: i for i, name in enumerate(signals.SIGNAL_NAMES)}


def _channel(request: pytest.FixtureRequest) -> str:
    """A channel name of this test's own (the in-process bus is keyed by channel)."""
    return "su-" + re.sub(r"[^A-Za-z0-9]+", "-", request.node.name).strip("-")


# === 1. SafetyMonitor, no bus =================================================================


class Recorder:
    """The ``warn`` callback: every call, in order."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, dict]] = []

    def __call__(self, kind: str, **values: object) -> None:
        self.calls.append((kind, values))

    def kinds(self) -> list[str]:
        return [kind for kind, _ in self.calls]

    def of(self, kind: str) -> list[dict]:
        return [values for k, values in self.calls if k == kind]


def meas(status: dict[str, int] | None = None, rejected: dict[str, float] | None = None,
         **values: float) -> hal.Measurements:
    """One cycle's Measurements: GOOD, with ``values`` by signal name; a signal given a
    status other than OK is invalid and NaN, as a backend publishes it."""
    v = list(GOOD)
    for name, x in values.items():
        v[IDX[name]] = x
    st = ([signals.OK] * signals.N_CONTROL
          + [signals.MISSING] * (signals.N_SIGNALS - signals.N_CONTROL))
    for name, s in (status or {}).items():
        st[IDX[name]] = s
        if s != signals.OK:
            v[IDX[name]] = NAN
    m = hal.Measurements()
    m.publish(v, [0.0] * signals.N_SIGNALS, [0] * signals.N_SIGNALS,
              [s == signals.OK for s in st], st)
    for name, x in (rejected or {}).items():
        m.rejected_value[IDX[name]] = x
    return m


def monitor(config, heartbeat_names: tuple[str, ...] = (), **changes):
    """A SafetyMonitor on config/safety.yaml with ``changes``, and its warn recorder."""
    warn = Recorder()
    mon = SafetyMonitor(replace(config.safety, **changes), PERIOD_S, heartbeat_names, warn=warn)
    return mon, warn


def check(mon: SafetyMonitor, k: int, m: hal.Measurements | None = None,
          command_v: tuple[float, float] = (0.0, 0.0), heartbeats: list[int] | None = None,
          stats: hal.FrameStats | None = None) -> int:
    return mon.check_inputs(k, m if m is not None else meas(), command_v,
                            heartbeats if heartbeats is not None else [],
                            stats if stats is not None else hal.FrameStats())


def test_the_default_limits_these_tests_assume(config):
    # The expected numbers below follow from these (config/safety.yaml).
    s = config.safety
    assert (s.max_missing_cycles, s.max_stale_cycles, s.frozen_position_cycles) == (3, 0, 20)
    assert (s.soft_stroke_min_m, s.soft_stroke_max_m) == (-1.35, 1.35)
    assert (s.pressure_max_pa, s.following_error_max_m, s.sync_error_max_m) == (6.5e6, 0.3,
                                                                                 0.005)
    assert (s.warn_fraction, s.warn_interval_s, s.max_bus_errors_per_s) == (0.8, 1.0, 10)
    assert s.heartbeat_timeout_s == 0.25 and s.frozen_min_command_v == 0.5
    assert config.period_s == PERIOD_S


def test_good_values_neither_warn_nor_fault(config):
    mon, warn = monitor(config)
    for k in range(50):
        assert check(mon, k) == 0
        assert mon.check_outputs(k, 0.0, 0.0, 0.0, 1.0, -1.0) == 0
    assert warn.calls == [] and mon.warnings == 0 and not mon.latched and mon.faults == []


def test_warnings_are_rate_limited_per_kind_with_the_number_held_back(config):
    mon, warn = monitor(config)  # warn_interval_s 1 s: 200 cycles
    n = 401
    for k in range(n):
        assert check(mon, k, meas(p1_cyl1_pa=6.0e6)) == 0  # above 80 % of 6.5 MPa
    pressure = warn.of("pressure_limit")
    assert [w["cycle"] for w in pressure] == [0, 200, 400]
    assert "held_back" not in pressure[0]
    assert [w["held_back"] for w in pressure[1:]] == [199, 199]
    assert pressure[1]["time_s"] == pytest.approx(1.0)
    assert pressure[0]["pressure_pa"] == 6.0e6
    assert mon.warnings == n  # every warning is counted, the held-back ones too
    assert not mon.latched


def test_each_kind_has_its_own_rate_limit(config):
    mon, warn = monitor(config, warn_interval_s=0.1)  # 20 cycles
    for k in range(25):
        # A pressure warning every cycle, a sync warning from cycle 10 on.
        y1 = 0.0045 if k >= 10 else 0.0
        assert check(mon, k, meas(p2_cyl2_pa=6.0e6, position1_m=y1)) == 0
    assert [w["cycle"] for w in warn.of("pressure_limit")] == [0, 20]
    assert warn.of("pressure_limit")[1]["held_back"] == 19
    assert [w["cycle"] for w in warn.of("sync_error")] == [10]  # not held back by pressure's


@pytest.mark.parametrize("values, kind", [
    ({"position1_m": 1.2, "position2_m": 1.2}, "soft_stroke_limit"),
    ({"position1_m": -1.2, "position2_m": -1.2}, "soft_stroke_limit"),
    ({"p2_cyl1_pa": 6.0e6}, "pressure_limit"),
    ({"position1_m": 0.0045}, "sync_error"),
])
def test_a_value_at_warn_fraction_of_its_limit_warns_but_does_not_fault(config, values, kind):
    mon, warn = monitor(config)
    assert check(mon, 7, meas(**values)) == 0
    assert warn.kinds() == [kind]
    assert warn.calls[0][1]["cycle"] == 7
    assert not mon.latched


@pytest.mark.parametrize("values, signal, fields", [
    ({"position1_m": 1.4, "position2_m": 1.4}, "position1_m",
     {"position_m": 1.4, "limit_m": 1.35}),
    ({"position1_m": -1.4, "position2_m": -1.4}, "position1_m",
     {"position_m": -1.4, "limit_m": -1.35}),
    # position 1 inside (warning zone), position 2 out: the stroke check comes before sync.
    ({"position1_m": 1.34, "position2_m": 1.36}, "position2_m",
     {"position_m": 1.36, "limit_m": 1.35}),
    ({"position1_m": -1.34, "position2_m": -1.36}, "position2_m",
     {"position_m": -1.36, "limit_m": -1.35}),
])
def test_soft_stroke_faults_on_both_sides(config, values, signal, fields):
    mon, _ = monitor(config)
    code = check(mon, 11, meas(**values))
    assert code == CAUSE["soft_stroke_limit"].code
    assert mon.fault == {"time_s": pytest.approx(11 * PERIOD_S), "cycle": 11,
                         "cause": "soft_stroke_limit", "code": code, "signal": signal, **fields}


def test_values_exactly_at_the_limits_do_not_fault(config):
    mon, _ = monitor(config)
    assert check(mon, 0, meas(position1_m=1.35, position2_m=1.35, p1_cyl2_pa=6.5e6)) == 0
    assert check(mon, 1, meas(position1_m=-1.35, position2_m=-1.35)) == 0
    assert check(mon, 2, meas(position1_m=0.005, position2_m=0.0)) == 0  # |y1 - y2| == limit
    assert mon.check_outputs(3, 0.0, 0.3, -0.3, 0.0, 0.0) == 0
    assert not mon.latched


def test_pressure_above_its_limit_faults(config):
    mon, _ = monitor(config)
    code = check(mon, 5, meas(p1_cyl2_pa=6.6e6))
    assert code == CAUSE["pressure_limit"].code
    assert mon.fault["cause"] == "pressure_limit"
    assert (mon.fault["signal"], mon.fault["pressure_pa"], mon.fault["limit_pa"]) == (
        "p1_cyl2_pa", 6.6e6, 6.5e6)


def test_sync_error_above_its_limit_faults(config):
    mon, _ = monitor(config)
    code = check(mon, 5, meas(position1_m=0.103, position2_m=0.097))
    assert code == CAUSE["sync_error"].code
    f = mon.fault
    assert f["cause"] == "sync_error" and f["limit_m"] == 0.005
    assert f["sync_error_m"] == pytest.approx(0.006)
    assert (f["position1_m"], f["position2_m"]) == (0.103, 0.097)


@pytest.mark.parametrize("position1_m, position2_m, signal", [
    (0.31, 0.0, "position1_m"), (0.0, -0.31, "position2_m")])
def test_following_error_warns_then_faults_in_check_outputs(config, position1_m, position2_m,
                                                            signal):
    mon, warn = monitor(config)
    assert mon.check_outputs(3, 0.0, 0.8 * position1_m, 0.8 * position2_m, 0.0, 0.0) == 0
    assert warn.kinds() == ["following_error"] and warn.calls[0][1]["signal"] == signal
    code = mon.check_outputs(4, 0.0, position1_m, position2_m, 0.0, 0.0)
    assert code == CAUSE["following_error"].code
    f = mon.fault
    assert (f["cause"], f["signal"], f["cycle"], f["limit_m"]) == ("following_error", signal,
                                                                    4, 0.3)
    assert f["error_m"] == pytest.approx(0.31) and f["reference_m"] == 0.0


@pytest.mark.parametrize("name, value", [
    ("position1_m", NAN), ("p2_cyl2_pa", math.inf), ("force_n", -math.inf)])
def test_a_value_that_is_not_finite_is_out_of_range(config, name, value):
    mon, _ = monitor(config)
    code = check(mon, 2, meas(**{name: value}))  # valid per the backend, but not a number
    assert code == CAUSE["sensor_out_of_range"].code
    assert mon.fault["signal"] == name
    v = mon.fault["value"]
    assert (math.isnan(v) and math.isnan(value)) or v == value


def test_a_frame_rejected_as_out_of_range_faults_at_once_with_its_value(config):
    mon, _ = monitor(config)
    code = check(mon, 0, meas(status={"force_n": signals.OUT_OF_RANGE},
                              rejected={"force_n": 1e9}))
    assert code == CAUSE["sensor_out_of_range"].code
    assert (mon.fault["signal"], mon.fault["value"]) == ("force_n", 1e9)


@pytest.mark.parametrize("command", [(NAN, 0.0), (0.0, math.inf), (0.0, NAN)])
def test_a_command_that_is_not_finite_is_controller_output_invalid(config, command):
    mon, _ = monitor(config)
    code = mon.check_outputs(9, 0.0, 0.0, 0.0, *command)
    assert code == CAUSE["controller_output_invalid"].code
    assert mon.fault["signal"] == ("command1_v" if not math.isfinite(command[0])
                                   else "command2_v")


@pytest.mark.parametrize("status, cause", [
    (signals.MISSING, "sensor_missing"), (signals.LATE, "sensor_late"),
    (signals.COUNTER_JUMP, "sensor_frame_invalid"), (signals.WRONG_DLC, "sensor_frame_invalid")])
@pytest.mark.parametrize("limit", [0, 3, 5])
def test_n_invalid_cycles_hold_and_the_next_faults(config, status, cause, limit):
    mon, warn = monitor(config, max_missing_cycles=limit)
    bad = meas(status={"position2_m": status})
    for k in range(limit):
        assert check(mon, k, bad) == HOLD
    assert not mon.latched
    assert check(mon, limit, bad) == CAUSE[cause].code
    f = mon.fault
    assert (f["cause"], f["signal"], f["cycle"]) == (cause, "position2_m", limit)
    assert (f["status"], f["consecutive_cycles"]) == (signals.STATUS_NAMES[status], limit + 1)
    if limit:  # each held cycle warns (rate limited: the first one shows)
        kind = "sensor_frame_" + signals.STATUS_NAMES[status]
        assert [w["consecutive_cycles"] for w in warn.of(kind)] == [1]


def test_a_valid_cycle_in_between_resets_the_count(config):
    mon, _ = monitor(config)  # max_missing_cycles 3
    bad = meas(status={"position1_m": signals.MISSING})
    k = 0
    for _ in range(5):
        for _ in range(3):
            assert check(mon, k, bad) == HOLD
            k += 1
        assert check(mon, k) == 0
        k += 1
    assert not mon.latched
    for _ in range(3):
        assert check(mon, k, bad) == HOLD
        k += 1
    assert check(mon, k, bad) == CAUSE["sensor_missing"].code
    assert mon.fault["consecutive_cycles"] == 4


def test_the_count_is_per_signal(config):
    mon, _ = monitor(config)
    k = 0
    for name in ("position1_m", "force_n", "position1_m", "p1_cyl1_pa"):
        for _ in range(3):
            assert check(mon, k, meas(status={name: signals.MISSING})) == HOLD
            k += 1
    assert not mon.latched


def test_a_repeated_counter_faults_at_once_with_max_stale_cycles_0(config):
    mon, _ = monitor(config, max_stale_cycles=0)
    assert check(mon, 4, meas(status={"p1_cyl1_pa": signals.STALE})) == CAUSE["sensor_stale"].code
    assert (mon.fault["cause"], mon.fault["signal"], mon.fault["consecutive_cycles"]) == (
        "sensor_stale", "p1_cyl1_pa", 1)


def test_max_stale_cycles_2_holds_two_stale_cycles(config):
    mon, _ = monitor(config, max_stale_cycles=2)
    stale = meas(status={"force_n": signals.STALE})
    assert check(mon, 0, stale) == HOLD
    assert check(mon, 1, stale) == HOLD
    assert check(mon, 2, meas()) == 0  # a good cycle resets the run
    assert check(mon, 3, stale) == HOLD
    assert check(mon, 4, stale) == HOLD
    assert check(mon, 5, stale) == CAUSE["sensor_stale"].code
    assert mon.fault["consecutive_cycles"] == 3


def test_a_stale_sensor_is_reported_as_stale_whatever_the_missing_limit(config):
    mon, _ = monitor(config, max_stale_cycles=5, max_missing_cycles=3)
    bound = {d["cause"]: d["detection_cycles"] for d in describe(mon.config, PERIOD_S)}
    stale = meas(status={"position1_m": signals.STALE})
    for k in range(20):
        if check(mon, k, stale) > 0:
            break
    assert mon.latched
    assert mon.fault["cause"] == "sensor_stale"
    assert mon.fault["cycle"] + 1 <= bound["sensor_stale"]


def test_bus_errors_slower_than_the_limit_never_fault(config):
    mon, warn = monitor(config)  # 10 per second: the bucket drains 0.05 a cycle
    stats = hal.FrameStats()
    for k in range(20000):  # 100 s
        if k % 25 == 0:  # 8 per second
            stats.error_frames += 1
        assert check(mon, k, stats=stats) == 0
    assert not mon.latched
    assert warn.of("bus_errors")  # they are warned about, rate limited
    assert len(warn.of("bus_errors")) == 100  # one a second


def test_bus_errors_exactly_at_the_limit_never_fault(config):
    mon, _ = monitor(config)
    stats = hal.FrameStats()
    for k in range(20000):
        if k % 20 == 0:  # 10 per second, the bucket's leak exactly
            stats.receive_errors += 1
        assert check(mon, k, stats=stats) == 0


def test_bus_errors_faster_than_the_limit_fault(config):
    mon, _ = monitor(config)
    stats = hal.FrameStats()
    errors = 0
    for k in range(2000):
        if k % 10 == 0:  # 20 per second: the bucket gains 0.5 per error
            if k % 20 == 0:
                stats.error_frames += 1
            else:
                stats.send_errors += 1
            errors += 1
        code = check(mon, k, stats=stats)
        if code:
            break
    assert code == CAUSE["bus_errors"].code
    # After the n-th error the bucket holds about 0.5 n + 0.5; past 10 at the 20th.
    assert 19 <= errors <= 21
    f = mon.fault
    assert f["limit_per_s"] == 10
    assert f["error_frames"] + f["send_errors"] + f["receive_errors"] == errors


def test_a_burst_above_the_limit_faults_in_its_cycle(config):
    mon, _ = monitor(config)
    stats = hal.FrameStats()
    assert check(mon, 0, stats=stats) == 0
    stats.error_frames = 10
    assert check(mon, 1, stats=stats) == 0  # 10: at the limit, not above
    mon2, _ = monitor(config)
    stats2 = hal.FrameStats()
    assert check(mon2, 0, stats=stats2) == 0
    stats2.error_frames = 11
    assert check(mon2, 1, stats=stats2) == CAUSE["bus_errors"].code


def test_errors_before_arm_do_not_count(config):
    mon, _ = monitor(config)
    stats = hal.FrameStats(error_frames=500, send_errors=20)
    mon.arm(10, stats)
    for k in range(10, 100):
        assert check(mon, k, stats=stats) == 0


def test_a_bus_off_before_arm_is_not_forgotten(config):
    """Issue 14: arm() took the bus-off count as its baseline, so a bus-off before activation
    was never reported."""
    mon, _ = monitor(config)
    stats = hal.FrameStats(error_frames=1, bus_off=1)
    mon.arm(10, stats)
    assert check(mon, 10, stats=stats) == CAUSE["bus_off"].code
    assert (mon.fault["cause"], mon.fault["cycle"]) == ("bus_off", 10)


def test_bus_off_faults_at_once(config):
    mon, _ = monitor(config)
    stats = hal.FrameStats()
    assert check(mon, 0, stats=stats) == 0
    stats.bus_off += 1
    stats.error_frames += 1
    assert check(mon, 1, stats=stats) == CAUSE["bus_off"].code
    assert (mon.fault["cause"], mon.fault["cycle"], mon.fault["error_frames"]) == ("bus_off",
                                                                                   1, 1)


def _lost_oracle(pattern, window: int, fraction: float) -> int | None:
    """The first cycle whose last ``window`` cycles hold more than ``fraction`` of them
    invalid (pattern(k) True: invalid), by plain counting."""
    history = []
    for k in range(10_000):
        history.append(pattern(k))
        if sum(history[-window:]) > fraction * window:
            return k
    return None


@pytest.mark.parametrize("name, pattern", [
    ("3 of every 4 lost", lambda k: k % 4 != 3),
    ("2 of every 3 lost", lambda k: k % 3 != 0),
    ("bursts of 3 in 5", lambda k: k % 5 < 3)])
def test_frames_lost_often_but_never_4_in_a_row_fault_as_sensor_frames_lost(config, name,
                                                                            pattern):
    """Issue 14, item 13: losing 3 of every 4 frames for 9 s never faulted (only 'in a row'
    counted)."""
    mon, _ = monitor(config)  # max_missing_cycles 3; more than 0.5 of 1 s
    expected = _lost_oracle(pattern, 200, 0.5)
    assert expected is not None and expected < 9 / PERIOD_S
    bad = meas(status={"p2_cyl1_pa": signals.MISSING})
    for k in range(expected):
        assert check(mon, k, bad if pattern(k) else meas()) in (0, HOLD), name
    assert check(mon, expected, bad) == CAUSE["sensor_frames_lost"].code
    f = mon.fault
    assert (f["cause"], f["signal"], f["window_cycles"], f["limit_fraction"]) == (
        "sensor_frames_lost", "p2_cyl1_pa", 200, 0.5)
    assert f["invalid_cycles"] == 101


def test_half_the_frames_lost_is_at_the_limit_and_does_not_fault(config):
    mon, _ = monitor(config)
    bad = meas(status={"position1_m": signals.LATE})
    for k in range(int(9 / PERIOD_S)):
        assert check(mon, k, bad if k % 2 else meas()) in (0, HOLD)
    assert not mon.latched


def test_frames_lost_on_different_signals_are_counted_apart(config):
    mon, _ = monitor(config)
    names = ("position1_m", "position2_m", "force_n")
    for k in range(int(9 / PERIOD_S)):  # each signal lost 1 in 2, all together 3 in 4
        name = names[k % 4] if k % 4 < 3 else None
        assert check(mon, k, meas(status={name: signals.MISSING}) if name else meas()) in (
            0, HOLD)
    assert not mon.latched


def test_arm_starts_the_lost_frames_window_afresh(config):
    mon, _ = monitor(config)
    bad = meas(status={"force_n": signals.COUNTER_JUMP})
    for k in range(100):
        check(mon, k, bad if k % 4 != 3 else meas())  # 75 of 100 lost
    mon.arm(100, hal.FrameStats())
    for k in range(100, 233):  # 100 more lost after arm: 100, not above the limit
        assert check(mon, k, bad if k % 4 != 3 else meas()) in (0, HOLD)
    assert not mon.latched


EXPECTED_FRAMES = 8.15  # per cycle: 5 sensors, 3 echoes, 3 heartbeats at 100 ms and 200 Hz


def _feed_frames(mon: SafetyMonitor, per_cycle, cycles: int, start: int = 0,
                 stats: hal.FrameStats | None = None) -> int | None:
    """Cycles with per_cycle(k) frames taken off the bus; the cycle babbling_bus trips."""
    stats = stats or hal.FrameStats()
    for k in range(start, start + cycles):
        stats.bus_frames += per_cycle(k)
        code = mon.check_bus(k, stats)
        if code:
            assert code == CAUSE["babbling_bus"].code
            return k
    return None


def test_the_read_bound_is_twice_the_allowed_frames(config):
    mon, _ = monitor(config)  # babbling_margin 2
    assert mon.watch_frame_rate(EXPECTED_FRAMES) == math.ceil(2 * 2 * EXPECTED_FRAMES)
    assert mon.frames_allowed_per_cycle == pytest.approx(2 * EXPECTED_FRAMES)


def test_a_bus_at_its_allowance_is_not_babbling(config):
    mon, _ = monitor(config)
    mon.watch_frame_rate(EXPECTED_FRAMES)
    # Twice the expected frames, every cycle, as integers around the allowance.
    assert _feed_frames(mon, lambda k: 16 + (k % 20 == 0) * 6, 20_000) is None
    # Unwatched (a backend without a bus to watch): never.
    assert _feed_frames(monitor(config)[0], lambda k: 10_000, 1000) is None


@pytest.mark.parametrize("times", [1.1, 1.5, 2.0, 100.0])
def test_frames_beyond_the_allowance_are_babbling_bus_within_100_ms(config, times):
    """Issue 14, item 10: a flood stalled the loop; a babbling bus is a fault, within 100 ms
    at any rate 10 % above the allowance (20 cycles at 200 Hz)."""
    mon, _ = monitor(config)
    bound = mon.watch_frame_rate(EXPECTED_FRAMES)
    allowed = mon.frames_allowed_per_cycle
    # A read takes at most its bound, so the fastest flood shows as that many per cycle.
    per_cycle = min(bound, math.ceil(times * allowed))
    k = _feed_frames(mon, lambda k: per_cycle, 100)
    assert k is not None and k + 1 <= 2 + 2 / (per_cycle / allowed - 1) + 1e-9
    assert k + 1 <= 0.1 / PERIOD_S
    f = mon.fault
    assert (f["cause"], f["frames"], f["allowed_per_s"]) == ("babbling_bus", per_cycle,
                                                             round(allowed / PERIOD_S, 1))
    if times >= 2.0:
        assert k <= 2  # by the 3rd cycle at the read bound: before 4 starved sensor frames


def test_the_babbling_bucket_drains_over_the_cycles_it_did_not_look(config):
    mon, _ = monitor(config)
    mon.watch_frame_rate(EXPECTED_FRAMES)
    stats = hal.FrameStats()
    assert _feed_frames(mon, lambda k: 8, 10, stats=stats) is None
    # 500 cycles not looked at (a fault held, then a reset): 8 frames a cycle came meanwhile.
    stats.bus_frames += 8 * 500
    assert _feed_frames(mon, lambda k: 8, 10, start=510, stats=stats) is None
    # 500 cycles of a flood at 3 times the allowance meanwhile: babbling at the first look.
    stats.bus_frames += round(3 * mon.frames_allowed_per_cycle * 500)
    assert _feed_frames(mon, lambda k: 8, 10, start=1020, stats=stats) == 1020


def test_a_single_cycle_ending_past_max_stall_s_is_cycle_stall(config):
    """Issue 14, item 11: a single 205 ms stall ended with exit 0 (only 10 overruns in a row
    counted)."""
    mon, _ = monitor(config)
    assert config.safety.max_stall_s == config.hardware.sim_node.valve_timeout_s == 0.05
    assert mon.check_stall(7, 0.05) == 0
    assert mon.check_stall(7, NAN) == 0  # lockstep: no deadline
    assert not mon.latched
    assert mon.check_stall(8, 0.205) == CAUSE["cycle_stall"].code
    assert (mon.fault["cause"], mon.fault["cycle"], mon.fault["stall_ms"],
            mon.fault["limit_ms"]) == ("cycle_stall", 8, 205.0, 50.0)


def test_a_bus_off_is_seen_by_check_bus_before_any_arm(config):
    mon, _ = monitor(config)
    assert mon.check_bus(0, hal.FrameStats()) == 0
    assert mon.check_bus(1, hal.FrameStats(error_frames=1, bus_off=1)) == CAUSE["bus_off"].code


HEARTBEATS = ("node1", "node2")


def test_a_device_never_heard_of_gets_its_timeout_from_arm(config):
    mon, _ = monitor(config, HEARTBEATS)  # 0.25 s: 50 cycles
    assert mon.heartbeat_timeout_cycles == 50
    mon.arm(100, hal.FrameStats())
    for k in range(100, 151):
        assert check(mon, k, heartbeats=[-1, k]) == 0  # node 2 heard every cycle
    assert check(mon, 151, heartbeats=[-1, 151]) == CAUSE["heartbeat_lost"].code
    f = mon.fault
    assert (f["device"], f["age_cycles"], f["last_cycle"]) == ("node1", 51, -1)
    assert f["age_s"] == pytest.approx(51 * PERIOD_S) and f["timeout_s"] == 0.25


def test_heartbeat_age_counts_from_the_last_heartbeat(config):
    mon, _ = monitor(config, HEARTBEATS)
    mon.arm(0, hal.FrameStats())
    last = [-1, -1]
    for k in range(171):
        if k <= 120 and k % 20 == 0:  # every 0.1 s up to cycle 120, then silent
            last = [k, k]
        assert check(mon, k, heartbeats=list(last)) == 0
    assert check(mon, 171, heartbeats=list(last)) == CAUSE["heartbeat_lost"].code
    assert (mon.fault["device"], mon.fault["last_cycle"], mon.fault["age_cycles"]) == (
        "node1", 120, 51)


def test_heartbeat_timeout_0_disables_the_check(config):
    mon, _ = monitor(config, HEARTBEATS, heartbeat_timeout_s=0.0)
    assert mon.heartbeat_timeout_cycles == 0
    for k in range(2000):
        assert check(mon, k, heartbeats=[-1, -1]) == 0


def test_the_latch_keeps_the_first_fault_until_reset(config):
    mon, _ = monitor(config)
    assert mon.reset() is False  # nothing latched
    assert mon.trip(10, "sync_error", sync_error_m=0.01) == CAUSE["sync_error"].code
    mon.trip(11, "bus_off")
    assert mon.latched
    assert mon.fault == {"time_s": pytest.approx(0.05), "cycle": 10, "cause": "sync_error",
                         "code": CAUSE["sync_error"].code, "sync_error_m": 0.01}
    assert len(mon.faults) == 1
    assert mon.reset() is True
    assert not mon.latched and mon.fault is None
    assert mon.reset() is False
    assert len(mon.faults) == 1  # the history stays
    mon.trip(300, "heartbeat_lost", device="node1")
    mon.trip(301, "pressure_limit")
    assert [f["cause"] for f in mon.faults] == ["sync_error", "heartbeat_lost"]
    assert mon.fault is mon.faults[-1] and mon.fault["time_s"] == pytest.approx(1.5)


def test_implausible_lists_every_reason(config):
    mon, _ = monitor(config)
    assert mon.implausible(meas(), 0.0) == []
    assert mon.implausible(meas(position1_m=0.2, position2_m=-0.2), 0.0) == []  # within 0.3
    assert mon.implausible(meas(status={"position1_m": signals.MISSING,
                                        "force_n": signals.STALE}), 0.0) == [
        "position1_m missing", "force_n stale"]
    reasons = mon.implausible(meas(position1_m=1.4, position2_m=1.3), 1.35)
    assert len(reasons) == 1 and reasons[0].startswith("position1_m 1.4 m outside the soft")
    reasons = mon.implausible(meas(position1_m=0.5, position2_m=0.5), 0.0)
    assert len(reasons) == 2
    assert reasons[0].startswith("position1_m 0.5 m is 0.5 m from the trajectory's start 0 m")
    assert reasons[1].startswith("position2_m 0.5 m is 0.5 m from the trajectory's start")
    assert "following_error_max_m 0.3" in reasons[0]
    reasons = mon.implausible(meas(p2_cyl1_pa=7e6), 0.0)
    assert reasons == ["p2_cyl1_pa 7e+06 Pa above the limit"]
    assert "force_n not finite" in mon.implausible(meas(force_n=math.inf), 0.0)


def _moving(k: int) -> dict[str, float]:
    """Pressures and force that change every cycle, as they do while a valve is driven."""
    return {name: GOOD[IDX[name]] + 1e3 * (k % 7) for name in
            ("p1_cyl1_pa", "p2_cyl1_pa", "p1_cyl2_pa", "p2_cyl2_pa", "force_n")}


def _frozen_trip_cycle(mon: SafetyMonitor, command_v: tuple[float, float], cycles: int,
                       position=lambda k: 0.1, cause: str = "position_frozen",
                       **fixed: float) -> int | None:
    """The cycle a frozen-value check trips (None: not in ``cycles``); ``fixed`` signals keep
    their value, the others move."""
    for k in range(cycles):
        y = position(k)
        code = check(mon, k, meas(position1_m=y + 1e-6 * k if cause != "position_frozen" else y,
                                  position2_m=y + 1e-6 * k if cause != "position_frozen" else y,
                                  **{**_moving(k), **fixed}), command_v=command_v)
        if code:
            assert code == CAUSE[cause].code
            return k
    return None


def test_a_frozen_position_faults_while_its_valve_is_driven(config):
    mon, _ = monitor(config)  # 20 cycles, 0.5 V
    # The first reading sets the value; the 20th repeat of it faults.
    assert _frozen_trip_cycle(mon, (0.5, 0.0), 100) == 20
    f = mon.fault
    assert (f["signal"], f["position_m"], f["command_v"], f["cycles"]) == ("position1_m", 0.1,
                                                                           0.5, 20)
    mon2, _ = monitor(config)
    assert _frozen_trip_cycle(mon2, (0.0, -0.7), 100) == 20
    assert mon2.fault["signal"] == "position2_m"


def test_a_frozen_position_below_frozen_min_command_v_does_not_fault(config):
    mon, _ = monitor(config)
    assert _frozen_trip_cycle(mon, (0.49, -0.49), 500) is None


def test_a_changing_position_resets_the_frozen_count(config):
    mon, _ = monitor(config)
    # A new value every 15 cycles: never 20 repeats.
    assert _frozen_trip_cycle(mon, (1.0, 1.0), 600, lambda k: 0.1 + 1e-6 * (k // 15)) is None
    mon2, _ = monitor(config)
    # One change at cycle 10: the count starts again there, the fault comes 20 later.
    assert _frozen_trip_cycle(mon2, (1.0, 0.0), 100, lambda k: 0.1 if k < 10 else 0.2) == 30


@pytest.mark.parametrize("signal, command_v", [
    ("p1_cyl1_pa", (0.5, 0.0)), ("p2_cyl1_pa", (-0.6, 0.0)), ("p1_cyl2_pa", (0.0, 0.5)),
    ("p2_cyl2_pa", (0.0, 2.0)), ("force_n", (0.0, -0.5)), ("force_n", (0.5, 0.0))])
def test_a_stuck_pressure_or_load_cell_is_value_frozen_while_a_valve_is_driven(
        config, signal, command_v):
    """Issue 14, item 13: a stuck pressure transducer or load cell (value frozen, counter
    running) was never detected."""
    mon, _ = monitor(config, frozen_pressure_cycles=300, frozen_force_cycles=40)
    cycles = 40 if signal == "force_n" else 300
    assert _frozen_trip_cycle(mon, command_v, 1000, cause="value_frozen",
                              **{signal: 1.234e6}) == cycles
    f = mon.fault
    assert (f["cause"], f["signal"], f["value"], f["cycles"]) == ("value_frozen", signal,
                                                                  1.234e6, cycles)
    assert f["command_v"] == max(command_v, key=abs)


@pytest.mark.parametrize("signal", ["p1_cyl1_pa", "p2_cyl2_pa", "force_n"])
def test_a_constant_pressure_or_force_with_the_valves_at_rest_is_not_frozen(config, signal):
    # Valves closed, rods at rest: the pressures and the force may stay put for ever.
    mon, _ = monitor(config, frozen_pressure_cycles=300, frozen_force_cycles=40)
    assert _frozen_trip_cycle(mon, (0.49, -0.49), 2000, cause="value_frozen",
                              **{signal: 1.234e6}) is None


def test_a_pressure_held_for_less_than_its_window_while_driven_is_not_frozen(config):
    # A slow steady motion holds a pressure within one DBC step (1 kPa) for a while: the
    # paper's slow_sine with pid held one for 302 cycles, under the default 600.
    assert config.safety.frozen_pressure_cycles == 600
    mon, _ = monitor(config)
    held = {"p1_cyl1_pa": 2e6}
    assert _frozen_trip_cycle(mon, (1.0, 1.0), 599, cause="value_frozen", **held) is None
    assert _frozen_trip_cycle(monitor(config)[0], (1.0, 1.0), 601, cause="value_frozen",
                              **held) == 600


def test_cycles_at_rest_pause_the_frozen_value_count(config):
    """A sine's valve command crosses zero every half period: the driven cycles add up over
    the pauses (a stuck pressure is found during the paper's sine case too)."""
    mon, _ = monitor(config, frozen_pressure_cycles=300)
    k, driven = 0, 0
    while not mon.latched and k < 2000:
        command_v = (1.0, 1.0) if k % 3 else (0.0, 0.0)  # at rest one cycle in three
        driven += k % 3 != 0
        check(mon, k, meas(position1_m=1e-6 * k, position2_m=1e-6 * k,
                           **{**_moving(k), "p2_cyl2_pa": 3e6}), command_v=command_v)
        k += 1
    assert (mon.fault["cause"], mon.fault["signal"], mon.fault["cycles"]) == (
        "value_frozen", "p2_cyl2_pa", 300)
    assert driven == 300


# === 2. parse_injection ========================================================================

INF = math.inf
# Every example of the module docstring, and the fields it documents.
EXAMPLES = {
    "drop:position1@2.0": ("drop", "position1", 2.0, INF, NAN, "", "AXIS1_POSITION"),
    "drop:heartbeat1@2.0:for=0.5": ("drop", "heartbeat1", 2.0, 0.5, NAN, "",
                                    "AXIS1_HEARTBEAT"),
    "freeze:position2@1.0": ("freeze", "position2", 1.0, INF, NAN, "run", "AXIS2_POSITION"),
    "freeze:position2@1.0:counter=stop": ("freeze", "position2", 1.0, INF, NAN, "stop",
                                          "AXIS2_POSITION"),
    "bias:pressure1@3.0:2e5": ("bias", "pressure1", 3.0, INF, 2e5, "", "AXIS1_PRESSURE"),
    "noise:force@3.0:50": ("noise", "force", 3.0, INF, 50.0, "", "LOADCELL_FORCE"),
    "delay:position1@1.0:0.004": ("delay", "position1", 1.0, INF, 0.004, "", "AXIS1_POSITION"),
    "corrupt:pressure2@1.0:dlc": ("corrupt", "pressure2", 1.0, INF, NAN, "dlc",
                                  "AXIS2_PRESSURE"),
    "scale:position1@0:10": ("scale", "position1", 0.0, INF, 10.0, "", "AXIS1_POSITION"),
    "reverse:pressure2@0": ("reverse", "pressure2", 0.0, INF, NAN, "", "AXIS2_PRESSURE"),
    "reverse:valve1@0": ("reverse", "valve1", 0.0, INF, NAN, "", "AXIS1_VALVE"),
    "silence:all@2.0": ("silence", "all", 2.0, INF, NAN, "", ""),
    "busoff:bus@2.0": ("busoff", "bus", 2.0, INF, NAN, "", ""),
    "error_frames:bus@2.0:50": ("error_frames", "bus", 2.0, INF, 50.0, "", ""),
    # A CANopen profile's devices (the node checked against the profile by the preflight).
    "no_boot:position2@0": ("no_boot", "position2", 0.0, INF, NAN, "", ""),
    "wrong_device_type:pressure1@0:0x00020196": ("wrong_device_type", "pressure1", 0.0, INF,
                                                 float(0x00020196), "", ""),
    "sdo_abort:valve2@0:0x1017": ("sdo_abort", "valve2", 0.0, INF, float(0x1017), "", ""),
    "stuck_disabled:valve1@0": ("stuck_disabled", "valve1", 0.0, INF, NAN, "", ""),
    "emcy:valve1@1.0:0x5000": ("emcy", "valve1", 1.0, INF, float(0x5000), "", ""),
    "pre_operational:valve1@1.0": ("pre_operational", "valve1", 1.0, INF, NAN, "", ""),
}
# Named in the docstring but not written out whole, and the defaults.
MORE = {
    "corrupt:pressure2@1.0:range": ("corrupt", "pressure2", 1.0, INF, NAN, "range",
                                    "AXIS2_PRESSURE"),
    "error_frames:bus@2.0": ("error_frames", "bus", 2.0, INF, 100.0, "", ""),
    " bias:position2@0:-0.01,for=1.5 ": ("bias", "position2", 0.0, 1.5, -0.01, "",
                                         "AXIS2_POSITION"),
    "sdo_abort:valve2@0:0x1600,sub=1,code=0x06040041": ("sdo_abort", "valve2", 0.0, INF,
                                                        float(0x1600), "", ""),
}


def test_sdo_abort_takes_the_sub_index_and_the_abort_code():
    inj = parse_injection("sdo_abort:valve2@0:0x1600,sub=1,code=0x06040041")
    assert (inj.subindex, inj.code, inj.node_fault) == (1, 0x06040041, True)
    default = parse_injection("sdo_abort:valve2@0:0x1017")
    assert (default.subindex, default.code) == (0, 0x08000020)


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def test_the_docstring_lists_exactly_the_examples_tested():
    documented = re.findall(r"^    (\S+:\S+@\S+)", inject_mod.__doc__, flags=re.MULTILINE)
    assert documented and set(documented) == set(EXAMPLES)


@pytest.mark.parametrize("spec", [*EXAMPLES, *MORE])
def test_every_example_parses_to_its_documented_fields(spec):
    kind, target, time_s, duration_s, value, mode, frame = {**EXAMPLES, **MORE}[spec]
    inj = parse_injection(spec)
    assert (inj.kind, inj.target, inj.time_s, inj.mode, inj.frame) == (kind, target, time_s,
                                                                       mode, frame)
    assert _same(inj.duration_s, duration_s) and _same(inj.value, value)
    assert inj.spec == spec.strip()


def test_for_bounds_the_active_interval():
    inj = parse_injection("drop:heartbeat1@2.0:for=0.5")
    assert [inj.active(t) for t in (1.99, 2.0, 2.25, 2.49, 2.5, 3.0)] == [
        False, True, True, True, False, False]
    forever = parse_injection("drop:position1@2.0")
    assert not forever.active(1.0) and forever.active(2.0) and forever.active(1e6)


BAD = [
    ("oops:position1@1.0", "unknown kind 'oops' (known: drop, freeze, bias"),
    ("freeze:heartbeat1@1.0", "freeze takes a target among position1, position2, pressure1"),
    ("drop:bus@1.0", "drop takes a target among position1"),
    ("silence:position1@1.0", "silence takes a target among all, got 'position1'"),
    ("busoff:all@1.0", "busoff takes a target among bus, got 'all'"),
    ("error_frames:all@1.0:5", "error_frames takes a target among bus"),
    ("bias:position1@1.0", "bias needs an argument: offset in SI units (m, Pa, N)"),
    ("noise:force@1.0", "noise needs an argument: standard deviation"),
    ("delay:position1@1.0", "delay needs an argument: delay in s"),
    ("corrupt:pressure2@1.0", "corrupt needs an argument: dlc or range"),
    ("corrupt:pressure2@1.0:bits", "corrupt takes dlc or range, got 'bits'"),
    ("drop:position1@1.0:5", "unexpected argument '5'"),
    ("silence:all@1.0:all", "unexpected argument 'all'"),
    ("bias:position1@1.0:1,2", "unexpected argument '2'"),
    ("drop:position1@1.0:when=3", "unknown argument 'when' (known: for)"),
    ("freeze:position1@1.0:speed=3", "unknown argument 'speed' (known: for, counter)"),
    ("drop:position1@1.0:counter=stop", "unknown argument 'counter' (known: for)"),
    ("freeze:position1@1.0:counter=maybe", "counter= must be run or stop, got 'maybe'"),
    ("drop:position1@-1", "the start time must be >= 0 s, got -1"),
    ("drop:position1@1.0:for=0", "for= must be > 0 s, got 0"),
    ("drop:position1@1.0:for=-0.5", "for= must be > 0 s, got -0.5"),
    ("drop:position1@soon", "expected the start time in s as a number, got 'soon'"),
    ("drop:position1@", "expected the start time in s as a number, got ''"),
    ("bias:position1@1.0:high", "expected offset in SI units (m, Pa, N) as a number, got 'high'"),
    ("drop:position1@1.0:for=long", "expected a duration in s as a number, got 'long'"),
    ("drop:position1@nan", "expected the start time in s as a finite number, got 'nan'"),
    ("drop:position1@inf", "expected the start time in s as a finite number, got 'inf'"),
    ("drop:position1@1e400", "as a finite number, got '1e400'"),
    ("noise:force@1.0:inf", "expected standard deviation in SI units (m, Pa, N) as a finite"),
    ("bias:pressure1@1.0:-nan", "as a finite number, got '-nan'"),
    ("drop:position1@1.0:for=nan", "expected a duration in s as a finite number"),
    ("noise:force@1.0:0", "standard deviation in SI units (m, Pa, N) must be > 0, got 0"),
    ("delay:position1@1.0:-0.004", "delay in s must be > 0, got -0.004"),
    ("error_frames:bus@1.0:0", "error frames per second must be > 0, got 0"),
    ("drop", "expected KIND:TARGET@TIME[:ARGS], e.g. drop:position1@2.0"),
    ("drop:position1", "expected KIND:TARGET@TIME[:ARGS]"),
    ("drop@1.0", "expected KIND:TARGET@TIME[:ARGS]"),
    ("no_boot:0x3@0", "no_boot takes a node of the CANopen profile as its target"),
    ("emcy:valve1@1.0", "emcy needs an argument: the EMCY error code"),
    ("emcy:valve1@1.0:0", "expected the EMCY error code 0x0001..0xFFFF"),
    ("emcy:valve1@1.0:high", "as an integer (0x... for hex), got 'high'"),
    ("pre_operational:valve1@1.0:for=1", "unknown argument 'for' (known: none: a device's "
                                         "fault lasts)"),
    ("sdo_abort:valve1@0:0x1017,sub=300", "sub= must be 0..255, got 300"),
    ("no_boot:valve1@0:1", "unexpected argument '1'"),
]


@pytest.mark.parametrize("spec, expected", BAD)
def test_a_bad_spec_says_which_and_what_is_expected(spec, expected):
    with pytest.raises(InjectionError) as info:
        parse_injection(spec)
    message = str(info.value)
    assert message.startswith(repr(spec) + ": "), message  # the spec, quoted
    assert expected in message


@pytest.mark.parametrize("spec", ["", "   ", None, 2.0, ["drop:position1@1.0"],
                                  b"drop:position1@1.0"])
def test_an_empty_or_non_string_spec_is_rejected(spec):
    with pytest.raises(InjectionError) as info:
        parse_injection(spec)
    assert str(info.value) == f"expected a string KIND:TARGET@TIME[:ARGS], got {spec!r}"
    assert issubclass(InjectionError, ValueError)


def run_cli(*args: str, cwd: Path | None = None,
            timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ehs_rt.apps.cli", *args], capture_output=True,
                          text=True, timeout=timeout_s, check=False, cwd=cwd)


def test_run_with_a_bad_inject_exits_2_with_the_message(tmp_path):
    proc = run_cli("run", "--backend", "virtual", "--inject", "bad", cwd=tmp_path)
    assert proc.returncode == 2
    assert ("ehs-rt run: error: argument --inject: 'bad': expected KIND:TARGET@TIME[:ARGS], "
            "e.g. drop:position1@2.0") in proc.stderr
    assert proc.stdout == ""


def test_a_bad_inject_in_hardware_yaml_is_a_config_error(config, tmp_path, request):
    target = tmp_path / "config"
    shutil.copytree(config.directory, target)
    hardware = target / "hardware.yaml"
    text = hardware.read_text()
    assert "  inject: []" in text
    hardware.write_text(text.replace(
        "  inject: []", '  inject: ["drop:nothing@1.0", "drop:position1@1.0"]'))
    with pytest.raises(ConfigError) as info:
        load_config(target)
    problems = info.value.problems
    assert len(problems) == 1
    assert problems[0].startswith(f"{hardware}: sim_node.inject[0]: 'drop:nothing@1.0': drop "
                                  "takes a target among position1")
    proc = run_cli("run", "--config", str(target), "--backend", "virtual", "--lockstep",
                   "--duration", "0.1", "--channel", _channel(request), cwd=tmp_path)
    assert proc.returncode == 2
    assert "hardware.yaml: sim_node.inject[0]: 'drop:nothing@1.0'" in proc.stderr
    hardware.write_text(text.replace("  inject: []", "  inject: drop:position1@1.0"))
    with pytest.raises(ConfigError) as info:
        load_config(target)
    assert info.value.problems == [f"{hardware}: sim_node.inject: expected a list of "
                                   "KIND:TARGET@TIME[:ARGS], got 'drop:position1@1.0'"]


# === 3. ehs-rt run as a process: lifecycle, logs, metrics, telemetry ===========================


def _events(stdout: str) -> list[dict]:
    return [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]


def _transitions(events: list[dict]) -> list[tuple[str | None, str]]:
    return [(e.get("from"), e["to"]) for e in events if e["event"] == "state"]


def run_lockstep(request, tmp_path: Path, *args: str, duration_s: float = 2.0):
    """``ehs-rt run --backend virtual --lockstep`` with --metrics-json: (exit status, log
    events, metrics, the process)."""
    metrics_path = tmp_path / "metrics.json"
    proc = run_cli("run", "--backend", "virtual", "--lockstep", "--quiet", "--duration",
                   str(duration_s), "--channel", _channel(request), "--metrics-json",
                   str(metrics_path), *args, cwd=tmp_path)
    assert proc.returncode in (0, 3), proc.stderr
    return proc.returncode, _events(proc.stdout), json.loads(metrics_path.read_text()), proc


def test_a_healthy_run_goes_configured_active_stopping(request, tmp_path):
    status, events, metrics, _ = run_lockstep(request, tmp_path)
    assert status == runtime.EXIT_OK
    assert _transitions(events) == [(None, "configured"), ("configured", "active"),
                                    ("active", "stopping")]
    assert [e["level"] for e in events if e["event"] == "state"] == ["info"] * 3
    assert not [e for e in events if e["event"] == "fault"]
    assert metrics["final_state"] == "stopping" and metrics["faults"] == []
    assert metrics["cycles"] == 400
    first = events[0]
    assert (first["mode"], first["on_fault"], first["case"]) == ("lockstep", "hold", "sine")


def test_a_fault_is_held_to_the_end_logged_and_on_disk(config, request, tmp_path):
    run_dir = tmp_path / "run"
    status, events, metrics, _ = run_lockstep(request, tmp_path, "--inject",
                                              "drop:position1@1.0", "--run-dir", str(run_dir))
    assert status == runtime.EXIT_FAULT
    # Logs: one fault event (level error), state active -> fault, and no stopping after it.
    faults = [e for e in events if e["event"] == "fault"]
    assert len(faults) == 1
    assert (faults[0]["level"], faults[0]["cause"], faults[0]["signal"]) == (
        "error", "sensor_missing", "position1_m")
    assert _transitions(events) == [(None, "configured"), ("configured", "active"),
                                    ("active", "fault")]
    fault_state = [e for e in events if e["event"] == "state"][-1]
    assert fault_state["cause"] == "sensor_missing"
    held = [e for e in events if e["event"] == "warning"]
    assert held and held[0]["kind"] == "sensor_frame_missing" and held[0]["level"] == "warning"
    # Metrics: the run went on to its end; the fault with its cycle, time and values.
    assert metrics["cycles"] == 400 and metrics["final_state"] == "fault"
    (fault,) = metrics["faults"]
    assert {"time_s", "cycle", "cause", "signal"} <= set(fault)
    assert (fault["cause"], fault["signal"]) == ("sensor_missing", "position1_m")
    assert fault["time_s"] == pytest.approx(fault["cycle"] * PERIOD_S, abs=1e-9)
    k = fault["cycle"]
    assert k == 200 + config.safety.max_missing_cycles  # injected at 1.0 s = cycle 200
    assert faults[0]["cycle"] == fault_state["cycle"] == k
    # Telemetry: active before, fault from the fault cycle on, safe command from there.
    data = read_telemetry(run_dir / runtime.TELEMETRY_FILE)
    assert len(data) == 400 and not data.truncated
    np.testing.assert_allclose(data["time_s"], np.arange(400) * PERIOD_S)
    state, code = data["state"], data["fault_code"]
    assert np.all(state[:k] == runtime.ACTIVE) and np.all(state[k:] == runtime.FAULT)
    assert np.all(code[:k] == 0)
    assert np.all(code[k:] == CAUSE["sensor_missing"].code)
    safe = config.hardware.safe_command_v
    assert safe == 0.0
    assert np.all(data["command1_v"][k:] == safe) and np.all(data["command2_v"][k:] == safe)
    assert np.any(data["command1_v"][:200] != safe)  # it was driving before


def test_on_fault_exit_ends_the_run_early_with_status_3(request, tmp_path):
    status, events, metrics, _ = run_lockstep(request, tmp_path, "--inject",
                                              "drop:position1@1.0", "--on-fault", "exit")
    assert status == runtime.EXIT_FAULT
    assert metrics["final_state"] == "fault"
    (fault,) = metrics["faults"]
    assert metrics["cycles"] == fault["cycle"] + 1 < 400
    assert events[0]["on_fault"] == "exit"
    assert _transitions(events)[-1] == ("active", "fault")


@pytest.fixture
def restore_structlog():
    saved = structlog.get_config()
    yield
    structlog.configure(**saved)


class FakeTty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_log_renderer_is_key_value_on_a_tty_and_json_otherwise(restore_structlog):
    text = io.StringIO()
    log.configure(stream=text, json=False)
    log.get().info("state", to="active", cycle=3)
    line = text.getvalue().strip()
    assert "\n" not in line and not line.startswith("{")
    assert re.match(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d+Z \[info\s*\] state\s+", line), line
    assert "to=active" in line and "cycle=3" in line

    tty = FakeTty()
    log.configure(stream=tty)  # a terminal: key=value
    log.get().warning("warning", kind="pressure_limit")
    assert "[warning" in tty.getvalue() and "kind=pressure_limit" in tty.getvalue()

    for json_flag in (True, None):  # forced, and a stream that is not a terminal
        out = io.StringIO()
        log.configure(stream=out, json=json_flag)
        log.get().error("fault", cause="sensor_missing", cycle=203, time_s=1.015)
        event = json.loads(out.getvalue())
        assert event["event"] == "fault" and event["level"] == "error"
        assert (event["cause"], event["cycle"], event["time_s"]) == ("sensor_missing", 203,
                                                                     1.015)
        assert event["timestamp"].endswith("Z")


# === 4. signals on a realtime run ==============================================================


class LiveRun:
    """``ehs-rt run`` (realtime) as a process whose JSON log lines are read as they come."""

    def __init__(self, request, tmp_path: Path, *args: str, attempt: int = 0):
        tmp_path = tmp_path / f"attempt{attempt}"
        tmp_path.mkdir()
        self.metrics_path = tmp_path / "metrics.json"
        self.stderr_path = tmp_path / "stderr.txt"
        self._stderr = self.stderr_path.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ehs_rt.apps.cli", "run", "--backend", "virtual", "--quiet",
             "--channel", f"{_channel(request)}-{attempt}", "--metrics-json",
             str(self.metrics_path), *args],
            stdout=subprocess.PIPE, stderr=self._stderr, text=True, cwd=tmp_path)
        self.events: list[dict] = []
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._pump, daemon=True)
        self._reader.start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def wait_for(self, event: str, limit_s: float = 90.0) -> dict:
        """The next log event named ``event`` (a bound for a broken run, not a timing check)."""
        give_up = time.monotonic() + limit_s
        while (remaining := give_up - time.monotonic()) > 0:
            try:
                line = self._lines.get(timeout=remaining)
            except queue.Empty:
                break
            if line is None:
                pytest.fail(f"the run ended without a {event} event: {self.events}, "
                            f"{self.stderr_path.read_text()}")
            if line.startswith("{"):
                self.events.append(json.loads(line))
                if self.events[-1]["event"] == event:
                    return self.events[-1]
        pytest.fail(f"no {event} event within {limit_s} s: {self.events}")

    def finish(self, timeout_s: float) -> int:
        status = self.proc.wait(timeout=timeout_s)
        self._reader.join(timeout=10)
        while (line := self._lines.get_nowait() if not self._lines.empty() else None):
            if line.startswith("{"):
                self.events.append(json.loads(line))
        return status

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._stderr.close()


@pytest.mark.slow
def test_sigterm_while_holding_a_fault_exits_3(request, tmp_path):
    run = LiveRun(request, tmp_path, "--inject", "silence:all@0.5", "--duration", "30")
    try:
        fault = run.wait_for("fault")
        sent = time.monotonic()
        run.proc.send_signal(signal.SIGTERM)
        status = run.finish(timeout_s=20)
        print(f"SIGTERM to exit: {time.monotonic() - sent:.2f} s; fault {fault['cause']}")
    finally:
        run.close()
    assert status == runtime.EXIT_FAULT
    assert "stopped by signal: safe command sent, telemetry flushed" in (
        run.stderr_path.read_text())
    metrics = json.loads(run.metrics_path.read_text())
    assert metrics["final_state"] == "fault" and metrics["cycles"] < 30 * 200
    # Held: the one fault, nothing after it. (The cause is the silence's, sensor_missing,
    # unless a starved machine let the rods drift apart first: sync_error.)
    assert [f["cause"] for f in metrics["faults"]] == [fault["cause"]]
    assert fault["cause"] in ("sensor_missing", "sync_error")
    assert _transitions(run.events)[-1] == ("active", "fault")  # no stopping: it ended held


RESET_SEQUENCE = [(None, "configured"), ("configured", "active"), ("active", "fault"),
                  ("fault", "configured"), ("configured", "active")]


@pytest.mark.slow
def test_sigusr1_resets_the_latch_and_the_run_activates_again(request, tmp_path):
    for attempt in range(2):
        run = LiveRun(request, tmp_path, "--inject", "drop:position1@0.3:for=0.05", "--case",
                      "sine", "--duration", "3", attempt=attempt)
        try:
            fault = run.wait_for("fault")
            assert fault["cause"] == "sensor_missing"
            run.proc.send_signal(signal.SIGUSR1)
            status = run.finish(timeout_s=60)
        finally:
            run.close()
        transitions = _transitions(run.events)
        faults = [(e["cause"], e["cycle"]) for e in run.events if e["event"] == "fault"]
        # The reset itself: fault -> configured (reset=cause) -> active, whatever comes after.
        assert transitions[:5] == RESET_SEQUENCE, (transitions, faults)
        if status == runtime.EXIT_OK or attempt == 1:
            break
        # Realtime on a loaded machine: a stall can let the rods drift apart after the
        # reset (sync_error); that is not what this test is about, so once more.
        print(f"attempt {attempt}: a fault after the reset, {faults}; again")
    assert status == runtime.EXIT_OK, (transitions, faults, run.stderr_path.read_text())
    assert transitions == [*RESET_SEQUENCE, ("active", "stopping")]
    states = [e for e in run.events if e["event"] == "state"]
    assert states[3]["reset"] == "sensor_missing"
    assert states[2]["cycle"] < states[3]["cycle"] <= states[4]["cycle"]
    metrics = json.loads(run.metrics_path.read_text())
    assert metrics["final_state"] == "stopping"
    assert [f["cause"] for f in metrics["faults"]] == ["sensor_missing"]


def test_a_reset_requested_before_a_fault_does_not_clear_it(config, request):
    reset = threading.Event()
    reset.set()  # SIGUSR1 while everything was fine
    outcome = runtime.run(config, runtime.RunOptions(
        case="sine", controller="pid_rise", backend="virtual", channel=_channel(request),
        lockstep=True, duration_s=2.0, progress=False, announce=False,
        inject=("drop:position1@1.0",), reset=reset))
    assert outcome.final_state == "fault"
    k = outcome.faults[0]["cycle"]
    assert np.all(outcome.states[k:, 0] == runtime.FAULT)


# === 5. injection in realtime mode, in-process =================================================


@pytest.mark.parametrize("spec, cause, attempts", [
    ("drop:position1@0.5", "sensor_missing", 3),
    # A loaded machine can wake two cycles less than 4 ms apart: the delayed frame then
    # shows as missing, or comes two SYNCs late (see the counter-offset xfail below); a
    # stall can let the rods drift apart (sync_error), or delay the first cycle past the
    # injection time (the sim node's clock starts when it is built: activation_timeout).
    # So a run may be repeated; the test still fails if the cause never shows.
    ("delay:position1@0.5:0.004", "sensor_late", 3),
    ("busoff:bus@0.5", "bus_off", 3),
])
def test_injection_in_realtime_mode(config, request, spec, cause, attempts):
    seen = []
    for attempt in range(attempts):
        outcome = runtime.run(config, runtime.RunOptions(
            case="sine", controller="pid_rise", backend="virtual",
            channel=f"{_channel(request)}-{attempt}", lockstep=False, duration_s=2.0,
            progress=False, announce=False, on_fault="exit", inject=(spec,)))
        seen.append((outcome.final_state, [f["cause"] for f in outcome.faults]))
        if seen[-1] == ("fault", [cause]):
            break
    assert seen[-1] == ("fault", [cause]), f"(final state, faults) of each run: {seen}"
    assert outcome.cycles < 400  # on_fault exit: it ended at the fault
    assert outcome.sim_node["injected"].get(spec, 0) > 0


class SensorsTwoSyncsLate:
    """The sensors as a lockstep peer of CanBackend: every frame answers its SYNC, except
    position 1's from SYNC ``late_from`` on, which is the frame of two SYNCs earlier (a
    queue somewhere holds it back). Positions are 1 mm per SYNC."""

    def __init__(self, frame_map, channel: str, late_from: int):
        from ehs_rt.drivers.can_backend import INPROCESS, make_bus
        from ehs_rt.drivers.codec import SENSOR_FRAMES

        self.bus = make_bus(INPROCESS, channel)
        self.codecs = {name: frame_map[name] for name in SENSOR_FRAMES}
        self.sync_id = frame_map["SYNC"].frame_id
        self.late_from = late_from
        self.syncs = 0

    def frame(self, name: str, k: int):
        import can

        codec = self.codecs[name]
        values = [0.0] * len(codec.signals)
        for sig, x in (("Position", 1e-3 * k), ("PressureCap", 1e6), ("PressureRod", 1e6)):
            if sig in codec.index:
                values[codec.index[sig]] = x
        values[codec.signal("Counter")] = k & 0xFF
        data = bytearray(codec.dlc)
        codec.encode(values, data)
        return can.Message(arbitration_id=codec.frame_id, is_extended_id=codec.is_extended,
                           data=data)

    def __call__(self) -> None:
        while (msg := self.bus.recv(0.0)) is not None:
            if msg.arbitration_id != self.sync_id:
                continue
            k = self.syncs
            self.syncs += 1
            for name in self.codecs:
                late = name == "AXIS1_POSITION" and k >= self.late_from
                self.bus.send(self.frame(name, k - 2 if late else k))


def test_frames_two_syncs_late_are_never_taken_as_current(config, request):
    from ehs_rt.drivers.can_backend import INPROCESS, CanBackend
    from ehs_rt.drivers.codec import FrameMap

    frame_map = FrameMap(config.dbc_path)
    channel = _channel(request)
    sensors = SensorsTwoSyncsLate(frame_map, channel, late_from=5)
    backend = CanBackend(config.hardware, frame_map, PERIOD_S, interface=INPROCESS,
                         channel=channel, peer=sensors, lockstep=True)
    mon, _ = monitor(config)
    try:
        backend.configure()
        backend.activate()
        mon.arm(0, backend.stats)
        used = []  # cycles whose position 1 was taken as this cycle's
        codes = []
        for k in range(20):
            m = backend.read(k, k * PERIOD_S)
            if k < 5:
                assert m.control_valid()
            elif m.valid[signals.POSITION1_M]:
                used.append((k, round(float(m.values[signals.POSITION1_M]) / 1e-3)))
            codes.append(check(mon, k, m, stats=backend.stats))
    finally:
        backend.shutdown()
        sensors.bus.shutdown()
    # The contract (drivers/can_backend.py): a frame from an earlier SYNC is never taken for
    # this cycle's; so the monitor holds, then faults on the late frames.
    assert used == [], f"(cycle, SYNC the value was sampled at): {used}"
    assert any(c > 0 for c in codes)


# === 6. ehs-rt sim-node --inject ================================================================


@pytest.fixture(scope="module")
def sim_node_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sim-node")
    stats = tmp / "stats.json"
    proc = run_cli("sim-node", "--interface", "virtual", "--channel", f"su-sim-node-{os.getpid()}",
                   "--timing", "lockstep", "--duration", "0.5", "--inject",
                   "drop:position1@0.1", "--stats-json", str(stats), cwd=tmp)
    return proc, stats


def test_sim_node_accepts_inject_starts_and_stops(sim_node_run):
    proc, stats = sim_node_run
    assert proc.returncode == 0, proc.stderr
    assert "sim node on virtual:" in proc.stderr and "lockstep" in proc.stderr
    assert "sim node stopped after" in proc.stderr
    counters = json.loads(stats.read_text())
    assert counters["syncs"] == 0  # nothing drove it
    assert counters["heartbeats_sent"] > 0  # but it was up
    assert counters["injected"] == {}  # no SYNC, so no sensor frame to drop


def test_sim_node_stats_are_standard_json(sim_node_run):
    _proc, stats = sim_node_run

    def reject(constant: str) -> None:
        raise ValueError(f"not JSON: {constant}")

    json.loads(stats.read_text(), parse_constant=reject)


def test_sim_node_with_a_bad_inject_exits_2(tmp_path):
    proc = run_cli("sim-node", "--interface", "virtual", "--channel", "su-sim-node-bad",
                   "--timing", "lockstep", "--duration", "0.5", "--inject", "drop:force@x",
                   cwd=tmp_path)
    assert proc.returncode == 2
    assert ("ehs-rt sim-node: error: argument --inject: 'drop:force@x': expected the start time "
            "in s as a number, got 'x'") in proc.stderr
