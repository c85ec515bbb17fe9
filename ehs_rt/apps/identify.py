"""``ehs-rt identify RUN [RUN ...] --out DIR``: the plant's parameters fitted to a rig's own
recording, written as a config directory that ``ehs-rt tune --config DIR`` tunes for.

RUN is what ``ehs-rt plot`` reads (a run directory, its telemetry file, or the ``.npz`` of
``run``/``simulate --out``): positions, the four chamber pressures, the load cell and the
valve commands of every cycle. The geometry comes from the base config (``--config``): the
areas, volumes, mass, supply and return pressure, the friction velocity and the valve limit
are data-sheet values an engineer enters; what wears, leaks and varies from rig to rig is
fitted, per cylinder, by linear least squares on the model's own equations
(``ehs_rt/plant/model.py``), each of which is linear in its unknowns:

* the force balance, m ÿ = A1 P1 - A2 P2 - B ẏ - A_f tanh(ẏ / v_f) - f ∓ F_c, with F_c the
  load cell's: the viscous damping B, the Coulomb friction A_f and a constant load f;
* the flow balance of each chamber, A1 ẏ = g q1(u, P) - C_l P_L - (V1 / β) Ṗ1 (and the rod
  side's): the valve gain g, the leakage C_l and the bulk modulus β;
* the coupling, F_c = k_c (y1 - y2) + c_c (ẏ1 - ẏ2).

Derivatives are differences of the samples (ÿ and ẏ central at the sample, Ṗ and the flows
over the period, where the valve command held: the equation exact to O(T²)). Sensor noise in
a differentiated regressor biases its coefficient toward zero (2e4 Pa of pressure noise put
β 3.9x too high without the filter: docs/commissioning.md), so every regressor and every
left-hand side is low-passed by the same zero-phase filter (``--cutoff-hz``, 5 Hz by
default) before the fit: a linear equation holds for the filtered columns as for the raw
ones, and the noise is cut by the bandwidth ratio.

A parameter's ± is two standard errors of its least squares estimate, with the residual's
degrees of freedom those of the filtered data (2 × cutoff × duration), and each equation's
residual is given relative to its left-hand side. A parameter the run does not excite (no
motion, a valve that never opened) has a wide ±: the report says so; no value is written
that the data did not determine.

Written into DIR: the base config directory with plant.yaml replaced by the fitted plant
(each fitted value per cylinder, its ± in a comment), ``identify.json`` (values, ±, base
values, residuals), ``identify.md`` and ``identify.png`` (model vs measurement per equation).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import yaml

from ehs_rt.apps.options import add_config_args, config_from_args
from ehs_rt.apps.runfile import RunData, RunFileError, load_run
from ehs_rt.config import cylinder2_share, load_config
from ehs_rt.config.schema import Config, CylinderParams, PlantConfig

if TYPE_CHECKING:  # scipy and matplotlib are extras: imported where used
    from matplotlib.figure import Figure

DEFAULT_CUTOFF_HZ = 5.0
FILTER_ORDER = 4
# Rows dropped at each end of a segment: the zero-phase filter's transient (its edges are
# padded, but a segment's start after a gap is not a steady state).
EDGE_S = 1.0
FIGURE_WINDOW_S = 20.0  # of the first stretch, per panel
MIN_SEGMENT_S = 5.0  # shorter stretches of finite rows are not used
END_STOP_MARGIN_M = 0.005  # rows with a rod this close to an end stop: the stop's force
# A parameter whose ± exceeds this share of its value (or of the base value, if larger) is
# reported as not determined by the run, and its base value is kept.
MAX_RELATIVE_UNCERTAINTY = 0.5

FITTED = ("valve_gain", "viscous_damping_n_s_m", "bulk_modulus_pa", "leakage_m5_n_s",
          "coulomb_friction_n", "disturbance_constant_n")
UNITS = {"valve_gain": "m^4/(s V sqrt(N))", "viscous_damping_n_s_m": "N s/m",
         "bulk_modulus_pa": "Pa", "leakage_m5_n_s": "m^5/(N s)", "coulomb_friction_n": "N",
         "disturbance_constant_n": "N", "stiffness_n_m": "N/m", "damping_n_s_m": "N s/m"}
# Parameters that are positive by their nature: a fit that says otherwise is not determined.
POSITIVE = {"valve_gain", "bulk_modulus_pa"}


class IdentifyError(ValueError):
    """The runs cannot be fitted: a message that says what is missing."""


@dataclass
class Estimate:
    value: float
    plus_minus: float  # two standard errors
    base: float  # the base config's value
    determined: bool = True

    @property
    def relative_uncertainty(self) -> float:
        """The ± over the larger of the value and the base value: a parameter that is zero
        on this rig (no coupling) is determined when its ± is small against the base's."""
        scale = max(abs(self.value), abs(self.base) if math.isfinite(self.base) else 0.0)
        return abs(self.plus_minus) / scale if scale else math.inf

    def as_dict(self) -> dict:
        return {"value": self.value, "plus_minus": self.plus_minus, "base": self.base,
                "determined": self.determined}


@dataclass
class EquationFit:
    """One least squares problem: its estimates, the fitted and measured left-hand side."""

    name: str
    estimates: dict[str, Estimate]
    measured: np.ndarray
    model: np.ndarray
    time_s: np.ndarray
    first_rows: int  # rows of the first block (one stretch of one run; the cap side's)

    @property
    def relative_residual(self) -> float:
        scale = float(np.sqrt(np.mean(self.measured ** 2)))
        return float(np.sqrt(np.mean((self.measured - self.model) ** 2)) / scale) if scale \
            else math.nan


@dataclass
class Identification:
    cylinders: tuple[dict[str, Estimate], dict[str, Estimate]]
    coupling: dict[str, Estimate]
    fits: list[EquationFit]
    rows_used: int
    duration_s: float
    cutoff_hz: float
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "cylinder1": {k: e.as_dict() for k, e in self.cylinders[0].items()},
            "cylinder2": {k: e.as_dict() for k, e in self.cylinders[1].items()},
            "coupling": {k: e.as_dict() for k, e in self.coupling.items()},
            "residuals": {f.name: f.relative_residual for f in self.fits},
            "rows_used": self.rows_used, "duration_s": self.duration_s,
            "cutoff_hz": self.cutoff_hz, "notes": self.notes,
        }


# --- the fit (pure: arrays in, estimates out) ------------------------------------------------

@dataclass
class _Rows:
    """The regressors and left-hand sides of one equation, gathered over segments."""

    names: tuple[str, ...]
    blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)

    def add(self, x: np.ndarray, lhs: np.ndarray, time_s: np.ndarray) -> None:
        self.blocks.append((x, lhs, time_s))


def _segments(finite: np.ndarray, min_rows: int) -> list[tuple[int, int]]:
    """[start, stop) of the runs of True in ``finite`` at least ``min_rows`` long."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], finite.astype(np.int8), [0]))))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)
            if b - a >= min_rows]


def _flows(u_v: np.ndarray, p1_pa: np.ndarray, p2_pa: np.ndarray, cyl: CylinderParams
           ) -> tuple[np.ndarray, np.ndarray]:
    """The orifice flows per unit valve gain (model.py's _orifice_flows / g)."""
    ps, pr = cyl.supply_pressure_pa, cyl.return_pressure_pa
    forward = u_v >= 0.0
    q1 = u_v * np.sqrt(np.maximum(np.where(forward, ps - p1_pa, p1_pa - pr), 0.0))
    q2 = u_v * np.sqrt(np.maximum(np.where(forward, p2_pa - pr, ps - p2_pa), 0.0))
    return q1, q2


def _least_squares(rows: _Rows, name: str, lowpass, dof_per_row: float,
                   base: dict[str, float], edge: int) -> EquationFit:
    kept = slice(edge, -edge if edge else None)  # the filter's transients cut off
    x = np.vstack([lowpass(b[0])[kept] for b in rows.blocks])
    lhs = np.concatenate([lowpass(b[1][:, None])[kept, 0] for b in rows.blocks])
    time_s = np.concatenate([b[2][kept] for b in rows.blocks])
    scale = np.abs(x).max(axis=0)
    scale[scale == 0.0] = 1.0
    xs = x / scale
    theta, *_ = np.linalg.lstsq(xs, lhs, rcond=None)
    model = xs @ theta
    n, k = xs.shape
    dof = max(n * dof_per_row - k, 1.0)
    sigma2 = float(np.sum((lhs - model) ** 2)) / dof
    try:
        cov = sigma2 * np.linalg.inv(xs.T @ xs) * (n / max(n * dof_per_row, 1.0))
        se = np.sqrt(np.maximum(np.diag(cov), 0.0)) / scale
    except np.linalg.LinAlgError:
        se = np.full(k, math.inf)
    theta = theta / scale
    estimates = {p: Estimate(float(theta[j]), float(2.0 * se[j]), base.get(p, math.nan))
                 for j, p in enumerate(rows.names)}
    return EquationFit(name, estimates, lhs, model, time_s,
                       len(rows.blocks[0][1]) - 2 * edge)


def fit_plant(runs: list[dict[str, np.ndarray]], period_s: float, plant: PlantConfig,
              cutoff_hz: float = DEFAULT_CUTOFF_HZ) -> Identification:
    """The fitted plant from ``runs`` (TEL columns by name, one period apart); IdentifyError
    if they hold too little to fit."""
    from scipy.signal import butter, sosfiltfilt  # the 'identify' extra: only this command

    nyquist_hz = 0.5 / period_s
    if not 0.0 < cutoff_hz < nyquist_hz:
        raise IdentifyError(f"--cutoff-hz {cutoff_hz:g}: must be between 0 and the Nyquist "
                            f"frequency of the run, {nyquist_hz:g} Hz")
    sos = butter(FILTER_ORDER, cutoff_hz / nyquist_hz, output="sos")

    def lowpass(a: np.ndarray) -> np.ndarray:
        return sosfiltfilt(sos, a, axis=0)

    cyls = plant.cylinders
    force_rows = [_Rows(("viscous_damping_n_s_m", "coulomb_friction_n",
                         "disturbance_constant_n")) for _ in cyls]
    flow_rows = [_Rows(("valve_gain", "leakage_m5_n_s", "inverse_bulk_modulus"))
                 for _ in cyls]
    coupling_rows = _Rows(("stiffness_n_m", "damping_n_s_m"))
    edge = round(EDGE_S / period_s)
    min_rows = max(round(MIN_SEGMENT_S / period_s), 2 * edge + 10)
    used = 0
    notes: list[str] = []
    t2 = period_s ** 2
    for run in runs:
        y = [run["position1_m"], run["position2_m"]]
        p = [(run["p1_cyl1_pa"], run["p2_cyl1_pa"]), (run["p1_cyl2_pa"], run["p2_cyl2_pa"])]
        u = [np.clip(run[f"command{i + 1}_v"], -c.valve_limit_v, c.valve_limit_v)
             for i, c in enumerate(cyls)]
        force = run["internal_force_n"]
        time_s = run["time_s"]
        finite = np.isfinite(np.column_stack([*y, *p[0], *p[1], *u, force]).sum(axis=1))
        for c, yy in zip(cyls, y, strict=True):
            finite &= (yy > c.stroke_min_m + END_STOP_MARGIN_M) & (
                yy < c.stroke_max_m - END_STOP_MARGIN_M)
        for a, b in _segments(finite, min_rows):
            used += b - a
            k = slice(a + 1, b - 1)  # central differences at the sample
            m = slice(a, b - 1)  # over the period from the sample
            v_c = [(yy[a + 2:b] - yy[a:b - 2]) / (2 * period_s) for yy in y]
            acc = [(yy[a + 2:b] - 2 * yy[a + 1:b - 1] + yy[a:b - 2]) / t2 for yy in y]
            coupling_rows.add(np.column_stack([y[0][k] - y[1][k], v_c[0] - v_c[1]]),
                              force[k], time_s[k])
            for i, c in enumerate(cyls):
                pa, pb = p[i]
                sign_c = -1.0 if i == 0 else 1.0
                # m ÿ - A1 P1 + A2 P2 - (∓F_c) = -B ẏ - A_f tanh(ẏ/v_f) - f
                lhs = c.mass_kg * acc[i] - c.area_cap_m2 * pa[k] + c.area_rod_m2 * pb[k] \
                    - sign_c * force[k]
                force_rows[i].add(np.column_stack([
                    -v_c[i], -np.tanh(v_c[i] / c.friction_velocity_m_s),
                    -np.ones_like(v_c[i])]), lhs, time_s[k])
                y_mid = 0.5 * (y[i][a + 1:b] + y[i][m])
                v_mid = (y[i][a + 1:b] - y[i][m]) / period_s
                pa_mid = 0.5 * (pa[a + 1:b] + pa[m])
                pb_mid = 0.5 * (pb[a + 1:b] + pb[m])
                q1, q2 = _flows(u[i][m], pa_mid, pb_mid, c)
                load_pa = pa_mid - pb_mid
                v1 = c.volume_cap_m3 + c.area_cap_m2 * y_mid
                v2 = c.volume_rod_m3 - c.area_rod_m2 * y_mid
                dpa = (pa[a + 1:b] - pa[m]) / period_s
                dpb = (pb[a + 1:b] - pb[m]) / period_s
                t_mid = 0.5 * (time_s[a + 1:b] + time_s[m])
                # A1 ẏ = g q1 - C_l P_L - (V1/β) Ṗ1;  -A2 ẏ = -g q2 + C_l P_L - (V2/β) Ṗ2
                flow_rows[i].add(np.column_stack([q1, -load_pa, -v1 * dpa]),
                                 c.area_cap_m2 * v_mid, t_mid)
                flow_rows[i].add(np.column_stack([-q2, load_pa, -v2 * dpb]),
                                 -c.area_rod_m2 * v_mid, t_mid)
    if not coupling_rows.blocks:
        raise IdentifyError(
            f"no stretch of at least {MIN_SEGMENT_S:g} s with every signal finite and both "
            "rods clear of their end stops: nothing to fit")
    dof_per_row = min(1.0, 2.0 * cutoff_hz * period_s)
    fits: list[EquationFit] = []
    cylinders: list[dict[str, Estimate]] = []
    for i, c in enumerate(cyls):
        base = {name: float(getattr(c, name)) for name in FITTED}
        forces = _least_squares(force_rows[i], f"cylinder{i + 1} force balance", lowpass,
                                dof_per_row, base, edge)
        flows = _least_squares(flow_rows[i], f"cylinder{i + 1} flow balance", lowpass,
                               dof_per_row, base, edge)
        inverse = flows.estimates.pop("inverse_bulk_modulus")
        beta = 1.0 / inverse.value if inverse.value else math.inf
        flows.estimates["bulk_modulus_pa"] = Estimate(
            beta, abs(beta * inverse.plus_minus / inverse.value) if inverse.value else math.inf,
            base["bulk_modulus_pa"])
        fits += [forces, flows]
        estimates = {**forces.estimates, **flows.estimates}
        for name, e in estimates.items():
            _judge(e, f"cylinder{i + 1} {name}", name in POSITIVE, notes)
        cylinders.append({name: estimates[name] for name in FITTED})
    coupling_base = {"stiffness_n_m": plant.coupling.stiffness_n_m,
                     "damping_n_s_m": plant.coupling.damping_n_s_m}
    coupling = _least_squares(coupling_rows, "coupling", lowpass, dof_per_row, coupling_base,
                              edge)
    fits.append(coupling)
    for name, e in coupling.estimates.items():
        _judge(e, f"coupling {name}", False, notes)
    return Identification((cylinders[0], cylinders[1]), coupling.estimates, fits, used,
                          used * period_s, cutoff_hz, notes)


def _judge(e: Estimate, what: str, positive: bool, notes: list[str]) -> None:
    """Mark ``e`` undetermined (its base value is written) when its ± is too wide, or the
    value is not positive where the physics needs it to be."""
    if e.relative_uncertainty > MAX_RELATIVE_UNCERTAINTY or (positive and e.value <= 0.0):
        e.determined = False
        why = ("agrees with the base value" if abs(e.value - e.base) <= abs(e.plus_minus)
               else "is not determined by the run")
        notes.append(f"{what}: {e.value:.4g} ± {e.plus_minus:.2g} {why}; the base value "
                     f"{e.base:.4g} is kept")


# --- the outputs --------------------------------------------------------------------------

def fitted_plant_yaml(base_plant: dict, result: Identification) -> str:
    """plant.yaml's text: the base file's values with the determined fits per cylinder."""
    data = json.loads(json.dumps(base_plant))  # a deep copy of plain YAML data
    lines = ["# Fitted by `ehs-rt identify` to a rig's recording: each fitted value per",
             "# cylinder, from the base config's geometry. The ± (two standard errors) and",
             "# the residuals are in identify.json and identify.md beside this file.", ""]
    for i, estimates in enumerate(result.cylinders):
        section = data.setdefault(f"cylinder{i + 1}", {})
        for name, e in estimates.items():
            if e.determined:
                section[name] = float(f"{e.value:.6g}")
    for name, e in result.coupling.items():
        if e.determined:
            data.setdefault("coupling", {})[name] = float(f"{max(e.value, 0.0):.6g}")
    return "\n".join(lines) + yaml.safe_dump(data, sort_keys=False)


def report_markdown(result: Identification, runs: list[RunData]) -> str:
    out = ["# Plant identification", "",
           f"From {', '.join(str(r.source) for r in runs)}: {result.rows_used} rows "
           f"({result.duration_s:.1f} s) used, low-pass {result.cutoff_hz:g} Hz. ± is two "
           "standard errors; 'kept' marks a value the run did not determine (the base "
           "config's is written).", "",
           "| parameter | cylinder 1 | cylinder 2 | base (1 / 2) | unit |",
           "|---|---:|---:|---:|---|"]
    for name in FITTED:
        e1, e2 = result.cylinders[0][name], result.cylinders[1][name]
        out.append(f"| {name} | {_cell(e1)} | {_cell(e2)} | {e1.base:.4g} / {e2.base:.4g} | "
                   f"{UNITS[name]} |")
    for name, e in result.coupling.items():
        out.append(f"| coupling {name} | {_cell(e)} | | {e.base:.4g} | {UNITS[name]} |")
    out += ["", "| equation | residual (RMS, relative to its left-hand side) |", "|---|---:|"]
    out += [f"| {f.name} | {f.relative_residual:.2%} |" for f in result.fits]
    if result.notes:
        out += ["", *[f"- {note}" for note in result.notes]]
    return "\n".join(out) + "\n"


def share_note(result: Identification, fitted: Config) -> str:
    """What ``cylinder2_share: auto`` gives on the fitted plant (docs/paper-notes.md section
    3), beside the gain set's share, and whether the fit determined what it rests on."""
    fa = fitted.gains.force_adjust
    share = cylinder2_share(replace(fa, cylinder2_share="auto"), fitted.plant.cylinders)
    kept = [f"{name} of cylinder {i + 1}" for i, estimates in enumerate(result.cylinders)
            for name in ("leakage_m5_n_s", "valve_gain") if not estimates[name].determined]
    text = ["", "## The force adjustment's share", "",
            f"On this plant `force_adjust.cylinder2_share: auto` puts **{share:.3f}** of u_F's "
            "differential command on cylinder 2's valve (s = k1 A1 C_l2 / (k1 A1 C_l2 + "
            f"k2 A2 C_l1), from the fitted leakages and valve gains); gain set "
            f"'{fitted.gains.name}' has {fa.cylinder2_share}. With the equal split (0.5) on "
            "unequal cylinders u_F also drives the pair's mean position (docs/paper-notes.md "
            "section 3)."]
    if kept:
        text.append(f"The run did not determine {', '.join(kept)}: the share rests on the "
                    "base value there.")
    return "\n".join(text) + "\n"


def _cell(e: Estimate) -> str:
    text = f"{e.value:.4g} ± {e.plus_minus:.2g}"
    return text if e.determined else f"{text} (kept)"


def build_figure(result: Identification) -> Figure:
    from matplotlib.figure import Figure  # the 'figures' extra

    fig = Figure(figsize=(11, 2.2 * len(result.fits)), layout="constrained")
    axes = fig.subplots(len(result.fits), 1, squeeze=False)[:, 0]
    for ax, fit in zip(axes, result.fits, strict=True):
        # The first stretch of the first run (the cap side's, for a flow balance), at most
        # FIGURE_WINDOW_S of it: every run and stretch is in the fit and the residual.
        t = fit.time_s[:fit.first_rows]
        shown = slice(0, int(np.searchsorted(t, t[0] + FIGURE_WINDOW_S)))
        ax.plot(t[shown], fit.measured[shown], lw=1.8, color="0.6", label="measured")
        ax.plot(t[shown], fit.model[shown], lw=0.9, color="tab:blue", ls="--",
                label="fitted model")
        ax.plot(t[shown], (fit.measured - fit.model)[shown], lw=0.7, color="tab:red",
                label="residual")
        side = ", cap side" if "flow" in fit.name else ""
        ax.set_title(f"{fit.name}{side}: residual {fit.relative_residual:.2%} of its RMS "
                     "(all runs)", fontsize=9)
        ax.set_ylabel("N" if "force" in fit.name or fit.name == "coupling" else "m³/s")
        ax.legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("time (s)")
    return fig


def identify(runs: list[str], config: Config, out: Path, cutoff_hz: float, force: bool,
             figure: bool) -> int:
    """Fit ``runs`` on ``config``'s geometry and write the config directory ``out``."""
    data = [load_run(run) for run in runs]
    periods = {round(r.period_s, 12) for r in data}
    if len(periods) != 1:
        raise IdentifyError(f"the runs have different periods ({sorted(periods)} s): "
                            "identify them one rate at a time")
    if any(abs(r.period_s - config.period_s) > 1e-9 for r in data):
        print(f"note: the runs' period {data[0].period_s:g} s, the config's "
              f"{config.period_s:g} s: the runs' is used", file=sys.stderr)
    if out.exists() and any(out.iterdir()) and not force:
        raise IdentifyError(f"{out}: exists and is not empty (--force replaces it)")
    print(f"fitting {sum(len(r) for r in data)} rows of {len(data)} run(s)", file=sys.stderr)
    result = fit_plant([r.columns for r in data], data[0].period_s, config.plant, cutoff_hz)
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(config.directory, out)
    base_plant = yaml.safe_load((Path(config.directory) / "plant.yaml").read_text())
    (out / "plant.yaml").write_text(fitted_plant_yaml(base_plant, result))
    # The written directory must load: a fit the schema refuses is a bug.
    fitted = load_config(str(out))
    (out / "identify.json").write_text(json.dumps(result.as_dict(), indent=2) + "\n")
    report = report_markdown(result, data) + share_note(result, fitted)
    (out / "identify.md").write_text(report)
    if figure:
        build_figure(result).savefig(out / "identify.png", dpi=110)
    print(report)
    print(f"written to {out}: plant.yaml (the fitted plant), identify.json, identify.md"
          + (", identify.png" if figure else "")
          + f"\nnext: ehs-rt tune --config {out}", file=sys.stderr)
    return 0


def cmd_identify(args: argparse.Namespace) -> int:
    try:
        import scipy  # noqa: F401  (the fit's filter)
    except ImportError:
        print("ehs-rt identify needs scipy: pip install 'ehs-rt[identify]'", file=sys.stderr)
        return 2
    figure = not args.no_figure
    if figure:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            print("note: no matplotlib, so no identify.png (pip install 'ehs-rt[figures]')",
                  file=sys.stderr)
            figure = False
    try:
        return identify(args.runs, config_from_args(args), Path(args.out), args.cutoff_hz,
                        args.force, figure)
    except (RunFileError, IdentifyError) as exc:
        print(f"ehs-rt identify: {exc}", file=sys.stderr)
        return 2


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("identify", help="fit plant.yaml to a rig's recorded runs",
                       description=__doc__.split("\n\n")[0].replace("``", ""))
    p.add_argument("runs", nargs="+", metavar="RUN",
                   help="a run directory, its telemetry file, or an .npz of run/simulate --out")
    add_config_args(p)
    p.add_argument("--out", required=True, metavar="DIR",
                   help="config directory to write (the base config with the fitted plant.yaml)")
    p.add_argument("--cutoff-hz", type=float, default=DEFAULT_CUTOFF_HZ,
                   help=f"low-pass of the fit's signals (default {DEFAULT_CUTOFF_HZ:g} Hz)")
    p.add_argument("--force", action="store_true", help="replace DIR if it exists")
    p.add_argument("--no-figure", action="store_true", help="skip identify.png")
    p.set_defaults(func=cmd_identify)
