"""The fixed-rate loop: absolute deadlines, overrun policy, real-time setup, timing stats."""

from ehs_rt.loop.rt import RtSettings, apply_rt_settings
from ehs_rt.loop.scheduler import FixedRateScheduler, OverrunFault
from ehs_rt.loop.stats import TIMING_COLUMNS, TimingLog, summarize_us

__all__ = ["TIMING_COLUMNS", "FixedRateScheduler", "OverrunFault", "RtSettings", "TimingLog",
           "apply_rt_settings", "summarize_us"]
