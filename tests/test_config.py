"""The config loader: typed, immutable objects from YAML, and a precise message for each bad value.

Every test copies the real config directory into ``tmp_path``, breaks one thing and checks that
``load_config`` raises a ConfigError whose problems name the file, the exact key path and what
was expected (``FILE: key.path: expected ..., got ...``).
"""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from ehs_rt.config import (
    DEFAULT_CONFIG_DIR,
    ConfigError,
    check_directory,
    load_config,
    load_gains,
    stability_problems,
)
from ehs_rt.config.loader import error_rate_gain_n_v_s, force_rate_gain_n_v_s, read_yaml
from ehs_rt.config.schema import CylinderParams, ForceAdjustGains, check_value
from ehs_rt.plant.model import derivatives
from ehs_rt.plant.params import initial_state, plant_vector

PLANT = "plant.yaml"
GAINS = "gains/default.yaml"
PAPER = "gains/paper.yaml"
CASES = "cases.yaml"
RUNTIME = "runtime.yaml"

# --- helpers ------------------------------------------------------------------------------


@pytest.fixture
def cfg(tmp_path: Path) -> Path:
    """A private copy of the real config directory."""
    target = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, target)
    return target


def mutate(directory: Path, name: str, change: Callable[[Any], Any]) -> Path:
    """Load ``name`` (the project's loader: 7.0e6 is a float), change it, dump it back.

    ``change`` edits the document in place or returns a replacement document."""
    file = directory / name
    data = read_yaml(file)
    replaced = change(data)
    if replaced is not None:
        data = replaced
    file.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return file


def setter(path: str, value: Any) -> Callable[[Any], None]:
    """A change that sets the dotted ``path`` (created if absent) to ``value``."""
    *parents, last = path.split(".")

    def change(data: Any) -> None:
        node = data
        for key in parents:
            node = node[key]
        node[last] = value

    return change


def deleter(path: str) -> Callable[[Any], None]:
    *parents, last = path.split(".")

    def change(data: Any) -> None:
        node = data
        for key in parents:
            node = node[key]
        del node[last]

    return change


def problems_of(directory: Path, gains: Path | None = None) -> list[str]:
    """The problems of loading ``directory``; fails the test if it loads."""
    with pytest.raises(ConfigError) as info:
        load_config(directory, gains)
    problems = info.value.problems
    assert problems, "a ConfigError must carry at least one problem"
    assert str(info.value) == "\n".join(problems)
    return problems


def find(problems: list[str], file: Path, key: str, *fragments: str) -> str:
    """The one problem about ``key`` of ``file`` that contains every fragment."""
    prefix = f"{file}: {key}: "
    hits = [p for p in problems if p.startswith(prefix) and all(f in p for f in fragments)]
    assert hits, (f"no problem starting with {prefix!r} containing {fragments!r} in:\n"
                  + "\n".join(problems))
    return hits[0]


def keys_of(problems: list[str], file: Path) -> list[str]:
    """The key paths of the problems of ``file``."""
    prefix = f"{file}: "
    return [p[len(prefix):].split(": ", 1)[0] for p in problems if p.startswith(prefix)]


# --- the default configuration: paper Table I and Section V ---------------------------------


def test_default_config_loads_with_table_i_values() -> None:
    config = load_config()
    assert Path(config.directory) == DEFAULT_CONFIG_DIR
    c1, c2 = config.plant.cylinders
    for cyl in (c1, c2):
        assert isinstance(cyl, CylinderParams)
        assert cyl.mass_kg == 40.0
        assert cyl.area_cap_m2 == pytest.approx(2e-4, rel=1e-12)
        assert cyl.area_rod_m2 == pytest.approx(2e-4, rel=1e-12)
        assert cyl.volume_cap_m3 == pytest.approx(1e-3, rel=1e-12)
        assert cyl.volume_rod_m3 == pytest.approx(1e-3, rel=1e-12)
        assert cyl.coulomb_friction_n == 10.0
        assert cyl.supply_pressure_pa == 7e6
        assert cyl.return_pressure_pa == 0.0
        assert cyl.valve_gain == pytest.approx(4e-8 / math.sqrt(2), rel=1e-12)
        # every number is a float, even when the YAML could have held an int
        for f in dataclasses.fields(cyl):
            assert type(getattr(cyl, f.name)) is float, f.name
    assert (c1.viscous_damping_n_s_m, c2.viscous_damping_n_s_m) == (80.0, 140.0)
    assert (c1.bulk_modulus_pa, c2.bulk_modulus_pa) == (2e8, 1.5e8)
    assert c1.leakage_m5_n_s == pytest.approx(9e-12, rel=1e-12)
    assert c2.leakage_m5_n_s == pytest.approx(40e-12, rel=1e-12)
    initial = config.plant.initial
    assert c1.return_pressure_pa <= initial.pressure_cap_pa <= c1.supply_pressure_pa
    assert c1.stroke_min_m <= initial.position_m <= c1.stroke_max_m
    assert config.plant.substeps == "auto"
    assert config.runtime.rate_hz == 200.0
    assert config.period_s == pytest.approx(0.005)
    assert config.runtime.windows_s == ((0.0, 10.0), (10.0, 30.0), (30.0, 50.0))
    assert set(config.cases) == {"sine", "square", "slow_sine", "square_ramped", "trapezoid"}
    assert config.cases["sine"].trajectory.kind == "sine"
    assert config.cases["sine"].trajectory.frequency_hz == pytest.approx(1 / (2 * math.pi))
    assert config.cases["square"].trajectory.period_s > 0
    assert all(case.duration_s == 50.0 for case in config.cases.values())


def test_default_gains_have_the_papers_pid() -> None:
    gains = load_config().gains
    assert gains.name == "default"
    assert (gains.pid.kp_v_m, gains.pid.ki_v_m_s, gains.pid.kd_v_s_m) == (10.0, 120.0, 0.0)
    fa = gains.force_adjust
    assert fa.enforce_stability_conditions is True
    assert fa.source == "blended"
    assert stability_problems(fa, load_config().plant) == []


def test_paper_gains_have_section_v_values_and_break_theorem_1() -> None:
    gains = load_gains(DEFAULT_CONFIG_DIR / PAPER)
    assert gains.name == "paper"
    assert (gains.pid.kp_v_m, gains.pid.ki_v_m_s, gains.pid.kd_v_s_m) == (10.0, 120.0, 0.0)
    fa = gains.force_adjust
    assert fa.kr == pytest.approx(3e-5, rel=1e-12)
    assert fa.k1_1_s == pytest.approx(1e-3, rel=1e-12)
    assert fa.robust_gain_v_s == 0.05
    # loading works only because the check is switched off: with the hydraulic e_f,
    # g3 = 7408 N/(V s) and k1 g3 kr = 2.2e-4 < 1/4
    assert fa.enforce_stability_conditions is False
    broken = stability_problems(fa, load_config().plant)
    assert [key for key, _ in broken] == ["kr"]
    assert "k1 g3 kr > 1/4" in broken[0][1] and "g3 = 7408 N/(V s)" in broken[0][1]
    config = load_config(DEFAULT_CONFIG_DIR, DEFAULT_CONFIG_DIR / PAPER)
    assert config.gains.name == "paper"


def test_check_directory_of_the_default_config_is_clean() -> None:
    assert check_directory() == []
    assert check_directory(DEFAULT_CONFIG_DIR) == []


# --- YAML reading ------------------------------------------------------------------------


def test_scientific_notation_without_exponent_sign_is_a_float(cfg: Path) -> None:
    assert "supply_pressure_pa: 7.0e6" in (cfg / PLANT).read_text()
    doc = cfg / "numbers.yaml"
    doc.write_text("a: 7.0e6\nb: 7e6\nc: 2.0E8\nd: -1.5e3\ne: 40.0e-12\nf: +3e+2\n")
    data = read_yaml(doc)
    assert data == {"a": 7e6, "b": 7e6, "c": 2e8, "d": -1.5e3, "e": 40e-12, "f": 300.0}
    assert all(type(v) is float for v in data.values())
    # and it is what the loaded plant gets
    text = (cfg / PLANT).read_text().replace("bulk_modulus_pa: 2.0e8", "bulk_modulus_pa: 2e8")
    (cfg / PLANT).write_text(text)
    config = load_config(cfg)
    assert config.plant.cylinders[0].supply_pressure_pa == 7e6
    assert config.plant.cylinders[0].bulk_modulus_pa == 2e8


def test_quoted_number_stays_a_string_and_is_rejected(cfg: Path) -> None:
    file = cfg / PLANT
    file.write_text(file.read_text().replace("supply_pressure_pa: 7.0e6",
                                             'supply_pressure_pa: "7.0e6"'))
    problems = problems_of(cfg)
    find(problems, file, "shared.supply_pressure_pa", "expected a number", "'7.0e6'")
    assert keys_of(problems, file) == ["shared.supply_pressure_pa"]


@pytest.mark.parametrize("text", [
    "shared: [unclosed\n",
    "shared:\n  mass_kg: 40\n bad_indent: 1\n",
    "shared:\n\tmass_kg: 40\n",
    "a: 1\na: [1, 2\n",
    pytest.param("? [1, 2]\n: 3\n", id="unhashable-key"),
])
def test_invalid_yaml_syntax_is_a_config_error(cfg: Path, text: str) -> None:
    file = cfg / PLANT
    file.write_text(text)
    problems = problems_of(cfg)
    assert any(p.startswith(f"{file}: not valid YAML") for p in problems), problems


def test_unsafe_yaml_tag_is_refused_not_executed(cfg: Path, tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    file = cfg / RUNTIME
    file.write_text(f'rate_hz: !!python/object/apply:os.system ["touch {marker}"]\n')
    problems = problems_of(cfg)
    assert any(p.startswith(f"{file}: not valid YAML") for p in problems), problems
    assert not marker.exists()


@pytest.mark.parametrize("name", [PLANT, GAINS, CASES, RUNTIME])
def test_missing_file_is_a_config_error(cfg: Path, name: str) -> None:
    (cfg / name).unlink()
    problems = problems_of(cfg)
    assert f"{cfg / name}: file not found" in problems


def test_missing_gains_file_given_explicitly(cfg: Path) -> None:
    missing = cfg / "gains" / "nope.yaml"
    assert f"{missing}: file not found" in problems_of(cfg, missing)


def test_not_a_directory_is_a_config_error(tmp_path: Path) -> None:
    problems = problems_of(tmp_path / "absent")
    assert problems == [f"{tmp_path / 'absent'}: not a config directory"]
    assert check_directory(tmp_path / "absent") == problems


@pytest.mark.parametrize("name", [PLANT, GAINS, CASES, RUNTIME])
@pytest.mark.parametrize("text", ["", "# only a comment\n", "- 1\n- 2\n", "just a string\n"])
def test_document_that_is_not_a_mapping(cfg: Path, name: str, text: str) -> None:
    file = cfg / name
    file.write_text(text)
    find(problems_of(cfg), file, "<top>", "expected a mapping of keys")


# --- immutability ------------------------------------------------------------------------


def test_loaded_objects_are_immutable() -> None:
    config = load_config()
    targets = [
        (config, "runtime"),
        (config.plant, "substeps"),
        (config.plant.cylinders[0], "mass_kg"),
        (config.plant.coupling, "stiffness_n_m"),
        (config.plant.initial, "position_m"),
        (config.gains, "name"),
        (config.gains.pid, "kp_v_m"),
        (config.gains.force_adjust, "kr"),
        (config.cases["sine"], "duration_s"),
        (config.cases["sine"].trajectory, "frequency_hz"),
        (config.runtime, "rate_hz"),
    ]
    for obj, name in targets:
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(obj, name, 1.0)
    assert isinstance(config.plant.cylinders, tuple)
    assert isinstance(config.runtime.windows_s, tuple)
    assert all(isinstance(w, tuple) for w in config.runtime.windows_s)


def test_cases_mapping_is_read_only() -> None:
    config = load_config()
    with pytest.raises(TypeError):
        config.cases["new"] = config.cases["sine"]  # type: ignore[index]
    with pytest.raises(TypeError):
        del config.cases["sine"]  # type: ignore[attr-defined]
    assert not hasattr(config.cases, "pop")
    assert {"sine", "square"} <= set(config.cases)


# --- unknown keys ------------------------------------------------------------------------


PLANT_KEYS = ("shared", "cylinder1", "cylinder2", "coupling", "initial", "substeps")


def test_unknown_top_level_key_in_plant(cfg: Path) -> None:
    file = mutate(cfg, PLANT, setter("cylinder3", {"mass_kg": 1.0}))
    problem = find(problems_of(cfg), file, "cylinder3", "unknown key (known: ")
    for known in PLANT_KEYS:
        assert known in problem


@pytest.mark.parametrize(("name", "path", "known"), [
    (GAINS, "rise", ("force_adjust", "pid")),
    (RUNTIME, "rate", ("rate_hz", "windows_s")),
])
def test_unknown_top_level_key(cfg: Path, name: str, path: str, known: tuple[str, ...]) -> None:
    file = mutate(cfg, name, setter(path, 1))
    problem = find(problems_of(cfg), file, path, "unknown key (known: ")
    for key in known:
        assert key in problem


@pytest.mark.parametrize(("name", "path", "known"), [
    (PLANT, "cylinder1.leakage", ("leakage_m5_n_s", "mass_kg", "stroke_max_m")),
    (PLANT, "coupling.stiffness", ("damping_n_s_m", "stiffness_n_m")),
    (PLANT, "initial.velocity_m_s", ("position_m", "pressure_cap_pa", "pressure_rod_pa")),
    (GAINS, "pid.kp", ("kp_v_m", "ki_v_m_s", "kd_v_s_m", "output_limit_v")),
    (GAINS, "force_adjust.k3_v_n", ("k2_v_n", "kr", "k1_1_s", "robust_gain_v_s", "source",
                                    "enforce_stability_conditions")),
    (CASES, "sine.trajectory.freq_hz", ("frequency_hz", "kind", "amplitude_m", "period_s")),
    (CASES, "square.duration", ("duration_s", "trajectory")),
])
def test_unknown_nested_key_lists_known_keys(cfg: Path, name: str, path: str,
                                             known: tuple[str, ...]) -> None:
    file = mutate(cfg, name, setter(path, 1.0))
    problem = find(problems_of(cfg), file, path, "unknown key (known: ")
    for key in known:
        assert key in problem, problem


def test_unknown_key_in_shared_is_rejected(cfg: Path) -> None:
    file = mutate(cfg, PLANT, setter("shared.mas_kg", 40.0))
    problem = find(problems_of(cfg), file, "shared.mas_kg", "unknown key (known: ")
    for known in ("mass_kg", "leakage_m5_n_s", "stroke_max_m", "supply_pressure_pa"):
        assert known in problem, problem


def test_unknown_key_in_shared_is_reported_where_it_was_written(cfg: Path) -> None:
    file = mutate(cfg, PLANT, setter("shared.mas_kg", 40.0))
    problems = problems_of(cfg)
    find(problems, file, "shared.mas_kg", "unknown key (known: ", "mass_kg")
    assert keys_of(problems, file) == ["shared.mas_kg"]


# --- missing keys ------------------------------------------------------------------------


def test_missing_key_per_cylinder(cfg: Path) -> None:
    file = mutate(cfg, PLANT, deleter("cylinder2.leakage_m5_n_s"))
    problems = problems_of(cfg)
    find(problems, file, "cylinder2.leakage_m5_n_s", "missing", "C_l")
    assert keys_of(problems, file) == ["cylinder2.leakage_m5_n_s"]


def test_missing_shared_key_is_missing_for_both_cylinders(cfg: Path) -> None:
    file = mutate(cfg, PLANT, deleter("shared.supply_pressure_pa"))
    problems = problems_of(cfg)
    assert keys_of(problems, file) == ["cylinder1.supply_pressure_pa",
                                       "cylinder2.supply_pressure_pa"]
    find(problems, file, "cylinder1.supply_pressure_pa", "missing", "P_s")


def test_key_given_per_cylinder_instead_of_shared(cfg: Path) -> None:
    """Moving a shared value into both cylinder sections is the same configuration."""
    def change(data: dict) -> None:
        mass = data["shared"].pop("mass_kg")
        data["cylinder1"]["mass_kg"] = mass
        data["cylinder2"]["mass_kg"] = mass
    mutate(cfg, PLANT, change)
    assert load_config(cfg).plant == load_config().plant


@pytest.mark.parametrize("section", ["cylinder1", "cylinder2"])
def test_missing_cylinder_section(cfg: Path, section: str) -> None:
    file = mutate(cfg, PLANT, deleter(section))
    find(problems_of(cfg), file, section, "missing")


@pytest.mark.parametrize(("name", "path", "expected"), [
    (PLANT, "coupling", "expected a mapping of keys, got None"),
    (PLANT, "initial", "expected a mapping of keys, got None"),
    (PLANT, "initial.pressure_rod_pa", "missing"),
    (GAINS, "pid", "expected a mapping of keys, got None"),
    (GAINS, "force_adjust", "expected a mapping of keys, got None"),
    (GAINS, "pid.ki_v_m_s", "missing"),
    (GAINS, "force_adjust.kr", "missing"),
    (GAINS, "force_adjust.source", "missing"),
    (CASES, "sine.duration_s", "expected a number > 0, got None"),
    (CASES, "sine.trajectory", "expected a mapping of keys, got None"),
    (CASES, "square.trajectory.kind", "missing"),
    (RUNTIME, "rate_hz", "expected a number > 0"),
])
def test_missing_key(cfg: Path, name: str, path: str, expected: str) -> None:
    file = mutate(cfg, name, deleter(path))
    find(problems_of(cfg), file, path, expected)


def test_keys_with_defaults_may_be_left_out(cfg: Path) -> None:
    mutate(cfg, PLANT, deleter("substeps"))
    mutate(cfg, GAINS, deleter("force_adjust.enforce_stability_conditions"))
    mutate(cfg, RUNTIME, deleter("windows_s"))
    config = load_config(cfg)
    assert config.plant.substeps == "auto"
    assert config.gains.force_adjust.enforce_stability_conditions is True
    assert config.runtime.windows_s == ()


def test_empty_cases_file_needs_at_least_one_case(cfg: Path) -> None:
    file = mutate(cfg, CASES, lambda data: {})
    find(problems_of(cfg), file, "<top>", "expected at least one case")


# --- wrong types -------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "path", "value", "keys", "expected"), [
    # string for a number
    (PLANT, "shared.mass_kg", "heavy", ["shared.mass_kg"], "expected a number, got 'heavy'"),
    (GAINS, "pid.kp_v_m", "10", ["pid.kp_v_m"], "expected a number, got '10'"),
    (RUNTIME, "rate_hz", "fast", ["rate_hz"], "expected a number, got 'fast'"),
    (CASES, "sine.duration_s", "50 s", ["sine.duration_s"], "expected a number, got '50 s'"),
    # bool for a number: bool is an int in Python, it must still be refused
    (PLANT, "cylinder1.bulk_modulus_pa", True, ["cylinder1.bulk_modulus_pa"],
     "expected a number, got True"),
    (GAINS, "pid.ki_v_m_s", False, ["pid.ki_v_m_s"], "expected a number, got False"),
    (GAINS, "force_adjust.kr", True, ["force_adjust.kr"], "expected a number, got True"),
    (PLANT, "initial.position_m", False, ["initial.position_m"], "expected a number, got False"),
    (CASES, "sine.duration_s", True, ["sine.duration_s"], "expected a number, got True"),
    (RUNTIME, "rate_hz", True, ["rate_hz"], "expected a number, got True"),
    (PLANT, "substeps", True, ["substeps"], "expected an integer or auto, got True"),
    # list or number for a mapping
    (PLANT, "coupling", [1.0e5, 0.0], ["coupling"], "expected a mapping of keys, got [100000.0"),
    (PLANT, "cylinder1", [80.0, 2.0e8], ["cylinder1"], "expected a mapping of keys, got [80.0"),
    (PLANT, "initial", 0.0, ["initial"], "expected a mapping of keys, got 0.0"),
    (GAINS, "pid", 5, ["pid"], "expected a mapping of keys, got 5"),
    (CASES, "sine", ["sine"], ["sine"], "expected a mapping of keys, got ['sine']"),
    (CASES, "sine.trajectory", "sine", ["sine.trajectory"],
     "expected a mapping of keys, got 'sine'"),
    # a mapping or a list for a number
    (PLANT, "cylinder2.leakage_m5_n_s", [4e-11], ["cylinder2.leakage_m5_n_s"],
     "expected a number, got [4e-11]"),
    (GAINS, "force_adjust.k2_v_n", {"value": 1}, ["force_adjust.k2_v_n"],
     "expected a number, got {'value': 1}"),
    # number, bool or unknown word for a choice
    (GAINS, "force_adjust.source", 3, ["force_adjust.source"],
     "expected one of blended, coupling, hydraulic, acceleration, got 3"),
    (GAINS, "force_adjust.source", True, ["force_adjust.source"],
     "expected one of blended, coupling, hydraulic, acceleration, got True"),
    (GAINS, "force_adjust.source", "load_cell", ["force_adjust.source"],
     "expected one of blended, coupling, hydraulic, acceleration, got 'load_cell'"),
    (CASES, "sine.trajectory.kind", 1, ["sine.trajectory.kind"],
     "expected one of constant, sine, square, ramp, trapezoid, got 1"),
    (CASES, "square.trajectory.kind", "triangle", ["square.trajectory.kind"],
     "expected one of constant, sine, square, ramp, trapezoid, got 'triangle'"),
    # number or string for a bool
    (GAINS, "force_adjust.enforce_stability_conditions", 1,
     ["force_adjust.enforce_stability_conditions"], "expected true or false, got 1"),
    (GAINS, "force_adjust.enforce_stability_conditions", "no way",
     ["force_adjust.enforce_stability_conditions"], "expected true or false, got 'no way'"),
    # not a list for the windows
    (RUNTIME, "windows_s", {"first": [0, 10]}, ["windows_s"],
     "expected a list of [start_s, end_s]"),
    (RUNTIME, "windows_s", 10.0, ["windows_s"], "expected a list of [start_s, end_s], got 10.0"),
])
def test_wrong_type(cfg: Path, name: str, path: str, value: Any, keys: list[str],
                    expected: str) -> None:
    file = mutate(cfg, name, setter(path, value))
    problems = problems_of(cfg)
    for key in keys:
        find(problems, file, key, expected)
    assert sorted(keys_of(problems, file)) == sorted(keys)


def test_int_for_a_float_is_accepted_and_converted(cfg: Path) -> None:
    mutate(cfg, PLANT, setter("shared.supply_pressure_pa", 7000000))
    mutate(cfg, GAINS, setter("pid.kp_v_m", 10))
    mutate(cfg, RUNTIME, setter("rate_hz", 200))
    config = load_config(cfg)
    assert type(config.plant.cylinders[1].supply_pressure_pa) is float
    assert type(config.gains.pid.kp_v_m) is float
    assert type(config.runtime.rate_hz) is float


# --- non-physical values -----------------------------------------------------------------

BOTH = ("cylinder1", "cylinder2")


@pytest.mark.parametrize(("path", "value", "keys", "expected"), [
    # mass, areas, volumes (a value under `shared` is reported once, where it was written)
    ("shared.mass_kg", 0.0, ["shared.mass_kg"], "expected a number > 0, got 0.0"),
    ("shared.mass_kg", -40.0, ["shared.mass_kg"], "expected a number > 0, got -40.0"),
    ("cylinder2.mass_kg", -1.0, ["cylinder2.mass_kg"], "expected a number > 0, got -1.0"),
    ("shared.area_cap_m2", 0.0, ["shared.area_cap_m2"], "expected a number > 0"),
    ("shared.area_rod_m2", 0, ["shared.area_rod_m2"], "expected a number > 0, got 0"),
    ("cylinder1.area_cap_m2", -2e-4, ["cylinder1.area_cap_m2"], "expected a number > 0"),
    ("shared.volume_cap_m3", 0.0, ["shared.volume_cap_m3"], "expected a number > 0"),
    # leakage, friction, damping
    ("cylinder2.leakage_m5_n_s", -1e-12, ["cylinder2.leakage_m5_n_s"],
     "expected a number >= 0, got -1e-12"),
    ("cylinder1.viscous_damping_n_s_m", -80.0, ["cylinder1.viscous_damping_n_s_m"],
     "expected a number >= 0"),
    ("shared.coulomb_friction_n", -10.0, ["shared.coulomb_friction_n"], "expected a number >= 0"),
    ("shared.friction_velocity_m_s", 0.0, ["shared.friction_velocity_m_s"],
     "expected a number > 0"),
    # fluid and valve
    ("cylinder2.bulk_modulus_pa", 0.0, ["cylinder2.bulk_modulus_pa"], "expected a number > 0"),
    ("shared.valve_gain", 0.0, ["shared.valve_gain"], "expected a number > 0"),
    ("shared.valve_limit_v", -10.0, ["shared.valve_limit_v"], "expected a number > 0"),
    ("cylinder1.disturbance_frequency_hz", -1.0, ["cylinder1.disturbance_frequency_hz"],
     "expected a number >= 0"),
    # pressures
    ("shared.return_pressure_pa", -1.0, ["shared.return_pressure_pa"], "expected a number >= 0"),
    ("coupling.stiffness_n_m", -1e5, ["coupling.stiffness_n_m"], "expected a number >= 0"),
    ("coupling.damping_n_s_m", -1.0, ["coupling.damping_n_s_m"], "expected a number >= 0"),
    # substeps
    ("substeps", 0, ["substeps"], "expected an integer from 1 to 10000 or auto, got 0"),
    ("substeps", -3, ["substeps"], "expected an integer from 1 to 10000 or auto, got -3"),
    ("substeps", 1.5, ["substeps"], "expected an integer or auto, got 1.5"),
    ("substeps", 2.0, ["substeps"], "expected an integer or auto, got 2.0"),
    ("substeps", "2", ["substeps"], "expected an integer or auto, got '2'"),
    ("substeps", "Auto", ["substeps"], "expected an integer or auto, got 'Auto'"),
    # NaN and inf
    ("shared.mass_kg", math.nan, ["shared.mass_kg"], "expected a finite number, got nan"),
    ("cylinder1.leakage_m5_n_s", math.inf, ["cylinder1.leakage_m5_n_s"],
     "expected a finite number, got inf"),
    ("shared.stroke_max_m", math.inf, ["shared.stroke_max_m"], "expected a finite number, got inf"),
    ("shared.stroke_min_m", -math.inf, ["shared.stroke_min_m"],
     "expected a finite number, got -inf"),
    ("initial.position_m", math.nan, ["initial.position_m"], "expected a finite number, got nan"),
    ("initial.pressure_cap_pa", math.inf, ["initial.pressure_cap_pa"],
     "expected a finite number, got inf"),
    ("substeps", math.nan, ["substeps"], "expected an integer or auto, got nan"),
])
def test_non_physical_plant_value(cfg: Path, path: str, value: Any, keys: list[str],
                                  expected: str) -> None:
    file = mutate(cfg, PLANT, setter(path, value))
    problems = problems_of(cfg)
    for key in keys:
        find(problems, file, key, expected)
    assert sorted(keys_of(problems, file)) == sorted(keys)


def test_bad_shared_value_overridden_by_one_cylinder(cfg: Path) -> None:
    """cylinder1 overrides the bad shared mass; cylinder2 uses it: reported once, in shared."""
    file = mutate(cfg, PLANT, setter("shared.mass_kg", 0.0))
    mutate(cfg, PLANT, setter("cylinder1.mass_kg", 40.0))
    problems = problems_of(cfg)
    find(problems, file, "shared.mass_kg", "expected a number > 0, got 0.0")
    assert keys_of(problems, file) == ["shared.mass_kg"]


def test_bad_override_is_reported_under_its_cylinder(cfg: Path) -> None:
    file = mutate(cfg, PLANT, setter("cylinder2.mass_kg", 0.0))
    problems = problems_of(cfg)
    find(problems, file, "cylinder2.mass_kg", "expected a number > 0, got 0.0")
    assert keys_of(problems, file) == ["cylinder2.mass_kg"]


def test_nan_and_inf_written_as_yaml_literals(cfg: Path) -> None:
    file = cfg / PLANT
    text = file.read_text()
    text = text.replace("mass_kg: 40.0", "mass_kg: .nan")
    text = text.replace("bulk_modulus_pa: 1.5e8", "bulk_modulus_pa: .inf")
    text = text.replace("stiffness_n_m: 1.0e5", "stiffness_n_m: -.Inf")
    file.write_text(text)
    problems = problems_of(cfg)
    find(problems, file, "shared.mass_kg", "expected a finite number, got nan")
    find(problems, file, "cylinder2.bulk_modulus_pa", "expected a finite number, got inf")
    find(problems, file, "coupling.stiffness_n_m", "expected a finite number, got -inf")
    assert sorted(keys_of(problems, file)) == [
        "coupling.stiffness_n_m", "cylinder2.bulk_modulus_pa", "shared.mass_kg"]


@pytest.mark.parametrize(("return_pa", "supply_pa"), [(7e6, 7e6), (8e6, 7e6), (1.0, 0.5)])
def test_supply_pressure_must_exceed_return_pressure(cfg: Path, return_pa: float,
                                                     supply_pa: float) -> None:
    def change(data: dict) -> None:
        data["shared"]["return_pressure_pa"] = return_pa
        data["shared"]["supply_pressure_pa"] = supply_pa
    file = mutate(cfg, PLANT, change)
    problems = problems_of(cfg)
    find(problems, file, "shared.supply_pressure_pa",
         f"expected supply pressure > return pressure ({return_pa} Pa), got {supply_pa}")
    # once, where it was written; the rest are the initial pressures outside [Pr, Ps]
    keys = keys_of(problems, file)
    assert [k for k in keys if not k.startswith("initial.")] == ["shared.supply_pressure_pa"]


def test_supply_above_return_per_cylinder(cfg: Path) -> None:
    """Only cylinder2's P_r is too high; P_s comes from shared, so that is where it is put."""
    file = mutate(cfg, PLANT, setter("cylinder2.return_pressure_pa", 7.0e6))
    problems = problems_of(cfg)
    find(problems, file, "shared.supply_pressure_pa",
         "expected supply pressure > return pressure (7000000.0 Pa), got 7000000.0")
    keys = keys_of(problems, file)
    assert [k for k in keys if not k.startswith("initial.")] == ["shared.supply_pressure_pa"]
    assert not any("cylinder1" in p for p in problems), problems


def test_supply_above_return_when_both_are_overridden(cfg: Path) -> None:
    def change(data: dict) -> None:
        data["cylinder1"]["return_pressure_pa"] = 8.0e6
        data["cylinder1"]["supply_pressure_pa"] = 7.0e6
    file = mutate(cfg, PLANT, change)
    problems = problems_of(cfg)
    find(problems, file, "cylinder1.supply_pressure_pa",
         "expected supply pressure > return pressure (8000000.0 Pa), got 7000000.0")
    keys = keys_of(problems, file)
    assert [k for k in keys if not k.startswith("initial.")] == ["cylinder1.supply_pressure_pa"]
    assert not any("cylinder2" in p for p in problems), problems


@pytest.mark.parametrize(("path", "value", "key", "cylinder"), [
    ("cylinder2.return_pressure_pa", 7.0e6, "shared.supply_pressure_pa", "cylinder2"),
    ("cylinder1.volume_cap_m3", 2e-4, "shared.stroke_min_m", "cylinder1"),
], ids=["ps-le-pr-of-cylinder2", "chamber-volume-of-cylinder1"])
def test_cross_field_problem_in_shared_names_its_cylinder(cfg: Path, path: str, value: float,
                                                         key: str, cylinder: str) -> None:
    file = mutate(cfg, PLANT, setter(path, value))
    find(problems_of(cfg), file, key, cylinder)


@pytest.mark.parametrize(("low", "high"), [(1.5, -1.5), (0.5, 0.5)])
def test_stroke_min_must_be_below_stroke_max(cfg: Path, low: float, high: float) -> None:
    def change(data: dict) -> None:
        data["shared"]["stroke_min_m"] = low
        data["shared"]["stroke_max_m"] = high
        data["initial"]["position_m"] = low
    file = mutate(cfg, PLANT, change)
    problems = problems_of(cfg)
    find(problems, file, "shared.stroke_max_m",
         f"expected stroke_max_m > stroke_min_m ({low}), got {high}")
    # with low > high no position is within the stroke of either cylinder
    outside = ["initial.position_m"] * len(BOTH) if low > high else []
    assert keys_of(problems, file) == ["shared.stroke_max_m", *outside]


@pytest.mark.parametrize(("path", "value", "key", "expected"), [
    # V01 + A1 y_min = 1e-3 - 2e-4 * 6 < 0
    ("shared.stroke_min_m", -6.0, "stroke_min_m", "cap-side volume V01 + A1 y stays > 0"),
    # exactly zero volume at the end stop is not allowed either: 1e-3 - 2e-4 * 5 = 0
    ("shared.stroke_min_m", -5.0, "stroke_min_m", "cap-side volume V01 + A1 y stays > 0"),
    ("shared.stroke_max_m", 6.0, "stroke_max_m", "rod-side volume V02 - A2 y stays > 0"),
    ("shared.volume_rod_m3", 1e-4, "stroke_max_m", "rod-side volume V02 - A2 y stays > 0"),
    ("shared.area_cap_m2", 1e-3, "stroke_min_m", "cap-side volume V01 + A1 y stays > 0"),
])
def test_stroke_that_empties_a_chamber(cfg: Path, path: str, value: float, key: str,
                                       expected: str) -> None:
    file = mutate(cfg, PLANT, setter(path, value))
    problems = problems_of(cfg)
    find(problems, file, f"shared.{key}", "expected a stroke end where the", expected)
    assert keys_of(problems, file) == [f"shared.{key}"]


def test_chamber_volume_checked_per_cylinder(cfg: Path) -> None:
    """Only cylinder1's V01 is too small; the stroke end comes from shared."""
    file = mutate(cfg, PLANT, setter("cylinder1.volume_cap_m3", 2e-4))
    problems = problems_of(cfg)
    assert keys_of(problems, file) == ["shared.stroke_min_m"]
    find(problems, file, "shared.stroke_min_m", "cap-side volume", "got -1.5")


def test_chamber_volume_with_an_overridden_stroke_end(cfg: Path) -> None:
    file = mutate(cfg, PLANT, setter("cylinder2.stroke_max_m", 6.0))
    problems = problems_of(cfg)
    assert keys_of(problems, file) == ["cylinder2.stroke_max_m"]
    find(problems, file, "cylinder2.stroke_max_m", "rod-side volume", "got 6.0")


@pytest.mark.parametrize(("key", "value"), [
    ("pressure_cap_pa", 7.5e6), ("pressure_cap_pa", -1.0),
    ("pressure_rod_pa", 8e6), ("pressure_rod_pa", -0.5e6),
])
def test_initial_pressure_outside_return_and_supply(cfg: Path, key: str, value: float) -> None:
    file = mutate(cfg, PLANT, setter(f"initial.{key}", value))
    problems = problems_of(cfg)
    find(problems, file, f"initial.{key}",
         "expected a pressure within [Pr, Ps] of cylinder1 [0.0, 7000000.0] Pa", f"got {value}")
    assert set(keys_of(problems, file)) == {f"initial.{key}"}


def test_initial_pressure_checked_against_each_cylinder(cfg: Path) -> None:
    file = mutate(cfg, PLANT, setter("cylinder2.supply_pressure_pa", 3.0e6))
    find(problems_of(cfg), file, "initial.pressure_cap_pa",
         "within [Pr, Ps] of cylinder2 [0.0, 3000000.0] Pa", "got 3500000.0")


def test_initial_pressure_at_the_limits_is_accepted(cfg: Path) -> None:
    mutate(cfg, PLANT, setter("initial.pressure_cap_pa", 7.0e6))
    mutate(cfg, PLANT, setter("initial.pressure_rod_pa", 0.0))
    assert load_config(cfg).plant.initial.pressure_rod_pa == 0.0


@pytest.mark.parametrize("value", [1.6, -2.0])
def test_initial_position_outside_the_stroke(cfg: Path, value: float) -> None:
    file = mutate(cfg, PLANT, setter("initial.position_m", value))
    problems = problems_of(cfg)
    find(problems, file, "initial.position_m",
         "expected a position within the stroke of cylinder1 [-1.5, 1.5] m", f"got {value}")


def test_initial_position_checked_against_each_stroke(cfg: Path) -> None:
    file = mutate(cfg, PLANT, setter("cylinder2.stroke_max_m", 0.5))
    mutate(cfg, PLANT, setter("initial.position_m", 1.0))
    problems = problems_of(cfg)
    find(problems, file, "initial.position_m", "stroke of cylinder2 [-1.5, 0.5] m", "got 1.0")
    assert not any("stroke of cylinder1" in p for p in problems)


@pytest.mark.parametrize(("path", "value", "expected"), [
    ("pid.kp_v_m", -10.0, "expected a number >= 0, got -10.0"),
    ("pid.kd_v_s_m", math.nan, "expected a finite number, got nan"),
    ("pid.derivative_filter_s", -0.01, "expected a number >= 0"),
    ("pid.output_limit_v", 0.0, "expected a number > 0, got 0.0"),
    ("force_adjust.k2_v_n", -3e-6, "expected a number >= 0"),
    ("force_adjust.uf3_limit_v", 0.0, "expected a number > 0"),
    ("force_adjust.filter_s", -1.0, "expected a number >= 0"),
    ("force_adjust.sign_deadband_n", math.inf, "expected a finite number, got inf"),
    ("force_adjust.robust_gain_v_s", -0.05, "expected a number >= 0"),
])
def test_non_physical_gain(cfg: Path, path: str, value: float, expected: str) -> None:
    file = mutate(cfg, GAINS, setter(path, value))
    problems = problems_of(cfg)
    find(problems, file, path, expected)
    assert keys_of(problems, file) == [path]


@pytest.mark.parametrize(("path", "value", "key", "expected"), [
    ("sine.trajectory.frequency_hz", 0.0, "sine.trajectory.frequency_hz",
     "expected > 0 for a sine, got 0.0"),
    ("sine.trajectory.frequency_hz", -1.0, "sine.trajectory.frequency_hz",
     "expected a number >= 0, got -1.0"),
    ("sine.trajectory.amplitude_m", math.nan, "sine.trajectory.amplitude_m",
     "expected a finite number, got nan"),
    ("square.trajectory.period_s", 0.0, "square.trajectory.period_s",
     "expected > 0 for a square wave, got 0.0"),
    ("square.trajectory.period_s", -10.0, "square.trajectory.period_s",
     "expected a number >= 0"),
    ("square.trajectory.rate_limit_m_s", -1.0, "square.trajectory.rate_limit_m_s",
     "expected a number >= 0"),
    ("sine.duration_s", 0.0, "sine.duration_s", "expected a number > 0, got 0.0"),
    ("square.duration_s", -50.0, "square.duration_s", "expected a number > 0, got -50.0"),
    ("sine.duration_s", math.inf, "sine.duration_s", "expected a finite number, got inf"),
])
def test_bad_case(cfg: Path, path: str, value: float, key: str, expected: str) -> None:
    file = mutate(cfg, CASES, setter(path, value))
    problems = problems_of(cfg)
    find(problems, file, key, expected)
    assert keys_of(problems, file) == [key]


def test_frequency_zero_is_fine_for_a_square_wave(cfg: Path) -> None:
    """The sine-only rule applies to sine cases only."""
    config = load_config(cfg)
    assert config.cases["square"].trajectory.frequency_hz == 0.0


def test_ramp_needs_a_slope(cfg: Path) -> None:
    file = mutate(cfg, CASES, setter("ramp", {"trajectory": {"kind": "ramp", "amplitude_m": 0.5},
                                              "duration_s": 5.0}))
    find(problems_of(cfg), file, "ramp.trajectory.slope_m_s", "expected > 0 for a ramp")


def test_trapezoid_needs_a_speed(cfg: Path) -> None:
    file = mutate(cfg, CASES, setter("move", {"trajectory": {"kind": "trapezoid",
                                                             "amplitude_m": 0.5,
                                                             "dwell_s": -1.0},
                                              "duration_s": 5.0}))
    problems = problems_of(cfg)
    find(problems, file, "move.trajectory.dwell_s", "expected a number >= 0, got -1.0")
    file_problems = [p for p in problems if "move.trajectory" in p]
    assert len(file_problems) == 1  # the speed is checked once the fields pass their rules
    mutate(cfg, CASES, setter("move.trajectory.dwell_s", 1.0))
    find(problems_of(cfg), file, "move.trajectory.slope_m_s",
         "expected > 0 for a trapezoid (its speed)")


@pytest.mark.parametrize(("value", "expected"), [
    (0.0, "expected a number > 0, got 0.0"),
    (-200.0, "expected a number > 0, got -200.0"),
    (math.inf, "expected a finite number, got inf"),
    (math.nan, "expected a finite number, got nan"),
])
def test_bad_rate(cfg: Path, value: float, expected: str) -> None:
    file = mutate(cfg, RUNTIME, setter("rate_hz", value))
    problems = problems_of(cfg)
    find(problems, file, "rate_hz", expected)
    assert keys_of(problems, file) == ["rate_hz"]


@pytest.mark.parametrize("window", [
    [30.0, 10.0],       # end before start
    [10.0, 10.0],       # empty
    [10.0],             # one value
    [10.0, 20.0, 30.0],  # three values
    [-5.0, 10.0],       # negative start
    [10.0, math.inf],   # infinite end
    [math.nan, 30.0],   # NaN
    [True, 30.0],       # bool for a number
    ["10", "30"],       # strings
    10.0,               # not a pair
    {"start_s": 10.0, "end_s": 30.0},
])
def test_bad_window(cfg: Path, window: Any) -> None:
    file = mutate(cfg, RUNTIME, setter("windows_s", [[0.0, 10.0], window, [30.0, 50.0]]))
    problems = problems_of(cfg)
    find(problems, file, "windows_s[1]", "expected [start_s, end_s] with 0 <= start < end, got")
    assert keys_of(problems, file) == ["windows_s[1]"]


def test_all_bad_windows_are_reported(cfg: Path) -> None:
    file = mutate(cfg, RUNTIME, setter("windows_s", [[10, 5], [1], [-1, 3], [0, 10]]))
    problems = problems_of(cfg)
    assert keys_of(problems, file) == ["windows_s[0]", "windows_s[1]", "windows_s[2]"]
    find(problems, file, "windows_s[0]", "got [10, 5]")
    find(problems, file, "windows_s[1]", "got [1]")
    find(problems, file, "windows_s[2]", "got [-1, 3]")


# --- several problems at once -------------------------------------------------------------


def test_several_problems_in_one_file_are_reported_together(cfg: Path) -> None:
    def change(data: dict) -> None:
        data["shared"]["mass_kg"] = 0.0
        data["cylinder2"]["leakage_m5_n_s"] = -1e-12
        data["cylinder1"]["bulk_modulus_pa"] = "stiff"
        data["coupling"]["stiffnes_n_m"] = 1.0
        data["substeps"] = 0
        data["extra"] = True
    file = mutate(cfg, PLANT, change)
    problems = problems_of(cfg)
    assert sorted(keys_of(problems, file)) == sorted([
        "extra", "shared.mass_kg", "cylinder1.bulk_modulus_pa",
        "cylinder2.leakage_m5_n_s", "coupling.stiffnes_n_m", "substeps"])
    assert all(p.startswith(f"{file}: ") for p in problems)


def test_problems_of_several_files_are_reported_together(cfg: Path) -> None:
    plant = mutate(cfg, PLANT, setter("cylinder2.leakage_m5_n_s", -1.0))
    gains = mutate(cfg, GAINS, setter("force_adjust.source", 7))
    cases = mutate(cfg, CASES, setter("sine.trajectory.frequency_hz", 0.0))
    runtime = mutate(cfg, RUNTIME, setter("windows_s", [[0, 10], [10, 5]]))
    problems = problems_of(cfg)
    find(problems, plant, "cylinder2.leakage_m5_n_s", "expected a number >= 0")
    find(problems, gains, "force_adjust.source", "expected one of")
    find(problems, cases, "sine.trajectory.frequency_hz", "expected > 0 for a sine")
    find(problems, runtime, "windows_s[1]", "expected [start_s, end_s]")
    assert len(problems) == 4


@pytest.mark.parametrize(("changes", "expected_keys", "also_expected"), [
    # P_s comes from shared, so Ps <= Pr is reported there; P_r(cyl1) = 8e6 also puts both
    # initial pressures outside [Pr, Ps] of cylinder1
    ({"cylinder1.mass_kg": 0.0, "cylinder1.return_pressure_pa": 8e6},
     ["cylinder1.mass_kg", "shared.supply_pressure_pa", "initial.pressure_cap_pa",
      "initial.pressure_rod_pa"],
     ("shared.supply_pressure_pa", "expected supply pressure > return pressure (8000000.0 Pa)")),
    ({"cylinder2.leakage_m5_n_s": -1.0, "initial.position_m": 3.0},
     ["cylinder2.leakage_m5_n_s", "initial.position_m", "initial.position_m"],
     ("initial.position_m", "within the stroke of cylinder2 [-1.5, 1.5] m, got 3.0")),
], ids=["ps-le-pr-hidden-by-mass", "initial-position-hidden-by-leakage"])
def test_cross_field_problem_reported_with_a_field_problem(
        cfg: Path, changes: dict[str, float], expected_keys: list[str],
        also_expected: tuple[str, str]) -> None:
    file = cfg / PLANT
    for path, value in changes.items():
        mutate(cfg, PLANT, setter(path, value))
    problems = problems_of(cfg)
    assert keys_of(problems, file) == expected_keys
    find(problems, file, *also_expected)


# --- RISE stability conditions (Theorem 1) ------------------------------------------------


# g3 of the blended e_f on the default plant: (g3_1 + g3_2) / 2 = 3704 N/(V s), so Λ is positive
# definite for k1 kr > 1 / (4 g3) = 6.749e-5 V/(N s).
G3_BLENDED = 3704.05


@pytest.mark.parametrize(("changes", "key", "expected"), [
    ({"kr": 0.0}, "force_adjust.kr", "expected kr > 0 (Theorem 1), got 0.0"),
    ({"k1_1_s": 0.0}, "force_adjust.k1_1_s", "expected k1 > 0 (Theorem 1), got 0.0"),
    ({"robust_gain_v_s": 0.0}, "force_adjust.robust_gain_v_s",
     "expected K > 0 (Theorem 1), got 0.0"),
    ({"kr": 1e-6, "k1_1_s": 10.0}, "force_adjust.kr",
     "expected k1 g3 kr > 1/4 so that Λ = [[k1, -1/2], [-1/2, g3 kr]] of eq. (24) is positive "
     "definite (g3 = 3704 N/(V s)"),
    # just below the boundary det Λ = k1 g3 kr - 1/4 = 0 (semi-definite there)
    ({"kr": 0.99999 / (4 * G3_BLENDED), "k1_1_s": 1.0}, "force_adjust.kr", "got k1 g3 kr = 0.25"),
    # the paper's own gains, on the blended e_f
    ({"kr": 3e-5, "k1_1_s": 1e-3}, "force_adjust.kr", "got k1 g3 kr = 0.000111"),
    # the load cell alone is not a signal Theorem 1 is about
    ({"source": "coupling"}, "force_adjust.source", "two integrations further from u"),
])
def test_stability_conditions_enforced(cfg: Path, changes: dict[str, float], key: str,
                                       expected: str) -> None:
    for name, value in changes.items():
        file = mutate(cfg, GAINS, setter(f"force_adjust.{name}", value))
    problems = problems_of(cfg)
    find(problems, file, key, expected)
    assert keys_of(problems, file) == [key]
    # the same gains load when the check is switched off, as paper.yaml does
    mutate(cfg, GAINS, setter("force_adjust.enforce_stability_conditions", False))
    fa = load_config(cfg).gains.force_adjust
    for name, value in changes.items():
        assert getattr(fa, name) == value


def test_all_stability_conditions_broken_are_reported(cfg: Path) -> None:
    def change(data: dict) -> None:
        fa = data["force_adjust"]
        fa.update(kr=0.0, k1_1_s=0.0, robust_gain_v_s=0.0, k2_v_n=0.0, source="coupling")
    file = mutate(cfg, GAINS, change)
    problems = problems_of(cfg)
    # k2 is pid_prop's gain: Theorem 1 says nothing about it
    assert sorted(keys_of(problems, file)) == sorted(
        ["force_adjust.kr", "force_adjust.k1_1_s", "force_adjust.robust_gain_v_s",
         "force_adjust.source"])


def test_stability_just_above_the_boundary_is_accepted(cfg: Path) -> None:
    kr = 1.0001 / (4 * G3_BLENDED)
    mutate(cfg, GAINS, setter("force_adjust.kr", kr))
    mutate(cfg, GAINS, setter("force_adjust.k1_1_s", 1.0))
    assert load_config(cfg).gains.force_adjust.kr == kr


def test_paper_gains_rejected_when_the_check_is_switched_on(cfg: Path) -> None:
    file = mutate(cfg, PAPER, setter("force_adjust.enforce_stability_conditions", True))
    problems = problems_of(cfg, file)
    find(problems, file, "force_adjust.kr", "expected k1 g3 kr > 1/4", "0.000222")
    assert check_directory(cfg) == problems


def test_stability_problems_function_matches_theorem_1() -> None:
    config = load_config()
    base = config.gains.force_adjust
    assert stability_problems(base, config.plant) == []
    g3 = error_rate_gain_n_v_s(base, config.plant)
    assert g3 == pytest.approx(G3_BLENDED, rel=1e-6)
    # Λ = [[k1, -1/2], [-1/2, g3 kr]] is positive definite iff k1 > 0 and 4 k1 g3 kr > 1
    for k1, kr, ok in [(10.0, 0.01, True), (1.0, 1 / (4 * g3), False),
                       (1.0, 1.01 / (4 * g3), True), (1e-3, 3e-5, False)]:
        fa = dataclasses.replace(base, k1_1_s=k1, kr=kr)
        assert (stability_problems(fa, config.plant) == []) is ok, (k1, kr)
        eig = np.linalg.eigvalsh(np.array([[k1, -0.5], [-0.5, g3 * kr]]))
        assert bool(eig.min() > 0) is ok
    # the hydraulic e_f = F_1 - F_2 moves twice as fast as the blended (F_1 - F_2) / 2
    hydraulic = dataclasses.replace(base, source="hydraulic")
    assert error_rate_gain_n_v_s(hydraulic, config.plant) == pytest.approx(2 * g3)
    assert isinstance(base, ForceAdjustGains)


def test_g3_is_the_models_force_rate_per_volt() -> None:
    """g3 of eq. (13), as the loader computes it, against the plant model's own derivatives."""
    config = load_config()
    p = plant_vector(config.plant)
    x = initial_state(config.plant)
    for i, cyl in enumerate(config.plant.cylinders):
        x[4 * i + 2] = x[4 * i + 3] = 0.5 * (cyl.supply_pressure_pa + cyl.return_pressure_pa)
    rates = []
    for u in (0.0, 1e-3):
        dx = np.zeros(8)
        derivatives(p, x, np.array([u, -u]), 0.0, dx)
        rates.append([dx[4 * i + 2] * c.area_cap_m2 - dx[4 * i + 3] * c.area_rod_m2
                      for i, c in enumerate(config.plant.cylinders)])
    per_volt = (np.array(rates[1]) - np.array(rates[0])) / 1e-3
    expected = [force_rate_gain_n_v_s(c, config.plant.initial) for c in config.plant.cylinders]
    np.testing.assert_allclose([per_volt[0], -per_volt[1]], expected, rtol=1e-9)


# --- check_directory covers every gain set -----------------------------------------------


def test_check_directory_checks_every_gain_set(cfg: Path) -> None:
    paper = mutate(cfg, PAPER, setter("force_adjust.kr", "3e-5 V/N"))
    other = cfg / "gains" / "tuned.yaml"
    shutil.copy(cfg / GAINS, other)
    mutate(cfg, "gains/tuned.yaml", setter("pid.kp", 1.0))
    load_config(cfg)  # only gains/default.yaml is loaded: the others are not seen here
    problems = check_directory(cfg)
    find(problems, paper, "force_adjust.kr", "expected a number, got '3e-5 V/N'")
    find(problems, other, "pid.kp", "unknown key (known: ")
    assert len(problems) == 2


def test_check_directory_reports_default_and_other_files(cfg: Path) -> None:
    plant = mutate(cfg, PLANT, setter("shared.area_cap_m2", 0.0))
    paper = mutate(cfg, PAPER, setter("pid.output_limit_v", 0.0))
    problems = check_directory(cfg)
    find(problems, plant, "shared.area_cap_m2", "expected a number > 0")
    assert keys_of(problems, plant) == ["shared.area_cap_m2"]
    find(problems, paper, "pid.output_limit_v", "expected a number > 0")
    # default.yaml is loaded once, not twice
    gains = mutate(cfg, GAINS, setter("pid.kp_v_m", -1.0))
    assert sum(p.startswith(f"{gains}: ") for p in check_directory(cfg)) == 1


# --- edge cases that must be a ConfigError, never a traceback -----------------------------


def test_huge_integer_is_a_config_error(cfg: Path) -> None:
    """1 followed by 400 zeros is an int too large for a float: not finite, not a crash."""
    file = cfg / PLANT
    file.write_text(file.read_text().replace("mass_kg: 40.0", "mass_kg: 1" + "0" * 400))
    problems = problems_of(cfg)
    find(problems, file, "shared.mass_kg", "expected a finite number", "got 1000")
    assert keys_of(problems, file) == ["shared.mass_kg"]
    assert check_value("positive", 10**400) == "a finite number"
    assert check_value("finite", -(10**400)) == "a finite number"


def test_duplicate_key_is_a_config_error(cfg: Path) -> None:
    """A key written twice in one mapping is refused (PyYAML alone keeps the last value)."""
    file = cfg / PLANT
    file.write_text(file.read_text().replace(
        "  leakage_m5_n_s: 40.0e-12       # C_l2",
        "  leakage_m5_n_s: 40.0e-12       # C_l2\n  leakage_m5_n_s: 4.0e-12"))
    lines = file.read_text().splitlines()
    second = lines.index("  leakage_m5_n_s: 4.0e-12") + 1  # 1-based, as in YAML marks
    with pytest.raises(ConfigError) as info:
        read_yaml(file)
    [problem] = info.value.problems
    assert problem.startswith(f"{file}: not valid YAML: "), problem
    # the message names the key and the line of its second occurrence
    assert re.search(rf"duplicate key 'leakage_m5_n_s'\s+in .*, line {second}, column 3",
                     problem), problem
    problems = problems_of(cfg)
    assert problem in problems
    assert keys_of(problems, file) == ["not valid YAML"]
    # the same key in two different mappings is no duplicate (the default config does it)
    default = read_yaml(DEFAULT_CONFIG_DIR / PLANT)
    assert default["cylinder1"]["leakage_m5_n_s"] != default["cylinder2"]["leakage_m5_n_s"]


def test_huge_float_literal_is_inf_and_rejected(cfg: Path) -> None:
    file = cfg / PLANT
    file.write_text(file.read_text().replace("mass_kg: 40.0", "mass_kg: 1e400"))
    problems = problems_of(cfg)
    find(problems, file, "shared.mass_kg", "expected a finite number, got inf")
    assert keys_of(problems, file) == ["shared.mass_kg"]


def test_long_values_are_shortened_in_messages(cfg: Path) -> None:
    file = mutate(cfg, GAINS, setter("pid.kp_v_m", "x" * 500))
    problem = find(problems_of(cfg), file, "pid.kp_v_m", "expected a number, got 'xxx")
    assert len(problem) < len(str(file)) + 120


def test_non_string_keys_are_named(cfg: Path) -> None:
    file = mutate(cfg, GAINS, setter("pid.1", 2.0))
    find(problems_of(cfg), file, "pid.1", "unknown key (known: ")


# --- the value rules themselves ----------------------------------------------------------


@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                 st.integers(min_value=-10**6, max_value=10**6), st.booleans(),
                 st.text(max_size=5), st.none()))
def test_check_value_rules(value: Any) -> None:
    is_number = isinstance(value, int | float) and not isinstance(value, bool)
    finite = is_number and math.isfinite(value)
    assert (check_value("finite", value) is None) == finite
    assert (check_value("positive", value) is None) == (finite and value > 0)
    assert (check_value("nonnegative", value) is None) == (finite and value >= 0)
    is_int = isinstance(value, int) and not isinstance(value, bool)
    assert (check_value("int>=1", value) is None) == (is_int and value >= 1)
    assert (check_value("bool", value) is None) == isinstance(value, bool)
