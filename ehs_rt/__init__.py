"""ehs-rt: real-time synchronous control of a dual electro-hydraulic servo system."""

from ehs_rt import jit_cache

# Before any kernel module is imported: their @njit(cache=True) decorators read it.
NUMBA_CACHE_DIR = jit_cache.configure()

__version__ = "0.1.0"
