"""A busy machine on demand, for benchmarks: processes that stream through a large array.

    python tools/busy.py [--processes N] [--seconds S] [--mb M]

Each process sums a fresh M MB array over and over (memory traffic that evicts the caches
the loop's cycle would find warm, as other work on a shared controller does) until S seconds
have passed, then exits. Run it beside ``ehs-rt bench --loop`` to see how the cycle's work
moves with the load (docs/performance.md). Bounded in time; no output.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time

import numpy as np


def _stream(seconds: float, mb: float) -> None:
    data = np.ones(int(mb * 1e6 / 8))
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        data.sum()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--processes", type=int, default=1, help="busy processes (default 1)")
    p.add_argument("--seconds", type=float, default=60.0, help="how long (default 60)")
    p.add_argument("--mb", type=float, default=64.0, help="array size per process, MB")
    args = p.parse_args()
    if not (1 <= args.processes <= 64 and 0 < args.seconds <= 3600 and 1 <= args.mb <= 4096):
        p.error("--processes 1..64, --seconds up to 3600, --mb 1..4096")
    procs = [multiprocessing.Process(target=_stream, args=(args.seconds, args.mb))
             for _ in range(args.processes)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join()


if __name__ == "__main__":
    main()
