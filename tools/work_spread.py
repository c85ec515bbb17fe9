"""How much the loop's own work moves between runs, and two checkouts against each other.

    python tools/work_spread.py [--runs N] [--seconds S] [--rate HZ] [--spin S,S,...]
                                [--busy N] CHECKOUT [CHECKOUT ...]

Runs ``ehs-rt run --backend virtual`` (realtime, the sine case, pid_rise) N times in each
checkout, alternating between them, each with that checkout's own ``.venv``, and prints
every run's work p50 / p99 (µs, from ``--metrics-json``) and the median of each checkout's
runs. One checkout twice (``. .``) shows the spread of identical code; two checkouts (say a
``git worktree`` of an older commit and this one) compare them under the same drift of the
machine. ``--spin`` runs each checkout with each of the spins given (``ehs-rt run --spin``,
seconds spent spinning on the clock before each deadline instead of sleeping), alternating
too, and prints the wake-up latency and the CPU the process used in its cycles (its CPU
time less its start-up's) beside the work: what the spin buys and what it costs.
``--busy N`` runs every variant twice per round, once on the machine as it is and once
beside N processes of ``tools/busy.py`` (memory traffic that evicts the caches), and prints
how far the load moves each variant's median, and with two checkouts or more that shift
against the first checkout's: the goal "a busy machine moves the median by less than half
of what it moved it" measured under one drift of the machine. Each run is bounded by
``--seconds``; runs go to loopback only (in-process bus).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

BUSY = Path(__file__).resolve().parent / "busy.py"


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _one_run(checkout: Path, seconds: float, rate_hz: float, channel: str,
             spin_s: float | None) -> dict[str, float]:
    """One run's work and wake-up latency p50 / p99 (µs) and its CPU per second of run."""
    exe = checkout / ".venv" / "bin" / "ehs-rt"
    if not exe.exists():
        raise SystemExit(f"{exe} not found: set the checkout up first (README quick start)")
    with tempfile.TemporaryDirectory() as tmp:
        metrics = Path(tmp) / "m.json"
        cmd = [str(exe), "run", "--backend", "virtual", "--duration", str(seconds),
               "--rate", str(rate_hz), "--quiet", "--channel", channel,
               "--metrics-json", str(metrics)]
        if spin_s is not None:
            cmd += ["--spin", str(spin_s)]
        cpu0 = _children_cpu_s()
        proc = subprocess.run(cmd, cwd=checkout, capture_output=True, text=True,
                              timeout=seconds * 4 + 120)
        cpu_s = _children_cpu_s() - cpu0
        if proc.returncode != 0:
            raise SystemExit(f"{checkout}: ehs-rt run exited {proc.returncode}:\n{proc.stderr}")
        timing = json.loads(metrics.read_text())["timing"]
    work, wake = timing["work_us"], timing["wake_latency_us"]
    # The process's CPU in the cycles, what a spin costs: its whole CPU less the start-up's,
    # counted as busy all along (imports and the numba cache load are).
    loop_cpu_s = max(0.0, cpu_s - timing["startup_to_first_cycle_s"])
    return {"p50": work["p50"], "p99": work["p99"], "wake_p50": wake["p50"],
            "wake_p99": wake["p99"], "cpu_percent": 100.0 * loop_cpu_s / seconds}


@contextlib.contextmanager
def _load(processes: int, seconds: float) -> Iterator[None]:
    """``processes`` busy processes for as long as the block runs (none: nothing). Their own
    bound is ``seconds``; they are stopped, children too, when the block ends."""
    if not processes:
        yield
        return
    busy = subprocess.Popen([sys.executable, str(BUSY), "--processes", str(processes),
                             "--seconds", str(seconds)], start_new_session=True)
    try:
        yield
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(busy.pid, signal.SIGTERM)
        busy.wait()


def _spins(text: str | None) -> list[float | None]:
    if text is None:
        return [None]  # the config's own
    try:
        spins = [float(s) for s in text.split(",")]
    except ValueError:
        raise SystemExit(f"--spin {text!r}: seconds, comma-separated, e.g. 0,0.0005") from None
    if any(not 0.0 <= s < 0.01 for s in spins):
        raise SystemExit(f"--spin {text!r}: each from 0 to below 0.01 s")
    return spins


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkouts", nargs="+", type=Path, metavar="CHECKOUT")
    p.add_argument("--runs", type=int, default=4, help="runs per checkout (default 4)")
    p.add_argument("--seconds", type=float, default=10.0, help="each run's length (default 10)")
    p.add_argument("--rate", type=float, default=200.0, help="control rate, Hz (default 200)")
    p.add_argument("--spin", metavar="S,S,...",
                   help="run each checkout with each of these spins, seconds (default: the "
                        "config's)")
    p.add_argument("--busy", type=int, metavar="N", default=0,
                   help="also run every variant beside N processes of tools/busy.py, "
                        "alternating with runs without them (default: no such runs)")
    args = p.parse_args()
    if not (1 <= args.runs <= 100 and 1.0 <= args.seconds <= 600.0 and 0 <= args.busy <= 16):
        p.error("--runs 1..100, --seconds 1..600, --busy 0..16")
    loads = [0, args.busy] if args.busy else [0]
    variants = [(checkout, spin, busy) for checkout in args.checkouts
                for spin in _spins(args.spin) for busy in loads]
    results: dict[int, list[dict[str, float]]] = {j: [] for j in range(len(variants))}

    def label(j: int) -> str:
        checkout, spin, busy = variants[j]
        return (f"[{j}] {checkout}" + ("" if spin is None else f" spin {spin:g} s")
                + (f" busy {busy}" if busy else ""))

    for i in range(args.runs):
        for j, (checkout, spin, busy) in enumerate(variants):
            with _load(busy, args.seconds * 4 + 120):  # the run's own bound
                r = _one_run(checkout.resolve(), args.seconds, args.rate, f"spread-{i}-{j}",
                             spin)
            results[j].append(r)
            print(f"run {i + 1}/{args.runs}  {label(j)}: work p50 {r['p50']:6.1f}  "
                  f"p99 {r['p99']:6.1f} us; wake-up p50 {r['wake_p50']:6.1f}  p99 "
                  f"{r['wake_p99']:6.1f} us; CPU {r['cpu_percent']:5.1f} %", flush=True)
    for j in range(len(variants)):
        def med(key: str, runs: list[dict[str, float]] = results[j]) -> float:
            return statistics.median(r[key] for r in runs)
        p50s = [r["p50"] for r in results[j]]
        print(f"{label(j)}: median of p50 {med('p50'):.1f} us (from {min(p50s):.1f} to "
              f"{max(p50s):.1f}), median of p99 {med('p99'):.1f} us; wake-up p99 "
              f"{med('wake_p99'):.1f} us; CPU {med('cpu_percent'):.1f} %")
    if args.busy:
        _print_shifts(variants, results, len(variants) // len(args.checkouts))


def _print_shifts(variants: list[tuple[Path, float | None, int]],
                  results: dict[int, list[dict[str, float]]], per_checkout: int) -> None:
    """How far the busy processes move each checkout's median of p50, and that shift against
    the first checkout's at the same spin. By index, not by path: a checkout given twice
    (``. .``) is two checkouts here. Each busy variant follows its quiet one, and the
    checkouts' variants come in blocks of ``per_checkout``."""
    median = [statistics.median(r["p50"] for r in results[j]) for j in range(len(variants))]
    for j, (checkout, spin, busy) in enumerate(variants):
        if not busy:
            continue
        shift = median[j] - median[j - 1]
        line = (f"{checkout}" + ("" if spin is None else f" spin {spin:g} s")
                + f": busy {busy} moves the median of p50 by {shift:+.1f} us "
                f"({median[j - 1]:.1f} -> {median[j]:.1f})")
        if j >= per_checkout:
            first = j % per_checkout  # the first checkout's variant at this spin
            base = median[first] - median[first - 1]
            line += (f", {shift / base:.2f} x the first checkout's {base:+.1f} us" if base
                     else ", the first checkout's did not move")
        print(line)


if __name__ == "__main__":
    main()
