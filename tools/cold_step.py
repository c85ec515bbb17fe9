#!/usr/bin/env python3
"""How much slower one controller step is when it follows a sleep (docs/performance.md).

    python tools/cold_step.py [--cycles 400]

Times Controller.step (10 calls, averaged) back to back, right after a 5 ms sleep and right
after a 5 ms spin, alternating the three so that all see the same machine.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ehs_rt.config import load_config
from ehs_rt.control.controllers import Controller


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cycles", type=int, default=400)
    args = parser.parse_args()
    config = load_config()
    controller = Controller("pid_rise", config.gains, config.plant.cylinders)
    controller.warm_up()
    meas = np.zeros(7)
    samples: dict[str, list[float]] = {"back to back": [], "after a 5 ms sleep": [],
                                       "after a 5 ms spin": []}
    for _ in range(args.cycles):
        for mode, times in samples.items():
            if mode == "after a 5 ms sleep":
                time.sleep(0.005)
            elif mode == "after a 5 ms spin":
                end = time.perf_counter() + 0.005
                while time.perf_counter() < end:
                    pass
            t0 = time.perf_counter()
            for _ in range(10):
                controller.step(meas, 0.1, 0.005)
            times.append((time.perf_counter() - t0) / 10)
    for mode, times in samples.items():
        us = np.array(times) * 1e6
        print(f"Controller.step {mode:>20}: median {np.median(us):6.2f} us, "
              f"p99 {np.percentile(us, 99):6.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
