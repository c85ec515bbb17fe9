"""Where numba keeps its compiled kernels, keyed by the source of every kernel.

numba's ``cache=True`` checks only the timestamp of the file that defines a function, not of
the functions it calls in other modules: after an edit (or an upgrade) of, say,
``control/kernels.py``, the fused loop in ``sim/kernel.py`` would load a stale machine-code
copy of the old controller. Keying the cache directory by a hash of the kernels' sources
(plant, control, sim, safety, the hal's constants, drivers/frame_kernel.py) and the numba
version makes any change to a kernel start from a fresh cache.

``EHS_RT_NUMBA_CACHE`` (or numba's own ``NUMBA_CACHE_DIR``) chooses the parent directory;
the default is ``$XDG_CACHE_HOME/ehs-rt`` or ``~/.cache/ehs-rt``.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba
import numba.core.config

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
