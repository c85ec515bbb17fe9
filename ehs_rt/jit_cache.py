"""Where numba keeps its compiled kernels, keyed by the source of every kernel.

numba's ``cache=True`` checks only the timestamp of the file that defines a function, not of
the functions it calls in other modules: after an edit (or an upgrade) of, say,
``control/kernels.py``, the fused loop in ``sim/kernel.py`` would load a stale machine-code
copy of the old controller. Keying the cache directory by a hash of the kernels' sources
(plant, control, sim, safety, the hal's constants, drivers/frame_kernel.py) and the numba
version makes any change to a kernel start from a fresh cache.

``EHS_RT_NUMBA_CACHE`` (or numba's own ``NUMBA_CACHE_DIR``) chooses the parent directory;
the default is ``$XDG_CACHE_HOME/ehs-rt`` or ``~/.cache/ehs-rt``.

A cold cache (the first start, a new version, another user) compiles every kernel, tens of
seconds on a small machine: :func:`announce_compilation` has the command say so, and name
each kernel as it is compiled; a warm cache loads in a fraction of a second, silently.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numba
import numba.core.config
from numba.core import event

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
    path = cache_dir()
    numba.core.config.CACHE_DIR = str(path)
    return path


class CompileNotice(event.Listener):
    """numba's ``numba:compile`` events (a kernel that the cache could not give) as text:
    one line before the first compilation, then each top-level kernel with its time (the
    kernels it calls are compiled inside it). ``tty``: the kernel's name is written when its
    compilation starts and the time when it ends, on one line; otherwise one whole line
    when it ends (a log, the journal). Events of other processes (forked sweep workers) are
    not said."""

    def __init__(self, write: Callable[[str], None], tty: bool = False):
        self.write = write
        self.tty = tty
        self.pid = os.getpid()
        self.depth = 0  # nested compilations: a kernel's callees
        self.kernels = 0
        self.total_s = 0.0
        self._start = 0.0

    def on_start(self, ev: event.Event) -> None:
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

    def on_end(self, ev: event.Event) -> None:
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


def kernel_name(ev: event.Event) -> str:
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
    notice = CompileNotice(write, tty)
    event.register("numba:compile", notice)
    try:
        yield notice
    finally:
        event.unregister("numba:compile", notice)
