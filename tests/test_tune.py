"""ehs-rt tune: stability filter, Pareto front, the gains it writes replay through simulate."""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from ehs_rt.apps import cli, executor, tune
from ehs_rt.config import DEFAULT_CONFIG_DIR, load_config, load_gains, stability_problems
from ehs_rt.sim.offline import simulate

SAMPLES = 80
SEED = 3
SPAN = 1000.0  # wide enough that some samples break Λ > 0 and are rejected


def ehs_rt(argv: list[str]) -> int:
    """ehs_rt.apps.cli.main(argv), with `tune` added to its parser if cli.py does not have it."""
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    if "tune" not in sub.choices:
        tune.register(sub)
    with mock.patch.object(cli, "build_parser", return_value=parser):
        return cli.main(argv)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> dict:
    """One `ehs-rt tune` of the 50 s sine case with pid_rise on two worker processes."""
    out = tmp_path_factory.mktemp("tune")
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        status = ehs_rt(["tune", "--case", "sine", "--controller", "pid_rise", "--samples",
                         str(SAMPLES), "--seed", str(SEED), "--workers", "2", "--span", str(SPAN),
                         "--out", str(out)])
    assert status == 0, stderr.getvalue()
    doc = json.loads((out / "tune_sine_pid_rise.json").read_text())
    return {"out": out, "doc": doc, "stdout": stdout.getvalue(), "stderr": stderr.getvalue(),
            "yaml": out / "tuned_sine_pid_rise.yaml"}


def _simulate_metrics(tmp_path: Path, gains_file: Path, *extra: str) -> dict:
    metrics = tmp_path / f"{gains_file.stem}.json"
    assert cli.main(["simulate", "--case", "sine", "--controller", "pid_rise", "--gains",
                     str(gains_file), "--metrics-json", str(metrics), *extra]) == 0
    return json.loads(metrics.read_text())


def _reported(row: dict) -> dict:
    return {"sync_error_max_m": row["sync_error_max_m"],
            "tracking_error_max_m": row["tracking_error_max_m"]}


def test_writes_every_output(run):
    out = run["out"]
    for name in ("tuned_sine_pid_rise.yaml", "tune_sine_pid_rise.json",
                 "tune_sine_pid_rise.csv", "tune-pareto-sine-pid_rise.png"):
        assert (out / name).stat().st_size > 0, name
    lines = (out / "tune_sine_pid_rise.csv").read_text().splitlines()
    assert len(lines) == 1 + 1 + SAMPLES  # header, base set, samples
    assert "Pareto front" in run["stdout"] and "chosen:" in run["stdout"]
    assert f"--gains {run['yaml']}" in run["stdout"]


def test_chosen_gains_reproduce_their_errors_through_simulate(run, tmp_path):
    doc = run["doc"]
    assert doc["chosen"]["pareto"]
    assert _simulate_metrics(tmp_path, run["yaml"]) == _reported(doc["chosen"])


def test_chosen_gains_reproduce_through_the_installed_command(run, tmp_path):
    metrics = tmp_path / "m.json"
    subprocess.run([sys.executable, "-m", "ehs_rt.apps.cli", "simulate", "--case", "sine",
                    "--controller", "pid_rise", "--gains", str(run["yaml"]), "--metrics-json",
                    str(metrics)], check=True, capture_output=True)
    assert json.loads(metrics.read_text()) == _reported(run["doc"]["chosen"])


def test_every_pareto_point_reproduces_its_errors(run, tmp_path):
    doc = run["doc"]
    base = load_gains(DEFAULT_CONFIG_DIR / "gains" / "default.yaml")
    for row in doc["pareto"]:
        gains = tune.with_values(base, row["gains"], "p")
        path = tmp_path / f"front_{row['sample']}.yaml"
        tune.write_gains(path, gains)
        assert _simulate_metrics(tmp_path, path) == _reported(row)


def test_short_run_reproduces_with_its_duration(tmp_path):
    status = ehs_rt(["tune", "--samples", "6", "--duration", "12", "--windows", "0-10,10-30",
                     "--workers", "1", "--out", str(tmp_path), "--quiet", "--no-figures"])
    assert status == 0
    doc = json.loads((tmp_path / "tune_sine_pid_rise.json").read_text())
    replay = _simulate_metrics(tmp_path, tmp_path / "tuned_sine_pid_rise.yaml",
                               "--duration", "12")
    assert replay == _reported(doc["chosen"])


def test_kept_samples_meet_the_stability_conditions_and_rejected_do_not(run):
    doc = run["doc"]
    base = load_gains(DEFAULT_CONFIG_DIR / "gains" / "default.yaml")
    plant = load_config().plant
    kept = [r for r in doc["rows"] if r["stable"]]
    rejected = [r for r in doc["rows"] if not r["stable"]]
    assert kept and rejected
    assert doc["kept"] == len(kept) and doc["rejected"] == len(rejected)
    for row in doc["rows"]:
        fa = tune.with_values(base, row["gains"], "x").force_adjust
        positive_definite = bool(np.linalg.eigvalsh(tune.lambda_matrix(fa, plant)).min() > 0)
        assert row["stable"] == (stability_problems(fa, plant) == []) == positive_definite
        assert (row["sync_m"] is not None) == row["stable"]  # only kept ones are simulated
        assert bool(row["problems"]) != row["stable"]
    assert all("k1 g3 kr > 1/4" in " ".join(r["problems"]) for r in rejected)


def test_written_yaml_passes_check_config(run, tmp_path, capsys):
    loaded = load_gains(run["yaml"])
    assert loaded.force_adjust.enforce_stability_conditions
    assert stability_problems(loaded.force_adjust, load_config().plant) == []
    for key, value in run["doc"]["chosen"]["gains"].items():
        assert tune.gain_value(loaded, key) == value
    directory = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, directory)
    shutil.copy(run["yaml"], directory / "gains" / "tuned.yaml")
    capsys.readouterr()
    assert cli.main(["check-config", str(directory)]) == 0
    assert capsys.readouterr().out.strip() == "ok"


def test_pareto_front_is_non_dominated_and_covers_the_rest(run):
    doc = run["doc"]
    candidates = [r for r in doc["rows"] if r["stable"] and r["finite"]] + [doc["base"]]
    front = doc["pareto"]
    assert front and all(r["pareto"] for r in front)
    assert [r["sync_m"] for r in front] == sorted(r["sync_m"] for r in front)

    def dominates(a: dict, b: dict) -> bool:
        return (a["sync_m"] <= b["sync_m"] and a["track_m"] <= b["track_m"]
                and (a["sync_m"] < b["sync_m"] or a["track_m"] < b["track_m"]))

    for f in front:
        assert not any(dominates(c, f) for c in candidates)
    for c in candidates:
        if not c["pareto"]:
            assert any(dominates(f, c) or (f["sync_m"], f["track_m"]) == (
                c["sync_m"], c["track_m"]) for f in front)


def test_pareto_front_against_brute_force():
    rng = np.random.default_rng(0)
    points = np.round(rng.random((300, 2)), 2)  # ties included
    front = set(tune.pareto_front(points).tolist())
    for i, p in enumerate(points):
        dominated = np.any(np.all(points <= p, axis=1) & np.any(points < p, axis=1))
        first_of_equals = i == int(np.flatnonzero(np.all(points == p, axis=1))[0])
        assert (i in front) == (not dominated and first_of_equals)


def test_choice_rule(run):
    doc = run["doc"]
    limit = doc["base"]["track_m"] * (1 + doc["tracking_tolerance_pct"] / 100)
    eligible = [r for r in doc["rows"] + [doc["base"]]
                if r["stable"] and r["finite"] and r["track_m"] <= limit]
    assert doc["chosen"]["sync_m"] == min(r["sync_m"] for r in eligible)
    assert doc["chosen"]["track_m"] <= limit


def test_progress_bar_on_stderr(run):
    evaluated = run["doc"]["timing"]["evaluated"]
    assert "tune: [" in run["stderr"]
    assert f"{evaluated}/{evaluated} samples" in run["stderr"]


def test_parallel_results_equal_serial(config, run):
    serial = tune.tune(config, "sine", "pid_rise", samples=SAMPLES, seed=SEED, workers=1,
                       span=SPAN, progress=False)
    assert serial.rows == run["doc"]["rows"]
    assert serial.chosen == run["doc"]["chosen"]


def test_any_executor_runs_the_same_chunks(config):
    samples = [tune.Sample(i, tune.with_values(config.gains, {"kr": 0.1 * (i + 1)}, "t"))
               for i in range(6)]
    chunks = tune.chunked(samples, config, "square", "pid_rise", 5.0, workers=2)
    assert len(chunks) > 1
    serial = executor.run_chunks(tune.evaluate_chunk, chunks)
    with ThreadPoolExecutor(max_workers=2) as pool:
        threaded = executor.run_chunks(tune.evaluate_chunk, chunks, executor=pool)
    assert threaded == serial
    assert [index for index, _m, _f, _s in serial] == list(range(6))


def test_serial_baseline_is_measured_in_the_same_run(config):
    result = tune.tune(config, "sine", "pid", samples=8, seed=1, workers=2, duration_s=5.0,
                       windows=("0-10",), serial_baseline=True, progress=False)
    t = result.timing
    assert t["serial_identical"] is True
    assert t["serial_wall_s"] > 0 and t["speedup_vs_serial"] > 0
    assert result.meta["params"] == ["kp_v_m", "ki_v_m_s"]


def test_dask_executor_missing_says_how_to_install(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ValueError, match=r"pip install 'ehs-rt\[dask\]'"):
        executor.open_executor("dask://127.0.0.1:8786")
    status = ehs_rt(["tune", "--samples", "2", "--executor", "dask://127.0.0.1:8786",
                     "--out", str(tmp_path), "--quiet"])
    assert status == 2
    assert "pip install 'ehs-rt[dask]'" in capsys.readouterr().err


def test_executor_spec_must_be_dask():
    with pytest.raises(ValueError, match="dask://HOST:PORT"):
        executor.open_executor("tcp://127.0.0.1:8786")


def test_dask_executor_gives_the_serial_results(config):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=2,
                                  protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        address = cluster.scheduler_address.removeprefix("tcp://")
        remote = tune.tune(config, "square", "pid_rise", samples=10, seed=2, duration_s=5.0,
                           windows=("0-10",), executor=f"dask://{address}", progress=False)
    serial = tune.tune(config, "square", "pid_rise", samples=10, seed=2, duration_s=5.0,
                       windows=("0-10",), workers=1, progress=False)
    assert remote.rows == serial.rows


def test_bad_requests_are_errors(config):
    with pytest.raises(ValueError, match="kd_v_s_m is 0"):
        tune.tune(config, "sine", "pid", samples=2, params=["kd_v_s_m"], progress=False)
    with pytest.raises(ValueError, match="unknown window"):
        tune.tune(config, "sine", "pid", samples=2, windows=("5-7",), progress=False)
    with pytest.raises(ValueError, match="not covered"):
        tune.tune(config, "sine", "pid", samples=2, duration_s=5.0, progress=False)


def test_samples_are_log_uniform_latin_hypercube():
    f = tune.log_factors(50, 3, seed=7, span=10.0)
    assert f.shape == (50, 3) and f.min() >= 0.1 and f.max() <= 10.0
    strata = np.floor((np.log10(f) + 1) / 2 * 50).astype(int)
    for j in range(3):  # one sample in each of the 50 strata of every dimension
        assert sorted(strata[:, j]) == list(range(50))
    assert np.array_equal(f, tune.log_factors(50, 3, seed=7))
    assert not np.array_equal(f, tune.log_factors(50, 3, seed=8))


def test_a_bounded_share_is_drawn_uniformly_between_its_bounds(config):
    """cylinder2_share is a share, not a scale: a Latin hypercube stratum in [0.05, 0.95]
    each, recorded as a factor of the base's 0.5; the other columns are exactly
    log_factors'."""
    params = ("kr", "cylinder2_share")
    f = tune.draw_factors(params, config.gains, 40, seed=3)
    assert np.array_equal(f[:, 0], tune.log_factors(40, 2, seed=3)[:, 0])
    share = f[:, 1] * config.gains.force_adjust.cylinder2_share
    lo, hi = tune.BOUNDED["cylinder2_share"]
    assert share.min() >= lo and share.max() < hi
    strata = np.floor((share - lo) / (hi - lo) * 40).astype(int)
    assert sorted(strata) == list(range(40))


def test_tune_finds_a_share_toward_the_leaky_cylinder(config):
    """docs/paper-notes.md section 3: with ten times Table I's leakage on cylinder 2 the
    chosen share leans to cylinder 2, and the sync error falls below the equal split's."""
    leaky = replace(config, plant=replace(config.plant, cylinders=(
        config.plant.cylinders[0],
        replace(config.plant.cylinders[1], leakage_m5_n_s=4.0e-10))))
    result = tune.tune(leaky, "sine", "pid_rise", samples=8, params=["cylinder2_share"],
                       workers=1, progress=False)
    assert result.chosen["gains"]["cylinder2_share"] > 0.7
    assert result.chosen["sync_m"] < 0.2 * result.base["sync_m"]


def test_a_bounded_parameter_at_zero_is_refused(config):
    zero = replace(config, gains=replace(config.gains, force_adjust=replace(
        config.gains.force_adjust, cylinder2_share=0.0)))
    with pytest.raises(ValueError, match=r"cylinder2_share is 0 .* recorded as factors"):
        tune.tune(zero, "sine", "pid_rise", samples=2, params=["cylinder2_share"],
                  progress=False)


def test_a_sample_that_holds_its_valves_at_their_limits_is_no_candidate(config):
    """On a soft load a force loop too fast for the rate chatters between the valve limits at
    half the rate, the rods held still: the smallest synchronization error of the sweep, and
    within the tracking tolerance of a square wave (a rod left at 0 is 0.1 m off, the base
    set's error after each 0.2 m step is 0.2 m). tune chooses among the others."""
    soft = load_config(overrides=["plant.coupling.stiffness_n_m=5e3"])
    result = tune.tune(soft, "square", "pid_rise", samples=24, seed=0, duration_s=30.0,
                       windows=("10-30",), progress=False)
    chattering = [r for r in result.rows if r["finite"] and not tune.held(r, result.base)]
    assert chattering and result.meta["saturating"] == len(chattering)
    assert min(r["valve_saturated_fraction"] for r in chattering) > 0.5
    best_still = min(chattering, key=lambda r: r["sync_m"])
    assert best_still["sync_m"] < result.chosen["sync_m"]  # what the rule alone would take
    assert best_still["track_m"] <= result.base["track_m"] * 1.1
    assert result.chosen["valve_saturated_fraction"] <= 0.05
    assert result.chosen["sync_m"] < result.base["sync_m"]


def test_held_allows_the_base_sets_saturation_and_a_margin():
    base = {"stable": True, "finite": True, "valve_saturated_fraction": 0.47}
    row = dict(base)
    assert tune.held({**row, "valve_saturated_fraction": 0.52}, base)
    assert not tune.held({**row, "valve_saturated_fraction": 0.53}, base)
    assert not tune.held({**row, "finite": False}, base)
    assert not tune.held({**row, "stable": False}, base)


def test_a_share_on_auto_is_refused_as_a_base(config):
    auto = replace(config, gains=replace(config.gains, force_adjust=replace(
        config.gains.force_adjust, cylinder2_share="auto")))
    with pytest.raises(ValueError, match=r"cylinder2_share is auto .* the draws are numbers"):
        tune.tune(auto, "sine", "pid_rise", samples=2, params=["cylinder2_share"],
                  progress=False)


def _fake_result(base: tuple[float, float], rows: list[tuple[float, float]]) -> tune.TuneResult:
    def row(i: int, sync: float, track: float) -> dict:
        return {"sample": i, "stable": True, "finite": True, "sync_m": sync, "track_m": track,
                "valve_saturated_fraction": 0.0, "gains": {"kr": float(i)}}
    return tune.TuneResult(rows=[row(i, *r) for i, r in enumerate(rows)],
                           base=row(-1, *base), front=[], chosen={}, rule="", gains_file=None,
                           meta={}, timing={})


def test_choose_across_cases_takes_the_best_worst_case_within_the_tracking_limit():
    results = {
        # sample 0 is best on the sine but worse than the base on the square; sample 1 is good
        # on both; sample 2 is best on both but tracks 20 % worse on the square
        "sine": _fake_result((1.0, 10.0), [(0.2, 10.0), (0.5, 10.0), (0.1, 10.0)]),
        "square": _fake_result((2.0, 10.0), [(2.2, 10.0), (0.8, 10.5), (0.2, 12.0)]),
    }
    index, ratios, rule = tune.choose_across_cases(results, 10.0)
    assert index == 1
    assert ratios == {"sine": 0.5, "square": 0.4}
    assert "every case" in rule
    # nothing better than the base set: the base set
    worse = {"sine": _fake_result((1.0, 10.0), [(1.5, 10.0)]),
             "square": _fake_result((2.0, 10.0), [(1.0, 20.0)])}
    assert tune.choose_across_cases(worse, 10.0)[0] == -1


def test_a_guard_plant_keeps_out_a_sample_that_breaks_its_ceilings():
    results = {
        "sine": _fake_result((1.0, 10.0), [(0.2, 10.0), (0.5, 10.0), (0.6, 10.0)]),
        "square": _fake_result((2.0, 10.0), [(0.4, 10.0), (0.8, 10.0), (0.9, 10.0)]),
    }
    assert tune.choose_across_cases(results, 10.0)[0] == 0
    # on the guard plant sample 0 rings up (sync above the ceiling) and sample 1 tracks
    # beyond its ceiling: sample 2 is chosen
    soft = _fake_result((3.0, 10.0), [(9.0, 10.0), (2.0, 12.0), (2.5, 10.5)])
    index, ratios, rule = tune.choose_across_cases(results, 10.0,
                                                   guards={"soft": (soft, 5.0, 11.0)})
    assert index == 2
    assert ratios == {"sine": 0.6, "square": 0.45}
    assert "on soft a max |y1-y2| at most 5 m and a max |r-y| at most 11 m" in rule
    # a guard no sample meets: the base set
    none = _fake_result((3.0, 10.0), [(9.0, 10.0)] * 3)
    assert tune.choose_across_cases(results, 10.0, guards={"soft": (none, 5.0, 11.0)})[0] == -1


def test_run_scores_is_one_run_of_the_configs_own_gains():
    config = load_config()
    sync_m, track_m = tune.run_scores(config, "sine", "pid", windows=("10-30", "30-50"))
    metrics = simulate(config, "sine", "pid").metrics(config.runtime.windows_s)
    assert sync_m == max(metrics["sync_error_max_m"][w] for w in ("10-30", "30-50"))
    assert track_m == max(metrics["tracking_error_max_m"][w] for w in ("10-30", "30-50"))


def test_the_default_gains_are_what_their_procedure_chooses():
    """config/gains/default.yaml is written by tools/tune_defaults.py (docs/tuning.md, "The
    default gains"); --check reruns the whole procedure (2 laws x 4 plants x 1000 samples)
    and fails on any difference."""
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, str(root / "tools" / "tune_defaults.py"), "--check",
                           "--quiet"], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "default.yaml is what the procedure chooses" in done.stdout


def test_the_defaults_check_allows_a_last_bit_and_nothing_more():
    """tune_defaults --check compares numbers to 1e-12 (a power's last bit may differ between
    builds and CPUs) and everything else exactly."""
    root = Path(__file__).resolve().parents[1]
    # A tool script, not a package: loaded from its path.
    spec = importlib.util.spec_from_file_location("tune_defaults",
                                                  root / "tools" / "tune_defaults.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    gains = load_gains(DEFAULT_CONFIG_DIR / "gains" / "default.yaml")
    fa = gains.force_adjust

    def with_fa(**kw):
        return replace(gains, force_adjust=replace(fa, **kw))

    assert tool.gain_differences(gains, gains) == []
    ulp = np.spacing(fa.robust_gain_v_s)
    assert tool.gain_differences(gains, with_fa(robust_gain_v_s=fa.robust_gain_v_s - 2 * ulp)) == []
    moved = tool.gain_differences(gains, with_fa(robust_gain_v_s=fa.robust_gain_v_s * (1 + 1e-9)))
    assert len(moved) == 1 and moved[0].startswith("force_adjust.robust_gain_v_s:")
    assert tool.gain_differences(gains, with_fa(observer_filter="lowpass2")) == [
        f"force_adjust.observer_filter: {fa.observer_filter!r} in the file, 'lowpass2' chosen"]
