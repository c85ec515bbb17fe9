"""Two `ehs-rt evaluate` results side by side: per scenario, one controller's worst tracking
and synchronization error over the goal windows after the start (10-30 s, 30-50 s), in each run,
and their ratio, then the summary (median, range, where the new one is worse).

    ehs-rt evaluate --out /tmp/base --no-figures --quiet
    ehs-rt evaluate --gains config/gains/example-rig.yaml --out /tmp/rig --no-figures --quiet
    python tools/compare_evaluate.py /tmp/base/results.json /tmp/rig/results.json

docs/tuning.md ("An example rig's gain set") has its output for the shipped suite.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ehs_rt.apps.evaluate import GOAL_WINDOWS, window_error  # noqa: E402


def worst_m(run: dict, metric: str) -> float:
    """The largest error of evaluate's goal windows (the start from rest is the same in every
    run, not what a term changes); inf when one has no finite value or none was reached."""
    values = [window_error(run, metric, w) for w in GOAL_WINDOWS if w in run[metric]]
    return max(values) if values else float("inf")


def compare(base: dict, new: dict, controller: str) -> list[tuple]:
    """(scenario, tracking base, tracking new, sync base, sync new) in m, base's order."""
    missing = sorted(set(base["scenarios"]) ^ set(new["scenarios"]))
    if missing:
        raise ValueError(f"the two results differ in their scenarios: {', '.join(missing)}")
    rows = []
    for name, runs in base["scenarios"].items():
        a, b = runs[controller], new["scenarios"][name][controller]
        rows.append((name, worst_m(a, "tracking_error_max_m"), worst_m(b, "tracking_error_max_m"),
                     worst_m(a, "sync_error_max_m"), worst_m(b, "sync_error_max_m"),
                     a["diverged"] or b["diverged"]))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("base", type=Path, help="results.json of the baseline")
    parser.add_argument("new", type=Path, help="results.json to compare with it")
    parser.add_argument("--controller", default="pid_rise",
                        choices=("pid", "pid_prop", "pid_rise"))
    args = parser.parse_args(argv)
    try:
        base, new = (json.loads(p.read_text()) for p in (args.base, args.new))
        rows = compare(base, new, args.controller)
    except (OSError, ValueError, KeyError) as exc:
        print(f"compare_evaluate: {exc}", file=sys.stderr)
        return 2
    print(f"| scenario ({args.controller}) | tracking base / mm | new / mm | ratio "
          "| sync base / mm | new / mm | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, t0, t1, s0, s1, diverged in rows:
        mark = " (diverged)" if diverged else ""
        print(f"| {name}{mark} | {t0 * 1e3:.2f} | {t1 * 1e3:.2f} | {t1 / t0:.2f} "
              f"| {s0 * 1e3:.4f} | {s1 * 1e3:.4f} | {s1 / s0:.2f} |")
    for label, i, j in (("tracking", 1, 2), ("sync", 3, 4)):
        ratios = [r[j] / r[i] for r in rows]
        worse = [r[0] for r in rows if r[j] > 1.01 * r[i]]
        print(f"{label}: ratio new / base median {statistics.median(ratios):.2f}, "
              f"range {min(ratios):.2f}-{max(ratios):.2f}; worse by more than 1 % on "
              f"{len(worse)} of {len(rows)}" + (f" ({', '.join(worse)})" if worse else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
