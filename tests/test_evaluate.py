"""ehs-rt evaluate: the scenario suite, its results.json, the goals, and the shipped suite."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from ehs_rt.apps import cli, evaluate
from ehs_rt.apps.comparison import CONTROLLER_ORDER
from ehs_rt.config import ConfigError, load_config, parse_override
from ehs_rt.config.loader import DEFAULT_CONFIG_DIR
from ehs_rt.config.suite import CLASSES, SENSORS, load_suite, override_text
from ehs_rt.record import N_TEL, TEL, RunRecord
from ehs_rt.sim import sensors as sim_sensors
from ehs_rt.sim.offline import simulate

SHIPPED = DEFAULT_CONFIG_DIR / "scenarios.yaml"
ENTRY_KEYS = {"sync_error_max_m", "tracking_error_max_m", "valve_saturated_fraction", "diverged"}


def write_suite(path: Path, scenarios: list[dict], **top: object) -> Path:
    path.write_text(yaml.safe_dump({"scenarios": scenarios, **top}, sort_keys=False))
    return path


# --- results.json --------------------------------------------------------------------------

TWO = [
    {"name": "fast_load", "class": "load", "case": "sine", "duration_s": 12,
     "set": {"plant.cylinder1.disturbance_constant_n": 100, "runtime.rate_hz": 400}},
    {"name": "square_soft", "class": "coupling", "case": "square", "duration_s": 12,
     "sensors": "frame_map",
     "set": {"plant.coupling.stiffness_n_m": 5.0e3, "hardware.sim_node.position_noise_m": 2e-6}},
]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory) -> dict:
    """The two-scenario suite through the command (2 workers), with --set runtime.rate_hz=100
    that the first scenario's own set overrides."""
    tmp = tmp_path_factory.mktemp("evaluate")
    suite = write_suite(tmp / "two.yaml", TWO)
    out = tmp / "out"
    status = cli.main(["evaluate", "--suite", str(suite), "--out", str(out), "--workers", "2",
                       "--set", "runtime.rate_hz=100", "--quiet"])
    return {"status": status, "out": out, "suite": suite,
            "doc": json.loads((out / "results.json").read_text())}


def test_results_json_has_exactly_the_schema(two_runs):
    assert two_runs["status"] == 0
    doc = two_runs["doc"]
    assert set(doc) == {"scenarios"}
    assert list(doc["scenarios"]) == ["fast_load", "square_soft"]
    for by_controller in doc["scenarios"].values():
        assert list(by_controller) == list(CONTROLLER_ORDER)
        for entry in by_controller.values():
            assert set(entry) == ENTRY_KEYS
            # 12 s: the 0-10 window and the part of 10-30 the run reaches.
            for metric in ("sync_error_max_m", "tracking_error_max_m"):
                assert list(entry[metric]) == ["0-10", "10-30"]
                assert all(isinstance(v, float) and v > 0 for v in entry[metric].values())
            assert isinstance(entry["valve_saturated_fraction"], float)
            assert 0.0 <= entry["valve_saturated_fraction"] <= 1.0
            assert entry["diverged"] is False


def test_each_scenario_runs_on_its_overrides_after_the_commands(two_runs):
    """The numbers are simulate()'s on load_config(overrides=[--set..., set...]) with the
    scenario's sensors: the scenario's rate_hz (400) wins over the command's (100), the other
    scenario keeps 100 (and its seeded noise repeats in every worker)."""
    doc = two_runs["doc"]
    for scenario in TWO:
        own = [override_text(k, v) for k, v in scenario["set"].items()]
        config = load_config(overrides=["runtime.rate_hz=100", *own])
        for controller in CONTROLLER_ORDER:
            record = simulate(config, scenario["case"], controller, duration_s=12.0,
                              sensors=scenario.get("sensors", "ideal"))
            expected = evaluate.run_summary(record, config)
            assert doc["scenarios"][scenario["name"]][controller] == expected
    assert load_config(overrides=["runtime.rate_hz=100", "runtime.rate_hz=400"]
                       ).runtime.rate_hz == 400.0


def test_parallel_and_serial_give_the_same_results(two_runs):
    scenarios = load_suite(two_runs["suite"], overrides=["runtime.rate_hz=100"])
    assert evaluate.run_suite(scenarios, workers=1, progress=False) == two_runs["doc"]


def test_dask_executor_gives_the_same_results(two_runs):
    distributed = pytest.importorskip("distributed")
    scenarios = load_suite(two_runs["suite"], overrides=["runtime.rate_hz=100"])
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=2,
                                  protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        address = cluster.scheduler_address.removeprefix("tcp://")
        remote = evaluate.run_suite(scenarios, executor=f"dask://{address}", progress=False)
    assert remote == two_runs["doc"]


def test_report_and_figure_are_written(two_runs):
    report = (two_runs["out"] / "report.md").read_text()
    assert "fast_load" in report and "square_soft" in report
    assert "--set runtime.rate_hz=100" in report
    assert "soft, see tuning" in report  # 5e3 N/m
    assert "**Summary: goal 1" in report
    assert f"![{evaluate.FIGURE}]({evaluate.FIGURE})" in report
    assert (two_runs["out"] / evaluate.FIGURE).stat().st_size > 10_000


def test_progress_line_on_stderr(tmp_path, capsys):
    suite = write_suite(tmp_path / "one.yaml", [dict(TWO[1], duration_s=1)])
    assert cli.main(["evaluate", "--suite", str(suite), "--out", str(tmp_path / "o"),
                     "--workers", "1", "--no-figures"]) == 0
    captured = capsys.readouterr()
    assert "evaluate: [" in captured.err and "3/3 runs" in captured.err
    assert "no goal window" in (tmp_path / "o" / "report.md").read_text()


def test_scenarios_option_runs_a_subset(tmp_path):
    suite = write_suite(tmp_path / "two.yaml", [dict(s, duration_s=1) for s in TWO])
    out = tmp_path / "o"
    assert cli.main(["evaluate", "--suite", str(suite), "--out", str(out), "--workers", "1",
                     "--scenarios", "square_soft", "--quiet", "--no-figures"]) == 0
    assert list(json.loads((out / "results.json").read_text())["scenarios"]) == ["square_soft"]
    assert cli.main(["evaluate", "--suite", str(suite), "--out", str(out),
                     "--scenarios", "nope", "--quiet"]) == 2


# --- bad suites ----------------------------------------------------------------------------

def test_bad_suite_gets_the_loaders_messages_and_exit_code(tmp_path, capsys):
    suite = write_suite(tmp_path / "bad.yaml", [
        {"name": "a", "case": "sine", "colour": "red"},
        {"name": "b", "case": "triangle"},
        {"name": "c", "case": "sine", "set": {"plant.cylinder1.foo": 1}},
        {"name": "a", "case": "square"},
        {"case": "sine", "sensors": "perfect", "duration_s": 0},
    ])
    assert cli.main(["evaluate", "--suite", str(suite), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.splitlines()
    expected = [
        f"{suite}: scenarios[0].colour: unknown key (known: case, class, duration_s, name, "
        "sensors, set)",
        f"{suite}: scenarios[1].case: expected a case of cases.yaml (known: sine, square, ",
        f"{suite}: scenarios[2].set: {DEFAULT_CONFIG_DIR / 'plant.yaml'} (--set "
        "cylinder1.foo=1): cylinder1.foo: unknown key (known: area_cap_m2, ",
        f"{suite}: scenarios[3].name: expected a name no other scenario has, got 'a' (also "
        "scenarios[0])",
        f"{suite}: scenarios[4].name: missing",
        f"{suite}: scenarios[4].duration_s: expected a number > 0, got 0",
        f"{suite}: scenarios[4].sensors: expected one of ideal, frame_map, got 'perfect'",
    ]
    assert len(err) == len(expected)
    for line, start in zip(err, expected, strict=True):
        assert line.startswith(start), (line, start)
    assert "got 'triangle'" in err[1]
    assert not (tmp_path / "o" / "results.json").exists()


@pytest.mark.parametrize(("text", "expected"), [
    ("- {name: a, case: sine}\n", "<top>: expected a mapping of keys, got [{'name': 'a'"),
    ("scenarios: []\n", "scenarios: expected a list of scenarios (name, case, ...), got []"),
    ("scenarios: [{name: a, case: sine}]\nsuite: x\n", "suite: unknown key (known: scenarios)"),
    ("scenarios: [{name: a, case: sine, set: [1]}]\n",
     "scenarios[0].set: expected a mapping of keys, got [1]"),
    ("scenarios: [{name: a, case: sine, set: {nofile.x: 1}}]\n",
     "scenarios[0].set: --set nofile.x=1: unknown file 'nofile' (known: plant, gains, cases"),
    ("scenarios: [{name: a, case: sine, class: misc}]\n",
     "scenarios[0].class: expected one of nominal, load, wear, coupling, rate, noise, "
     "trajectory, got 'misc'"),
    ("scenarios: [{name: a, case: sine, set: {plant.substeps: 0}}]\n",
     "(--set substeps=0): substeps: expected an integer from 1 to 10000 or auto, got 0"),
])
def test_bad_suite_messages(tmp_path, text, expected):
    suite = tmp_path / "s.yaml"
    suite.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_suite(suite)
    assert any(expected in line for line in exc.value.problems), exc.value.problems
    assert all(line.startswith(f"{suite}: ") for line in exc.value.problems)


def test_a_plant_too_stiff_for_its_substeps_is_a_config_error_before_anything_runs(tmp_path,
                                                                                 capsys):
    suite = write_suite(tmp_path / "stiff.yaml", [
        TWO[0], {"name": "rigid", "case": "sine",
                 "set": {"plant.coupling.stiffness_n_m": 1.0e7, "plant.substeps": 1}}])
    assert cli.main(["evaluate", "--suite", str(suite), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1
    assert err[0].startswith(f"{suite}: scenarios[1]: {DEFAULT_CONFIG_DIR / 'plant.yaml'}: "
                             "substeps: 1 RK4 step per 5 ms period is unstable")
    assert not (tmp_path / "o").exists()


def test_a_bad_command_line_set_is_reported_once_not_per_scenario(tmp_path, capsys):
    suite = write_suite(tmp_path / "two.yaml", TWO)
    assert cli.main(["evaluate", "--suite", str(suite), "--set", "plant.bogus=1"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "(--set bogus=1): bogus: unknown key" in err[0]


@pytest.mark.parametrize("value", [100, -3.5, 1.0e-5, 1.5e-11, 2.0e8, True, "auto", "1e3",
                                   "hydraulic", [0, 1], None, math.inf])
def test_override_text_reads_back_the_value(value):
    assert parse_override(override_text("plant.x", value)).value == value


# --- run summary ---------------------------------------------------------------------------

def _record(config, y1, y2, u1=0.0, u2=0.0) -> RunRecord:
    n = len(y1)
    tel = np.zeros((n, N_TEL))
    tel[:, TEL["time_s"]] = np.arange(n) * config.period_s
    tel[:, TEL["position1_m"]] = y1
    tel[:, TEL["position2_m"]] = y2
    tel[:, TEL["internal_force_n"]] = config.plant.coupling.stiffness_n_m * (y1 - y2)
    tel[:, TEL["command1_v"]] = u1
    tel[:, TEL["command2_v"]] = u2
    return RunRecord("sine", "pid", "default", config.period_s, tel)


def test_diverged(config):
    n = 100
    calm = np.zeros(n)
    assert not evaluate.diverged(_record(config, calm, calm + 1e-3), config)
    broken = calm.copy()
    broken[50] = np.nan
    assert evaluate.diverged(_record(config, broken, calm), config)
    stop = calm.copy()
    stop[-1] = config.plant.cylinders[1].stroke_max_m
    assert evaluate.diverged(_record(config, calm, stop), config)
    # 7 MPa on 2 cm^2: 1.4 kN, 14 mm on the 1e5 N/m coupling.
    assert evaluate.largest_force_n(config) == pytest.approx(1400.0)
    bound = 1400.0 / config.plant.coupling.stiffness_n_m
    assert not evaluate.diverged(_record(config, calm, calm + 0.99 * bound), config)
    assert evaluate.diverged(_record(config, calm, calm - 1.01 * bound), config)


def test_valve_saturated_fraction_uses_the_smaller_limit(config):
    limit = min(config.gains.pid.output_limit_v, config.plant.cylinders[0].valve_limit_v)
    u1 = np.zeros(10)
    u1[:3] = limit
    u2 = np.zeros(10)
    u2[2:4] = -limit
    entry = evaluate.run_summary(_record(config, np.zeros(10), np.zeros(10), u1, u2), config)
    assert entry["valve_saturated_fraction"] == 0.4


# --- the goals -----------------------------------------------------------------------------

def _run(sync_um: tuple[float, float], track_mm: tuple[float, float] = (10.0, 10.0),
         saturated: float = 0.0, diverged: bool = False) -> dict:
    windows = ("0-10", *evaluate.GOAL_WINDOWS)
    return {"sync_error_max_m": dict(zip(windows, (1e-3, *(s * 1e-6 for s in sync_um)),
                                         strict=True)),
            "tracking_error_max_m": dict(zip(windows, (1e-2, *(t * 1e-3 for t in track_mm)),
                                             strict=True)),
            "valve_saturated_fraction": saturated, "diverged": diverged}


def _scenario(rise: dict, pid: tuple = (1000.0, 1000.0), prop: tuple = (950.0, 950.0)) -> dict:
    return {"pid": _run(pid), "pid_prop": _run(prop), "pid_rise": rise}


GOOD = _run((700.0, 700.0))  # 30 % below pid, 26 % below pid_prop


def test_goals_hold():
    v = evaluate.goal_verdict(_scenario(GOOD), 1e5)
    assert (v.regime, v.goal1, v.goal2, v.failures) == ("stiff", True, True, ())
    assert v.vs_pid == pytest.approx({"10-30": 0.3, "30-50": 0.3})
    assert v.vs_prop["10-30"] == pytest.approx(1 - 700 / 950)


@pytest.mark.parametrize(("rise", "failure"), [
    (_run((700.0, 820.0)), "goal 1: less than 20 % below pid in 30-50 s"),
    (_run((700.0, 700.0)), "goal 1: less than 10 % below pid_prop in 10-30, 30-50 s"),
    (_run((700.0, 700.0), diverged=True), "goal 1: pid_rise diverged"),
    (_run((700.0, 700.0), saturated=0.05), "goal 1: valve saturated in 5.0 % of the cycles"),
    (_run((700.0, 700.0), track_mm=(11.5, 10.0)),
     "goal 1: tracking error more than 10 % above pid's in 10-30 s"),
])
def test_each_part_of_goal_1_fails_alone(rise, failure):
    prop = (750.0, 750.0) if "pid_prop" in failure else (950.0, 950.0)
    v = evaluate.goal_verdict(_scenario(rise, prop=prop), 3e4)
    assert v.goal1 is False
    goal1 = [f for f in v.failures if f.startswith("goal 1")]
    assert len(goal1) == 1 and goal1[0].startswith(failure), v.failures
    assert len(v.failures) == 1 + ("diverged" in failure)  # divergence also breaks goal 2
    assert v.goal2 is ("diverged" not in failure)


def test_goal_2_fails_in_any_class_and_soft_is_not_judged_by_goal_1():
    above = _run((700.0, 1001.0))
    soft = evaluate.goal_verdict(_scenario(above), 5e3)
    assert (soft.regime, soft.goal1, soft.goal2) == ("soft", None, False)
    assert soft.failures == ("goal 2: above pid in 30-50 s",)
    between = evaluate.goal_verdict(_scenario(GOOD), 2e4)
    assert (between.regime, between.goal1, between.goal2) == ("between", None, True)
    assert evaluate.goal_verdict(_scenario(GOOD), 1e4).regime == "soft"
    assert evaluate.goal_verdict(_scenario(GOOD), 3e4).regime == "stiff"


def test_windows_where_pid_is_below_10_um_are_exempt_from_the_ratios():
    # In 10-30 s pid is at 5 µm and pid_rise above it: exempt, not a failure.
    v = evaluate.goal_verdict(_scenario(_run((8.0, 700.0)), pid=(5.0, 1000.0)), 1e7)
    assert v.exempt == ("10-30",)
    assert (v.goal1, v.goal2, v.failures) == (True, True, ())
    every = evaluate.goal_verdict(_scenario(_run((8.0, 9.0)), pid=(5.0, 6.0),
                                            prop=(5.0, 6.0)), 1e7)
    assert every.exempt == evaluate.GOAL_WINDOWS
    assert (every.goal1, every.goal2) == (True, None)  # saturation etc. are still judged


def test_a_window_without_a_finite_error_counts_as_unbounded():
    rise = _run((700.0, 700.0), diverged=True)
    rise["sync_error_max_m"]["30-50"] = None
    v = evaluate.goal_verdict(_scenario(rise), 1e5)
    assert v.goal1 is False and v.goal2 is False
    assert "goal 2: above pid in 30-50 s" in v.failures
    assert "goal 2: pid_rise diverged, pid did not" in v.failures


def test_a_run_shorter_than_the_goal_windows_has_no_verdict():
    short = {c: {**_run((1.0, 1.0)), "sync_error_max_m": {"0-10": 1e-3}}
             for c in CONTROLLER_ORDER}
    v = evaluate.goal_verdict(short, 1e5)
    assert (v.windows, v.goal1, v.goal2) == ((), None, None)


# --- the shipped suite ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def shipped() -> dict:
    scenarios = load_suite(SHIPPED)
    return {"scenarios": scenarios, "raw": yaml.safe_load(SHIPPED.read_text())["scenarios"]}


def _by_class(shipped: dict, label: str) -> list:
    return [s for s in shipped["scenarios"] if s.label == label]


def test_shipped_suite_loads_with_every_class_and_a_size_that_runs_quickly(shipped):
    scenarios = shipped["scenarios"]
    assert 25 <= len(scenarios) <= 40
    assert {s.label for s in scenarios} == set(CLASSES)
    assert all(s.sensors in SENSORS for s in scenarios)


def test_shipped_suite_has_the_papers_cases(shipped):
    nominal = _by_class(shipped, "nominal")
    assert {(s.case, s.overrides) for s in nominal} >= {("sine", ()), ("square", ())}


def test_shipped_suite_covers_unequal_loads(shipped, config):
    nominal = config.plant.cylinders
    kinds = {"disturbance_constant_n": "constant", "disturbance_amplitude_n": "sinusoidal",
             "disturbance_velocity_n_s_m": "velocity", "disturbance_position_n_m": "position"}
    seen = set()
    magnitudes = []
    for s in _by_class(shipped, "load"):
        for i, cyl in enumerate(s.config.plant.cylinders):
            for field, kind in kinds.items():
                value = getattr(cyl, field)
                if value != getattr(nominal[i], field):
                    seen.add((kind, i, math.copysign(1, value)))
                    magnitudes.append(abs(value))
    assert {k for k, _i, _s in seen} == set(kinds.values())
    assert {(i, sign) for _k, i, sign in seen} == {(0, 1), (0, -1), (1, 1), (1, -1)}
    assert min(magnitudes) < 100 and max(magnitudes) >= 200  # tens to hundreds of newtons


def test_shipped_suite_covers_wear_beyond_table_1(shipped, config):
    nominal = config.plant.cylinders
    changed = {}
    for s in _by_class(shipped, "wear"):
        for i, cyl in enumerate(s.config.plant.cylinders):
            for field in ("coulomb_friction_n", "leakage_m5_n_s", "bulk_modulus_pa"):
                ratio = getattr(cyl, field) / getattr(nominal[i], field)
                if ratio != 1.0:
                    changed[field] = max(changed.get(field, 1.0), max(ratio, 1 / ratio))
    # Table I's mismatch between the two cylinders: C_l x4.4, beta_e x1.33; beyond it.
    assert changed["leakage_m5_n_s"] > 4.5
    assert changed["bulk_modulus_pa"] > 1.34
    assert changed["coulomb_friction_n"] >= 2


def test_shipped_suite_covers_couplings_from_hydraulic_to_rigid(shipped):
    stiffness = [s.config.plant.coupling.stiffness_n_m for s in shipped["scenarios"]]
    assert min(stiffness) <= 5e3 and max(stiffness) >= 1e7
    coupling = sorted(s.config.plant.coupling.stiffness_n_m
                      for s in _by_class(shipped, "coupling"))
    assert any(v <= evaluate.SOFT_UP_TO_N_M for v in coupling)
    assert any(evaluate.STIFF_FROM_N_M <= v < 1e6 for v in coupling)


def test_shipped_suite_covers_rates_from_100_hz_to_1_khz(shipped):
    rates = {s.config.runtime.rate_hz for s in shipped["scenarios"]}
    assert {100.0, 1000.0} <= rates
    assert len(rates) >= 3


def test_the_holdout_suite_shares_no_scenario_with_the_shipped_one(shipped):
    """config/scenarios-holdout.yaml (docs/evaluate.md, "The holdout suite"): the classes of
    the shipped suite but the paper's nominal cases, with none of its (case, sensors,
    overrides) and none of its names."""
    holdout = load_suite(DEFAULT_CONFIG_DIR / "scenarios-holdout.yaml")

    def key(s):
        return s.case, s.sensors, tuple(sorted(s.overrides))

    assert not {key(s) for s in holdout} & {key(s) for s in shipped["scenarios"]}
    assert not {s.name for s in holdout} & {s.name for s in shipped["scenarios"]}
    assert {s.label for s in holdout} == set(CLASSES) - {"nominal"}
    assert all(s.overrides for s in holdout)


def test_suite_sensors_are_the_offline_simulations():
    assert SENSORS == sim_sensors.SENSORS  # the config layer cannot import ehs_rt.sim


def test_shipped_suite_covers_sensor_noise_and_the_frame_maps_quantization(shipped):
    noise = _by_class(shipped, "noise")
    assert any(s.sensors == "frame_map" for s in noise)
    sim = [s.config.hardware.sim_node for s in noise if s.sensors == "frame_map"]
    assert any(n.position_noise_m == 0 and n.pressure_noise_pa == 0 for n in sim)  # quantization
    assert any(n.position_noise_m > 0 for n in sim)
    assert any(n.pressure_noise_pa > 0 for n in sim)


def test_shipped_suite_covers_other_trajectories(shipped):
    trajectories = [s.config.cases[s.case].trajectory for s in _by_class(shipped, "trajectory")]
    paper_sine = load_config().cases["sine"].trajectory
    assert any(t.kind == "sine" and t.frequency_hz < paper_sine.frequency_hz
               for t in trajectories)
    assert any(t.kind == "square" and t.rate_limit_m_s > 0 for t in trajectories)
    assert any(t.kind == "trapezoid" for t in trajectories)
