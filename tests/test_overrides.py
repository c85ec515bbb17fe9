"""``--set FILE.key.path=VALUE``: values set as if written in the config files.

An override is put into its file's parsed document before the file is checked, so the checks
and the messages must be the file's own; the tests compare them with the same value written
into a private copy of the config directory. Only the label differs: the file is followed by
the ``--set`` the problem is about.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from ehs_rt.apps import bench_loop, cli, reproduce, safety_table, sim_node
from ehs_rt.apps.comparison import CONTROLLER_ORDER, run_comparison
from ehs_rt.config import (
    CONFIG_FILES,
    DEFAULT_CONFIG_DIR,
    Config,
    ConfigError,
    Override,
    check_directory,
    load_config,
    parse_override,
)
from ehs_rt.config.loader import read_yaml

FILE_NAMES = {"plant": "plant.yaml", "gains": "gains/default.yaml", "cases": "cases.yaml",
              "runtime": "runtime.yaml", "hardware": "hardware.yaml", "safety": "safety.yaml"}


@pytest.fixture
def cfg(tmp_path: Path) -> Path:
    """A private copy of the real config directory."""
    target = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, target)
    return target


def problems_of(directory: Path, *overrides: str, gains: Path | None = None) -> list[str]:
    """The problems of loading ``directory`` with ``overrides``; fails the test if it loads."""
    with pytest.raises(ConfigError) as info:
        load_config(directory, gains, overrides=overrides)
    assert info.value.problems, "a ConfigError must carry at least one problem"
    return info.value.problems


def write_into(directory: Path, file: str, path: str, value: Any) -> None:
    """``path`` set to ``value`` in the file itself (mappings created on the way)."""
    target = directory / FILE_NAMES[file]
    data = read_yaml(target)
    *parents, last = path.split(".")
    node = data
    for key in parents:
        node = node.setdefault(key, {})
    node[last] = value
    target.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")


# --- parsing ----------------------------------------------------------------------------------

@pytest.mark.parametrize(("text", "value"), [
    ("runtime.rate_hz=100", 100),
    ("runtime.rate_hz=1e-3", 1e-3),  # a float as in the files (YAML 1.2), not the string
    ("runtime.loop.lock_memory=true", True),
    ("hardware.backend=virtual", "virtual"),
    ("runtime.loop.cpu_affinity=[1, 2]", [1, 2]),
    ("plant.cylinder1={mass_kg: 40}", {"mass_kg": 40}),
    ("hardware.channel=a=b", "a=b"),  # the first '=' ends the key path
    ("runtime.rate_hz=", None),  # nothing after the colon, as in a file
])
def test_parse_override_reads_value_as_yaml(text: str, value: Any) -> None:
    override = parse_override(text)
    assert override.file == text.split(".", 1)[0]
    assert override.value == value and type(override.value) is type(value)


def test_parse_override_splits_file_and_key_path() -> None:
    assert parse_override("plant.cylinder1.disturbance_constant_n=100") == Override(
        file="plant", path=("cylinder1", "disturbance_constant_n"), value=100,
        text="cylinder1.disturbance_constant_n=100")


@pytest.mark.parametrize(("text", "fragment"), [
    ("runtime.rate_hz", "expected FILE.key.path=VALUE, got no '='"),
    ("runtime=100", "got no key path after 'runtime'"),
    ("runtime.=100", "got an empty key in 'runtime.'"),
    ("runtime..rate_hz=100", "got an empty key in 'runtime..rate_hz'"),
    (".rate_hz=100", "got no FILE"),
    ("=100", "got no FILE"),
    ("runtime.rate_hz=[1", "VALUE is not valid YAML"),
    ("runtime.rate_hz=!!python/object/apply:os.getcwd []", "VALUE is not valid YAML"),
    ("runtime.loop={spin_s: 0, spin_s: 1}", "duplicate key 'spin_s'"),
])
def test_malformed_override_is_a_config_error(text: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_override(text)
    (problem,) = info.value.problems
    assert problem.startswith(f"--set {text}: ")
    assert fragment in problem


def test_unknown_file_names_the_known_files() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(overrides=["foo.x=1"])
    assert info.value.problems == [
        "--set foo.x=1: unknown file 'foo' (known: plant, gains, cases, runtime, hardware, "
        "safety)"]
    assert CONFIG_FILES == ("plant", "gains", "cases", "runtime", "hardware", "safety")


def test_every_malformed_override_is_reported_together() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(overrides=["foo.x=1", "runtime.rate_hz=300", "runtime"])
    assert [p.split(":", 1)[0] for p in info.value.problems] == ["--set foo.x=1",
                                                                 "--set runtime"]


def test_one_str_is_not_taken_for_a_list_of_overrides() -> None:
    with pytest.raises(TypeError):
        load_config(overrides="runtime.rate_hz=300")


# --- each file --------------------------------------------------------------------------------

def test_overrides_of_the_issue_apply() -> None:
    config = load_config(overrides=[
        "plant.cylinder1.disturbance_constant_n=100",
        "gains.force_adjust.robust_gain_v_s=0",
        "gains.force_adjust.enforce_stability_conditions=false",  # K = 0 breaks Theorem 1
        "runtime.rate_hz=1000"])
    c1, c2 = config.plant.cylinders
    # disturbance_constant_n is in no file: its default, 0, is what the override replaces.
    assert "disturbance_constant_n" not in read_yaml(DEFAULT_CONFIG_DIR / "plant.yaml")[
        "cylinder1"]
    assert c1.disturbance_constant_n == 100.0 and c2.disturbance_constant_n == 0.0
    assert config.gains.force_adjust.robust_gain_v_s == 0.0
    assert config.runtime.rate_hz == 1000.0
    assert config.period_s == pytest.approx(1e-3)


@pytest.mark.parametrize(("override", "read", "expected"), [
    ("plant.coupling.stiffness_n_m=2e5", lambda c: c.plant.coupling.stiffness_n_m, 2e5),
    ("plant.shared.mass_kg=55", lambda c: c.plant.cylinders[1].mass_kg, 55.0),
    ("gains.pid.kp_v_m=12.5", lambda c: c.gains.pid.kp_v_m, 12.5),
    ("cases.sine.duration_s=10", lambda c: c.cases["sine"].duration_s, 10.0),
    ("cases.square.trajectory.amplitude_m=0.25",
     lambda c: c.cases["square"].trajectory.amplitude_m, 0.25),
    ("runtime.windows_s=[[0, 5]]", lambda c: c.runtime.windows_s, ((0.0, 5.0),)),
    ("runtime.loop.max_consecutive_overruns=3",
     lambda c: c.runtime.loop.max_consecutive_overruns, 3),
    ("hardware.receive_window=0.5", lambda c: c.hardware.receive_window, 0.5),
    ("hardware.sim_node.seed=7", lambda c: c.hardware.sim_node.seed, 7),
    ("safety.sync_error_max_m=0.01", lambda c: c.safety.sync_error_max_m, 0.01),
])
def test_each_file_takes_overrides(override: str, read: Callable[[Config], Any],
                                   expected: Any) -> None:
    assert read(load_config()) != expected
    config = load_config(overrides=[override])
    assert read(config) == expected
    assert config.overrides == (override,)


def test_gains_is_the_gain_set_in_use() -> None:
    paper = DEFAULT_CONFIG_DIR / "gains" / "paper.yaml"
    config = load_config(gains=paper, overrides=["gains.pid.ki_v_m_s=99"])
    assert config.gains.name == "paper"
    assert config.gains.pid.ki_v_m_s == 99.0
    problems = problems_of(DEFAULT_CONFIG_DIR, "gains.pid.ki_v_m_s=-1", gains=paper)
    assert problems == [f"{paper} (--set pid.ki_v_m_s=-1): pid.ki_v_m_s: expected a number "
                        ">= 0, got -1"]


def test_an_override_creates_the_mappings_on_its_path(cfg: Path) -> None:
    runtime = read_yaml(cfg / "runtime.yaml")
    del runtime["loop"]
    (cfg / "runtime.yaml").write_text(yaml.safe_dump(runtime), encoding="utf-8")
    assert load_config(cfg, overrides=["runtime.loop.spin_s=0.001"]).runtime.loop.spin_s == 0.001
    # Written with nothing after the colon (null), the same.
    (cfg / "runtime.yaml").write_text(yaml.safe_dump({**runtime, "loop": None}), encoding="utf-8")
    assert load_config(cfg, overrides=["runtime.loop.spin_s=0.002"]).runtime.loop.spin_s == 0.002


def test_a_created_mapping_is_checked_as_the_file_would_be(cfg: Path) -> None:
    hardware = read_yaml(cfg / "hardware.yaml")
    del hardware["sim_node"]
    (cfg / "hardware.yaml").write_text(yaml.safe_dump(hardware), encoding="utf-8")
    got = problems_of(cfg, "hardware.sim_node.seed=7")
    write_into(cfg, "hardware", "sim_node.seed", 7)
    file = cfg / "hardware.yaml"
    assert got == [p.replace(f"{file}: ", f"{file} (--set sim_node.seed=7): ")
                   for p in problems_of(cfg)]
    assert any("sim_node.timing: missing" in p for p in got)


def test_a_numeric_case_name_is_the_case_of_the_file(cfg: Path) -> None:
    cases = read_yaml(cfg / "cases.yaml")
    cases[1] = cases["sine"]  # YAML reads the key 1 as an int, the loader names it "1"
    (cfg / "cases.yaml").write_text(yaml.safe_dump(cases), encoding="utf-8")
    config = load_config(cfg, overrides=["cases.1.duration_s=5"])
    assert set(config.cases) == {str(name) for name in cases}  # "1" among the file's cases
    assert config.cases["1"].duration_s == 5.0


def test_an_override_under_an_alias_sets_only_that_key(cfg: Path) -> None:
    # cylinder2 is cylinder1 through a YAML alias: one mapping object for both keys.
    text = (cfg / "plant.yaml").read_text()
    head, rest = text.split("\ncylinder1:\n", 1)
    cylinder, tail = rest.split("\ncylinder2:\n", 1)
    tail = tail.split("\n\n", 1)[1]
    (cfg / "plant.yaml").write_text(f"{head}\ncylinder1: &cyl\n{cylinder}\ncylinder2: *cyl\n\n"
                                    f"{tail}", encoding="utf-8")
    plain = load_config(cfg).plant.cylinders
    assert plain[0] == plain[1]
    c1, c2 = load_config(cfg, overrides=["plant.cylinder1.mass_kg=50"]).plant.cylinders
    assert (c1.mass_kg, c2.mass_kg) == (50.0, 40.0)


def test_overrides_leave_the_files_and_the_next_load_alone(cfg: Path) -> None:
    before = {name: (cfg / name).read_bytes() for name in FILE_NAMES.values()}
    load_config(cfg, overrides=["runtime.windows_s=[[0, 5]]", "plant.cylinder1.mass_kg=50"])
    assert {name: (cfg / name).read_bytes() for name in FILE_NAMES.values()} == before
    assert load_config(cfg).runtime.windows_s == load_config().runtime.windows_s
    assert load_config(cfg).overrides == ()


# --- messages: the file's own -----------------------------------------------------------------

@pytest.mark.parametrize(("file", "path", "value", "text"), [
    ("runtime", "rate_hz", -1, "-1"),
    ("runtime", "rate_hz", 5000, "5000"),
    ("runtime", "loop.fifo_priority", "high", "high"),
    ("plant", "cylinder1.mass_kg", 0, "0"),
    ("plant", "cylinder1.foo", 1, "1"),
    ("plant", "shared.supply_pressure_pa", -5, "-5"),
    ("gains", "force_adjust.robust_gain_v_s", 0, "0"),
    ("gains", "force_adjust.source", "magic", "magic"),
    ("cases", "sine.duration_s", 0, "0"),
    ("cases", "sine.trajectory.kind", "triangle", "triangle"),
    ("hardware", "backend", "can", "can"),
    ("hardware", "sim_node.seed", -1, "-1"),
    ("hardware", "bogus", True, "true"),
    ("safety", "on_fault", "panic", "panic"),
    ("safety", "soft_stroke_min_m", -2, "-2"),  # the check across safety.yaml and plant.yaml
])
def test_a_bad_value_gives_the_message_of_the_file(cfg: Path, file: str, path: str, value: Any,
                                                   text: str) -> None:
    override = f"{file}.{path}={text}"
    got = problems_of(cfg, override)
    write_into(cfg, file, path, value)
    target = cfg / FILE_NAMES[file]
    in_file = problems_of(cfg)
    assert got == [p.replace(f"{target}: ", f"{target} (--set {path}={text}): ")
                   for p in in_file]
    assert all(p.startswith(f"{target} (--set {path}={text}): ") for p in got)


def test_an_unknown_key_lists_the_known_keys() -> None:
    problems = problems_of(DEFAULT_CONFIG_DIR, "runtime.rate_hzz=300", "plant.cylinder1.foo=1")
    assert problems[0].startswith(
        f"{DEFAULT_CONFIG_DIR / 'plant.yaml'} (--set cylinder1.foo=1): cylinder1.foo: unknown "
        "key (known: area_cap_m2, area_rod_m2, bulk_modulus_pa, coulomb_friction_n, "
        "disturbance_amplitude_n, disturbance_constant_n, ")
    assert problems[1] == (f"{DEFAULT_CONFIG_DIR / 'runtime.yaml'} (--set rate_hzz=300): "
                           "rate_hzz: unknown key (known: commission, loop, rate_hz, setpoint, "
                           "storage, windows_s)")


def test_a_path_through_a_value_that_is_no_mapping() -> None:
    assert problems_of(DEFAULT_CONFIG_DIR, "runtime.rate_hz.x=1") == [
        f"{DEFAULT_CONFIG_DIR / 'runtime.yaml'} (--set rate_hz.x=1): rate_hz: expected a "
        "mapping of keys to set x in, got 200.0"]


def test_a_problem_names_only_the_overrides_it_is_about() -> None:
    problems = problems_of(DEFAULT_CONFIG_DIR, "runtime.windows_s=[[0, 5]]",
                           "runtime.loop.spin_s=-1")
    assert problems == [f"{DEFAULT_CONFIG_DIR / 'runtime.yaml'} (--set loop.spin_s=-1): "
                        "loop.spin_s: expected a number >= 0, got -1"]


def test_a_problem_between_keys_names_the_overrides_of_the_file() -> None:
    # stroke_min_m > stroke_max_m is reported at stroke_max_m, a key no override set.
    problems = problems_of(DEFAULT_CONFIG_DIR, "plant.cylinder1.stroke_min_m=2",
                           "runtime.rate_hz=300")
    plant = DEFAULT_CONFIG_DIR / "plant.yaml"
    assert problems and all(p.startswith(f"{plant} (--set cylinder1.stroke_min_m=2): ")
                            for p in problems)


def test_a_plant_override_is_named_in_the_check_across_files() -> None:
    problems = problems_of(DEFAULT_CONFIG_DIR, "plant.shared.stroke_max_m=1.2")
    assert problems == [
        f"{DEFAULT_CONFIG_DIR / 'safety.yaml'}: soft_stroke_max_m: expected <= the end stop "
        "stroke_max_m of plant.yaml (--set shared.stroke_max_m=1.2) (1.2), got 1.35"]


# --- order ------------------------------------------------------------------------------------

def test_the_last_override_of_a_key_wins() -> None:
    assert load_config(overrides=["runtime.rate_hz=300", "runtime.rate_hz=500"]
                       ).runtime.rate_hz == 500.0
    assert load_config(overrides=["runtime.rate_hz=-1", "runtime.rate_hz=500"]
                       ).runtime.rate_hz == 500.0
    # A key set below one that a later override replaces is gone with it.
    config = load_config(overrides=["runtime.loop.spin_s=-1",
                                    "runtime.loop={freeze_gc: false}"])
    assert config.runtime.loop.spin_s == 0.0 and config.runtime.loop.freeze_gc is False
    # The value set later is below the one set first: both hold.
    config = load_config(overrides=["runtime.loop={freeze_gc: false}", "runtime.loop.spin_s=1"])
    assert config.runtime.loop.spin_s == 1.0 and config.runtime.loop.freeze_gc is False


def test_only_the_override_in_effect_is_named() -> None:
    assert problems_of(DEFAULT_CONFIG_DIR, "runtime.rate_hz=300", "runtime.rate_hz=-2") == [
        f"{DEFAULT_CONFIG_DIR / 'runtime.yaml'} (--set rate_hz=-2): rate_hz: expected a number "
        "> 0, got -2"]
    assert problems_of(DEFAULT_CONFIG_DIR, "runtime.rate_hz=-1", "runtime.rate_hz=-2") == [
        f"{DEFAULT_CONFIG_DIR / 'runtime.yaml'} (--set rate_hz=-2): rate_hz: expected a number "
        "> 0, got -2"]


# --- check_directory --------------------------------------------------------------------------

def test_check_directory_checks_the_overridden_config() -> None:
    assert check_directory() == []
    assert check_directory(overrides=["runtime.rate_hz=1000"]) == []
    assert check_directory(overrides=["runtime.rate_hz=-1"]) == [
        f"{DEFAULT_CONFIG_DIR / 'runtime.yaml'} (--set rate_hz=-1): rate_hz: expected a number "
        "> 0, got -1"]


def test_check_directory_sets_gains_in_the_default_set_only(cfg: Path) -> None:
    # The other gain sets of gains/ are checked as they are: gains.* is the set in use.
    got = check_directory(cfg, overrides=["gains.pid.kp_v_m=-1"])
    assert got == [f"{cfg / 'gains' / 'default.yaml'} (--set pid.kp_v_m=-1): pid.kp_v_m: "
                   "expected a number >= 0, got -1"]


# --- the commands -----------------------------------------------------------------------------

# Each subcommand that loads config, with what else it needs to parse.
COMMANDS = {"simulate": [], "run": [], "sim-node": [], "check-config": [], "tune": [],
            "reproduce": [], "safety-table": [], "bench": [], "monitor": [],
            "plot": ["run-dir"], "evaluate": [], "dbc": [],
            "devices": [], "identify": ["run-dir", "--out", "fitted"], "commission": []}
# ... and those that load none: export converts a run's file, whose record holds its config;
# ctl talks to a running run, whose config is loaded.
NO_CONFIG = {"export", "ctl"}


def test_every_command_that_loads_config_takes_set() -> None:
    sub = next(a for a in cli.build_parser()._actions
               if isinstance(a, argparse._SubParsersAction))
    assert set(COMMANDS) | NO_CONFIG == set(sub.choices)  # a new command is added here too
    for command in NO_CONFIG:  # no --set that would do nothing
        assert "--set" not in sub.choices[command]._option_string_actions, command
    for command, extra in COMMANDS.items():
        args = cli.build_parser().parse_args([command, *extra, "--set", "runtime.rate_hz=300",
                                              "--set", "plant.substeps=2"])
        assert args.overrides == ["runtime.rate_hz=300", "plant.substeps=2"], command
        assert cli.build_parser().parse_args([command, *extra]).overrides == [], command


def test_simulate_runs_the_overridden_config(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    metrics = tmp_path / "m.json"
    assert cli.main(["simulate", "--controller", "pid", "--set", "runtime.rate_hz=100",
                     "--set", "cases.sine.duration_s=2", "--metrics-json", str(metrics)]) == 0
    assert "200 periods of 10 ms" in capsys.readouterr().out  # 2 s at 100 Hz
    assert cli.main(["simulate", "--controller", "pid", "--set", "cases.sine.duration_s=2"]) == 0
    assert "400 periods of 5 ms" in capsys.readouterr().out


def test_a_bad_set_is_a_config_error_of_the_command(capsys: pytest.CaptureFixture[str]) -> None:
    runtime = DEFAULT_CONFIG_DIR / "runtime.yaml"
    assert cli.main(["simulate", "--duration", "1", "--set", "runtime.rate_hz=-1"]) == 2
    err = capsys.readouterr().err
    assert err == f"{runtime} (--set rate_hz=-1): rate_hz: expected a number > 0, got -1\n"
    assert cli.main(["run", "--backend", "virtual", "--lockstep", "--quiet", "--set",
                     "foo.x=1"]) == 2
    assert capsys.readouterr().err == ("--set foo.x=1: unknown file 'foo' (known: plant, gains, "
                                       "cases, runtime, hardware, safety)\n")


def test_run_runs_the_overridden_config(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    metrics = tmp_path / "m.json"
    assert cli.main(["run", "--backend", "virtual", "--lockstep", "--quiet", "--duration",
                     "0.2", "--channel", f"set-overrides-{os.getpid()}", "--set",
                     "runtime.rate_hz=100", "--metrics-json", str(metrics)]) == 0
    err = capsys.readouterr().err.splitlines()  # the summary is on stderr
    assert any(line.startswith("20 cycles;") for line in err)  # 0.2 s at 100 Hz, not 200


def test_check_config_checks_the_overridden_config(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["check-config", "--set", "runtime.rate_hz=1000"]) == 0
    assert capsys.readouterr().out == "ok\n"
    assert cli.main(["check-config", "--set", "runtime.rate_hz=5000", "--set",
                     "plant.cylinder1.foo=1"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith(f"{DEFAULT_CONFIG_DIR / 'plant.yaml'} (--set cylinder1.foo=1): "
                             "cylinder1.foo: unknown key (known: area_cap_m2, ")
    assert err[1:] == [f"{DEFAULT_CONFIG_DIR / 'runtime.yaml'} (--set rate_hz=5000): rate_hz: "
                       "expected a rate from 100 to 1000 Hz, got 5000", "2 problem(s)"]
    # The DBC that check-config loads is the one the overrides name.
    assert cli.main(["check-config", "--set", "hardware.dbc_file=runtime.yaml"]) == 2
    assert "runtime.yaml" in capsys.readouterr().err


def test_sim_node_simulates_the_overridden_plant(monkeypatch: pytest.MonkeyPatch) -> None:
    served: list[Config] = []
    monkeypatch.setattr(sim_node, "serve", lambda config, **_: served.append(config) or 0)
    assert cli.main(["sim-node", "--set", "plant.cylinder1.mass_kg=50"]) == 0
    assert [c.mass_kg for c in served[0].plant.cylinders] == [50.0, 40.0]


@pytest.mark.parametrize("command", [["monitor", "--once"], ["plot", "no-such-run"]])
def test_monitor_and_plot_load_the_overrides(command: list[str], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    if command[0] == "plot":  # plot reads its run first: give it one
        run = tmp_path / "run.npz"
        assert cli.main(["simulate", "--duration", "0.5", "--out", str(run)]) == 0
        command = ["plot", str(run), "--out", str(tmp_path)]
        capsys.readouterr()
    assert cli.main([*command, "--set", "runtime.windows_s=5"]) == 2
    assert capsys.readouterr().err == (
        f"{DEFAULT_CONFIG_DIR / 'runtime.yaml'} (--set windows_s=5): windows_s: expected a list "
        "of [start_s, end_s], got 5\n")


def test_bench_loop_start_up_process_gets_the_overrides(monkeypatch: pytest.MonkeyPatch) -> None:
    commands: list[list[str]] = []

    def fake_run(cmd: list[str], **_: Any) -> subprocess.CompletedProcess:
        commands.append(cmd)
        metrics = Path(cmd[cmd.index("--metrics-json") + 1])
        metrics.write_text(json.dumps({"timing": {"startup_to_first_cycle_s": 1.0,
                                                  "peak_rss_mb": 2.0}}))
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(bench_loop.subprocess, "run", fake_run)
    bench_loop._startup(None, "cache", 200.0, ("plant.substeps=2", "runtime.windows_s=[[0, 1]]"))
    assert commands[0][-4:] == ["--set", "plant.substeps=2", "--set",
                                "runtime.windows_s=[[0, 1]]"]


def test_tune_replay_carries_the_overrides_not_in_the_gains_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    overrides = ["--set", "plant.coupling.stiffness_n_m=2e5", "--set", "gains.pid.kp_v_m=11"]
    assert cli.main(["tune", "--samples", "4", "--duration", "12", "--windows", "0-10,10-30",
                     "--workers", "1", "--out", str(tmp_path), "--quiet", "--no-figures",
                     *overrides]) == 0
    replay = next(line for line in capsys.readouterr().out.splitlines()
                  if line.startswith("replay: "))
    assert " --set plant.coupling.stiffness_n_m=2e5 " in replay
    assert "gains.pid" not in replay  # in the file's values: set again it would undo the tuning
    doc = json.loads((tmp_path / "tune_sine_pid_rise.json").read_text())
    assert doc["overrides"] == ["plant.coupling.stiffness_n_m=2e5", "gains.pid.kp_v_m=11"]
    gains = tmp_path / "tuned_sine_pid_rise.yaml"
    assert "# Tuned with --set plant.coupling.stiffness_n_m=2e5 --set gains.pid.kp_v_m=11" in (
        gains.read_text())

    def replayed(*extra: str) -> dict:
        metrics = tmp_path / "replay.json"
        assert cli.main(["simulate", "--gains", str(gains), "--duration", "12",
                         "--metrics-json", str(metrics), *extra]) == 0
        return json.loads(metrics.read_text())

    chosen = {k: doc["chosen"][k] for k in ("sync_error_max_m", "tracking_error_max_m")}
    got = replayed("--set", "plant.coupling.stiffness_n_m=2e5")
    assert {k: {w: got[k][w] for w in ("0-10", "10-30")} for k in chosen} == chosen
    assert replayed()["sync_error_max_m"]["0-10"] != chosen["sync_error_max_m"]["0-10"]


def test_reports_name_the_overrides(tmp_path: Path) -> None:
    config = load_config(overrides=["runtime.rate_hz=300", "plant.coupling.damping_n_s_m=5"])
    table = {case: {c: {w: 1e-3 for w in ("0-10", "10-30", "30-50")}
                    for c in CONTROLLER_ORDER} for case in ("sine", "square")}
    reproduce.write_report(tmp_path / "report.md", config, table, None, [])
    assert ("Produced by `ehs-rt reproduce --set runtime.rate_hz=300 --set "
            "plant.coupling.damping_n_s_m=5` with the config in `config/`") in (
        (tmp_path / "report.md").read_text())
    reproduce.write_report(tmp_path / "plain.md", load_config(), table, None, [])
    assert "Produced by `ehs-rt reproduce` with" in (tmp_path / "plain.md").read_text()
    gains = load_config(overrides=["gains.pid.kp_v_m=11"])
    reproduce.write_report(tmp_path / "gains.md", gains, table, table, [])
    assert "the `--set gains.*` above are not applied to them" in (
        (tmp_path / "gains.md").read_text())
    text = safety_table.markdown(load_config(overrides=["safety.max_missing_cycles=5",
                                                        "runtime.windows_s=[[0, 1], [1, 2]]"]),
                                 [])
    assert ("max_missing_cycles 5, " in text and "200 Hz) and `--set safety.max_missing_cycles=5 "
            "--set 'runtime.windows_s=[[0, 1], [1, 2]]'`." in text)
    assert "200 Hz)." in safety_table.markdown(load_config(), [])


def test_robustness_runs_and_names_the_overrides(tmp_path: Path) -> None:
    assert cli.main(["reproduce", "--robustness", "--draws", "1", "--workers", "1",
                     "--no-figures", "--out", str(tmp_path), "--set",
                     "plant.coupling.damping_n_s_m=50"]) == 0
    doc = json.loads((tmp_path / "robustness.json").read_text())
    assert doc["overrides"] == ["plant.coupling.damping_n_s_m=50"]
    assert doc["nominal"] != run_comparison(load_config())[0]  # the damped plant was run
    assert ("--spread 30 --set plant.coupling.damping_n_s_m=50` with gain set `default`"
            in (tmp_path / "robustness.md").read_text())
