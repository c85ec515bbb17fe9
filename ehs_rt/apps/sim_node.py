"""``ehs-rt sim-node``: the simulated plant as CAN devices in a process of its own (HIL)."""

from __future__ import annotations

import argparse
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path

from ehs_rt import log
from ehs_rt.apps.options import add_inject_arg, add_set_arg
from ehs_rt.config import load_config
from ehs_rt.config.schema import Config, ConfigError
from ehs_rt.drivers import canopen_protocol as cp
from ehs_rt.drivers.can_backend import CONTROLLERLESS_INTERFACES, network_problem, open_bus
from ehs_rt.drivers.codec import CONTROLWORD_FRAMES
from ehs_rt.drivers.codec import frame_map as load_frame_map
from ehs_rt.drivers.simnode import SimNode, SimNodeStats
from ehs_rt.plant.stability import substeps_for
from ehs_rt.runtime import write_metrics
from ehs_rt.runtime.preflight import injection_problems


def serve(config: Config, interface: str, channel: str | None, timing: str | None,
          duration_s: float | None, stats_json: str | None = None,
          inject: tuple[str, ...] = ()) -> int:
    """Answer SYNC and valve frames on ``interface:channel`` as the simulated plant until
    ``duration_s`` has passed or SIGTERM / SIGINT; 0 when it stopped."""
    hardware = config.hardware
    channel = channel or hardware.channel
    sim_cfg = replace(hardware.sim_node, timing=timing or hardware.sim_node.timing,
                      inject=hardware.sim_node.inject + tuple(inject))
    frame_map = load_frame_map(config)
    # Before the bus opens: too few RK4 substeps for the plant is a ConfigError (exit 2).
    substeps_for(config.plant, config.period_s, file=Path(config.directory) / "plant.yaml")
    problems = injection_problems(config, inject, duration_s)
    network = network_problem(config, interface)
    if network:
        problems.append(network)
    if interface in CONTROLLERLESS_INTERFACES:
        # The controller takes an error frame there as another process's, never as bus-off.
        problems += [f"{spec}: {interface} has no CAN controller, so no bus-off to simulate "
                     "(error_frames still count as bus errors)"
                     for spec in sim_cfg.inject if spec.partition(":")[0] == "busoff"]
    if problems:
        raise ConfigError(problems)
    listen = [(frame_map[n].frame_id, frame_map[n].is_extended)
              for n in ("SYNC", "AXIS1_VALVE", "AXIS2_VALVE")]
    canopen = hardware.canopen
    if canopen is not None:
        # The nodes as CANopen devices: NMT, their SDO requests, the controller's heartbeat.
        listen.append((cp.NMT_COB_ID, False))
        listen += [(cp.SDO_RX_BASE + node.node_id, False) for node in canopen.nodes.values()]
        if canopen.controller is not None:
            listen.append((cp.HEARTBEAT_BASE + canopen.controller.node_id, False))
        # The valves' controlword RPDOs (the safe state's DISABLED); not the controller's
        # status frame: no device takes it.
        listen += [(frame_map[n].frame_id, frame_map[n].is_extended)
                   for n in CONTROLWORD_FRAMES if n in frame_map.by_name]
    bus = open_bus(interface, channel, listen, bitrate_bit_s=hardware.bitrate_bit_s)
    node = SimNode(bus, frame_map, config.plant, sim_cfg, config.period_s, canopen=canopen)
    logger = log.get()

    def on_failsafe(axis: int, time_s: float, last_frame_s: float) -> None:
        logger.warning("valve_failsafe", axis=axis + 1, time_s=round(time_s, 6),
                       last_valve_frame_s=round(last_frame_s, 6),
                       silent_s=round(time_s - last_frame_s, 6))

    node.on_failsafe = on_failsafe
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    timer = None
    if duration_s is not None:
        timer = threading.Timer(duration_s, stop.set)
        timer.daemon = True  # a SIGTERM before the duration must not wait for it
        timer.start()
    log.say(f"sim node on {interface}:{channel}, {sim_cfg.timing}, period "
            f"{config.period_s * 1e3:g} ms, valve timeout {sim_cfg.valve_timeout_s:g} s")
    start = time.monotonic()
    try:
        node.run(stop)
    finally:
        if timer is not None:
            timer.cancel()
        bus.shutdown()
    log.say(f"sim node stopped after {time.monotonic() - start:.1f} s: "
            f"{format_stats(node.stats)}")
    if stats_json:
        valves = node.valve_devices()  # a profile's CiA 408 valves: state, why fail-safe
        write_metrics(stats_json, {**node.stats.as_dict(),  # strict JSON: NaN as null
                                   **({"valves": valves} if valves else {})})
    return 0


def format_stats(stats: SimNodeStats) -> str:
    """The node's counters in a line (--stats-json has every one of them)."""
    def pair(values: list) -> str:
        return "/".join(str(v) for v in values)

    text = (f"{stats.syncs} SYNCs; frames received {stats.frames_received}, sent "
            f"{stats.frames_sent} (heartbeats {stats.heartbeats_sent}), send errors "
            f"{stats.send_errors}, receive errors {stats.receive_errors}; valve frames "
            f"accepted {pair(stats.valve_accepted)} (axis 1/2), rejected {stats.rejected}")
    causes = {k: v for k, v in stats.rejected_by_cause.items() if v}
    if causes:
        text += " (" + ", ".join(f"{k} {v}" for k, v in causes.items()) + ")"
    text += f"; fail-safe engagements {pair(stats.failsafe_engagements)}"
    extra = {"foreign writer": sum(stats.foreign_writer), "error frames": stats.error_frames,
             "saturated sensor frames": stats.sensor_saturations,
             "latency drops": stats.latency_dropped}
    text += "".join(f", {k} {v}" for k, v in extra.items() if v)
    if stats.injected:
        text += "; injected: " + ", ".join(f"{k} {v}" for k, v in stats.injected.items())
    return text


def cmd_sim_node(args: argparse.Namespace) -> int:
    config = load_config(args.config, overrides=args.overrides)
    return serve(config, interface=args.interface, channel=args.channel, timing=args.timing,
                 duration_s=args.duration, stats_json=args.stats_json, inject=tuple(args.inject))


def register(subparsers: argparse._SubParsersAction) -> None:
    """``sim-node`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser("sim-node", help="the simulated plant as CAN devices, in this "
                                               "process (HIL: the controller runs elsewhere)")
    p.add_argument("--config", metavar="DIR", default=None,
                   help="config directory (default: the package's config/)")
    # The plant is simulated here: a controller run with --set plant.* needs the same --set.
    add_set_arg(p)
    p.add_argument("--interface", default="socketcan",
                   help="python-can interface (default: socketcan)")
    p.add_argument("--channel", default=None, help="CAN channel (default: config)")
    p.add_argument("--timing", choices=["lockstep", "realtime"], default=None,
                   help="default: config/hardware.yaml sim_node.timing")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT / SIGTERM)")
    p.add_argument("--stats-json", metavar="FILE", default=None,
                   help="write the node's frame and fail-safe counters as JSON on exit")
    add_inject_arg(p, "this node")
    p.set_defaults(func=cmd_sim_node)
