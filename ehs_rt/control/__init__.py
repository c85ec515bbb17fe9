"""Controllers (PID, proportional and RISE internal-force adjustment) and references; pure."""

from ehs_rt.control.controllers import CONTROLLERS, SOURCES, Controller, controller_vector
from ehs_rt.control.trajectory import reference_m, trajectory_vector

__all__ = ["CONTROLLERS", "SOURCES", "Controller", "controller_vector", "reference_m",
           "trajectory_vector"]
