"""Per-window maxima of the synchronization and tracking errors (Tables II and III); the share
of cycles with a saturated valve command."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehs_rt.metrics import (
    SyncTracking,
    saturated_fraction,
    sync_and_tracking,
    window_label,
    window_max,
)

T = np.arange(11, dtype=float)  # 0, 1, ..., 10 s
WINDOWS = ((0.0, 4.0), (4.0, 8.0), (8.0, 20.0))


@pytest.mark.parametrize(("start", "end", "label"), [
    (0.0, 10.0, "0-10"), (10.0, 30.0, "10-30"), (0.5, 1.5, "0.5-1.5"), (30, 50, "30-50"),
])
def test_window_label(start, end, label):
    assert window_label(start, end) == label


def test_window_boundaries_are_start_inclusive_end_exclusive():
    values = T.copy()  # max of a window = its last sample
    out = window_max(T, values, ((0.0, 4.0), (4.0, 8.0), (8.0, 10.0)))
    assert out == {"0-4": 3.0, "4-8": 7.0, "8-10": 10.0}  # the last one takes t = 10


def test_sample_on_a_boundary_counts_in_the_later_window_only():
    values = np.zeros_like(T)
    values[4] = 9.0  # t = 4 s, the boundary of 0-4 and 4-8
    out = window_max(T, values, WINDOWS)
    assert out == {"0-4": 0.0, "4-8": 9.0, "8-20": 0.0}


def test_last_window_includes_the_final_sample():
    values = np.zeros_like(T)
    values[-1] = 5.0  # t = 10 s, the run's final sample
    assert window_max(T, values, ((0.0, 5.0), (5.0, 10.0))) == {"0-5": 0.0, "5-10": 5.0}
    # ...also when the window reaches past the end of the run.
    assert window_max(T, values, ((0.0, 5.0), (5.0, 50.0))) == {"0-5": 0.0, "5-50": 5.0}
    # A window that ends before the final sample does not take it.
    assert window_max(T, values, ((0.0, 9.0),)) == {"0-9": 0.0}


def test_windows_beyond_the_end_of_the_run_are_left_out():
    out = window_max(T, T, ((0.0, 10.0), (20.0, 30.0), (30.0, 50.0)))
    assert out == {"0-10": 10.0}


def test_window_starting_at_the_end_of_the_run_is_left_out():
    out = window_max(T, T, ((0.0, 10.0), (10.0, 30.0)))
    assert out == {"0-10": 10.0}


def test_window_without_samples_is_left_out():
    t = np.array([0.0, 1.0, 2.0, 8.0, 9.0, 10.0])
    values = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    out = window_max(t, values, ((0.0, 3.0), (3.0, 7.0), (7.0, 10.0)))
    assert out == {"0-3": 3.0, "7-10": 6.0}


def test_window_order_of_the_config_is_kept_and_values_are_floats():
    out = window_max(T, T * 2.0, ((4.0, 8.0), (0.0, 4.0)))
    assert list(out) == ["4-8", "0-4"]
    assert out == {"4-8": 14.0, "0-4": 6.0}
    assert all(type(v) is float for v in out.values())


def test_empty_input():
    empty = np.array([], dtype=float)
    assert window_max(empty, empty, WINDOWS) == {}
    assert sync_and_tracking(empty, empty, empty, empty, WINDOWS) == {
        "sync_error_max_m": {}, "tracking_error_max_m": {}}


def test_no_windows():
    assert window_max(T, T, ()) == {}


def test_negative_values_max_is_signed():
    # window_max is a plain max; the absolute value is sync_and_tracking's job.
    assert window_max(T, -T - 1.0, ((0.0, 20.0),)) == {"0-20": -1.0}


def test_sync_and_tracking_on_hand_made_arrays():
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    ref = np.array([0.0, 1.0, 1.0, 1.0, 1.0])
    y1 = np.array([0.0, 0.7, 1.2, 1.0, 0.9])
    y2 = np.array([0.1, 0.8, 0.9, 1.0, 1.05])
    out = sync_and_tracking(t, ref, y1, y2, ((0.0, 2.0), (2.0, 4.0)))
    # |y1 - y2| = 0.1, 0.1, 0.3, 0.0, 0.15; max(|r - y1|, |r - y2|) = 0.1, 0.3, 0.2, 0.0, 0.1
    assert out.keys() == {"sync_error_max_m", "tracking_error_max_m"}
    assert out["sync_error_max_m"] == pytest.approx({"0-2": 0.1, "2-4": 0.3})
    assert out["tracking_error_max_m"] == pytest.approx({"0-2": 0.3, "2-4": 0.2})


def test_sync_error_is_symmetric_and_tracking_takes_the_worse_cylinder():
    t = np.array([0.0, 1.0, 2.0])
    ref = np.zeros(3)
    y1 = np.array([0.0, -0.4, 0.0])  # cylinder 1 lags by 0.4 at t = 1
    y2 = np.array([0.0, 0.0, 0.25])  # cylinder 2 leads by 0.25 at t = 2
    w = ((0.0, 5.0),)
    a = sync_and_tracking(t, ref, y1, y2, w)
    b = sync_and_tracking(t, ref, y2, y1, w)
    assert a == b
    assert a["sync_error_max_m"] == pytest.approx({"0-5": 0.4})
    assert a["tracking_error_max_m"] == pytest.approx({"0-5": 0.4})


@pytest.mark.parametrize("extra", [0, 1])
def test_windows_of_the_runtime_config_on_a_full_run(config, extra):
    """50 s at the control rate: the offline simulation's 10,000 samples (final at 49.995 s),
    or one more (final at exactly 50 s)."""
    dt = config.period_s
    t = np.arange(round(50.0 / dt) + extra) * dt
    y1 = np.zeros_like(t)
    y1[t >= 30.0] = 0.002  # shows in the 30-50 window only
    y1[-1] = 0.004  # the final sample belongs to the last window
    out = sync_and_tracking(t, np.zeros_like(t), y1, np.zeros_like(t), config.runtime.windows_s)
    assert out["sync_error_max_m"] == {"0-10": 0.0, "10-30": 0.0, "30-50": 0.004}


def test_saturated_fraction_counts_rows_with_either_command_at_its_limit():
    commands = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, -5.0], [-10.0, 5.0], [9.99, 4.99],
                         [np.nan, 0.0], [12.0, 0.0], [0.0, 0.0]])
    # Limits of 10 V and 5 V: rows 1, 2, 3 and 6 (beyond the limit counts too).
    assert saturated_fraction(commands, np.array([10.0, 5.0])) == 4 / 8
    assert saturated_fraction(commands[:0], np.array([10.0, 5.0])) == 0.0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 40), min_size=1, max_size=8),
       st.lists(st.floats(-1.0, 1.0) | st.just(float("nan")), min_size=1, max_size=200))
def test_folding_in_blocks_gives_the_figures_of_all_rows_at_once(cuts, values):
    n = len(values)
    t = np.arange(n) * 0.05
    y1 = np.array(values)
    ref, y2 = np.sin(t), np.cos(t) * 0.1
    windows = ((0.0, 2.0), (2.0, 5.0), (5.0, 10.0), (1.0, 3.0))
    acc = SyncTracking(windows)
    start = 0
    for cut in [*sorted(c % (n + 1) for c in cuts), n]:
        cut = max(cut, start)
        acc.update(t[start:cut], ref[start:cut], y1[start:cut], y2[start:cut])
        start = cut
    expected = sync_and_tracking(t, ref, y1, y2, windows)
    assert json.dumps(acc.result()) == json.dumps(expected)  # NaN-aware equality
