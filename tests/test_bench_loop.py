"""`ehs-rt bench --loop`: the structure of its figures (never their values: timing is noisy)."""

from __future__ import annotations

import importlib.util
import json

from ehs_rt.apps.bench_loop import EXTRA_IMPORTS, GOALS, baseline_loop, bench_loop


def test_baseline_loop_records_one_latency_per_cycle():
    latency = baseline_loop(0.005, 0.1)
    # 20 deadlines; a wake-up later than a whole period skips the deadlines it missed, as the
    # runtime's scheduler does, so a busy machine may leave fewer.
    assert 1 <= latency.shape[0] <= 20
    assert (latency >= 0).all()  # it never wakes before its deadline


def test_bench_loop_json(config, tmp_path, capsys):
    path = tmp_path / "loop.json"
    assert bench_loop(config, rate_hz=200.0, duration_s=0.5, block_s=0.25,
                      json_path=str(path), startup=True) == 0
    f = json.loads(path.read_text())
    assert f["benchmark"] == "loop" and f["rate_hz"] == 200.0 and f["blocks"] == 2
    for block in (f["baseline"]["wake_latency_us"], f["runtime"]["wake_latency_us"],
                  f["runtime"]["work_us"], f["runtime"]["period_us"], f["lockstep_work_us"]):
        assert set(block) == {"p50", "p99", "p999", "max"}
        assert block["p50"] <= block["p99"] <= block["p999"] <= block["max"]
    assert 1 <= f["baseline"]["cycles"] <= 100
    assert f["runtime"]["cycles"] + f["runtime"]["missed_cycles"] == 100
    assert f["wake_p99_ratio"] == (f["runtime"]["wake_latency_us"]["p99"]
                                   / f["baseline"]["wake_latency_us"]["p99"])
    for kind in ("cold", "warm"):
        startup = f["startup"][kind]
        assert startup["startup_to_first_cycle_s"] > 0
        assert startup["peak_rss_mb"] > 0
    # The extras the core's imports load here: installed ones only, and python-can's MF4
    # support loads asammdf whenever it is installed (the test extras install it).
    installed = [m for m in EXTRA_IMPORTS if importlib.util.find_spec(m) is not None]
    assert set(f["startup"]["extra_imports"]) <= set(installed)
    assert ("asammdf" in f["startup"]["extra_imports"]) == ("asammdf" in installed)
    assert set(f["goals"]) == {*GOALS, "overruns_own_work"}
    for goal in f["goals"].values():
        assert goal["met"] == (goal["measured"] <= goal["limit"])
    out = capsys.readouterr().out
    assert "wake-up p99 runtime / baseline" in out and "start-up (warm numba cache)" in out
    assert ("start-up includes extras installed here" in out) == bool(f["startup"]["extra_imports"])
