"""Synchronization and tracking figures of a run, per evaluation window."""

from __future__ import annotations

import numpy as np


def window_label(start_s: float, end_s: float) -> str:
    """'0-10' for (0.0, 10.0): the keys of results.json and --metrics-json."""
    return f"{start_s:g}-{end_s:g}"


def window_max(time_s: np.ndarray, values: np.ndarray,
               windows_s: tuple[tuple[float, float], ...]) -> dict[str, float]:
    """max(values) over each window [start, end) that the run covers; the last window of a
    run includes its final sample. Windows starting at or after the run's end are left out."""
    out: dict[str, float] = {}
    if time_s.size == 0:
        return out
    t_end = float(time_s[-1])
    for start, end in windows_s:
        # A window starting on the final sample would hold only the sample that the window
        # before it already ends on.
        if start > t_end or (start == t_end and time_s.size > 1):
            continue
        mask = (time_s >= start) & ((time_s < end) | ((end >= t_end) & (time_s <= end)))
        if mask.any():
            # Cycles without valid measurements are NaN: they have no error to report.
            chosen = values[mask]
            finite = chosen[~np.isnan(chosen)]
            out[window_label(start, end)] = float(finite.max()) if finite.size else float("nan")
    return out


def sync_and_tracking(time_s: np.ndarray, reference_m: np.ndarray, position1_m: np.ndarray,
                      position2_m: np.ndarray, windows_s: tuple[tuple[float, float], ...]
                      ) -> dict[str, dict[str, float]]:
    """{'sync_error_max_m': {window: max |y1 - y2|}, 'tracking_error_max_m': {window:
    max(|r - y1|, |r - y2|)}}."""
    sync = np.abs(position1_m - position2_m)
    tracking = np.maximum(np.abs(reference_m - position1_m), np.abs(reference_m - position2_m))
    return {
        "sync_error_max_m": window_max(time_s, sync, windows_s),
        "tracking_error_max_m": window_max(time_s, tracking, windows_s),
    }


def saturated_fraction(commands_v: np.ndarray, limits_v: np.ndarray) -> float:
    """Share of the rows of ``commands_v`` (n, k) in which any command is at its limit,
    |u_i| >= limits_v[i] (NaN commands count as not saturated); 0 for no rows."""
    if commands_v.shape[0] == 0:
        return 0.0
    # A clipped command equals its limit exactly; the tolerance only absorbs a limit that
    # went through another unit or type on its way.
    at_limit = np.abs(commands_v) >= np.asarray(limits_v) * (1.0 - 1e-12)
    return float(np.mean(at_limit.any(axis=1)))
