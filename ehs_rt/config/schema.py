"""Typed, immutable configuration objects and the rules each value must follow.

Every field is declared once, with its unit in the name and its rule in the metadata; the
loader (:mod:`ehs_rt.config.loader`) walks these declarations to check the YAML, so a rule
written here is also the message a user sees.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(Exception):
    """One or more configuration problems, each naming the file, the key path and the rule."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


_REQUIRED = object()
# The longest timeout, interval or period a config may give (an hour): longer ones are no
# supervision, and 1e308 s overflows when counted in cycles.
MAX_TIMEOUT_S = 3600.0
# Beyond this many RK4 steps per period a plant is too stiff for a fixed-step simulation
# (ehs_rt.plant.stability), and an explicit count this large never ends a period.
MAX_SUBSTEPS = 10_000
MAX_BITRATE_BIT_S = 1e6  # classical CAN's fastest
# The longest run or case: a bound on what a number of seconds can mean here (memory keeps
# at most the last runtime.MEMORY_WINDOW_S of any run); longer runs go with --duration 0
# (until stopped).
MAX_DURATION_S = 7 * 24 * 3600.0
# A count of cycles in a config: up to 1e6 (83 min at 200 Hz); the kernels keep counts in
# int64, which a YAML integer can exceed.
COUNT_0, COUNT_1 = "int:0..1000000", "int:1..1000000"


def rule(check: str, doc: str = "", default: Any = _REQUIRED, *,
         at_most: float | None = None) -> Any:
    """A dataclass field with a value rule: 'positive', 'nonnegative', 'finite', 'int>=1', ...;
    ``at_most``: the largest value the rule takes too (a time or a rate far beyond any
    use turns into an overflow or a loop that never ends)."""
    meta = {"check": check, "doc": doc, "at_most": at_most}
    if default is _REQUIRED:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def check_value(check: str, value: Any) -> str | None:
    """None if ``value`` satisfies ``check``, else what was expected."""
    if check.startswith("choice:"):
        choices = check.split(":", 1)[1].split("|")
        if not isinstance(value, str) or value not in choices:
            return f"one of {', '.join(choices)}"
        return None
    if check == "bool":
        return None if isinstance(value, bool) else "true or false"
    if check == "str":
        return None if isinstance(value, str) and value.strip() else "a non-empty string"
    if check.startswith("int"):
        if isinstance(value, bool) or not isinstance(value, int):
            return "an integer"
        if check.startswith("int:"):
            low, high = (int(v) for v in check[len("int:"):].split(".."))
            return None if low <= value <= high else f"an integer from {low} to {high}"
        low = int(check[len("int>="):]) if check.startswith("int>=") else None
        if low is not None and value < low:
            return f"an integer >= {low}"
        return None
    if check == "unit|auto" and value == "auto":
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "a number" + (" from 0 to 1, or auto" if check == "unit|auto" else "")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an int too large for a float
        finite = False
    if not finite:
        return "a finite number"
    if check == "positive" and not value > 0:
        return "a number > 0"
    if check == "nonnegative" and not value >= 0:
        return "a number >= 0"
    if check == "fraction" and not 0 < value <= 1:
        return "a number in (0, 1]"
    if check in ("unit", "unit|auto") and not 0 <= value <= 1:
        return "a number from 0 to 1" + (", or auto" if check == "unit|auto" else "")
    return None


@dataclass(frozen=True)
class CylinderParams:
    """One valve-controlled single-rod cylinder with its share of the load (paper Table I)."""

    mass_kg: float = rule("positive", "load mass m carried by this cylinder")
    area_cap_m2: float = rule("positive", "A1, cap-side piston area")
    area_rod_m2: float = rule("positive", "A2, rod-side annulus area")
    volume_cap_m3: float = rule("positive", "V01, cap-side volume at y = 0")
    volume_rod_m3: float = rule("positive", "V02, rod-side volume at y = 0")
    coulomb_friction_n: float = rule("nonnegative", "A_f, Coulomb friction amplitude")
    friction_velocity_m_s: float = rule("positive", "S_f(v) = tanh(v / this)")
    supply_pressure_pa: float = rule("positive", "P_s")
    return_pressure_pa: float = rule("nonnegative", "P_r")
    valve_gain: float = rule("positive", "g = sqrt(2) k_q k_i, m^4 / (s V sqrt(N))")
    valve_limit_v: float = rule("positive", "valve input saturation, ±V")
    viscous_damping_n_s_m: float = rule("nonnegative", "B")
    bulk_modulus_pa: float = rule("positive", "β_e")
    leakage_m5_n_s: float = rule("nonnegative", "C_l, internal leakage")
    stroke_min_m: float = rule("finite", "end stop, retracted")
    stroke_max_m: float = rule("finite", "end stop, extended")
    disturbance_constant_n: float = rule("finite", "f(y, ẏ, t): constant part", 0.0)
    disturbance_amplitude_n: float = rule("finite", "f: amplitude of a sine in t", 0.0)
    disturbance_frequency_hz: float = rule("nonnegative", "f: frequency of that sine", 0.0)
    disturbance_position_n_m: float = rule("finite", "f: term proportional to y", 0.0)
    disturbance_velocity_n_s_m: float = rule("finite", "f: term proportional to ẏ", 0.0)


@dataclass(frozen=True)
class CouplingParams:
    """The load between the two rods: a spring-damper; zero stiffness and damping = independent."""

    stiffness_n_m: float = rule("nonnegative", "k_c")
    damping_n_s_m: float = rule("nonnegative", "c_c")


@dataclass(frozen=True)
class InitialState:
    """Both cylinders start at rest here."""

    position_m: float = rule("finite")
    pressure_cap_pa: float = rule("finite", "P1(0)")
    pressure_rod_pa: float = rule("finite", "P2(0)")


@dataclass(frozen=True)
class PlantConfig:
    cylinders: tuple[CylinderParams, CylinderParams]
    coupling: CouplingParams
    initial: InitialState
    # An integer >= 1, or "auto": ehs_rt.plant.stability.substeps_for resolves it with the
    # control period (the loader alone does not know the rate a command line may set).
    substeps: int | str = rule("int>=1", "RK4 steps per control period, or auto")


@dataclass(frozen=True)
class PidGains:
    """Position PID per cylinder: u = kp e + ki ∫e dt - kd dy/dt (derivative on measurement)."""

    kp_v_m: float = rule("nonnegative", "proportional gain, V per m")
    ki_v_m_s: float = rule("nonnegative", "integral gain, V per (m s)")
    kd_v_s_m: float = rule("nonnegative", "derivative gain, V per (m/s)")
    derivative_filter_s: float = rule("nonnegative", "time constant of the D-term filter")
    output_limit_v: float = rule("positive", "command limit, ±V")
    # Terms a hydraulic axis needs (LinuxCNC pid's FF1, FF2, bias, deadband), each 0 (off)
    # unless given: on the set-point's velocity and acceleration (differenced from the
    # set-point each period), the valve's null offset, and its overlap.
    velocity_ff_v_s_m: float = rule("nonnegative", "V per (m/s) of set-point velocity", 0.0)
    acceleration_ff_v_s2_m: float = rule("nonnegative", "V per (m/s^2) of set-point "
                                         "acceleration", 0.0)
    bias_v: float = rule("finite", "added to the command: the valve's null offset", 0.0)
    deadband_v: float = rule("nonnegative", "added in the command's direction: the spool's "
                             "overlap", 0.0)
    # A symmetric valve on a differential cylinder (A2 < A1) moves it slower per volt inward
    # than outward, by sqrt(A2 / A1) without load and leakage (eq. (8)-(11) with the chambers'
    # force balance); on: a retracting command is multiplied by sqrt(A1 / A2) of that cylinder's
    # own areas (1 when they are equal, as in Table I).
    area_ratio_compensation: bool = rule("bool", "retracting commands times sqrt(A1 / A2)",
                                         False)


@dataclass(frozen=True)
class ForceAdjustGains:
    """Internal-force adjustment, eq. (16): u_F = -k2 e_f - ∫(kr k1 e_f + K sign(e_f)) dt.

    pid_rise runs the paper's law with k2 = kr (eq. 17); k2_v_n is pid_prop's (C2's) own gain.
    """

    source: str = rule("choice:blended|coupling|hydraulic|acceleration",
                       "what e_f is measured from")
    k2_v_n: float = rule("nonnegative", "pid_prop (C2) only: u_F = -k2 e_f, V per N")
    kr: float = rule("nonnegative", "k_r of eq. (16)-(17), V per N: pid_rise's u_F2 = -kr e_f")
    k1_1_s: float = rule("nonnegative", "k_1 of eq. (14), 1/s: the integral is kr k1 ∫e_f")
    robust_gain_v_s: float = rule("nonnegative", "K of eq. (16), V/s")
    uf3_limit_v: float = rule("positive", "clamp of the RISE integral u_F3, ±V")
    filter_s: float = rule("nonnegative", "first-order filter on e_f (and on ÿ), 0 = none")
    sign_deadband_n: float = rule("nonnegative", "|e_f| below this counts as sign 0")
    enforce_stability_conditions: bool = rule(
        "bool", "reject gains that break Theorem 1 (kr, k1, K > 0, Λ positive definite)", True)
    crossover_s: float = rule("positive", "blended source: the load cell below 1/crossover "
                                          "rad/s, the pressures above", 0.3)
    observer_filter: str = rule("choice:tracking3|lowpass2",
                                "blended source: the filter of the load estimate d: tracking3 "
                                "follows a ramping load without lag, lowpass2 (two first-order "
                                "stages) lags it", "tracking3")
    # Valve 1 gets +2 (1 - s) u_F, valve 2 -2 s u_F: their difference is always 2 u_F, and
    # s moves only the mean. Unequal cylinders answer one volt with unequal flow, so the
    # equal split (eq. 16) also drives the pair's mean position; more of u_F on the weaker
    # cylinder (a worn, leaky one) keeps it out of the mean (docs/paper-notes.md section 3);
    # auto computes that share from the plant's leakages (config.cylinder2_share).
    cylinder2_share: float | str = rule("unit|auto", "share s of u_F's differential command "
                                        "on cylinder 2's valve: u1 = PID1 + 2 (1 - s) u_F, "
                                        "u2 = PID2 - 2 s u_F; 0.5 = eq. (16); auto: from the "
                                        "plant's leakages", 0.5)


@dataclass(frozen=True)
class GainSet:
    name: str
    pid: PidGains
    force_adjust: ForceAdjustGains


@dataclass(frozen=True)
class TrajectoryConfig:
    kind: str = rule("choice:constant|sine|square|ramp|trapezoid")
    amplitude_m: float = rule("finite", "sine/square amplitude; ramp, trapezoid: travel", 0.0)
    offset_m: float = rule("finite", "", 0.0)
    frequency_hz: float = rule("nonnegative", "sine", 0.0)
    phase_rad: float = rule("finite", "sine", 0.0)
    period_s: float = rule("nonnegative", "square: full period", 0.0)
    rate_limit_m_s: float = rule("nonnegative", "square: 0 = ideal steps", 0.0)
    slope_m_s: float = rule("nonnegative", "ramp; trapezoid: speed limit of a move", 0.0)
    start_s: float = rule("finite", "ramp", 0.0)
    acceleration_m_s2: float = rule("nonnegative", "trapezoid: 0 = the speed at once", 0.0)
    dwell_s: float = rule("nonnegative", "trapezoid: rest at each end of the travel", 0.0)


@dataclass(frozen=True)
class CaseConfig:
    name: str
    trajectory: TrajectoryConfig
    duration_s: float = rule("positive")


@dataclass(frozen=True)
class LoopConfig:
    """The fixed-rate loop and the real-time setup of the process (runtime.yaml: loop)."""

    spin_s: float = rule("nonnegative", "spin on the clock for this long before each deadline",
                         0.0)
    max_consecutive_overruns: int = rule(COUNT_1, "this many overruns in a row fault", 10)
    fifo_priority: int = rule("int:0..99", "SCHED_FIFO priority 1..99; 0 = default scheduler", 0)
    cpu_affinity: tuple[int, ...] = ()  # CPUs to run on; empty = all
    lock_memory: bool = rule("bool", "mlockall(MCL_CURRENT | MCL_FUTURE)", False)
    freeze_gc: bool = rule("bool", "collect, freeze and disable the GC inside the loop", True)


# Set-point sources (runtime.yaml: setpoint.source; ehs-rt run --setpoint), besides
# case:NAME (a case of cases.yaml) and file:PATH (ehs_rt.config.setpoint_file).
SETPOINT_SOURCES = ("auto", "hold", "can", "chirp", "steps")


@dataclass(frozen=True)
class ChirpConfig:
    """The chirp excitation (setpoint.chirp), about the position at activation."""

    amplitude_m: float = rule("positive", "", 0.01)
    start_hz: float = rule("positive", "", 0.1)
    end_hz: float = rule("positive", "", 2.0)
    duration_s: float = rule("positive", "", 60.0, at_most=MAX_DURATION_S)


@dataclass(frozen=True)
class StepsConfig:
    """The step excitation (setpoint.steps): each level, relative to the position at
    activation, held for dwell_s, then back to it."""

    levels_m: tuple[float, ...] = (0.01, -0.01, 0.02, -0.02)
    dwell_s: float = rule("positive", "", 2.0, at_most=MAX_DURATION_S)


@dataclass(frozen=True)
class SetpointConfig:
    """Where the set-point comes from and the limits every source goes through
    (runtime.yaml: setpoint; ehs_rt.control.setpoint)."""

    source: str = rule("str", "auto, hold, can, chirp, steps, case:NAME or file:PATH", "auto")
    velocity_max_m_s: float = rule("positive", "", 1.2)
    acceleration_max_m_s2: float = rule("positive", "", 5.0)
    # can: cycles without a fresh set-point frame held (the last set-point) before the
    # fault; ehs_rt.safety's setpoint_lost.
    can_hold_cycles: int = rule(COUNT_0, "", 10)
    chirp: ChirpConfig = ChirpConfig()
    steps: StepsConfig = StepsConfig()
    # file:PATH, read and checked at load (ehs_rt.config.setpoint_file): its form ("points"
    # or "moves"), its rows, the file.
    file_form: str = ""
    file_rows: tuple[tuple[float, ...], ...] = ()
    file: str = ""


@dataclass(frozen=True)
class CommissionConfig:
    """The limits of ehs-rt commission's steps (runtime.yaml: commission), which the operator
    confirms at each step's prompt (or takes with --yes)."""

    settle_s: float = rule("positive", "at rest before each step's motion", 0.25,
                           at_most=60.0)
    # 1. sensors, the valves at their safe command
    sensor_window_s: float = rule("positive", "", 1.0, at_most=60.0)
    pressure_margin_pa: float = rule("nonnegative", "", 5.0e5)
    position_noise_max_m: float = rule("positive", "", 1.0e-4)
    pressure_noise_max_pa: float = rule("positive", "", 1.0e5)
    force_noise_max_n: float = rule("positive", "", 50.0)
    force_at_rest_max_n: float = rule("positive", "", 500.0)
    # 2. valves open loop: each level, + then -, on one valve, the other at its safe command
    pulse_levels_v: tuple[float, ...] = (0.02, 0.05, 0.1, 0.2)
    pulse_s: float = rule("positive", "", 0.1, at_most=10.0)
    pulse_rest_s: float = rule("positive", "", 0.3, at_most=10.0)
    motion_min_m: float = rule("positive", "", 2.0e-4)
    stiffness_ratio_max: float = rule("positive", "", 3.0)
    # 3. closed loop: one axis (the other valve safe), the other, both; 4. force adjustment
    axis_step_m: float = rule("positive", "", 0.002, at_most=0.1)
    both_step_m: float = rule("positive", "", 0.005, at_most=0.1)
    axis_loop_s: float = rule("positive", "", 1.0, at_most=60.0)
    closed_loop_s: float = rule("positive", "", 3.0, at_most=60.0)
    decay_ratio_max: float = rule("fraction", "", 0.8)
    overshoot_max_fraction: float = rule("positive", "", 1.5)
    sync_error_max_m: float = rule("positive", "", 2.0e-3)


@dataclass(frozen=True)
class StorageConfig:
    """A long run's files (runtime.yaml: storage; ehs_rt.storage): the telemetry and the CAN
    recording rotate by size or age (0: not by that), and two caps (0: none) bound what a
    run directory and the state directory of ``run --runs-dir`` hold, the oldest closed
    parts and runs deleted first."""

    telemetry_rotate_bytes: float = rule("nonnegative", "a telemetry part's size", 100e6)
    telemetry_rotate_s: float = rule("nonnegative", "a telemetry part's age", 0.0,
                                     at_most=MAX_DURATION_S)
    recording_rotate_bytes: float = rule("nonnegative", "a recording part's size", 100e6)
    recording_rotate_s: float = rule("nonnegative", "a recording part's age", 0.0,
                                     at_most=MAX_DURATION_S)
    max_run_bytes: float = rule("nonnegative", "what one run directory may hold", 0.0)
    max_total_bytes: float = rule("nonnegative", "what the state directory (--runs-dir) may "
                                  "hold, every run in it", 0.0)

    def cap_problems(self) -> list[tuple[str, str]]:
        """(key, message) for a cap the rotation cannot keep: the files being written are
        never deleted, so each cap needs both to rotate by size and room for twice them."""
        found = []
        sizes = self.telemetry_rotate_bytes + self.recording_rotate_bytes
        for key in ("max_run_bytes", "max_total_bytes"):
            cap = getattr(self, key)
            if cap <= 0:
                continue
            if self.telemetry_rotate_bytes <= 0 or self.recording_rotate_bytes <= 0:
                found.append((key, f"a cap needs telemetry_rotate_bytes and "
                                   f"recording_rotate_bytes > 0 (the files being written are "
                                   f"never deleted), got {cap:g} with "
                                   f"{self.telemetry_rotate_bytes:g} and "
                                   f"{self.recording_rotate_bytes:g}"))
            elif cap < 2 * sizes:
                found.append((key, f"expected at least twice telemetry_rotate_bytes + "
                                   f"recording_rotate_bytes ({2 * sizes:g}), got {cap:g}"))
        return found


@dataclass(frozen=True)
class RuntimeConfig:
    rate_hz: float = rule("positive", "control rate")
    windows_s: tuple[tuple[float, float], ...] = ()
    loop: LoopConfig = LoopConfig()
    setpoint: SetpointConfig = SetpointConfig()
    commission: CommissionConfig = CommissionConfig()
    storage: StorageConfig = StorageConfig()


@dataclass(frozen=True)
class SimNodeConfig:
    """The simulated plant as CAN devices (drivers/simnode.py)."""

    timing: str = rule("choice:lockstep|realtime",
                       "lockstep: each SYNC advances the plant by one period; realtime: by "
                       "the elapsed monotonic time")
    valve_timeout_s: float = rule("positive", "no valve frame for this long: fail-safe spool",
                                  at_most=MAX_TIMEOUT_S)
    failsafe_command_v: float = rule("finite", "valve input of the fail-safe spool position")
    latency_s: float = rule("nonnegative", "delay between SYNC and the sensor frames",
                            at_most=1.0)
    position_noise_m: float = rule("nonnegative", "standard deviation of sensor noise", 0.0)
    pressure_noise_pa: float = rule("nonnegative", "", 0.0)
    force_noise_n: float = rule("nonnegative", "", 0.0)
    seed: int = rule("int>=0", "random seed of the noise", 0)
    heartbeat_period_s: float = rule(
        "nonnegative", "override of the heartbeat period that the DBC's GenMsgCycleTime gives", 0.0,
        at_most=MAX_TIMEOUT_S)
    inject: tuple[str, ...] = ()  # faults to inject, KIND:TARGET@TIME[:ARGS] (docs/safety.md)


EHS_PROFILE = "ehs"  # hardware.yaml profile: the frame map of dbc_file (docs/can.md)
# CiA 301, object 0x1019: a SYNC counter runs 1..N, N from 2 to 240 (0x1019 = 0: no counter).
SYNC_OVERFLOW_MIN, SYNC_OVERFLOW_MAX = 2, 240


@dataclass(frozen=True)
class PdoSignalConfig:
    """One of ehs-rt's signals in a PDO (profile.yaml frames.NAME.signals.SIGNAL): which mapped
    object carries it, and its scaling to SI units."""

    index: int = rule("int:1..65535", "object index of the mapped object, e.g. 0x6004")
    scale: float = rule("finite", "SI units per raw digit: value = raw * scale + offset")
    minimum: float = rule("finite", "lowest plausible SI value; below it the frame is rejected")
    maximum: float = rule("finite", "highest plausible SI value")
    unit: str = rule("str", "the SI unit (m, Pa, N, V); none for a bit field (a controlword)",
                     "")
    subindex: int = rule("int:0..255", "its sub-index", 0)
    offset: float = rule("finite", "the SI value of raw 0 (a sensor's zero)", 0.0)


@dataclass(frozen=True)
class PdoEntry:
    """One mapped object of a PDO, from its EDS: 0x1600/0x1A00 entry and the object's type."""

    index: int
    subindex: int
    length_bits: int
    signed: bool
    name: str  # the object's ParameterName in the EDS


@dataclass(frozen=True)
class PdoConfig:
    """One of ehs-rt's frames as a node's PDO (profile.yaml frames.NAME), with what its EDS
    gives: COB-ID, transmission type, the mapped objects in frame order."""

    node: str = rule("str", "the node (a key of nodes) that sends or receives it")
    pdo: str = rule("str", "tpdoN (the node sends it) or rpdoN (the node receives it)")
    transmission_type: int = rule(
        "int:0..255", "overrides the EDS's (sub-index 2 of 0x1400/0x1800 + N - 1)", -1)
    counter_index: int = rule(
        "int:0..65535", "index of a mapped UNSIGNED8 object that counts frames (0: none)", 0)
    counter_subindex: int = rule("int:0..255", "its sub-index", 0)
    signals: Mapping[str, PdoSignalConfig] = field(default_factory=dict)
    name: str = ""  # the frame (the key under frames)
    node_id: int = 0
    receive: bool = False  # an RPDO: the controller sends it
    number: int = 0  # N of tpdoN / rpdoN
    cob_id: int = 0
    entries: tuple[PdoEntry, ...] = ()

    @property
    def communication_index(self) -> int:
        return (0x1400 if self.receive else 0x1800) + self.number - 1

    @property
    def mapping_index(self) -> int:
        return (0x1600 if self.receive else 0x1A00) + self.number - 1

    @property
    def synchronous(self) -> bool:
        """CiA 301: types 0..240 act on SYNC (an RPDO's data is actuated at the next one)."""
        return self.transmission_type <= 240


# CiA 301 integer data types an SDO write of the profile may name, with their struct format.
SDO_TYPES = {"INTEGER8": "<b", "INTEGER16": "<h", "INTEGER32": "<i", "UNSIGNED8": "<B",
             "UNSIGNED16": "<H", "UNSIGNED32": "<I"}


@dataclass(frozen=True)
class SdoWriteConfig:
    """One SDO download of a node's bring-up (profile.yaml nodes.NAME.sdo_writes[i]): a
    device setting such as the device mode 0x6042, written before the PDOs."""

    index: int = rule("int:1..65535", "object index, e.g. 0x6042")
    value: int = rule("int", "the value written")
    subindex: int = rule("int:0..255", "its sub-index", 0)
    type: str = rule("choice:" + "|".join(SDO_TYPES), "its CiA 301 data type (default: the "
                                                       "EDS's)", "")
    fmt: str = ""  # the struct format of the type (from the EDS when type is '')
    name: str = ""  # the object's name in the EDS, or the type


@dataclass(frozen=True)
class CanopenNodeConfig:
    """A CANopen node of the profile (profile.yaml nodes.NAME), with its EDS's identity."""

    node_id: int = rule("int:1..127", "the node ID")
    eds: str = rule("str", "its EDS (or DCF) file, relative to the profile's directory")
    sdo_writes: tuple[SdoWriteConfig, ...] = ()  # written at bring-up, before the PDOs
    name: str = ""
    eds_path: str = ""
    device_type: int = 0  # 0x1000: the profile number in the low 16 bits
    vendor_id: int = 0  # 0x1018 sub-index 1
    product_code: int = 0  # 0x1018 sub-index 2
    revision_number: int = 0  # 0x1018 sub-index 3


@dataclass(frozen=True)
class CanopenSyncConfig:
    """The controller's SYNC (profile.yaml sync)."""

    counter_overflow: int = rule(
        "int", "0x1019: the SYNC counter runs 1..this (2..240, CiA 301), or 0: no counter, "
               "a SYNC of DLC 0")
    cob_id: int = rule("int:1..2047", "COB-ID of the SYNC (0x1005)", 0x080)


# The controller's status PDO (profile.yaml controller.status): its signals by role, in
# any order; the monitor and a PLC read the runtime state and the latched fault's cause.
STATUS_SIGNALS = ("State", "FaultCode", "Cycle")
STATUS_BITS = (8, 16, 32)


@dataclass(frozen=True)
class CanopenStatusConfig:
    """The controller's status PDO, sent every cycle (profile.yaml controller.status)."""

    cob_id: int = rule("int:1..2047", "its COB-ID (e.g. 0x180 + the controller's node ID, "
                                      "CiA 301's TPDO1 of that node)")
    signals: Mapping[str, int] = field(default_factory=dict)  # role -> bits, frame order


@dataclass(frozen=True)
class CanopenControllerConfig:
    """The controller as a CANopen node (profile.yaml controller): its node ID and heartbeat,
    and how long each valve's consumer waits for it."""

    node_id: int = rule("int:1..127", "the controller's node ID (its heartbeat is 0x700 + it)")
    heartbeat_period_ms: int = rule("int:1..65535", "the controller's heartbeat period, ms")
    valve_consumer_ms: int = rule(
        "int:0..65535", "each valve's consumer heartbeat time of the controller (0x1016), ms: "
                        "a valve goes fail-safe on its own when the controller's heartbeat "
                        "stops this long (0: not watched)")
    status: CanopenStatusConfig | None = None  # its status PDO (None: none sent)


@dataclass(frozen=True)
class CanopenBringUpConfig:
    """How long the bring-up waits for the nodes (profile.yaml bring_up)."""

    boot_timeout_s: float = rule("positive", "for every node's boot-up after NMT reset "
                                             "communication", 2.0, at_most=MAX_TIMEOUT_S)
    sdo_timeout_s: float = rule("positive", "for each SDO answer", 0.3, at_most=MAX_TIMEOUT_S)
    dsm_timeout_s: float = rule("positive", "for a valve's statusword to show each device "
                                            "state", 1.0, at_most=MAX_TIMEOUT_S)


@dataclass(frozen=True)
class CanopenProfile:
    """A profile of CANopen nodes (config/NAME/profile.yaml): ehs-rt's frames are their PDOs."""

    heartbeat_period_ms: int = rule("int:1..65535", "every node's producer heartbeat time "
                                                    "(0x1017), ms")
    file: str = ""
    sync: CanopenSyncConfig | None = None
    controller: CanopenControllerConfig | None = None
    bring_up: CanopenBringUpConfig = field(default_factory=CanopenBringUpConfig)
    nodes: Mapping[str, CanopenNodeConfig] = field(default_factory=dict)
    frames: Mapping[str, PdoConfig] = field(default_factory=dict)


@dataclass(frozen=True)
class HardwareConfig:
    """Which backend carries the frames, and how (config/hardware.yaml)."""

    backend: str = rule("choice:virtual|socketcan|udp_multicast", "hardware backend")
    channel: str = rule("str", "virtual channel name, or the CAN interface (vcan0, can0)")
    bitrate_bit_s: float = rule("positive", "CAN bitrate, for the bus-load figure",
                                at_most=MAX_BITRATE_BIT_S)
    dbc_file: str = rule("str", "the frame map, relative to the config directory")
    receive_window: float = rule("fraction", "share of the period to wait for sensor frames")
    safe_command_v: float = rule("finite", "valve command of the safe state (both valves)")
    safe_command_band_v: float = rule(
        "nonnegative", "|safe_command_v| above this is refused unless allowed below: a safe "
                       "state that drives the spool is a choice to write down", 0.5)
    allow_safe_command_outside_band: bool = rule(
        "bool", "take a safe_command_v outside safe_command_band_v (still within the valves' "
                "range)", False)
    allow_network: bool = rule(
        "bool", "udp_multicast outside a network namespace whose only interface is lo (its "
                "frames then follow the default route off the machine)", False)
    profile: str = rule(
        "str", "ehs: the frame map of dbc_file; another NAME: the CANopen nodes of "
               "NAME/profile.yaml in the config directory (docs/canopen.md)", EHS_PROFILE)
    reset_faults: bool = rule(
        "bool", "a CANopen profile's bring-up resets a valve's latched fault (controlword "
                "bit R) instead of refusing the valve: an operator's decision once the cause "
                "is understood, e.g. after a killed controller (run --reset-faults)", False)
    sim_node: SimNodeConfig | None = None
    canopen: CanopenProfile | None = None  # the profile's nodes, unless profile is ehs


@dataclass(frozen=True)
class SafetyConfig:
    """Watchdogs and limits checked every cycle (config/safety.yaml, ehs_rt/safety)."""

    soft_stroke_min_m: float = rule("finite", "soft stroke limit, both rods")
    soft_stroke_max_m: float = rule("finite", "soft stroke limit, both rods")
    pressure_max_pa: float = rule("positive", "chamber pressure limit, every chamber")
    following_error_max_m: float = rule("positive", "limit of |r - y| per cylinder")
    sync_error_max_m: float = rule("positive", "limit of |y1 - y2|")
    heartbeat_timeout_s: float = rule(
        "nonnegative", "a node's heartbeat older than this faults (0: not checked)",
        at_most=MAX_TIMEOUT_S)
    max_missing_cycles: int = rule(
        COUNT_0, "cycles in a row a sensor frame may be missing, late or rejected; in such a "
                 "cycle the controller does not step and no valve frame is sent", 3)
    max_stale_cycles: int = rule(
        COUNT_0, "cycles in a row a sensor may repeat its counter (0: the first repeat faults)",
        0)
    frozen_position_cycles: int = rule(
        COUNT_1, "cycles a position may stay bit-identical while its valve is driven", 20)
    frozen_min_command_v: float = rule(
        "positive", "valve command magnitude that must move the rod within those cycles", 1.0)
    frozen_pressure_cycles: int = rule(
        COUNT_1, "cycles with its valve driven a chamber pressure may stay bit-identical "
                  "(cycles at rest pause the count; a slow steady motion holds a pressure "
                  "within one DBC step for a long time)", 600)
    frozen_force_cycles: int = rule(
        COUNT_1, "cycles with a valve driven the coupling force may stay bit-identical "
                  "(cycles at rest pause the count)", 100)
    max_frames_lost_fraction: float = rule(
        "fraction", "a sensor's frames missing, late or rejected in more than this share of the "
                    "last frames_lost_window_s fault, however they are spread", 0.5)
    # A ring of one entry per cycle: a minute is 60,000 at 1 kHz (1e308 overflowed).
    frames_lost_window_s: float = rule(
        "positive", "the window of max_frames_lost_fraction", 1.0, at_most=60.0)
    babbling_margin: float = rule(
        "positive", "frames received faster than this many times what the frame map expects "
                    "(sensor frames and our own echoed per period, heartbeats at their DBC "
                    "period) are a babbling bus", 2.0, at_most=1000.0)
    max_stall_s: float = rule(
        "positive", "a cycle ending this long after its deadline faults (default: "
                    "hardware.yaml sim_node.valve_timeout_s, the amplifiers' own timeout)", 0.05,
        at_most=MAX_TIMEOUT_S)
    max_bus_errors_per_s: float = rule(
        "nonnegative", "error frames, send and receive errors: more than this many in a second "
                       "(leaky bucket) fault; bus-off faults at once", 10.0)
    activation_timeout_s: float = rule(
        "positive", "the loop must see every sensor plausible within this time of start", 1.0,
        at_most=MAX_TIMEOUT_S)
    on_fault: str = rule("choice:hold|exit",
                         "hold: keep cycling in the safe state until reset or stop; exit: end "
                         "the run", "hold")
    warn_fraction: float = rule("fraction", "warn when a value passes this share of its limit",
                                0.8)
    warn_interval_s: float = rule("positive", "at most one warning of a kind per interval", 1.0,
                                  at_most=MAX_TIMEOUT_S)
    telemetry_required: bool = rule(
        "bool", "a telemetry row or recorded frame that cannot be written (a full disk) is a "
                "fault (telemetry_lost); false: a warning and the telemetry_lost count", False)


@dataclass(frozen=True)
class Config:
    """Everything one run needs, loaded from a config directory."""

    directory: str
    plant: PlantConfig
    gains: GainSet
    cases: Mapping[str, CaseConfig]  # read-only view
    runtime: RuntimeConfig
    hardware: HardwareConfig | None = None
    safety: SafetyConfig | None = None
    # The FILE.key.path=VALUE (--set) it was loaded with, as given: for what a command passes
    # on to another process or writes in a report, so that neither drops them.
    overrides: tuple[str, ...] = ()
    # The gain-set file it was loaded from: what loads this config again (a ctl request, a
    # child process) must take the same gains, not the directory's default.
    gains_file: str | None = None

    @property
    def dbc_path(self) -> str:
        return str(Path(self.directory) / self.hardware.dbc_file)

    @property
    def period_s(self) -> float:
        return 1.0 / self.runtime.rate_hz

    @property
    def command_limits_v(self) -> tuple[float, float]:
        """Each valve's command limit: the PID's output limit or the valve's, the smaller."""
        return tuple(min(self.gains.pid.output_limit_v, c.valve_limit_v)
                     for c in self.plant.cylinders)


def plain(value: Any) -> Any:
    """A config object as JSON's values, for a record of what a run ran with: a dataclass as a
    dict of its fields (every one, defaults too), a mapping as a dict, a tuple as a list, a
    path as a string, and a float that JSON cannot hold (inf, nan) as its name."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)
