"""reproduce --robustness: the comparison on perturbed plants, reproducible from its seed."""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields

import numpy as np
import pytest

from ehs_rt.apps import cli, robustness
from ehs_rt.apps.comparison import run_comparison
from ehs_rt.apps.executor import portable, run_chunks

DRAWS = 8


@pytest.fixture(scope="module")
def study(config, tmp_path_factory) -> dict:
    """Two runs of the same seed (2 worker processes, then this process alone)."""
    first, second = tmp_path_factory.mktemp("r1"), tmp_path_factory.mktemp("r2")
    robustness.robustness(config, first, draws=DRAWS, seed=5, workers=2, progress=False)
    robustness.robustness(config, second, draws=DRAWS, seed=5, workers=1, progress=False,
                          figures=False)
    return {"first": first, "second": second,
            "doc": json.loads((first / "robustness.json").read_text())}


def test_same_seed_gives_the_same_json_in_parallel_and_serial(study):
    assert (study["first"] / "robustness.json").read_bytes() == (
        study["second"] / "robustness.json").read_bytes()


def test_different_seeds_differ(config):
    a = robustness.robustness(config, draws=3, seed=1, workers=1, progress=False)
    b = robustness.robustness(config, draws=3, seed=2, workers=1, progress=False)
    assert a["runs"] != b["runs"]
    assert a["summary"] != b["summary"]


def test_draws_are_within_30_percent(config, study):
    doc = study["doc"]
    assert len(doc["runs"]) == DRAWS and doc["spread"] == 0.3
    factors = np.array([list(run["factors"].values()) for run in doc["runs"]])
    assert factors.shape == (DRAWS, len(robustness.PERTURBED))
    assert factors.min() >= 0.7 and factors.max() <= 1.3
    assert len(np.unique(factors)) == factors.size  # independent draws
    nominal = config.plant
    plant = robustness.perturbed_plant(nominal, factors[0])
    for (_name, cyl, field), factor in zip(robustness.PERTURBED, factors[0], strict=True):
        before = getattr(nominal.coupling if cyl is None else nominal.cylinders[cyl], field)
        after = getattr(plant.coupling if cyl is None else plant.cylinders[cyl], field)
        assert after == pytest.approx(before * factor, rel=1e-15)
    touched = {(cyl, field) for _n, cyl, field in robustness.PERTURBED}
    for i, (a, b) in enumerate(zip(nominal.cylinders, plant.cylinders, strict=True)):
        for f in fields(a):
            if (i, f.name) not in touched:
                assert getattr(a, f.name) == getattr(b, f.name), f.name
    assert plant.initial == nominal.initial and plant.substeps == nominal.substeps


def test_zero_spread_equals_reproduce(config, tmp_path):
    doc = robustness.robustness(config, tmp_path / "r", draws=2, seed=0, spread=0.0,
                                workers=1, progress=False, figures=False)
    assert cli.main(["reproduce", "--no-figures", "--out", str(tmp_path / "p")]) == 0
    reproduced = json.loads((tmp_path / "p" / "results.json").read_text())
    saved = json.loads((tmp_path / "r" / "robustness.json").read_text())
    for run in saved["runs"]:
        assert set(run["factors"].values()) == {1.0}
        assert run["table"] == reproduced
    assert saved["nominal"] == reproduced
    assert doc["nominal"] == run_comparison(config)[0]
    for case, by_controller in doc["summary"].items():
        for controller, by_window in by_controller.items():
            for window, s in by_window.items():
                value = robustness.improvement(reproduced, case, controller, window)
                assert s["median_pct"] == s["p5_pct"] == s["p95_pct"] == value


def test_summary_and_report(study):
    doc = study["doc"]
    assert set(doc["summary"]) == {"sine", "square"}
    for by_controller in doc["summary"].values():
        assert set(by_controller) == {"pid_prop", "pid_rise"}
        for by_window in by_controller.values():
            assert set(by_window) == {"0-10", "10-30", "30-50"}
            for s in by_window.values():
                assert s["min_pct"] <= s["p5_pct"] <= s["median_pct"] <= s["p95_pct"]
                assert 0.0 <= s["beats_pid_share"] <= 1.0
    rise = [robustness.improvement(run["table"], "sine", "pid_rise", "30-50")
            for run in doc["runs"]]
    assert doc["summary"]["sine"]["pid_rise"]["30-50"]["beats_pid_share"] == np.mean(
        np.array(rise) > 0)
    assert 0.0 <= doc["claim_holds_share"] <= 1.0
    report = (study["first"] / "robustness.md").read_text()
    assert "| pid_rise | 30-50 s |" in report and robustness.FIGURE in report
    assert (study["first"] / robustness.FIGURE).stat().st_size > 0


def test_any_executor_runs_the_same_draws(config):
    cfg = portable(config)
    factors = robustness.draw_factors(4, seed=9, spread=0.3)
    chunks = [robustness.DrawChunk(cfg, ((i, tuple(factors[i])),)) for i in range(4)]
    with ThreadPoolExecutor(max_workers=2) as pool:
        threaded = run_chunks(robustness.run_draws, chunks, executor=pool)
    assert threaded == run_chunks(robustness.run_draws, chunks)


def test_command_line_options(config, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    parser.add_argument("--out")
    parser.add_argument("--no-figures", action="store_true")
    robustness.add_arguments(parser)
    args = parser.parse_args(["--robustness", "--draws", "2", "--seed", "4", "--workers", "1",
                              "--no-figures", "--out", str(tmp_path)])
    assert robustness.run_from_args(config, args) == 0
    doc = json.loads((tmp_path / "robustness.json").read_text())
    assert (doc["draws"], doc["seed"], doc["spread"]) == (2, 4, 0.3)
    assert "robustness: 2 plants" in capsys.readouterr().out


def test_reproduce_robustness_through_the_cli(tmp_path):
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert "--robustness" in sub.choices["reproduce"]._option_string_actions
    assert cli.main(["reproduce", "--robustness", "--draws", "2", "--seed", "4",
                     "--no-figures", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "robustness.json").read_text())
    assert doc["draws"] == 2 and doc["seed"] == 4


def test_sensitivity_is_a_rank_correlation():
    factors = np.array([[1.0, 0.8], [1.2, 0.8], [0.9, 0.8], [1.1, 0.8]])
    tables = [{"sine": {"pid": {"30-50": 1.0}, "pid_rise": {"30-50": 1.0 - f / 10}}}
              for f in factors[:, 0] ** 3]  # improvement monotone in the first factor
    s = robustness.sensitivity(factors, tables, names=["a", "b"])["sine"]["30-50"]
    assert s["a"] == pytest.approx(1.0)
    assert s["b"] == 0.0  # a constant factor explains nothing
