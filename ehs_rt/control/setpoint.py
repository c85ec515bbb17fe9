"""The set-point of a run, from its source, limited before it reaches the controller (numba).

A source (``runtime.yaml: setpoint.source``, ``run --setpoint``) is one of

- a function of time: a case's trajectory (:mod:`ehs_rt.control.trajectory`) or a chirp;
- a table of (time_s, position_m) points: a file, or the identification steps; linear
  between points (a file) or held from each point to the next (steps), the last point
  held after the end;
- hold: the position measured at activation;
- external: a value given each cycle (a PLC's set-point frame), NaN when there is none.

Sources marked relative (hold, chirp, steps) move about the position measured at
activation (``SP_BASE_M``, set then): on a rig the rods may be anywhere. Every source goes
through :func:`limit_setpoint`: clipped to the soft stroke, then its velocity and its
acceleration limited, with a braking term so that a limited set-point does not overshoot
its target. A source within the limits passes unchanged (to rounding).

Arrays in, arrays out; the vectors are built once before the loop (:func:`setpoint_vector`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numba import njit

from ehs_rt.config.schema import CaseConfig, SetpointConfig
from ehs_rt.control.trajectory import (
    N_TRAJ_PARAMS,
    move_profile_s,
    moved_m,
    reference_m,
    trajectory_vector,
)

SOURCE_FUNCTION = 0  # a trajectory vector at SP_TRAJ
SOURCE_TABLE = 1  # the table argument: rows (time_s, position_m)
SOURCE_HOLD = 2
SOURCE_EXTERNAL = 3  # SP_EXTERNAL_M, written each cycle
SOURCE_CHIRP = 4

# Set-point vector (float64[N_SP_PARAMS]).
SP_KIND = 0
SP_RELATIVE = 1  # 1: the source's positions are added to SP_BASE_M
SP_BASE_M = 2  # the position measured at activation (relative sources)
SP_EXTERNAL_M = 3  # external: this cycle's value (NaN: none arrived)
SP_TABLE_STEPS = 4  # table: 1 = hold each point until the next, 0 = linear between points
SP_STROKE_MIN_M = 5
SP_STROKE_MAX_M = 6
SP_VELOCITY_MAX_M_S = 7
SP_ACCELERATION_MAX_M_S2 = 8
SP_CHIRP_AMPLITUDE_M = 9
SP_CHIRP_START_HZ = 10
SP_CHIRP_END_HZ = 11
SP_CHIRP_DURATION_S = 12
SP_TRAJ = 13  # a function source's trajectory vector, N_TRAJ_PARAMS values
N_SP_PARAMS = SP_TRAJ + N_TRAJ_PARAMS

# Limiter state (float64[N_LIMIT_STATE]).
LS_REFERENCE_M = 0  # the limited set-point last given to the controller
LS_VELOCITY_M_S = 1  # its velocity
LS_TARGET_M = 2  # the source's (clipped) value at the previous step
N_LIMIT_STATE = 3

EMPTY_TABLE = np.zeros((1, 2))  # the table argument of a source that has none


@njit(cache=True, error_model="numpy")
def _table_m(table: np.ndarray, steps: bool, t_s: float) -> float:
    n = table.shape[0]
    if t_s <= table[0, 0]:
        return table[0, 1]
    if t_s >= table[n - 1, 0]:
        return table[n - 1, 1]
    # Bisection: the last point at or before t_s.
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if table[mid, 0] <= t_s:
            lo = mid
        else:
            hi = mid
    if steps:
        return table[lo, 1]
    t0, t1 = table[lo, 0], table[hi, 0]
    return table[lo, 1] + (table[hi, 1] - table[lo, 1]) * (t_s - t0) / (t1 - t0)


@njit(cache=True, error_model="numpy")
def chirp_m(amplitude_m: float, start_hz: float, end_hz: float, duration_s: float,
            t_s: float) -> float:
    """A linear chirp A sin(2 pi (f0 t + (f1 - f0) t^2 / 2T)) for 0 <= t < T, else 0."""
    if t_s <= 0.0 or t_s >= duration_s:
        return 0.0
    phase = start_hz * t_s + 0.5 * (end_hz - start_hz) * t_s * t_s / duration_s
    return amplitude_m * math.sin(2.0 * math.pi * phase)


@njit(cache=True, error_model="numpy")
def source_m(sp: np.ndarray, table: np.ndarray, t_s: float) -> float:
    """The source's set-point at t_s (its own time, 0 at activation), before the limits;
    NaN for an external source without a value."""
    kind = int(sp[SP_KIND])
    if kind == SOURCE_FUNCTION:
        value = reference_m(sp[SP_TRAJ:], t_s)
    elif kind == SOURCE_TABLE:
        value = _table_m(table, sp[SP_TABLE_STEPS] != 0.0, t_s)
    elif kind == SOURCE_CHIRP:
        value = chirp_m(sp[SP_CHIRP_AMPLITUDE_M], sp[SP_CHIRP_START_HZ], sp[SP_CHIRP_END_HZ],
                        sp[SP_CHIRP_DURATION_S], t_s)
    elif kind == SOURCE_EXTERNAL:
        value = sp[SP_EXTERNAL_M]
    else:
        value = 0.0
    if sp[SP_RELATIVE] != 0.0:
        value += sp[SP_BASE_M]
    return value


@njit(cache=True, error_model="numpy")
def limit_start(sp: np.ndarray, table: np.ndarray, ls: np.ndarray, position_m: float,
                dt_s: float) -> None:
    """The limiter at activation: at the measured ``position_m`` (clipped to the stroke),
    moving as the source does at t = 0 (its first period's velocity, within the velocity
    limit), so that a source within the limits passes unchanged from its first step."""
    lo, hi = sp[SP_STROKE_MIN_M], sp[SP_STROKE_MAX_M]
    x0 = min(max(source_m(sp, table, 0.0), lo), hi)
    x1 = min(max(source_m(sp, table, dt_s), lo), hi)
    v0 = (x1 - x0) / dt_s
    if v0 - v0 != 0.0:  # an external source without a value yet: at rest
        v0 = 0.0
        x0 = position_m
    vmax = sp[SP_VELOCITY_MAX_M_S]
    v0 = min(max(v0, -vmax), vmax)
    # As if one period before: the first step (t = 0) then gives the source's start, or
    # closes from the measured position toward it.
    ls[LS_REFERENCE_M] = min(max(position_m, lo), hi) - v0 * dt_s
    ls[LS_VELOCITY_M_S] = v0
    ls[LS_TARGET_M] = x0 - v0 * dt_s


@njit(cache=True, error_model="numpy")
def limit_setpoint(sp: np.ndarray, ls: np.ndarray, target_m: float, dt_s: float) -> float:
    """One period of the limiter toward ``target_m`` (NaN: keep the last target): the
    set-point within the soft stroke, |v| <= the velocity limit and |dv/dt| <= the
    acceleration limit. The set-point moves with the target's own velocity plus what closes
    the gap, at most as fast as it can still stop at the target."""
    lo, hi = sp[SP_STROKE_MIN_M], sp[SP_STROKE_MAX_M]
    vmax = sp[SP_VELOCITY_MAX_M_S]
    amax = sp[SP_ACCELERATION_MAX_M_S2]
    if target_m - target_m != 0.0:
        target_m = ls[LS_TARGET_M]
    x = min(max(target_m, lo), hi)
    v_target = (x - ls[LS_TARGET_M]) / dt_s
    r = ls[LS_REFERENCE_M]
    v_prev = ls[LS_VELOCITY_M_S]
    gap = ls[LS_TARGET_M] - r
    # The lag behind the target once the set-point moves with it (0 when in step with it);
    # closed at most as fast as it can still stop within it at amax, in steps of dt_s:
    # v with v dt + v^2 / (2 amax) = |gap|; never more than the gap in one step.
    a_dt = amax * dt_s
    reach = a_dt * (math.sqrt(0.25 + 2.0 * abs(gap) / (a_dt * dt_s)) - 0.5)
    close = min(reach, abs(gap) / dt_s)
    v = v_target + (close if gap > 0.0 else -close)
    v = min(max(v, v_prev - a_dt), v_prev + a_dt)
    v = min(max(v, -vmax), vmax)
    r_new = min(max(r + v * dt_s, lo), hi)
    ls[LS_VELOCITY_M_S] = (r_new - r) / dt_s
    ls[LS_REFERENCE_M] = r_new
    ls[LS_TARGET_M] = x
    return r_new


def setpoint_vector(kind: int, *, stroke_m: tuple[float, float], velocity_max_m_s: float,
                    acceleration_max_m_s2: float, relative: bool = False,
                    trajectory: np.ndarray | None = None, table_steps: bool = False,
                    chirp: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """The float64[N_SP_PARAMS] vector of one source (``kind``: SOURCE_*) and its limits;
    ``chirp``: (amplitude_m, start_hz, end_hz, duration_s)."""
    sp = np.zeros(N_SP_PARAMS)
    sp[SP_KIND] = kind
    sp[SP_RELATIVE] = 1.0 if relative else 0.0
    sp[SP_EXTERNAL_M] = np.nan
    sp[SP_TABLE_STEPS] = 1.0 if table_steps else 0.0
    sp[SP_STROKE_MIN_M], sp[SP_STROKE_MAX_M] = stroke_m
    sp[SP_VELOCITY_MAX_M_S] = velocity_max_m_s
    sp[SP_ACCELERATION_MAX_M_S2] = acceleration_max_m_s2
    if trajectory is not None:
        sp[SP_TRAJ:] = trajectory
    if chirp is not None:
        (sp[SP_CHIRP_AMPLITUDE_M], sp[SP_CHIRP_START_HZ], sp[SP_CHIRP_END_HZ],
         sp[SP_CHIRP_DURATION_S]) = chirp
    return sp


def moves_table(moves: tuple[tuple[float, ...], ...], period_s: float) -> np.ndarray:
    """(time_s, position_m) rows at the control period of rest-to-rest trapezoid moves, one
    after the other: ``moves[0]`` is the start position, each next (position_m,
    velocity_m_s, acceleration_m_s2[, jerk_m_s3]) a move to that position with those limits.

    With a jerk limit j the move's trapezoid is averaged over a window of 2 a / j (rounded
    up to whole periods): a moving average of a rest-to-rest motion ends at the same
    position, and keeps its speed and acceleration within their maxima; its jerk is the
    difference of two accelerations across the window, at most 2 a, over the window: j.
    An S-curve that costs the move 2 a / j more time than the time-optimal one (a / j)."""
    position = moves[0][0]
    times, positions = [0.0], [position]
    t = 0.0
    for target, speed, accel, *jerk in moves[1:]:
        travel = abs(target - position)
        duration, _t_acc = move_profile_s(travel, speed, accel)
        direction = 1.0 if target >= position else -1.0
        steps = math.ceil(duration / period_s - 1e-9)
        taus = [min(j * period_s, duration) for j in range(steps + 1)]
        moved = np.array([moved_m(travel, speed, accel, tau) for tau in taus])
        if jerk and travel > 0.0:
            window = max(1, math.ceil(2.0 * accel / (jerk[0] * period_s) - 1e-9))
            # At rest before and after: the average runs window - 1 periods past the end.
            padded = np.concatenate([np.zeros(window - 1), moved, np.full(window - 1, travel)])
            moved = np.convolve(padded, np.full(window, 1.0 / window), mode="valid")
            taus = [j * period_s for j in range(len(moved))]  # on the grid: the last is rest
        for tau, moved_so_far_m in zip(taus[1:], moved[1:], strict=True):
            times.append(t + tau)
            positions.append(position + direction * float(moved_so_far_m))
        t = times[-1]
        position = target
        positions[-1] = target
    return np.column_stack([times, positions])


def steps_table(levels_m: tuple[float, ...], dwell_s: float) -> np.ndarray:
    """(time_s, position_m) rows of the step excitation: at rest for ``dwell_s``, then each
    level held for ``dwell_s``, then back to 0 (relative: the position at activation)."""
    times = [j * dwell_s for j in range(len(levels_m) + 2)]
    return np.column_stack([times, [0.0, *levels_m, 0.0]])


@dataclass(frozen=True)
class Source:
    """A set-point source made ready for the loop (:func:`build_source`)."""

    label: str  # what the run's record calls it: the case's name, hold, file:PATH, ...
    sp: np.ndarray  # float64[N_SP_PARAMS]
    table: np.ndarray  # float64[n, 2] (EMPTY_TABLE when the source has none)
    duration_s: float  # the source's own length (0: until stopped)
    start_m: float | None  # where the rods must be at activation (None: anywhere)
    # can: cycles without a fresh set-point frame held before the fault (setpoint_lost)
    hold_cycles: int = 0

    @property
    def from_bus(self) -> bool:
        """The set-point is a PLC's frame, given to the kernel each cycle."""
        return int(self.sp[SP_KIND]) == SOURCE_EXTERNAL


def build_source(source: str, setpoint: SetpointConfig, cases: Mapping[str, CaseConfig],
                 stroke_m: tuple[float, float], period_s: float) -> Source:
    """The vectors of ``source`` (hold, can, chirp, steps, case:NAME, file:PATH, as
    runtime.yaml's ``setpoint`` has read it; not auto) with the limits of ``setpoint`` and
    the soft stroke ``stroke_m``."""
    limits = {"stroke_m": stroke_m, "velocity_max_m_s": setpoint.velocity_max_m_s,
              "acceleration_max_m_s2": setpoint.acceleration_max_m_s2}
    kind, _, arg = source.partition(":")
    if kind == "case":
        case = cases[arg]
        tr = trajectory_vector(case.trajectory)
        return Source(arg, setpoint_vector(SOURCE_FUNCTION, trajectory=tr, **limits),
                      EMPTY_TABLE, case.duration_s, float(reference_m(tr, 0.0)))
    if kind == "file":
        if setpoint.file_form == "moves":
            table = moves_table(setpoint.file_rows, period_s)
        else:
            table = np.array(setpoint.file_rows, dtype=np.float64).reshape(-1, 2)
        # One period past the last point: the run's last cycle commands it.
        return Source(source, setpoint_vector(SOURCE_TABLE, **limits), table,
                      float(table[-1, 0]) + period_s, float(table[0, 1]))
    if kind == "hold":
        return Source("hold", setpoint_vector(SOURCE_HOLD, relative=True, **limits),
                      EMPTY_TABLE, 0.0, None)
    if kind == "can":
        return Source("can", setpoint_vector(SOURCE_EXTERNAL, **limits), EMPTY_TABLE, 0.0,
                      None, setpoint.can_hold_cycles)
    if kind == "chirp":
        c = setpoint.chirp
        return Source("chirp", setpoint_vector(
            SOURCE_CHIRP, relative=True, chirp=(c.amplitude_m, c.start_hz, c.end_hz,
                                                c.duration_s), **limits),
            EMPTY_TABLE, c.duration_s, None)
    if kind == "steps":
        st = setpoint.steps
        table = steps_table(st.levels_m, st.dwell_s)
        return Source("steps", setpoint_vector(SOURCE_TABLE, relative=True, table_steps=True,
                                               **limits), table,
                      float(table[-1, 0]) + st.dwell_s, None)  # and a dwell back at the start
    raise ValueError(f"unknown set-point source {source!r}")
