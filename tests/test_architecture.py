"""The architecture of docs/architecture.md, checked: layers, no import circles, one
top-level package, a cycle that fits on a screen, and the fused control phase's answers."""

from __future__ import annotations

import ast
import inspect
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ehs_rt import record as rec
from ehs_rt import runtime, signals
from ehs_rt.config import load_config
from ehs_rt.control import layout, setpoint
from ehs_rt.control.controllers import controller_vector
from ehs_rt.runtime import kernel as cycle_kernel
from ehs_rt.runtime.cycle import ControlCycle
from ehs_rt.safety import SafetyMonitor

ROOT = Path(__file__).resolve().parents[1]
# Lowest first: a module may import from its own layer (without a circle) or a lower one.
LAYERS = (
    ("ehs_rt", "ehs_rt.jit_cache", "ehs_rt.log", "ehs_rt.metrics", "ehs_rt.notify",
     "ehs_rt.signals", "ehs_rt.config", "ehs_rt.progress", "ehs_rt.ehst",
     "ehs_rt.control_socket", "ehs_rt.storage"),
    ("ehs_rt.plant", "ehs_rt.control", "ehs_rt.record"),
    ("ehs_rt.hal", "ehs_rt.safety", "ehs_rt.loop", "ehs_rt.telemetry"),
    ("ehs_rt.drivers", "ehs_rt.sim"),
    ("ehs_rt.runtime",),
    ("ehs_rt.apps",),
)
# Side by side in a layer, and never importing each other: the hardware backends and the
# offline simulation.
APART = (("ehs_rt.drivers", "ehs_rt.sim"),)
# ... except that the offline simulation reads the frame map to quantize its sensors as the
# frames do (simulate(sensors="frame_map")): drivers/codec.py, the DBC compiled into codecs,
# which is no backend and imports no other module of the drivers (checked below).
APART_EXCEPT = {("ehs_rt.sim", "ehs_rt.drivers.codec")}


def _module_files() -> dict[str, Path]:
    files = {}
    for path in sorted((ROOT / "ehs_rt").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    for path in sorted((ROOT / "drivers").rglob("*.py")):
        parts = ("ehs_rt", *path.relative_to(ROOT).with_suffix("").parts)
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return files


def _imports(path: Path, module: str, is_package: bool) -> set[str]:
    """Every ehs_rt module ``module`` imports, anywhere in the file (local imports too)."""
    out = set()
    base = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("ehs_rt"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parent = base.rsplit(".", node.level - 1)[0] if node.level > 1 else base
                target = f"{parent}.{node.module}" if node.module else parent
            else:
                target = node.module or ""
            if target.startswith("ehs_rt"):
                out.add(target)
                # ``from ehs_rt.x import y`` may import the submodule y.
                out.update(f"{target}.{a.name}" for a in node.names)
    return out


def _graph() -> dict[str, set[str]]:
    files = _module_files()
    graph = {}
    for module, path in files.items():
        imported = _imports(path, module, path.name == "__init__.py")
        graph[module] = {m for m in imported if m in files and m != module}
    return graph


def _component(module: str) -> str:
    names = [name for layer in LAYERS for name in layer]
    return max((n for n in names if module == n or module.startswith(n + ".")), key=len)


def _layer(module: str) -> int:
    comp = _component(module)
    return next(i for i, layer in enumerate(LAYERS) if comp in layer)


def test_every_module_has_a_layer():
    for module in _graph():
        _layer(module)


def test_no_import_from_a_higher_layer():
    bad = [f"{m} (layer {_layer(m)}) imports {t} (layer {_layer(t)})"
           for m, targets in _graph().items() for t in targets
           if _component(t) != "ehs_rt" and _layer(t) > _layer(m)]
    assert not bad, "\n".join(bad)


def _excepted(module: str, target: str) -> bool:
    return any(_component(module) == m and target == t for m, t in APART_EXCEPT)


def test_components_kept_apart_do_not_import_each_other():
    graph = _graph()
    for a, b in APART:
        for m, targets in graph.items():
            for t in targets:
                pair = {_component(m), _component(t)}
                assert pair != {a, b} or _excepted(m, t), f"{m} imports {t}"


def test_an_excepted_module_brings_nothing_else_of_its_component():
    graph = _graph()
    for _, target in APART_EXCEPT:
        own = [t for t in graph[target] if _component(t) == _component(target)]
        assert not own, f"{target} imports {own}"


def test_the_runtime_does_not_import_the_offline_simulation():
    graph = _graph()
    for m, targets in graph.items():
        if _component(m) == "ehs_rt.runtime":
            assert not [t for t in targets if _component(t) == "ehs_rt.sim"], m


def test_no_import_circle():
    graph = _graph()
    # Package __init__ modules are imported with their submodules: a submodule importing its
    # own package's __init__ is not a circle of design, so package edges are left out.
    edges = {m: {t for t in ts if not m.startswith(t + ".")} for m, ts in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in sorted(edges[m]):
            if state.get(t) == 1:
                raise AssertionError("import circle: " + " -> ".join(
                    [*stack[stack.index(t):], t]))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m)


def test_a_test_of_the_graph_can_fail():
    assert _imports(ROOT / "ehs_rt" / "runtime" / "__init__.py", "ehs_rt.runtime", True) >= {
        "ehs_rt.runtime.cycle"}
    with pytest.raises(StopIteration):
        next(i for i, layer in enumerate(LAYERS) if "ehs_rt.nowhere" in layer)


@pytest.mark.parametrize("function", [runtime.run, ControlCycle.step])
def test_the_run_and_the_cycle_fit_on_a_screen(function):
    lines = inspect.getsource(function).splitlines()
    assert len(lines) <= 60, f"{function.__qualname__}: {len(lines)} lines"


@pytest.mark.slow
def test_the_wheel_installs_no_top_level_package_but_ehs_rt(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w",
                           str(tmp_path), str(ROOT)], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    (wheel,) = tmp_path.glob("ehs_rt-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
        assert top == {"ehs_rt"}, top
        assert "ehs_rt/drivers/can_backend.py" in names
        entry_points = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
        assert "[ehs_rt.backends]" in z.read(entry_points).decode()


# --- the fused control phase ---------------------------------------------------------------


@pytest.fixture(scope="module")
def phase():
    config = load_config()
    monitor = SafetyMonitor(config.safety, config.period_s)
    c = controller_vector("pid_rise", config.gains, config.plant.cylinders)
    source = setpoint.build_source("case:sine", config.runtime.setpoint, config.cases,
                                   (-1.0, 1.0), config.period_s)
    values = np.zeros(signals.N_SIGNALS)
    values[signals.P1_CYL1_PA:signals.FORCE_N] = 1e6

    def call(c_vec: np.ndarray, v: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
        tel = np.full((1, rec.N_TEL), np.nan)
        valve = np.zeros(2)
        r = cycle_kernel.control_phase(
            monitor.limits, monitor.value_state.copy(), v, np.zeros(2), c_vec,
            np.zeros(layout.N_CTRL_STATE), source.sp, 0.0, 0.0, config.period_s,
            np.zeros(layout.N_CTRL_OUT), valve, tel, 0, monitor.following_warn_m, np.zeros(1),
            source.table, np.zeros(setpoint.N_LIMIT_STATE))
        return r, valve, tel[0]

    return call, c, values


def test_the_control_phase_quick_path_writes_the_row(phase):
    call, c, values = phase
    r, valve, row = call(c, values)
    assert r == 0
    assert row[rec.COL_COMMAND1_V] == valve[0] and row[rec.COL_COMMAND2_V] == valve[1]
    assert row[rec.COL_INTERNAL_FORCE_N] == values[signals.FORCE_N]


def test_the_control_phase_flags_a_nan_command(phase):
    call, c, values = phase
    bad = c.copy()
    bad[layout.KP_V_M] = np.nan
    bad[layout.U_MIN_V] = bad[layout.U_MAX_V] = np.nan  # no clamp can hide it
    r, valve, _ = call(bad, values)
    assert np.isnan(valve[0])
    assert r & cycle_kernel.CHECK_OUTPUTS


def test_the_control_phase_computes_nothing_on_a_values_fault(phase):
    call, c, values = phase
    v = values.copy()
    v[signals.POSITION1_M] = np.inf
    r, valve, row = call(c, v)
    assert r >= 16 and not r & cycle_kernel.CHECK_OUTPUTS
    assert np.isnan(row[rec.COL_COMMAND1_V]) and valve[0] == 0.0
