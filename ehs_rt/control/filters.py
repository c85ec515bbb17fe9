"""Small numba helpers shared by the control laws."""

from __future__ import annotations

from numba import njit


@njit(cache=True, inline="always", error_model="numpy")
def lowpass(prev: float, value: float, tau_s: float, dt_s: float) -> float:
    """One step of a first-order low-pass with time constant tau_s (0: no filter)."""
    if tau_s <= 0.0:
        return value
    return prev + dt_s / (tau_s + dt_s) * (value - prev)


@njit(cache=True, inline="always", error_model="numpy")
def sign_with_deadband(value: float, deadband: float) -> float:
    if value > deadband:
        return 1.0
    if value < -deadband:
        return -1.0
    return 0.0
