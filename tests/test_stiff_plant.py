"""Stiff plants never diverge silently (ehs_rt/plant/stability.py): ``substeps: auto`` picks
the RK4 steps per period from the plant's fastest mode, an explicit count that is too few
is a ConfigError saying how many are needed, everywhere the count is used."""

from __future__ import annotations

import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import structlog

from ehs_rt import record as rec
from ehs_rt.apps.cli import main
from ehs_rt.apps.options import with_rate
from ehs_rt.config import DEFAULT_CONFIG_DIR, Config, ConfigError, load_config
from ehs_rt.config.schema import PlantConfig
from ehs_rt.control import layout
from ehs_rt.control.controllers import controller_vector
from ehs_rt.control.trajectory import trajectory_vector
from ehs_rt.drivers.can_backend import INPROCESS, make_bus
from ehs_rt.drivers.codec import FrameMap
from ehs_rt.drivers.simnode import SimNode
from ehs_rt.plant import stability
from ehs_rt.plant.params import initial_state, plant_vector
from ehs_rt.plant.stability import (
    STEP_MARGIN,
    rk4_amplification,
    stable_substeps,
    step_need,
    substeps_for,
    substeps_problem,
)
from ehs_rt.sim.kernel import run_closed_loop
from ehs_rt.sim.offline import open_loop, simulate
from ehs_rt.sim.sensors import sensor_table

RIGID_N_M = 1e7  # the coupling of issue 13: one step per 5 ms diverges, 20 fix it
DURATION_S = 10.0


def stiff(config: Config, substeps: int | str = "auto", stiffness_n_m: float = RIGID_N_M,
          rate_hz: float | None = None) -> Config:
    plant = replace(config.plant, substeps=substeps,
                    coupling=replace(config.plant.coupling, stiffness_n_m=stiffness_n_m))
    return with_rate(replace(config, plant=plant), rate_hz)


def positions(config: Config, substeps: int) -> np.ndarray:
    """y1, y2 of sine / pid with a fixed substep count, straight through the kernel (which
    takes any count: the check is simulate's, not the kernel's)."""
    tel = np.zeros((round(DURATION_S / config.period_s), rec.N_TEL))
    run_closed_loop(plant_vector(config.plant), initial_state(config.plant),
                    controller_vector("pid", config.gains, config.plant.cylinders),
                    np.zeros(layout.N_CTRL_STATE),
                    trajectory_vector(config.cases["sine"].trajectory), config.period_s,
                    substeps, tel, sensor_table(config, "ideal"), False, 0)
    return tel[:, [rec.COL_POSITION1_M, rec.COL_POSITION2_M]]


# --- the criterion ---------------------------------------------------------------------------


def test_rk4_stability_region_on_the_axes():
    assert rk4_amplification(2 * math.sqrt(2) * 1j) == pytest.approx(1.0, abs=1e-12)
    assert rk4_amplification(2.7 * 1j) < 1.0 < rk4_amplification(2.9 * 1j)
    assert rk4_amplification(-2.78) < 1.0 < rk4_amplification(-2.79)


def test_an_undamped_mode_gets_the_margin():
    # 707 rad/s at 5 ms: h ω = 3.54, stable from 2 steps (1.77 < 2√2), and with the factor 4
    # margin from 5 (4 * 0.71 = 2.83 is just inside; 4 * 0.88 is not).
    omega = np.array([707j, -707j])
    assert stable_substeps(omega, 0.005, margin=1.0) == 2
    assert STEP_MARGIN == 4.0
    assert stable_substeps(omega, 0.005) == 5
    assert stable_substeps(np.array([]), 0.005) == 1


def test_a_growing_mode_is_the_plant_s_own():
    # A real eigenvalue > 0 is not an integrator instability: no substeps for it.
    assert stable_substeps(np.array([15.8, -15.8]), 0.005) == 1


# --- the plant -------------------------------------------------------------------------------


@pytest.mark.parametrize("rate_hz", [100.0, 200.0, 1000.0])
def test_the_default_plant_needs_one_step(config: Config, rate_hz: float):
    assert config.plant.substeps == "auto"
    assert substeps_for(config.plant, 1.0 / rate_hz) == 1


def test_the_fastest_mode_of_the_rigid_coupling(config: Config):
    need = step_need(stiff(config).plant, 0.005)
    # sqrt(2 (k_c + hydraulic stiffness) / m) = sqrt(2 * 1e7 / 40) = 707 rad/s
    assert need.fastest_rad_s == pytest.approx(math.sqrt(2 * RIGID_N_M / 40.0), rel=2e-3)
    assert (need.stable_from, need.needed) == (2, 5)


def test_auto_picks_more_steps_and_matches_the_reference(config: Config):
    cfg = stiff(config)
    n = substeps_for(cfg.plant, cfg.period_s)
    assert n == 5
    # One step per period is what issue 13 saw: the rods run into the end stops.
    assert np.abs(positions(cfg, 1)).max() >= 1.5
    auto = positions(cfg, n)
    reference = positions(cfg, 100)
    assert np.abs(auto - reference).max() < 1e-8
    # ... and simulate() itself takes auto's count (the same run, to the bit).
    run = simulate(cfg, "sine", "pid", DURATION_S).telemetry
    np.testing.assert_array_equal(run[:, [rec.COL_POSITION1_M, rec.COL_POSITION2_M]], auto)


def test_auto_matches_the_reference_in_the_tables(config: Config):
    # The per-window errors of Tables II/III, square wave with the force adjustment (the
    # harshest case for the ringing difference mode).
    cfg = stiff(config)
    auto = simulate(cfg, "square", "pid_rise").metrics(cfg.runtime.windows_s)
    reference = simulate(stiff(config, 100), "square", "pid_rise").metrics(
        cfg.runtime.windows_s)
    for key in ("sync_error_max_m", "tracking_error_max_m"):
        for window, value in reference[key].items():
            # 1.5 %: the sync error here is 2.2 µm, and 1.5 % of it (33 nm) is far below the
            # frame map's 1 µm; the 5 substeps are 1.1 % off with the tracking3 observer.
            assert auto[key][window] == pytest.approx(value, rel=1.5e-2), (key, window)


def test_auto_logs_its_choice(config: Config):
    cfg = stiff(config, stiffness_n_m=1.1e7)  # a plant no other test chose for (logged once)
    with structlog.testing.capture_logs() as logs:
        n = substeps_for(cfg.plant, cfg.period_s)
        substeps_for(cfg.plant, cfg.period_s)
    assert logs == [{"event": "plant_substeps", "log_level": "info", "substeps": n,
                     "period_ms": 5.0, "fastest_mode_rad_s": pytest.approx(741.7, abs=1),
                     "coupling_stiffness_n_m": 1.1e7, "stable_from": 2}]


def test_auto_on_the_default_plant_logs_nothing(config: Config):
    with structlog.testing.capture_logs() as logs:
        assert substeps_for(config.plant, config.period_s) == 1
    assert logs == []


# --- an explicit count -------------------------------------------------------------------------


def test_one_step_is_refused_with_the_count_needed(config: Config):
    cfg = stiff(config, 1)
    file = Path(config.directory) / "plant.yaml"
    with pytest.raises(ConfigError) as err:
        simulate(cfg, "sine", "pid")
    assert err.value.problems == [
        f"{file}: substeps: 1 RK4 step per 5 ms period is unstable for this plant (fastest "
        "mode 707 rad/s, coupling stiffness 1e7 N/m); needs at least 5, or substeps: auto"]


def test_a_stable_count_inside_the_margin_is_refused(config: Config):
    problem = substeps_problem(stiff(config, 2).plant, 0.005)
    assert problem.startswith("plant.yaml: substeps: 2 RK4 steps per 5 ms period are within "
                              "a factor 4 of RK4's stability limit")
    assert problem.endswith("needs at least 5, or substeps: auto")


def test_enough_steps_are_taken_as_written(config: Config):
    assert substeps_for(stiff(config, 5).plant, 0.005) == 5
    assert substeps_for(stiff(config, 7).plant, 0.005) == 7
    assert substeps_for(replace(config.plant, substeps=3), config.period_s) == 3


def test_the_rate_decides(config: Config):
    # Two steps are plenty at 1000 Hz and too few at 200 Hz; --rate goes through the same check.
    assert substeps_for(stiff(config, 2, rate_hz=1000.0).plant, 0.001) == 2
    with pytest.raises(ConfigError, match="needs at least 10"):
        simulate(stiff(config, 2, rate_hz=100.0), "sine", "pid", 0.1)


def test_a_plant_too_stiff_for_any_count(config: Config):
    cfg = stiff(config, stiffness_n_m=1e15)
    with pytest.raises(ConfigError, match="needs more than 10000 RK4 steps per 5 ms period"):
        substeps_for(cfg.plant, cfg.period_s)


def test_a_perturbed_parameter_vector_is_checked(config: Config):
    # tune and robustness pass the packed (maybe perturbed) vector: that is what integrates.
    p = plant_vector(config.plant)
    p[stability.pm.COUPLING_STIFFNESS_N_M] = RIGID_N_M
    assert substeps_for(config.plant, config.period_s, p) == 5
    with pytest.raises(ConfigError, match="needs at least 5"):
        simulate(replace(config, plant=replace(config.plant, substeps=1)), "sine", "pid",
                 plant_vec=p)


def test_open_loop_resolves_or_takes_the_count(config: Config):
    plant: PlantConfig = stiff(config).plant
    commands = np.full((20, 2), 1.0)
    np.testing.assert_array_equal(open_loop(plant, commands, 0.005),
                                  open_loop(plant, commands, 0.005, 5))


# --- the sim node and check-config ---------------------------------------------------------------


def test_the_sim_node_uses_the_same_check(config: Config):
    frame_map = FrameMap(config.dbc_path)
    bus = make_bus(INPROCESS, "stiff-plant-test")
    try:
        node = SimNode(bus, frame_map, stiff(config).plant, config.hardware.sim_node, 0.005)
        assert node.substeps == 5
        with pytest.raises(ConfigError, match="needs at least 5, or substeps: auto"):
            SimNode(bus, frame_map, stiff(config, 1).plant, config.hardware.sim_node, 0.005)
    finally:
        bus.shutdown()


def _stiff_config_dir(tmp_path: Path, substeps: str) -> Path:
    target = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, target)
    plant = target / "plant.yaml"
    text = plant.read_text()
    assert "stiffness_n_m: 1.0e5" in text and "\nsubsteps: auto" in text
    plant.write_text(text.replace("stiffness_n_m: 1.0e5", "stiffness_n_m: 1.0e7")
                     .replace("\nsubsteps: auto", f"\nsubsteps: {substeps}"))
    return target


def test_check_config_reports_too_few_steps(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    target = _stiff_config_dir(tmp_path, "1")
    assert main(["check-config", str(target)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [f"{target / 'plant.yaml'}: substeps: 1 RK4 step per 5 ms period is unstable "
                   "for this plant (fastest mode 707 rad/s, coupling stiffness 1e7 N/m); needs "
                   "at least 5, or substeps: auto", "1 problem(s)"]
    load_config(target)  # the file itself is well-formed: the rate makes the count too few


def test_check_config_takes_auto_for_a_stiff_plant(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]):
    assert main(["check-config", str(_stiff_config_dir(tmp_path, "auto"))]) == 0
    assert capsys.readouterr().out == "ok\n"


def test_simulate_command_refuses_too_few_steps(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]):
    target = _stiff_config_dir(tmp_path, "2")
    assert main(["simulate", "--config", str(target), "--duration", "0.1"]) == 2
    assert "needs at least 5, or substeps: auto" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["run", "--backend", "virtual", "--lockstep", "--duration", "0.05", "--quiet"],
    ["run", "--backend", "virtual", "--lockstep", "--duration", "0.05", "--quiet",
     "--rate", "100"],
    ["sim-node", "--interface", "virtual", "--channel", "stiff-plant-cli", "--duration", "0.05"],
])
def test_the_loop_and_the_sim_node_refuse_too_few_steps(tmp_path: Path, argv: list[str],
                                                        capsys: pytest.CaptureFixture[str]):
    # Five steps are enough at 200 Hz: with --rate 100 Hz the same file needs 10.
    target = _stiff_config_dir(tmp_path, "1" if "--rate" not in argv else "5")
    assert main([*argv, "--config", str(target)]) == 2
    err = capsys.readouterr().err
    needed = 10 if "--rate" in argv else 5
    assert f"{target / 'plant.yaml'}: substeps: " in err
    assert f"needs at least {needed}, or substeps: auto" in err


def test_the_loop_runs_a_stiff_plant_on_auto(tmp_path: Path):
    target = _stiff_config_dir(tmp_path, "auto")
    assert main(["run", "--config", str(target), "--backend", "virtual", "--lockstep",
                 "--duration", "0.05", "--quiet"]) == 0
