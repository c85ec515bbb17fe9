"""`ehs-rt run --run-dir`: every cycle on disk, through SIGTERM; readable after SIGKILL."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ehs_rt import runtime
from ehs_rt.apps.cli import main
from ehs_rt.config import load_config
from ehs_rt.loop.stats import TIMING_COLUMNS
from ehs_rt.metrics import sync_and_tracking
from ehs_rt.record import SAFETY_COLUMNS, TEL_COLUMNS
from ehs_rt.telemetry import read_telemetry


def test_every_cycle_is_on_disk_as_in_memory(config, request, tmp_path):
    opts = runtime.RunOptions(case="square", controller="pid_rise", backend="virtual",
                              channel=f"rd-{request.node.name}", lockstep=True, duration_s=3.0,
                              progress=False, run_dir=str(tmp_path))
    outcome = runtime.run(config, opts)
    data = read_telemetry(tmp_path / runtime.TELEMETRY_FILE)
    assert not data.truncated and data.missing_rows == 0
    assert data.columns == TEL_COLUMNS + SAFETY_COLUMNS + TIMING_COLUMNS
    assert len(data) == outcome.cycles == 600
    np.testing.assert_array_equal(data.rows[:, : len(TEL_COLUMNS)], outcome.result.telemetry)
    n_tel, n_safety = len(TEL_COLUMNS), len(SAFETY_COLUMNS)
    np.testing.assert_array_equal(data.rows[:, n_tel:n_tel + n_safety], outcome.states)
    np.testing.assert_array_equal(data.rows[:, n_tel + n_safety:],
                                  outcome.timing_log.rows[: outcome.cycles])
    assert set(data["state"]) == {runtime.ACTIVE}  # a healthy run: active throughout
    assert data.meta["case"] == "square" and data.meta["period_s"] == config.period_s


@pytest.mark.parametrize("share, ran", [("auto", 40.0 / 49.0), (0.3, 0.3)])
def test_the_file_keeps_the_share_that_ran(share, ran, request, tmp_path, capsys):
    """cylinder2_share: auto is recorded as the number it resolved to on the run's plant
    (Table I's leakages: 40 / 49), beside the config as written."""
    config = load_config(overrides=[f"gains.force_adjust.cylinder2_share={share}"])
    opts = runtime.RunOptions(controller="pid_rise", backend="virtual", lockstep=True,
                              channel=f"rd-{request.node.name}", duration_s=0.1,
                              progress=False, run_dir=str(tmp_path))
    runtime.run(config, opts)
    meta = read_telemetry(tmp_path / runtime.TELEMETRY_FILE).meta
    assert meta["config"]["gains"]["force_adjust"]["cylinder2_share"] == share
    assert meta["cylinder2_share"] == pytest.approx(ran, rel=1e-12)
    said = capsys.readouterr().err
    assert ("(cylinder2_share auto: 0.816)" in said) == (share == "auto")


def _start(tmp_path, duration_s: float) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "ehs_rt.apps.cli", "run", "--backend", "virtual", "--quiet",
         "--duration", str(duration_s), "--channel", f"rd-{tmp_path.name}",
         "--run-dir", str(tmp_path), "--metrics-json", str(tmp_path / "m.json")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_chunks(path, chunks: int, proc: subprocess.Popen, limit_s: float = 120.0):
    give_up = time.monotonic() + limit_s  # a bound for a broken run, not a timing check
    while time.monotonic() < give_up:
        if proc.poll() is not None:
            pytest.fail(f"the run ended early: {proc.communicate()}")
        if path.exists() and read_telemetry(path).chunks >= chunks:
            return
        time.sleep(0.05)
    pytest.fail("no telemetry appeared")


def test_sigterm_sends_the_safe_command_flushes_everything_and_exits_0(tmp_path):
    proc = _start(tmp_path, 60.0)
    path = tmp_path / runtime.TELEMETRY_FILE
    _wait_for_chunks(path, 2, proc)
    proc.send_signal(signal.SIGTERM)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "stopped by signal: safe command sent, telemetry flushed" in err
    metrics = json.loads((tmp_path / "m.json").read_text())
    data = read_telemetry(path)
    assert not data.truncated
    assert len(data) == metrics["cycles"]  # every cycle run is on disk
    assert metrics["cycles"] < 60 * 200  # it did stop early


def test_after_sigkill_the_file_reads_back_consecutive_cycles(tmp_path):
    proc = _start(tmp_path, 60.0)
    path = tmp_path / runtime.TELEMETRY_FILE
    _wait_for_chunks(path, 3, proc)
    proc.kill()
    proc.communicate(timeout=60)
    data = read_telemetry(path)
    assert len(data) > 0 and data.missing_rows == 0
    t = data["time_s"]
    # Consecutive cycles from the first, each at k T (skipped deadlines would show as gaps
    # of whole periods, never as disorder).
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    k = np.round(t / 0.005)
    np.testing.assert_allclose(t, k * 0.005, atol=1e-12)


def test_duration_0_runs_until_stopped_keeping_the_last_rows_in_memory(config, request,
                                                                      tmp_path, monkeypatch):
    monkeypatch.setattr(runtime, "MEMORY_WINDOW_S", 1.0)  # 200 rows in memory
    opts = runtime.RunOptions(case="sine", controller="pid_rise", backend="virtual",
                              channel=f"rd-{request.node.name}", lockstep=True, duration_s=0.0,
                              progress=False, run_dir=str(tmp_path), stop=runtime.AtCycle(729))
    outcome = runtime.run(config, opts)
    assert outcome.cycles == 730
    t = outcome.result.telemetry[:, 0]
    assert len(t) == 200
    np.testing.assert_allclose(t, np.arange(530, 730) * config.period_s)  # the last, in order
    assert outcome.states.shape == (200, 2)
    data = read_telemetry(tmp_path / runtime.TELEMETRY_FILE)
    assert len(data) == 730  # every cycle on disk
    np.testing.assert_array_equal(data.rows[-200:, : len(TEL_COLUMNS)], outcome.result.telemetry)
    assert outcome.timing_log.count == 730


def test_a_negative_duration_is_a_clear_error(config):
    with pytest.raises(ValueError, match="duration must be a number of seconds >= 0"):
        runtime.run(config, runtime.RunOptions(case="sine", controller="pid", duration_s=-1.0))


def test_a_long_finite_run_keeps_a_window_in_memory_and_its_figures_whole(config, request,
                                                                          tmp_path,
                                                                          monkeypatch):
    # 86400 s no longer means 86400 s of rows in memory:
    plan = runtime._plan(config, runtime.RunOptions(case="sine", controller="pid",
                                                    duration_s=86400.0))
    assert plan.cycles == 86400 * 200
    assert plan.capacity == runtime.MEMORY_WINDOW_S * 200
    monkeypatch.setattr(runtime, "MEMORY_WINDOW_S", 1.0)  # 200 rows in memory
    outcome = runtime.run(config, runtime.RunOptions(
        case="sine", controller="pid_rise", backend="virtual", channel=f"lf-{request.node.name}",
        lockstep=True, duration_s=12.0, progress=False, run_dir=str(tmp_path / "run")))
    assert outcome.cycles == 2400 and outcome.result.telemetry.shape[0] == 200
    data = read_telemetry(tmp_path / "run" / runtime.TELEMETRY_FILE)
    assert len(data) == 2400
    whole = sync_and_tracking(data["time_s"], data["reference_m"], data["position1_m"],
                              data["position2_m"], config.runtime.windows_s)
    metrics = outcome.metrics(config.runtime.windows_s)
    assert metrics["sync_error_max_m"] == whole["sync_error_max_m"]
    assert metrics["tracking_error_max_m"] == whole["tracking_error_max_m"]
    assert set(whole["sync_error_max_m"]) == {"0-10", "10-30"}  # the early window too


def test_record_never_overwrites_and_run_dir_refuses_a_previous_run(request, tmp_path, capsys):
    frames = tmp_path / "frames.log"
    frames.write_text("the crashed run's frames\n")
    args = ["run", "--backend", "virtual", "--lockstep", "--duration", "0.5", "--quiet",
            "--channel", f"ow-{request.node.name}"]
    assert main([*args, "--record", str(frames)]) == runtime.EXIT_OK
    assert frames.read_text() == "the crashed run's frames\n"
    fresh = tmp_path / "frames.1.log"
    assert fresh.stat().st_size > 0
    out = capsys.readouterr()
    assert f"recording to {fresh}" in out.err and f"frames recorded to {fresh}" in out.err
    assert main([*args, "--record", str(frames)]) == runtime.EXIT_OK
    assert (tmp_path / "frames.2.log").stat().st_size > 0
    run_dir = tmp_path / "run"
    assert main([*args, "--run-dir", str(run_dir)]) == runtime.EXIT_OK
    before = (run_dir / runtime.TELEMETRY_FILE).read_bytes()
    assert main([*args, "--run-dir", str(run_dir)]) == runtime.EXIT_USAGE
    assert f"{run_dir / runtime.TELEMETRY_FILE} exists" in capsys.readouterr().err
    assert (run_dir / runtime.TELEMETRY_FILE).read_bytes() == before


def test_the_curves_go_on_through_a_fault_as_docs_operator_says(request, tmp_path):
    """docs/operator.md: in the fault state every sensor is still recorded (the curves go
    on), the valve commands are the safe command, and only a signal that did not arrive is
    missing, in any state."""
    from pathlib import Path

    run_dir = tmp_path / "run"
    assert main(["run", "--backend", "virtual", "--lockstep", "--duration", "2", "--quiet",
                 "--channel", f"curves-{request.node.name}", "--run-dir", str(run_dir),
                 "--inject", "drop:position1@0.5:for=0.1", "--on-fault", "hold"]) == \
        runtime.EXIT_FAULT
    tel = read_telemetry(run_dir / runtime.TELEMETRY_FILE)
    fault = tel["state"] == runtime.FAULT
    assert fault.sum() > 200
    after_drop = fault & (tel["time_s"] > 0.7)  # the dropped frames came back at 0.6 s
    for column in ("position1_m", "position2_m", "internal_force_n", "p1_cyl1_pa"):
        assert np.isfinite(tel[column][after_drop]).all(), column
    assert (tel["command1_v"][fault] == 0.0).all()  # config/hardware.yaml's safe command
    dropped = (tel["time_s"] >= 0.5) & (tel["time_s"] < 0.6)
    assert np.isnan(tel["position1_m"][dropped]).all()
    text = (Path(__file__).resolve().parents[1] / "docs" / "operator.md").read_text()
    assert "curves stop" not in text and "go on through a fault" in text
