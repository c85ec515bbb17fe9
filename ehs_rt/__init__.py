"""ehs-rt: real-time synchronous control of a dual electro-hydraulic servo system."""

import signal
import threading

# SIGUSR1 is the operator's reset of a latched fault, and its default action ends the
# process: sent while the command is still starting (``systemctl kill -s USR1`` does not wait
# for READY=1) it would kill it. So it is ignored from the package's first line, before numba
# loads (a quarter of a second), until ``ehs-rt run`` installs its handler. Only the default
# is replaced: a host program's own handler, or one set in another thread's time, stays.
if (threading.current_thread() is threading.main_thread()
        and signal.getsignal(signal.SIGUSR1) is signal.SIG_DFL):
    signal.signal(signal.SIGUSR1, signal.SIG_IGN)

from ehs_rt import jit_cache

# numba's cache directory is set as numba's import ends, before any kernel module's
# @njit(cache=True) reads it; so a module that needs no kernel (ehs_rt.ehst, the telemetry
# reader) loads without numba.
jit_cache.configure_on_import()

__version__ = "0.1.0"
