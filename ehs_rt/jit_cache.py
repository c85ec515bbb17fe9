"""Where numba keeps its compiled kernels, keyed by the source of every kernel.

numba's ``cache=True`` checks only the timestamp of the file that defines a function, not of
the functions it calls in other modules: after an edit (or an upgrade) of, say,
``control/kernels.py``, the fused loop in ``sim/kernel.py`` would load a stale machine-code
copy of the old controller. Keying the cache directory by a hash of the kernels' sources
(plant, control, sim, safety, the hal's constants, drivers/frame_kernel.py) and the numba
version makes any change to a kernel start from a fresh cache.

``EHS_RT_NUMBA_CACHE`` (or numba's own ``NUMBA_CACHE_DIR``) chooses the parent directory;
the default is ``$XDG_CACHE_HOME/ehs-rt`` or ``~/.cache/ehs-rt``.

``import ehs_rt`` does not load numba: :func:`configure_on_import` sets the cache as numba's
import ends (before any module below it can decorate a kernel), so what needs no kernel (the
telemetry reader ``ehs_rt.ehst``, an export) starts without numba and llvmlite.

A cold cache (the first start, a new version, another user) compiles every kernel, tens of
seconds on a small machine: :func:`announce_compilation` has the command say so, and name
each kernel as it is compiled; a warm cache loads in a fraction of a second, silently.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.abc
import importlib.machinery
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

PACKAGE_DIR = Path(__file__).resolve().parent
# Every numba kernel lives in these packages and files and calls only into them (the hal's
# constants are compiled into the kernels that read them).
KERNEL_PACKAGES = ("plant", "control", "sim", "safety")
# drivers/ installs as ehs_rt/drivers; in a source checkout it stands beside ehs_rt/.
KERNEL_FILES = (PACKAGE_DIR / "hal" / "__init__.py",
                PACKAGE_DIR / "drivers" / "frame_kernel.py",
                PACKAGE_DIR.parent / "drivers" / "frame_kernel.py")


def source_digest() -> str:
    """A short hash of the kernel packages' sources and of the numba version."""
    import numba  # called once numba is loaded (configure), or to name the directory

    h = hashlib.sha256(numba.__version__.encode())
    files = [p for pkg in KERNEL_PACKAGES for p in (PACKAGE_DIR / pkg).rglob("*.py")]
    for path in sorted(files) + [p for p in KERNEL_FILES if p.exists()]:
        h.update(path.relative_to(PACKAGE_DIR.parent).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    parent = os.environ.get("EHS_RT_NUMBA_CACHE") or os.environ.get("NUMBA_CACHE_DIR")
    if not parent:
        xdg = os.environ.get("XDG_CACHE_HOME")
        parent = str(Path(xdg) / "ehs-rt" if xdg else Path.home() / ".cache" / "ehs-rt")
    return Path(parent) / f"numba-{source_digest()}"


def configure() -> Path:
    """Point numba's cache at :func:`cache_dir`; must run before any kernel is decorated."""
    import numba.core.config

    path = cache_dir()
    numba.core.config.CACHE_DIR = str(path)
    return path


class _ConfigureAfterExec(importlib.abc.Loader):
    """numba's own loader, and then :func:`configure`."""

    def __init__(self, loader: importlib.abc.Loader):
        self._loader = loader

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self._loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self._loader.exec_module(module)
        configure()


class _NumbaImportHook(importlib.abc.MetaPathFinder):
    """Finds ``numba`` with the other finders and wraps its loader; once only."""

    def find_spec(self, name: str, path: object = None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if name != "numba":
            return None
        sys.meta_path.remove(self)
        for finder in sys.meta_path:
            find = getattr(finder, "find_spec", None)
            spec = find(name, path, target) if find is not None else None
            if spec is not None:
                if spec.loader is not None:
                    spec.loader = _ConfigureAfterExec(spec.loader)
                return spec
        return None


def configure_on_import() -> None:
    """:func:`configure` now if numba is loaded already (a host program imported it first),
    else as soon as its import ends: the kernels' ``@njit(cache=True)`` run after that."""
    if "numba" in sys.modules:
        configure()
    elif not any(isinstance(f, _NumbaImportHook) for f in sys.meta_path):
        sys.meta_path.insert(0, _NumbaImportHook())


class CompileNotice:
    """numba's ``numba:compile`` events (a kernel that the cache could not give) as text:
    one line before the first compilation, then each top-level kernel with its time (the
    kernels it calls are compiled inside it). ``tty``: the kernel's name is written when its
    compilation starts and the time when it ends, on one line; otherwise one whole line
    when it ends (a log, the journal). Events of other processes (forked sweep workers) are
    not said. (A plain class: numba's Listener base is made in :func:`announce_compilation`,
    so that importing this module loads no numba.)"""

    def __init__(self, write: Callable[[str], None], tty: bool = False):
        self.write = write
        self.tty = tty
        self.pid = os.getpid()
        self.depth = 0  # nested compilations: a kernel's callees
        self.kernels = 0
        self.total_s = 0.0
        self._start = 0.0

    def on_start(self, ev: Any) -> None:
        if os.getpid() != self.pid:
            return
        self.depth += 1
        if self.depth > 1:
            return
        if self.kernels == 0:
            self.write(f"compiling the numba kernels (first run only: they are cached in "
                       f"{cache_dir()}) ...\n")
        self.kernels += 1
        self._start = time.perf_counter()
        if self.tty:
            self.write(f"  {kernel_name(ev)} ...")

    def on_end(self, ev: Any) -> None:
        if os.getpid() != self.pid or self.depth == 0:
            return
        self.depth -= 1
        if self.depth:
            return
        elapsed_s = time.perf_counter() - self._start
        self.total_s += elapsed_s
        if self.tty:
            self.write(f" {elapsed_s:.1f} s\n")
        else:
            self.write(f"  compiled {kernel_name(ev)} in {elapsed_s:.1f} s\n")


def kernel_name(ev: Any) -> str:
    """The compiled function's module and name, without the package's prefix."""
    func = getattr(ev.data.get("dispatcher"), "py_func", None) if ev.data else None
    if func is None:
        return "?"
    module = func.__module__.removeprefix("ehs_rt.")
    return f"{module}.{func.__qualname__}"


@contextlib.contextmanager
def announce_compilation(write: Callable[[str], None], tty: bool = False
                         ) -> Iterator[CompileNotice]:
    """While inside: every compilation numba does in this process is said through
    ``write`` (:class:`CompileNotice`)."""
    from numba.core import event  # the command is about to load its kernels: numba is due

    notice = CompileNotice(write, tty)

    class Listener(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            notice.on_start(ev)

        def on_end(self, ev: event.Event) -> None:
            notice.on_end(ev)

    listener = Listener()
    event.register("numba:compile", listener)
    try:
        yield notice
    finally:
        event.unregister("numba:compile", listener)
