"""The first start says what it is doing: a cold numba cache compiles every kernel (tens of
seconds on a small machine), announced on stderr before anything else, kernel by kernel; a
warm cache loads silently. (No time is asserted: the machine is shared and noisy.)"""

from __future__ import annotations

import io
import os
import subprocess
import sys

from numba import njit

from ehs_rt import jit_cache

RUN = [sys.executable, "-m", "ehs_rt.apps.cli", "run", "--backend", "virtual", "--lockstep",
       "--duration", "0.1", "--quiet"]


def test_a_cold_cache_is_announced_kernel_by_kernel_and_a_warm_one_is_silent(tmp_path):
    env = dict(os.environ, EHS_RT_NUMBA_CACHE=str(tmp_path / "numba"))
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("JOURNAL_STREAM", None)
    cold = subprocess.run(RUN, capture_output=True, text=True, timeout=900, env=env)
    assert cold.returncode == 0, cold.stderr
    lines = cold.stderr.splitlines()
    assert lines[0].startswith("compiling the numba kernels (first run only: they are cached "
                               f"in {tmp_path / 'numba'}")
    compiled = [line.split()[1] for line in lines if line.startswith("  compiled ")]
    for kernel in ("control.kernels.controller_step", "runtime.kernel.control_phase",
                   "safety.kernel.check_values", "drivers.frame_kernel.accept_frames"):
        assert kernel in compiled, lines
    # Before the run's own first line: the silence it explains is the compilation.
    setup = next(n for n, line in enumerate(lines) if line.startswith("backend virtual"))
    assert setup > len(compiled)
    assert not any(line.startswith("{") for line in lines)  # the notes are not log events

    warm = subprocess.run(RUN, capture_output=True, text=True, timeout=300, env=env)
    assert warm.returncode == 0, warm.stderr
    assert "compil" not in warm.stderr, warm.stderr
    assert warm.stderr.startswith("backend virtual")


def test_the_notice_names_each_top_level_kernel_once():
    @njit
    def inner(x):
        return x + 1.0

    @njit
    def outer(x):
        return inner(x) * 2.0

    text = io.StringIO()
    with jit_cache.announce_compilation(text.write) as notice:
        assert outer(1.0) == 4.0
        assert outer(2.0) == 6.0  # compiled already: nothing more
    outer(3)  # after the block: not announced
    lines = text.getvalue().splitlines()
    assert lines[0].startswith("compiling the numba kernels")
    assert len(lines) == 2 and lines[1].startswith("  compiled "), lines
    assert ("test_first_start.test_the_notice_names_each_top_level_kernel_once.<locals>.outer "
            "in ") in lines[1]
    assert notice.kernels == 1  # inner was compiled inside outer


def test_on_a_terminal_the_kernel_is_named_when_its_compilation_starts():
    @njit
    def kernel(x):
        return x * 3.0

    chunks: list[str] = []
    with jit_cache.announce_compilation(chunks.append, tty=True):
        kernel(1.0)
    assert chunks[1].endswith(".kernel ...") and chunks[2].endswith(" s\n"), chunks
