"""The ``ehs-rt`` command: check-config and simulate, in-process and as a real process."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ehs_rt.apps.cli import main
from ehs_rt.config import DEFAULT_CONFIG_DIR, check_directory

TELEMETRY_ARRAYS = (
    "time_s", "reference_m", "position1_m", "position2_m", "velocity1_m_s", "velocity2_m_s",
    "p1_cyl1_pa", "p2_cyl1_pa", "p1_cyl2_pa", "p2_cyl2_pa",
    "internal_force_n", "command1_v", "command2_v",
)


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """``python -m ehs_rt.apps.cli ARGS`` as a separate process, for the real exit code."""
    return subprocess.run([sys.executable, "-m", "ehs_rt.apps.cli", *args], capture_output=True,
                          text=True, timeout=120, check=False)


@pytest.fixture
def broken(tmp_path: Path) -> Path:
    """A copy of the config directory with three problems in two files (the mass is shared)."""
    target = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, target)
    plant = target / "plant.yaml"
    plant.write_text(plant.read_text()
                     .replace("mass_kg: 40.0", "mass_kg: 0.0")
                     .replace("leakage_m5_n_s: 40.0e-12", "leakage_m5_n_s: -4.0e-11"))
    runtime = target / "runtime.yaml"
    runtime.write_text(runtime.read_text().replace("[10.0, 30.0]", "[30.0, 10.0]"))
    return target


# --- check-config ------------------------------------------------------------------------


def test_check_config_default_prints_ok(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config"]) == 0
    out, err = capsys.readouterr()
    assert out == "ok\n"
    # Nothing on stderr, but what a cold numba cache compiles (jit_cache.CompileNotice).
    assert err == "" or err.startswith("compiling the numba kernels (first run only"), err


def test_check_config_explicit_dir_prints_ok(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(DEFAULT_CONFIG_DIR)]) == 0
    assert capsys.readouterr().out == "ok\n"


def test_check_config_broken_prints_every_problem(broken: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    expected = check_directory(broken)
    assert len(expected) == 3  # the shared mass (once), leakage, window
    assert main(["check-config", str(broken)]) != 0
    out, err = capsys.readouterr()
    assert "ok" not in out
    lines = err.splitlines()
    for problem in expected:
        assert problem in lines
    plant, runtime = broken / "plant.yaml", broken / "runtime.yaml"
    assert f"{plant}: shared.mass_kg: expected a number > 0, got 0.0" in lines
    assert lines.count(f"{plant}: shared.mass_kg: expected a number > 0, got 0.0") == 1
    assert not any("cylinder1.mass_kg" in line or "cylinder2.mass_kg" in line for line in lines)
    assert f"{plant}: cylinder2.leakage_m5_n_s: expected a number >= 0, got -4e-11" in lines
    assert any(line.startswith(f"{runtime}: windows_s[1]: expected [start_s, end_s]")
               for line in lines)
    assert lines[-1] == "3 problem(s)"
    assert "Traceback" not in err


def test_check_config_reports_bad_gain_sets_besides_default(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, target)
    paper = target / "gains" / "paper.yaml"
    paper.write_text(paper.read_text().replace("source: hydraulic", "source: strain_gauge"))
    assert main(["check-config", str(target)]) != 0
    err = capsys.readouterr().err
    assert (f"{paper}: force_adjust.source: expected one of blended, coupling, hydraulic, "
            "acceleration") in err


def test_check_config_missing_dir(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(tmp_path / "nowhere")]) != 0
    out, err = capsys.readouterr()
    assert out == ""
    assert f"{tmp_path / 'nowhere'}: not a config directory" in err


def test_check_config_invalid_yaml(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, target)
    (target / "cases.yaml").write_text("sine: {trajectory: [\n")
    assert main(["check-config", str(target)]) == 2
    assert f"{target / 'cases.yaml'}: not valid YAML" in capsys.readouterr().err


def test_check_config_exit_codes_of_the_real_process(broken: Path) -> None:
    ok = run_cli("check-config")
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.strip() == "ok"
    bad = run_cli("check-config", str(broken))
    assert bad.returncode == 2  # as run's refusal of the same config
    assert bad.stdout == ""
    assert "Traceback" not in bad.stderr
    for problem in check_directory(broken):
        assert problem in bad.stderr.splitlines()


# --- simulate ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sine_pid(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One 2 s run of the sine case with plain PID, through the command."""
    out = tmp_path_factory.mktemp("simulate")
    npz, metrics = out / "X.npz", out / "M.json"
    code = main(["simulate", "--case", "sine", "--controller", "pid", "--duration", "2",
                 "--out", str(npz), "--metrics-json", str(metrics)])
    with np.load(npz) as data:
        arrays = {name: data[name] for name in data.files}
    return {"code": code, "arrays": arrays, "metrics": json.loads(metrics.read_text())}


def test_simulate_exit_code_and_stdout(tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["simulate", "--case", "sine", "--controller", "pid", "--duration", "2",
                 "--out", str(tmp_path / "X.npz")])
    assert code == 0
    out = capsys.readouterr().out
    assert "case sine, controller pid, gains default, 400 periods of 5 ms" in out
    # The run ends inside the first window: labelled with the part of it that ran.
    assert "0-2 s (of 0-10)" in out
    assert "10-30" not in out
    assert f"telemetry written to {tmp_path / 'X.npz'}" in out


def test_simulate_npz_has_the_telemetry(sine_pid: dict) -> None:
    assert sine_pid["code"] == 0
    arrays = sine_pid["arrays"]
    for name in TELEMETRY_ARRAYS:
        assert name in arrays, name
        assert arrays[name].shape == (400,), name
        assert np.all(np.isfinite(arrays[name])), name
    time = arrays["time_s"]
    assert time[0] == 0.0
    np.testing.assert_allclose(np.diff(time), 0.005, rtol=1e-9)
    assert time[-1] == pytest.approx(1.995)
    np.testing.assert_allclose(arrays["reference_m"], np.sin(time), atol=1e-9)
    assert str(arrays["case"]) == "sine"
    assert str(arrays["controller"]) == "pid"
    assert str(arrays["gains"]) == "default"
    # the pressures stay physical
    for name in ("p1_cyl1_pa", "p2_cyl1_pa", "p1_cyl2_pa", "p2_cyl2_pa"):
        assert np.all(arrays[name] >= -1.0) and np.all(arrays[name] <= 7e6 + 1.0), name
    # plain PID: no internal-force adjustment
    if "force_adjust_v" in arrays:
        assert np.all(arrays["force_adjust_v"] == 0.0)


def test_simulate_metrics_match_the_npz(sine_pid: dict) -> None:
    metrics, arrays = sine_pid["metrics"], sine_pid["arrays"]
    assert set(metrics) == {"sync_error_max_m", "tracking_error_max_m"}
    # 2 s cover only the first evaluation window
    assert list(metrics["sync_error_max_m"]) == ["0-10"]
    assert list(metrics["tracking_error_max_m"]) == ["0-10"]
    y1, y2, r = arrays["position1_m"], arrays["position2_m"], arrays["reference_m"]
    sync = float(np.max(np.abs(y1 - y2)))
    track = float(max(np.max(np.abs(r - y1)), np.max(np.abs(r - y2))))
    assert metrics["sync_error_max_m"]["0-10"] == pytest.approx(sync, rel=1e-12, abs=0.0)
    assert metrics["tracking_error_max_m"]["0-10"] == pytest.approx(track, rel=1e-12, abs=0.0)
    assert 0.0 < sync < track


def test_simulate_unknown_case(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["simulate", "--case", "triangle", "--controller", "pid", "--duration", "1"])
    assert code != 0
    err = capsys.readouterr().err
    assert "unknown case 'triangle'" in err
    assert "sine" in err and "square" in err
    assert "Traceback" not in err


def test_simulate_unknown_case_real_process() -> None:
    proc = run_cli("simulate", "--case", "triangle", "--duration", "0.1")
    assert proc.returncode != 0
    assert "unknown case 'triangle'; known: sine, square" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_simulate_unknown_controller_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["simulate", "--controller", "lqr"])
    assert info.value.code == 2
    assert "pid_rise" in capsys.readouterr().err


def test_simulate_with_paper_gains(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    metrics = tmp_path / "M.json"
    code = main(["simulate", "--case", "square", "--controller", "pid_rise", "--duration", "1",
                 "--gains", str(DEFAULT_CONFIG_DIR / "gains" / "paper.yaml"),
                 "--metrics-json", str(metrics)])
    assert code == 0
    assert "gains paper" in capsys.readouterr().out
    values = json.loads(metrics.read_text())
    assert list(values["sync_error_max_m"]) == ["0-10"]
    assert np.isfinite(values["sync_error_max_m"]["0-10"])


def test_simulate_with_relative_gains_path(monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(DEFAULT_CONFIG_DIR.parent)
    code = main(["simulate", "--case", "sine", "--controller", "pid", "--duration", "0.5",
                 "--gains", "config/gains/paper.yaml"])
    assert code == 0
    assert "gains paper" in capsys.readouterr().out


def test_simulate_with_broken_config(broken: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["simulate", "--config", str(broken), "--case", "sine", "--duration", "1"])
    assert code != 0
    err = capsys.readouterr().err
    assert f"{broken / 'plant.yaml'}: shared.mass_kg: expected a number > 0, got 0.0" in err
    assert "cylinder1.mass_kg" not in err and "cylinder2.mass_kg" not in err
    assert "Traceback" not in err


def test_simulate_with_missing_gains_file(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "none.yaml"
    assert main(["simulate", "--gains", str(missing), "--duration", "1"]) != 0
    assert f"{missing}: file not found" in capsys.readouterr().err


def test_run_and_check_config_refuse_a_bad_config_with_the_same_status(broken: Path) -> None:
    checked = run_cli("check-config", str(broken))
    ran = run_cli("run", "--config", str(broken), "--backend", "virtual", "--lockstep",
                  "--duration", "0.1", "--quiet")
    assert checked.returncode == ran.returncode == 2, (checked.stderr, ran.stderr)


def test_check_config_shows_no_library_warning_for_a_dbc_defect(tmp_path: Path) -> None:
    """Two messages on one ID: the frame map's own problem, without cantools' "Overwriting
    message" lines (its logging warning, printed by Python when nothing handles it)."""
    target = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, target)
    dbc = target / "ehs.dbc"
    text = dbc.read_text()
    assert "BO_ 386 AXIS2_POSITION" in text
    dbc.write_text(text.replace("BO_ 386 AXIS2_POSITION", "BO_ 385 AXIS2_POSITION"))
    result = run_cli("check-config", str(target))
    assert result.returncode == 2
    assert "messages AXIS1_POSITION and AXIS2_POSITION share the number 0x181" in result.stderr
    assert "Overwriting" not in result.stderr + result.stdout


def test_version() -> None:
    result = run_cli("--version")
    assert result.returncode == 0
    project = Path(__file__).resolve().parents[1] / "pyproject.toml"
    version = next(line.split('"')[1] for line in project.read_text().splitlines()
                   if line.startswith("version = "))
    assert result.stdout.strip() == f"ehs-rt {version}"


def _options(parser, name: str = "ehs-rt"):
    """(command, its parser, action) of every option of ``parser`` and its subcommands."""
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _options(sub, sub_name)
        elif action.option_strings and not isinstance(action, (argparse._HelpAction,
                                                                argparse._VersionAction)):
            yield name, parser, action


def test_every_option_has_help_and_shows_its_default() -> None:
    from ehs_rt.apps.cli import build_parser

    checked = 0
    for command, parser, action in _options(build_parser()):
        option = f"ehs-rt {command} {action.option_strings[0]}"
        assert action.help, f"{option}: no help text"
        if action.default not in (None, False, []):
            shown = parser._get_formatter()._expand_help(action)
            assert "default" in shown, f"{option}: {shown}"
            checked += 1
    assert checked >= 15


def test_a_window_the_run_fills_is_not_labelled_as_cut():
    """A 50 s run's last row is at 49.995 s: its rows cover 30-50 s whole, and the table
    must not say otherwise (it once printed '30-50 s (of 30-50)')."""
    from ehs_rt.apps.options import format_window_table

    metrics = {"sync_error_max_m": {"0-10": 1e-4, "30-50": 4e-5},
               "tracking_error_max_m": {"0-10": 0.1, "30-50": 0.04}}
    full = format_window_table(metrics, end_s=49.995 + 0.005)
    assert "30-50 s " in full and "(of" not in full
    cut = format_window_table(metrics, end_s=41.0)
    assert "30-41 s (of 30-50)" in cut and "0-10 s " in cut
