"""Implementations of :mod:`ehs_rt.hal` and their registry, as python-can keeps its interfaces.

A backend is found by name: first in the entry-point group ``ehs_rt.backends`` (this package
registers ``virtual`` there, in pyproject.toml; a third party adds, say, an analog I/O card
the same way), then among python-can's interfaces (``socketcan``, ``udp_multicast``, ``pcan``,
...), which all run :class:`ehs_rt.drivers.can_backend.CanBackend`.
"""

from __future__ import annotations

from importlib.metadata import entry_points

import can

from ehs_rt.hal import HardwareError, HardwareInterface

ENTRY_POINT_GROUP = "ehs_rt.backends"
# The python-can interfaces this project tests (socketcan in the qemu VM, udp_multicast in a
# loopback-only namespace): named first when a name is unknown.
TESTED_INTERFACES = ("socketcan", "udp_multicast")


def registered_backends() -> dict[str, object]:
    """The entry points of the ``ehs_rt.backends`` group, by name."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def backend_names() -> list[str]:
    """Every name ``run --backend`` takes: the registered backends and python-can's
    interfaces."""
    return sorted(set(registered_backends()) | set(can.interfaces.VALID_INTERFACES))


def backend_class(name: str) -> type[HardwareInterface]:
    registered = registered_backends()
    if name in registered:
        return registered[name].load()
    if name in can.interfaces.VALID_INTERFACES:
        # Imported here, not at the top: the CAN backend pulls in numba and the frame
        # kernel, which a registry lookup for another backend must not pay for.
        from ehs_rt.drivers.can_backend import CanBackend

        return CanBackend
    first = sorted(set(registered) | set(TESTED_INTERFACES))
    others = [n for n in backend_names() if n not in first]
    raise HardwareError(f"unknown hardware backend {name!r}; known: {', '.join(first)}; "
                        f"python-can's other interfaces too: {', '.join(others)}")
