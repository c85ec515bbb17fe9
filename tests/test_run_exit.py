"""`ehs-rt run`'s exit status is the run's, whatever happens to its output.

A run that ended in a fault exits 3 even if stdout's reader went away or the metrics / npz
cannot be written (systemd restarts a unit on other codes, which would clear a latched
fault); a run that ended well but could not write its results exits 1; a reader of stdout
that goes away (`| head`) neither stops the run nor changes its status, and the log lines
lost are counted. Every signal that ends a process by default (TERM, INT, HUP, QUIT) takes
the stop path: safe command, flush.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from ehs_rt import runtime
from ehs_rt.apps import run as run_app
from ehs_rt.apps.cli import main
from ehs_rt.telemetry import read_telemetry

FAULT = ("--inject", "drop:position1@0.5", "--on-fault", "exit")


def _run(tmp_path, *extra: str) -> int:
    return main(["run", "--backend", "virtual", "--lockstep", "--duration", "2", "--quiet",
                 "--channel", f"exit-{tmp_path.name}", *extra])


# Writable at start, full when written: /dev/full answers every write with ENOSPC.
FULL_DISK = "/dev/full"


def test_a_fault_exits_3_even_when_the_disk_is_full(tmp_path, capsys):
    assert _run(tmp_path, *FAULT, "--metrics-json", FULL_DISK) == runtime.EXIT_FAULT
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
    """`ehs-rt run ... | head -n 1`: the run's status, no traceback, metrics still written."""
    metrics = tmp_path / "m.json"
    args = ["run", "--backend", "virtual", "--lockstep", "--duration", "2", "--quiet",
            "--channel", f"pipe-{tmp_path.name}", "--metrics-json", str(metrics)]
    if faulted:
        args += FAULT
    proc = subprocess.Popen([sys.executable, "-m", "ehs_rt.apps.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # the reader is gone before the summary is printed
    _out, err = proc.communicate(timeout=120)
    assert proc.returncode == (runtime.EXIT_FAULT if faulted else runtime.EXIT_OK), err
    assert "Traceback" not in err and "Exception ignored" not in err
    assert "log line(s) could not be written" in err  # the lost lines are counted
    assert (json.loads(metrics.read_text())["final_state"] == "fault") is faulted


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
