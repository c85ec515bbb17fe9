"""Synchronization and tracking figures of a run, per evaluation window."""

from __future__ import annotations

import numpy as np


def window_label(start_s: float, end_s: float) -> str:
    """'0-10' for (0.0, 10.0): the keys of results.json and --metrics-json."""
    return f"{start_s:g}-{end_s:g}"


class WindowMax:
    """max(values) over each window [start, end), from samples given in blocks in time order
    (``update``), without keeping them: ``result()`` is what :func:`window_max` gives over all
    of them at once. A run streams its rows through it (finite runs longer than the rows kept
    in memory)."""

    def __init__(self, windows_s: tuple[tuple[float, float], ...]):
        self.windows_s = tuple((float(a), float(b)) for a, b in windows_s)
        n = len(self.windows_s)
        self._max = np.full(n, -np.inf)  # of the finite samples in [start, end)
        self._seen = np.zeros(n, dtype=bool)  # any sample (NaN too) in [start, end)
        self.count = 0
        self._tail_t = np.nan  # the latest time and the finite max of its samples
        self._tail_max = -np.inf

    def update(self, time_s: np.ndarray, values: np.ndarray) -> None:
        if time_s.size == 0:
            return
        finite = ~np.isnan(values)
        for j, (start, end) in enumerate(self.windows_s):
            mask = (time_s >= start) & (time_s < end)
            if mask.any():
                self._seen[j] = True
                chosen = mask & finite
                if chosen.any():
                    self._max[j] = max(self._max[j], float(values[chosen].max()))
        t_last = float(time_s[-1])
        at_last = (time_s == t_last) & finite
        tail = float(values[at_last].max()) if at_last.any() else -np.inf
        self._tail_max = max(self._tail_max, tail) if t_last == self._tail_t else tail
        self._tail_t = t_last
        self.count += time_s.size

    @property
    def end_s(self) -> float:
        """The time of the latest sample (NaN before any)."""
        return self._tail_t

    def result(self) -> dict[str, float]:
        out: dict[str, float] = {}
        if self.count == 0:
            return out
        t_end = self._tail_t
        for j, (start, end) in enumerate(self.windows_s):
            # A window starting on the final sample would hold only the sample that the window
            # before it already ends on.
            if start > t_end or (start == t_end and self.count > 1):
                continue
            seen, best = bool(self._seen[j]), float(self._max[j])
            if end == t_end:  # the last window of a run includes its final sample
                seen, best = True, max(best, self._tail_max)
            if seen:
                # Cycles without valid measurements are NaN: they have no error to report.
                out[window_label(start, end)] = best if best > -np.inf else float("nan")
        return out


def window_max(time_s: np.ndarray, values: np.ndarray,
               windows_s: tuple[tuple[float, float], ...]) -> dict[str, float]:
    """max(values) over each window [start, end) that the run covers; the last window of a
    run includes its final sample. Windows starting at or after the run's end are left out."""
    acc = WindowMax(windows_s)
    acc.update(np.asarray(time_s, dtype=float), np.asarray(values, dtype=float))
    return acc.result()


class SyncTracking:
    """:func:`sync_and_tracking` over rows given in blocks, oldest first (``update``)."""

    def __init__(self, windows_s: tuple[tuple[float, float], ...]):
        self.windows_s = tuple(windows_s)
        self.sync = WindowMax(windows_s)
        self.tracking = WindowMax(windows_s)

    def update(self, time_s: np.ndarray, reference_m: np.ndarray, position1_m: np.ndarray,
               position2_m: np.ndarray) -> None:
        self.sync.update(time_s, np.abs(position1_m - position2_m))
        self.tracking.update(time_s, np.maximum(np.abs(reference_m - position1_m),
                                                np.abs(reference_m - position2_m)))

    @property
    def end_s(self) -> float:
        """The time of the run's latest row (NaN before any): a window that ends later holds
        only the part up to it."""
        return self.sync.end_s

    def result(self) -> dict[str, dict[str, float]]:
        return {"sync_error_max_m": self.sync.result(),
                "tracking_error_max_m": self.tracking.result()}


def sync_and_tracking(time_s: np.ndarray, reference_m: np.ndarray, position1_m: np.ndarray,
                      position2_m: np.ndarray, windows_s: tuple[tuple[float, float], ...]
                      ) -> dict[str, dict[str, float]]:
    """{'sync_error_max_m': {window: max |y1 - y2|}, 'tracking_error_max_m': {window:
    max(|r - y1|, |r - y2|)}}."""
    acc = SyncTracking(windows_s)
    acc.update(time_s, reference_m, position1_m, position2_m)
    return acc.result()


def saturated_fraction(commands_v: np.ndarray, limits_v: np.ndarray) -> float:
    """Share of the rows of ``commands_v`` (n, k) in which any command is at its limit,
    |u_i| >= limits_v[i] (NaN commands count as not saturated); 0 for no rows."""
    if commands_v.shape[0] == 0:
        return 0.0
    # A clipped command equals its limit exactly; the tolerance only absorbs a limit that
    # went through another unit or type on its way.
    at_limit = np.abs(commands_v) >= np.asarray(limits_v) * (1.0 - 1e-12)
    return float(np.mean(at_limit.any(axis=1)))
