"""`ehs-rt run`'s exit status is the run's, whatever happens to its output.

A run that ended in a fault exits 3 even if stdout's reader went away or the metrics / npz
cannot be written (systemd restarts a unit on other codes, which would clear a latched
fault); a run that ended well but could not write its results exits 1; a reader of stdout
that goes away (`| head`) neither stops the run nor changes its status, and the log lines
lost are counted, and the valves' last frames are the safe command; a reader that does not
read stalls nothing. Every signal that ends a process by default (TERM, INT, HUP, QUIT) takes
the stop path: safe command, flush; SIGUSR1 never kills, from the first line of the package.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ehs_rt import runtime
from ehs_rt.apps import run as run_app
from ehs_rt.apps.cli import main
from ehs_rt.config import load_config
from ehs_rt.drivers.codec import FrameMap
from ehs_rt.drivers.recorder import last_valve_commands
from ehs_rt.telemetry import read_telemetry

FAULT = ("--inject", "drop:position1@0.5", "--on-fault", "exit")


def _run(tmp_path, *extra: str) -> int:
    return main(["run", "--backend", "virtual", "--lockstep", "--duration", "2", "--quiet",
                 "--channel", f"exit-{tmp_path.name}", *extra])


# Writable at start, full when written: /dev/full answers every write with ENOSPC.
FULL_DISK = "/dev/full"


@pytest.mark.parametrize("flag", ["--metrics-json", "--out"])
def test_a_fault_exits_3_even_when_the_disk_is_full(tmp_path, capsys, flag):
    assert _run(tmp_path, *FAULT, flag, FULL_DISK) == runtime.EXIT_FAULT
    err = capsys.readouterr().err
    assert "ehs-rt: could not write: [Errno 28] No space left on device" in err


def test_a_good_run_whose_results_cannot_be_written_exits_1(tmp_path, capsys):
    assert _run(tmp_path, "--metrics-json", FULL_DISK) == run_app.EXIT_OUTPUT_FAILED
    assert "ehs-rt: could not write:" in capsys.readouterr().err
    # ... and with a writable path it is 0, with the file written
    good = tmp_path / "m.json"
    assert _run(tmp_path, "--metrics-json", str(good)) == runtime.EXIT_OK
    assert json.loads(good.read_text())["final_state"] != "fault"


@pytest.mark.parametrize(("extra", "message"), [
    (("--metrics-json", "{tmp}/no-such-dir/m.json"), "--metrics-json {tmp}/no-such-dir/m.json: "
                                                    "the directory {tmp}/no-such-dir does not"),
    (("--out", "{tmp}"), "--out {tmp}: is a directory, expected a file"),
    (("--record", "{tmp}/none/r.log"), "--record {tmp}/none/r.log: the directory"),
    (("--run-dir", "{tmp}/file"), "--run-dir {tmp}/file: {tmp}/file exists and is not a"),
    (("--run-dir", "{tmp}/file/b"), "--run-dir {tmp}/file/b: {tmp}/file exists and is not a"),
    (("--duration", "1e308"), "--duration takes 0 (until stopped) or up to 604800 s"),
    (("--duration", "nan"), "got nan"),
    (("--duration", "-1"), "got -1"),
])
def test_bad_outputs_and_durations_are_refused_before_the_bus_opens(tmp_path, capsys, extra,
                                                                    message):
    (tmp_path / "file").write_text("")
    args = [a.replace("{tmp}", str(tmp_path)) for a in extra]
    status = main(["run", "--backend", "virtual", "--lockstep", "--quiet",
                   "--channel", f"refuse-{tmp_path.name}", *args])
    assert status == runtime.EXIT_USAGE
    err = capsys.readouterr().err
    assert message.replace("{tmp}", str(tmp_path)) in err
    assert "state" not in err  # nothing ran: no lifecycle event


@pytest.mark.parametrize("faulted", [False, True])
def test_a_reader_that_goes_away_changes_nothing_but_stdout(tmp_path, faulted):
    """`ehs-rt run ... | head -n 1`: the run's status, no traceback, metrics still written,
    the valves' last frames 0 V (the safe command) and the telemetry complete."""
    metrics = tmp_path / "m.json"
    record = tmp_path / "frames.log"
    args = ["run", "--backend", "virtual", "--lockstep", "--duration", "2", "--quiet",
            "--channel", f"pipe-{tmp_path.name}", "--metrics-json", str(metrics),
            "--record", str(record), "--run-dir", str(tmp_path / "run")]
    if faulted:
        args += FAULT
    proc = subprocess.Popen([sys.executable, "-m", "ehs_rt.apps.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # the reader is gone before the summary is printed
    _out, err = proc.communicate(timeout=120)
    assert proc.returncode == (runtime.EXIT_FAULT if faulted else runtime.EXIT_OK), err
    assert "Traceback" not in err and "Exception ignored" not in err
    assert "log line(s) could not be written" in err  # the lost lines are counted
    data = json.loads(metrics.read_text())
    assert (data["final_state"] == "fault") is faulted
    frame_map = FrameMap(load_config().dbc_path)
    assert last_valve_commands(str(record), frame_map) == {"AXIS1_VALVE": 0.0,
                                                           "AXIS2_VALVE": 0.0}
    assert len(read_telemetry(tmp_path / "run" / runtime.TELEMETRY_FILE)) == data["cycles"]


def test_a_reader_that_never_reads_stalls_nothing(tmp_path):
    """stdout's pipe is full from the start and nobody reads it: the loop runs its whole
    duration all the same (logging goes through a bounded queue to a writer thread)."""
    read_end, write_end = os.pipe()
    fcntl.fcntl(write_end, 1031, 4096)  # F_SETPIPE_SZ: one page, quick to fill
    os.set_blocking(write_end, False)
    with pytest.raises(BlockingIOError):
        while True:
            os.write(write_end, b"x" * 512)
    os.set_blocking(write_end, True)
    cycles = 400
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        # lockstep: every cycle runs (a loaded machine skips none), so the rows are known.
        [sys.executable, "-m", "ehs_rt.apps.cli", "run", "--backend", "virtual", "--quiet",
         "--lockstep", "--duration", str(cycles / 200), "--channel", f"stuck-{tmp_path.name}",
         "--run-dir", str(run_dir), "--metrics-json", str(tmp_path / "m.json")],
        stdout=write_end, stderr=subprocess.PIPE)
    os.close(write_end)
    path = run_dir / runtime.TELEMETRY_FILE
    give_up = time.monotonic() + 120  # a bound for a stuck run, not a timing check
    try:
        # Every row of the run reaches the telemetry while stdout takes nothing.
        while not (path.exists() and len(read_telemetry(path)) == cycles):
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < give_up, "the loop stalled behind stdout"
            time.sleep(0.05)
    finally:
        with open(read_end, "rb") as r:  # now read: the summary, then the process ends
            r.read()
        _out, err = proc.communicate(timeout=60)
    assert proc.returncode == runtime.EXIT_OK, err
    assert json.loads((tmp_path / "m.json").read_text())["cycles"] == cycles


def _ignores_usr1(pid: int) -> bool:
    """SIGUSR1 (signal 10) in the process's ignored set (/proc's SigIgn mask)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigIgn:"):
            return bool(int(line.split()[1], 16) & 1 << (signal.SIGUSR1 - 1))
    return False


def test_sigusr1_during_start_up_does_not_kill(tmp_path):
    """From the package's first line on (before numba loads) a reset is ignored until run's
    handler takes it, and the handler takes no lock: a storm of SIGUSR1 through start-up and
    the loop, and the run ends with its own status, not by the signal or an internal
    error."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "ehs_rt.apps.cli", "run", "--backend", "virtual", "--quiet",
         "--duration", "2", "--channel", f"usr1-{tmp_path.name}",
         "--set", "safety.max_stall_s=1.0"],  # a loaded host's stall is not under test
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        # This process imported ehs_rt, which ignores SIGUSR1, and an ignored signal stays
        # ignored across exec: the child starts from the default, as under systemd.
        preexec_fn=lambda: signal.signal(signal.SIGUSR1, signal.SIG_DFL))
    give_up = time.monotonic() + 120
    while not _ignores_usr1(proc.pid):  # the interpreter itself is still starting
        assert proc.poll() is None and time.monotonic() < give_up
        time.sleep(0.001)
    sent = 0
    while proc.poll() is None:  # a storm: with threading.Event, 2 runs in 10 died of it
        proc.send_signal(signal.SIGUSR1)
        sent += 1
        time.sleep(0.001)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == runtime.EXIT_OK, (sent, err)
    assert sent > 10


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT, signal.SIGINT, signal.SIGTERM])
def test_every_terminating_signal_takes_the_stop_path(tmp_path, sig):
    assert sig in run_app.STOP_SIGNALS
    proc = subprocess.Popen(
        [sys.executable, "-m", "ehs_rt.apps.cli", "run", "--backend", "virtual", "--quiet",
         "--duration", "60", "--channel", f"sig-{tmp_path.name}", "--run-dir", str(tmp_path),
         "--metrics-json", str(tmp_path / "m.json")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    path = tmp_path / runtime.TELEMETRY_FILE
    give_up = time.monotonic() + 120  # a bound for a broken run, not a timing check
    while not (path.exists() and read_telemetry(path).chunks >= 1):
        if proc.poll() is not None or time.monotonic() > give_up:
            proc.kill()
            pytest.fail(f"the run did not start: {proc.communicate()}")
        time.sleep(0.05)
    proc.send_signal(sig)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == runtime.EXIT_OK, err
    assert "stopped by signal: safe command sent, telemetry flushed" in err
    metrics = json.loads((tmp_path / "m.json").read_text())
    assert len(read_telemetry(path)) == metrics["cycles"] < 60 * 200
