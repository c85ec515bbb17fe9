"""Telemetry and recording on a full disk: loud, counted, bounded, a fault when required;
and a run never overwrites a previous one (issue 14, item 2).

The full disk is a tiny tmpfs (needs root for the mount; skipped without it): it takes the
files' headers, then answers writes with ENOSPC, and frees space when a filler is removed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import subprocess
import time
from pathlib import Path

import can
import numpy as np
import pytest
import structlog

from ehs_rt import runtime
from ehs_rt.apps.cli import main
from ehs_rt.config import load_config
from ehs_rt.config.schema import plain
from ehs_rt.drivers.inprocess import InProcessBus
from ehs_rt.drivers.recorder import Recorder
from ehs_rt.ehst import file_header
from ehs_rt.record import TEL_COLUMNS
from ehs_rt.telemetry import LossReport, TelemetryRing, TelemetryWriter, read_telemetry


@pytest.fixture
def tiny_disk(tmp_path: Path):
    """A 64 KiB tmpfs at tmp_path / "disk", unmounted afterwards."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


PAGE = 4096  # tmpfs allocates by page: a file's partly used page takes writes on a full disk


def _run_header_pages() -> int:
    """Pages the header of a run's telemetry file takes (its meta records the whole config
    and the run), with 2 kB to spare for the run's paths and command line."""
    meta = {"config": plain(load_config()), "run": {"command": ["x" * 30] * 20}}
    return -(-(len(file_header(TEL_COLUMNS * 2, meta)) + 2048) // PAGE)


HEADER_PAGES = _run_header_pages()  # room for a run's file header, not for its rows


def fill(disk: Path, leave_pages: int = 0) -> Path:
    """Fill the disk, less ``leave_pages`` pages (room for a file's header); the filler's
    path (remove it to free the space)."""
    filler = disk / "filler"
    with open(filler, "wb", buffering=0) as f, contextlib.suppress(OSError):
        while True:
            f.write(b"\0" * PAGE)
    if leave_pages:
        os.truncate(filler, filler.stat().st_size - leave_pages * PAGE)
    return filler


class Warnings:
    def __init__(self) -> None:
        self.events: list[tuple[str, dict]] = []

    def __call__(self, event: str, **values: object) -> None:
        self.events.append((event, values))

    def named(self, event: str) -> list[dict]:
        return [v for e, v in self.events if e == event]


def test_a_full_disk_is_warned_counted_and_writing_resumes_when_space_returns(tiny_disk):
    warn = Warnings()
    ring = TelemetryRing(("k", "x"), capacity_rows=1024)
    path = tiny_disk / "t.ehst"
    writer = TelemetryWriter(ring, path, start=False, warn=warn)
    row = np.zeros(2)

    def push(n: int) -> None:
        for _ in range(n):
            row[0] = ring.pushed
            ring.push(row)

    push(10)
    assert writer.write_pending() == 10 and writer.lost_rows == 0
    filler = fill(tiny_disk)
    for _ in range(5):  # five failing passes: one warning (then at most one per 10 s)
        push(600)  # 9.6 kB: more than the file's page has left
        assert writer.write_pending() == 0
    assert writer.lost_rows == 3000
    (first,) = warn.named("telemetry_lost")
    assert first["first"] is True and first["rows_lost"] == 600
    assert first["cause"].startswith("ENOSPC: No space left on device")
    assert str(path) in first["cause"] and first["path"] == str(path)
    # The failed chunks were cut off: the file reads back whole, without a damaged tail.
    got = read_telemetry(path)
    assert not got.truncated and len(got) == 10
    filler.unlink()
    push(7)
    assert writer.write_pending() == 7
    assert warn.named("telemetry_resumed") == [{"source": "telemetry", "path": str(path),
                                                "rows_lost": 3000}]
    writer.close()
    final = warn.named("telemetry_lost")[-1]
    assert final["final"] is True and final["rows_lost"] == 3000
    got = read_telemetry(path)
    assert not got.truncated and got.missing_rows == 3000  # the gap shows where
    np.testing.assert_array_equal(got["k"], np.r_[np.arange(10), np.arange(3010, 3017)])


def test_loss_reports_are_rate_limited_and_carry_the_count():
    now = [0.0]
    warn = Warnings()
    loss = LossReport("telemetry", "/x", "rows", warn, interval_s=10.0, clock=lambda: now[0])
    for _ in range(100):
        loss.lost_some(3, "ENOSPC")
        now[0] += 0.25
    # 25 s of losses: at 0, 10 and 20 s.
    assert [v["rows_lost"] for v in warn.named("telemetry_lost")] == [3, 123, 243]
    assert loss.lost == 300


def test_close_on_a_full_disk_does_not_raise(tiny_disk):
    warn = Warnings()
    ring = TelemetryRing(("k",), capacity_rows=1024)
    writer = TelemetryWriter(ring, tiny_disk / "t.ehst", start=False, warn=warn)
    fill(tiny_disk)
    for k in range(1024):
        ring.push(np.array([float(k)]))
    writer.close()  # the run's end must not depend on the disk
    assert writer.lost_rows == 1024 and warn.named("telemetry_lost")[-1]["final"] is True


def _run(config, channel: str, run_dir: Path, duration_s: float = 3.0, lockstep: bool = True,
         **safety: object) -> runtime.RunResult:
    if safety:
        config = dataclasses.replace(config, safety=dataclasses.replace(config.safety, **safety))
    return runtime.run(config, runtime.RunOptions(
        case="sine", controller="pid_rise", backend="virtual", channel=channel, lockstep=lockstep,
        duration_s=duration_s, progress=False, run_dir=str(run_dir)))


def test_a_run_on_a_full_disk_warns_and_counts_the_rows_lost(config, request, tiny_disk):
    fill(tiny_disk, leave_pages=HEADER_PAGES)
    with structlog.testing.capture_logs() as logs:
        outcome = _run(config, f"tl-{request.node.name}", tiny_disk / "run")
    assert outcome.final_state != "fault"
    on_disk = len(read_telemetry(tiny_disk / "run" / runtime.TELEMETRY_FILE))
    assert outcome.telemetry_lost == outcome.cycles - on_disk > 0
    metrics = outcome.metrics(config.runtime.windows_s)
    assert metrics["telemetry_lost"] == outcome.telemetry_lost
    lost = [e for e in logs if e["event"] == "telemetry_lost"]
    assert lost[0]["log_level"] == "warning" and "ENOSPC" in lost[0]["cause"]
    assert lost[-1]["final"] is True and lost[-1]["rows_lost"] == outcome.telemetry_lost


def test_telemetry_required_makes_a_full_disk_a_fault_and_exit_3(config, request, tiny_disk,
                                                                  capsys):
    filler = fill(tiny_disk, leave_pages=HEADER_PAGES)
    # In real time, so that the writer's passes (every 0.25 s) come while the loop runs.
    outcome = _run(config, f"tl-{request.node.name}", tiny_disk / "run", duration_s=2.0,
                   lockstep=False, telemetry_required=True)
    assert outcome.final_state == "fault"
    (fault,) = outcome.faults
    assert fault["cause"] == "telemetry_lost" and fault["code"] == 25
    assert "ENOSPC" in fault["error"] and fault["rows_lost"] > 0
    k = fault["cycle"]
    assert k < outcome.cycles - 1  # found in the loop, not only at close
    # Tripped after cycle k's own command (as an overrun is), with the safe command at once:
    # every later row has it.
    k += 1
    tel = outcome.result.telemetry
    safe = np.array(config.hardware.safe_command_v)
    cols = [TEL_COLUMNS.index("command1_v"), TEL_COLUMNS.index("command2_v")]
    np.testing.assert_array_equal(tel[k:, cols], np.broadcast_to(safe, (len(tel) - k, 2)))
    # ... and the command line exits 3
    (tiny_disk / "run" / runtime.TELEMETRY_FILE).unlink()
    (tiny_disk / "run").rmdir()
    filler.unlink()
    fill(tiny_disk, leave_pages=HEADER_PAGES)
    status = main(["run", "--backend", "virtual", "--lockstep", "--duration", "3", "--quiet",
                   "--channel", f"tl2-{request.node.name}", "--run-dir",
                   str(tiny_disk / "run"), "--set", "safety.telemetry_required=true",
                   "--on-fault", "exit"])
    assert status == runtime.EXIT_FAULT
    assert '"telemetry_lost"' in capsys.readouterr().out


def test_without_telemetry_required_a_full_disk_is_no_fault_and_exits_0(request, tiny_disk,
                                                                        capsys, tmp_path):
    fill(tiny_disk, leave_pages=HEADER_PAGES)
    metrics = tmp_path / "m.json"
    status = main(["run", "--backend", "virtual", "--lockstep", "--duration", "2", "--quiet",
                   "--channel", f"tl-{request.node.name}", "--run-dir", str(tiny_disk / "run"),
                   "--metrics-json", str(metrics)])
    assert status == runtime.EXIT_OK
    assert json.loads(metrics.read_text())["telemetry_lost"] > 0


def _send(channel: str, n: int) -> None:
    bus = InProcessBus(channel=channel)
    for i in range(n):
        bus.send(can.Message(arbitration_id=0x100 + i % 8, data=bytes(8),
                             is_extended_id=False))
    bus.shutdown()


def test_the_recorder_on_a_full_disk_warns_counts_and_keeps_draining(request, tiny_disk):
    warn = Warnings()
    channel = f"rec-{request.node.name}"
    fill(tiny_disk)  # python-can's Logger opens the file: no page needed until the flush
    rec = Recorder("inprocess", channel, str(tiny_disk / "frames.log"), warn=warn,
                   max_queue_frames=500)
    for _ in range(50):  # paced, so that the file's failure (not the queue) loses most
        _send(channel, 100)
        time.sleep(0.005)
    deadline = time.monotonic() + 30.0
    while rec.lost_frames < 5000 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(rec.bus._queue) <= 500  # bounded while the file fails
    rec.close()
    assert rec.frames_written == 0 and rec.lost_frames == 5000
    assert warn.named("recording_lost")[0]["first"] is True
    assert any("ENOSPC: No space left on device" in v["cause"]
               for v in warn.named("recording_lost"))
    assert rec.error is not None
    assert warn.named("recording_lost")[-1]["frames_lost"] == 5000


def test_the_recorders_queue_stays_bounded_when_its_thread_stalls(request, tmp_path,
                                                                 monkeypatch):
    warn = Warnings()
    channel = f"rec-{request.node.name}"
    rec = Recorder("inprocess", channel, str(tmp_path / "frames.log"), warn=warn,
                   max_queue_frames=100)
    release = __import__("threading").Event()
    write = rec.logger.on_message_received

    def stalled(msg: can.Message) -> None:
        release.wait()
        write(msg)

    monkeypatch.setattr(rec.logger, "on_message_received", stalled)
    _send(channel, 2000)
    assert len(rec.bus._queue) <= 100 and rec.bus.dropped >= 2000 - 100 - 1000
    release.set()
    rec.close()
    lines = (tmp_path / "frames.log").read_text().splitlines()
    assert rec.frames_written == len(lines) and rec.lost_frames == 2000 - len(lines) > 0
    assert "queue of 100 frames was full" in warn.named("recording_lost")[0]["cause"]


def test_a_run_dir_on_a_disk_full_already_is_refused_naming_it(request, tiny_disk, capsys):
    fill(tiny_disk)
    run_dir = tiny_disk / "run"
    status = main(["run", "--backend", "virtual", "--lockstep", "--duration", "1", "--quiet",
                   "--channel", f"tl-{request.node.name}", "--run-dir", str(run_dir)])
    assert status == runtime.EXIT_USAGE
    err = capsys.readouterr().err
    assert (f"--run-dir {run_dir}: cannot write {run_dir / runtime.TELEMETRY_FILE}: ENOSPC"
            in err)
