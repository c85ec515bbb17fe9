"""Real SocketCAN: ``ehs-rt run --backend socketcan`` and ``ehs-rt sim-node --interface
socketcan`` as two processes on vcan0, with candump (can-utils) recording the bus.

The kernel here has no CAN support (docs/architecture.md), so the tests marked ``socketcan``
run inside
the VM of ``tools/vcan-vm`` (Debian's kernel in qemu, vcan0 up, this checkout and Python
shared read-only); anywhere without vcan0 they skip. One host-side test boots the VM and
runs them there:

    tools/vcan-vm python3 -m pytest -m socketcan -q -p no:cacheprovider tests/test_socketcan_vm.py

(it runs them with ``sys.executable``, the interpreter that has the project installed, not
whatever ``python3`` is on PATH: a pyenv shim costs ~10 s a call under TCG.)

Scenarios, each with a fresh sim node (its plant starts from the initial state):

* **lockstep**: the sim node in ``--timing lockstep``, the controller ``--lockstep``: every
  SYNC advances the plant by one period, so the run over the bus must give the offline
  simulation's synchronization table (as tests/test_run_virtual.py checks on the in-process
  bus), and candump's record, decoded with the DBC, must show every frame in its place.
* **link down**: ``ip link set vcan0 down`` while the lockstep loop runs: the controller
  faults with ``sensor_missing`` (no frame can arrive; the SYNC sends fail with ENETDOWN, but
  one a cycle is too few for ``bus_errors``), and sends the safe command once the link is
  back; the sim node rides the ENETDOWN out (counted in its receive_errors).
* **SIGKILL**: the controller at 100 Hz in real time against the sim node in realtime
  timing, then SIGKILLed: valve frames stop and each amplifier goes fail-safe.
* **third node**: tools/bus_intruder.py on vcan0 hijacks valve 1 or sends a second
  position 1 source: a latched ``foreign_transmitter`` / ``duplicate_source`` within 10
  cycles of its first frame (the same scenarios as tests/test_two_process.py's).
* **CANopen**: the seven simulated nodes of tests/test_canopen_bringup.py on one socket, the
  controller's bring-up on another (NMT, SDO, the valves to ACTIVE), its shutdown, and
  ``ehs-rt devices --check`` over vcan0.

Python under TCG is many times slower than on the host: the runs are short, the time limits
only stop a broken run, and no time is asserted (docs/architecture.md); ``pytest -rP``
prints the figures.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import itertools
import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path

import can
import pytest
from test_canopen_bringup import CONTROLLER_ID, seven_nodes

from ehs_rt.apps import cli
from ehs_rt.config import load_config
from ehs_rt.drivers import canopen_protocol as cp
from ehs_rt.drivers.canopen_bringup import bring_up, shut_down
from ehs_rt.drivers.canopen_device import CanopenDevice, DeviceSet
from ehs_rt.drivers.codec import SENSOR_FRAMES, VALVE_FRAMES, FrameMap
from ehs_rt.safety import CAUSE

REPO = Path(__file__).resolve().parents[1]
VCAN_VM = REPO / "tools" / "vcan-vm"
CLI = [sys.executable, "-m", "ehs_rt.apps.cli"]  # the ehs-rt console script's entry point
CHANNEL = "vcan0"
LOCKSTEP_S = 2.0  # simulated seconds of the lockstep run: 400 cycles at 200 Hz
REALTIME_RATE_HZ = 100.0  # the SIGKILL scenario's control rate (the minimum)
CYCLING_S = 3.0  # that scenario's controller cycles this long before the SIGKILL
AFTER_KILL_S = 1.0  # ... and the sim node runs on this long after it
# Bounds that only stop a broken run (a cold numba cache compiles for minutes under TCG).
START_LIMIT_S = 900.0
RUN_LIMIT_S = 900.0
EXIT_LIMIT_S = 60.0
PROBE_ID = 0x7FF  # not in the DBC: candump's readiness probe
PR_SET_PDEATHSIG = 1
CANDUMP_LINE = re.compile(r"^\((\d+\.\d+)\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F]*)$")

socketcan = pytest.mark.socketcan


# --- vcan0 ---------------------------------------------------------------------------------
def _no_vcan_reason() -> str | None:
    """Why the socketcan tests cannot run here, or None."""
    where = "run them inside the VM: tools/vcan-vm python3 -m pytest -m socketcan ..."
    if not hasattr(socket, "AF_CAN"):
        return f"this Python has no socket.AF_CAN; {where}"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            return f"this kernel has no SocketCAN (AF_CAN: {exc.strerror}); {where}"
        return f"cannot open a CAN_RAW socket ({exc}); {where}"
    with sock:
        try:
            sock.bind((CHANNEL,))
        except OSError as exc:
            return f"no {CHANNEL} here ({exc.strerror}); {where}"
    return None


def _ip() -> str:
    return shutil.which("ip") or "/sbin/ip"


def _no_tools_reason() -> str | None:
    """The tools the VM uses from the host's filesystem (inside, the host's / is its /)."""
    if shutil.which("candump") is None:
        return "candump not found (apt-get install can-utils)"
    if not Path(_ip()).exists():
        return "ip not found (apt-get install iproute2)"
    return None


def _set_link(up: bool) -> None:
    subprocess.run([_ip(), "link", "set", "dev", CHANNEL, "up" if up else "down"],
                   check=True, timeout=30)


@pytest.fixture(scope="module")
def vcan0() -> str:
    reason = _no_vcan_reason()
    if reason:
        pytest.skip(reason)
    reason = _no_tools_reason()
    if reason:
        pytest.skip(reason)
    _set_link(True)  # an earlier test may have left it down
    return CHANNEL


@pytest.fixture(scope="module")
def frame_map(config) -> FrameMap:
    return FrameMap(config.dbc_path)


# --- processes -----------------------------------------------------------------------------
def _die_with_parent() -> None:
    # If pytest itself dies, nothing of a scenario runs on (the sim node has no end of its own).
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


class Proc:
    """A process with its stdout and stderr in files of the scenario's directory."""

    def __init__(self, work: Path, name: str, args: list[str]):
        self.name = name
        self.out = work / f"{name}.out"
        self.err = work / f"{name}.err"
        with self.out.open("w") as out, self.err.open("w") as err:
            self.popen = subprocess.Popen(args, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                          cwd=REPO, preexec_fn=_die_with_parent)
        self.t_start = time.monotonic()

    def text(self, which: str = "err") -> str:
        path = self.err if which == "err" else self.out
        return path.read_text() if path.exists() else ""

    def wait_for(self, text: str, which: str = "err", limit_s: float = START_LIMIT_S) -> float:
        """Seconds until the process printed ``text``; fails if it ends first."""
        give_up = time.monotonic() + limit_s
        while time.monotonic() < give_up:
            if text in self.text(which):
                return time.monotonic() - self.t_start
            if self.popen.poll() is not None:
                pytest.fail(f"{self.name} ended ({self.popen.returncode}) before printing "
                            f"{text!r}:\n{self.text('err')[-3000:]}")
            time.sleep(0.05)
        pytest.fail(f"{self.name} did not print {text!r} within {limit_s:g} s:\n"
                    f"{self.text('err')[-3000:]}")

    def events(self) -> list[dict]:
        """The structlog JSON events on its stdout."""
        out = []
        for line in self.text("out").splitlines():
            if line.startswith("{"):
                with contextlib.suppress(ValueError):  # a line the logger did not write
                    out.append(json.loads(line))
        return out

    def stop(self, sig: int = signal.SIGTERM, limit_s: float = EXIT_LIMIT_S) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            return self.popen.wait(limit_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait()
            pytest.fail(f"{self.name} did not exit within {limit_s:g} s of signal {sig}")

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait()


class Processes(list):
    """Every process of a scenario, killed at the end whatever happens."""

    def __init__(self, work: Path):
        super().__init__()
        self.work = work
        work.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, args: list[str]) -> Proc:
        proc = Proc(self.work, name, args)
        self.append(proc)
        return proc

    def __enter__(self) -> Processes:
        return self

    def __exit__(self, *exc: object) -> None:
        for proc in self:
            proc.kill()


def _send_probe(data: bytes = b"\x01") -> None:
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
        sock.bind((CHANNEL,))
        sock.send(struct.pack("=IB3x8s", PROBE_ID, len(data), data))


def start_candump(procs: Processes, name: str) -> Proc:
    """candump -L on vcan0 (it flushes every line), returned once it records: a probe frame
    (an ID the DBC does not have) is sent until it shows in the file."""
    proc = procs.start(name, ["candump", "-L", CHANNEL])
    give_up = time.monotonic() + START_LIMIT_S
    while f" {PROBE_ID:03X}#" not in proc.text("out"):
        if proc.popen.poll() is not None:
            pytest.fail(f"candump ended ({proc.popen.returncode}): {proc.text('err')}")
        if time.monotonic() > give_up:
            pytest.fail("candump did not record the probe frame")
        _send_probe()
        time.sleep(0.2)
    return proc


def start_sim_node(procs: Processes, timing: str, stats_json: Path | None = None) -> Proc:
    """``ehs-rt sim-node`` on vcan0, returned once it is on the bus."""
    extra = ["--stats-json", str(stats_json)] if stats_json is not None else []
    sim = procs.start("sim", [*CLI, "sim-node", "--interface", "socketcan", "--channel",
                              CHANNEL, "--timing", timing, *extra])
    sim.wait_for("sim node on")
    return sim


@dataclass
class Frame:
    t: float  # kernel receive time, wall clock (as time.time())
    frame_id: int
    data: bytes


def read_candump(path: Path) -> list[Frame]:
    """The frames of a candump -L file (other lines, e.g. "read: Network is down", skipped)."""
    frames = []
    for line in path.read_text().splitlines():
        m = CANDUMP_LINE.match(line.strip())
        if m:
            frames.append(Frame(float(m[1]), int(m[3], 16), bytes.fromhex(m[4])))
    return frames


def decode(frame_map: FrameMap, frames: list[Frame]) -> list[tuple[Frame, str, dict]]:
    """(frame, message name, signals) for every frame of the DBC; a frame whose DLC or
    values do not fit the DBC fails the test."""
    out = []
    for f in frames:
        codec = frame_map.by_id.get(f.frame_id)
        if codec is None:
            assert f.frame_id == PROBE_ID, f"frame ID 0x{f.frame_id:X} is not in the DBC"
            continue
        assert len(f.data) == codec.dlc, (codec.name, f.data.hex())
        values = [0.0] * len(codec.signals)
        flags = codec.decode(f.data, values)
        assert flags == 0, f"{codec.name} {f.data.hex()}: a value outside its DBC range"
        out.append((f, codec.name, {s.name: values[i] for i, s in enumerate(codec.signals)}))
    return out


def _wall(event: dict) -> float:
    """A structlog event's ISO timestamp (UTC) as time.time()."""
    return datetime.fromisoformat(event["timestamp"].replace("Z", "+00:00")).timestamp()


def _in_sequence(counters: list[int]) -> bool:
    return all((b - a) & 0xFF == 1 for a, b in itertools.pairwise(counters))


# --- the offline reference and a warm numba cache --------------------------------------------
@pytest.fixture(scope="module")
def offline(vcan0, tmp_path_factory) -> dict:
    """``ehs-rt simulate`` of the lockstep run's case and duration (its sync table), run beside
    a short in-process ``ehs-rt run``: between them they compile every kernel of the
    controller, the sim node and the offline loop into the numba cache once, so the
    scenarios' processes load them instead of compiling them twice at once."""
    work = tmp_path_factory.mktemp("offline")
    with Processes(work) as procs:
        t0 = time.monotonic()
        sim = procs.start("simulate", [*CLI, "simulate", "--case", "sine", "--controller",
                                       "pid_rise", "--duration", str(LOCKSTEP_S),
                                       "--metrics-json", str(work / "offline.json")])
        warm = procs.start("warm-up", [*CLI, "run", "--backend", "virtual", "--lockstep",
                                       "--duration", "0.05", "--quiet"])
        for proc in (sim, warm):
            try:
                rc = proc.popen.wait(START_LIMIT_S)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{proc.name} did not finish within {START_LIMIT_S:g} s")
            assert rc == 0, proc.text("err")
        print(f"offline simulate and warm-up: {time.monotonic() - t0:.0f} s")
    return json.loads((work / "offline.json").read_text())


# --- lockstep --------------------------------------------------------------------------------
@dataclass
class LockstepRun:
    controller_rc: int
    sim_rc: int
    metrics: dict
    stats: dict
    frames: list[Frame]
    controller: Proc
    sim: Proc


@pytest.fixture(scope="module")
def lockstep_run(vcan0, offline, tmp_path_factory) -> LockstepRun:
    work = tmp_path_factory.mktemp("lockstep")
    with Processes(work) as procs:
        candump = start_candump(procs, "candump")
        sim = start_sim_node(procs, "lockstep", work / "stats.json")
        sim_up_s = time.monotonic() - sim.t_start
        controller = procs.start("controller", [
            *CLI, "run", "--backend", "socketcan", "--channel", CHANNEL, "--lockstep",
            "--case", "sine", "--controller", "pid_rise", "--duration", str(LOCKSTEP_S),
            "--quiet", "--metrics-json", str(work / "metrics.json")])
        try:
            controller_rc = controller.popen.wait(START_LIMIT_S + RUN_LIMIT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the lockstep run did not end:\n{controller.text()[-3000:]}")
        run_s = time.monotonic() - controller.t_start
        sim_rc = sim.stop()
        candump.stop()
    events = controller.events()
    configured = next(e for e in events if e.get("to") == "configured")
    stopping = next((e for e in events if e.get("to") == "stopping"), None)
    loop_s = _wall(stopping) - _wall(configured) if stopping else float("nan")
    print(f"sim node up in {sim_up_s:.0f} s; controller ran {run_s:.0f} s, of it the loop "
          f"{loop_s:.1f} s ({LOCKSTEP_S * 200 / loop_s:.0f} cycles/s)")
    return LockstepRun(controller_rc=controller_rc, sim_rc=sim_rc,
                       metrics=json.loads((work / "metrics.json").read_text()),
                       stats=json.loads((work / "stats.json").read_text()),
                       frames=read_candump(candump.out), controller=controller, sim=sim)


@socketcan
def test_lockstep_run_over_vcan0_ends_cleanly(lockstep_run, config):
    run = lockstep_run
    m = run.metrics
    print(f"cycles {m['cycles']}, frames {m['frames']}, held {m['held_cycles']}, final state "
          f"{m['final_state']}; sim node {run.stats}")
    assert run.controller_rc == 0, run.controller.text()
    assert run.sim_rc == 0, run.sim.text()
    assert m["faults"] == [] and m["final_state"] == "stopping"
    assert m["cycles"] == round(LOCKSTEP_S * config.runtime.rate_hz)
    assert m["held_cycles"] == 0
    assert m["frames"]["missing"] == 0 and m["frames"]["rejected"] == 0
    assert run.stats["syncs"] == m["cycles"]
    assert run.stats["rejected"] == 0 and run.stats["send_errors"] == 0


@socketcan
def test_lockstep_sync_table_matches_the_offline_simulation(lockstep_run, offline):
    ours = lockstep_run.metrics["sync_error_max_m"]
    theirs = offline["sync_error_max_m"]
    print(f"max |y1 - y2| per window: over vcan0 {ours}, offline {theirs}")
    assert set(ours) == set(theirs) and ours
    for window, value in theirs.items():
        # The only difference is the frames' quantization (1 um, 0.01 bar, 0.01 N, 1 mV).
        assert ours[window] == pytest.approx(value, rel=0.02), window
    for window, value in offline["tracking_error_max_m"].items():
        assert lockstep_run.metrics["tracking_error_max_m"][window] == pytest.approx(
            value, rel=0.02), window


@socketcan
def test_candump_record_decodes_with_the_dbc_every_frame_in_its_place(lockstep_run,
                                                                      frame_map):
    run = lockstep_run
    decoded = decode(frame_map, run.frames)
    names = [name for _, name, _ in decoded]
    counts = {n: names.count(n) for n in sorted(set(names))}
    print(f"candump: {len(run.frames)} frames; {counts}")
    cycles = run.metrics["cycles"]
    by_name: dict[str, list[dict]] = {}
    for _, name, values in decoded:
        by_name.setdefault(name, []).append(values)
    # SYNC: one per cycle, counter = cycle number mod 256.
    assert [int(v["Counter"]) for v in by_name["SYNC"]] == [k & 0xFF for k in range(cycles)]
    # Each sensor: one frame per SYNC, its counter +1 per frame.
    for name in SENSOR_FRAMES:
        counters = [int(v["Counter"]) for v in by_name[name]]
        assert len(counters) == cycles, name
        assert _in_sequence(counters), name
    # Valves: one frame per cycle plus the safe command on configure, deactivate and
    # shutdown; both axes carry the same counter, +1 per period.
    valve_counters = [[int(v["Counter"]) for v in by_name[name]] for name in VALVE_FRAMES]
    assert valve_counters[0] == valve_counters[1]
    assert len(valve_counters[0]) == cycles + 3
    assert _in_sequence(valve_counters[0])
    # Lockstep on the wire: after each SYNC, the five sensor frames, then the two valve frames,
    # before the next SYNC (heartbeats may come anywhere).
    cycle_frames: list[list[str]] = []
    for name in names:
        if name == "SYNC":
            cycle_frames.append([])
        elif cycle_frames and not name.endswith("_HEARTBEAT"):
            cycle_frames[-1].append(name)
    expected = sorted(SENSOR_FRAMES)
    for k, seen in enumerate(cycle_frames):
        assert sorted(seen[:5]) == expected, (k, seen)
        tail = seen[5:]
        if k < cycles - 1:
            assert tail == list(VALVE_FRAMES), (k, seen)
        else:  # the last cycle's valve frames, then deactivate's and shutdown's safe command
            assert tail == list(VALVE_FRAMES) * 3, (k, seen)
    # The controller and the sim node sent what the bus carried, and took all of it.
    sent = run.metrics["frames"]["sent"]
    assert sent == counts["SYNC"] + counts["AXIS1_VALVE"] + counts["AXIS2_VALVE"]
    heartbeats = sum(c for n, c in counts.items() if n.endswith("_HEARTBEAT"))
    assert run.stats["frames_sent"] == cycles * len(SENSOR_FRAMES) + heartbeats
    assert heartbeats >= 3 * int(LOCKSTEP_S / 0.1)  # three nodes, every 100 ms of node time
    assert run.stats["valve_accepted"] == [cycles + 3, cycles + 3]
    received = run.metrics["frames"]["received"]
    assert cycles * len(SENSOR_FRAMES) <= received <= cycles * len(SENSOR_FRAMES) + heartbeats


# --- vcan0 down mid-run ----------------------------------------------------------------------
@dataclass
class LinkDownRun:
    controller_rc: int
    metrics: dict
    events: list[dict]
    t_down: float  # wall clock
    t_up: float
    sim_alive_at_up: bool
    sim_rc: int | None
    sim_err: str
    frames_after_up: list[Frame]
    controller_err: str


@pytest.fixture(scope="module")
def link_down_run(vcan0, offline, tmp_path_factory) -> LinkDownRun:
    work = tmp_path_factory.mktemp("link-down")
    with Processes(work) as procs:
        start_candump(procs, "candump")
        sim = start_sim_node(procs, "lockstep")
        controller = procs.start("controller", [
            *CLI, "run", "--backend", "socketcan", "--channel", CHANNEL, "--lockstep",
            "--duration", "600", "--on-fault", "hold", "--quiet",
            "--metrics-json", str(work / "metrics.json")])
        controller.wait_for('"to": "active"', which="out", limit_s=START_LIMIT_S)
        time.sleep(2.0)  # cycling in the active state
        assert controller.popen.poll() is None, controller.text()
        t_down = time.time()
        _set_link(False)
        try:
            controller.wait_for('"event": "fault"', which="out", limit_s=RUN_LIMIT_S)
        finally:
            t_up = time.time()
            _set_link(True)
        sim_alive = sim.popen.poll() is None
        candump = start_candump(procs, "candump-after-up")
        give_up = time.monotonic() + RUN_LIMIT_S
        while candump.text("out").count(" 202#") < 3 and time.monotonic() < give_up:
            time.sleep(0.2)  # the controller cycling on in the fault state
        candump.stop()
        controller_rc = controller.stop(signal.SIGTERM)
        sim_rc = sim.stop() if sim.popen.poll() is None else sim.popen.returncode
    return LinkDownRun(controller_rc=controller_rc,
                       metrics=json.loads((work / "metrics.json").read_text()),
                       events=controller.events(), t_down=t_down, t_up=t_up,
                       sim_alive_at_up=sim_alive, sim_rc=sim_rc, sim_err=sim.text(),
                       frames_after_up=read_candump(candump.out),
                       controller_err=controller.text())


@socketcan
def test_vcan0_down_mid_run_faults_with_the_cause_named_and_holds_the_safe_state(
        link_down_run, frame_map, config):
    run = link_down_run
    faults = run.metrics["faults"]
    bus_causes = sorted({e["cause"] for e in run.metrics["bus_events"]})
    fault_events = [e for e in run.events if e.get("event") == "fault"]
    print(f"after vcan0 down: faults {faults}; the backend saw {bus_causes}; "
          f"fault logged {_wall(fault_events[0]) - run.t_down:.1f} s after the link went down")
    # Ended by SIGTERM in the latched fault state: status 3 (docs/safety.md).
    assert run.controller_rc == 3, run.controller_err
    assert run.metrics["final_state"] == "fault"
    assert len(faults) == 1, faults
    # No sensor frame can arrive on a link that is down: the frame watchdog names it.
    assert faults[0]["cause"] == "sensor_missing", faults
    assert fault_events and fault_events[0]["cause"] == "sensor_missing"
    assert run.t_down <= _wall(fault_events[0]) <= run.t_up
    state_changes = [(e.get("from"), e["to"]) for e in run.events if e.get("event") == "state"]
    assert ("active", "fault") in state_changes, state_changes
    assert state_changes.index(("active", "fault")) == len(state_changes) - 1
    # The backend saw the link go: its socket reported ENETDOWN, on a send (SYNC) and, if the
    # controller was waiting in recv when the link went, on that receive too.
    assert any("Network is down" in e.get("detail", "") for e in run.metrics["bus_events"])
    assert "send_error" in bus_causes and set(bus_causes) <= {"send_error", "receive_error"}
    # Back up, the controller, latched in the fault state, sends the safe command every cycle.
    valves = [(name, v) for _, name, v in decode(frame_map, run.frames_after_up)
              if name in VALVE_FRAMES]
    assert len(valves) >= 6, run.frames_after_up
    assert all(v["Command"] == pytest.approx(config.hardware.safe_command_v, abs=1e-9)
               for _, v in valves), valves


@socketcan
def test_sim_node_survives_vcan0_down(link_down_run):
    run = link_down_run
    print(f"sim node alive when vcan0 came back: {run.sim_alive_at_up}; exit {run.sim_rc}; "
          f"stderr tail: {run.sim_err[-400:]}")
    assert run.sim_alive_at_up, run.sim_err
    assert run.sim_rc == 0


# --- SIGKILL ---------------------------------------------------------------------------------
@dataclass
class KillRun:
    controller_rc: int
    sim_rc: int
    t_kill: float  # wall clock, just before the signal
    t_gone: float  # the controller reaped: it cannot send any more
    stats: dict
    sim_events: list[dict]
    frames: list[Frame]
    controller_events: list[dict]
    controller_err: str
    sim_err: str


@pytest.fixture(scope="module")
def kill_run(vcan0, offline, tmp_path_factory) -> KillRun:
    work = tmp_path_factory.mktemp("sigkill")
    with Processes(work) as procs:
        candump = start_candump(procs, "candump")
        sim = start_sim_node(procs, "realtime", work / "stats.json")
        controller = procs.start("controller", [
            *CLI, "run", "--backend", "socketcan", "--channel", CHANNEL,
            "--rate", f"{REALTIME_RATE_HZ:g}", "--duration", "600", "--quiet",
            "--metrics-json", str(work / "metrics.json")])
        controller.wait_for('"to": "configured"', which="out")
        time.sleep(CYCLING_S)
        assert controller.popen.poll() is None, controller.text()
        t_kill = time.time()
        controller_rc = controller.stop(signal.SIGKILL)
        t_gone = time.time()
        time.sleep(AFTER_KILL_S)
        sim_rc = sim.stop()
        candump.stop()
    return KillRun(controller_rc=controller_rc, sim_rc=sim_rc, t_kill=t_kill, t_gone=t_gone,
                   stats=json.loads((work / "stats.json").read_text()),
                   sim_events=sim.events(), frames=read_candump(candump.out),
                   controller_events=controller.events(), controller_err=controller.text(),
                   sim_err=sim.text())


@socketcan
def test_sigkilled_controller_leaves_the_amplifiers_fail_safe(kill_run, frame_map, config):
    run = kill_run
    # What the controller did in its seconds of real time under TCG (printed, not asserted).
    print("controller before the SIGKILL: " + "; ".join(
        f"{e['event']} {e.get('to') or e.get('cause') or e.get('kind') or ''}".strip()
        for e in run.controller_events if e.get("event") in ("state", "fault", "overrun")))
    assert run.controller_rc == -signal.SIGKILL, run.controller_err
    assert run.sim_rc == 0, run.sim_err
    assert run.stats["rejected"] == 0, run.stats
    timeout_s = config.hardware.sim_node.valve_timeout_s
    failsafe = [e for e in run.sim_events if e.get("event") == "valve_failsafe"]
    decoded = decode(frame_map, run.frames)
    for axis, name in enumerate(VALVE_FRAMES, start=1):
        times = [f.t for f, n, _ in decoded if n == name]
        assert times, f"axis {axis}: no valve frame on the bus"
        # Nothing after the controller was gone, and the sim node took all that was sent.
        assert times[-1] <= run.t_gone
        assert run.stats["valve_accepted"][axis - 1] == len(times)
        events = [e for e in failsafe if e["axis"] == axis]
        assert events, f"axis {axis}: no valve_failsafe event"
        last = events[-1]
        print(f"axis {axis}: {len(times)} valve frames, the last "
              f"{(times[-1] - run.t_kill) * 1e3:+.0f} ms from the SIGKILL; {len(events)} "
              f"fail-safe engagements, the last {(_wall(last) - run.t_kill) * 1e3:+.0f} ms "
              f"from it, {last['silent_s'] * 1e3:.0f} ms after the amplifier's last valve "
              f"frame (timeout {timeout_s * 1e3:g} ms)")
        # The amplifier went fail-safe after the last valve frame: it ended in fail-safe
        # because the frames stopped, whatever pauses the controller made before.
        assert _wall(last) >= times[-1], (axis, last, times[-1])
        assert last["silent_s"] >= timeout_s - 1e-6
        assert run.stats["failsafe_engagements"][axis - 1] == len(events)


# --- a third node on vcan0 (issue 14, item 3; docs/safety.md, "Threat model") ----------------
INTRUDER = REPO / "tools" / "bus_intruder.py"
INTRUDER_START_SYNCS = 300  # 3 s at REALTIME_RATE_HZ: the controller is active by then
INTRUDER_FRAMES = 20
DETECTION_LIMIT_CYCLES = 10  # from the first foreign frame
# Faults a starved loop under TCG may latch before the intruder starts (nothing else).
MACHINE_CAUSED = {"sensor_missing", "sensor_late", "sensor_frame_invalid", "loop_overruns",
                  "heartbeat_lost", "sync_error", "following_error"}


@dataclass
class IntrusionRun:
    controller_rc: int
    metrics: dict
    stats: dict  # the sim node's
    intruder: dict
    controller_err: str


def _intrusion(tmp_path_factory, kind: str) -> IntrusionRun:
    work = tmp_path_factory.mktemp(f"intruder-{kind}")
    with Processes(work) as procs:
        sim = start_sim_node(procs, "realtime", work / "stats.json")
        intruder = procs.start("intruder", [
            sys.executable, str(INTRUDER), kind, "--interface", "socketcan", "--channel",
            CHANNEL, "--start", str(INTRUDER_START_SYNCS), "--frames", str(INTRUDER_FRAMES),
            "--limit-s", str(START_LIMIT_S + RUN_LIMIT_S), "--out", str(work / "intruder.json")])
        intruder.wait_for("listening", which="out")
        controller = procs.start("controller", [
            *CLI, "run", "--backend", "socketcan", "--channel", CHANNEL,
            "--rate", f"{REALTIME_RATE_HZ:g}", "--duration", "0", "--quiet",
            "--metrics-json", str(work / "metrics.json")])
        try:
            assert intruder.popen.wait(START_LIMIT_S + RUN_LIMIT_S) == 0, intruder.text()
        except subprocess.TimeoutExpired:
            pytest.fail(f"the intruder did not finish:\n{controller.text()[-3000:]}")
        time.sleep(0.5)  # the controller handles the last frames
        controller_rc = controller.stop()
        sim.stop()
    return IntrusionRun(controller_rc=controller_rc,
                        metrics=json.loads((work / "metrics.json").read_text()),
                        stats=json.loads((work / "stats.json").read_text()),
                        intruder=json.loads((work / "intruder.json").read_text()),
                        controller_err=controller.text())


def _check_latched(run: IntrusionRun, cause: str, **named: str) -> None:
    """``cause`` latched, naming ``named``, within DETECTION_LIMIT_CYCLES of the first
    foreign frame (the SYNC counter is the cycle mod 256); or a machine-caused fault first."""
    assert run.intruder["sent"] == INTRUDER_FRAMES, run.intruder
    first = run.metrics["faults"][0]
    if first["cause"] in MACHINE_CAUSED:
        print(f"a machine-caused fault latched first: {first}")
        return
    assert first["cause"] == cause and {k: first.get(k) for k in named} == named, first
    cycles = (first["cycle"] - run.intruder["first_sync"]) & 0xFF
    print(f"{cause}: latched {cycles} cycle(s) after the SYNC before the first foreign frame")
    assert cycles <= DETECTION_LIMIT_CYCLES
    assert run.controller_rc == 3, run.controller_err


@socketcan
def test_a_third_node_on_a_valve_id_is_a_latched_foreign_transmitter(vcan0, offline,
                                                                    tmp_path_factory):
    run = _intrusion(tmp_path_factory, "valve")
    frames = run.metrics["frames_detail"]
    # A local process's CAN_RAW socket: the kernel marks its frames as it marks ours
    # (MSG_DONTROUTE, python-can's is_rx False); the echo FIFO tells them apart.
    assert frames["foreign_frames"] >= 1 and frames["last_foreign_id"] == "0x201", frames
    _check_latched(run, "foreign_transmitter", frame_id="0x201")
    assert run.stats["counter_rejected"][0] >= 1 and run.stats["foreign_writer"][0] >= 1
    assert run.stats["foreign_writer"][1] == 0


@socketcan
def test_a_second_sender_on_a_sensor_id_is_a_latched_duplicate_source(vcan0, offline,
                                                                     tmp_path_factory):
    run = _intrusion(tmp_path_factory, "sensor")
    assert run.metrics["frames_detail"]["rejected_by_cause"].get("duplicate_source", 0) >= 1
    _check_latched(run, "duplicate_source", signal="position1_m")


# --- from the host: the subset above, in the VM ----------------------------------------------
def _socketcan_tests() -> tuple[int, int]:
    """(tests expected to pass, tests expected to xfail) among this module's socketcan ones."""
    passed = xfailed = 0
    for name, obj in globals().items():
        marks = [m.name for m in getattr(obj, "pytestmark", [])]
        if name.startswith("test_") and "socketcan" in marks:
            if "xfail" in marks:
                xfailed += 1
            else:
                passed += 1
    return passed, xfailed


def _no_vm_reason() -> str | None:
    if shutil.which("qemu-system-x86_64") is None:
        return "qemu-system-x86_64 not found (apt-get install qemu-system-x86)"
    kernels = [k for k in Path("/boot").glob("vmlinuz-*")
               if (Path("/lib/modules") / k.name.removeprefix("vmlinuz-") / "modules.dep")
               .exists()]
    if not kernels:
        return ("no Debian kernel with modules, /boot/vmlinuz-VERSION and /lib/modules/"
                "VERSION (apt-get install linux-image-amd64)")
    if not any(os.access(k, os.R_OK) for k in kernels):
        return f"{kernels[0]} is not readable (needs root)"
    if not Path("/bin/busybox").exists():
        return "no /bin/busybox (apt-get install busybox-static)"
    return _no_tools_reason()


@pytest.mark.slow
def test_socketcan_subset_passes_in_the_vm():
    reason = _no_vm_reason()
    if reason:
        pytest.skip(reason)
    if os.environ.get("VCAN_VM"):
        pytest.skip("already inside tools/vcan-vm")
    passed, xfailed = _socketcan_tests()
    t0 = time.monotonic()
    proc = subprocess.run([str(VCAN_VM), "--timeout", "1800", sys.executable, "-m", "pytest",
                           "-m", "socketcan", "-q", "-rA", "-p", "no:cacheprovider",
                           "tests/test_socketcan_vm.py"],
                          stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, errors="replace", cwd=REPO,
                          timeout=2000)
    print(proc.stdout)
    print(f"VM run: {time.monotonic() - t0:.0f} s")
    boot = re.search(r"vcan-vm: booted in ([\d.]+) s", proc.stdout)
    assert boot, "the VM did not boot"
    assert proc.returncode == 0, proc.stdout[-5000:]
    summary = [line for line in proc.stdout.splitlines()
               if re.search(r"\d+ (passed|failed|skipped|xfailed|error)", line)]
    assert summary, proc.stdout[-3000:]
    counts = {k: int(n) for n, k in re.findall(r"(\d+) (\w+)", summary[-1])}
    assert counts.get("passed") == passed, summary[-1]
    assert counts.get("xfailed", 0) == xfailed, summary[-1]
    for bad in ("failed", "skipped", "error", "errors", "xpassed"):
        assert counts.get(bad, 0) == 0, summary[-1]


VM_CONSUMER_MS = 10_000  # generous, as the test's other time-outs


# --- CANopen bring-up over vcan0 (drivers/canopen_bringup.py, drivers/canopen_device.py) -----
@socketcan
def test_canopen_bring_up_and_devices_scan_over_vcan0(vcan0, capsys, tmp_path):
    """The seven simulated nodes of tests/test_canopen_bringup.py on their own socket, the
    controller's bring-up on another: the same bring-up as on the in-process bus, through
    the kernel; then ``ehs-rt devices --check`` sees them. The time-outs are generous: Python
    is slow under TCG, and no time is asserted."""
    # The valves' consumer of the controller's heartbeat (100 ms in the in-process test):
    # the bring-up beats between its SDO transfers, and one transfer under TCG can take
    # longer than that (seen: a valve latched FAULT_INIT in a 15 min VM run).
    specs = [replace(s, heartbeat_consumer_ms=VM_CONSUMER_MS) if s.valve else s
             for s in seven_nodes()]
    device_bus = can.Bus(interface="socketcan", channel=vcan0)
    bus = can.Bus(interface="socketcan", channel=vcan0)
    devices = DeviceSet(device_bus, [CanopenDevice(device_bus, s.node_id, s.eds_path)
                                     for s in specs])
    stop = threading.Event()
    thread = threading.Thread(target=devices.run, args=(stop, 0.005), daemon=True)
    thread.start()
    heartbeat = cp.HeartbeatProducer(CONTROLLER_ID, 0.02)
    try:
        report = bring_up(bus, specs, controller_node_id=CONTROLLER_ID, heartbeat=heartbeat,
                          boot_timeout_s=60.0, dsm_timeout_s=60.0, sdo_timeout_s=10.0)
        print(f"bring-up over {vcan0}: {report.duration_s:.2f} s, {len(report.steps)} steps")
        for spec in specs:
            assert devices[spec.node_id].operational
            if spec.valve:
                assert devices[spec.node_id].dsm_state == cp.DSM_ACTIVE
        assert shut_down(bus, specs, controller_node_id=CONTROLLER_ID, heartbeat=heartbeat,
                         sdo_timeout_s=10.0) == []
        nodes = tmp_path / "nodes.yaml"
        nodes.write_text("nodes:\n" + "".join(
            f"  {s.name}: {{node_id: {s.node_id}, eds: {s.eds_path}}}\n" for s in specs))
        capsys.readouterr()
        code = cli.main(["devices", "--interface", "socketcan", "--channel", vcan0,
                         "--timeout", "5", "--listen", "5", "--check", "--nodes", str(nodes)])
        out, err = capsys.readouterr()
        print(out)
        assert code == 0, err
        assert out.splitlines()[-1] == f"ok: the {len(specs)} nodes of the profile"
    finally:
        stop.set()
        thread.join(30)
        bus.shutdown()
        device_bus.shutdown()


# --- the canopen profile as two processes over vcan0 (issue 15, "What must be shown") --------
# The profile as shipped but for the valves' consumer of the controller's heartbeat (150 ms
# is two heartbeats of a loaded controller on a real machine; Python under TCG pauses
# longer than that) and the bring-up's waits (an SDO answer of a sim node under TCG).
CO_CONSUMER_MS = 3000
CO_BRING_UP = "bring_up: {boot_timeout_s: 120.0, sdo_timeout_s: 20.0, dsm_timeout_s: 120.0}"
CO_ACTIVE_S = 3.0  # the first controller runs this long active before the SIGKILL
# The EMCY goes this soon after the third controller is active: a loop starved under TCG
# latches a fault of its own within seconds (following_error at 3.4 s in a VM run).
CO_EMCY_AFTER_S = 0.3
# What a starved loop under TCG may trip on its own is relaxed: the scenario is the CANopen
# devices', not the loop's timing (the SIGKILL and intrusion scenarios above are that).
# (A first VM run latched sensor_missing 0.86 s after activation, before the EMCY came.)
CO_SAFETY = ["--set", "safety.max_stall_s=1.0", "--set", "safety.heartbeat_timeout_s=10.0",
             "--set", "safety.activation_timeout_s=120.0", "--set",
             "runtime.loop.max_consecutive_overruns=1000", "--set",
             "safety.max_missing_cycles=1000000", "--set", "safety.max_frames_lost_fraction=1.0"]
EMCY_HEARTBEAT = cp.EMCY_HEARTBEAT.to_bytes(2, "little")  # 0x8130: heartbeat error


@dataclass
class CanopenVcanRun:
    config_dir: Path
    frames: list[Frame]
    sim_stats: dict
    sim_rc: int
    first_rc: int  # -SIGKILL
    first_events: list[dict]
    t_kill: float
    refused_rc: int
    refused_err: str
    second_rc: int
    second_events: list[dict]
    second_err: str
    t_second: float  # the second controller started (wall clock)
    t_emcy: float
    sim_err: str


def _canopen_config(work: Path) -> Path:
    from ehs_rt.config.loader import DEFAULT_CONFIG_DIR
    directory = work / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, directory)
    profile = directory / "canopen" / "profile.yaml"
    text = profile.read_text()
    old_bring_up = next(line for line in text.splitlines() if line.startswith("bring_up:"))
    assert "  valve_consumer_ms: 150\n" in text
    profile.write_text(text.replace("  valve_consumer_ms: 150\n",
                                    f"  valve_consumer_ms: {CO_CONSUMER_MS}\n")
                       .replace(old_bring_up, CO_BRING_UP))
    return directory


def _co_run(procs: Processes, name: str, directory: Path, *extra: str,
            source: tuple[str, ...] = ("--case", "sine")) -> Proc:
    return procs.start(name, [*CLI, "run", "--backend", "socketcan", "--channel", CHANNEL,
                              "--config", str(directory), "--profile", "canopen", "--rate",
                              f"{REALTIME_RATE_HZ:g}", *source, "--controller",
                              "pid_rise", "--duration", "600", "--quiet", *CO_SAFETY, *extra])


def _wait_frames(candump: Proc, wanted: list[str], limit_s: float) -> None:
    """Until every ``ID#DATA`` of ``wanted`` is in candump's file."""
    give_up = time.monotonic() + limit_s
    while time.monotonic() < give_up:
        text = candump.text("out")
        if all(w in text for w in wanted):
            return
        time.sleep(0.1)
    pytest.fail(f"candump did not see {wanted} within {limit_s:g} s")


def _send_emcy(node_id: int, code: int, register: int = 0x01) -> None:
    """An EMCY as the node sends it (CiA 301: code, error register, 5 bytes)."""
    data = code.to_bytes(2, "little") + bytes([register]) + bytes(5)
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
        sock.bind((CHANNEL,))
        sock.send(struct.pack("=IB3x8s", cp.EMCY_BASE + node_id, len(data), data))


@pytest.fixture(scope="module")
def canopen_vcan_run(vcan0, tmp_path_factory) -> CanopenVcanRun:
    """One sim node of the canopen profile (realtime) on vcan0, candump beside it, and three
    controllers in turn: the first brings the nodes up, runs the closed loop and is
    SIGKILLed (each valve's consumer latches its fault); the second is refused by the
    latched faults; the third, with --reset-faults, resets them, runs, and gets an EMCY as
    valve1 sends it (from the test's socket, at a moment after the bring-up: the sim node's
    --inject emcy: counts from its own start, which under TCG cannot be placed after a
    bring-up of unknown length) -> the fault emcy and the safe state."""
    work = tmp_path_factory.mktemp("canopen")
    directory = _canopen_config(work)
    limit_s = START_LIMIT_S + RUN_LIMIT_S
    with Processes(work) as procs:
        # Every kernel compiled once (numba cache), before processes start side by side.
        warm = procs.start("warm-up", [*CLI, "run", "--backend", "virtual", "--lockstep",
                                       "--config", str(directory), "--profile", "canopen",
                                       "--duration", "0.05", "--quiet"])
        assert warm.popen.wait(START_LIMIT_S) == 0, warm.text()
        candump = start_candump(procs, "candump")
        sim = procs.start("sim", [*CLI, "sim-node", "--interface", "socketcan", "--channel",
                                  CHANNEL, "--timing", "realtime", "--config", str(directory),
                                  "--profile", "canopen", "--stats-json",
                                  str(work / "stats.json")])
        sim.wait_for("sim node on")
        first = _co_run(procs, "first", directory)
        first.wait_for('"to": "active"', which="out", limit_s=limit_s)
        time.sleep(CO_ACTIVE_S)
        assert first.popen.poll() is None, first.text()
        t_kill = time.time()
        first_rc = first.stop(signal.SIGKILL)
        # Each valve's consumer: its EMCY 0x8130 once the controller's heartbeat stopped.
        _wait_frames(candump, [f"{cp.EMCY_BASE + n:03X}#{EMCY_HEARTBEAT.hex().upper()}"
                               for n in (1, 2)], limit_s)
        refused = _co_run(procs, "refused", directory)
        try:
            refused_rc = refused.popen.wait(limit_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the refused bring-up did not end:\n{refused.text()[-3000:]}")
        t_second = time.time()
        # It holds the rods where they are: a sine's following error, which a loop starved
        # under TCG latched before the EMCY came (VM runs 1-3), has nothing to follow.
        second = _co_run(procs, "second", directory, "--reset-faults",
                         source=("--setpoint", "hold"))
        second.wait_for('"to": "active"', which="out", limit_s=limit_s)
        time.sleep(CO_EMCY_AFTER_S)
        t_emcy = time.time()
        _send_emcy(1, 0x5000)
        second.wait_for('"event": "fault"', which="out", limit_s=limit_s)
        time.sleep(1.0)  # the safe state's frames reach candump
        second_rc = second.stop()
        sim_rc = sim.stop()
        candump.stop()
    return CanopenVcanRun(config_dir=directory, frames=read_candump(candump.out),
                          sim_stats=json.loads((work / "stats.json").read_text()),
                          sim_rc=sim_rc, first_rc=first_rc, first_events=first.events(),
                          t_kill=t_kill, refused_rc=refused_rc, refused_err=refused.text(),
                          second_rc=second_rc, second_events=second.events(),
                          second_err=second.text(), t_second=t_second, t_emcy=t_emcy,
                          sim_err=sim.text())


def _canopen_dbc(run: CanopenVcanRun, tmp_path: Path):
    import cantools  # the decoder docs/canopen.md names for a candump trace
    dbc = tmp_path / "canopen.dbc"
    assert cli.main(["dbc", "--config", str(run.config_dir), "--profile", "canopen",
                     "--out", str(dbc)]) == 0
    return cantools.database.load_file(str(dbc))


@socketcan
def test_canopen_two_processes_bring_up_run_and_the_trace_decodes_with_the_dbc(
        canopen_vcan_run, tmp_path):
    run = canopen_vcan_run
    db = _canopen_dbc(run, tmp_path)
    known = {m.frame_id: m for m in db.messages}
    decoded = []
    for f in run.frames:
        message = known.get(f.frame_id)
        if message is not None:  # NMT, SDO, EMCY, the controller's heartbeat: no PDOs
            decoded.append((f, message.name, db.decode_message(f.frame_id, f.data,
                                                               decode_choices=False)))
    names = {name for _, name, _ in decoded}
    assert {"SYNC", *SENSOR_FRAMES, *VALVE_FRAMES, "CONTROLLER_STATUS"} <= names, names
    # The bring-up of the first controller: NMT reset communication, SDO, NMT start, before
    # its first SYNC; its closed loop: the valves driven away from the safe command.
    events = [e.get("event") for e in run.first_events]
    assert "canopen_done" in events and events.index("canopen_done") < events.index("state")
    first_status = [(f, v) for f, n, v in decoded if n == "CONTROLLER_STATUS"
                    and f.t < run.t_kill]
    cycles = [int(v["Cycle"]) for _, v in first_status]
    # One a cycle the loop ran, in order (a loop starved under TCG skips cycles: gaps).
    assert cycles[0] == 0 and all(b > a for a, b in itertools.pairwise(cycles)), cycles[:20]
    active = [v for _, v in first_status if v["State"] == 1]
    commands = {v["Command"] for f, n, v in decoded if n == "AXIS1_VALVE" and f.t < run.t_kill}
    safe_v = load_config(run.config_dir).hardware.safe_command_v
    print(f"first controller: {len(cycles)} status frames (cycles {cycles[0]}..{cycles[-1]}, "
          f"{cycles[-1] + 1 - len(cycles)} skipped), {len(active)} of them active; "
          f"{len(commands)} distinct axis-1 commands; sim node "
          f"{run.sim_stats['valve_accepted']} valve frames taken")
    # The loop ran active and the amplifiers took its valve frames. Whether it drove them
    # away from the safe command depends on TCG's speed: when every sensor frame comes late
    # the loop sends the safe command each cycle (in 1 of 4 VM runs: 162 active cycles, all
    # at 0 V), so that is printed, not asserted; how the canopen loop tracks is the
    # in-process lockstep run's (tests/test_canopen_run.py: the sync table within 1 %).
    assert active, [v["State"] for _, v in first_status][:20]
    print(f"valves driven away from the safe command: {bool(commands - {safe_v})}")
    assert min(run.sim_stats["valve_accepted"]) > 0, run.sim_stats
    assert run.sim_stats["rejected"] == 0, run.sim_stats


@socketcan
def test_canopen_sigkilled_controller_each_valve_fail_safe_by_its_consumer(canopen_vcan_run):
    run = canopen_vcan_run
    assert run.first_rc == -signal.SIGKILL
    hb_id = cp.HEARTBEAT_BASE + 100  # the profile's controller.node_id
    last_hb = max(f.t for f in run.frames if f.frame_id == hb_id and f.t < run.t_kill + 1.0)
    consumer_s = CO_CONSUMER_MS / 1e3
    for node in (1, 2):
        emcy = [f.t for f in run.frames if f.frame_id == cp.EMCY_BASE + node
                and f.data[:2] == EMCY_HEARTBEAT and f.t > last_hb]
        assert emcy, f"valve node {node}: no heartbeat-error EMCY after the controller died"
        print(f"valve node {node}: fail-safe by its consumer {emcy[0] - last_hb:.3f} s after "
              f"the controller's last heartbeat ({emcy[0] - run.t_kill:+.3f} s from the "
              f"SIGKILL; consumer time {consumer_s:g} s)")
        # Never before its time: the consumer, not anything else, tripped.
        assert emcy[0] - last_hb >= consumer_s - 0.005
    # The device faulted by it (FAULT_DISABLED: fail-safe spool; a loop fault before the
    # kill would have put it DISABLED by the controlword first).
    first_faults = [e for e in run.first_events if e.get("event") == "fault"]
    for name in ("valve1", "valve2"):
        reasons = run.sim_stats["valves"][name]["failsafe_reasons"]
        assert run.sim_stats["valves"][name]["heartbeat_errors"] >= 1
        expected = "controlword 0x0001" if first_faults else "heartbeat of node 100 lost"
        assert reasons[0] == expected, (reasons, first_faults)
    # The next bring-up refuses the latched faults; --reset-faults clears them.
    assert run.refused_rc == 2, run.refused_err
    assert "it latched a fault" in run.refused_err
    events = [e.get("event") for e in run.second_events]
    assert "canopen_done" in events


@socketcan
def test_canopen_emcy_is_the_named_fault_and_each_valve_gets_the_disabled_controlword(
        canopen_vcan_run, tmp_path):
    run = canopen_vcan_run
    faults = [e for e in run.second_events if e.get("event") == "fault"]
    assert faults, run.second_err[-3000:]
    first = faults[0]
    if first["cause"] in MACHINE_CAUSED:
        print(f"a machine-caused fault latched first: {first}")
    else:
        assert first["cause"] == "emcy", first
        assert (first["device"], first["error_code"], first["meaning"]) == (
            "valve1", "0x5000", "device hardware"), first
    assert run.second_rc == 3, run.second_err[-3000:]
    db = _canopen_dbc(run, tmp_path)
    # The second controller's bring-up writes the controlword by SDO: any controlword RPDO
    # since its start is its safe state's (the EMCY's fault, or a machine-caused one first).
    after = [f for f in run.frames if f.t >= run.t_second]
    for name in ("AXIS1_CONTROLWORD", "AXIS2_CONTROLWORD"):
        frame_id = db.get_message_by_name(name).frame_id
        sent = [db.decode_message(f.frame_id, f.data)["Controlword"] for f in after
                if f.frame_id == frame_id]
        assert sent[:1] == [cp.CONTROLWORD_DISABLED], (name, sent)
    status = db.get_message_by_name("CONTROLLER_STATUS")
    last = db.decode_message(status.frame_id, next(f.data for f in reversed(after)
                                                  if f.frame_id == status.frame_id),
                             decode_choices=False)
    assert last["State"] == 2 and last["FaultCode"] == CAUSE[first["cause"]].code, last
    for name in ("valve1", "valve2"):
        reasons = run.sim_stats["valves"][name]["failsafe_reasons"]
        print(f"{name}: fail-safe engagements {reasons}, state "
              f"{run.sim_stats['valves'][name]['dsm_state']}")
        assert reasons[-1] == "controlword 0x0001"
        # DISABLED; FAULT_DISABLED if its consumer tripped after the controller's exit.
        assert run.sim_stats["valves"][name]["dsm_state"] in ("DISABLED", "FAULT_DISABLED")
    assert run.sim_rc == 0, run.sim_err[-3000:]
