"""Pack the typed plant configuration into the kernels' parameter and state vectors."""

from __future__ import annotations

import math

import numpy as np

from ehs_rt.config.schema import CylinderParams, PlantConfig
from ehs_rt.plant import model as pm

_FIELDS = {
    pm.MASS_KG: "mass_kg",
    pm.A1_M2: "area_cap_m2",
    pm.A2_M2: "area_rod_m2",
    pm.V01_M3: "volume_cap_m3",
    pm.V02_M3: "volume_rod_m3",
    pm.COULOMB_N: "coulomb_friction_n",
    pm.SUPPLY_PA: "supply_pressure_pa",
    pm.RETURN_PA: "return_pressure_pa",
    pm.VALVE_GAIN: "valve_gain",
    pm.VISCOUS_N_S_M: "viscous_damping_n_s_m",
    pm.BULK_MODULUS_PA: "bulk_modulus_pa",
    pm.LEAKAGE_M5_N_S: "leakage_m5_n_s",
    pm.FRICTION_VELOCITY_M_S: "friction_velocity_m_s",
    pm.VALVE_LIMIT_V: "valve_limit_v",
    pm.STROKE_MIN_M: "stroke_min_m",
    pm.STROKE_MAX_M: "stroke_max_m",
    pm.DIST_CONST_N: "disturbance_constant_n",
    pm.DIST_AMPLITUDE_N: "disturbance_amplitude_n",
    pm.DIST_POSITION_N_M: "disturbance_position_n_m",
    pm.DIST_VELOCITY_N_S_M: "disturbance_velocity_n_s_m",
}


def _pack_cylinder(cyl: CylinderParams, p: np.ndarray, offset: int) -> None:
    for index, name in _FIELDS.items():
        p[offset + index] = getattr(cyl, name)
    p[offset + pm.DIST_OMEGA_RAD_S] = 2.0 * math.pi * cyl.disturbance_frequency_hz


def plant_vector(plant: PlantConfig) -> np.ndarray:
    """The float64[N_PARAMS] parameter vector of :mod:`ehs_rt.plant.model`."""
    p = np.zeros(pm.N_PARAMS)
    for i, cyl in enumerate(plant.cylinders):
        _pack_cylinder(cyl, p, pm.CYL_STRIDE * i)
    p[pm.COUPLING_STIFFNESS_N_M] = plant.coupling.stiffness_n_m
    p[pm.COUPLING_DAMPING_N_S_M] = plant.coupling.damping_n_s_m
    return p


def initial_state(plant: PlantConfig) -> np.ndarray:
    """The float64[8] state at t = 0: both cylinders at rest at the configured point."""
    x = np.zeros(pm.N_STATES)
    for i in range(2):
        x[4 * i + pm.POS] = plant.initial.position_m
        x[4 * i + pm.P1] = plant.initial.pressure_cap_pa
        x[4 * i + pm.P2] = plant.initial.pressure_rod_pa
    return x
