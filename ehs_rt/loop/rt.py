"""Real-time setup of the process: SCHED_FIFO, CPU affinity, locked memory, the GC.

Each step is optional and reported; where a privilege is missing the report says which one
and the loop carries on without it (a simulation needs none of them; a rig does).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import dataclass

MCL_CURRENT = 1
MCL_FUTURE = 2


@dataclass(frozen=True)
class RtSettings:
    fifo_priority: int = 0  # 1..99 for SCHED_FIFO; 0 leaves the scheduler as it is
    cpus: tuple[int, ...] = ()  # CPU affinity; empty leaves it as it is
    lock_memory: bool = False  # mlockall(MCL_CURRENT | MCL_FUTURE)
    freeze_gc: bool = True  # collect, freeze and disable the GC while the loop runs


def _set_fifo(priority: int) -> str:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return (f"SCHED_FIFO priority {priority}: not permitted (needs CAP_SYS_NICE, or "
                f"RLIMIT_RTPRIO >= {priority}: LimitRTPRIO= under systemd); continuing with "
                "the default scheduler")
    except (OSError, ValueError, OverflowError) as exc:
        return f"SCHED_FIFO priority {priority}: failed ({exc}); continuing"
    return f"SCHED_FIFO priority {priority}: set"


def _set_affinity(cpus: tuple[int, ...]) -> str:
    try:
        os.sched_setaffinity(0, set(cpus))
    except (OSError, ValueError, OverflowError) as exc:
        return f"CPU affinity {list(cpus)}: failed ({exc}); continuing on all CPUs"
    return f"CPU affinity {sorted(os.sched_getaffinity(0))}: set"


def _lock_memory() -> str:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return (f"mlockall: failed ({os.strerror(err)}; needs CAP_IPC_LOCK or a large enough "
                "RLIMIT_MEMLOCK: LimitMEMLOCK=infinity under systemd); continuing unlocked")
    return "mlockall(MCL_CURRENT | MCL_FUTURE): memory locked"


def apply_rt_settings(settings: RtSettings) -> list[str]:
    """Apply what ``settings`` asks for; one report line per step."""
    report = []
    if settings.fifo_priority:
        report.append(_set_fifo(settings.fifo_priority))
    if settings.cpus:
        report.append(_set_affinity(settings.cpus))
    if settings.lock_memory:
        report.append(_lock_memory())
    return report


class FrozenGc:
    """Inside the loop: no collector pauses. The heap is collected and frozen first, so the
    objects made during start-up are never scanned again; the collector is re-enabled after."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._was_enabled = True

    def __enter__(self) -> FrozenGc:
        self._was_enabled = gc.isenabled()
        if self.enabled:
            gc.collect()
            gc.freeze()
            gc.disable()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            if self._was_enabled:
                gc.enable()
            gc.unfreeze()
