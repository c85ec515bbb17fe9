"""``ehs-rt ctl`` and the loop's side of it (issue 16, item 5): each command against the
simulated plant, a gain change that is bumpless (in lockstep, against the same run without
it), and clients that hang while the loop runs on."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from ehs_rt import control_socket as cs
from ehs_rt import runtime
from ehs_rt.apps import cli
from ehs_rt.config import load_config
from ehs_rt.ehst import read_telemetry
from ehs_rt.runtime import commands

LOADED = ["safety.max_stall_s=1.0"]  # a loaded 2-core machine may stall a cycle by itself


class ScriptedMailbox(cs.Mailbox):
    """Requests given at chosen cycles: the loop asks once per cycle, so in lockstep each is
    applied at exactly its cycle."""

    def __init__(self, script: dict[int, cs.Request]):
        super().__init__()
        self.script = script
        self.asked = 0

    def __bool__(self) -> bool:
        cycle = self.asked
        self.asked += 1
        if cycle in self.script:
            self.put(self.script.pop(cycle))
        return super().__bool__()


def _lockstep(config, monkeypatch, tmp_path, name, script: dict[int, list[str]]):
    """A 4 s lockstep sine with the scripted requests prepared by the real Commander."""
    requests = {}

    def open_scripted(stack, cycle, config, options, plan):
        commander = commands.Commander(cycle, config, options.controller,
                                       (plan.safety.soft_stroke_min_m,
                                        plan.safety.soft_stroke_max_m))
        for k, words in script.items():
            request = cs.Request(words)
            assert commander.prepare(request), request.answer
            requests[k] = request
        return ScriptedMailbox(dict(requests))

    monkeypatch.setattr(runtime, "_open_control_socket", open_scripted)
    opts = runtime.RunOptions(case="sine", controller="pid_rise", backend="virtual",
                              channel=f"ctl-{name}", lockstep=True, duration_s=4.0,
                              progress=False, announce=False, run_dir=str(tmp_path / name))
    outcome = runtime.run(config, opts)
    return outcome, read_telemetry(tmp_path / name / runtime.TELEMETRY_FILE), requests


def test_a_gain_change_steps_the_command_by_what_the_new_gain_implies(config, monkeypatch,
                                                                     tmp_path):
    at = 400
    _, plain, _ = _lockstep(config, monkeypatch, tmp_path, "plain", {})
    _, changed, requests = _lockstep(config, monkeypatch, tmp_path, "changed",
                                     {at: ["gains", "set", "pid.kp_v_m=20"]})
    assert requests[at].answer == {"ok": True, "changed": {"pid.kp_v_m": 20.0},
                                   "name": "default (changed by ctl)"}
    kp_old = config.gains.pid.kp_v_m
    columns = [f"command{i}_v" for i in (1, 2)]
    for col in (*columns, "force_adjust_v", "position1_m"):
        np.testing.assert_array_equal(changed[col][:at], plain[col][:at])
    for i, col in enumerate(columns, start=1):
        e = changed["reference_m"][at] - changed[f"position{i}_m"][at]
        step = changed[col][at] - plain[col][at]
        # The integral is kept in volts: only the proportional term changes, by Δkp·e.
        assert step == pytest.approx((20.0 - kp_old) * e, abs=1e-9), (i, step, e)
    assert changed["force_adjust_v"][at] == pytest.approx(plain["force_adjust_v"][at],
                                                          abs=1e-12)


def test_a_gain_change_is_checked_as_the_gains_file_is(config):
    commander = commands.Commander(_FakeCycle(config), config, "pid_rise", (-1.35, 1.35))
    for words, message in (
            (["gains", "set", "pid.kp_v_m=-1"], "pid.kp_v_m"),
            (["gains", "set", "pid.no_such_gain=1"], "no_such_gain"),
            (["gains", "set", "force_adjust.robust_gain_v_s=0"], "robust_gain_v_s"),
            (["gains", "set"], "gains get | gains set KEY=VALUE"),
            (["move", "5"], "outside the soft stroke [-1.35, 1.35] m"),
            (["move", "up"], "not a position in m"),
            (["setpoint", "case:nope"], "nope"),
            (["setpoint", "can"], "only at the start of a run"),
            (["hold", "now"], "hold takes no arguments"),
            (["fly"], "unknown command 'fly'")):
        request = cs.Request(words)
        assert not commander.prepare(request), words
        assert not request.answer["ok"] and message in request.answer["error"], (words,
                                                                                 request.answer)


def test_a_new_source_is_loaded_with_the_runs_gains_file(tmp_path):
    """``setpoint`` loads the run's config again: with the gains file the run started with
    (here the directory has no default.yaml), not the directory's default."""
    import shutil

    directory = tmp_path / "config"
    shutil.copytree(load_config().directory, directory)
    gains = tmp_path / "rig.yaml"
    shutil.move(directory / "gains" / "default.yaml", gains)
    config = load_config(directory, gains)
    commander = commands.Commander(_FakeCycle(config), config, "pid_rise", (-1.35, 1.35))
    request = cs.Request(["setpoint", "case:square"])
    assert commander.prepare(request), request.answer


class _FakeCycle:
    def __init__(self, config):
        from ehs_rt.control.controllers import Controller
        from ehs_rt.control.setpoint import build_source

        self.controller = Controller("pid_rise", config.gains, config.plant.cylinders)
        self.source = build_source("hold", config.runtime.setpoint, config.cases,
                                   (-1.35, 1.35), config.period_s)


@pytest.fixture
def live(tmp_path):
    """A realtime virtual run with its control socket, in a thread, until stopped."""
    path = tmp_path / "control.sock"
    cfg = load_config(overrides=LOADED)
    opts = runtime.RunOptions(case="sine", controller="pid_rise", backend="virtual",
                              channel="ctl-live", duration_s=0.0, progress=False,
                              announce=False, run_dir=str(tmp_path / "run"),
                              control_socket=str(path))
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(outcome=runtime.run(cfg, opts)),
                              daemon=True)
    thread.start()
    give_up = time.monotonic() + 120
    while time.monotonic() < give_up:
        if path.exists():
            try:
                if cs.request(path, "status")["state"] == "active":
                    break
            except OSError:
                pass
        time.sleep(0.05)
    yield path, thread, result
    if thread.is_alive():
        with contextlib.suppress(OSError):
            cs.request(path, "stop")
        thread.join(30)


def _wait(seconds: float) -> None:
    time.sleep(seconds)


def test_each_command_on_a_running_loop(live, capsys):
    path, thread, result = live
    status = cs.request(path, "status")
    assert status["ok"] and status["state"] == "active" and status["setpoint"] == "sine"
    assert set(status) >= {"cycle", "time_s", "fault", "reference_m", "position1_m",
                           "position2_m", "sync_error_m", "command_v", "gains"}
    # hold: the set-point stops where it is (the limiter brakes), and stays.
    assert cs.request(path, "hold")["setpoint"] == "hold"
    _wait(1.0)
    a = cs.request(path, "status")["reference_m"]
    _wait(0.3)
    b = cs.request(path, "status")
    assert b["setpoint"] == "hold" and b["reference_m"] == pytest.approx(a, abs=1e-9)
    # move: to the position, within the set-point limits, and the rods follow.
    assert cs.request(path, "move 0.3")["setpoint"] == "move 0.3"
    _wait(2.5)
    s = cs.request(path, "status")
    assert s["reference_m"] == pytest.approx(0.3, abs=1e-9)
    # The rods follow (the paper's PID settles slowly: tens of mm behind after 2.5 s).
    for y in (s["position1_m"], s["position2_m"]):
        assert abs(y - 0.3) < 0.05 and abs(y - 0.3) < abs(a - 0.3) / 3, (y, a)
    refused = cs.request(path, "move 9")
    assert not refused["ok"] and "soft stroke" in refused["error"]
    # setpoint: another source, from where the set-point is.
    answer = cs.request(path, "setpoint steps")
    assert answer["setpoint"] == "steps" and answer["from_m"] == pytest.approx(0.3, abs=1e-9)
    # gains: get, set (logged), save.
    got = cs.request(path, "gains get")
    assert got["gains"]["pid"]["kp_v_m"] == pytest.approx(10.0)
    assert cs.request(path, "gains set pid.ki_v_m_s=100")["changed"] == {"pid.ki_v_m_s": 100.0}
    save = path.parent / "rig-gains.yaml"
    assert cs.request(path, f"gains save {save}")["saved"] == str(save)
    assert "ki_v_m_s: 100.0" in save.read_text()
    assert not cs.request(path, f"gains save {save}")["ok"]  # never replaced
    # reset with nothing latched: ignored, said so.
    assert cs.request(path, "reset") == {"ok": True, "state": "active", "was": "active"}
    # The command line: the same, exit statuses 0 / 1 / 2.
    assert cli.main(["ctl", "--socket", str(path), "--json", "status"]) == 0
    # (The run in this process logs to stdout too: the answer is the line with "ok".)
    (line,) = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith('{"ok"')]
    assert json.loads(line)["state"] == "active"
    assert cli.main(["ctl", "--socket", str(path), "move", "9"]) == 1
    assert "outside the soft stroke" in capsys.readouterr().err
    assert cli.main(["ctl", "--socket", str(path.parent / "none.sock"), "status"]) == 2
    # stop: the run ends as on SIGTERM, and the socket is gone.
    assert cs.request(path, "stop") == {"ok": True, "state": "stopping"}
    thread.join(30)
    assert not thread.is_alive()
    assert result["outcome"].final_state == "stopping"
    assert not path.exists()


def test_hung_clients_do_not_delay_a_cycle(live, tmp_path):
    """Clients that connect and never send, or ask and never read, are the socket thread's
    concern: the loop's periods and work while they hang are those of the same run's
    cycles without them (printed); no cycle stalls and nothing faults."""
    import socket

    path, thread, result = live
    _wait(1.0)
    t_hang = cs.request(path, "status")["time_s"]
    hung = []
    for _ in range(20):
        mute = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        mute.connect(str(path))
        hung.append(mute)
        deaf = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        deaf.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
        deaf.connect(str(path))
        deaf.sendall(b"gains get\n")  # a long answer, never read
        hung.append(deaf)
    _wait(3.0)
    t_free = cs.request(path, "status")["time_s"]
    for s in hung:
        s.close()
    _wait(2.0)
    cs.request(path, "stop")
    thread.join(30)
    outcome = result["outcome"]
    assert outcome.final_state == "stopping" and not outcome.faults, outcome.faults
    data = read_telemetry(tmp_path / "run" / runtime.TELEMETRY_FILE)
    t = data["time_s"]
    during = (t >= t_hang) & (t < t_free)
    after = t >= t_free + 0.2
    for column in ("period_s", "work_s"):
        with_hung = data[column][during]
        without = data[column][after]
        print(f"{column}: p50 / p99 / max with 40 hung clients "
              f"{np.nanpercentile(with_hung, 50) * 1e6:.0f} / "
              f"{np.nanpercentile(with_hung, 99) * 1e6:.0f} / {np.nanmax(with_hung) * 1e6:.0f} "
              f"us; without {np.nanpercentile(without, 50) * 1e6:.0f} / "
              f"{np.nanpercentile(without, 99) * 1e6:.0f} / {np.nanmax(without) * 1e6:.0f} us")
    # A loop that waited on a client would sit out the client's deadline (2 s) in a period.
    assert np.nanmax(data["period_s"][during]) < cs.CLIENT_DEADLINE_S / 4
    assert during.sum() > 0.8 * (t_free - t_hang) / data.meta["period_s"]


def test_run_takes_the_control_socket_and_its_group(tmp_path):
    args = cli.build_parser().parse_args(["run", "--control-socket", str(tmp_path / "c"),
                                          "--control-group", "adm"])
    assert (args.control_socket, args.control_group) == (str(tmp_path / "c"), "adm")


# What `ehs-rt ctl` must not load: it runs on the controller beside the 200 Hz loop.
HEAVY = ("numpy", "numba", "can", "yaml", "ehs_rt.runtime", "ehs_rt.apps.cli")
PROBE = f"""
import sys, time
t0 = time.perf_counter()
from ehs_rt.apps import entry
status = entry.main(sys.argv[1:])
heavy = [m for m in sys.modules if m in {HEAVY!r} or m.split('.')[0] in {HEAVY!r}]
print(round(time.perf_counter() - t0, 3), status, *sorted(heavy))
"""


def test_ctl_through_the_console_script_imports_none_of_the_loop(tmp_path, capsys):
    """The console script answers ``ehs-rt ctl`` without numpy, numba, python-can or the
    runtime, with the same exit status as the full command line (2: no run answers).
    ``-rP`` prints the wall time of both, measured in this test."""
    args = ["ctl", "--socket", str(tmp_path / "none.sock"), "status"]
    light = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True,
                           text=True, timeout=60)
    seconds, status, *loaded = light.stdout.split()
    assert (status, loaded) == ("2", []), light.stdout + light.stderr
    assert "no run answers" in light.stderr
    t0 = time.perf_counter()
    full = subprocess.run([sys.executable, "-m", "ehs_rt.apps.cli", *args],
                          capture_output=True, text=True, timeout=120)
    full_s = time.perf_counter() - t0
    assert full.returncode == 2 and "no run answers" in full.stderr
    with capsys.disabled():
        print(f"\nehs-rt ctl to its answer: {float(seconds):.3f} s through the console script,"
              f" {full_s:.3f} s through the full command line")


def test_ctl_help_on_its_own_is_the_full_command_lines(capsys):
    """``ehs-rt ctl --help`` from the console script lists the same options as through the
    full parser."""
    from ehs_rt.apps import ctl, entry
    with pytest.raises(SystemExit):
        entry.main(["ctl", "--help"])
    alone = capsys.readouterr().out
    with pytest.raises(SystemExit):
        cli.main(["ctl", "--help"])
    full = capsys.readouterr().out
    for option in ("--socket", "--json", "--timeout", "COMMAND"):
        assert option in alone and option in full
    assert alone.split("\n", 1)[0].startswith("usage: ehs-rt ctl")
    assert ctl.DESCRIPTION.split()[0] in alone
