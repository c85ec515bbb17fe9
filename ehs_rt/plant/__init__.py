"""The nonlinear dual-EHS plant model (paper eq. 1-11 plus the load coupling); pure, numba."""

from ehs_rt.plant.params import initial_state, plant_vector

__all__ = ["initial_state", "plant_vector"]
