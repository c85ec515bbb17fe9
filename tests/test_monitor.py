"""`ehs-rt monitor`: the screen of a recorded lockstep run with faults, replayed frame by frame
through MonitorState, against the run's own telemetry and counters; a live in-process bus."""

from __future__ import annotations

import argparse
import io
import math
import re
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from ehs_rt import runtime
from ehs_rt.apps import monitor
from ehs_rt.drivers.busload import bus_load
from ehs_rt.drivers.codec import FrameMap
from ehs_rt.record import TEL

INJECT = ("drop:position1@1.0", "drop:heartbeat2@1.0", "busoff:bus@2.0")
SENSORS_AND_VALVES = ("AXIS1_POSITION", "AXIS2_POSITION", "AXIS1_PRESSURE", "AXIS2_PRESSURE",
                      "LOADCELL_FORCE", "AXIS1_VALVE", "AXIS2_VALVE")


@pytest.fixture(scope="module")
def recorded(config, tmp_path_factory):
    """A 3 s lockstep run recorded to .blf (the format that keeps an error frame's class):
    position 1 and heartbeat 2 stop at 1 s, a bus-off at 2 s."""
    path = tmp_path_factory.mktemp("monitor") / "rec.blf"
    opts = runtime.RunOptions(case="sine", controller="pid_rise", backend="virtual",
                              channel="mon-recorded", lockstep=True, duration_s=3.0,
                              progress=False, announce=False, record_path=str(path),
                              inject=INJECT)
    outcome = runtime.run(config, opts)
    frames = list(monitor.read_log(path))
    return outcome, path, frames


def _state(config, sync_clock: bool, **kw) -> monitor.MonitorState:
    return monitor.MonitorState(FrameMap(config.dbc_path), config.hardware.bitrate_bit_s,
                                sync_period_s=config.period_s if sync_clock else None,
                                rate_hz=config.runtime.rate_hz, source="test", **kw)


def _feed(state: monitor.MonitorState, frames, until_sync: int | None = None):
    """Feed frames; stop before SYNC number ``until_sync`` (1-based count) arrives."""
    for msg in frames:
        if (until_sync is not None and msg.arbitration_id == state.sync_id
                and not msg.is_error_frame and state.syncs + 1 == until_sync):
            break
        state.update(msg)
    return state


def test_values_before_the_fault_are_the_telemetrys(config, recorded):
    outcome, _path, frames = recorded
    tel = outcome.result.telemetry
    k = 150  # active, before the injections: cycle k's frames are all in, SYNC k + 1 not
    # A window of 0.5 s (100 SYNCs): full by then, and clear of the frames before SYNC 0.
    state = _feed(_state(config, sync_clock=True, window_s=0.5), frames, until_sync=k + 2)
    assert state.syncs == k + 1
    row = tel[k]
    # Sensor values: decoded with the same DBC codec as the runtime, so exactly equal.
    assert state.value("AXIS1_POSITION", "Position") == row[TEL["position1_m"]]
    assert state.value("AXIS2_POSITION", "Position") == row[TEL["position2_m"]]
    assert state.value("LOADCELL_FORCE", "Force") == row[TEL["internal_force_n"]]
    for msg, sig, col in (("AXIS1_PRESSURE", "PressureCap", "p1_cyl1_pa"),
                          ("AXIS1_PRESSURE", "PressureRod", "p2_cyl1_pa"),
                          ("AXIS2_PRESSURE", "PressureCap", "p1_cyl2_pa"),
                          ("AXIS2_PRESSURE", "PressureRod", "p2_cyl2_pa")):
        assert state.value(msg, sig) == row[TEL[col]]
    # Commands: the telemetry has the controller's value, the frame its 1 mV quantization.
    step = FrameMap(config.dbc_path)["AXIS1_VALVE"].signals[0].scale
    for valve, col in (("AXIS1_VALVE", "command1_v"), ("AXIS2_VALVE", "command2_v")):
        assert abs(state.value(valve, "Command") - row[TEL[col]]) <= step / 2 + 1e-12
    screen = monitor.render(state)
    y1, y2 = row[TEL["position1_m"]], row[TEL["position2_m"]]
    assert f"{y1:.6f} " in screen and f"{y2:.6f} " in screen
    assert f"{(y1 - y2) * 1e3:+.3f} mm" in screen
    assert f"{state.value('AXIS1_VALVE', 'Command'):.3f}" in screen
    # Every sensor and valve frame once per SYNC, none missing, no counter gaps.
    for name in SENSORS_AND_VALVES:
        s = state.messages[name]
        assert (s.missing, s.extra, s.counter_gaps, s.counter_repeats) == (0, 0, 0, 0), name
        assert state.per_sync(name) == 1.0, name
        assert state.rate_hz(name) == state.rate_hz("SYNC") == pytest.approx(
            config.runtime.rate_hz), name
    assert state.error_frames == 0 and "bus errors: none" in screen
    assert "LOST" not in screen
    # Bus load on the SYNC clock: the DBC's figure, up to the heartbeats' phase in the window.
    expected = bus_load(FrameMap(config.dbc_path), config.runtime.rate_hz,
                        config.hardware.bitrate_bit_s)
    heartbeats = expected.heartbeat_bits_per_s * config.period_s  # per SYNC
    assert expected.bits_per_cycle <= state.bits_per_sync <= expected.bits_per_cycle + 3 * 65
    assert state.bits_per_sync == pytest.approx(expected.bits_per_cycle + heartbeats, abs=2)


def test_the_faults_show_and_the_missing_frames_are_counted(config, recorded):
    outcome, _path, frames = recorded
    tel = outcome.result.telemetry
    state = _feed(_state(config, sync_clock=True), frames)
    screen = monitor.render(state)
    assert state.syncs == outcome.cycles == 600
    assert state.messages["SYNC"].frames == outcome.cycles
    first_missing = int(np.flatnonzero(np.isnan(tel[:, TEL["position1_m"]]))[0])
    p1 = state.messages["AXIS1_POSITION"]
    assert p1.frames == first_missing  # cycles 0 .. first_missing - 1
    # Every closed SYNC interval from the drop on (the last one is still open at the end);
    # the runtime's backend counted the same frames missing, the last cycle's too.
    assert p1.missing == outcome.cycles - first_missing - 1 == outcome.stats.missing - 1
    assert state.age_syncs("AXIS1_POSITION") == outcome.cycles - first_missing
    # The held cycles (a position missing, not yet a fault) sent no valve frame.
    assert state.messages["AXIS1_VALVE"].missing == outcome.held_cycles > 0
    for name in SENSORS_AND_VALVES:
        assert state.messages[name].counter_gaps == 0, name
    for name in ("AXIS2_POSITION", "AXIS1_PRESSURE", "AXIS2_PRESSURE", "LOADCELL_FORCE"):
        assert state.messages[name].missing == 0, name
    # The bus-off of the sim node, with its class (.blf keeps it).
    assert (state.error_frames, state.bus_off) == (1, 1)
    assert "BUS-OFF" in screen and "bus_off 1" in screen
    # Heartbeat 2 stopped at 1 s: lost on the SYNC clock, the others not.
    assert state.heartbeat_status("AXIS2_HEARTBEAT")[0]
    assert not state.heartbeat_status("AXIS1_HEARTBEAT")[0]
    assert "AXIS2 LOST" in screen and "AXIS1 LOST" not in screen
    # In the fault state every valve frame is the safe command, as the telemetry says.
    for valve, col in (("AXIS1_VALVE", "command1_v"), ("AXIS2_VALVE", "command2_v")):
        assert state.value(valve, "Command") == tel[-1, TEL[col]] == config.hardware.safe_command_v
    assert outcome.final_state == "fault"
    axis1 = next(line for line in screen.splitlines() if line.startswith("axis 1"))
    assert "*" in axis1  # position 1 marked as an old value
    assert "different SYNCs" in screen


def test_recorded_time_rates_per_sync(config, recorded):
    # Lockstep timestamps are wall-clock: the Hz are the replay's, and equal to SYNC's up to
    # the window's edges; per SYNC they are exact.
    _outcome, _path, frames = recorded
    state = _feed(_state(config, sync_clock=False), frames, until_sync=151)
    sync_frames = state.rate_hz("SYNC") * state.span_s
    for name in SENSORS_AND_VALVES:
        # Frame counts, recovered as rate x span: at most one frame apart, up to the float
        # rounding of that product (1 + 3e-14 was seen).
        assert abs(state.rate_hz(name) * state.span_s - sync_frames) <= 1 + 1e-9, name
        assert state.per_sync(name) == 1.0, name
    assert "recorded time" in monitor.render(state)


def _counts(state: monitor.MonitorState) -> dict:
    return {name: (s.frames, s.missing, s.counter_gaps, s.values)
            for name, s in state.messages.items()}


@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_log_and_asc_replays_match_the_blf(config, recorded, tmp_path, suffix):
    _outcome, _path, frames = recorded
    copy = tmp_path / f"rec{suffix}"
    writer = can.Logger(str(copy))  # what ehs-rt run --record writes for that suffix
    for msg in frames:
        writer.on_message_received(msg)
    writer.stop()
    a = _feed(_state(config, sync_clock=True), frames)
    b = _feed(_state(config, sync_clock=True), monitor.read_log(copy))
    assert _counts(a) == _counts(b)
    assert b.error_frames == 1


def test_a_candump_bus_off_keeps_its_class(config, tmp_path):
    # candump -L writes the error class in the ID; python-can's reader alone would take this
    # for an extended data frame with ID 0x40.
    log = tmp_path / "candump.log"
    log.write_text("(1.000000) can0 080#00\n(1.001000) can0 20000040#0000000000000000\n"
                   "(1.002000) can0 20000004#0004000000000000\n")
    state = _feed(_state(config, sync_clock=False), monitor.read_log(log))
    assert (state.error_frames, state.bus_off) == (2, 1)
    assert state.errors_by_class == {"bus_off": 1, "controller": 1}
    assert state.unknown == {}


@pytest.mark.xfail(strict=True, reason="drivers/recorder.py Recorder (can.Logger): python-can's "
                   ".log and .asc writers drop an error frame's class, so a recorded bus-off "
                   "replays as a plain error frame")
@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_a_recorded_bus_off_replays_as_bus_off(config, tmp_path, suffix):
    from ehs_rt.drivers.codec import CAN_ERR_BUSOFF
    from ehs_rt.drivers.inprocess import InProcessBus

    path = tmp_path / f"busoff{suffix}"
    recorder = runtime.Recorder("inprocess", f"mon-busoff{suffix}", str(path))
    sender = InProcessBus(channel=f"mon-busoff{suffix}")
    sender.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True,
                            is_extended_id=False, dlc=8, data=bytes(8)))
    recorder.close()
    sender.shutdown()
    state = _feed(_state(config, sync_clock=False), monitor.read_log(path))
    assert state.error_frames == 1
    assert state.bus_off == 1


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ehs-rt")
    monitor.register(parser.add_subparsers(dest="command", required=True))
    return parser


def test_the_command_prints_plain_text_when_not_a_tty(recorded, capsys):
    _outcome, path, _frames = recorded
    args = _parser().parse_args(["monitor", "--replay", str(path), "--once", "--sync-clock"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out
    assert out.count("ehs-rt monitor") == 1  # --once: the final screen only
    assert "SYNC 600" in out and "BUS-OFF" in out and "AXIS2 LOST" in out


def test_a_terminal_gets_rich_on_the_alternate_screen(config, recorded):
    # rich on a terminal of 80 x 24 (a StringIO that says it is one): the alternate screen
    # on, the cursor hidden, each draw in place; at the end both back.
    from rich.console import Console

    from ehs_rt.apps import monitor_screen

    _outcome, _path, frames = recorded
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=80, height=24,
                      color_system="standard")
    screen = monitor_screen.TerminalScreen(4.0, monitor.screen_lines, console=console,
                                           stdin=io.StringIO())
    state = _feed(_state(config, sync_clock=True), frames[:200])
    screen.start()
    screen.draw(state)
    screen.close(state)
    screen.restore()  # twice is harmless
    text = out.getvalue()
    assert screen.draws == 2 and not screen.has_keys
    assert text.count("\x1b[?1049h") == 1 and text.count("\x1b[?1049l") == 1
    assert text.rindex("\x1b[?25h") > text.rindex("\x1b[?25l")
    assert "sync error" in text and "AXIS1_POSITION" in text


@pytest.mark.parametrize("sync_clock", [False, True])
def test_replay_keeps_the_pace_of_its_clock(config, recorded, sync_clock):
    # A fake clock that sleep() advances: the replay waits out the recording's span on the
    # state's clock (its timestamps, or the SYNCs x T) and redraws on the way, without any
    # real waiting or timing assertion.
    _outcome, _path, frames = recorded
    now = [0.0]

    def sleep(s: float) -> None:
        now[0] += s

    if sync_clock:
        def is_sync(m) -> bool:
            return m.arbitration_id == 0x80 and not m.is_error_frame

        # Frames before the first SYNC are at 0, SYNC k (1-based) and the frames after it
        # at k T.
        syncs = sum(1 for m in frames if is_sync(m))
        span = (syncs - is_sync(frames[0])) * config.period_s
    else:
        span = frames[-1].timestamp - frames[0].timestamp
    out = io.StringIO()
    screen = monitor.Screen(out, refresh_hz=100.0, clock=lambda: now[0])
    monitor.replay(frames, _state(config, sync_clock=sync_clock), screen,
                   clock=lambda: now[0], sleep=sleep)
    assert now[0] == pytest.approx(span, abs=1e-6)
    assert screen.draws >= int(span * 100) // 2
    assert out.getvalue().count("ehs-rt monitor") == screen.draws


def test_live_on_an_in_process_bus(config, recorded):
    from ehs_rt.drivers.can_backend import INPROCESS
    from ehs_rt.drivers.inprocess import InProcessBus

    _outcome, _path, frames = recorded
    channel = "mon-live"
    bus = monitor.open_listen_only(INPROCESS, channel)
    feeder = InProcessBus(channel=channel)
    stop = threading.Event()

    def feed() -> None:
        for msg in frames:
            feeder.send(msg)
        stop.set()

    thread = threading.Thread(target=feed)
    out = io.StringIO()
    state = _state(config, sync_clock=True)
    thread.start()
    try:
        # As --once: one screen, when the feeder is done (120 s only if something broke).
        monitor.listen(bus, state, monitor.Screen(out, once=True),
                       duration_s=120.0, stop=stop)
    finally:
        thread.join()
        bus.shutdown()
    assert _counts(state) == _counts(_feed(_state(config, sync_clock=True), frames))
    assert state.bus_off == 1
    assert feeder.recv(0.0) is None  # the monitor never sent a frame
    feeder.shutdown()
    assert out.getvalue().count("ehs-rt monitor") == 1
    assert f"SYNC {state.syncs}" in out.getvalue() and "BUS-OFF" in out.getvalue()


def test_live_command_on_a_quiet_virtual_bus(capsys):
    args = _parser().parse_args(["monitor", "--interface", "virtual", "--channel",
                                 "mon-quiet", "--once", "--duration", "0.2"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "virtual:mon-quiet (listen-only)" in out and "frames 0" in out


def test_bad_inputs_say_what_is_wrong(tmp_path, capsys):
    args = _parser().parse_args(["monitor", "--replay", str(tmp_path / "nope.log"), "--once"])
    assert args.func(args) == 2
    assert "nope.log: no such recording" in capsys.readouterr().err
    args = _parser().parse_args(["monitor", "--interface", "no_such_interface", "--once"])
    assert args.func(args) == 2
    assert "cannot open CAN bus no_such_interface" in capsys.readouterr().err
    args = _parser().parse_args(["monitor", "--refresh", "0", "--once"])
    assert args.func(args) == 2
    assert "--refresh must be > 0" in capsys.readouterr().err


def test_ehs_rt_monitor_in_its_own_process(recorded):
    import subprocess
    import sys

    _outcome, path, _frames = recorded
    proc = subprocess.run([sys.executable, "-m", "ehs_rt.apps.cli", "monitor", "--replay",
                           str(path), "--once", "--sync-clock"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "SYNC 600" in proc.stdout and "\x1b" not in proc.stdout


# --- the layouts, their marking, the trends ---------------------------------------------------

def _styled(lines, name: str) -> list[tuple[str, str]]:
    """The segments of the line that starts with ``name``."""
    return next(line for line in lines if "".join(t for t, _ in line).startswith(name))


@pytest.fixture(scope="module")
def faulted(config, recorded):
    """The state at the end of the recording (position 1 and heartbeat 2 dropped, a
    bus-off), as the interactive replay has it: keys, the lockstep note, the end."""
    _outcome, _path, frames = recorded
    state = _feed(_state(config, sync_clock=True), frames)
    state.playback = monitor.Playback(replay=True, keys=True, ended=True)
    state.lockstep = monitor.recorded_pace(frames, state.frame_map, config.hardware.bitrate_bit_s)
    state.update(can.Message(arbitration_id=0x123, data=b"\x00", timestamp=0.0))  # unknown
    return state


def test_the_compact_layout_fits_80x24_and_marks_the_dead_sensor(faulted):
    lines = monitor.screen_lines(faulted, 80, 24)
    text = monitor.render(faulted, 80, 24)
    assert len(lines) <= 24 and all(monitor._width(line) <= 80 for line in lines)
    assert len(text.splitlines()) == len(lines)
    assert "DLC!" not in text  # the compact table
    assert "sync error" in text and "BUS-OFF" in text and "AXIS2 LOST" in text
    assert "lockstep recording" in text and "END of recording" in text
    assert "q quit" in text and "not in the DBC: 1 frame(s): 123 x1" in text
    # The dropped sensor's row: MISSING, the whole row in the missing style; a healthy one ok.
    dead = _styled(lines, "AXIS1_POSITION")
    assert dead[-1] == ("MISSING", "missing") and dead[0][1] == "missing"
    alive = _styled(lines, "AXIS2_POSITION")
    assert alive[-1] == ("ok", "ok") and alive[0][1] == ""
    # Its value: marked old, in the missing style; the sync error built on it too.
    assert any(t.endswith("*") and s == "missing" for t, s in _styled(lines, "axis 1"))
    assert any(t.endswith("*") and s == "missing" for t, s in _styled(lines, "sync error"))
    heartbeats = _styled(lines, "heartbeats")
    assert any(t.startswith("AXIS2 LOST") and s == "fault" for t, s in heartbeats)
    assert any(t == "   BUS-OFF" and s == "fault" for t, s in _styled(lines, "bus errors"))


def test_the_wide_layout_when_there_is_room_and_less_when_there_is_less(faulted):
    wide = monitor.render(faulted, 140, 45)
    assert "DLC!" in wide and "AXIS2_HEARTBEAT" in wide  # the full table
    assert "(y1, y2 of different SYNCs)" in wide
    assert all(len(line) <= 140 for line in wide.splitlines())
    assert "DLC!" not in monitor.render(faulted, 140, 30)  # not tall enough: compact
    assert "DLC!" not in monitor.render(faulted, 100, 45)  # not wide enough: compact
    # Smaller than 80 x 24: the least needed lines go, every line is cut; what matters stays.
    small = monitor.screen_lines(faulted, 60, 16)
    assert len(small) == 16 and all(monitor._width(line) <= 60 for line in small)
    text = monitor.render(faulted, 60, 16)
    for needed in ("sync error", "AXIS1_POSITION", "AXIS2_VALVE", "axis 2"):
        assert needed in text, needed


def test_sparkline_levels_gaps_and_blanks():
    samples = [(i + 0.5, float(i)) for i in range(8)]
    line, lo, hi = monitor.sparkline(samples, 0.0, 8.0, 8)
    assert line == [("▁▂▃▄▅▆▇█", "trend")] and (lo, hi) == (0.0, 7.0)
    # Samples that are all NaN in a column: a red dot; no samples at all: blank.
    line, lo, hi = monitor.sparkline([(0.5, 1.0), (1.5, math.nan), (3.5, 2.0)], 0.0, 4.0, 4)
    assert line == [("▁", "trend"), ("·", "missing"), (" ", ""), ("█", "trend")]
    line, lo, _hi = monitor.sparkline([], 0.0, 1.0, 0)
    assert line == [] and math.isnan(lo)


def test_the_trend_has_the_drop(config, recorded):
    # One sample a SYNC interval over the last trend_s; after position 1 stopped, the sync
    # error is NaN (no pair of one SYNC), the force goes on.
    outcome, _path, frames = recorded
    state = _feed(_state(config, sync_clock=True, trend_s=3.0), frames)
    tel = outcome.result.telemetry
    first_missing = int(np.flatnonzero(np.isnan(tel[:, TEL["position1_m"]]))[0])
    assert len(state.trend) == state.syncs - 1  # 3 s: all of the run's closed intervals
    errors = np.array([e for _t, e, _f in state.trend])
    forces = np.array([f for _t, _e, f in state.trend])
    assert np.isnan(errors[first_missing:]).all() and np.isfinite(errors[:first_missing]).all()
    assert np.isfinite(forces).all()
    # The samples of the intervals before the drop are the telemetry's y1 - y2, per cycle.
    expected = tel[:first_missing, TEL["position1_m"]] - tel[:first_missing, TEL["position2_m"]]
    np.testing.assert_array_equal(errors[:first_missing], expected)
    line = _styled(monitor.screen_lines(state, 80, 24), "sync error")
    assert ("·" * 3) in "".join(t for t, s in line if s == "missing")


def test_plain_output_without_a_size_keeps_the_wide_layout(faulted):
    assert monitor.render(faulted) == monitor.render(faulted, None, None)
    assert "DLC!" in monitor.render(faulted)


def test_many_heartbeats_fit_the_compact_line(config):
    # The CANopen profile has seven nodes: on 80 columns the line groups them by state,
    # the lost ones first and named, the operational ones counted.
    from ehs_rt.config import load_config
    from ehs_rt.drivers.codec import frame_map

    co = load_config(None, overrides=["hardware.profile=canopen"])
    frames = frame_map(co)
    state = monitor.MonitorState(frames, co.hardware.bitrate_bit_s, rate_hz=200.0)
    assert len(state.heartbeats) == 7

    def beat(name: str, t: float) -> None:
        state.update(can.Message(arbitration_id=frames[name].frame_id, data=b"\x05",
                                 is_extended_id=False, timestamp=t))

    def line() -> str:
        return "".join(t for t, _ in _styled(monitor.screen_lines(state, 80, 24),
                                             "heartbeats"))

    for name in state.heartbeats:
        beat(name, 1.0)
    assert line() == "heartbeats: 7 operational"
    for name in state.heartbeats[:4]:
        beat(name, 1.3)
    state.tick(1.3)
    lost = ", ".join(n.removesuffix("_HEARTBEAT") for n in state.heartbeats[4:])
    assert line() == f"heartbeats: {lost} LOST · 4 operational"
    assert len(line()) <= 80
    wide = monitor.render(state)
    assert all(f"{n.removesuffix('_HEARTBEAT')} LOST 0.300 s" in wide
               for n in state.heartbeats[4:])


def test_a_bus_gone_quiet_marks_every_row(config, recorded):
    # Live (recorded time): the controller stops sending SYNC, so no interval closes; after
    # 2.5 configured periods without a frame the rows and values are marked all the same.
    _outcome, _path, frames = recorded
    state = _feed(_state(config, sync_clock=False), frames, until_sync=101)
    last = state.now_s
    assert state.row_status("AXIS2_POSITION") == ("ok", "ok")
    state.tick(last + 2.0 / config.runtime.rate_hz)  # not yet
    assert state.row_status("AXIS2_POSITION") == ("ok", "ok")
    state.tick(last + 3.0 / config.runtime.rate_hz)
    for name in ("SYNC", *SENSORS_AND_VALVES):
        assert state.row_status(name) == ("MISSING", "missing"), name
    assert not state.heartbeat("AXIS1_HEARTBEAT")[0]  # its own period (100 ms): not lost
    axis2 = next(line for line in monitor.render(state, 80, 24).splitlines()
                 if line.startswith("axis 2"))
    assert axis2.count("*") == 4


# --- the controller's own state ----------------------------------------------------------------

CONTROLLER_FRAMES = """
BO_ 1536 CONTROLLER_STATUS: 2 CONTROLLER
 SG_ State : 0|8@1+ (1,0) [0|3] "" AXIS1
 SG_ Fault : 8|8@1+ (1,0) [0|255] "" AXIS1

BO_ 1919 CONTROLLER_HEARTBEAT: 1 CONTROLLER
 SG_ State : 0|8@1+ (1,0) [0|127] "" AXIS1

"""
CONTROLLER_ATTRIBUTES = """BA_ "GenMsgCycleTime" BO_ 1536 100;
BA_ "GenMsgCycleTime" BO_ 1919 100;
VAL_ 1919 State 0 "boot_up" 4 "stopped" 5 "operational" 127 "pre_operational" ;
"""


def _controller_dbc(config, tmp_path):
    text = Path(config.dbc_path).read_text()
    first_comment = text.index("\nCM_ ")
    text = text[:first_comment] + CONTROLLER_FRAMES + text[first_comment:]
    text = text.rstrip("\n") + "\n" + CONTROLLER_ATTRIBUTES
    path = tmp_path / "with-controller.dbc"
    path.write_text(text)
    return FrameMap(path)


def test_the_controller_status_frame_and_heartbeat_show(config, tmp_path):
    frames = _controller_dbc(config, tmp_path)
    state = monitor.MonitorState(frames, config.hardware.bitrate_bit_s, rate_hz=200.0,
                                 source="test")
    assert (state.controller_status, state.controller_heartbeat) == (
        "CONTROLLER_STATUS", "CONTROLLER_HEARTBEAT")
    status, heartbeat = frames["CONTROLLER_STATUS"], frames["CONTROLLER_HEARTBEAT"]

    def send(codec, values, t):
        data = bytearray(codec.dlc)
        codec.encode(values, data)
        state.update(can.Message(arbitration_id=codec.frame_id, data=bytes(data),
                                 is_extended_id=False, timestamp=t))

    send(heartbeat, [5], 0.0)
    send(status, [1, 0], 0.01)  # active, no fault
    line = "".join(t for t, _ in _styled(monitor.screen_lines(state, 80, 24), "controller"))
    assert "active" in line and "NMT operational" in line and "fault" not in line
    send(status, [2, 10], 0.02)  # fault, cause 10 of ehs_rt.safety
    lines = monitor.screen_lines(state, 80, 24)
    styled = _styled(lines, "controller")
    assert ("FAULT", "fault") in styled
    assert ("  fault sync_error (code 10)", "fault") in styled
    # The status frame stops: after 2.5 of its 100 ms, the line says it is lost.
    state.tick(0.3)
    assert "LOST" in "".join(t for t, _ in _styled(monitor.screen_lines(state, 80, 24),
                                                    "controller"))


def test_without_a_controller_frame_the_compact_layout_spends_no_line(faulted):
    assert faulted.controller() is None
    assert "controller:" not in monitor.render(faulted, 80, 24)
    assert "no status frame or heartbeat of the controller's" in monitor.render(faulted)


# --- lockstep recordings, the clock, the keys --------------------------------------------------

def _retimed(frames, period_s: float):
    """The frames with the timestamps of a real-time run: each SYNC one period after the
    one before, the frames of an interval 0.1 ms apart after it."""
    out, t = [], 1000.0
    for msg in frames:
        if msg.arbitration_id == 0x80 and not msg.is_error_frame:
            t = (math.floor((t - 1000.0) / period_s) + 1) * period_s + 1000.0
        else:
            t += 1e-4
        out.append(can.Message(timestamp=t, arbitration_id=msg.arbitration_id,
                               is_extended_id=msg.is_extended_id, data=msg.data,
                               dlc=msg.dlc, is_error_frame=msg.is_error_frame))
    return out


def test_a_lockstep_recording_is_told_from_a_real_time_one(config, recorded):
    _outcome, _path, frames = recorded
    fm = FrameMap(config.dbc_path)
    lockstep = monitor.recorded_pace(frames, fm, config.hardware.bitrate_bit_s)
    assert lockstep is not None and lockstep.syncs == monitor.PACE_SYNCS
    assert lockstep.lockstep(config.runtime.rate_hz)
    realtime = monitor.recorded_pace(_retimed(frames, config.period_s), fm,
                                     config.hardware.bitrate_bit_s)
    assert realtime.sync_hz == pytest.approx(config.runtime.rate_hz, rel=1e-6)
    assert not realtime.lockstep(config.runtime.rate_hz)
    assert realtime.load_percent < 100.0
    assert monitor.recorded_pace(frames[:3], fm, config.hardware.bitrate_bit_s) is None


def test_the_command_plays_a_lockstep_recording_on_the_sync_clock(recorded, capsys):
    # No --sync-clock: found by its pace, with a note; the rates are the cycle's.
    _outcome, path, _frames = recorded
    args = _parser().parse_args(["monitor", "--replay", str(path), "--once"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "SYNC clock" in out and "lockstep recording: SYNC at" in out
    sync_row = next(line for line in out.splitlines() if line.startswith("SYNC "))
    assert sync_row.split()[3] == "200.0"  # Hz on the SYNC clock
    args = _parser().parse_args(["monitor", "--replay", str(path), "--once", "--clock",
                                 "recorded"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "recorded time" in out and "a lockstep run?" in out  # the live note instead


def test_keys_pause_speed_and_quit(config, recorded):
    p = monitor.Playback(replay=True)
    assert p.key("+") and p.speed == 2.0 and p.key("=") and p.speed == 4.0
    assert p.key("-") and p.key("_") and p.speed == 1.0
    for _ in range(20):
        p.key("-")
    assert p.speed == monitor.SPEEDS[0]
    assert p.key(" ") and p.paused and p.key(" ") and not p.paused
    assert not p.key("x") and not p.quit
    assert p.key("q") and p.quit
    live = monitor.Playback(replay=False)
    assert not live.key(" ") and not live.paused and live.key("q") and live.quit

    # A replay driven by scripted keys on a fake clock: paused for 5 s of waiting, then at
    # double speed: the clock ends at 5 s + half the recording's span; q at the end.
    _outcome, _path, frames = recorded
    now = [0.0]

    class Keyed(monitor.Screen):
        def __init__(self):
            super().__init__(io.StringIO(), refresh_hz=10.0, clock=lambda: now[0])
            self.has_keys = True
            self.script = {0: " ", 50: " +"}  # key presses by poll count
            self.polls = 0

        def poll(self) -> str:
            keys = self.script.get(self.polls, "")
            self.polls += 1
            return keys

    def sleep(s: float) -> None:
        now[0] += s

    screen = Keyed()
    state = _state(config, sync_clock=True)
    state.playback = monitor.Playback(replay=True, keys=True)
    waits_at_end = [0]

    def sleep_then_quit(s: float) -> None:
        sleep(s)
        if state.playback.ended:  # held at the end: q three polls later
            waits_at_end[0] += 1
            if waits_at_end[0] == 1:
                screen.script[screen.polls + 3] = "q"

    monitor.replay(frames, state, screen, clock=lambda: now[0], sleep=sleep_then_quit,
                   hold=True)
    assert state.playback.quit and state.playback.ended and state.playback.speed == 2.0
    assert state.syncs == 600 and waits_at_end[0] == 4
    span = 600 * config.period_s  # frames before the first SYNC are at 0
    paused = 49 * screen.interval_s  # polls 1..49 each waited one interval, paused
    assert now[0] == pytest.approx(paused + span / 2 + 4 * screen.interval_s, abs=1e-6)


def test_the_monitor_advises_a_replay_not_a_backend(monkeypatch):
    import errno

    def no_can(interface, channel):
        raise OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")

    monkeypatch.setattr(monitor, "make_bus", no_can)
    with pytest.raises(monitor.HardwareError) as info:
        monitor.open_listen_only("socketcan", "can0")
    text = str(info.value)
    assert "--backend" not in text and "ehs-rt monitor --replay FILE" in text
    assert "modprobe can-raw" in text  # the rest of the advice is open_advice's


def test_a_terminal_without_rich_is_told_what_to_install(monkeypatch, capsys):
    import sys

    for name in ("rich", "rich.console", "rich.live", "rich.text"):
        monkeypatch.setitem(sys.modules, name, None)  # import rich fails
    monkeypatch.delitem(sys.modules, "ehs_rt.apps.monitor_screen", raising=False)
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
    args = _parser().parse_args(["monitor", "--interface", "virtual", "--channel", "x"])
    assert args.func(args) == 2
    assert "pip install 'ehs-rt[monitor]'" in capsys.readouterr().err


# --- on a real terminal: tmux at 80 x 24 ---------------------------------------------------------

class Tmux:
    """A tmux server of the test's own (its own socket, no config) with one window running
    a plain shell; ``type`` types a line into it, ``screen`` captures the pane."""

    def __init__(self, socket: str, columns: int = 80, lines: int = 24):
        import shutil
        import subprocess

        self.run = subprocess.run
        self.base = [shutil.which("tmux"), "-L", socket, "-f", "/dev/null"]
        self.tmux("new-session", "-d", "-s", "t", "-x", str(columns), "-y", str(lines),
                  "env -u NO_COLOR -u FORCE_COLOR -u COLUMNS -u LINES PS1='$ ' "
                  "bash --norc --noprofile")

    def tmux(self, *args: str) -> str:
        return self.run([*self.base, *args], capture_output=True, text=True, check=True,
                        timeout=60).stdout

    def type(self, line: str) -> None:
        self.tmux("send-keys", "-t", "t", "-l", line)
        self.tmux("send-keys", "-t", "t", "Enter")

    def keys(self, *keys: str) -> None:
        self.tmux("send-keys", "-t", "t", *keys)

    def screen(self, escapes: bool = False) -> str:
        return self.tmux("capture-pane", "-p", "-t", "t", *(["-e"] if escapes else []))

    def flags(self) -> tuple[str, str]:
        """(alternate screen on, cursor shown) of the pane, as tmux keeps them."""
        out = self.tmux("display-message", "-p", "-t", "t", "#{alternate_on} #{cursor_flag}")
        alternate, cursor = out.split()
        return alternate, cursor

    def wait_for(self, text: str, timeout_s: float = 120.0) -> str:
        """The pane once ``text`` is on it (a deadline for a hang, not a timing check)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            screen = self.screen()
            if text in screen:
                return screen
            time.sleep(0.1)
        raise AssertionError(f"{text!r} never showed; the pane:\n{self.screen()}")

    def close(self) -> None:
        self.run([*self.base, "kill-server"], capture_output=True, timeout=60)

    def __enter__(self) -> Tmux:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


def _tmux_available() -> bool:
    import shutil

    return shutil.which("tmux") is not None


needs_tmux = pytest.mark.skipif(not _tmux_available(), reason="tmux is not installed "
                                "(.ci/run installs it)")


@pytest.fixture(scope="module")
def dropped(config, tmp_path_factory):
    """As ``ehs-rt run --backend virtual --lockstep --duration 4 --inject
    drop:position1@2.0 --record FILE.log`` does, in this process (its numba cache warm)."""
    path = tmp_path_factory.mktemp("tmux") / "drop.log"
    opts = runtime.RunOptions(case="sine", controller="pid_rise", backend="virtual",
                              channel="mon-tmux", lockstep=True, duration_s=4.0,
                              progress=False, announce=False, record_path=str(path),
                              inject=("drop:position1@2.0",))
    runtime.run(config, opts)
    return path


def _monitor_line(tmp: Path, *args: str) -> str:
    """The shell line that runs the monitor between two snapshots of the terminal's mode
    and then prints its exit status as EXIT=N."""
    import shlex
    import sys

    command = shlex.join([sys.executable, "-m", "ehs_rt.apps.cli", "monitor", *args])
    return (f"stty -g > {tmp}/stty.before; {command} 2> {tmp}/stderr; "
            f"printf 'EX%s=%s\\n' IT $?; stty -g > {tmp}/stty.after")  # the line has no EXIT=


def _ends_well(tmux: Tmux, tmp: Path, key: str) -> None:
    """``key`` ends the monitor with exit status 0, and the terminal is as it was: main
    screen, cursor shown, the same tty mode, no traceback."""
    tmux.keys(key)
    assert "EXIT=0" in tmux.wait_for("EXIT=")
    assert tmux.flags() == ("0", "1")
    assert (tmp / "stty.before").read_text() == (tmp / "stty.after").read_text()
    assert "Traceback" not in (tmp / "stderr").read_text() + tmux.screen()


@needs_tmux
@pytest.mark.slow
def test_tmux_80x24_replay_of_a_sensor_drop_and_q(dropped, tmp_path):
    with Tmux(f"ehs-mon-{tmp_path.name}") as tmux:
        tmux.type(_monitor_line(tmp_path, "--replay", str(dropped), "--speed", "4"))
        screen = tmux.wait_for("END of recording")
        lines = screen.splitlines()
        assert len(lines) <= 24 and all(len(line) <= 80 for line in lines)
        sync = next(line for line in lines if line.startswith("sync error"))
        assert "mm*" in sync  # y1 is old: the sync error is marked
        dead = next(line for line in lines if line.startswith("AXIS1_POSITION"))
        alive = next(line for line in lines if line.startswith("AXIS2_POSITION"))
        assert dead.endswith("MISSING") and alive.endswith("ok")
        assert "lockstep recording" in screen and "SYNC clock" in screen
        # The colours: the dead row in red (SGR 31), the healthy one without red.
        colour = tmux.screen(escapes=True).splitlines()
        dead_c = next(line for line in colour if "AXIS1_POSITION" in line)
        alive_c = next(line for line in colour if "AXIS2_POSITION" in line)
        red = re.compile(r"\x1b\[(?:[0-9;]*;)?31m")  # SGR foreground red, alone or in a list
        assert red.search(dead_c.split("AXIS1_POSITION")[0])  # set before the row's name
        assert not red.search(alive_c)
        _ends_well(tmux, tmp_path, "q")


@needs_tmux
@pytest.mark.slow
def test_tmux_ctrl_c_in_a_replay_q_and_ctrl_c_live_with_a_resize(dropped, tmp_path):
    with Tmux(f"ehs-mon2-{tmp_path.name}") as tmux:
        tmux.type(_monitor_line(tmp_path, "--replay", str(dropped), "--speed", "0.25"))
        tmux.wait_for("playing x0.25")
        tmux.keys(" ")
        tmux.wait_for("PAUSED")
        _ends_well(tmux, tmp_path, "C-c")
        tmux.type("clear")
        tmux.type(_monitor_line(tmp_path, "--interface", "virtual", "--channel", "tmux-live"))
        screen = tmux.wait_for("never seen")
        assert "virtual:tmux-live (listen-only)" in screen and "DLC!" not in screen
        tmux.tmux("resize-window", "-t", "t", "-x", "140", "-y", "45")
        screen = tmux.wait_for("DLC!")  # the wide layout, drawn on the resize
        assert "LOADCELL_HEARTBEAT" in screen
        _ends_well(tmux, tmp_path, "q")
        tmux.type("clear")
        tmux.type(_monitor_line(tmp_path, "--interface", "virtual", "--channel", "tmux-live"))
        tmux.wait_for("never seen")
        _ends_well(tmux, tmp_path, "C-c")


def test_the_operator_guides_80x24_screen_is_what_the_command_prints(dropped, monkeypatch,
                                                                       capsys):
    # docs/operator.md shows `ehs-rt monitor --replay trace.log --once --size 80x24` of the
    # recording `dropped` makes; only the lockstep pace in the note is the machine's.
    import shutil

    doc = (Path(__file__).resolve().parents[1] / "docs" / "operator.md").read_text()
    shown = doc.split("--once --size 80x24\n\n```\n", 1)[1].split("\n```", 1)[0]
    shutil.copy(dropped, dropped.parent / "trace.log")
    monkeypatch.chdir(dropped.parent)
    args = _parser().parse_args(["monitor", "--replay", "trace.log", "--once", "--size",
                                 "80x24"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out.rstrip("\n")

    def pace_masked(text: str) -> str:
        return re.sub(r"\(SYNC \d+ Hz, \d+ % load", "(SYNC N Hz, N % load", text)

    assert pace_masked(printed) == pace_masked(shown)
