"""A scenario suite (``ehs-rt evaluate``): named runs of a case on a config changed by ``--set``.

A suite file (default: ``scenarios.yaml`` of the config directory)::

    scenarios:
      - name: load_c1_plus_100n          # unique, required
        class: load                      # nominal, load, wear, coupling, rate, noise, trajectory
        case: sine                       # a case of cases.yaml (after the overrides), required
        duration_s: 50                   # default: the case's
        sensors: ideal                   # ideal (default) | frame_map
        set:                             # FILE.key.path: VALUE, exactly what --set takes
          plant.cylinder1.disturbance_constant_n: 100

Each scenario's config is loaded by :func:`ehs_rt.config.load_config` with the command's own
overrides first and the scenario's ``set`` after them (a scenario's value wins), so a value
set there is checked by the file's own rules. Every problem of the suite is collected and
reported together as the loader reports them, ``FILE: key.path: message``, a problem of a
scenario's ``set`` as ``SUITE: scenarios[i].set: <the loader's message>``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from ehs_rt.config.loader import (
    _check_keys,
    _describe,
    _mapping,
    _Problems,
    load_config,
    parse_override,
    read_yaml,
)
from ehs_rt.config.schema import Config, ConfigError, check_value

SCENARIO_KEYS = ("case", "class", "duration_s", "name", "sensors", "set")
# What a scenario is about, for the report's grouping; the order is the report's.
CLASSES = ("nominal", "load", "wear", "coupling", "rate", "noise", "trajectory")
# ideal: the plant's state as it is; frame_map: quantized as the CAN frame map carries it,
# plus the sim node's configured Gaussian noise (hardware.yaml sim_node.*_noise_*).
SENSORS = ("ideal", "frame_map")


@dataclass(frozen=True)
class Scenario:
    """One scenario of a suite, with the config it runs on."""

    name: str
    case: str
    duration_s: float  # the case's when the suite gives none
    sensors: str  # one of SENSORS
    label: str  # its class (one of CLASSES), or "" when the suite gives none
    overrides: tuple[str, ...]  # its own FILE.key.path=VALUE, after the command's
    config: Config  # loaded with the command's overrides and then the scenario's
    where: str  # "SUITE: scenarios[i]": how a message names it


def override_text(path: str, value: Any) -> str:
    """``path=VALUE`` with VALUE written in YAML so that ``--set`` reads back ``value``."""
    text = yaml.safe_dump(value, default_flow_style=True, width=math.inf)
    text = text.removesuffix("\n...\n").rstrip("\n")
    try:
        parsed = parse_override(f"{path}={text}").value
    except ConfigError:
        parsed = None
    if parsed == value or (parsed != parsed and value != value):  # NaN is not equal to itself
        return f"{path}={text}"
    # A string PyYAML leaves plain although the files' loader reads it as another type
    # (1e3 is a float there): JSON's quotes keep it a string.
    return f"{path}={json.dumps(value)}"


def _check_entry(entry: dict, where: str, problems: _Problems) -> bool:
    """The rules of one scenario's own keys; whether they all passed."""
    before = len(problems.items)
    _check_keys(entry, SCENARIO_KEYS, where, problems)
    rules = {"name": "str", "case": "str", "duration_s": "positive",
             "sensors": "choice:" + "|".join(SENSORS), "class": "choice:" + "|".join(CLASSES)}
    for key, rule in rules.items():
        if key not in entry:
            if key in ("name", "case"):
                problems.add(f"{where}.{key}", "missing")
            continue
        expected = check_value(rule, entry[key])
        if expected is not None:
            problems.add(f"{where}.{key}", f"expected {expected}, got {_describe(entry[key])}")
    overrides = entry.get("set", {})
    if _mapping(overrides, f"{where}.set", problems) is not None:
        for key in overrides:
            if not isinstance(key, str):
                problems.add(f"{where}.set", f"expected FILE.key.path as a key, got "
                                             f"{_describe(key)}")
    return len(problems.items) == before


def load_suite(file: str | Path, directory: str | Path | None = None,
               gains: str | Path | None = None, overrides: Sequence[str] = ()
               ) -> tuple[Scenario, ...]:
    """Check a suite file and load each scenario's config (``directory``, ``gains`` and
    ``overrides`` as :func:`load_config` takes them, the scenario's ``set`` after
    ``overrides``); ConfigError lists every problem."""
    file = Path(file)
    # The config without any scenario first: a problem of the command's own --set is
    # reported once, not once per scenario.
    load_config(directory, gains, overrides=overrides)
    problems = _Problems(file)
    data = _mapping(read_yaml(file), "", problems)
    if data is None:
        raise ConfigError(problems.items)
    _check_keys(data, ("scenarios",), "", problems)
    entries = data.get("scenarios")
    if not isinstance(entries, list) or not entries:
        problems.add("scenarios", f"expected a list of scenarios (name, case, ...), got "
                                  f"{_describe(entries)}")
        raise ConfigError(problems.items)
    seen: dict[str, int] = {}
    scenarios = []
    for i, entry in enumerate(entries):
        where = f"scenarios[{i}]"
        if _mapping(entry, where, problems) is None:
            continue
        valid = _check_entry(entry, where, problems)
        name = entry.get("name")
        if isinstance(name, str) and name in seen:
            problems.add(f"{where}.name", f"expected a name no other scenario has, got "
                                          f"{name!r} (also scenarios[{seen[name]}])")
            continue
        if isinstance(name, str):
            seen[name] = i
        if not valid:
            continue
        own = tuple(override_text(k, v) for k, v in entry.get("set", {}).items())
        try:
            config = load_config(directory, gains, overrides=[*overrides, *own])
        except ConfigError as exc:
            for line in exc.problems:
                problems.add(f"{where}.set", line)
            continue
        case = entry["case"]
        if case not in config.cases:
            problems.add(f"{where}.case", f"expected a case of cases.yaml (known: "
                                          f"{', '.join(config.cases)}), got {case!r}")
            continue
        duration = entry.get("duration_s", config.cases[case].duration_s)
        scenarios.append(Scenario(name=name, case=case, duration_s=float(duration),
                                  sensors=entry.get("sensors", "ideal"),
                                  label=entry.get("class", ""), overrides=own, config=config,
                                  where=f"{file}: {where}"))
    if problems.items:
        raise ConfigError(problems.items)
    return tuple(scenarios)
