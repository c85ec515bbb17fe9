"""``ehs-rt identify`` (issue 16, item 6): the plant fitted to runs of simulated plants that
differ from Table I, with the sim node's sensor noise and the frames' resolution; the fitted
config directory loads and tunes like the true plant's."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from ehs_rt.apps import cli
from ehs_rt.config import cylinder2_share, load_config

pytest.importorskip("scipy")

NOISE = ("hardware.sim_node.position_noise_m=2e-6", "hardware.sim_node.pressure_noise_pa=2e4",
         "hardware.sim_node.force_noise_n=1.0")
PLANTS = {
    # Unequal wear: more damping, softer oil and more leakage on one side, a weaker valve and
    # more friction on the other.
    "wear": ("plant.cylinder1.viscous_damping_n_s_m=200", "plant.cylinder1.bulk_modulus_pa=1.2e8",
             "plant.cylinder1.leakage_m5_n_s=2e-11", "plant.cylinder2.valve_gain=2.2e-8",
             "plant.cylinder2.coulomb_friction_n=25"),
    # Another load between the rods: softer, with damping, and a softer cylinder 2.
    "coupling": ("plant.coupling.stiffness_n_m=3e4", "plant.coupling.damping_n_s_m=200",
                 "plant.cylinder2.bulk_modulus_pa=1.0e8"),
}


def _sets(values: tuple[str, ...]) -> list[str]:
    return [arg for value in values for arg in ("--set", value)]


def _true_values(name: str) -> dict:
    plant = load_config(overrides=PLANTS[name]).plant
    return {"cylinder1": plant.cylinders[0], "cylinder2": plant.cylinders[1],
            "coupling": plant.coupling}


@pytest.fixture(scope="module")
def identified(tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    """Per plant: the sine and square runs simulated through the frame map, identified."""
    out = {}
    for name, plant in PLANTS.items():
        work = tmp_path_factory.mktemp(f"identify-{name}")
        runs = []
        for case in ("sine", "square"):
            run = work / f"{case}.npz"
            assert cli.main(["simulate", "--case", case, "--sensors", "frame_map",
                             *_sets(NOISE + plant), "--out", str(run)]) == 0
            runs.append(str(run))
        assert cli.main(["identify", *runs, "--out", str(work / "rig")]) == 0
        out[name] = (work / "rig", json.loads((work / "rig" / "identify.json").read_text()))
    return out


@pytest.mark.parametrize("name", PLANTS)
def test_identify_recovers_the_plant_within_the_bounds(identified, name):
    rig, fit = identified[name]
    truth = _true_values(name)
    errors = {}
    for cyl in ("cylinder1", "cylinder2"):
        for key, bound in (("valve_gain", 0.10), ("viscous_damping_n_s_m", 0.10),
                           ("bulk_modulus_pa", 0.20)):
            true = getattr(truth[cyl], key)
            got = fit[cyl][key]["value"]
            errors[f"{cyl}.{key}"] = got / true - 1
            assert fit[cyl][key]["determined"]
            assert abs(got / true - 1) <= bound, (cyl, key, got, true)
    k_true = truth["coupling"].stiffness_n_m
    k_got = fit["coupling"]["stiffness_n_m"]["value"]
    errors["coupling.stiffness_n_m"] = k_got / k_true - 1
    assert abs(k_got / k_true - 1) <= 0.10
    print(name, {k: f"{v:+.2%}" for k, v in errors.items()})
    # The written directory is the fitted plant, and loads.
    written = load_config(str(rig)).plant
    assert written.cylinders[0].valve_gain == pytest.approx(
        fit["cylinder1"]["valve_gain"]["value"], rel=1e-5)
    assert written.coupling.stiffness_n_m == pytest.approx(k_got, rel=1e-5)
    assert (rig / "identify.md").read_text().startswith("# Plant identification")
    assert (rig / "identify.png").stat().st_size > 10_000
    # The report gives the share `cylinder2_share: auto` takes on the fitted plant: the true
    # plant's (wear: 0.720, cylinder 2's weaker valve against cylinder 1's smaller leak).
    truth_config = load_config(overrides=PLANTS[name])
    true_share = cylinder2_share(replace(truth_config.gains.force_adjust,
                                         cylinder2_share="auto"), truth_config.plant.cylinders)
    found = re.search(r"cylinder2_share: auto` puts \*\*([0-9.]+)\*\*",
                      (rig / "identify.md").read_text())
    assert found and float(found.group(1)) == pytest.approx(true_share, abs=0.02)


def test_tuned_on_the_identified_plant_is_within_20_percent_on_the_true_plant(identified,
                                                                           tmp_path):
    rig, _ = identified["wear"]
    true = _sets(PLANTS["wear"])
    common = ["--samples", "64", "--seed", "3", "--workers", "1", "--no-figures", "--quiet",
              "--duration", "30", "--windows", "10-30"]
    assert cli.main(["tune", *true, *common, "--out", str(tmp_path / "true")]) == 0
    assert cli.main(["tune", "--config", str(rig), *common, "--out", str(tmp_path / "id")]) == 0
    sync = {}
    for which in ("true", "id"):
        metrics = tmp_path / f"{which}.json"
        gains = tmp_path / which / "tuned_sine_pid_rise.yaml"
        assert cli.main(["simulate", *true, "--gains", str(gains), "--duration", "30",
                         "--metrics-json", str(metrics)]) == 0
        sync[which] = json.loads(metrics.read_text())
    s_true = sync["true"]["sync_error_max_m"]["10-30"]
    s_id = sync["id"]["sync_error_max_m"]["10-30"]
    print(f"sync error on the true plant: tuned on it {s_true:.4g} m, tuned on the "
          f"identified plant {s_id:.4g} m ({s_id / s_true - 1:+.1%})")
    assert abs(s_id / s_true - 1) <= 0.20


def test_identify_reads_a_realtime_runs_telemetry(tmp_path):
    run_dir = tmp_path / "run"
    assert cli.main(["run", "--backend", "virtual", "--lockstep", "--duration", "20",
                     "--quiet", "--run-dir", str(run_dir)]) == 0
    assert cli.main(["identify", str(run_dir), "--out", str(tmp_path / "rig"),
                     "--no-figure"]) == 0
    fit = json.loads((tmp_path / "rig" / "identify.json").read_text())
    table1 = load_config().plant
    for i, cyl in enumerate(("cylinder1", "cylinder2")):
        assert fit[cyl]["valve_gain"]["value"] == pytest.approx(
            table1.cylinders[i].valve_gain, rel=0.10)
        assert fit[cyl]["viscous_damping_n_s_m"]["value"] == pytest.approx(
            table1.cylinders[i].viscous_damping_n_s_m, rel=0.10)


def test_identify_refuses_what_it_cannot_fit(tmp_path, capsys):
    assert cli.main(["identify", str(tmp_path / "nothing.npz"), "--out",
                     str(tmp_path / "a")]) == 2
    assert "nothing.npz: no such file or directory" in capsys.readouterr().err
    short = tmp_path / "short.npz"
    assert cli.main(["simulate", "--duration", "3", "--out", str(short)]) == 0
    assert cli.main(["identify", str(short), "--out", str(tmp_path / "b")]) == 2
    assert "no stretch of at least 5 s" in capsys.readouterr().err
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "plant.yaml").write_text("x: 1\n")
    long = tmp_path / "long.npz"
    assert cli.main(["simulate", "--duration", "12", "--out", str(long)]) == 0
    assert cli.main(["identify", str(long), "--out", str(taken)]) == 2
    assert "exists and is not empty (--force replaces it)" in capsys.readouterr().err
    assert cli.main(["identify", str(long), "--out", str(tmp_path / "c"),
                     "--cutoff-hz", "150"]) == 2
    assert "between 0 and the Nyquist frequency of the run, 100 Hz" in capsys.readouterr().err


def test_a_rig_without_coupling_is_identified_as_one_and_noise_keeps_the_base(tmp_path):
    """Zero is a value like any other: with no load between the rods the load cell reads 0
    whatever y1 - y2 does, and k_c is fitted as 0 against the base's 1e5 N/m. A term the
    data leaves open (the coupling's damping: 0 ± its noise) keeps the base value."""
    run = tmp_path / "apart.npz"
    assert cli.main(["simulate", "--duration", "20", "--sensors", "frame_map",
                     "--set", "plant.coupling.stiffness_n_m=0", "--out", str(run)]) == 0
    assert cli.main(["identify", str(run), "--out", str(tmp_path / "rig"),
                     "--no-figure"]) == 0
    fit = json.loads((tmp_path / "rig" / "identify.json").read_text())
    written = yaml.safe_load((tmp_path / "rig" / "plant.yaml").read_text())
    stiffness = fit["coupling"]["stiffness_n_m"]
    assert stiffness["determined"] and abs(stiffness["value"]) < 10.0, stiffness
    assert written["coupling"]["stiffness_n_m"] == pytest.approx(max(stiffness["value"], 0),
                                                                 abs=1e-3)
    damping = fit["coupling"]["damping_n_s_m"]
    assert not damping["determined"]
    assert written["coupling"]["damping_n_s_m"] == damping["base"] == 0.0
    assert any("damping_n_s_m" in note for note in fit["notes"])
