"""The ``virtual`` backend: the CAN backend and the simulated plant in one process.

Controller and plant share the lean in-process bus (drivers/inprocess.py), not python-can's
virtual one, whose deep copies and locked queues were a fifth of a cycle's work. The cycle
services the plant right after SYNC and after the valve frames (the backend's ``peer``): no
thread to wake, so a busy machine delays the plant and the controller together instead of
making frames miss their window. In realtime mode the plant still integrates the elapsed
monotonic time; in lockstep it advances one period per SYNC.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from ehs_rt.config.schema import Config, ConfigError
from ehs_rt.drivers.can_backend import INPROCESS, CanBackend, make_bus, wants_setpoint_frame
from ehs_rt.drivers.codec import frame_map as load_frame_map
from ehs_rt.drivers.simnode import LOCKSTEP, REALTIME, SimNode
from ehs_rt.plant.stability import substeps_problem


class VirtualBackend(CanBackend):
    """:class:`CanBackend` on an in-process bus, with the simulated plant it owns (built by
    :meth:`from_config`; without one, the devices are whatever else is on the channel)."""

    def __init__(self, *args: object, sim_node: SimNode | None = None, **kwargs: object):
        super().__init__(*args, **kwargs)
        self.sim_node = sim_node

    @classmethod
    def config_problems(cls, config: Config, name: str,
                        inject: tuple[str, ...] = ()) -> list[str]:
        """The frame map's problems, its simulated plant's section and the plant's RK4
        substeps at the control rate (the sim node checks them too; here first, naming the
        config's file); faults to inject are this backend's to act on."""
        problems = super().config_problems(config, name)
        if config.hardware.sim_node is None:
            problems.append(f"{Path(config.directory) / 'hardware.yaml'}: sim_node: missing "
                            "(the virtual backend's simulated plant is configured there)")
        substeps = substeps_problem(config.plant, config.period_s,
                                    file=Path(config.directory) / "plant.yaml")
        if substeps is not None:
            problems.append(substeps)
        return problems

    @classmethod
    def from_config(cls, config: Config, name: str, channel: str, *, lockstep: bool = False,
                    inject: tuple[str, ...] = ()) -> VirtualBackend:
        hardware = config.hardware
        # Before a bus is opened that a ConfigError would leave behind.
        problems = cls.config_problems(config, name, inject)
        if problems:
            raise ConfigError(problems)
        frame_map = load_frame_map(config)
        sim_cfg = replace(hardware.sim_node, timing=LOCKSTEP if lockstep else REALTIME,
                          inject=hardware.sim_node.inject + tuple(inject))
        sim_node = SimNode(make_bus(INPROCESS, channel), frame_map, config.plant, sim_cfg,
                           config.period_s, canopen=hardware.canopen)
        return cls(hardware, frame_map, config.period_s, interface=INPROCESS, channel=channel,
                   peer=lambda: sim_node.poll(0.0), lockstep=lockstep, sim_node=sim_node,
                   before_sync=sim_node.before_sync,
                   setpoint_frame=wants_setpoint_frame(config))

    @contextlib.contextmanager
    def peer_served(self) -> Iterator[None]:
        """The simulated plant in a thread of its own while a CANopen bring-up or shutdown
        waits for its answers (in the cycle it is serviced inside our calls instead)."""
        if self.sim_node is None:
            yield
            return
        self.sim_node.start_thread()
        try:
            yield
        finally:
            self.sim_node.stop()

    def on_shutdown(self) -> None:
        super().on_shutdown()
        if self.sim_node is not None:
            self.sim_node.bus.shutdown()

    def peer_stats(self) -> dict | None:
        """The simulated plant's counters and the valve input it ended with."""
        if self.sim_node is None:
            return None
        devices = self.sim_node.valve_devices()
        return dict(self.sim_node.stats.as_dict(),
                    valve_input_v=self.sim_node.valve_input_v.tolist(),
                    **({"valves": devices} if devices else {}))
