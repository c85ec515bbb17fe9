"""A third node on a CAN bus: the attacks of docs/safety.md's threat model, to check that a
deployment (or a test bus) detects them.

    python tools/bus_intruder.py KIND --interface I --channel C [--config DIR]
                                 [--start SYNCS] [--frames N] [--limit-s S] [--out FILE.json]

KIND is one of ehs_rt.apps.safety_table.Intruder.KINDS (valve: hijack AXIS1_VALVE with the
controller's counter + 1; sync; sensor: a second AXIS1_POSITION source with the right
counter; heartbeat: NMT state stopped). It listens, and from the START-th SYNC it sees
answers the frames as the Intruder does, N frames in all, then exits (or after S seconds).
Prints "listening" once its bus is open; --out gets {"sent", "first_sync", "syncs"}
(first_sync: the SYNC counter before its first frame). udp_multicast only inside
tools/lo-netns (docs/architecture.md).
"""

from __future__ import annotations

import argparse
import json
import time

import can

from ehs_rt.apps.safety_table import Intruder
from ehs_rt.config import load_config
from ehs_rt.drivers.codec import frame_map


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("kind", choices=Intruder.KINDS)
    p.add_argument("--interface", required=True, help="python-can interface")
    p.add_argument("--channel", required=True)
    p.add_argument("--config", default="config", help="config directory (its DBC)")
    p.add_argument("--start", type=int, default=600, help="SYNCs to let pass (default 600)")
    p.add_argument("--frames", type=int, default=30, help="frames to send (default 30)")
    p.add_argument("--limit-s", type=float, default=300.0, help="give up after (default 300)")
    p.add_argument("--out", default=None, help="what it did, as JSON")
    args = p.parse_args()
    bus = can.Bus(interface=args.interface, channel=args.channel)
    intruder = Intruder(args.kind, frame_map(load_config(args.config)), args.start,
                        args.frames, bus=bus)
    print("listening", flush=True)
    give_up = time.monotonic() + args.limit_s
    try:
        while not intruder.done() and time.monotonic() < give_up:
            msg = bus.recv(0.05)
            if msg is not None and (reply := intruder.answer(msg)) is not None:
                bus.send(reply)
    finally:
        bus.shutdown()
        if args.out:
            with open(args.out, "w") as f:
                json.dump({"sent": intruder.sent, "first_sync": intruder.first_sync,
                           "syncs": intruder.syncs}, f)
    return 0 if intruder.done() else 1


if __name__ == "__main__":
    raise SystemExit(main())
