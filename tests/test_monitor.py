"""`ehs-rt monitor`: the screen of a recorded lockstep run with faults, replayed frame by frame
through MonitorState, against the run's own telemetry and counters; a live in-process bus."""

from __future__ import annotations

import argparse
import io
import threading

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
