#!/usr/bin/env python3
"""The default force-adjust gains, chosen for pid_prop (C2) and pid_rise by one procedure.

    python tools/tune_defaults.py [--samples 1000] [--check] [--no-guards] [--set K=V]
                                  [--span F] [--out FILE]

Both controllers start from config/gains/tuning-base.yaml (the paper's PID, the blended e_f
with the tracking3 observer, k2 = kr = 0.01 V/N, k1 = 20 1/s, K = 0.05 V/s) and get the same
`ehs-rt tune` runs on both of the paper's cases: --samples Latin-hypercube draws of factors
in [1/10, 10] (tune's default span) on the gains of their own law (pid_prop: k2; pid_rise:
kr, k1, K), seed 0, and the same choice rule (`tune.choose_across_cases`: the lowest
worst-case ratio of the sync error to the base set's over the two cases, among the samples
whose tracking error is at most the base set's + 10 % in both and that hold on the guard
plants of GUARDS). The two choices are written together as config/gains/default.yaml;
--check only compares them with the file and fails on a difference.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import fields, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ehs_rt.apps import tune  # noqa: E402
from ehs_rt.config import GainSet, load_config, load_gains  # noqa: E402

BASE = ROOT / "config" / "gains" / "tuning-base.yaml"
TARGET = ROOT / "config" / "gains" / "default.yaml"
SPAN = 10.0
SEED = 0
CASES = ("sine", "square")  # the paper's two cases
# Guards, not goals: the ends of the suite's classes (docs/evaluate.md) where a set tuned on
# the default plant breaks first: a coupling softer than any of the suite's (about the oil
# column's stiffness) and the slowest control rate. A chosen set must keep the sync error
# there at or below the plain PID's, and the tracking error at most 10 % above it (the goals
# of docs/evaluate.md), so a set that is best on the default plant but rings up on a softer
# load or at a slower rate is not chosen. (label, case, --set)
GUARDS = (("sine, k_c 2e3 N/m", "sine", ("plant.coupling.stiffness_n_m=2e3",)),
          ("sine, 100 Hz", "sine", ("runtime.rate_hz=100",)))
TOLERANCE_PCT = 10.0


def tuned_defaults(samples: int, progress: bool = True, guarded: bool = True,
                   overrides: tuple[str, ...] = (), span: float = SPAN):
    """The gain set (pid_prop's k2 and pid_rise's kr, k1, K, each tuned) and the header;
    ``guarded`` False: without the guard plants (what they change); ``overrides``: --set
    values for the tuned cases' plant (another machine, a soft coupling); ``span``: the
    factors' range, x1/span..x span."""
    config = load_config(ROOT / "config", BASE, overrides=list(overrides))
    # Each guard plant with its ceilings: the plain PID's errors there, the same for both laws.
    plants = []
    for label, case, guard_set in GUARDS if guarded else ():
        # the tuned plant's own --set first, then the guard's change of it
        plant_config = load_config(ROOT / "config", BASE,
                                   overrides=[*overrides, *guard_set])
        pid_sync_m, pid_track_m = tune.run_scores(plant_config, case, "pid")
        plants.append((label, case, plant_config, pid_sync_m,
                       (1.0 + TOLERANCE_PCT / 100.0) * pid_track_m))
    chosen = {}
    lines = []
    for controller in ("pid_prop", "pid_rise"):
        results = {case: tune.tune(config, case, controller, samples=samples, seed=SEED,
                                   span=span, tolerance_pct=TOLERANCE_PCT, progress=progress)
                   for case in CASES}
        guards = {label: (tune.tune(plant_config, case, controller, samples=samples, seed=SEED,
                                    span=span, tolerance_pct=TOLERANCE_PCT, progress=progress),
                          sync_top_m, track_top_m)
                  for label, case, plant_config, sync_top_m, track_top_m in plants}
        index, ratios, _rule = tune.choose_across_cases(results, TOLERANCE_PCT,
                                                        guards=guards)
        first = results[CASES[0]]
        row = first.base if index < 0 else first.rows[index]
        chosen.update(row["gains"])
        label = "the base set" if index < 0 else f"sample {index} of {samples}"
        lines.append(f"{controller}: {label}, max |y1-y2| "
                     + ", ".join(f"x{ratio:.3f} of the base set's ({case})"
                                 for case, ratio in ratios.items()))
    gains = tune.with_values(config.gains, chosen, name="default")
    header = [
        "Default gains: the paper's PID (C1) for all three controllers, plus the internal-force",
        "terms on the blended e_f (docs/paper-notes.md, sections 2-3). pid uses `pid` only;",
        "pid_prop (C2) adds u_F = -k2 e_f with its own k2; pid_rise adds eq. (16) with k2 = kr",
        "(eq. 17). Written by `python tools/tune_defaults.py`: the same `ehs-rt tune` procedure",
        f"and budget for both laws ({' and '.join(CASES)}, {samples} samples, "
        f"x1/{span:g}..x{span:g}, seed {SEED},",
        ("guarded by " + " and by ".join(g[0] for g in GUARDS) + ";") if guarded else
        "without the guards;",
        "from gains/tuning-base.yaml; docs/tuning.md, \"The default gains\"):",
        *lines,
    ]
    return replace(gains, force_adjust=replace(gains.force_adjust,
                                               enforce_stability_conditions=True)), header


def gain_differences(current: GainSet, chosen: GainSet, rel_tol: float = 1e-12) -> list[str]:
    """The pid and force_adjust fields where ``chosen`` differs from ``current``: a number
    beyond ``rel_tol`` of it, anything else at all. The tolerance is a few ulps: the factors
    are powers of the span, and numpy builds and CPUs may round the last bit of a power
    differently (one came out with robust_gain_v_s 2e-17 below the file's 0.12052409858180835)."""
    differ = []
    for group in ("pid", "force_adjust"):
        a, b = getattr(current, group), getattr(chosen, group)
        for f in fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            numbers = all(isinstance(v, float) for v in (x, y))
            if (not math.isclose(x, y, rel_tol=rel_tol, abs_tol=0.0) if numbers else x != y):
                differ.append(f"{group}.{f.name}: {x!r} in the file, {y!r} chosen")
    return differ


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--check", action="store_true",
                    help="compare with config/gains/default.yaml instead of writing it")
    ap.add_argument("--no-guards", action="store_true",
                    help="what the procedure chooses without its guard plants, printed (and "
                         "written only to an --out given): what the guards change")
    ap.add_argument("--out", type=Path, default=None,
                    help="where to write the gain set (default: config/gains/default.yaml)")
    ap.add_argument("--set", action="append", default=[], metavar="FILE.key.path=VALUE",
                    help="a config value for the tuned cases (as ehs-rt's --set), e.g. "
                         "plant.coupling.stiffness_n_m=1e4; with it nothing is written but "
                         "to an --out given")
    ap.add_argument("--span", type=float, default=SPAN,
                    help=f"the factors' range, x1/SPAN..xSPAN (default {SPAN:g}); another "
                         "span writes nothing but to an --out given")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    gains, header = tuned_defaults(args.samples, progress=not args.quiet,
                                   guarded=not args.no_guards, overrides=tuple(args.set),
                                   span=args.span)
    if args.set:
        header.append("tuned with --set " + " --set ".join(args.set))
    if (args.no_guards or args.set or args.span != SPAN) and args.out is None:
        print(tune.gains_yaml(gains, header))
        return 0
    if args.check:
        current = load_gains(TARGET)
        differ = gain_differences(current, gains)
        same = not differ
        print("default.yaml is what the procedure chooses" if same else
              "default.yaml differs from what the procedure chooses ("
              + "; ".join(differ) + "):\n" + tune.gains_yaml(gains, header))
        return 0 if same else 1
    out = args.out or TARGET
    tune.write_gains(out, gains, header)
    print("\n".join(header))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
