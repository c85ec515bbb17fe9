"""The operator's commands to a running loop (``ehs-rt ctl``, over the control socket).

Two halves, on two threads:

- :class:`Commander` runs in the control socket's thread. It checks a request's words and
  does everything slow before the loop sees it: a gain change goes through the gains file's
  own loader and the stability check of the plant (the same checks as ``check-config``); a
  new set-point source through the config loader (a file's rows, a case's trajectory);
  ``gains save`` writes its file. A request that fails there is refused without the loop.
- :func:`apply` runs in the loop, at the start of a cycle, on what the Commander prepared:
  it swaps arrays and sets flags, nothing that allocates more than the answer or waits.

Commands: ``status``, ``hold``, ``move POS_M``, ``setpoint SOURCE``, ``reset``, ``gains get``,
``gains set KEY=VALUE ...``, ``gains save FILE``, ``stop``.

A gain change is bumpless: the PID's integral and u_F3 are kept as volts (their gains are
inside the state), so the command steps only by what the new proportional, derivative and
feed-forward gains make of the present errors. Every change is logged with the old and the
new values.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import yaml

from ehs_rt import record as rec
from ehs_rt.config import ConfigError, load_config
from ehs_rt.config.loader import load_gains, parse_overrides, stability_problems
from ehs_rt.config.schema import Config, GainSet, plain
from ehs_rt.control import setpoint
from ehs_rt.control.controllers import controller_vector
from ehs_rt.control_socket import Request

if TYPE_CHECKING:
    from ehs_rt.runtime.cycle import ControlCycle

CHANGED = " (changed by ctl)"  # a gain set's name once a gain changed
COMMANDS = ("status", "hold", "move", "setpoint", "reset", "gains", "stop")
USAGE = ("status | hold | move POS_M | setpoint SOURCE | reset | gains get | "
         "gains set KEY=VALUE ... | gains save FILE | stop")


@dataclass(frozen=True)
class GainChange:
    gains: GainSet
    params: np.ndarray  # the controller's parameter vector for ``gains``
    changes: dict[str, tuple[float, float]]  # key: (old, new)


def gains_dict(gains: GainSet) -> dict:
    """A gain set as its file holds it (pid, force_adjust)."""
    data = plain(gains)
    return {"pid": data["pid"], "force_adjust": data["force_adjust"]}


def _flat(data: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


class Commander:
    """The slow half of the commands, in the socket's thread (see the module's text)."""

    def __init__(self, cycle: ControlCycle, config: Config, controller_name: str,
                 stroke_m: tuple[float, float]):
        self.cycle = cycle
        self.config = config
        self.controller_name = controller_name
        self.stroke_m = stroke_m

    def prepare(self, request: Request) -> bool:
        """Check ``request`` and prepare its payload; False when it is answered already
        (refused, or done here)."""
        words = request.words
        name, args = words[0], words[1:]
        if name not in COMMANDS:
            request.refuse(f"unknown command {name!r}: {USAGE}")
            return False
        try:
            if name == "move":
                request.payload = self._move(args)
            elif name == "setpoint":
                request.payload = self._setpoint(args)
            elif name == "gains":
                return self._gains(request, args)
            elif args:
                raise ValueError(f"{name} takes no arguments")
        except (ValueError, ConfigError) as exc:
            problems = exc.problems if isinstance(exc, ConfigError) else [str(exc)]
            request.refuse("; ".join(problems))
            return False
        return True

    def _move(self, args: list[str]) -> float:
        if len(args) != 1:
            raise ValueError("move takes one position in m, e.g. move 0.25")
        try:
            position_m = float(args[0])
        except ValueError:
            raise ValueError(f"move {args[0]}: not a position in m") from None
        lo, hi = self.stroke_m
        if not (math.isfinite(position_m) and lo <= position_m <= hi):
            raise ValueError(f"move {args[0]}: outside the soft stroke [{lo:g}, {hi:g}] m "
                             "(safety.yaml)")
        return position_m

    def _setpoint(self, args: list[str]) -> setpoint.Source:
        if len(args) != 1:
            raise ValueError("setpoint takes one source: hold, case:NAME, file:PATH, chirp, "
                             "steps")
        text = args[0]
        if text in ("auto", "can") and text != self.cycle.source.label:
            raise ValueError(f"setpoint {text}: only at the start of a run (a PLC's frame is "
                             "received only when the run starts with setpoint.source can)")
        # The runtime's own loader: a file's rows and a case's name checked as at the start.
        config = load_config(self.config.directory, self.config.gains_file,
                             overrides=[*self.config.overrides,
                                        f"runtime.setpoint.source={text}"])
        return setpoint.build_source(text, config.runtime.setpoint, config.cases,
                                     self.stroke_m, config.period_s)

    def _gains(self, request: Request, args: list[str]) -> bool:
        what = args[0] if args else ""
        current = self.cycle.controller.gains
        if what == "get" and len(args) == 1:
            request.reply(name=current.name, gains=gains_dict(current))
            return False
        if what == "save" and len(args) == 2:
            path = Path(args[1])
            if path.exists():
                request.refuse(f"gains save {path}: exists; not replaced")
                return False
            try:
                path.write_text(yaml.safe_dump(gains_dict(current), sort_keys=False))
            except OSError as exc:
                request.refuse(f"gains save {path}: {exc.strerror or exc}")
                return False
            request.reply(saved=str(path), name=current.name)
            return False
        if what == "set" and len(args) >= 2:
            try:
                request.payload = self.gain_change(current, args[1:])
            except (ValueError, ConfigError) as exc:
                problems = exc.problems if isinstance(exc, ConfigError) else [str(exc)]
                request.refuse("; ".join(problems))
                return False
            return True
        request.refuse("gains get | gains set KEY=VALUE ... | gains save FILE")
        return False

    def gain_change(self, current: GainSet, assignments: list[str]) -> GainChange:
        """The gain set with ``assignments`` (pid.kp_v_m=60, ...) applied, checked by the
        gains file's loader and by the plant's stability conditions."""
        before = gains_dict(current)
        with tempfile.TemporaryDirectory() as tmp:
            file = Path(tmp) / f"{current.name}.yaml"
            file.write_text(yaml.safe_dump(before, sort_keys=False))
            overrides = parse_overrides([f"gains.{a}" for a in assignments])["gains"]
            new = load_gains(file, overrides)
        if new.force_adjust.enforce_stability_conditions:
            problems = stability_problems(new.force_adjust, self.config.plant)
            if problems:
                raise ValueError("; ".join(f"force_adjust.{key}: {message}"
                                           for key, message in problems))
        old_flat, new_flat = _flat(before), _flat(gains_dict(new))
        changes = {k: (old_flat[k], v) for k, v in new_flat.items() if old_flat.get(k) != v}
        base = current.name.removesuffix(CHANGED)
        new = replace(new, name=f"{base}{CHANGED}")
        return GainChange(new, controller_vector(self.controller_name, new,
                                                 self.config.plant.cylinders), changes)


def apply(cycle: ControlCycle, k: int, request: Request) -> None:
    """The loop's half: one prepared request, at the start of cycle k."""
    name = request.words[0]
    if name == "status":
        request.reply(**status(cycle, k))
    elif name == "reset":
        was = cycle.state_name
        cycle.reset(k)
        request.reply(state=cycle.state_name, was=was)
    elif name == "stop":
        cycle.stop_requested = True
        request.reply(state="stopping")
    elif name == "gains":
        change: GainChange = request.payload
        cycle.controller.params[:] = change.params
        cycle.controller.gains = change.gains
        cycle.log.info("gains_changed", cycle=k, changes={
            key: {"old": old, "new": new} for key, (old, new) in change.changes.items()})
        request.reply(changed={key: new for key, (_, new) in change.changes.items()},
                      name=change.gains.name)
    elif name == "move" and cycle.state_name != "active":
        request.refuse(f"move: only while active (the run is {cycle.state_name}); the "
                       "activation starts where the rods are")
    else:  # hold, move, setpoint: a new set-point source
        source = request.payload if name == "setpoint" else _hold_source(cycle, request)
        where = cycle.switch_source(k, source, request.payload if name == "move" else None)
        request.reply(setpoint=source.label, from_m=where)


def _hold_source(cycle: ControlCycle, request: Request) -> setpoint.Source:
    """hold (where the set-point is now) or move POS_M (hold at POS_M): a hold source."""
    sp = cycle.source.sp
    label = "hold" if request.words[0] == "hold" else f"move {request.payload:g}"
    vector = setpoint.setpoint_vector(
        setpoint.SOURCE_HOLD, relative=True,
        stroke_m=(sp[setpoint.SP_STROKE_MIN_M], sp[setpoint.SP_STROKE_MAX_M]),
        velocity_max_m_s=sp[setpoint.SP_VELOCITY_MAX_M_S],
        acceleration_max_m_s2=sp[setpoint.SP_ACCELERATION_MAX_M_S2])
    return setpoint.Source(label, vector, setpoint.EMPTY_TABLE, 0.0, None)


def status(cycle: ControlCycle, k: int) -> dict:
    """What ``ctl status`` shows: state, fault, set-point, the last cycle's values."""
    rows = cycle.rows
    row = rows.tel[(rows.count - 1) % rows.capacity] if rows.count else np.full(rec.N_TEL,
                                                                                np.nan)
    fault = cycle.monitor.fault

    def value(column: str) -> float | None:
        v = float(row[rec.TEL[column]])
        return round(v, 9) if math.isfinite(v) else None

    y1, y2 = value("position1_m"), value("position2_m")
    return {
        "state": cycle.state_name, "cycle": k, "time_s": round(k * cycle.period_s, 6),
        "fault": None if fault is None else {"cause": fault["cause"], "code": fault["code"]},
        "setpoint": cycle.source.label,
        "reference_m": round(float(cycle.limiter[setpoint.LS_REFERENCE_M]), 9),
        "position1_m": y1, "position2_m": y2,
        "sync_error_m": None if y1 is None or y2 is None else round(y1 - y2, 9),
        "command_v": [round(float(v), 6) for v in cycle.command_v],
        "internal_force_n": value("internal_force_n"),
        "gains": cycle.controller.gains.name,
    }
