"""How much the loop's own work moves between runs, and two checkouts against each other.

    python tools/work_spread.py [--runs N] [--seconds S] [--rate HZ] CHECKOUT [CHECKOUT ...]

Runs ``ehs-rt run --backend virtual`` (realtime, the sine case, pid_rise) N times in each
checkout, alternating between them, each with that checkout's own ``.venv``, and prints
every run's work p50 / p99 (µs, from ``--metrics-json``) and the median of each checkout's
runs. One checkout twice (``. .``) shows the spread of identical code; two checkouts (say a
``git worktree`` of an older commit and this one) compare them under the same drift of the
machine. Each run is bounded by ``--seconds``; runs go to loopback only (in-process bus).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import tempfile
from pathlib import Path


def _one_run(checkout: Path, seconds: float, rate_hz: float, channel: str) -> tuple[float, float]:
    exe = checkout / ".venv" / "bin" / "ehs-rt"
    if not exe.exists():
        raise SystemExit(f"{exe} not found: set the checkout up first (README quick start)")
    with tempfile.TemporaryDirectory() as tmp:
        metrics = Path(tmp) / "m.json"
        proc = subprocess.run(
            [str(exe), "run", "--backend", "virtual", "--duration", str(seconds),
             "--rate", str(rate_hz), "--quiet", "--channel", channel,
             "--metrics-json", str(metrics)],
            cwd=checkout, capture_output=True, text=True, timeout=seconds * 4 + 120)
        if proc.returncode != 0:
            raise SystemExit(f"{checkout}: ehs-rt run exited {proc.returncode}:\n{proc.stderr}")
        work = json.loads(metrics.read_text())["timing"]["work_us"]
    return work["p50"], work["p99"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkouts", nargs="+", type=Path, metavar="CHECKOUT")
    p.add_argument("--runs", type=int, default=4, help="runs per checkout (default 4)")
    p.add_argument("--seconds", type=float, default=10.0, help="each run's length (default 10)")
    p.add_argument("--rate", type=float, default=200.0, help="control rate, Hz (default 200)")
    args = p.parse_args()
    if not (1 <= args.runs <= 100 and 1.0 <= args.seconds <= 600.0):
        p.error("--runs 1..100, --seconds 1..600")
    results: dict[int, list[tuple[float, float]]] = {j: [] for j in range(len(args.checkouts))}
    for i in range(args.runs):
        for j, checkout in enumerate(args.checkouts):
            p50, p99 = _one_run(checkout.resolve(), args.seconds, args.rate, f"spread-{i}-{j}")
            results[j].append((p50, p99))
            print(f"run {i + 1}/{args.runs}  [{j}] {checkout}: work p50 {p50:6.1f}  "
                  f"p99 {p99:6.1f} us", flush=True)
    for j, checkout in enumerate(args.checkouts):
        p50s = [r[0] for r in results[j]]
        p99s = [r[1] for r in results[j]]
        print(f"[{j}] {checkout}: median of p50 {statistics.median(p50s):.1f} us "
              f"(from {min(p50s):.1f} to {max(p50s):.1f}), median of p99 "
              f"{statistics.median(p99s):.1f} us")


if __name__ == "__main__":
    main()
