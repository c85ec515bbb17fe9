"""Read a config directory (YAML, ``safe_load``) into the typed objects of :mod:`schema`.

Layout of a config directory::

    plant.yaml          Table I for both cylinders, the coupling, the initial state
    gains/default.yaml  the gain set used unless --gains names another file
    gains/*.yaml        other named gain sets (paper.yaml: the paper's own values)
    cases.yaml          the reference trajectories and durations (sine, square, ...)
    runtime.yaml        control rate and the evaluation windows

Every problem found is collected, and all of them are reported together, each as
``FILE: key.path: expected ..., got ...``.

``load_config(..., overrides=["runtime.rate_hz=1000", ...])`` (the commands' ``--set``) sets
values as if they were written in the files: each ``FILE.key.path=VALUE`` (FILE: plant, gains,
cases, runtime, hardware, safety; VALUE in YAML) is put into FILE's parsed document before
FILE is checked, so the checks and messages are the file's own; a problem at an overridden
key names the ``--set`` beside the file: ``plant.yaml (--set cylinder1.foo=1): cylinder1.foo:
unknown key (known: ...)``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import re
import struct
import types
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import yaml

from ehs_rt.config.inject import InjectionError, parse_injection
from ehs_rt.config.schema import (
    EHS_PROFILE,
    MAX_DURATION_S,
    MAX_SUBSTEPS,
    SDO_TYPES,
    SETPOINT_SOURCES,
    STATUS_BITS,
    STATUS_SIGNALS,
    SYNC_OVERFLOW_MAX,
    SYNC_OVERFLOW_MIN,
    CanopenBringUpConfig,
    CanopenControllerConfig,
    CanopenNodeConfig,
    CanopenProfile,
    CanopenStatusConfig,
    CanopenSyncConfig,
    CaseConfig,
    ChirpConfig,
    CommissionConfig,
    Config,
    ConfigError,
    CouplingParams,
    CylinderParams,
    ForceAdjustGains,
    GainSet,
    HardwareConfig,
    InitialState,
    LoopConfig,
    PdoConfig,
    PdoEntry,
    PdoSignalConfig,
    PidGains,
    PlantConfig,
    RuntimeConfig,
    SafetyConfig,
    SdoWriteConfig,
    SetpointConfig,
    SimNodeConfig,
    StepsConfig,
    StorageConfig,
    TrajectoryConfig,
    check_value,
)
from ehs_rt.config.setpoint_file import read_setpoint_file


def _default_config_dir() -> Path:
    """$EHS_RT_CONFIG, else the checkout's config/ (a source or editable install), else
    /etc/ehs-rt (where tools/install.sh puts it for an installed package)."""
    env = os.environ.get("EHS_RT_CONFIG")
    if env:
        return Path(env)
    checkout = Path(__file__).resolve().parents[2] / "config"
    if checkout.is_dir() or not Path("/etc/ehs-rt").is_dir():
        return checkout
    return Path("/etc/ehs-rt")


DEFAULT_CONFIG_DIR = _default_config_dir()
MIN_RATE_HZ = 100.0
MAX_RATE_HZ = 1000.0
# A commissioning pulse is small by definition: refused above 2 V (of a 10 V valve).
MAX_PULSE_V = 2.0
MAX_CPU = 4095  # CPU numbers beyond a kernel's CPU mask size are not CPUs
# A config file is a few kB; these bound what a file (or a --set VALUE) can make the loader
# and its messages do: the bytes read, and the values its aliases expand to.
MAX_YAML_BYTES = 1_000_000
MAX_YAML_NODES = 100_000


class _Loader(yaml.SafeLoader):
    """safe_load, but 7.0e6 is a float as in YAML 1.2 (PyYAML's 1.1 rules make it a string,
    a trap for anyone writing Table I in scientific notation), and a key written twice is an
    error (PyYAML keeps the last one silently, so a stale line would win)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        # Only the keys written in this mapping count as duplicates: merged ones (<<: *anchor)
        # may be overridden, as YAML wants and safe_load does.
        own = [(k, v) for k, v in node.value if k.tag != "tag:yaml.org,2002:merge"]
        seen: set = set()
        for key_node, _ in own:
            key = self.construct_object(key_node, deep=deep)
            try:
                hash(key)
            except TypeError:
                break  # PyYAML's own construct_mapping reports the unhashable key
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping", node.start_mark,
                    f"duplicate key {key!r}", key_node.start_mark)
            seen.add(key)
        self.flatten_mapping(node)
        return super().construct_mapping(node, deep=deep)

    def compose_document(self) -> yaml.Node:
        # PyYAML composes an alias as the node it names, once: the document stays small,
        # but whatever walks its values (a message's repr, a copy) walks every expansion;
        # nine lists of nine aliases, nine deep, are 387 million values.
        node = super().compose_document()
        nodes = _expanded_nodes(node, {}, set())
        if nodes > MAX_YAML_NODES:
            raise yaml.composer.ComposerError(
                None, None, f"its aliases expand to more than {MAX_YAML_NODES} values",
                node.start_mark)
        return node


def _expanded_nodes(node: yaml.Node, seen: dict[int, int], open_: set[int]) -> int:
    """How many nodes ``node`` is with every alias written out (an alias inside the node it
    names counts as more than any bound); each node is counted once, by its identity."""
    key = id(node)
    if key in seen:
        return seen[key]
    if key in open_:
        return MAX_YAML_NODES + 1
    open_.add(key)
    total = 1
    if isinstance(node, yaml.SequenceNode):
        for child in node.value:
            total += _expanded_nodes(child, seen, open_)
            if total > MAX_YAML_NODES:
                break
    elif isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            total += (_expanded_nodes(key_node, seen, open_)
                      + _expanded_nodes(value_node, seen, open_))
            if total > MAX_YAML_NODES:
                break
    open_.discard(key)
    seen[key] = total
    return total


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$""", re.X),
    list("-+0123456789"))


# The files an override may name, as FILE of FILE.key.path=VALUE; "gains" is the gain set in
# use (gains/default.yaml or --gains FILE), whatever its file is called.
CONFIG_FILES = ("plant", "gains", "cases", "runtime", "hardware", "safety")


@dataclasses.dataclass(frozen=True)
class Override:
    """One ``--set FILE.key.path=VALUE``, parsed (:func:`parse_override`)."""

    file: str  # one of CONFIG_FILES
    path: tuple[str, ...]  # the keys from FILE's top level down, at least one
    value: Any  # VALUE as YAML, as it would be read in the file
    text: str  # "key.path=VALUE" as given: how a message names it beside the file

    @property
    def key_path(self) -> str:
        return ".".join(self.path)


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """What PyYAML found wrong, without its marks: they point into the one-line VALUE."""
    if isinstance(exc, yaml.MarkedYAMLError) and exc.problem:
        return f"{exc.context}: {exc.problem}" if exc.context else exc.problem
    return " ".join(str(exc).split())


def parse_override(text: str) -> Override:
    """``FILE.key.path=VALUE`` as an Override; VALUE is YAML read as in the files (``100``,
    ``1e-3``, ``true``, ``[1, 2]``; no tags that build Python objects). ConfigError if
    malformed or FILE is not one of the config files."""
    where = f"--set {text}"
    key_side, sep, value_text = text.partition("=")
    if not sep:
        raise ConfigError([f"{where}: expected FILE.key.path=VALUE, got no '='"])
    parts = [part.strip() for part in key_side.split(".")]
    file, path = parts[0], tuple(parts[1:])
    if not file:
        raise ConfigError([f"{where}: expected FILE.key.path=VALUE, got no FILE "
                           f"(known: {', '.join(CONFIG_FILES)})"])
    if file not in CONFIG_FILES:
        raise ConfigError([f"{where}: unknown file {file!r} (known: {', '.join(CONFIG_FILES)})"])
    if not path:
        raise ConfigError([f"{where}: expected FILE.key.path=VALUE, got no key path after "
                           f"{file!r}"])
    if not all(path):
        raise ConfigError([f"{where}: expected FILE.key.path=VALUE, got an empty key in "
                           f"{key_side.strip()!r}"])
    try:
        value = yaml.load(value_text, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise ConfigError([f"{where}: VALUE is not valid YAML: {_yaml_problem(exc)}"]) from None
    except RecursionError:
        raise ConfigError([f"{where}: VALUE is not valid YAML: nested too deeply"]) from None
    return Override(file=file, path=path, value=value, text=f"{'.'.join(path)}={value_text}")


def _in_effect(overrides: Sequence[Override]) -> list[Override]:
    """The overrides not undone by a later one at the same key or above it (which replaced
    what they set): only these are named in messages."""
    kept = []
    for i, o in enumerate(overrides):
        if not any(later.path == o.path[:len(later.path)] for later in overrides[i + 1:]):
            kept.append(o)
    return kept


def _touches(key_path: str, problem_path: str) -> bool:
    """Whether a problem at ``problem_path`` is about the value set at ``key_path``: the same
    key, a key or item below it, or a mapping above it."""
    if not problem_path:
        return False
    return (problem_path == key_path or problem_path.startswith((key_path + ".", key_path + "["))
            or key_path.startswith(problem_path + "."))


class _Problems:
    """Collects problems of one file; with overrides, each problem names the ones it is about
    beside the file (or, when it is about none of them in particular, every one, since the
    problem is then one of the file as changed by them)."""

    def __init__(self, file: Path, overrides: Sequence[Override] = ()):
        self.file = file
        self.overrides = _in_effect(overrides)
        self.items: list[str] = []

    def label(self, paths: Iterable[str], fallback_to_all: bool = True) -> str:
        """The file, with the overrides that touch any of ``paths`` in parentheses."""
        paths = list(paths)
        named = [o for o in self.overrides if any(_touches(o.key_path, p) for p in paths)]
        if not named and fallback_to_all:
            named = self.overrides
        if not named:
            return str(self.file)
        return f"{self.file} ({', '.join('--set ' + o.text for o in named)})"

    def add(self, path: str, message: str) -> None:
        self.items.append(f"{self.label([path])}: {path or '<top>'}: {message}")


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def read_yaml(file: Path) -> Any:
    """The parsed YAML document; a missing or unparsable file is a ConfigError."""
    try:
        size = file.stat().st_size
        if size > MAX_YAML_BYTES:
            raise ConfigError([f"{file}: {size} bytes; a config file may have at most "
                               f"{MAX_YAML_BYTES}"])
        with file.open(encoding="utf-8") as f:
            # stat does not bound what a FIFO or a growing file gives: read one byte more.
            text = f.read(MAX_YAML_BYTES + 1)
        if len(text.encode("utf-8")) > MAX_YAML_BYTES:
            raise ConfigError([f"{file}: more than {MAX_YAML_BYTES} bytes; a config file may "
                               f"have at most {MAX_YAML_BYTES}"])
    except FileNotFoundError:
        raise ConfigError([f"{file}: file not found"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{file}: cannot read: {exc}"]) from None
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise ConfigError([f"{file}: not valid YAML: {exc}"]) from None
    except RecursionError:
        raise ConfigError([f"{file}: not valid YAML: nested too deeply"]) from None


def _existing_key(mapping: dict, key: str) -> Any:
    """The key of ``mapping`` that ``key`` (text of an override's path) names: itself, or a
    key written in the file that reads as it (a case called 1 is the int 1 in YAML)."""
    if key in mapping:
        return key
    return next((k for k in mapping if str(k) == key), key)


def _set(node: dict, override: Override, depth: int, problems: _Problems) -> dict:
    """A copy of ``node`` with ``override.path[depth:]`` set to the override's value. Each
    mapping on the path is copied, never changed: YAML anchors let two keys share one
    mapping (``cylinder2: *c1``), and setting a key under one must not set it under both."""
    key = _existing_key(node, override.path[depth])
    changed = dict(node)
    if depth == len(override.path) - 1:
        # A copy per load: the checks of a file may keep or alter what they are given.
        changed[key] = copy.deepcopy(override.value)
        return changed
    child = node.get(key)
    if child is None:  # absent, or written with nothing after the colon: a new mapping
        child = {}
    if not isinstance(child, dict):
        where = ".".join(override.path[:depth + 1])
        problems.add(where, f"expected a mapping of keys to set "
                            f"{'.'.join(override.path[depth + 1:])} in, got {_describe(child)}")
        return node
    changed[key] = _set(child, override, depth + 1, problems)
    return changed


def _read_with_overrides(file: Path, overrides: Sequence[Override]) -> tuple[_Problems, Any]:
    """A file's problems collector and its parsed document with the overrides set in order
    (so a later one of the same key wins); ConfigError if one cannot be set. A document that
    is not a mapping is left as it is, for the file's own check to report."""
    problems = _Problems(file, overrides)
    data = read_yaml(file)
    if overrides and isinstance(data, dict):
        for override in overrides:
            data = _set(data, override, 0, problems)
        if problems.items:
            raise ConfigError(problems.items)
    return problems, data


def _mapping(data: Any, path: str, problems: _Problems) -> dict | None:
    if isinstance(data, dict):
        return data
    problems.add(path, f"expected a mapping of keys, got {_describe(data)}")
    return None


def _child(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _check_keys(mapping: dict, known: tuple[str, ...] | set[str], path: str,
                problems: _Problems) -> None:
    """Report every key of ``mapping`` not in ``known``, with the known ones."""
    for key in mapping:
        if key not in known:
            problems.add(_child(path, str(key)),
                         f"unknown key (known: {', '.join(sorted(known))})")


def _fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if "check" in f.metadata]


def build_flat(cls: type, data: Any, path: str, problems: _Problems, **extra: Any) -> Any:
    """Check a mapping against the ruled fields of ``cls``; the instance, or None on problems."""
    before = len(problems.items)
    values = check_fields(cls, data, path, problems)
    if values is None or len(problems.items) > before:
        return None
    return cls(**values, **extra)


def check_fields(cls: type, data: Any, path: str, problems: _Problems,
                 key_paths: dict[str, str] | None = None) -> dict[str, Any] | None:
    """The values of ``data`` that pass their rules (None if ``data`` is not a mapping);
    each problem is added under ``key_paths[key]`` if given, else ``path.key``."""
    mapping = _mapping(data, path, problems)
    if mapping is None:
        return None
    key_paths = key_paths or {}

    def where(key: str) -> str:
        return key_paths.get(key, _child(path, key))

    declared = _fields(cls)
    names = {f.name for f in declared}
    for key in mapping:
        if key not in names:
            problems.add(where(str(key)), f"unknown key (known: {', '.join(sorted(names))})")
    values: dict[str, Any] = {}
    for f in declared:
        if f.name not in mapping:
            if f.default is dataclasses.MISSING:
                doc = f.metadata.get("doc")
                problems.add(where(f.name), "missing" + (f" ({doc})" if doc else ""))
            continue
        value = mapping[f.name]
        expected = check_value(f.metadata["check"], value)
        at_most = f.metadata.get("at_most")
        if expected is None and at_most is not None and value > at_most:
            expected = f"a number <= {at_most:g}"
        if expected is not None:
            problems.add(where(f.name), f"expected {expected}, got {_describe(value)}")
            continue
        values[f.name] = float(value) if isinstance(value, int) and f.type == "float" else value
    return values


# --- plant --------------------------------------------------------------------------------

_PLANT_KEYS = ("shared", "cylinder1", "cylinder2", "coupling", "initial", "substeps")


def _check_cylinder(v: dict[str, Any], name: str, shared_paths: dict[str, str],
                    problems: _Problems) -> None:
    """Relations between a cylinder's values, each checked when its values passed their own
    rules (so a bad mass does not hide Ps <= Pr). A relation broken by shared values alone
    is reported once under the shared key; one that involves this cylinder's own values
    names the cylinder."""

    def have(*keys: str) -> bool:
        return all(k in v for k in keys)

    def report(key: str, involved: tuple[str, ...], message: str) -> None:
        if all(k in shared_paths for k in involved):
            problems.add(shared_paths[key], message)
        else:
            problems.add(shared_paths.get(key, f"{name}.{key}"), f"{message} ({name})")

    if have("supply_pressure_pa", "return_pressure_pa") and (
            v["supply_pressure_pa"] <= v["return_pressure_pa"]):
        report("supply_pressure_pa", ("supply_pressure_pa", "return_pressure_pa"),
               f"expected supply pressure > return pressure ({v['return_pressure_pa']} Pa), "
               f"got {v['supply_pressure_pa']}")
    if not have("stroke_min_m", "stroke_max_m"):
        return
    if v["stroke_min_m"] >= v["stroke_max_m"]:
        report("stroke_max_m", ("stroke_min_m", "stroke_max_m"),
               f"expected stroke_max_m > stroke_min_m ({v['stroke_min_m']}), "
               f"got {v['stroke_max_m']}")
        return
    if have("volume_cap_m3", "area_cap_m2") and (
            v["volume_cap_m3"] + v["area_cap_m2"] * v["stroke_min_m"] <= 0.0):
        report("stroke_min_m", ("volume_cap_m3", "area_cap_m2", "stroke_min_m"),
               "expected a stroke end where the cap-side volume V01 + A1 y stays > 0, "
               f"got {v['stroke_min_m']}")
    if have("volume_rod_m3", "area_rod_m2") and (
            v["volume_rod_m3"] - v["area_rod_m2"] * v["stroke_max_m"] <= 0.0):
        report("stroke_max_m", ("volume_rod_m3", "area_rod_m2", "stroke_max_m"),
               "expected a stroke end where the rod-side volume V02 - A2 y stays > 0, "
               f"got {v['stroke_max_m']}")


def _check_initial(initial: dict[str, Any], cylinders: list[dict[str, Any]],
                   problems: _Problems) -> None:
    for i, cyl in enumerate(cylinders, start=1):
        if "return_pressure_pa" in cyl and "supply_pressure_pa" in cyl:
            for key in ("pressure_cap_pa", "pressure_rod_pa"):
                value = initial.get(key)
                if value is not None and not (
                        cyl["return_pressure_pa"] <= value <= cyl["supply_pressure_pa"]):
                    problems.add(f"initial.{key}",
                                 f"expected a pressure within [Pr, Ps] of cylinder{i} "
                                 f"[{cyl['return_pressure_pa']}, {cyl['supply_pressure_pa']}] "
                                 f"Pa, got {value}")
        position = initial.get("position_m")
        if (position is not None and "stroke_min_m" in cyl and "stroke_max_m" in cyl
                and not cyl["stroke_min_m"] <= position <= cyl["stroke_max_m"]):
            problems.add("initial.position_m",
                         f"expected a position within the stroke of cylinder{i} "
                         f"[{cyl['stroke_min_m']}, {cyl['stroke_max_m']}] m, got {position}")


def _top_mapping(file: Path, overrides: Sequence[Override] = ()) -> tuple[_Problems, dict]:
    """A config file's problems collector and its top level with the overrides set, which
    must be a mapping (a ConfigError at once if it is not)."""
    problems, data = _read_with_overrides(file, overrides)
    data = _mapping(data, "", problems)
    if data is None:
        raise ConfigError(problems.items)
    return problems, data


def load_plant(file: Path, overrides: Sequence[Override] = ()) -> PlantConfig:
    problems, data = _top_mapping(file, overrides)
    _check_keys(data, _PLANT_KEYS, "", problems)
    shared = data.get("shared", {})
    if _mapping(shared, "shared", problems) is None:
        shared = {}
    rules = {f.name: f.metadata["check"] for f in _fields(CylinderParams)}
    _check_keys(shared, set(rules), "shared", problems)
    for key, value in shared.items():
        if key in rules and (expected := check_value(rules[key], value)) is not None:
            # Checked even where both cylinders override it: a bad default is still wrong.
            problems.add(f"shared.{key}", f"expected {expected}, got {_describe(value)}")
    shared = {k: v for k, v in shared.items() if k in rules}
    values: list[dict[str, Any]] = []
    for name in ("cylinder1", "cylinder2"):
        own = data.get(name)
        if own is None:
            problems.add(name, "missing (the per-cylinder values: B, β_e, C_l, ...)")
            continue
        own = _mapping(own, name, problems)
        if own is None:
            continue
        # A shared value is reported where it was written, unless this cylinder overrides it.
        paths = {k: f"shared.{k}" for k in shared if k not in own}
        merged = check_fields(CylinderParams, {**shared, **own}, name, problems, paths)
        _check_cylinder(merged, name, paths, problems)
        values.append(merged)
    coupling = build_flat(CouplingParams, data.get("coupling"), "coupling", problems)
    initial = check_fields(InitialState, data.get("initial"), "initial", problems)
    substeps = data.get("substeps", "auto")
    expected = check_value(f"int:1..{MAX_SUBSTEPS}", substeps) if substeps != "auto" else None
    if expected is not None:
        problems.add("substeps", f"expected {expected} or auto, got {_describe(substeps)}")
    if initial is not None:
        _check_initial(initial, values, problems)
    problems.items = list(dict.fromkeys(problems.items))  # a shared problem, reported once
    if problems.items:
        raise ConfigError(problems.items)
    cylinders = tuple(CylinderParams(**v) for v in values)
    return PlantConfig(cylinders=cylinders, coupling=coupling,
                       initial=InitialState(**initial), substeps=substeps)


# --- gains --------------------------------------------------------------------------------

def force_rate_gain_n_v_s(cyl: CylinderParams, initial: InitialState) -> float:
    """g3 of eq. (12)-(13), N/(V s): how fast one volt of valve command changes this
    cylinder's hydraulic force P1 A1 - P2 A2, at its nominal point: the initial position, both
    chambers at (P_s + P_r) / 2 (the load-free pressure; eq. 13 is written for nominal values).
    """
    v1 = cyl.volume_cap_m3 + cyl.area_cap_m2 * initial.position_m
    v2 = cyl.volume_rod_m3 - cyl.area_rod_m2 * initial.position_m
    r1 = r2 = math.sqrt(0.5 * (cyl.supply_pressure_pa - cyl.return_pressure_pa))
    return ((cyl.area_cap_m2 * r1 / v1 + cyl.area_rod_m2 * r2 / v2)
            * cyl.valve_gain * cyl.bulk_modulus_pa)


def cylinder2_share(fa: ForceAdjustGains,
                    cylinders: tuple[CylinderParams, CylinderParams]) -> float:
    """The share s of u_F on cylinder 2's valve: the gain set's number, or for ``auto`` the
    share that keeps u_F out of the pair's mean position at rest. u_F shifts load between
    the rods (δF: +δF/A_1 on cylinder 1's load pressure, -δF/A_2 on cylinder 2's), and each
    cylinder's leakage C_l takes a flow C_l δP_L of it; with the valve flows k_i δu_i
    (k_i = g_i sqrt((P_s - P_r) / 2)), neither rod moves when 2 (1 - s) k_1 = C_l1 δF / A_1
    and 2 s k_2 = C_l2 δF / A_2: s = k_1 A_1 C_l2 / (k_1 A_1 C_l2 + k_2 A_2 C_l1), 0.816 for
    Table I. Equal valves and areas: C_l2 / (C_l1 + C_l2); no leakage at all: 1/2."""
    if fa.cylinder2_share != "auto":
        return float(fa.cylinder2_share)
    c1, c2 = cylinders
    k1, k2 = (c.valve_gain * math.sqrt(0.5 * (c.supply_pressure_pa - c.return_pressure_pa))
              for c in cylinders)
    w1, w2 = k1 * c1.area_cap_m2 * c2.leakage_m5_n_s, k2 * c2.area_cap_m2 * c1.leakage_m5_n_s
    return 0.5 if w1 + w2 == 0.0 else w1 / (w1 + w2)


def error_rate_gain_n_v_s(fa: ForceAdjustGains, plant: PlantConfig) -> float:
    """How fast one volt of u_F (+2 (1 - s) u_F on cylinder 1, -2 s u_F on cylinder 2, s the
    cylinder2_share, 1/2 in eq. 16) moves e_f, N/(V s): the g3 that Theorem 1's r = de_f/dt
    + k1 e_f sees. e_f = F_1 - F_2 (hydraulic, and m (ÿ1 - ÿ2) through eq. 1) moves by
    2 (1 - s) g3_1 + 2 s g3_2 (g3_1 + g3_2 at the equal split); the blended e_f follows
    (F_1 - F_2) / 2 above its crossover, so by half that."""
    s = cylinder2_share(fa, plant.cylinders)
    g3_1, g3_2 = (force_rate_gain_n_v_s(c, plant.initial) for c in plant.cylinders)
    total = 2.0 * (1.0 - s) * g3_1 + 2.0 * s * g3_2
    return total if fa.source in ("hydraulic", "acceleration") else 0.5 * total


def stability_problems(fa: ForceAdjustGains, plant: PlantConfig) -> list[tuple[str, str]]:
    """Theorem 1's conditions on pid_rise's gains, for the loop that runs (u_F2 = -kr e_f,
    eq. 17), in its units: (key, what is wrong) for each one broken.

    With g3 the rate at which u_F moves e_f (:func:`error_rate_gain_n_v_s`), eq. (15)-(18)
    read dr/dt = dΔ/dt - g3 kr r - g3 K sign(e_f), so Λ of eq. (24) is
    [[k1, -1/2], [-1/2, g3 kr]] and is positive definite when 4 k1 g3 kr > 1.
    """
    found = []
    if fa.source == "coupling":
        found.append(("source", "Theorem 1 needs an e_f that the valve command moves directly "
                                "(eq. 13: de_f/dt = g3 u + ...); the load cell's force is two "
                                "integrations further from u: use blended or hydraulic, or "
                                "enforce_stability_conditions: false"))
    if not fa.kr > 0:
        found.append(("kr", f"expected kr > 0 (Theorem 1), got {fa.kr}"))
    if not fa.k1_1_s > 0:
        found.append(("k1_1_s", f"expected k1 > 0 (Theorem 1), got {fa.k1_1_s}"))
    if not fa.robust_gain_v_s > 0:
        found.append(("robust_gain_v_s", f"expected K > 0 (Theorem 1), got {fa.robust_gain_v_s}"))
    g3 = error_rate_gain_n_v_s(fa, plant)
    if fa.kr > 0 and fa.k1_1_s > 0 and not 4.0 * fa.k1_1_s * g3 * fa.kr > 1.0:
        found.append(("kr", f"expected k1 g3 kr > 1/4 so that Λ = [[k1, -1/2], [-1/2, g3 kr]] "
                            "of eq. (24) is positive definite (g3 = "
                            f"{g3:.4g} N/(V s): how fast u_F moves e_f, eq. 13), got "
                            f"k1 g3 kr = {fa.k1_1_s * g3 * fa.kr:.3g}"))
    return found


def _stability_messages(gains: GainSet, problems: _Problems, plant: PlantConfig) -> None:
    if gains.force_adjust.enforce_stability_conditions:
        for key, message in stability_problems(gains.force_adjust, plant):
            problems.add(f"force_adjust.{key}", message)


def load_gains(file: Path, overrides: Sequence[Override] = ()) -> GainSet:
    problems, data = _top_mapping(file, overrides)
    _check_keys(data, ("force_adjust", "pid"), "", problems)
    pid = build_flat(PidGains, data.get("pid"), "pid", problems)
    fa = build_flat(ForceAdjustGains, data.get("force_adjust"), "force_adjust", problems)
    if problems.items:
        raise ConfigError(problems.items)
    return GainSet(name=file.stem, pid=pid, force_adjust=fa)


# --- cases and runtime --------------------------------------------------------------------

def _check_trajectory(tr: TrajectoryConfig, path: str, problems: _Problems) -> None:
    if tr.kind == "sine" and not tr.frequency_hz > 0:
        problems.add(f"{path}.frequency_hz", f"expected > 0 for a sine, got {tr.frequency_hz}")
    if tr.kind == "square" and not tr.period_s > 0:
        problems.add(f"{path}.period_s", f"expected > 0 for a square wave, got {tr.period_s}")
    if tr.kind == "ramp" and not tr.slope_m_s > 0:
        problems.add(f"{path}.slope_m_s", f"expected > 0 for a ramp, got {tr.slope_m_s}")
    if tr.kind == "trapezoid" and not tr.slope_m_s > 0:
        problems.add(f"{path}.slope_m_s", f"expected > 0 for a trapezoid (its speed), got "
                                          f"{tr.slope_m_s}")


def load_cases(file: Path, overrides: Sequence[Override] = ()) -> dict[str, CaseConfig]:
    problems, data = _top_mapping(file, overrides)
    if not data:
        problems.add("", "expected at least one case")
    cases = {}
    for name, body in data.items():
        # A name of blanks or with a line break would hide or split the message's key path:
        # such a name is quoted.
        text = str(name)
        path = text if text.strip() and text.isprintable() else repr(text)
        body = _mapping(body, path, problems)
        if body is None:
            continue
        _check_keys(body, ("duration_s", "trajectory"), path, problems)
        tr = build_flat(TrajectoryConfig, body.get("trajectory"), f"{path}.trajectory", problems)
        if tr is not None:
            _check_trajectory(tr, f"{path}.trajectory", problems)
        duration = body.get("duration_s")
        expected = check_value("positive", duration) if duration is not None else "a number > 0"
        if expected is None and duration > MAX_DURATION_S:
            expected = f"a number <= {MAX_DURATION_S:g} (a week)"
        if expected is not None:
            problems.add(f"{path}.duration_s", f"expected {expected}, got {_describe(duration)}")
        if tr is not None and expected is None:
            cases[path] = CaseConfig(name=path, trajectory=tr, duration_s=float(duration))
    if problems.items:
        raise ConfigError(problems.items)
    return cases


def load_runtime(file: Path, overrides: Sequence[Override] = ()) -> RuntimeConfig:
    problems, data = _top_mapping(file, overrides)
    _check_keys(data, ("rate_hz", "windows_s", "loop", "setpoint", "commission",
                       "storage"), "", problems)
    rate = data.get("rate_hz")
    expected = check_value("positive", rate) if rate is not None else "a number > 0 (control rate)"
    if expected is None and not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        expected = f"a rate from {MIN_RATE_HZ:g} to {MAX_RATE_HZ:g} Hz"
    if expected is not None:
        problems.add("rate_hz", f"expected {expected}, got {_describe(rate)}")
    loop = LoopConfig()
    raw_loop = data.get("loop")
    if raw_loop is not None:
        raw_loop = _mapping(raw_loop, "loop", problems)
    if raw_loop is not None:
        raw_loop = dict(raw_loop)
        cpus = raw_loop.pop("cpu_affinity", [])
        cpu_rule = f"int:0..{MAX_CPU}"
        if not (isinstance(cpus, list) and all(check_value(cpu_rule, c) is None for c in cpus)):
            problems.add("loop.cpu_affinity", f"expected a list of CPU numbers, got "
                                              f"{_describe(cpus)}")
            cpus = []
        built = build_flat(LoopConfig, raw_loop, "loop", problems, cpu_affinity=tuple(cpus))
        loop = built if built is not None else loop
    windows = []
    raw = data.get("windows_s", [])
    if not isinstance(raw, list):
        problems.add("windows_s", f"expected a list of [start_s, end_s], got {_describe(raw)}")
        raw = []
    for j, item in enumerate(raw):
        ok = (isinstance(item, list) and len(item) == 2
              and all(check_value("nonnegative", v) is None for v in item)
              and item[0] < item[1])
        if not ok:
            problems.add(f"windows_s[{j}]",
                         f"expected [start_s, end_s] with 0 <= start < end, got {_describe(item)}")
        else:
            windows.append((float(item[0]), float(item[1])))
    setpoint = _setpoint(data.get("setpoint"), problems)
    commission = _commission(data.get("commission"), problems)
    storage = StorageConfig()
    if data.get("storage") is not None:
        storage = build_flat(StorageConfig, data["storage"], "storage", problems) or storage
        for key, message in storage.cap_problems():
            problems.add(f"storage.{key}", message)
    if problems.items:
        raise ConfigError(problems.items)
    return RuntimeConfig(rate_hz=float(rate), windows_s=tuple(windows), loop=loop,
                         setpoint=setpoint, commission=commission, storage=storage)


def _section(raw: Any, path: str, problems: _Problems) -> dict | None:
    """A section of a file as a mapping of its own (a copy to pop keys from); None when it
    is missing (its defaults) or is no mapping (a problem added)."""
    if raw is None:
        return None
    raw = _mapping(raw, path, problems)
    return None if raw is None else dict(raw)


def _commission(raw: Any, problems: _Problems) -> CommissionConfig:
    """runtime.yaml's commission section (ehs-rt commission's limits); the defaults where
    it is missing."""
    raw = _section(raw, "commission", problems)
    if raw is None:
        return CommissionConfig()
    levels = raw.pop("pulse_levels_v", list(CommissionConfig().pulse_levels_v))
    if not (isinstance(levels, list) and levels
            and all(check_value("positive", v) is None and v <= MAX_PULSE_V for v in levels)):
        problems.add("commission.pulse_levels_v", f"expected a list of valve commands "
                                                  f"(V, > 0 and <= {MAX_PULSE_V:g}), got "
                                                  f"{_describe(levels)}")
        levels = [1.0]
    built = build_flat(CommissionConfig, raw, "commission", problems,
                       pulse_levels_v=tuple(sorted(float(v) for v in levels)))
    return built if built is not None else CommissionConfig()


def setpoint_source_problem(source: Any) -> str | None:
    """What is wrong with a set-point source's name (None: nothing), before the files it
    names are looked at."""
    if isinstance(source, str):
        kind, _, arg = source.partition(":")
        if (source in SETPOINT_SOURCES
                or (kind in ("case", "file") and arg.strip() and arg == arg.strip())):
            return None
    return (f"expected one of {', '.join(SETPOINT_SOURCES)}, case:NAME or file:PATH, got "
            f"{_describe(source)}")


def _setpoint(raw: Any, problems: _Problems) -> SetpointConfig:
    """runtime.yaml's setpoint section; the defaults where it is missing. A file:PATH is read
    later (_setpoint_file_problems), with the soft stroke of safety.yaml."""
    raw = _section(raw, "setpoint", problems)
    if raw is None:
        return SetpointConfig()
    parts: dict[str, Any] = {}
    chirp = raw.pop("chirp", None)
    if chirp is not None:
        parts["chirp"] = build_flat(ChirpConfig, chirp, "setpoint.chirp", problems)
        if parts["chirp"] is not None and not parts["chirp"].end_hz > parts["chirp"].start_hz:
            problems.add("setpoint.chirp.end_hz", f"expected more than start_hz "
                                                  f"{parts['chirp'].start_hz:g}, got "
                                                  f"{parts['chirp'].end_hz:g}")
    steps = raw.pop("steps", None)
    if steps is not None:
        steps = _mapping(steps, "setpoint.steps", problems)
    if steps is not None:
        steps = dict(steps)
        levels = steps.pop("levels_m", list(StepsConfig().levels_m))
        if not (isinstance(levels, list) and levels
                and all(check_value("finite", v) is None for v in levels)):
            problems.add("setpoint.steps.levels_m", f"expected a list of positions (m, "
                                                    f"relative), got {_describe(levels)}")
            levels = []
        parts["steps"] = build_flat(StepsConfig, steps, "setpoint.steps", problems,
                                    levels_m=tuple(float(v) for v in levels))
    before = len(problems.items)
    values = check_fields(SetpointConfig, raw, "setpoint", problems)
    if values is not None and "source" in values:
        expected = setpoint_source_problem(values["source"])
        if expected is not None:
            problems.add("setpoint.source", expected)
    if values is None or len(problems.items) > before or any(v is None for v in parts.values()):
        return SetpointConfig()
    return SetpointConfig(**values, **parts)


def _setpoint_file_problems(base: Path, parts: dict[str, Any],
                            overrides: dict[str, list[Override]]) -> list[str]:
    """A set-point source that names another file: a case of cases.yaml, or a set-point
    file (read now, every point inside safety.yaml's soft stroke); problems name
    runtime.yaml, or the file and its line."""
    runtime, safety, cases = parts.get("runtime"), parts.get("safety"), parts.get("cases")
    if runtime is None:
        return []
    problems = _Problems(base / "runtime.yaml", overrides["runtime"])
    source = runtime.setpoint.source
    kind, _, arg = source.partition(":")
    if kind == "case" and cases is not None and arg not in cases:
        problems.add("setpoint.source", f"unknown case {arg!r} (cases.yaml: "
                                        f"{', '.join(cases)})")
    if kind == "file" and safety is not None:
        path = Path(arg).expanduser()
        if not path.is_absolute():
            path = base / path  # as written in runtime.yaml: beside it
        form, rows, found = read_setpoint_file(
            path, (safety.soft_stroke_min_m, safety.soft_stroke_max_m))
        if found:
            return problems.items + [f"{problems.label(['setpoint.source'])}: setpoint.source: "
                                     f"{problem}" for problem in found]
        parts["runtime"] = dataclasses.replace(runtime, setpoint=dataclasses.replace(
            runtime.setpoint, file=str(path), file_form=form, file_rows=rows))
    return problems.items


def _injections(raw: Any, path: str, problems: _Problems) -> tuple[str, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        problems.add(path, f"expected a list of KIND:TARGET@TIME[:ARGS], got {_describe(raw)}")
        return ()
    for j, spec in enumerate(raw):
        try:
            parse_injection(spec)
        except InjectionError as exc:
            problems.add(f"{path}[{j}]", str(exc))
    return tuple(str(spec) for spec in raw)


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except (OSError, ValueError):  # a name too long, a NUL byte: not a file either
        return False


# --- a CANopen profile (config/NAME/profile.yaml) ----------------------------------------

PROFILE_FILE = "profile.yaml"
_PROFILE_KEYS = ("sync", "controller", "heartbeat_period_ms", "bring_up", "nodes", "frames")
# CiA 301 data types the frame kernel reads (integers), by code: (bits, signed).
_INTEGER_TYPES = {0x1: (1, False), 0x2: (8, True), 0x3: (16, True), 0x4: (32, True),
                  0x5: (8, False), 0x6: (16, False), 0x7: (32, False), 0x10: (24, True),
                  0x16: (24, False)}
_DUMMY_INDICES = range(0x1, 0x8)  # a mapping entry of a data type's index: padding
_PDO_NAME = re.compile(r"^(tpdo|rpdo)([1-9][0-9]{0,2})$")
_COB_INVALID = 1 << 31  # COB-ID bit 31: the PDO (or SYNC) does not exist
_COB_EXTENDED = 1 << 29


def _read_eds(path: Path, node_id: int) -> Any:
    """The object dictionary of an EDS or DCF, parsed by the canopen package."""
    # Imported here: the canopen package takes 0.2 s to import, and only a CANopen profile
    # needs it (every other command and test loads the ehs profile).
    import canopen.objectdictionary
    return canopen.objectdictionary.import_od(str(path), node_id)


def _od_value(od: Any, index: int, subindex: int | None = None) -> Any:
    """The default value of an object (or sub-index) of ``od``; None if it has none."""
    if index not in od:
        return None
    obj = od[index]
    if subindex is not None:
        if not hasattr(obj, "subindices") or subindex not in obj:
            return None
        obj = obj[subindex]
    elif hasattr(obj, "subindices"):
        return None
    return obj.default


def _pdo_of(frame: PdoConfig, path: str, od: Any, eds: Path,
            problems: _Problems) -> PdoConfig | None:
    """The frame with its PDO's COB-ID, transmission type and mapped objects from ``od``."""
    match = _PDO_NAME.match(frame.pdo)
    if match is None:
        problems.add(f"{path}.pdo", f"expected tpdoN or rpdoN (N from 1 to 512), got "
                                    f"{_describe(frame.pdo)}")
        return None
    receive, number = match[1] == "rpdo", int(match[2])
    comm = (0x1400 if receive else 0x1800) + number - 1
    mapping = (0x1600 if receive else 0x1A00) + number - 1
    cob_id = _od_value(od, comm, 1)
    count = _od_value(od, mapping, 0)
    if not isinstance(cob_id, int) or not isinstance(count, int):
        problems.add(f"{path}.pdo", f"{eds} has no {frame.pdo} (objects 0x{comm:04X} "
                                    f"sub-index 1 and 0x{mapping:04X} sub-index 0)")
        return None
    if cob_id & _COB_INVALID:
        problems.add(f"{path}.pdo", f"{frame.pdo} of {eds} is not valid (0x{comm:04X} "
                                    f"sub-index 1 = 0x{cob_id:08X}: bit 31 set)")
        return None
    ttype = frame.transmission_type
    if ttype < 0:
        ttype = _od_value(od, comm, 2)
        ttype = ttype if isinstance(ttype, int) else 255
    where = f"{path}.transmission_type"
    if not receive and ttype != 1:
        problems.add(where, f"expected 1 (synchronous, sent on every SYNC: the cycle takes one "
                            f"frame per sensor per SYNC), got {ttype}")
    elif receive and not (ttype <= 240 or ttype in (254, 255)):
        problems.add(where, f"expected 0..240 (synchronous: actuated at the next SYNC) or "
                            f"254, 255 (asynchronous: actuated on reception), got {ttype}")
    entries = []
    bits = 0
    for k in range(1, count + 1):
        value = _od_value(od, mapping, k)
        if not isinstance(value, int):
            problems.add(f"{path}.pdo", f"{eds}: 0x{mapping:04X} sub-index {k} has no value")
            return None
        index, sub, length = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        what = f"{eds}: {frame.pdo} maps 0x{index:04X} sub-index {sub}"
        if index in _DUMMY_INDICES:
            entries.append(PdoEntry(index, sub, length, False, "dummy"))
            bits += length
            continue
        if index not in od or (sub and not hasattr(od[index], "subindices")):
            problems.add(f"{path}.pdo", f"{what}, which its object dictionary lacks")
            return None
        var = od[index][sub] if hasattr(od[index], "subindices") else od[index]
        kind = _INTEGER_TYPES.get(var.data_type)
        if kind is None or kind[0] != length:
            problems.add(f"{path}.pdo", f"{what} with {length} bits: expected an integer "
                                        f"object of that size, got data type "
                                        f"0x{var.data_type:04X}")
            return None
        entries.append(PdoEntry(index, sub, length, kind[1], var.name))
        bits += length
    if bits > 64:
        problems.add(f"{path}.pdo", f"{eds}: {frame.pdo} maps {bits} bits; a PDO carries at "
                                    "most 64")
        return None
    mapped = {(e.index, e.subindex) for e in entries}
    for name, sig in frame.signals.items():
        if (sig.index, sig.subindex) not in mapped:
            # Named by both keys: either may be the one that is wrong (or missing: the
            # sub-index defaults to 0).
            problems.add(f"{path}.signals.{name}.index/subindex",
                         f"expected an object that {frame.pdo} of {eds} maps "
                         f"({', '.join(f'0x{i:04X}:{s}' for i, s in sorted(mapped))}), got "
                         f"0x{sig.index:04X} sub-index {sig.subindex}")
    if frame.counter_index:
        counter = next((e for e in entries if (e.index, e.subindex)
                        == (frame.counter_index, frame.counter_subindex)), None)
        if counter is None or counter.length_bits != 8 or counter.signed:
            problems.add(f"{path}.counter_index", f"expected a mapped UNSIGNED8 object of "
                                                  f"{frame.pdo}, got 0x{frame.counter_index:04X}"
                                                  f" sub-index {frame.counter_subindex}")
    mask = 0x1FFFFFFF if cob_id & _COB_EXTENDED else 0x7FF
    return dataclasses.replace(frame, receive=receive, number=number, cob_id=cob_id & mask,
                               transmission_type=ttype, entries=tuple(entries))


def _status_of(raw: Any, path: str, problems: _Problems) -> CanopenStatusConfig | None:
    """The controller's status PDO (controller.status): a COB-ID and its signals by role,
    each with its bits, in frame order."""
    raw = dict(raw) if isinstance(raw, dict) else raw
    raw_signals = raw.pop("signals", None) if isinstance(raw, dict) else None
    before = len(problems.items)
    signals = _mapping(raw_signals, f"{path}.signals", problems) or {}
    for role in signals:
        if role not in STATUS_SIGNALS:
            problems.add(f"{path}.signals.{role}",
                         f"unknown signal (known: {', '.join(STATUS_SIGNALS)})")
    for role in STATUS_SIGNALS:
        bits = signals.get(role)
        if role not in signals:
            problems.add(f"{path}.signals.{role}", "missing (its bits: 8, 16 or 32)")
        elif isinstance(bits, bool) or bits not in STATUS_BITS:
            problems.add(f"{path}.signals.{role}", f"expected its bits, 8, 16 or 32, got "
                                                   f"{_describe(bits)}")
    if len(problems.items) == before and sum(signals.values()) > 64:
        problems.add(f"{path}.signals", f"expected at most 64 bits in all (a PDO's 8 bytes), "
                                        f"got {sum(signals.values())}")
    status = build_flat(CanopenStatusConfig, raw, path, problems,
                        signals=types.MappingProxyType({str(k): v for k, v in signals.items()}))
    return status if len(problems.items) == before else None


def _sdo_writes_of(raw: Any, path: str, od: Any, eds: Path,
                   problems: _Problems) -> tuple[SdoWriteConfig, ...]:
    """A node's sdo_writes: each object's type from the EDS (or as given, for an object the
    EDS lacks), the value checked against it."""
    if raw is None:
        return ()
    if not isinstance(raw, list):
        problems.add(path, f"expected a list of {{index, subindex, value, type}}, got "
                           f"{_describe(raw)}")
        return ()
    writes = []
    by_fmt = {fmt: name for name, fmt in SDO_TYPES.items()}
    for i, item in enumerate(raw):
        where = f"{path}[{i}]"
        write = build_flat(SdoWriteConfig, item, where, problems)
        if write is None:
            continue
        var = None
        if write.index in od:
            obj = od[write.index]
            if hasattr(obj, "subindices"):
                var = obj.get(write.subindex)
            elif write.subindex == 0:
                var = obj
        eds_type = ""
        if var is not None:
            bits, signed = _INTEGER_TYPES.get(var.data_type, (0, False))
            eds_type = f"{'INTEGER' if signed else 'UNSIGNED'}{bits}"
            if eds_type not in SDO_TYPES:
                problems.add(f"{where}.index", f"{eds}: 0x{write.index:04X} sub-index "
                                               f"{write.subindex} is no integer of 8, 16 or "
                                               f"32 bits (data type 0x{var.data_type:04X})")
                continue
        if write.type and eds_type and write.type != eds_type:
            problems.add(f"{where}.type", f"expected {eds_type}, the type of 0x{write.index:04X}"
                                          f" sub-index {write.subindex} in {eds}, got "
                                          f"{write.type}")
            continue
        type_name = write.type or eds_type
        if not type_name:
            problems.add(f"{where}.type", f"missing: {eds} has no 0x{write.index:04X} sub-index "
                                          f"{write.subindex} to take its type from")
            continue
        fmt = SDO_TYPES[type_name]
        bits = struct.calcsize(fmt) * 8
        low, high = ((-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if fmt[1].islower()
                     else (0, (1 << bits) - 1))
        if not low <= write.value <= high:
            problems.add(f"{where}.value", f"expected a value of {type_name} ({low} to {high}), "
                                           f"got {write.value}")
            continue
        name = var.name if var is not None else by_fmt[fmt]
        writes.append(dataclasses.replace(write, type=type_name, fmt=fmt, name=name))
    return tuple(writes)


def load_profile(file: Path) -> CanopenProfile:
    """A CANopen profile: its nodes' EDS files parsed (canopen package) for their identity
    and the PDO layout of each of ehs-rt's frames."""
    problems, data = _top_mapping(file)
    _check_keys(data, _PROFILE_KEYS, "", problems)
    sync = build_flat(CanopenSyncConfig, data.get("sync"), "sync", problems)
    if sync is not None and not (sync.counter_overflow == 0 or SYNC_OVERFLOW_MIN
                                 <= sync.counter_overflow <= SYNC_OVERFLOW_MAX):
        problems.add("sync.counter_overflow",
                     f"expected 0 (a SYNC without counter) or an overflow value from "
                     f"{SYNC_OVERFLOW_MIN} to {SYNC_OVERFLOW_MAX} (CiA 301, object 0x1019), "
                     f"got {sync.counter_overflow}")
        sync = None
    raw_controller = data.get("controller")
    status = None
    if isinstance(raw_controller, dict) and "status" in raw_controller:
        raw_controller = dict(raw_controller)
        status = _status_of(raw_controller.pop("status"), "controller.status", problems)
    controller = build_flat(CanopenControllerConfig, raw_controller, "controller", problems,
                            status=status)
    bring_up = (build_flat(CanopenBringUpConfig, data["bring_up"], "bring_up", problems)
                if "bring_up" in data else CanopenBringUpConfig())
    top = check_fields(CanopenProfile, {k: v for k, v in data.items()
                                        if k == "heartbeat_period_ms"}, "", problems)
    nodes: dict[str, CanopenNodeConfig] = {}
    ods: dict[str, Any] = {}
    raw_nodes = _mapping(data.get("nodes"), "nodes", problems) or {}
    ids: dict[int, str] = {}
    for name, raw in raw_nodes.items():
        path = f"nodes.{name}"
        raw_writes = None
        if isinstance(raw, dict) and "sdo_writes" in raw:
            raw = dict(raw)
            raw_writes = raw.pop("sdo_writes")
        node = build_flat(CanopenNodeConfig, raw, path, problems, name=str(name))
        if node is None:
            continue
        if node.node_id in ids:
            problems.add(f"{path}.node_id", f"expected a node ID of its own, got "
                                            f"{node.node_id}, as nodes.{ids[node.node_id]}")
            continue
        if controller is not None and node.node_id == controller.node_id:
            problems.add(f"{path}.node_id", f"expected a node ID of its own, got "
                                            f"{node.node_id}, the controller's (controller."
                                            "node_id)")
            continue
        ids[node.node_id] = str(name)
        eds = file.parent / node.eds
        if not _is_file(eds):
            problems.add(f"{path}.eds", f"expected an EDS file, {eds} does not exist")
            continue
        try:
            od = _read_eds(eds, node.node_id)
        except Exception as exc:  # the canopen package raises several parser errors
            problems.add(f"{path}.eds", f"{eds} is not a valid EDS file: {exc}")
            continue
        identity = [_od_value(od, 0x1018, k) for k in (1, 2, 3)]
        device_type = _od_value(od, 0x1000)
        if not isinstance(device_type, int) or not all(isinstance(v, int) for v in identity):
            problems.add(f"{path}.eds", f"{eds}: expected the device type (0x1000) and the "
                                        "identity (0x1018 sub-indices 1..3) with values")
            continue
        ods[str(name)] = od
        nodes[str(name)] = dataclasses.replace(
            node, eds_path=str(eds), device_type=device_type, vendor_id=identity[0],
            product_code=identity[1], revision_number=identity[2],
            sdo_writes=_sdo_writes_of(raw_writes, f"{path}.sdo_writes", od, eds, problems))
    frames: dict[str, PdoConfig] = {}
    raw_frames = _mapping(data.get("frames"), "frames", problems) or {}
    for name, raw in raw_frames.items():
        path = f"frames.{name}"
        raw = dict(raw) if isinstance(raw, dict) else raw
        raw_signals = raw.pop("signals", None) if isinstance(raw, dict) else None
        signals = {}
        for sig_name, sig_raw in (_mapping(raw_signals, f"{path}.signals", problems)
                                  or {}).items():
            sig = build_flat(PdoSignalConfig, sig_raw, f"{path}.signals.{sig_name}", problems)
            if sig is not None and not (sig.scale != 0 and sig.minimum < sig.maximum):
                problems.add(f"{path}.signals.{sig_name}", "expected a scale other than 0 and "
                                                          "minimum < maximum")
            elif sig is not None:
                signals[str(sig_name)] = sig
        frame = build_flat(PdoConfig, raw, path, problems, signals=signals, name=str(name))
        if frame is None:
            continue
        if frame.node not in raw_nodes:
            problems.add(f"{path}.node", f"expected one of nodes ({', '.join(map(str, raw_nodes))})"
                                         f", got {_describe(frame.node)}")
            continue
        if frame.node not in ods:
            continue  # its node's problem is reported
        node = nodes[frame.node]
        frame = _pdo_of(dataclasses.replace(frame, node_id=node.node_id), path, ods[frame.node],
                        Path(node.eds_path), problems)
        if frame is not None:
            frames[str(name)] = frame
    if problems.items:
        raise ConfigError(problems.items)
    return CanopenProfile(heartbeat_period_ms=top["heartbeat_period_ms"], file=str(file),
                          sync=sync, controller=controller, bring_up=bring_up,
                          nodes=types.MappingProxyType(nodes),
                          frames=types.MappingProxyType(frames))


def load_hardware(file: Path, overrides: Sequence[Override] = ()) -> HardwareConfig:
    problems, data = _top_mapping(file, overrides)
    data = dict(data)
    sim = data.pop("sim_node", None)
    sim_node = None
    if isinstance(sim, dict) and "inject" in sim:
        sim = dict(sim)
        inject = _injections(sim.pop("inject"), "sim_node.inject", problems)
    else:
        inject = ()
    if sim is not None:
        sim_node = build_flat(SimNodeConfig, sim, "sim_node", problems, inject=inject)
    hardware = build_flat(HardwareConfig, data, "", problems, sim_node=sim_node)
    if hardware is not None and not _is_file(file.parent / hardware.dbc_file):
        problems.add("dbc_file", f"expected a DBC file, {file.parent / hardware.dbc_file} "
                                 "does not exist")
    if hardware is not None and hardware.profile != EHS_PROFILE:
        profile_file = file.parent / hardware.profile / PROFILE_FILE
        if not _is_file(profile_file):
            problems.add("profile", f"expected {EHS_PROFILE} or the name of a profile "
                                    f"directory, {profile_file} does not exist")
        else:
            try:
                hardware = dataclasses.replace(hardware, canopen=load_profile(profile_file))
            except ConfigError as exc:
                problems.items.extend(exc.problems)
    if problems.items:
        raise ConfigError(problems.items)
    return hardware


def load_safety(file: Path, overrides: Sequence[Override] = ()) -> SafetyConfig:
    problems, data = _read_with_overrides(file, overrides)
    safety = build_flat(SafetyConfig, data, "", problems)
    if safety is not None and not safety.soft_stroke_min_m < safety.soft_stroke_max_m:
        problems.add("soft_stroke_min_m", f"expected less than soft_stroke_max_m "
                                          f"({safety.soft_stroke_max_m:g}), got "
                                          f"{safety.soft_stroke_min_m:g}")
    if safety is not None and not safety.babbling_margin > 1:
        problems.add("babbling_margin", "expected a number > 1 (at 1 or less a healthy bus, "
                                        f"which carries what is expected, is babbling), got "
                                        f"{safety.babbling_margin:g}")
    if problems.items:
        raise ConfigError(problems.items)
    return safety


def _cross_file_problems(base: Path, parts: dict[str, Any],
                         overrides: dict[str, list[Override]], gains_file: Path) -> list[str]:
    """Problems that involve two files: the soft stroke must lie inside the end stops; the
    gains must meet Theorem 1 for this plant (unless the gain set says not to check)."""
    gain_problems = _Problems(gains_file, overrides["gains"])
    problems = _Problems(base / "safety.yaml", overrides["safety"])
    plant_overrides = _Problems(Path("plant.yaml"), overrides["plant"])
    safety, plant = parts.get("safety"), parts.get("plant")
    if plant is not None and parts.get("gains") is not None:
        _stability_messages(parts["gains"], gain_problems, plant)
    hardware_problems = _Problems(base / "hardware.yaml", overrides["hardware"])
    if plant is not None and parts.get("hardware") is not None:
        _safe_command_problems(parts["hardware"], plant, hardware_problems)
    runtime = parts.get("runtime")
    if safety is not None and runtime is not None:
        period_s = 1.0 / runtime.rate_hz
        # A cycle ends after its own deadline whenever it takes any time, and one period
        # late is an ordinary overrun on a noisy machine: the bound must leave room for it.
        if not safety.max_stall_s > 2 * period_s:
            problems.add("max_stall_s", f"expected more than two periods ({2 * period_s:g} s "
                                        f"at runtime.yaml rate_hz {runtime.rate_hz:g}), got "
                                        f"{safety.max_stall_s:g}")
        if safety.frames_lost_window_s < period_s:
            problems.add("frames_lost_window_s", f"expected at least one period ({period_s:g} "
                                                 f"s at runtime.yaml rate_hz "
                                                 f"{runtime.rate_hz:g}), got "
                                                 f"{safety.frames_lost_window_s:g}")
    if safety is not None and plant is not None:
        low = max(c.stroke_min_m for c in plant.cylinders)
        high = min(c.stroke_max_m for c in plant.cylinders)
        for key, limit, word, broken in (
                ("stroke_min_m", low, ">=", safety.soft_stroke_min_m < low),
                ("stroke_max_m", high, "<=", safety.soft_stroke_max_m > high)):
            if not broken:
                continue
            # plant.yaml names the overrides of its end stops, if any (not the others).
            plant_label = plant_overrides.label(
                [f"{c}.{key}" for c in ("shared", "cylinder1", "cylinder2")],
                fallback_to_all=False)
            problems.add(f"soft_{key}", f"expected {word} the end stop {key} of {plant_label} "
                                        f"({limit:g}), got {getattr(safety, 'soft_' + key):g}")
    return gain_problems.items + hardware_problems.items + problems.items


def _safe_command_problems(hardware: HardwareConfig, plant: PlantConfig,
                           problems: _Problems) -> None:
    """A safe command the valves cannot take is not safe: the frame would carry a clamped,
    other value (safe_command_v: 50 became +10 V on both valves)."""
    limit = min(c.valve_limit_v for c in plant.cylinders)
    commands = [("safe_command_v", hardware.safe_command_v)]
    if hardware.sim_node is not None:
        commands.append(("sim_node.failsafe_command_v", hardware.sim_node.failsafe_command_v))
    for key, value in commands:
        if abs(value) > limit:
            problems.add(key, f"expected a valve command within the valves' range ±{limit:g} V "
                              f"(plant.yaml valve_limit_v), got {value:g}")
        elif (key == "safe_command_v" and abs(value) > hardware.safe_command_band_v
              and not hardware.allow_safe_command_outside_band):
            # The simulated amplifier's fail-safe is the plant's, not a choice of this config.
            problems.add(key, f"expected a safe command within safe_command_band_v "
                              f"±{hardware.safe_command_band_v:g} V, got {value:g} (a safe state "
                              "that drives the valves: allow_safe_command_outside_band: true)")


# --- the whole directory ------------------------------------------------------------------

def parse_overrides(overrides: Sequence[str]) -> dict[str, list[Override]]:
    """Each ``FILE.key.path=VALUE`` parsed, grouped by FILE (every one of CONFIG_FILES, in the
    order given); ConfigError with every malformed one."""
    if isinstance(overrides, str):  # a str is a Sequence[str] too: one letter per override
        raise TypeError("overrides is a sequence of FILE.key.path=VALUE, not one str")
    grouped: dict[str, list[Override]] = {name: [] for name in CONFIG_FILES}
    problems: list[str] = []
    for text in overrides:
        try:
            override = parse_override(text)
        except ConfigError as exc:
            problems.extend(exc.problems)
        else:
            grouped[override.file].append(override)
    if problems:
        raise ConfigError(problems)
    return grouped


def load_config(directory: str | Path | None = None, gains: str | Path | None = None, *,
                overrides: Sequence[str] = ()) -> Config:
    """Load and check a config directory; ``gains`` names a gain-set file (default: default);
    ``overrides`` are ``FILE.key.path=VALUE`` (``--set``), set in the files' documents in order
    before they are checked."""
    grouped = parse_overrides(overrides)
    base = Path(directory) if directory is not None else DEFAULT_CONFIG_DIR
    if not base.is_dir():
        raise ConfigError([f"{base}: not a config directory"])
    gains_file = Path(gains) if gains is not None else base / "gains" / "default.yaml"
    problems: list[str] = []
    parts: dict[str, Any] = {}
    loaders = {
        "plant": (load_plant, base / "plant.yaml"),
        "gains": (load_gains, gains_file),
        "cases": (load_cases, base / "cases.yaml"),
        "runtime": (load_runtime, base / "runtime.yaml"),
        "hardware": (load_hardware, base / "hardware.yaml"),
        "safety": (load_safety, base / "safety.yaml"),
    }
    for key, (loader, file) in loaders.items():
        try:
            parts[key] = loader(file, grouped[key])
        except ConfigError as exc:
            problems.extend(exc.problems)
    problems.extend(_cross_file_problems(base, parts, grouped, gains_file))
    problems.extend(_setpoint_file_problems(base, parts, grouped))
    if problems:
        raise ConfigError(problems)
    return Config(directory=str(base), plant=parts["plant"], gains=parts["gains"],
                  cases=types.MappingProxyType(parts["cases"]), runtime=parts["runtime"],
                  hardware=parts["hardware"], safety=parts["safety"],
                  overrides=tuple(overrides), gains_file=str(gains_file))


def check_directory(directory: str | Path | None = None, *,
                    overrides: Sequence[str] = ()) -> list[str]:
    """All problems of a config directory, every gain set in gains/ included; [] if none.
    ``overrides`` (``--set``) apply to the config as :func:`load_config` loads it, so
    ``gains.*`` ones to gains/default.yaml only, not to the other gain sets checked."""
    base = Path(directory) if directory is not None else DEFAULT_CONFIG_DIR
    problems: list[str] = []
    try:
        load_config(base, overrides=overrides)
    except ConfigError as exc:
        problems.extend(exc.problems)
    # Every profile of the directory, as every gain set (the one in use says its problems
    # once: it was loaded above too).
    for file in sorted(base.glob(f"*/{PROFILE_FILE}")):
        try:
            load_profile(file)
        except ConfigError as exc:
            problems.extend(p for p in exc.problems if p not in problems)
    gains_dir = base / "gains"
    try:  # Theorem 1's conditions depend on the plant (g3): each gain set on this one
        plant = load_plant(base / "plant.yaml", parse_overrides(overrides)["plant"])
    except ConfigError:
        plant = None  # already reported by load_config
    for file in sorted(gains_dir.glob("*.yaml")) if gains_dir.is_dir() else []:
        if file.name == "default.yaml":
            continue
        try:
            gains = load_gains(file)
        except ConfigError as exc:
            problems.extend(exc.problems)
            continue
        if plant is not None:
            found = _Problems(file)
            _stability_messages(gains, found, plant)
            problems.extend(found.items)
    return problems
