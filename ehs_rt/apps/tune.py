"""``ehs-rt tune``: sweep gain sets by offline simulation; the synchronization / tracking trade-off.

Each sample multiplies the chosen gains of the base set (``--gains``, default
``gains/default.yaml``) by factors drawn log-uniformly in [1/span, span] (a Latin hypercube or
plain random draws, from ``--seed``); a bounded parameter (``cylinder2_share``, a share, not a
scale) is drawn uniformly between its bounds instead, and recorded as a factor of the base
set's value too. A sample is simulated only if it meets the paper's
stability conditions (:func:`ehs_rt.config.stability_problems` returns nothing: kr, k1, K, k2
> 0 and Λ of eq. (24) positive definite, k1 kr > 1/4); the others are kept in the results as
rejected. Every simulated sample is scored by two errors over the chosen evaluation windows
(default 10-30 s and 30-50 s):

- sync: the largest max |y1 - y2| of those windows;
- track: the largest max(|r - y1|, |r - y2|) of those windows;

the same numbers ``ehs-rt simulate --metrics-json`` reports, because each sample runs through
:func:`ehs_rt.sim.offline.simulate` itself (the fused numba loop; the plant vector is packed
once per task, the controller vector once per sample) and is scored by
:meth:`~ehs_rt.sim.offline.RunRecord.metrics`.

A simulated sample is a candidate only if its valves sit at their limits in at most
SATURATED_MARGIN more of the cycles than the base set's (:func:`held`): a force loop too
fast for the rate chatters between the limits with the rods held still, which scores well.
The Pareto front of (sync, track) among the candidates is printed and saved. The gain set
written for ``--gains`` is chosen by one rule: **the lowest sync error among the sets whose
tracking error is at most the base set's plus ``--tracking-tolerance`` percent** (the base set
itself takes part, so the rule always has an answer; that answer is on the front).

Samples run in chunks (:mod:`ehs_rt.apps.executor`) on a process pool (all usable cores by
default), or on any ``concurrent.futures.Executor``; ``--executor dask://HOST:PORT`` hands the
same chunks to a dask.distributed scheduler through ``Client.get_executor()`` (``pip install
'ehs-rt[dask]'``). Results do not depend on where or in how many chunks they ran.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from ehs_rt.apps.executor import (
    cpu_seconds,
    execute,
    portable,
    split,
    usable_cpus,
)
from ehs_rt.apps.options import (
    add_config_args,
    add_executor_args,
    config_from_args,
    set_args_text,
)
from ehs_rt.config.loader import error_rate_gain_n_v_s, load_gains, stability_problems
from ehs_rt.config.schema import Config, ForceAdjustGains, GainSet, PidGains, PlantConfig
from ehs_rt.metrics import window_label
from ehs_rt.plant.params import plant_vector
from ehs_rt.progress import Progress
from ehs_rt.sim.offline import simulate

# Every gain tune can sample: name -> section of the gain set (the YAML's top-level key).
PARAMS = {
    "kp_v_m": "pid",
    "ki_v_m_s": "pid",
    "kd_v_s_m": "pid",
    "k2_v_n": "force_adjust",
    "kr": "force_adjust",
    "k1_1_s": "force_adjust",
    "robust_gain_v_s": "force_adjust",
    "cylinder2_share": "force_adjust",
}
# Drawn uniformly between these bounds instead of by a log-uniform factor.
BOUNDED = {"cylinder2_share": (0.05, 0.95)}
# What each controller's own law adds to the PID, tuned by default; the PID is the paper's C1
# for all three, so that a comparison measures the internal-force terms alone (--params
# varies kp, ki too).
DEFAULT_PARAMS = {
    "pid": ("kp_v_m", "ki_v_m_s"),
    "pid_prop": ("k2_v_n",),
    "pid_rise": ("kr", "k1_1_s", "robust_gain_v_s"),
}
DEFAULT_WINDOWS = ("10-30", "30-50")


# --- sampling ------------------------------------------------------------------------------

def unit_draws(n: int, dims: int, seed: int, method: str = "lhs") -> np.ndarray:
    """(n, dims) draws in [0, 1): a Latin hypercube (each dimension's n strata hit once, in a
    random order) or independent random draws."""
    rng = np.random.default_rng(seed)
    if method == "lhs":
        strata = np.argsort(rng.random((dims, n)), axis=1).T
        return (strata + rng.random((n, dims))) / n
    if method == "random":
        return rng.random((n, dims))
    raise ValueError(f"unknown sampling method {method!r}; known: lhs, random")


def span_factors(u: np.ndarray, span: float) -> np.ndarray:
    """Draws ``u`` in [0, 1) as factors log-uniform in [1/span, span]."""
    if span < 1.0:
        raise ValueError(f"--span takes a factor >= 1, got {span:g}")
    return span ** (2.0 * u - 1.0)


def log_factors(n: int, dims: int, seed: int, span: float = 10.0, method: str = "lhs"
                ) -> np.ndarray:
    """(n, dims) factors, log-uniform in [1/span, span], from :func:`unit_draws`."""
    return span_factors(unit_draws(n, dims, seed, method), span)


def draw_factors(params: Sequence[str], base: GainSet, n: int, seed: int, span: float = 10.0,
                 method: str = "lhs") -> np.ndarray:
    """(n, len(params)) factors on the base set's values: :func:`log_factors`, except that a
    BOUNDED parameter's column is its draw, uniform between the bounds, over the base value."""
    u = unit_draws(n, len(params), seed, method)
    factors = span_factors(u, span)
    for j, p in enumerate(params):
        if p in BOUNDED:
            lo, hi = BOUNDED[p]
            factors[:, j] = (lo + (hi - lo) * u[:, j]) / gain_value(base, p)
    return factors


def gain_value(gains: GainSet, param: str) -> float | str:
    return getattr(getattr(gains, PARAMS[param]), param)


def with_values(base: GainSet, values: dict[str, float], name: str) -> GainSet:
    """``base`` with the named gains replaced."""
    changes: dict[str, dict[str, float]] = {"pid": {}, "force_adjust": {}}
    for param, value in values.items():
        changes[PARAMS[param]][param] = float(value)
    return replace(base, name=name, pid=replace(base.pid, **changes["pid"]),
                   force_adjust=replace(base.force_adjust, **changes["force_adjust"]))


def lambda_matrix(fa: ForceAdjustGains, plant: PlantConfig) -> np.ndarray:
    """Λ of eq. (24) in the loop's units: [[k1, -1/2], [-1/2, g3 kr]]."""
    return np.array([[fa.k1_1_s, -0.5], [-0.5, error_rate_gain_n_v_s(fa, plant) * fa.kr]])


# --- evaluating ----------------------------------------------------------------------------

@dataclass(frozen=True)
class Sample:
    index: int  # -1: the base set
    gains: GainSet


@dataclass(frozen=True)
class Chunk:
    """Self-contained work for one worker: everything pickles, nothing is read from disk."""

    config: Config  # portable(): cases as a dict
    case: str
    controller: str
    duration_s: float | None
    plant_vec: np.ndarray
    samples: tuple[Sample, ...]

    def __len__(self) -> int:
        return len(self.samples)


def evaluate_chunk(chunk: Chunk) -> list[tuple[int, dict[str, dict[str, float]], bool, float]]:
    """(index, metrics as simulate --metrics-json writes them, telemetry all finite, share of
    the cycles with a valve at its limit) per sample."""
    out = []
    for sample in chunk.samples:
        config = replace(chunk.config, gains=sample.gains)
        result = simulate(config, chunk.case, chunk.controller, chunk.duration_s,
                          plant_vec=chunk.plant_vec)
        metrics = result.metrics(chunk.config.runtime.windows_s)
        out.append((sample.index, metrics, bool(np.isfinite(result.telemetry).all()),
                    result.valve_saturated_fraction(config.command_limits_v)))
    return out


def run_scores(config: Config, case: str, controller: str,
               windows: Sequence[str] = DEFAULT_WINDOWS) -> tuple[float, float]:
    """(sync, track) of one run of ``controller`` with the config's own gains: what a tuning
    compares against (the plain PID's error on a plant, for instance)."""
    (_index, metrics, _finite, _saturated), = evaluate_chunk(
        chunked([Sample(-1, config.gains)], config, case, controller, None, 1)[0])
    return _scores(metrics, windows)


def chunked(samples: Sequence[Sample], config: Config, case: str, controller: str,
            duration_s: float | None, workers: int) -> list[Chunk]:
    cfg = portable(config)
    p = plant_vector(config.plant)
    return [Chunk(cfg, case, controller, duration_s, p, tuple(part))
            for part in split(samples, workers)]


def _scores(metrics: dict[str, dict[str, float]], windows: Sequence[str]) -> tuple[float, float]:
    """(sync, track): the largest of the windows' maxima."""
    sync = metrics["sync_error_max_m"]
    track = metrics["tracking_error_max_m"]
    missing = [w for w in windows if w not in sync]
    if missing:
        raise ValueError(f"window(s) {', '.join(missing)} not covered by this run (it covers "
                         f"{', '.join(sync) or 'none'}); choose others with --windows")
    return max(sync[w] for w in windows), max(track[w] for w in windows)


def pareto_front(points: np.ndarray) -> np.ndarray:
    """Indices of the non-dominated rows of ``points`` (n, 2), both objectives minimized,
    ordered by the first; of identical points the first one stands for all."""
    if len(points) == 0:
        return np.zeros(0, dtype=int)
    order = np.lexsort((np.arange(len(points)), points[:, 1], points[:, 0]))
    front = []
    best = math.inf
    for i in order:
        if points[i, 1] < best:
            front.append(int(i))
            best = points[i, 1]
    return np.array(front, dtype=int)


# A sample whose valves sit at their limits in more of the cycles than the base set's, by
# more than this share, is no candidate: a force loop too fast for the rate chatters between
# the limits at half the rate and holds the rods still, and rods held still score a small
# synchronization error (docs/tuning.md, "What tune does not choose").
SATURATED_MARGIN = 0.05


def held(row: dict, base: dict) -> bool:
    """Whether a scored row is a candidate: stable, finite, and its valves at their limits in
    at most SATURATED_MARGIN more of the cycles than the base set's."""
    return bool(row["stable"] and row["finite"]
                and row["valve_saturated_fraction"]
                <= base["valve_saturated_fraction"] + SATURATED_MARGIN)


def set_aside(row: dict, base: dict) -> bool:
    """Whether a row ran to a finite result and is still no candidate: its valves held at
    their limits (what the summary counts and the figure marks)."""
    return bool(row["finite"]) and not held(row, base)


def choose(rows: list[dict], base: dict, tolerance_pct: float) -> tuple[dict, str]:
    """The chosen trade-off among ``rows`` (candidates, base included) and the rule's words."""
    limit = base["track_m"] * (1.0 + tolerance_pct / 100.0)
    eligible = [r for r in rows if r["track_m"] <= limit]
    rule = (f"lowest max |y1-y2| among the gain sets whose max |r-y| is at most the base "
            f"set's + {tolerance_pct:g} % ({limit:.4g} m)")
    if not eligible:  # the base set is unstable or diverged: no reference to stay near
        eligible = [min(rows, key=lambda r: (r["track_m"], r["sync_m"]))]
        rule += "; none qualified, so the lowest max |r-y|"
    return min(eligible, key=lambda r: (r["sync_m"], r["track_m"])), rule


# --- the YAML a user passes to --gains -----------------------------------------------------

def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # the shortest text that reads back as the same float
    return str(value)


def gains_yaml(gains: GainSet, comment: Sequence[str] = ()) -> str:
    """A gain-set file in the layout of config/gains/default.yaml."""
    # Each line of text its own comment line: a --set VALUE quoted in one may hold a newline.
    lines = [f"# {line}" if line else "#"
             for text in comment for line in (text.splitlines() or [""])]
    for section, cls in (("pid", PidGains), ("force_adjust", ForceAdjustGains)):
        lines += ["", f"{section}:"]
        values = getattr(gains, section)
        for f in dataclasses.fields(cls):
            lines.append(f"  {f.name}: {_yaml_value(getattr(values, f.name))}")
    return "\n".join(lines) + "\n"


def write_gains(path: Path, gains: GainSet, comment: Sequence[str] = ()) -> GainSet:
    """Write ``gains`` as YAML and read it back through the config loader: the set a later
    ``--gains path`` will load, checked to be the very same values."""
    path.write_text(gains_yaml(gains, comment))
    loaded = load_gains(path)
    if (loaded.pid, loaded.force_adjust) != (gains.pid, gains.force_adjust):
        raise RuntimeError(f"{path} does not read back as the gains written")
    return loaded


# --- the sweep -----------------------------------------------------------------------------

@dataclass
class TuneResult:
    rows: list[dict]  # one per sample, in sample order
    base: dict  # the base gain set, scored the same way
    front: list[dict]  # the Pareto front, by increasing sync error
    chosen: dict
    rule: str
    gains_file: Path | None
    meta: dict
    timing: dict


def _row(index: int, factors: dict[str, float], gains: GainSet, params: Sequence[str],
         controller: str, plant: PlantConfig) -> dict:
    # Theorem 1 is a condition on pid_rise's loop; pid and pid_prop have none to meet.
    problems = stability_problems(gains.force_adjust, plant) if controller == "pid_rise" else []
    return {
        "sample": index,
        "factors": factors,
        "gains": {p: gain_value(gains, p) for p in params},
        "stable": not problems,
        "problems": [message for _key, message in problems],
        "finite": None,
        "valve_saturated_fraction": None,
        "sync_error_max_m": None,
        "tracking_error_max_m": None,
        "sync_m": None,
        "track_m": None,
        "pareto": False,
        "chosen": False,
    }


def _score_rows(rows: dict[int, dict], results: list, windows: Sequence[str]) -> None:
    for index, metrics, finite, saturated in results:
        row = rows[index]
        row["finite"] = finite
        row["valve_saturated_fraction"] = saturated
        row["sync_error_max_m"] = metrics["sync_error_max_m"]
        row["tracking_error_max_m"] = metrics["tracking_error_max_m"]
        row["sync_m"], row["track_m"] = _scores(metrics, windows)


def _check_request(config: Config, case: str, controller: str, params: Sequence[str],
                   samples: int, windows: Sequence[str]) -> None:
    if case not in config.cases:
        raise ValueError(f"unknown case {case!r}; known: {', '.join(config.cases)}")
    if controller not in DEFAULT_PARAMS:
        raise ValueError(f"unknown controller {controller!r}; known: "
                         f"{', '.join(DEFAULT_PARAMS)}")
    for p in params:
        if p not in PARAMS:
            raise ValueError(f"unknown gain {p!r}; known: {', '.join(PARAMS)}")
        if isinstance(gain_value(config.gains, p), str):
            raise ValueError(f"{p} is {gain_value(config.gains, p)} in gain set "
                             f"'{config.gains.name}': the draws are numbers; give the base "
                             f"set one (--set gains.{PARAMS[p]}.{p}=0.5, for instance)")
        if not gain_value(config.gains, p) > 0:
            why = ("the draws are recorded as factors of it" if p in BOUNDED
                   else "a log-uniform factor cannot move it")
            raise ValueError(f"{p} is {gain_value(config.gains, p):g} in gain set "
                             f"'{config.gains.name}': {why}")
    if samples < 1:
        raise ValueError(f"--samples takes a number >= 1, got {samples}")
    known_windows = [window_label(*w) for w in config.runtime.windows_s]
    for w in windows:
        if w not in known_windows:
            raise ValueError(f"unknown window {w!r}; runtime.yaml has {', '.join(known_windows)}")


def tune(config: Config, case: str, controller: str, *, samples: int = 1000, seed: int = 0,
         span: float = 10.0, method: str = "lhs", params: Sequence[str] | None = None,
         windows: Sequence[str] = DEFAULT_WINDOWS, tolerance_pct: float = 10.0,
         duration_s: float | None = None, workers: int | None = None,
         executor: str | None = None, serial_baseline: bool = False,
         progress: bool = True, gains_file: Path | None = None) -> TuneResult:
    """Sample, filter by the stability conditions, simulate, and pick the trade-off; writes
    the chosen gain set to ``gains_file`` if given."""
    params = tuple(params) if params else DEFAULT_PARAMS.get(controller, ())
    _check_request(config, case, controller, params, samples, windows)
    base_gains = config.gains
    factors = draw_factors(params, base_gains, samples, seed, span, method)
    gain_sets = {-1: base_gains}
    rows: dict[int, dict] = {}
    for i in range(samples):
        f = {p: float(factors[i, j]) for j, p in enumerate(params)}
        gain_sets[i] = with_values(base_gains, {p: gain_value(base_gains, p) * f[p]
                                                for p in params}, name=f"tune-{i}")
        rows[i] = _row(i, f, gain_sets[i], params, controller, config.plant)
    todo = [Sample(i, gain_sets[i]) for i, r in rows.items() if r["stable"]]
    base = _row(-1, dict.fromkeys(params, 1.0), base_gains, params, controller, config.plant)
    # The base set in this process first: warms numba here, so forked workers start warm.
    _score_rows({-1: base}, evaluate_chunk(chunked([Sample(-1, base_gains)], config, case,
                                                   controller, duration_s, 1)[0]), windows)

    def make_chunks(slots: int) -> list[Chunk]:
        return chunked(todo, config, case, controller, duration_s, slots)

    warm = (portable(config), case)
    start, cpu = time.perf_counter(), cpu_seconds()
    results = execute(evaluate_chunk, make_chunks, workers=workers, executor_spec=executor,
                      progress=Progress(len(todo), "tune", enabled=progress), warm=warm)
    wall = time.perf_counter() - start
    _score_rows(rows, results, windows)
    timing: dict[str, Any] = {
        "evaluated": len(todo), "wall_s": wall,
        "samples_per_s": len(todo) / wall if wall > 0 else math.inf,
        "workers": executor or (usable_cpus() if workers is None else workers),
        # CPU used on this machine (not the dask workers'): wall x the cores the run got
        "cpu_s": None if executor else cpu_seconds() - cpu}
    if serial_baseline:
        start, cpu = time.perf_counter(), cpu_seconds()
        serial = execute(evaluate_chunk, make_chunks, workers=1)
        timing["serial_wall_s"] = time.perf_counter() - start
        timing["serial_cpu_s"] = cpu_seconds() - cpu
        timing["serial_samples_per_s"] = len(todo) / timing["serial_wall_s"]
        timing["speedup_vs_serial"] = timing["serial_wall_s"] / wall
        timing["serial_identical"] = serial == results

    candidates = [r for r in rows.values() if held(r, base)]
    if base["stable"] and base["finite"]:
        candidates.append(base)
    if not candidates:
        raise ValueError("no sample met the stability conditions and ran to a finite result "
                         "without holding its valves at their limits")
    front = [candidates[i] for i in pareto_front(
        np.array([[r["sync_m"], r["track_m"]] for r in candidates]))]
    for r in front:
        r["pareto"] = True
    chosen, rule = choose(candidates, base, tolerance_pct)
    chosen["chosen"] = True
    meta = {"case": case, "controller": controller, "samples": samples, "seed": seed,
            "method": method, "span": span, "params": list(params), "windows": list(windows),
            "tracking_tolerance_pct": tolerance_pct, "duration_s": duration_s,
            "config": str(config.directory), "overrides": list(config.overrides),
            "base_gains": base_gains.name,
            "kept": sum(r["stable"] for r in rows.values()),
            "rejected": sum(not r["stable"] for r in rows.values()),
            "diverged": sum(r["finite"] is False for r in rows.values()),
            "saturating": sum(set_aside(r, base) for r in rows.values())}
    if gains_file is not None:
        chosen_gains = gain_sets[chosen["sample"]]
        write_gains(gains_file, replace(chosen_gains, force_adjust=replace(
            chosen_gains.force_adjust, enforce_stability_conditions=True)),
            _yaml_comment(meta, base, chosen, rule))
    return TuneResult(rows=list(rows.values()), base=base, front=front, chosen=chosen,
                      rule=rule, gains_file=gains_file, meta=meta, timing=timing)


def choose_across_cases(results: dict[str, TuneResult], tolerance_pct: float,
                        guards: dict[str, tuple[TuneResult, float, float]] | None = None
                        ) -> tuple[int, dict[str, float], str]:
    """One gain set for several cases, tuned with the same samples (same seed, span and
    params): each sample is scored by its worst ratio to the base set over the cases, for sync
    and for tracking; the choice is the lowest sync ratio among the samples whose tracking
    ratio is at most 1 + tolerance in every case (the base set, 1 and 1, takes part).
    ``guards``: label -> (the same samples run on another plant, ceilings of max |y1-y2| and
    of max |r-y| in m); they only constrain the choice: there a sample must stay at or below
    both (the plain PID's errors there, say: a set that rings up on a softer load or at a
    slower rate is not chosen). Returns (sample index, -1 for the base set; its sync ratio per
    case; the rule's words)."""
    cases = list(results)
    guards = guards or {}
    first = results[cases[0]]
    limit = 1.0 + tolerance_pct / 100.0
    scored: list[tuple[float, float, int]] = [(1.0, 1.0, -1)]
    for i, row in enumerate(first.rows):
        rows = [results[c].rows[i] for c in cases]
        if not all(held(r, results[c].base) for c, r in zip(cases, rows, strict=True)):
            continue
        if not all(held(g.rows[i], g.base)
                   and g.rows[i]["sync_m"] <= sync_top and g.rows[i]["track_m"] <= track_top
                   for g, sync_top, track_top in guards.values()):
            continue
        pairs = list(zip(cases, rows, strict=True))
        sync = max(r["sync_m"] / results[c].base["sync_m"] for c, r in pairs)
        track = max(r["track_m"] / results[c].base["track_m"] for c, r in pairs)
        scored.append((sync, track, row["sample"]))
    sync, track, index = min((s for s in scored if s[1] <= limit), key=lambda s: (s[0], s[1]))
    per_case = {c: (results[c].base if index < 0 else results[c].rows[index])["sync_m"]
                / results[c].base["sync_m"] for c in cases}
    rule = (f"lowest worst-case ratio of max |y1-y2| to the base set's over {', '.join(cases)}, "
            f"among the gain sets whose max |r-y| is at most the base set's + {tolerance_pct:g} "
            "% in every case")
    for label, (_result, sync_top, track_top) in guards.items():
        rule += (f", and on {label} a max |y1-y2| at most {sync_top:.6g} m and a max |r-y| at "
                 f"most {track_top:.6g} m")
    return index, per_case, rule


def _ranges(meta: dict) -> str:
    """What was drawn: "x1/10..x10 on kr, k1_1_s", and each bounded parameter's interval."""
    scaled = [p for p in meta["params"] if p not in BOUNDED]
    parts = [f"x1/{meta['span']:g}..x{meta['span']:g} on {', '.join(scaled)}"] if scaled else []
    parts += [f"{p} in [{BOUNDED[p][0]:g}, {BOUNDED[p][1]:g}]" for p in meta["params"]
              if p in BOUNDED]
    return "; ".join(parts)


def _yaml_comment(meta: dict, base: dict, chosen: dict, rule: str) -> list[str]:
    label = "the base set" if chosen["sample"] < 0 else f"sample {chosen['sample']}"
    lines = [f"Chosen by ehs-rt tune (case {meta['case']}, controller {meta['controller']}, "
             f"{meta['samples']} samples, {meta['method']}, seed {meta['seed']}, "
             f"{_ranges(meta)} around gain set '{meta['base_gains']}'): {label}.",
             f"Rule: {rule}.",
             f"Over the windows {', '.join(meta['windows'])} s: max |y1-y2| = "
             f"{chosen['sync_m']:.6g} m (base {base['sync_m']:.6g}), max |r-y| = "
             f"{chosen['track_m']:.6g} m (base {base['track_m']:.6g}).",
             "Tuned on one case: check the others (ehs-rt reproduce --gains THIS_FILE)."]
    if meta["overrides"]:
        # The plant, cases, ... tuned on were not the files': say so where the gains go.
        lines.append(f"Tuned with{set_args_text(meta['overrides'])}: the gains.* ones are in "
                     "these values; give the others with this file.")
    return lines


# --- output --------------------------------------------------------------------------------

def write_results(out_dir: Path, result: TuneResult) -> list[Path]:
    """results.json (everything), results.csv (a row per sample, the base set first)."""
    meta = result.meta
    tag = f"{meta['case']}_{meta['controller']}"
    json_path = out_dir / f"tune_{tag}.json"
    doc = {**meta, "rule": result.rule, "gains_file": str(result.gains_file or ""),
           "base": result.base, "chosen": result.chosen, "pareto": result.front,
           "timing": result.timing, "rows": result.rows}
    json_path.write_text(json.dumps(doc, indent=1) + "\n")
    csv_path = out_dir / f"tune_{tag}.csv"
    windows = list(result.base["sync_error_max_m"] or {})
    params = meta["params"]
    with csv_path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["sample", "stable", "finite", "valve_saturated_fraction", "pareto", "chosen",
                    "sync_m", "track_m",
                    *[f"factor_{p}" for p in params], *params,
                    *[f"sync_{x}" for x in windows], *[f"track_{x}" for x in windows],
                    "problems"])
        for r in [result.base, *result.rows]:
            sync = r["sync_error_max_m"] or {}
            track = r["tracking_error_max_m"] or {}
            w.writerow([r["sample"], r["stable"], r["finite"], _num(r["valve_saturated_fraction"]),
                        r["pareto"], r["chosen"],
                        _num(r["sync_m"]), _num(r["track_m"]),
                        *[repr(r["factors"][p]) for p in params],
                        *[repr(r["gains"][p]) for p in params],
                        *[_num(sync.get(x)) for x in windows],
                        *[_num(track.get(x)) for x in windows], "; ".join(r["problems"])])
    return [json_path, csv_path]


def _num(value: float | None) -> str:
    return "" if value is None else repr(value)


def pareto_figure(path: Path, result: TuneResult) -> None:
    """All kept samples (log-log, left) and the neighbourhood of the front (linear, right)."""
    import matplotlib  # the optional 'figures' extra: only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    m = result.meta
    b, c, front = result.base, result.chosen, result.front
    ok = [r for r in result.rows if held(r, b)]
    still = [r for r in result.rows if set_aside(r, b)]
    limit = b["track_m"] * (1 + m["tracking_tolerance_pct"] / 100)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax in axes:
        ax.scatter([r["track_m"] * 1e3 for r in ok], [r["sync_m"] * 1e3 for r in ok], s=6,
                   color="0.65", label=f"candidates ({len(ok)} of {m['samples']})")
        if still:
            ax.scatter([r["track_m"] * 1e3 for r in still], [r["sync_m"] * 1e3 for r in still],
                       s=8, marker="x", color="tab:orange", lw=0.6,
                       label=f"valves held at their limits ({len(still)}): not candidates")
        ax.plot([r["track_m"] * 1e3 for r in front], [r["sync_m"] * 1e3 for r in front],
                "o-", color="tab:blue", ms=4, lw=1.2, label=f"Pareto front ({len(front)})")
        ax.plot(b["track_m"] * 1e3, b["sync_m"] * 1e3, "s", color="tab:red", ms=8,
                label=f"base set '{m['base_gains']}'")
        ax.axvline(limit * 1e3, color="tab:red", ls=":", lw=1,
                   label=f"base tracking + {m['tracking_tolerance_pct']:g} %")
        ax.plot(c["track_m"] * 1e3, c["sync_m"] * 1e3, "*", color="tab:green", ms=14,
                label="chosen")
        ax.set_xlabel(f"max |r - y| over {', '.join(m['windows'])} s / mm")
        ax.set_ylabel(f"max |y1 - y2| over {', '.join(m['windows'])} s / mm")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_xscale("log")
    axes[0].set_yscale("log")
    for axis in (axes[0].xaxis, axes[0].yaxis):
        axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
        axis.set_minor_formatter(NullFormatter())
    axes[0].set_title("all simulated samples")
    axes[0].legend(fontsize=8)
    x_hi = max(limit, max(r["track_m"] for r in front)) * 1.15
    x_lo = min(r["track_m"] for r in front) * 0.9
    near = [r for r in [*ok, b] if r["track_m"] <= x_hi]
    y_lo = min(r["sync_m"] for r in near)
    y_hi = min(max(r["sync_m"] for r in near), 1.5 * max(b["sync_m"], c["sync_m"]))
    pad = 0.05 * (y_hi - y_lo) or 0.05 * y_hi
    axes[1].set_xlim(x_lo * 1e3, x_hi * 1e3)
    axes[1].set_ylim((y_lo - pad) * 1e3, (y_hi + pad) * 1e3)
    axes[1].set_title("near the front")
    fig.suptitle(f"tune: {m['case']}, {m['controller']}, {m['samples']} samples "
                 f"({m['method']}, seed {m['seed']})", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _format_row(r: dict, params: Sequence[str]) -> str:
    label = "base" if r["sample"] < 0 else str(r["sample"])
    return (f"{label:>6} {r['sync_m']:>11.4e} {r['track_m']:>11.4e} "
            + " ".join(f"{r['gains'][p]:>11.4g}" for p in params))


def print_summary(result: TuneResult, out: TextIO | None = None, most: int = 20) -> None:
    out = out if out is not None else sys.stdout
    m, t, b, c = result.meta, result.timing, result.base, result.chosen
    print(f"tune: case {m['case']}, controller {m['controller']}, {m['samples']} samples "
          f"({m['method']}, seed {m['seed']}): {_ranges(m)} around gain set "
          f"'{m['base_gains']}'", file=out)
    print(f"  {m['kept']} meet the stability conditions, {m['rejected']} rejected; "
          f"{m['diverged']} diverged; {m['saturating']} held their valves at their limits "
          f"(in more than the base set's {100 * b['valve_saturated_fraction']:.1f} % + "
          f"{100 * SATURATED_MARGIN:g} % of the cycles: not candidates)", file=out)
    print(f"Pareto front of max |y1-y2| vs max |r-y| over {', '.join(m['windows'])} s "
          f"({len(result.front)} point{'s' if len(result.front) != 1 else ''}):", file=out)
    params = m["params"]
    print(f"{'sample':>6} {'sync / m':>11} {'track / m':>11} "
          + " ".join(f"{p:>11}" for p in params), file=out)
    front = result.front
    shown = front if len(front) <= most else [
        front[round(i * (len(front) - 1) / (most - 1))] for i in range(most)]
    for r in shown:
        print(_format_row(r, params) + ("   <- chosen" if r is c or r["chosen"] else ""),
              file=out)
    if len(shown) < len(front):
        print(f"  ({len(front) - len(shown)} more in the JSON)", file=out)
    print(f"base:   max |y1-y2| {b['sync_m']:.4e} m, max |r-y| {b['track_m']:.4e} m", file=out)
    label = "the base set" if c["sample"] < 0 else f"sample {c['sample']}"
    print(f"chosen: {label}: max |y1-y2| {c['sync_m']:.4e} m "
          f"({100 * (c['sync_m'] / b['sync_m'] - 1):+.1f} %), max |r-y| {c['track_m']:.4e} m "
          f"({100 * (c['track_m'] / b['track_m'] - 1):+.1f} %)", file=out)
    print(f"  rule: {result.rule}", file=out)
    cores = (f" (CPU {t['cpu_s']:.2f} s: {t['cpu_s'] / t['wall_s']:.2f} cores busy)"
             if t.get("cpu_s") is not None and t["wall_s"] > 0 else "")
    print(f"{t['evaluated']} simulations in {t['wall_s']:.2f} s on {t['workers']} worker(s): "
          f"{t['samples_per_s']:.0f} samples/s{cores}", file=out)
    if "serial_wall_s" in t:
        print(f"single process, same samples, same run: {t['serial_wall_s']:.2f} s, "
              f"{t['serial_samples_per_s']:.0f} samples/s (CPU {t['serial_cpu_s']:.2f} s); "
              f"parallel / single {t['speedup_vs_serial']:.2f}x; results identical: "
              f"{'yes' if t['serial_identical'] else 'NO'}", file=out)


# --- the command ---------------------------------------------------------------------------

def cmd_tune(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    gains_file = out_dir / f"tuned_{args.case}_{args.controller}.yaml"
    params = [p.strip() for p in args.params.split(",") if p.strip()] if args.params else None
    windows = [w.strip() for w in args.windows.split(",") if w.strip()]
    result = tune(config, args.case, args.controller, samples=args.samples, seed=args.seed,
                  span=args.span, method=args.method, params=params, windows=windows,
                  tolerance_pct=args.tracking_tolerance, duration_s=args.duration,
                  workers=args.workers, executor=args.executor,
                  serial_baseline=args.serial_baseline, progress=not args.quiet,
                  gains_file=gains_file)
    if config.cases[args.case].trajectory.kind == "square":
        print("tune: warning: on a square wave max |r-y| is set by the steps, and a loop too "
              "slow to reach the next level before the edge scores lower than one that "
              "follows; read the tracking axis with care (docs/tuning.md)", file=sys.stderr)
    files = write_results(out_dir, result)
    if not args.no_figures:
        try:
            figure = out_dir / f"tune-pareto-{args.case}-{args.controller}.png"
            pareto_figure(figure, result)
            files.append(figure)
        except ImportError as exc:
            print(f"figure skipped: {exc} (pip install 'ehs-rt[figures]')", file=sys.stderr)
    print_summary(result)
    print("wrote " + ", ".join(str(f) for f in [gains_file, *files]))
    replay = (f"ehs-rt simulate --case {args.case} --controller {args.controller} "
              f"--gains {gains_file}")
    if args.config:
        replay += f" --config {args.config}"
    # The gains.* overrides are in the values of the file written; the others are not.
    replay += set_args_text(o for o in config.overrides if not o.startswith("gains."))
    if args.duration is not None:
        replay += f" --duration {args.duration:g}"
    print(f"replay: {replay} --metrics-json FILE")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``tune`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser(
        "tune", help="sweep gain sets offline; the sync / tracking Pareto front and a gain "
                     "set for --gains")
    add_config_args(p)
    p.add_argument("--case", default="sine", help="a case of cases.yaml (e.g. sine, square)")
    p.add_argument("--controller", choices=sorted(DEFAULT_PARAMS), default="pid_rise",
                   help="the controller whose gains are swept")
    p.add_argument("--samples", type=int, default=1000, metavar="N", help="gain sets to draw")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the draws")
    p.add_argument("--out", metavar="DIR", default="out/tune",
                   help="directory of the sweep's results, figures and gains YAML")
    add_executor_args(p, "chunks")
    p.add_argument("--params", default=None, metavar="LIST",
                   help="gains to vary, comma-separated (default: "
                        + "; ".join(f"{c}: {','.join(ps)}" for c, ps in DEFAULT_PARAMS.items())
                        + f"; any of {', '.join(PARAMS)}; cylinder2_share is drawn uniformly "
                        f"in [{BOUNDED['cylinder2_share'][0]:g}, "
                        f"{BOUNDED['cylinder2_share'][1]:g}], not by --span)")
    p.add_argument("--span", type=float, default=10.0, metavar="F",
                   help="factors log-uniform in [1/F, F] (default 10)")
    p.add_argument("--method", choices=["lhs", "random"], default="lhs",
                   help="Latin hypercube (default) or independent random draws")
    p.add_argument("--windows", default=",".join(DEFAULT_WINDOWS), metavar="LIST",
                   help="evaluation windows scored, e.g. 10-30,30-50 (runtime.yaml labels)")
    p.add_argument("--tracking-tolerance", type=float, default=10.0, metavar="PCT",
                   help="choice rule: the lowest sync error whose tracking error is at most "
                        "the base set's + PCT %% (default 10)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds simulated (default: the case's duration)")
    p.add_argument("--serial-baseline", action="store_true",
                   help="also run the same samples in this process alone and report the "
                        "speed ratio")
    p.add_argument("--no-figures", action="store_true", help="skip the Pareto PNG")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_tune)
