"""What ``ehs-rt run`` refuses before anything opens, and ``ehs-rt check-config`` reports: one
function for both, so that a config the one passes the other does not refuse.

The config layer checks each file and the relations between files; what needs the layers
above it is here: the backend's own problems (``HardwareInterface.config_problems``: the
frame map, a simulated plant's section and RK4 substeps, a network bus outside a
loopback-only namespace, faults to inject where nothing acts on them), injections that can
never fire in the run or that no bus could carry, and the loop's settings at the rate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from ehs_rt.config.inject import (
    BRING_UP_KINDS,
    HEARTBEAT_TARGETS,
    Injection,
    InjectionError,
    max_error_frames_per_s,
    parse_injection,
)
from ehs_rt.config.schema import Config
from ehs_rt.drivers import backend_class
from ehs_rt.drivers.codec import FrameMap, FrameMapError, frame_map
from ehs_rt.hal import HardwareError


def preflight_problems(config: Config, backend: str | None = None,
                       inject: Sequence[str] = (), duration_s: float | None = None) -> list[str]:
    """Every problem that keeps ``config`` from running on ``backend`` (default: hardware.yaml's)
    with the faults ``inject`` (--inject) for ``duration_s`` (None: unknown, as for
    check-config; 0: until stopped); [] if none. Opens nothing."""
    name = backend or config.hardware.backend
    try:
        cls = backend_class(name)
    except HardwareError as exc:
        return [str(exc)]
    return (cls.config_problems(config, name, tuple(inject)) + _loop_problems(config)
            + injection_problems(config, inject, duration_s))


def injection_problems(config: Config, inject: Sequence[str] = (),
                       duration_s: float | None = None) -> list[str]:
    """The problems of hardware.yaml's sim_node.inject and of ``inject`` (--inject) in a run
    of ``duration_s`` (None: unknown; 0: until stopped), each naming where it was given (run
    and check-config through :func:`preflight_problems`, and sim-node)."""
    try:
        frames = frame_map(config)
    except FrameMapError:
        frames = None  # the backend reports it
    hardware_file = Path(config.directory) / "hardware.yaml"
    specs = [(f"{hardware_file}: sim_node.inject[{j}]", spec) for j, spec in
             enumerate(config.hardware.sim_node.inject if config.hardware.sim_node else ())]
    specs += [(f"--inject {spec}", spec) for spec in inject]
    return [f"{where}: {problem}" for where, spec in specs
            for problem in _injection_problems(config, spec, frames, duration_s)]


def _loop_problems(config: Config) -> list[str]:
    spin_s = config.runtime.loop.spin_s
    if spin_s < config.period_s:
        return []
    return [f"{Path(config.directory) / 'runtime.yaml'}: loop.spin_s (or --spin): expected "
            f"less than the period {config.period_s * 1e3:g} ms, got {spin_s:g} s (the loop "
            "would spin through every period)"]


def _node_fault_problems(config: Config, inj: Injection) -> list[str]:
    """A CANopen device's fault: a node of the profile, at time 0 for the bring-up's."""
    profile = config.hardware.canopen
    if profile is None:
        return [f"{inj.kind} is a CANopen device's fault: the {config.hardware.profile} "
                "profile has no CANopen nodes (--profile canopen)"]
    node = profile.nodes.get(inj.target)
    if node is None:
        return [f"expected a node of the {config.hardware.profile} profile "
                f"({', '.join(profile.nodes)}), got {inj.target!r}"]
    problems = []
    if inj.kind in BRING_UP_KINDS and inj.time_s != 0:
        problems.append(f"{inj.kind} acts at the bring-up, before the loop's time 0: give "
                        f"@0, got @{inj.time_s:g}")
    if inj.kind == "stuck_disabled" and (node.device_type & 0xFFFF) != 408:
        problems.append(f"stuck_disabled is a CiA 408 valve's fault; {inj.target} has device "
                        f"type 0x{node.device_type:08X}")
    return problems


def _injection_problems(config: Config, spec: str, frame_map: FrameMap | None,
                        duration_s: float | None) -> list[str]:
    """Why an injection (already parsed once, at load or by argparse) cannot act in this
    run: it starts after the run ends, lasts less than a period (so that no SYNC may fall
    in it), sends more error frames than the bus carries, or aims at a heartbeat the frame
    map does not have."""
    try:
        inj = parse_injection(spec)
    except InjectionError as exc:
        return [str(exc)]
    period_s = config.period_s
    problems = []
    if duration_s and inj.time_s >= duration_s:
        problems.append(f"starts at {inj.time_s:g} s, at or after the end of the run "
                        f"({duration_s:g} s): it never fires")
    if inj.duration_s < period_s:
        problems.append(f"for={inj.duration_s:g} s is shorter than a period "
                        f"({period_s * 1e3:g} ms): the sim node may see no SYNC in it")
    if inj.kind == "error_frames":
        limit = max_error_frames_per_s(config.hardware.bitrate_bit_s)
        if inj.value > limit:
            problems.append(f"{inj.value:g} error frames per second is more than a bus at "
                            f"hardware.yaml bitrate_bit_s {config.hardware.bitrate_bit_s:g} "
                            f"carries ({math.floor(limit)})")
    if inj.node_fault:
        problems += _node_fault_problems(config, inj)
    if (frame_map is not None and inj.target in HEARTBEAT_TARGETS
            and inj.frame not in frame_map.by_name):
        problems.append(f"the frame map has no message {inj.frame}: it never fires")
    return problems
