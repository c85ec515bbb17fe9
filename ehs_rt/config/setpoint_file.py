"""The set-point file of ``setpoint.source: file:PATH`` (``ehs-rt run --setpoint file:PATH``).

A CSV file in one of two forms, chosen by its header line (the first line that is not blank
and not a ``#`` comment):

``time_s,position_m``
    points of the set-point, time from activation (the first at 0, then strictly
    increasing), linear between points, the last held after the end.

``position_m,velocity_m_s,acceleration_m_s2``
    moves: the first row is the start (its velocity and acceleration empty or 0), each next
    row a move from rest to rest to its position with that speed and acceleration limit (a
    trapezoid velocity profile, as the cases' ``trapezoid``), one after the other; turned
    into points at the control period when the run starts.

``position_m,velocity_m_s,acceleration_m_s2,jerk_m_s3``
    the same moves with a jerk limit as well (the start row's three limits empty or 0):
    each trapezoid is smoothed into an S-curve that keeps the speed, acceleration and jerk
    within the row's limits (ehs_rt.control.setpoint.moves_table).

Every position must lie inside safety.yaml's soft stroke: a point outside it is refused with
the file and line, not clipped (a file that asks for more than the machine may do is wrong,
not a detail). Velocity and acceleration between points are left to the run's limiter
(runtime.yaml ``setpoint``), which every source goes through.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

MAX_POINTS = 1_000_000
POINTS_HEADER = ("time_s", "position_m")
MOVES_HEADER = ("position_m", "velocity_m_s", "acceleration_m_s2")
JERK_MOVES_HEADER = (*MOVES_HEADER, "jerk_m_s3")
HEADERS = (POINTS_HEADER, MOVES_HEADER, JERK_MOVES_HEADER)


def _number(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def read_setpoint_file(path: Path, stroke_m: tuple[float, float]
                       ) -> tuple[str, tuple[tuple[float, ...], ...], list[str]]:
    """(form, rows, []) of a set-point file, form "points" (time_s, position_m) or "moves"
    (position_m, velocity_m_s, acceleration_m_s2; ehs_rt.control.setpoint.moves_table turns
    them into points); or ("", (), problems), each ``PATH:LINE: ...``."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        return "", (), [f"{path}: cannot read the set-point file: {exc}"]
    lo, hi = stroke_m
    problems: list[str] = []
    header: tuple[str, ...] | None = None
    rows: list[tuple[int, list[float]]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        cells = [c.strip() for c in stripped.split(",")]
        if header is None:
            header = tuple(cells)
            if header not in HEADERS:
                problems.append(f"{path}:{number}: expected the header "
                                f"{','.join(POINTS_HEADER)} or {','.join(MOVES_HEADER)}"
                                f"[,{JERK_MOVES_HEADER[-1]}], got {stripped!r}")
                return "", (), problems
            continue
        if len(cells) != len(header):
            problems.append(f"{path}:{number}: expected {len(header)} values "
                            f"({','.join(header)}), got {len(cells)}")
            continue
        values = [0.0 if (c == "" and header != POINTS_HEADER and not rows and j) else
                  _number(c) for j, c in enumerate(cells)]
        if any(v is None for v in values):
            problems.append(f"{path}:{number}: expected finite numbers, got {stripped!r}")
            continue
        position = values[header.index("position_m")]
        if not lo <= position <= hi:
            problems.append(f"{path}:{number}: position_m {position:g} is outside the soft "
                            f"stroke [{lo:g}, {hi:g}] m (safety.yaml soft_stroke_min_m, "
                            "soft_stroke_max_m)")
        rows.append((number, values))
        if len(rows) > MAX_POINTS:
            problems.append(f"{path}:{number}: more than {MAX_POINTS} rows")
            return "", (), problems
    if header is None or not rows:
        problems.append(f"{path}: no set-point rows (expected a header "
                        f"{','.join(POINTS_HEADER)} or {','.join(MOVES_HEADER)}, then rows)")
    if problems:
        return "", (), problems
    if header == POINTS_HEADER:
        if rows[0][1][0] != 0.0:
            problems.append(f"{path}:{rows[0][0]}: expected the first time_s 0 (the "
                            f"activation), got {rows[0][1][0]:g}")
        for (_, before), (number, values) in itertools.pairwise(rows):
            if not values[0] > before[0]:
                problems.append(f"{path}:{number}: time_s {values[0]:g} is not after the "
                                f"previous row's {before[0]:g}")
        form = "points"
    else:
        for number, (_, speed, accel, *jerk) in rows[1:]:
            if not (speed > 0 and accel > 0 and all(j > 0 for j in jerk)):
                limits = ", ".join(f"{v:g}" for v in (speed, accel, *jerk))
                problems.append(f"{path}:{number}: a move needs {' > 0, '.join(header[1:])} "
                                f"> 0, got {limits}")
        form = "moves"
    if problems:
        return "", (), problems
    return form, tuple(tuple(v) for _, v in rows), []
