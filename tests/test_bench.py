"""ehs-rt bench --sim: the figures it reports and their JSON, never the timings themselves."""

from __future__ import annotations

import json
import sys

import pytest

from ehs_rt.apps.bench_sim import bench_sim
from ehs_rt.apps.cli import main
from ehs_rt.config import Config
from ehs_rt.plant.stability import substeps_for

pytest.importorskip("scipy")


def _check_timing_block(block: dict, repeats: int) -> None:
    assert block["repeats"] == repeats
    assert len(block["times_s"]) == repeats
    assert all(isinstance(t, float) and t > 0.0 for t in block["times_s"])
    assert block["min_s"] == min(block["times_s"])
    assert block["min_s"] <= block["median_s"] <= max(block["times_s"])
    assert block["realtime_factor_median"] > 0.0
    assert block["realtime_factor_best"] >= block["realtime_factor_median"]


def test_bench_sim_json_structure(config: Config, tmp_path, capsys) -> None:
    path = tmp_path / "bench.json"
    assert bench_sim(config, repeats=3, scipy_repeats=2, json_path=str(path),
                     duration_s=0.25) == 0
    figures = json.loads(path.read_text())
    assert figures["benchmark"] == "sim"
    assert (figures["case"], figures["controller"]) == ("sine", "pid_rise")
    assert figures["duration_s"] == pytest.approx(0.25)
    assert figures["periods"] == 50
    assert figures["period_s"] == config.period_s
    assert figures["substeps"] == substeps_for(config.plant, config.period_s) == 1
    _check_timing_block(figures["numba"], 3)
    _check_timing_block(figures["scipy"], 2)
    assert set(figures["scipy"]["solver"]) >= {"method", "rtol", "atol_position_m"}
    ratio = figures["ratio_scipy_over_numba"]
    assert ratio["median"] == pytest.approx(
        figures["scipy"]["median_s"] / figures["numba"]["median_s"])
    assert ratio["min"] == pytest.approx(figures["scipy"]["min_s"] / figures["numba"]["min_s"])
    # Both paths simulate the same loop: positions agree to the numba RK4 error.
    assert 0.0 <= figures["max_position_difference_m"] < 1e-5
    goals = figures["goals"]
    assert set(goals) == {"realtime_factor", "speedup_vs_scipy"}
    for goal in goals.values():
        assert set(goal) == {"target", "measured", "met"}
        assert isinstance(goal["met"], bool)
        assert goal["met"] == (goal["measured"] >= goal["target"])
    assert goals["realtime_factor"]["target"] == 10_000
    assert goals["speedup_vs_scipy"]["target"] == 500
    machine = figures["machine"]
    assert set(machine) >= {"python", "numpy", "numba", "scipy", "nproc", "cpu"}
    assert isinstance(machine["nproc"], int) and machine["nproc"] >= 1
    out = capsys.readouterr()
    assert "ratio scipy/numba" in out.out
    assert out.out.count("goal >=") == 2
    assert "scipy run 2/2" in out.err  # progress of the slow part


def test_bench_sim_without_scipy(config: Config, monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "scipy", None)
    monkeypatch.setitem(sys.modules, "scipy.integrate", None)
    assert bench_sim(config, repeats=1, scipy_repeats=1, json_path=None, duration_s=0.05) != 0
    assert "scipy is not installed" in capsys.readouterr().err


@pytest.mark.parametrize(("repeats", "scipy_repeats"), [(0, 1), (1, 0)])
def test_bench_sim_rejects_no_repeats(config: Config, repeats: int, scipy_repeats: int) -> None:
    assert bench_sim(config, repeats=repeats, scipy_repeats=scipy_repeats, json_path=None,
                     duration_s=0.05) == 2


def test_cli_bench_sim_full_case(tmp_path) -> None:
    path = tmp_path / "bench.json"
    assert main(["bench", "--sim", "--repeats", "2", "--scipy-repeats", "1",
                 "--json", str(path)]) == 0
    figures = json.loads(path.read_text())
    assert figures["duration_s"] == 50.0 and figures["periods"] == 10_000


def test_bench_soak_watches_the_command_from_outside(tmp_path, capsys) -> None:
    """A short soak: every window reported with its ratios, descriptors and threads flat,
    the trend not measured (shorter than the memory window), and the figures as JSON."""
    out = tmp_path / "soak.json"
    status = main(["bench", "--soak", "--soak-duration", "6", "--soak-window", "2",
                   "--soak-json", str(out)])
    text = capsys.readouterr().out
    figures = json.loads(out.read_text())
    assert status == 0, text
    assert [(w["from_s"], w["to_s"]) for w in figures["windows"]] == [(0, 2), (2, 4), (4, 6)]
    assert figures["cycles"] + sum(w["missed_cycles"] for w in figures["windows"]) == 1200
    assert figures["windows"][figures["baseline_window"]]["rss_ratio"] == 1.0
    assert figures["fd_growth"] == 0 and figures["thread_growth"] == 0
    assert figures["goals"]["rss_growth_mb_per_h_after_window"]["met"] is None
    assert "rss_growth_mb_per_h_after_window: not measured" in text
    assert figures["final_state"] == "stopping"  # the duration ended it, not a fault


@pytest.mark.parametrize(("extra", "message"), [
    (["--soak", "--sim"], "--soak runs alone"),
    (["--soak", "--soak-window", "0"], "--soak-window must be positive"),
])
def test_bench_soak_refuses_bad_options(extra, message, capsys) -> None:
    assert main(["bench", *extra]) == 2
    assert message in capsys.readouterr().err
