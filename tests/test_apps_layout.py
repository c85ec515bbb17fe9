"""The apps wing: cli.py imports the apps, no app imports cli.py, the core imports no app.

The imports are read from the source (ast), so an import inside a function counts as well.
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

from ehs_rt.apps import cli

PACKAGE = Path(__file__).resolve().parents[1] / "ehs_rt"
APPS = PACKAGE / "apps"
# Every subcommand of ehs-rt before the apps wing (the wing keeps each one), and those added
# since.
SUBCOMMANDS = {"plot", "monitor", "check-config", "simulate", "run", "sim-node", "reproduce",
               "tune", "safety-table", "bench", "evaluate", "dbc",
               "devices", "export", "identify", "ctl", "commission"}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(path: Path) -> set[str]:
    """The ehs_rt modules (or, for ``from PACKAGE import NAME``, PACKAGE.NAME) that the file
    imports anywhere in it, relative imports resolved."""
    package = module_name(path).rsplit(".", 1)[0] if path.name != "__init__.py" else (
        module_name(path))
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
    return {n for n in names if n == "ehs_rt" or n.startswith("ehs_rt.")}


def app_files() -> list[Path]:
    files = sorted(APPS.rglob("*.py"))
    assert APPS / "cli.py" in files and APPS / "tune.py" in files  # the scan sees the apps
    return files


def test_no_app_imports_the_cli():
    """Only the console script (entry.py, which hands every command but ctl to it)."""
    offenders = [str(p.relative_to(PACKAGE)) for p in app_files()
                 if p.name not in ("cli.py", "entry.py") and "ehs_rt.apps.cli" in imported(p)]
    assert offenders == []


def test_no_core_module_imports_an_app():
    core = [p for p in PACKAGE.rglob("*.py") if APPS not in p.parents]
    core += list((PACKAGE.parent / "drivers").rglob("*.py"))  # installed as ehs_rt.drivers
    assert len(core) > 10
    offenders = {str(p): sorted(n for n in imported(p) if n.startswith("ehs_rt.apps"))
                 for p in core}
    assert {p: names for p, names in offenders.items() if names} == {}


def test_the_apps_import_no_circle():
    graph = {module_name(p): {n for n in imported(p) if n.startswith("ehs_rt.apps.")}
             for p in app_files()}
    graph = {m: {n for n in deps if n in graph and n != m} for m, deps in graph.items()}
    done: set[str] = set()

    def visit(module: str, path: tuple[str, ...]) -> None:
        assert module not in path, " -> ".join([*path, module])
        if module in done:
            return
        for dep in sorted(graph[module]):
            visit(dep, (*path, module))
        done.add(module)

    for module in sorted(graph):
        visit(module, ())
    assert "ehs_rt.apps.tune" in graph["ehs_rt.apps.cli"]


def test_the_cli_has_every_subcommand_of_before():
    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(sub.choices) == SUBCOMMANDS
