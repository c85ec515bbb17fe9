#!/usr/bin/env python3
"""How much slower a piece of the cycle is when it follows a sleep (docs/performance.md).

    python tools/cold_step.py [--cycles 400]

Times, back to back (right after the same piece ran), right after a 5 ms sleep and right
after a 5 ms spin (alternating the three so that all see the same machine), each of:

- ``Controller.step`` (10 calls, averaged);
- the five sensor frames of a cycle decoded one by one by ``FrameCodec.decode`` (the Python
  codec the receive path used before drivers/frame_kernel.py);
- the same five frames copied into the batch buffer and decoded and checked by one
  ``frame_kernel.accept_frames`` call (what ``CanBackend.read`` does now).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ehs_rt import hal
from ehs_rt.config import load_config
from ehs_rt.control.controllers import Controller
from ehs_rt.drivers import frame_kernel as fk
from ehs_rt.drivers.can_backend import sensor_table
from ehs_rt.drivers.codec import SENSOR_FRAMES, FrameMap, frame_map

MODES = ("back to back", "after a 5 ms sleep", "after a 5 ms spin")


def _frames(frame_map: FrameMap) -> tuple[list, list[bytes]]:
    codecs = [frame_map[name] for name in SENSOR_FRAMES]
    frames = []
    for codec in codecs:
        payload = bytearray(codec.dlc)
        codec.encode([0.1] * len(codec.signals), payload)
        frames.append(bytes(payload))
    return codecs, frames


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cycles", type=int, default=400)
    args = parser.parse_args()
    if args.cycles < 1:
        parser.error("--cycles must be at least 1")
    config = load_config()
    controller = Controller("pid_rise", config.gains, config.plant.cylinders)
    controller.warm_up()
    meas = np.zeros(7)
    codecs, frames = _frames(frame_map(config))
    outs = [[0.0] * len(c.signals) for c in codecs]
    table = sensor_table(codecs)
    state = fk.new_state(len(codecs))
    batch = bytearray(fk.BATCH_FRAMES * fk.FRAME_BYTES)
    batch_view = np.frombuffer(batch, dtype=np.uint8).reshape(fk.BATCH_FRAMES, fk.FRAME_BYTES)
    times = np.zeros(fk.BATCH_FRAMES)
    m = hal.Measurements()
    rejects = np.zeros(len(fk.REJECT_CAUSES), dtype=np.int64)

    def step() -> None:
        for _ in range(10):
            controller.step(meas, 0.1, 0.005)

    def codec_decode() -> None:
        for codec, frame, out in zip(codecs, frames, outs, strict=True):
            codec.decode(frame, out)

    def kernel_decode() -> None:
        for j, frame in enumerate(frames):
            at = j * fk.FRAME_BYTES
            batch[at] = j
            batch[at + 1] = 1
            batch[at + 8:at + 8 + len(frame)] = frame
        fk.accept_frames(table, state, rejects, batch_view, times, len(frames), True, 0, False,
                         m.float_rows, m.int_rows, m.valid)

    pieces = {"Controller.step": (step, 10), "5 frames, FrameCodec.decode": (codec_decode, 1),
              "5 frames, frame_kernel.accept_frames": (kernel_decode, 1)}
    for f, _ in pieces.values():
        f()
    samples = {(piece, mode): [] for piece in pieces for mode in MODES}
    for _ in range(args.cycles):
        for piece, (f, calls) in pieces.items():
            for mode in MODES:
                if mode == MODES[0]:
                    f()  # the run just before: what it touches is in the caches
                elif mode == MODES[1]:
                    time.sleep(0.005)
                elif mode == MODES[2]:
                    end = time.perf_counter() + 0.005
                    while time.perf_counter() < end:
                        pass
                t0 = time.perf_counter()
                f()
                samples[piece, mode].append((time.perf_counter() - t0) / calls)
    for (piece, mode), times_s in samples.items():
        us = np.array(times_s) * 1e6
        print(f"{piece:>38} {mode:>20}: median {np.median(us):6.2f} us, "
              f"p99 {np.percentile(us, 99):6.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
