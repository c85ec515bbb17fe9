"""Two processes over python-can ``udp_multicast``: ``ehs-rt sim-node`` (the simulated valve
amplifiers and sensors) and ``ehs-rt run`` (the controller), in real time.

The valve amplifiers go fail-safe when the controller is SIGKILLed: valve frames stop, and
after ``valve_timeout_s`` each amplifier engages its fail-safe. A SIGTERMed controller sends
the safe command and exits 0.

udp_multicast runs only inside a network namespace whose one interface is loopback
(docs/architecture.md): ``tools/lo-netns`` makes one per scenario, held open by a ``cat``
process, and
every process of the scenario enters it with ``nsenter --net`` (so their exit statuses are
the processes' own). Each scenario also has its own multicast group and UDP port (the port
through python-can's ``CAN_CONFIG`` environment: ``ehs-rt`` has no option for it).

A third process on the group records every frame with its kernel receive time. From it the
test knows how many fail-safe engagements the controller's own pauses in valve frames explain
(its start-up, a stall), so the engagement the kill must add is asserted, not assumed: the
amplifier starts in fail-safe and may engage once more before the kill.

A third node (tools/bus_intruder.py, the safety table's Intruder) hijacks valve 1, sends a
second position 1 source or a heartbeat in state stopped: each is a latched fault naming
the cause within 10 cycles of its first frame (counted in cycles, through the SYNC counter).

Timing is never asserted (docs/architecture.md): the figures are printed (``pytest -rP``
shows them),
the bounds on waits only stop a broken run. The amplifier's timeout logic itself, on a fake
clock, is in tests/test_simnode.py (test_valve_timeout_in_lockstep,
test_realtime_valve_timeout_switches_at_the_deadline).
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from ehs_rt.drivers.codec import FrameMap

REPO = Path(__file__).resolve().parents[1]
LO_NETNS = REPO / "tools" / "lo-netns"
CLI = [sys.executable, "-m", "ehs_rt.apps.cli"]  # the ehs-rt console script's entry point
CYCLING_S = 2.5  # the controller cycles this long (after its start line) before the signal
AFTER_STOP_S = 0.5  # the sim node runs on this long after the controller is gone
# Bounds that only stop a broken run, not timing checks (a cold numba cache compiles first).
START_LIMIT_S = 120.0
EXIT_LIMIT_S = 10.0
# A pause in valve frames, as the recorder saw it, surely exceeded the amplifier's timeout
# when it is this much longer (the sim node may have handled the frame before the pause a
# little late: to it the pause looks that much shorter), and possibly did when it is no more
# than POSSIBLE_MARGIN_S shorter (printed only: a stalled sim node sees longer pauses).
SURE_MARGIN_S = 0.010
POSSIBLE_MARGIN_S = 0.015
PR_SET_PDEATHSIG = 1

RECORDER = """
import json, signal, sys, threading
import can
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
bus = can.Bus(interface="udp_multicast", channel=sys.argv[1], receive_own_messages=False)
rows = []
print("recording", flush=True)
try:
    while not stop.is_set():
        msg = bus.recv(0.05)
        if msg is not None:
            rows.append((msg.arbitration_id, msg.timestamp, bytes(msg.data).hex()))
finally:
    bus.shutdown()
    with open(sys.argv[2], "w") as f:
        json.dump(rows, f)
"""


def _die_with_parent() -> None:
    # If pytest itself dies, nothing of a scenario runs on (the sim node has no end of its own).
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


@pytest.fixture(scope="module")
def lo_netns_ok() -> None:
    """Skip the module's namespace tests unless tools/lo-netns works here (probed once)."""
    pytest.importorskip("msgpack", reason="python-can's udp_multicast bus needs msgpack")
    if shutil.which("nsenter") is None:
        pytest.skip("nsenter (util-linux) is not installed")
    probe = subprocess.run([str(LO_NETNS), "true"], capture_output=True, text=True,
                           timeout=30)
    if probe.returncode != 0:
        pytest.skip(f"no loopback-only network namespace here (tools/lo-netns: "
                    f"{probe.stderr.strip() or probe.returncode})")


class LoNetns:
    """A namespace of tools/lo-netns, held by a ``cat`` that ends when its stdin closes."""

    def __init__(self) -> None:
        self.holder = subprocess.Popen([str(LO_NETNS), "sh", "-c", "exec cat >/dev/null"],
                                       stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.PIPE, text=True,
                                       preexec_fn=_die_with_parent)
        comm = Path(f"/proc/{self.holder.pid}/comm")
        give_up = time.monotonic() + 10.0
        while True:
            if self.holder.poll() is not None:
                pytest.fail(f"tools/lo-netns failed: {self.holder.stderr.read()}")
            try:
                if comm.read_text().strip() == "cat":  # its checks passed: the namespace is up
                    break
            except OSError:
                pass  # it has just exited: poll() says so next time round
            if time.monotonic() > give_up:
                self.close()
                pytest.fail("tools/lo-netns did not start its command")
            time.sleep(0.01)
        self.path = f"/proc/{self.holder.pid}/ns/net"
        # Checked again from here before any udp_multicast bus is opened in it.
        assert os.readlink(self.path) != os.readlink("/proc/self/ns/net")
        links = subprocess.run(self._enter(["ip", "-o", "link", "show"]), capture_output=True,
                               text=True, check=True, timeout=10).stdout
        assert [line.split(": ")[1] for line in links.splitlines()] == ["lo"], links
        route = subprocess.run(self._enter(["ip", "route", "show", "224.0.0.0/4"]),
                               capture_output=True, text=True, check=True, timeout=10).stdout
        assert "dev lo" in route, route

    def _enter(self, args: list[str]) -> list[str]:
        return ["nsenter", f"--net={self.path}", "--", *args]

    def spawn(self, args: list[str], **popen: object) -> subprocess.Popen:
        """A process in the namespace (nsenter execs it: the Popen is the process itself)."""
        return subprocess.Popen(self._enter(args), preexec_fn=_die_with_parent, **popen)

    def close(self) -> None:
        if self.holder.stdin is not None:
            self.holder.stdin.close()
        try:
            self.holder.wait(EXIT_LIMIT_S)
        except subprocess.TimeoutExpired:
            self.holder.kill()
            self.holder.wait()


class Scenario:
    """The processes of one scenario: in a fresh namespace, on the UDP port ``port``, their
    output in ``work``; every one still running is killed at the end, whatever happens."""

    def __init__(self, work: Path, port: int):
        work.mkdir(parents=True, exist_ok=True)
        self.work = work
        self.env = {**os.environ, "CAN_CONFIG": json.dumps({"port": port})}
        self.procs: list[subprocess.Popen] = []
        self.ns = LoNetns()

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        with ((self.work / f"{name}.out").open("w") as out,
              (self.work / f"{name}.err").open("w") as err):
            proc = self.ns.spawn(args, stdout=out, stderr=err, env=self.env, cwd=REPO)
        self.procs.append(proc)
        return proc

    def __enter__(self) -> Scenario:
        return self

    def __exit__(self, *exc: object) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        self.ns.close()


def _wait_for_line(path: Path, text: str, proc: subprocess.Popen) -> None:
    give_up = time.monotonic() + START_LIMIT_S
    while time.monotonic() < give_up:
        if path.exists() and text in path.read_text():
            return
        if proc.poll() is not None:
            pytest.fail(f"{proc.args} ended ({proc.returncode}) before printing {text!r}: "
                        f"{path.read_text() if path.exists() else ''}")
        time.sleep(0.02)
    pytest.fail(f"{proc.args} did not print {text!r} within {START_LIMIT_S:g} s")


@dataclass
class Outcome:
    controller_rc: int
    sim_rc: int
    t_signal: float  # wall clock (time.time), as the recorder's kernel timestamps
    t_gone: float  # the controller reaped: it cannot send any more
    stop_s: float  # signal -> controller reaped, monotonic
    frames: list  # (frame ID, kernel receive time, data hex) of every frame on the group
    stats: dict  # the sim node's --stats-json
    metrics: dict | None  # the controller's --metrics-json (not written when killed)
    controller_err: str
    sim_err: str


def run_scenario(work: Path, group: str, port: int, stop_signal: int) -> Outcome:
    """Recorder, sim node, controller in one fresh namespace; stop_signal to the controller
    after CYCLING_S of cycles, SIGTERM to the sim node AFTER_STOP_S after the controller is
    gone. Every process is ended, whatever happens."""
    with Scenario(work, port) as scenario:
        start = scenario.start
        recorder = start("recorder", [sys.executable, "-c", RECORDER, group,
                                      str(work / "frames.json")])
        _wait_for_line(work / "recorder.out", "recording", recorder)
        sim = start("sim", [*CLI, "sim-node", "--interface", "udp_multicast", "--channel",
                            group, "--timing", "realtime",
                            "--stats-json", str(work / "stats.json")])
        _wait_for_line(work / "sim.err", "sim node on", sim)
        controller = start("controller", [
            *CLI, "run", "--backend", "udp_multicast", "--channel", group, "--quiet",
            "--duration", "30", "--metrics-json", str(work / "metrics.json")])
        _wait_for_line(work / "controller.err", "backend udp_multicast", controller)
        time.sleep(CYCLING_S)
        assert controller.poll() is None, (
            f"the controller ended before the signal: {(work / 'controller.err').read_text()}")
        t_signal = time.time()
        t0 = time.monotonic()
        controller.send_signal(stop_signal)
        controller_rc = controller.wait(EXIT_LIMIT_S)
        stop_s = time.monotonic() - t0
        t_gone = time.time()
        time.sleep(AFTER_STOP_S)
        sim.send_signal(signal.SIGTERM)
        sim_rc = sim.wait(EXIT_LIMIT_S)
        recorder.send_signal(signal.SIGTERM)
        assert recorder.wait(EXIT_LIMIT_S) == 0, (work / "recorder.err").read_text()
    metrics_path = work / "metrics.json"
    return Outcome(
        controller_rc=controller_rc, sim_rc=sim_rc, t_signal=t_signal, t_gone=t_gone,
        stop_s=stop_s, frames=json.loads((work / "frames.json").read_text()),
        stats=json.loads((work / "stats.json").read_text()),
        metrics=json.loads(metrics_path.read_text()) if metrics_path.exists() else None,
        controller_err=(work / "controller.err").read_text(),
        sim_err=(work / "sim.err").read_text())


@dataclass
class Valve:
    """One axis's valve frames as the recorder saw them."""

    times: list[float]
    commands_v: list[float]

    def gaps_s(self) -> list[float]:
        return [b - a for a, b in zip(self.times, self.times[1:], strict=False)]

    def longest_pause_s(self) -> float:
        return max(self.gaps_s(), default=0.0)

    def pauses(self, timeout_s: float) -> tuple[int, int]:
        """Pauses between consecutive frames that surely / possibly exceeded timeout_s."""
        gaps = self.gaps_s()
        return (sum(g > timeout_s + SURE_MARGIN_S for g in gaps),
                sum(g > timeout_s - POSSIBLE_MARGIN_S for g in gaps))


def valves(frame_map: FrameMap, frames: list) -> list[Valve]:
    out = []
    for name in ("AXIS1_VALVE", "AXIS2_VALVE"):
        codec = frame_map[name]
        values = [0.0] * len(codec.signals)
        times, commands = [], []
        for frame_id, t, data in frames:
            if frame_id == codec.frame_id:
                codec.decode(bytes.fromhex(data), values)
                times.append(t)
                commands.append(values[codec.signal("Command")])
        out.append(Valve(times, commands))
    return out


@pytest.fixture(scope="module")
def frame_map(config) -> FrameMap:
    return FrameMap(config.dbc_path)


def _check_fail_safe_after_stop(out: Outcome, frame_map: FrameMap, timeout_s: float) -> None:
    """Valve frames stopped with the controller, and each amplifier engaged its fail-safe
    once more than the controller's earlier pauses explain."""
    assert out.sim_rc == 0, out.sim_err
    assert out.stats["rejected"] == 0, out.stats
    for axis, valve in enumerate(valves(frame_map, out.frames)):
        assert valve.times, f"axis {axis + 1}: no valve frame on the bus"
        # Nothing after the controller was gone. The recorder, a process of its own, may
        # miss frames on a loaded machine (its socket buffer overflows), never invent any.
        assert valve.times[-1] <= out.t_gone
        accepted = out.stats["valve_accepted"][axis]
        assert accepted >= len(valve.times)
        # The node's own view: its last engagement came after the very last valve frame it
        # ever took, one communication timeout later.
        last_frame = out.stats["last_valve_frame_s"][axis]
        assert out.stats["failsafe_last_frame_s"][axis] == last_frame
        assert out.stats["failsafe_time_s"][axis] - last_frame >= timeout_s - 1e-9
        sure, possible = valve.pauses(timeout_s)
        engaged = out.stats["failsafe_engagements"][axis]
        if accepted > len(valve.times):
            print(f"axis {axis + 1}: the recorder missed {accepted - len(valve.times)} frames; "
                  "its pauses are not counted")
            continue
        last_s = valve.times[-1] - out.t_signal
        print(f"axis {axis + 1}: {len(valve.times)} valve frames, the last {last_s * 1e3:+.1f} "
              f"ms from the signal (command {valve.commands_v[-1]:+.3f} V): fail-safe due "
              f"{(last_s + timeout_s) * 1e3:+.1f} ms from it; {engaged} engagements, pauses "
              f"> timeout before: {sure} sure, {possible} possible (longest "
              f"{valve.longest_pause_s() * 1e3:.1f} ms)")
        assert engaged >= sure + 1, (
            f"axis {axis + 1}: {engaged} fail-safe engagements; the controller's own pauses "
            f"explain {sure}, and stopping it must add one")


def test_sigkilled_controller_leaves_the_amplifiers_fail_safe(lo_netns_ok, config, frame_map,
                                                              tmp_path):
    out = run_scenario(tmp_path, "239.74.163.21", 43121, signal.SIGKILL)
    print(f"SIGKILL -> controller reaped in {out.stop_s * 1e3:.1f} ms")
    assert out.controller_rc == -signal.SIGKILL, out.controller_err
    _check_fail_safe_after_stop(out, frame_map, config.hardware.sim_node.valve_timeout_s)


@pytest.fixture(scope="module")
def sigterm_run(lo_netns_ok, tmp_path_factory) -> Outcome:
    return run_scenario(tmp_path_factory.mktemp("sigterm"), "239.74.163.22", 43122,
                        signal.SIGTERM)


MACHINE_CAUSED = {"sensor_missing", "sensor_late", "sensor_frame_invalid", "loop_overruns",
                  "heartbeat_lost", "sync_error", "following_error"}


def test_sigtermed_controller_sends_the_safe_command_and_exits_0(sigterm_run, config,
                                                                 frame_map):
    out = sigterm_run
    frames = out.metrics["frames"] if out.metrics else None
    print(f"SIGTERM -> controller exited in {out.stop_s * 1e3:.0f} ms (status "
          f"{out.controller_rc}); {out.metrics and out.metrics['cycles']} cycles, frames "
          f"{frames}, held cycles {out.metrics and out.metrics['held_cycles']}")
    assert "stopped by signal: safe command sent" in out.controller_err
    assert out.metrics is not None and out.metrics["cycles"] > 0
    faults = out.metrics["faults"]
    if faults:
        # A starved machine can make frames late or the rods drift between the processes:
        # the run then ended in a (correct) fault, status 3. Nothing else is excused.
        print(f"machine-caused fault(s) before the signal: {faults}")
        assert {f["cause"] for f in faults} <= MACHINE_CAUSED, faults
        assert out.controller_rc == 3, out.controller_err
    else:
        assert out.controller_rc == 0, out.controller_err
    safe_v = config.hardware.safe_command_v
    for axis, valve in enumerate(valves(frame_map, out.frames)):
        after = [v for t, v in zip(valve.times, valve.commands_v, strict=True)
                 if t > out.t_signal]
        assert after, f"axis {axis + 1}: no valve frame after SIGTERM"
        assert after[-1] == pytest.approx(safe_v, abs=1e-9), after
    _check_fail_safe_after_stop(out, frame_map, config.hardware.sim_node.valve_timeout_s)


def test_controller_counts_only_frames_it_did_not_send(sigterm_run):
    received = sigterm_run.metrics["frames"]["received"]
    sent = sigterm_run.metrics["frames"]["sent"]
    print(f"controller: received {received}, sent {sent}; sim node sent "
          f"{sigterm_run.stats['frames_sent']}")
    # The sim node is the only other sender on the group.
    assert received <= sigterm_run.stats["frames_sent"]


def test_running_controller_never_lets_the_amplifiers_time_out(sigterm_run, config,
                                                               frame_map):
    timeout_s = config.hardware.sim_node.valve_timeout_s
    first = [v.times[1] - v.times[0] for v in valves(frame_map, sigterm_run.frames)]
    print(f"configure's safe command -> first cycle's valve frame: "
          f"{', '.join(f'{g * 1e3:.1f} ms' for g in first)}; engagements "
          f"{sigterm_run.stats['failsafe_engagements']}")
    # One engagement per axis after the controller stopped, and none while it ran but for
    # pauses the machine made (counted from the bus, not from a time bound): in particular
    # none between configure's safe command and the first cycle.
    for axis, valve in enumerate(valves(frame_map, sigterm_run.frames)):
        _sure, possible = valve.pauses(timeout_s)  # possible includes sure
        engaged = sigterm_run.stats["failsafe_engagements"][axis]
        assert engaged <= 1 + possible, (axis, engaged, possible)


def test_sim_node_with_a_duration_exits_soon_after_sigterm(tmp_path):
    err = tmp_path / "sim.err"
    with err.open("w") as f:
        proc = subprocess.Popen([*CLI, "sim-node", "--interface", "virtual", "--channel",
                                 "two-process-duration", "--duration", "60"],
                                stdout=subprocess.DEVNULL, stderr=f, cwd=REPO,
                                preexec_fn=_die_with_parent)
    try:
        _wait_for_line(err, "sim node on", proc)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(5.0)  # a bound for a broken run: it stops within a poll (20 ms)
        except subprocess.TimeoutExpired:
            stopped = "sim node stopped" in err.read_text()
            pytest.fail(f"still running 5 s after SIGTERM (serve() returned: {stopped})")
        print(f"SIGTERM -> sim node exited in {(time.monotonic() - t0) * 1e3:.0f} ms")
        assert rc == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# --- a third node on the bus (issue 14, item 3; docs/safety.md, "Threat model") ---------------

INTRUDER = REPO / "tools" / "bus_intruder.py"  # the third node (safety_table.Intruder)
INTRUDER_START_SYNCS = 600  # 3 s of cycles: the controller is active by then
INTRUDER_FRAMES = 30
DETECTION_LIMIT_CYCLES = 10  # the bound, from the first foreign frame


@dataclass
class Intrusion:
    controller_rc: int
    metrics: dict
    stats: dict  # the sim node's
    intruder: dict  # sent, first_sync (the SYNC counter before its first frame), syncs
    controller_err: str


def run_third_node(work: Path, group: str, port: int, third: list[str]) -> Intrusion:
    """Sim node, a third process (``third``, which prints "listening" once its bus is open,
    then acts and exits) and the controller in one fresh namespace; the controller is
    stopped (SIGTERM) once the third process has exited."""
    with Scenario(work, port) as scenario:
        start = scenario.start
        sim = start("sim", [*CLI, "sim-node", "--interface", "udp_multicast", "--channel",
                            group, "--timing", "realtime",
                            "--stats-json", str(work / "stats.json")])
        _wait_for_line(work / "sim.err", "sim node on", sim)
        node = start("third", third)
        _wait_for_line(work / "third.out", "listening", node)
        controller = start("controller", [
            *CLI, "run", "--backend", "udp_multicast", "--channel", group, "--quiet",
            "--duration", "0", "--metrics-json", str(work / "metrics.json")])
        assert node.wait(START_LIMIT_S + 90) == 0, (work / "third.err").read_text()
        time.sleep(0.2)  # the controller handles the last frames
        assert controller.poll() is None, (work / "controller.err").read_text()
        controller.send_signal(signal.SIGTERM)
        controller_rc = controller.wait(EXIT_LIMIT_S)
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(EXIT_LIMIT_S) == 0, (work / "sim.err").read_text()
    intruder = work / "intruder.json"
    return Intrusion(controller_rc=controller_rc,
                     metrics=json.loads((work / "metrics.json").read_text()),
                     stats=json.loads((work / "stats.json").read_text()),
                     intruder=json.loads(intruder.read_text()) if intruder.exists() else {},
                     controller_err=(work / "controller.err").read_text())


def run_intrusion(work: Path, group: str, port: int, kind: str) -> Intrusion:
    """run_third_node with tools/bus_intruder.py KIND as the third node."""
    return run_third_node(work, group, port, [
        sys.executable, str(INTRUDER), kind, "--interface", "udp_multicast", "--channel",
        group, "--start", str(INTRUDER_START_SYNCS), "--frames", str(INTRUDER_FRAMES),
        "--limit-s", str(START_LIMIT_S + 60), "--out", str(work / "intruder.json")])


def _check_intrusion_latched(out: Intrusion, cause: str, **named: object) -> None:
    """The run ended in the fault ``cause`` naming what ``named`` says, within
    DETECTION_LIMIT_CYCLES of the first foreign frame; or, if the machine faulted the run
    first (a starved loop), the backend still saw the intrusion."""
    assert out.intruder["sent"] == INTRUDER_FRAMES, out.intruder
    faults = out.metrics["faults"]
    assert faults, out.controller_err
    first = faults[0]
    if first["cause"] in MACHINE_CAUSED:
        print(f"a machine-caused fault latched first: {first}")
        return
    assert {k: first.get(k) for k in named} == named, first
    assert first["cause"] == cause, first
    # The SYNC counter is the cycle mod 256: the cycles from the SYNC before the first
    # foreign frame to the fault.
    cycles = (first["cycle"] - out.intruder["first_sync"]) & 0xFF
    print(f"{cause}: latched in cycle {first['cycle']}, {cycles} cycle(s) after the SYNC "
          f"before the first foreign frame; exit {out.controller_rc}")
    assert cycles <= DETECTION_LIMIT_CYCLES
    assert out.controller_rc == 3, out.controller_err  # ended in the fault, latched
    assert out.metrics["final_state"] == "fault"


def test_a_third_node_on_a_valve_id_is_a_latched_foreign_transmitter(lo_netns_ok, config,
                                                                    tmp_path):
    out = run_intrusion(tmp_path, "239.74.163.23", 43123, "valve")
    frames = out.metrics["frames_detail"]
    print(f"controller: {frames['foreign_frames']} foreign frames, last "
          f"{frames['last_foreign_id']}; sim node: counter_rejected "
          f"{out.stats['counter_rejected']}, foreign_writer {out.stats['foreign_writer']}")
    assert frames["foreign_frames"] >= 1 and frames["last_foreign_id"] == "0x201"
    _check_intrusion_latched(out, "foreign_transmitter", frame_id="0x201")
    # The hijacker's counter trick, as the amplifier saw it: the controller's frames whose
    # counter the intruder had taken are rejected, with another payload than the accepted
    # one. Axis 2 had no second writer.
    assert out.stats["counter_rejected"][0] >= 1
    assert out.stats["foreign_writer"][0] >= 1
    assert out.stats["foreign_writer"][1] == 0


def test_a_second_sender_on_a_sensor_id_is_a_latched_duplicate_source(lo_netns_ok, config,
                                                                     tmp_path):
    out = run_intrusion(tmp_path, "239.74.163.24", 43124, "sensor")
    rejected = out.metrics["frames_detail"]["rejected_by_cause"]
    print(f"controller: rejected {rejected}")
    assert rejected.get("duplicate_source", 0) >= 1
    _check_intrusion_latched(out, "duplicate_source", signal="position1_m")


def test_a_third_node_with_a_stopped_heartbeat_is_a_latched_heartbeat_invalid(lo_netns_ok,
                                                                            tmp_path):
    out = run_intrusion(tmp_path, "239.74.163.25", 43125, "heartbeat")
    print(f"controller: invalid heartbeats {out.metrics['frames_detail']['heartbeats_invalid']}")
    assert out.metrics["frames_detail"]["heartbeats_invalid"] >= 1
    _check_intrusion_latched(out, "heartbeat_invalid", device="AXIS1_HEARTBEAT", state=4)


# --- spoofed error frames and malformed datagrams (issue 14, findings item 14) ----------------

SPOOFER = """
import json, os, socket, sys
import can
group, sync_id, start = sys.argv[1], int(sys.argv[2], 0), int(sys.argv[3])
port = json.loads(os.environ["CAN_CONFIG"])["port"]
bus = can.Bus(interface="udp_multicast", channel=group, receive_own_messages=False)
print("listening", flush=True)
syncs = 0
try:
    while syncs < start:
        msg = bus.recv(0.05)
        if msg is not None and msg.arbitration_id == sync_id and not msg.is_error_frame:
            syncs += 1
    # An error frame with the bus-off class bit, as a SocketCAN controller would report it.
    bus.send(can.Message(arbitration_id=0x40, is_error_frame=True, is_extended_id=False,
                         dlc=8, data=bytes(8)))
    # A datagram on the group that python-can cannot unpack.
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
    raw.sendto(b"\\xc1 not a CAN frame", (group, port))
    raw.close()
finally:
    bus.shutdown()
print("sent", flush=True)
"""


def test_on_udp_multicast_a_spoofed_bus_off_or_a_malformed_datagram_latches_nothing(
        lo_netns_ok, frame_map, tmp_path):
    """udp_multicast has no CAN controller: an error frame on it was sent by some process,
    so its bus-off bit is no bus state (counted with the bus errors, whose limit a flood
    trips); a datagram python-can cannot unpack is one receive error, and the read goes on.
    Neither latches a fault."""
    out = run_third_node(tmp_path, "239.74.163.26", 43126, [
        sys.executable, "-c", SPOOFER, "239.74.163.26", hex(frame_map["SYNC"].frame_id),
        str(INTRUDER_START_SYNCS)])
    metrics, controller_rc = out.metrics, out.controller_rc
    frames = metrics["frames_detail"]
    events = {e["cause"]: e for e in metrics["bus_events"]}
    print(f"controller: error_frames {frames['error_frames']}, bus_off {frames['bus_off']}, "
          f"receive_errors {frames['receive_errors']}; faults {metrics['faults']}")
    assert frames["error_frames"] == 1 and frames["bus_off"] == 0
    assert "has no CAN controller" in events["error_frame"]["detail"]
    assert events["error_frame"]["error_class"] == "0x40"
    assert frames["receive_errors"] == 1 and "receive_error" in events
    # The sim node takes the same datagram: one receive error, and no pause for it.
    assert out.stats["receive_errors"] == 1 and out.stats["error_frames"] == 1, out.stats
    causes = {f["cause"] for f in metrics["faults"]}
    assert causes <= MACHINE_CAUSED | {"cycle_stall"}, metrics["faults"]
    if causes:
        print(f"a machine-caused fault latched: {metrics['faults']}")
    else:
        assert controller_rc == 0, out.controller_err


def test_sim_node_refuses_a_bus_off_injection_on_udp_multicast(lo_netns_ok, tmp_path):
    with Scenario(tmp_path, 43127) as scenario:
        sim = scenario.start("sim", [*CLI, "sim-node", "--interface", "udp_multicast",
                                     "--channel", "239.74.163.27", "--inject", "busoff:bus@1"])
        rc = sim.wait(START_LIMIT_S)
    err = (tmp_path / "sim.err").read_text()
    assert rc == 2, err
    assert "busoff:bus@1: udp_multicast has no CAN controller" in err
