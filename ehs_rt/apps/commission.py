"""``ehs-rt commission``: bring up a rig step by step, each step's limits confirmed first.

1. **sensors**, the valves at their safe command: every sensor reports, positions inside
   the soft stroke, chamber pressures between return and supply, the noise at rest, the
   load cell's zero, the resolution seen;
2. **valves**, open loop, one at a time (the other at its safe command): pulses of each
   level, + then -: the rod must move, and move and build pressure in the direction of the
   command's sign; the command where motion starts (deadband, null); the load cell against
   the rods' relative motion (its sign and scale, the positions' scale);
3. **closed loop**: a small step on axis 1 with valve 2 at its safe command, then axis 2,
   then both (no force adjustment);
4. **force adjustment**: the step of both axes with the controller's internal-force
   adjustment on (pid_rise).

Every step is one ``ehs_rt.runtime.run`` of its own (configure, activate, the step,
deactivate: the safe command), over the backend of any run (``--backend virtual`` with the
simulated plant, or a rig's), with the safety layer on as in every run and ``on_fault:
exit``. The valves are driven through the run's own control phase: an axis held open loop
gets a controller vector whose only term is its command (``with_fixed_axes``), and the
closed-loop steps are a set-point source (a step) through the usual limiter; a
``RunOptions.program`` switches them at cycle boundaries. Between steps the bus is closed
and the operator is asked (``--yes``: the limits of runtime.yaml's ``commission`` section as
they are). A failed or refused step ends the commissioning: the later steps are not run.

The report (``--out DIR``): ``commission.json`` and ``commission.md``, each step's checks
(value, limit, pass / fail) and figures, and each step's run directory (``telemetry.ehst``).
Exit status 0: every step passed; 1: a step failed or was refused; 2: the config.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ehs_rt import log, runtime
from ehs_rt import record as rec
from ehs_rt.apps.options import (
    add_config_args,
    add_inject_arg,
    config_from_args,
    set_args_text,
)
from ehs_rt.config import Config
from ehs_rt.config.schema import CommissionConfig
from ehs_rt.control import setpoint
from ehs_rt.control.controllers import with_fixed_axes
from ehs_rt.drivers import backend_names
from ehs_rt.runtime.cycle import ACTIVE, ControlCycle

EXIT_FAILED = 1  # a step failed, or the operator did not confirm it
CONTROLLER = "pid_rise"  # steps 1-3 switch its force adjustment off; step 4 runs it whole
STEPS = (("sensors", "1. sensors, valves at their safe command"),
         ("valves", "2. valves open loop"),
         ("closed_loop", "3. closed loop: axis 1, axis 2, both"),
         ("force_adjust", "4. force adjustment (RISE) on"))
EDGE_CYCLES = 5  # cycles averaged for a position before and after a pulse
# The smallest changes a pulse is judged on, whatever the noise at rest: a few of the DBC's
# steps (1 um, 1 kPa, 0.01 N), so that quantization alone never decides a sign.
RELATIVE_MIN_M = 1e-5
PRESSURE_MIN_PA = 5e3
FORCE_MIN_N = 0.1
NOISE_SIGMAS = 4.0  # a change counts when it is this many standard deviations of its noise
PASS, FAIL, NOT_RUN, REFUSED = "pass", "fail", "not run", "refused"


@dataclass
class Check:
    name: str
    value: object
    limit: str
    ok: bool


@dataclass
class StepReport:
    name: str
    title: str
    status: str = NOT_RUN
    checks: list[Check] = field(default_factory=list)
    figures: dict = field(default_factory=dict)
    message: str = ""
    runs: list[str] = field(default_factory=list)  # run directories (--out)
    faults: list[dict] = field(default_factory=list)
    ended: list[dict] = field(default_factory=list)  # per run: state, last command, plant

    def check(self, name: str, value: object, limit: str, ok: bool) -> bool:
        self.checks.append(Check(name, _rounded(value), limit, bool(ok)))
        return bool(ok)

    def as_dict(self) -> dict:
        return {"name": self.name, "title": self.title, "status": self.status,
                "message": self.message, "checks": [vars(c) for c in self.checks],
                "figures": self.figures, "runs": self.runs, "faults": self.faults,
                "ended": self.ended}


def _rounded(value: object) -> object:
    """Figures to 10 significant digits (JSON without float noise); NaN, inf: None."""
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not math.isfinite(v):
            return None
        return round(v, 9 - math.floor(math.log10(abs(v)))) if v else 0.0
    if isinstance(value, (list, tuple)):
        return [_rounded(v) for v in value]
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return value


@dataclass(frozen=True)
class Segment:
    """From ``start_s`` of a step's run on: each axis's fixed command (V; None: closed
    loop) and whether the force adjustment is on."""

    start_s: float
    fixed_v: tuple[float | None, float | None]
    force_adjust: bool = False


class Program:
    """A step's schedule, applied at the cycle boundaries (``RunOptions.program``): the
    controller vector of each segment from its first cycle on, its time counted from the
    activation (a rig's sensors may take some cycles to be plausible; until then the valves
    get the safe command whatever the vector), and the set-point source (a step, relative to
    where the rods are at activation, on the same clock) before the first cycle."""

    def __init__(self, segments: list[Segment], period_s: float,
                 source: setpoint.Source | None = None,
                 on_segment: Callable[[ControlCycle, int], None] | None = None):
        self.starts = [round(s.start_s / period_s) for s in segments]
        self.segments = segments
        self.source = source
        self.on_segment = on_segment  # called with each segment's index at its first cycle
        self.base: np.ndarray | None = None
        self.next = 0
        self.end_cycles: int | None = None  # the run stops this many cycles after activation

    def __call__(self, cycle: ControlCycle, k: int) -> None:
        if k == 0:
            self.base = cycle.controller.params.copy()
            if self.source is not None:
                cycle.switch_source(0, self.source)
        elif cycle.state != ACTIVE:
            return  # the first segment's vector waits for the activation
        since = k - cycle.k_active if k else 0
        if self.end_cycles is not None and since >= self.end_cycles:
            cycle.stop_requested = True  # the schedule is over: this cycle, then the stop
            return
        while self.next < len(self.starts) and since >= self.starts[self.next]:
            seg = self.segments[self.next]
            if self.on_segment is not None:
                self.on_segment(cycle, self.next)
            if cycle.stop_requested:
                return  # the segment in force goes on for this last cycle, then the stop
            cycle.controller.params[:] = with_fixed_axes(self.base, seg.fixed_v,
                                                         seg.force_adjust)
            self.next += 1


def step_source(config: Config, step_m: float, at_s: float) -> setpoint.Source:
    """At rest until ``at_s``, then ``step_m`` from the position at activation (through the
    set-point limiter, as every source)."""
    safety, sp = config.safety, config.runtime.setpoint
    vector = setpoint.setpoint_vector(
        setpoint.SOURCE_TABLE, relative=True, table_steps=True,
        stroke_m=(safety.soft_stroke_min_m, safety.soft_stroke_max_m),
        velocity_max_m_s=sp.velocity_max_m_s, acceleration_max_m_s2=sp.acceleration_max_m_s2)
    table = np.array([[0.0, 0.0], [at_s, step_m]])
    return setpoint.Source(f"step {step_m:g} m", vector, table, 0.0, None)


@dataclass(frozen=True)
class Resolvable:
    """The smallest changes of a pulse's figures that are told from the noise at rest
    (step 1's standard deviations): NOISE_SIGMAS deviations of a difference of two means of
    EDGE_CYCLES samples, at least the floors above."""

    pressure_pa: float = PRESSURE_MIN_PA  # of an axis's cap - rod difference
    relative_m: float = RELATIVE_MIN_M  # of y1 - y2
    force_n: float = FORCE_MIN_N  # of the load cell

    @classmethod
    def from_noise(cls, std: dict[str, float]) -> Resolvable:
        k = NOISE_SIGMAS * math.sqrt(2.0 / EDGE_CYCLES)
        pressure = max(math.hypot(std.get(f"p1_cyl{n}_pa", 0.0), std.get(f"p2_cyl{n}_pa", 0.0))
                       for n in (1, 2))
        relative = math.hypot(std.get("position1_m", 0.0), std.get("position2_m", 0.0))
        return cls(max(k * pressure, PRESSURE_MIN_PA), max(k * relative, RELATIVE_MIN_M),
                   max(k * std.get("internal_force_n", 0.0), FORCE_MIN_N))


@dataclass
class Session:
    """What every step's run shares: the config, the backend options, where runs go."""

    config: Config
    backend: str | None
    channel: str | None
    lockstep: bool
    inject: tuple[str, ...]
    out: Path | None
    command: tuple[str, ...]
    runs: int = 0
    resolvable: Resolvable = Resolvable()  # from step 1's noise

    @property
    def limits(self) -> CommissionConfig:
        return self.config.runtime.commission

    @property
    def safe_v(self) -> float:
        return float(self.config.hardware.safe_command_v)

    def run(self, report: StepReport, label: str, duration_s: float,
            program: Program) -> runtime.RunResult:
        """One run of a step: ``duration_s`` from the activation (the program stops it),
        hold set-point (the program's source replaces it), faults end it (on_fault exit),
        its telemetry in ``out/NN-label`` when there is an out dir. The run's own length
        bounds it: the activation's time-out and a second more."""
        self.runs += 1
        run_dir = None
        if self.out is not None:
            run_dir = self.out / f"{self.runs:02d}-{label}"
            report.runs.append(run_dir.name)
        config = replace(self.config, runtime=replace(
            self.config.runtime, setpoint=replace(self.config.runtime.setpoint,
                                                  source="hold")))
        program.end_cycles = round(duration_s / config.period_s)
        bound_s = duration_s + config.safety.activation_timeout_s + 1.0
        options = runtime.RunOptions(
            controller=CONTROLLER, backend=self.backend, channel=self.channel,
            lockstep=self.lockstep, duration_s=bound_s, progress=False, announce=False,
            run_dir=str(run_dir) if run_dir else None, on_fault="exit", inject=self.inject,
            program=program, command=self.command)
        outcome = runtime.run(config, options)
        report.faults += [dict(f, run=label) for f in outcome.faults]
        # How each run ended: its state, the last command sent, and (a simulated plant) the
        # valve input the plant was left with.
        last = outcome.result.telemetry[-1] if outcome.cycles else None
        report.ended.append({
            "run": label, "final_state": outcome.final_state, "cycles": outcome.cycles,
            "last_command_v": None if last is None else [
                float(last[rec.COL_COMMAND1_V]), float(last[rec.COL_COMMAND2_V])],
            "valve_input_v": (outcome.sim_node or {}).get("valve_input_v")})
        return outcome


# --- the steps --------------------------------------------------------------------------

def _columns(outcome: runtime.RunResult) -> dict[str, np.ndarray]:
    """The run's telemetry by column, ``time_s`` counted from the activation (as the
    program's segments and the step's set-point are)."""
    tel = outcome.result.telemetry
    out = {name: tel[:, j].copy() for name, j in rec.TEL.items()}
    out["state"] = outcome.states[:, 0]
    active = np.nonzero(out["state"] == ACTIVE)[0]
    if active.size:
        out["time_s"] -= out["time_s"][active[0]]
    return out


def _ended_well(report: StepReport, outcome: runtime.RunResult, what: str) -> bool:
    """The run activated and ended without a fault."""
    c = _columns(outcome)
    activated = bool(np.any(c["state"] == ACTIVE))
    ok = report.check(f"{what}: activated, no fault", outcome.final_state,
                      "active, then stopping", activated and not outcome.faults)
    if not ok and outcome.faults:
        f = outcome.faults[0]
        report.message = (f"{what}: fault {f['cause']} at t = {f.get('time_s', 0):.3f} s: "
                          + ", ".join(f"{k}={v}" for k, v in f.items()
                                      if k not in ("cause", "time_s", "code", "cycle")))
    elif not ok:
        report.message = f"{what}: never activated"
    return ok


def sensors(session: Session, report: StepReport) -> bool:
    lim, cfg = session.limits, session.config
    period = cfg.period_s
    duration = lim.settle_s + lim.sensor_window_s
    program = Program([Segment(0.0, (session.safe_v, session.safe_v))], period)
    outcome = session.run(report, "sensors", duration, program)
    if not _ended_well(report, outcome, "sensors"):
        return False
    c = _columns(outcome)
    window = (c["time_s"] >= lim.settle_s - 1e-9) & (c["state"] == ACTIVE)
    signals_ = {"position1_m": lim.position_noise_max_m, "position2_m": lim.position_noise_max_m,
                "p1_cyl1_pa": lim.pressure_noise_max_pa, "p2_cyl1_pa": lim.pressure_noise_max_pa,
                "p1_cyl2_pa": lim.pressure_noise_max_pa, "p2_cyl2_pa": lim.pressure_noise_max_pa,
                "internal_force_n": lim.force_noise_max_n}
    ok = report.check("rows at rest, valves safe", int(window.sum()),
                      f">= {round(lim.sensor_window_s / period) // 2}",
                      window.sum() >= round(lim.sensor_window_s / period) // 2)
    figures = {}
    for name, noise_max in signals_.items():
        x = c[name][window]
        finite = bool(np.all(np.isfinite(x))) and x.size > 0
        ok &= report.check(f"{name}: every cycle valid", finite, "all finite", finite)
        if not finite:
            continue
        steps = np.diff(np.unique(x))
        figures[name] = {"mean": float(x.mean()), "std": float(x.std()),
                         "min": float(x.min()), "max": float(x.max()),
                         "step": float(steps.min()) if steps.size else None}
        ok &= report.check(f"{name}: noise std", float(x.std()), f"<= {noise_max:g}",
                           x.std() <= noise_max)
    safety = cfg.safety
    for j in (1, 2):
        f = figures.get(f"position{j}_m")
        if f is not None:
            ok &= report.check(f"position{j}_m inside the soft stroke", [f["min"], f["max"]],
                               f"[{safety.soft_stroke_min_m:g}, {safety.soft_stroke_max_m:g}]",
                               safety.soft_stroke_min_m <= f["min"]
                               and f["max"] <= safety.soft_stroke_max_m)
    for j, cyl in enumerate(cfg.plant.cylinders, start=1):
        lo = cyl.return_pressure_pa - lim.pressure_margin_pa
        hi = cyl.supply_pressure_pa + lim.pressure_margin_pa
        for side in ("p1", "p2"):
            f = figures.get(f"{side}_cyl{j}_pa")
            if f is not None:
                ok &= report.check(f"{side}_cyl{j}_pa between return and supply",
                                   [f["min"], f["max"]], f"[{lo:g}, {hi:g}]",
                                   lo <= f["min"] and f["max"] <= hi)
    f = figures.get("internal_force_n")
    if f is not None:
        ok &= report.check("load cell zero (|mean| at rest)", abs(f["mean"]),
                           f"<= {lim.force_at_rest_max_n:g}",
                           abs(f["mean"]) <= lim.force_at_rest_max_n)
    report.figures = figures
    session.resolvable = Resolvable.from_noise({k: f["std"] for k, f in figures.items()})
    if not ok and not report.message:
        report.message = "; ".join(ch.name for ch in report.checks if not ch.ok)
    return ok


def _pulse_plan(lim: CommissionConfig, safe_v: float, axis: int) -> list[Segment]:
    """Valve ``axis`` (0, 1) pulsed at each level, + then -, the other at its safe
    command; the force adjustment off. Segments: rest, then (pulse, rest) pairs."""
    segments = [Segment(0.0, (safe_v, safe_v))]
    t = lim.settle_s
    for level in lim.pulse_levels_v:
        for sign in (1.0, -1.0):
            fixed = [safe_v, safe_v]
            fixed[axis] = safe_v + sign * level
            segments.append(Segment(t, (fixed[0], fixed[1])))
            segments.append(Segment(t + lim.pulse_s, (safe_v, safe_v)))
            t += lim.pulse_s + lim.pulse_rest_s
    return segments


def _mean_before(x: np.ndarray, t: np.ndarray, t_s: float) -> float:
    """The mean of ``x`` over the EDGE_CYCLES rows just before ``t_s``."""
    i = int(np.searchsorted(t, t_s - 1e-9))
    return float(np.mean(x[max(i - EDGE_CYCLES, 0):i]))


def _pulse(c: dict[str, np.ndarray], axis: int, pulse: Segment, rest: Segment,
           settled_s: float, safe_v: float) -> dict:
    """One pulse's figures: the rod's travel (at rest before, at rest after), the change of
    the axis's pressure difference (cap - rod) over the pulse (its last EDGE_CYCLES against
    before), of y1 - y2 and of the load cell (at rest before and after)."""
    n = axis + 1
    t = c["time_s"]
    y = c[f"position{n}_m"]
    dp = c[f"p1_cyl{n}_pa"] - c[f"p2_cyl{n}_pa"]
    rel = c["position1_m"] - c["position2_m"]
    force = c["internal_force_n"]
    def change(x: np.ndarray) -> float:
        return _mean_before(x, t, settled_s) - _mean_before(x, t, pulse.start_s)

    return {"command_v": pulse.fixed_v[axis] - safe_v, "moved_m": change(y),
            "pressure_change_pa": _mean_before(dp, t, rest.start_s)
            - _mean_before(dp, t, pulse.start_s),
            "relative_m": change(rel), "force_change_n": change(force)}


def _pulse_problem(p: dict, n: int, lim: CommissionConfig, k_c: float,
                   res: Resolvable) -> str | None:
    """What a pulse that moved its rod says is miswired (None: nothing); a pressure or a
    relative motion too small to tell from the noise (``res``) is not judged, but a wrong
    direction of motion always ends the pulses."""
    if abs(p["moved_m"]) < lim.motion_min_m:
        return None
    sign = np.sign(p["command_v"])
    motion_ok = np.sign(p["moved_m"]) == sign
    pressure = p["pressure_change_pa"]
    if pressure == 0.0:  # bit for bit: a frame whose value does not change
        return (f"valve {n}: rod {n} moves, its pressures do not change: a stuck pressure "
                f"sensor {n}")
    known = abs(pressure) >= res.pressure_pa
    pressure_ok = np.sign(pressure) == sign
    if not motion_ok and not known:
        return (f"valve {n}: rod {n} moves against the command; its pressures changed by "
                f"{pressure:.3g} Pa, too little (< {res.pressure_pa:.3g} Pa) to tell valve "
                f"{n}'s polarity from position sensor {n}'s sign")
    if known and not motion_ok and not pressure_ok:
        return (f"valve {n}: motion and pressures both against the command: valve {n}'s "
                "polarity is reversed")
    if not motion_ok:
        return (f"valve {n}: rod {n} moves against the command and the pressures: position "
                f"sensor {n}'s sign is reversed")
    if known and not pressure_ok:
        return (f"valve {n}: the pressures answer against the command and the motion: "
                f"pressure sensor {n} reversed, or its chambers swapped")
    if _weighs_load_cell(p, k_c, res):
        ratio = p["force_change_n"] / p["relative_m"] / k_c
        r = lim.stiffness_ratio_max
        if not 1 / r <= ratio <= r:
            return (f"valve {n}: load cell / (y1 - y2) is {ratio:.3g} x plant.yaml's coupling "
                    f"{k_c:g} N/m: the load cell's sign or scale, or a position sensor's "
                    "scale, or a stuck position sensor")
    return None


def _weighs_load_cell(p: dict, k_c: float, res: Resolvable) -> bool:
    """The pulse moved the rods against each other enough to weigh the load cell: y1 - y2
    and the force the coupling should give for it both above their noise."""
    return (k_c > 0 and abs(p["relative_m"]) >= res.relative_m
            and k_c * abs(p["relative_m"]) >= res.force_n)


class PulseWatch:
    """Ends a valve's pulse train as soon as a pulse that moved its rod says something is
    miswired: at the first cycle of the next pulse, before it is applied (the valves stay
    at rest for that cycle, then the run stops: the safe command). No larger pulse follows
    a wrong direction."""

    def __init__(self, axis: int, segments: list[Segment], session: Session):
        self.axis, self.segments, self.session = axis, segments, session
        self.problem: str | None = None

    def __call__(self, cycle: ControlCycle, index: int) -> None:
        # A pulse segment (odd index) after the first: the pulse two segments back is at rest.
        if index < 3 or index % 2 == 0 or self.problem is not None:
            return
        rows = cycle.rows
        tel = rows.in_order(rows.tel)
        c = {name: tel[:, j] for name, j in rec.TEL.items()}
        c["time_s"] = c["time_s"] - cycle.k_active * cycle.period_s  # the segments' clock
        pulse, rest = self.segments[index - 2], self.segments[index - 1]
        session = self.session
        p = _pulse(c, self.axis, pulse, rest, self.segments[index].start_s, session.safe_v)
        self.problem = _pulse_problem(p, self.axis + 1, session.limits,
                                      session.config.plant.coupling.stiffness_n_m,
                                      session.resolvable)
        if self.problem is not None:
            cycle.log.warning("commission_stop", cycle=rows.count, problem=self.problem)
            cycle.stop_requested = True


def valves(session: Session, report: StepReport) -> bool:
    lim, cfg = session.limits, session.config
    k_c = cfg.plant.coupling.stiffness_n_m
    report.figures = {}
    for axis in (0, 1):
        n = axis + 1
        segments = _pulse_plan(lim, session.safe_v, axis)
        watch = PulseWatch(axis, segments, session)
        duration = segments[-1].start_s + lim.pulse_rest_s
        outcome = session.run(report, f"valve{n}", duration,
                              Program(segments, cfg.period_s, on_segment=watch))
        c = _columns(outcome)
        end_s = float(c["time_s"][-1]) + cfg.period_s
        pulses = []
        for j in range(1, len(segments), 2):
            pulse, rest = segments[j], segments[j + 1]
            settled = rest.start_s + lim.pulse_rest_s
            if settled > end_s + 1e-9:
                break  # the run ended before this pulse was over (a fault, or stopped)
            pulses.append(_pulse(c, axis, pulse, rest, settled, session.safe_v))
        res = session.resolvable
        problems = [q for p in pulses if (q := _pulse_problem(p, n, lim, k_c, res))]
        figures: dict = {"pulses": pulses, "resolvable": vars(res)}
        report.figures[f"valve{n}"] = figures
        up = [p["command_v"] for p in pulses
              if abs(p["moved_m"]) >= lim.motion_min_m and p["command_v"] > 0]
        down = [p["command_v"] for p in pulses
                if abs(p["moved_m"]) >= lim.motion_min_m and p["command_v"] < 0]
        if up and down:
            figures["motion_from_v"] = [max(down), min(up)]
            figures["null_v"] = session.safe_v + 0.5 * (min(up) + max(down))
            figures["deadband_v"] = 0.5 * (min(up) - max(down))
        ok = report.check(f"valve {n}: every pulse's motion, pressures and load cell agree "
                          "with the command", problems[0] if problems else "agree",
                          "agree", not problems)
        if problems:
            report.message = problems[0] + (f" (then the fault {outcome.faults[0]['cause']})"
                                            if outcome.faults else "")
            return False
        if not _ended_well(report, outcome, f"valve {n}"):
            return False
        largest = pulses[-2:]  # +max, -max
        moved = [p["moved_m"] for p in largest]
        pressures = [p["pressure_change_pa"] for p in largest]
        ok &= report.check(f"valve {n}: rod {n} moves at ±{lim.pulse_levels_v[-1]:g} V", moved,
                           f"|moved| >= {lim.motion_min_m:g} m",
                           all(abs(v) >= lim.motion_min_m for v in moved))
        answered = all(abs(v) >= res.pressure_pa for v in pressures)
        ok &= report.check(f"valve {n}: its pressures answer", pressures,
                           f"|change| >= {res.pressure_pa:.3g} Pa", answered)
        stiff = [p["force_change_n"] / p["relative_m"] for p in pulses
                 if _weighs_load_cell(p, k_c, res)]
        if stiff:
            figures["coupling_stiffness_n_m"] = float(np.median(stiff))
        if k_c > 0:
            ok &= report.check(f"valve {n}: pulses that weigh the load cell against the "
                               f"coupling (relative motion >= {res.relative_m:.3g} m and "
                               f">= {res.force_n:.3g} N at {k_c:g} N/m)", len(stiff), ">= 1",
                               len(stiff) >= 1)
        if ok:
            continue
        moved_ok = all(abs(v) >= lim.motion_min_m for v in moved)
        if moved_ok and answered:
            report.message = (f"valve {n}: the load cell could not be weighed against the "
                              "rods' relative motion (too little of it against the noise at "
                              "rest: the load cell's scale, or larger pulses needed)")
        else:
            report.message = (f"valve {n}: the pressures answer, position {n} does not move: "
                              f"a stuck position sensor {n} (or a blocked axis)"
                              if not moved_ok and answered else
                              f"valve {n}: neither motion nor pressure: the valve is not "
                              "driven (wiring, enable)" if not moved_ok else
                              f"valve {n}: rod {n} moves, its pressures do not change: a "
                              f"stuck pressure sensor {n}")
        return False
    return True


def _step_checks(report: StepReport, outcome: runtime.RunResult, what: str, step_m: float,
                 axes: tuple[int, ...], lim: CommissionConfig, settle: bool = True) -> bool:
    """The step's figures (final error, overshoot, 10-90 rise, command peak, sync error) and
    its checks: the step reached in its direction within the overshoot limit; ``settle``:
    the final error and (both axes) the sync error within their limits."""
    if not _ended_well(report, outcome, what):
        return False
    c = _columns(outcome)
    t = c["time_s"]
    active = c["state"] == ACTIVE
    start = _mean_before(c["reference_m"], t, lim.settle_s)
    target = start + step_m
    after = active & (t >= lim.settle_s)
    tail = after & (t >= t[after][-1] - 0.1)
    figures: dict = {"step_m": step_m}
    ok = True
    for n in axes:
        y = c[f"position{n}_m"]
        final = float(np.mean(target - y[tail]))
        overshoot = float(np.max((y[after] - target) * np.sign(step_m)))
        reached = np.nonzero(after & ((y - start) * np.sign(step_m) >= 0.9 * abs(step_m)))[0]
        figures[f"axis{n}"] = {
            "final_error_m": final, "overshoot_m": max(overshoot, 0.0),
            "rise_90_s": float(t[reached[0]] - lim.settle_s) if reached.size else None,
            "command_peak_v": float(np.max(np.abs(c[f"command{n}_v"][after])))}
        ok &= report.check(f"{what}: axis {n} reaches 90 % of the step",
                           figures[f"axis{n}"]["rise_90_s"], "within the step", reached.size > 0)
        if settle:
            arrived = after & (c["reference_m"] * np.sign(step_m)
                               >= target * np.sign(step_m) - 1e-9)
            t_in = t[arrived][0] if arrived.any() else t[after][0]
            half = 0.5 * (t[after][-1] - t_in)
            err = np.abs(target - y)
            first = float(np.max(err[arrived & (t <= t_in + half)]))
            last = float(np.max(err[arrived & (t > t_in + half)]))
            ratio = last / first if first > 0 else 0.0
            figures[f"axis{n}"]["decay_ratio"] = ratio
            ok &= report.check(f"{what}: axis {n} max |r - y|, last half / first half",
                               ratio, f"<= {lim.decay_ratio_max:g}",
                               ratio <= lim.decay_ratio_max)
        most = lim.overshoot_max_fraction * abs(step_m)
        ok &= report.check(f"{what}: axis {n} overshoot", max(overshoot, 0.0),
                           f"<= {most:g} m", overshoot <= most)
    sync = float(np.max(np.abs(c["position1_m"][after] - c["position2_m"][after])))
    figures["sync_error_peak_m"] = sync
    figures["internal_force_peak_n"] = float(np.max(np.abs(c["internal_force_n"][after])))
    if settle and len(axes) == 2:
        ok &= report.check(f"{what}: max |y1 - y2|", sync, f"<= {lim.sync_error_max_m:g} m",
                           sync <= lim.sync_error_max_m)
    report.figures[what] = figures
    if not ok and not report.message:
        report.message = "; ".join(ch.name for ch in report.checks if not ch.ok)
    return ok


def closed_loop(session: Session, report: StepReport) -> bool:
    lim, cfg, safe = session.limits, session.config, session.safe_v
    for what, fixed, step_m, axes in (("axis 1", (None, safe), lim.axis_step_m, (1,)),
                                      ("axis 2", (safe, None), lim.axis_step_m, (2,)),
                                      ("both", (None, None), lim.both_step_m, (1, 2))):
        both = len(axes) == 2
        program = Program([Segment(0.0, fixed)], cfg.period_s,
                          step_source(cfg, step_m, lim.settle_s))
        duration = lim.settle_s + (lim.closed_loop_s if both else lim.axis_loop_s)
        outcome = session.run(report, what.replace(" ", ""), duration, program)
        if not _step_checks(report, outcome, what, step_m, axes, lim, settle=both):
            return False
    return True


def force_adjust(session: Session, report: StepReport) -> bool:
    lim, cfg = session.limits, session.config
    program = Program([Segment(0.0, (None, None), force_adjust=True)], cfg.period_s,
                      step_source(cfg, lim.both_step_m, lim.settle_s))
    outcome = session.run(report, "force_adjust", lim.settle_s + lim.closed_loop_s, program)
    return _step_checks(report, outcome, "both, force adjustment", lim.both_step_m, (1, 2),
                        lim)


STEP_FUNCTIONS: dict[str, Callable[[Session, StepReport], bool]] = {
    "sensors": sensors, "valves": valves, "closed_loop": closed_loop,
    "force_adjust": force_adjust}


def describe_limits(name: str, lim: CommissionConfig, safe_v: float) -> str:
    """What a step will do, for the operator's prompt."""
    if name == "sensors":
        return (f"valves at their safe command {safe_v:g} V for {lim.settle_s:g} + "
                f"{lim.sensor_window_s:g} s; nothing moves")
    if name == "valves":
        levels = ", ".join(f"±{v:g}" for v in lim.pulse_levels_v)
        return (f"valve 1, then valve 2, open loop: pulses of {levels} V about {safe_v:g} V, "
                f"{lim.pulse_s:g} s each, {lim.pulse_rest_s:g} s apart; the other valve at "
                f"its safe command")
    if name == "closed_loop":
        return (f"closed loop: a {lim.axis_step_m * 1e3:g} mm step of axis 1 (valve 2 safe), "
                f"of axis 2 (valve 1 safe), {lim.axis_loop_s:g} s each, then "
                f"{lim.both_step_m * 1e3:g} mm of both, {lim.closed_loop_s:g} s; no force "
                "adjustment")
    return (f"closed loop, the force adjustment on: a {lim.both_step_m * 1e3:g} mm step of "
            f"both axes, {lim.closed_loop_s:g} s")


Confirm = Callable[[str, str], bool]


def ask(title: str, text: str) -> bool:
    """The operator's yes at a terminal prompt; anything else (EOF included) is no."""
    sys.stderr.write(f"\n{title}: {text}\n  proceed? [y/N] ")
    sys.stderr.flush()
    try:
        answer = input()
    except EOFError:
        answer = ""
    if not sys.stdin.isatty():  # a terminal echoes the operator's Enter; a pipe does not
        sys.stderr.write("\n")
    return answer.strip().lower() in ("y", "yes")


def commission(session: Session, confirm: Confirm) -> list[StepReport]:
    """Every step in order, until one fails or is refused; the rest reported as not run."""
    reports = [StepReport(name, title) for name, title in STEPS]
    for report in reports:
        text = describe_limits(report.name, session.limits, session.safe_v)
        if not confirm(report.title, text):
            report.status = REFUSED
            report.message = "not confirmed by the operator: nothing was run"
            break
        log.get().info("commission_step", step=report.name, limits=text)
        ok = STEP_FUNCTIONS[report.name](session, report)
        report.status = PASS if ok else FAIL
        # A failed step at error level: `journalctl -p err` shows it beside the faults.
        emit = log.get().info if ok else log.get().error
        emit("commission_result", step=report.name, status=report.status,
             message=report.message)
        if not ok:
            break
    return reports


# --- the report -------------------------------------------------------------------------

def _fmt(value: object) -> str:
    """A value as a table cell shows it (a | of the text escaped, as Markdown needs)."""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return str(value).replace("|", "\\|")


def markdown(reports: list[StepReport], header: dict) -> str:
    lines = ["# Commissioning report", "",
             f"`{header['command']}`", "",
             f"backend {header['backend']}, {header['mode']}, config {header['config']}"
             f"{header['overrides']}; injected: {', '.join(header['inject']) or 'nothing'}",
             "", "| step | result | |", "|---|---|---|"]
    lines += [f"| {r.title} | **{r.status}** | {_fmt(r.message)} |" for r in reports]
    for r in reports:
        lines += ["", f"## {r.title}: {r.status}", ""]
        if r.message:
            lines += [r.message, ""]
        if r.checks:
            lines += ["| check | value | limit | |", "|---|---|---|---|"]
            lines += [f"| {_fmt(c.name)} | {_fmt(c.value)} | {_fmt(c.limit)} | "
                      f"{'ok' if c.ok else 'FAIL'} |" for c in r.checks]
        if r.name == "sensors" and r.figures:
            lines += ["", "| signal | mean | std | min | max | step seen |",
                      "|---|---|---|---|---|---|"]
            lines += [f"| {k} | {_fmt(f['mean'])} | {_fmt(f['std'])} | {_fmt(f['min'])} | "
                      f"{_fmt(f['max'])} | {_fmt(f['step'])} |" for k, f in r.figures.items()]
        elif r.name == "valves":
            for valve, f in r.figures.items():
                told = [f"{k} {_fmt(v)}" for k, v in f.items() if k != "pulses"]
                lines += ["", f"{valve}: " + (", ".join(told) or "pulses"), "",
                    "| command V | moved m | Δ(cap - rod) Pa | Δ(y1 - y2) m | Δ load cell N |",
                    "|---|---|---|---|---|"]
                lines += [f"| {p['command_v']:+.3g} | {_fmt(p['moved_m'])} | "
                          f"{_fmt(p['pressure_change_pa'])} | {_fmt(p['relative_m'])} | "
                          f"{_fmt(p['force_change_n'])} |" for p in f["pulses"]]
        elif r.figures:
            for what, f in r.figures.items():
                lines += ["", f"{what}: " + "; ".join(
                    f"{k} " + (", ".join(f"{kk} {_fmt(vv)}" for kk, vv in v.items())
                               if isinstance(v, dict) else _fmt(v)) for k, v in f.items())]
        if r.runs:
            lines += ["", "runs: " + ", ".join(f"`{d}`" for d in r.runs)]
    return "\n".join(lines) + "\n"


def cmd_commission(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    out = Path(args.out) if args.out else None
    if out is not None:
        if out.exists() and any(out.iterdir()):
            raise ValueError(f"--out {out}: exists and is not empty; give each commissioning "
                             "a directory of its own")
        out.mkdir(parents=True, exist_ok=True)
    command = tuple(getattr(args, "command_line", sys.argv))
    session = Session(config, args.backend, args.channel, args.lockstep, tuple(args.inject),
                      out, command)
    confirm: Confirm = (lambda _title, _text: True) if args.yes else ask
    reports = commission(session, confirm)
    log.drain()
    header = {"command": " ".join(command), "backend": args.backend or config.hardware.backend,
              "mode": "lockstep" if args.lockstep else "realtime",
              "config": Path(config.directory).name,
              "overrides": set_args_text(config.overrides), "inject": list(args.inject)}
    passed = all(r.status == PASS for r in reports)
    text = markdown(reports, header)
    if out is not None:
        (out / "commission.json").write_text(json.dumps(
            {**header, "passed": passed, "steps": [_rounded(r.as_dict()) for r in reports]},
            indent=2, allow_nan=False, default=str) + "\n")
        (out / "commission.md").write_text(text)
    for r in reports:
        log.say(f"{r.title}: {r.status}" + (f" ({r.message})" if r.message else ""))
    if out is not None:
        log.say(f"report: {out / 'commission.md'}, {out / 'commission.json'}")
    return 0 if passed else EXIT_FAILED


def register(subparsers: argparse._SubParsersAction) -> None:
    """``commission`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser(
        "commission", help="bring up a rig step by step: sensors, valves open loop, one axis "
                           "then both closed loop, the force adjustment; a report")
    add_config_args(p)
    p.add_argument("--backend", choices=backend_names(), default=None,
                   help="hardware backend (default: config/hardware.yaml)")
    p.add_argument("--channel", default=None, help="CAN channel, e.g. can0 (default: config)")
    p.add_argument("--lockstep", action="store_true",
                   help="each SYNC advances the simulated plant by one period")
    p.add_argument("--yes", action="store_true",
                   help="take runtime.yaml's commission limits without asking at each step")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="write commission.md, commission.json and each step's telemetry here")
    add_inject_arg(p, "the in-process simulated plant (--backend virtual)")
    p.set_defaults(func=cmd_commission)
