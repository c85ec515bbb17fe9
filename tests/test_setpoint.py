"""Set-point sources (runtime.yaml setpoint, ``run --setpoint``) and their limits, each
against the simulated plant (the virtual backend, lockstep)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ehs_rt import runtime
from ehs_rt.config import ConfigError, load_config
from ehs_rt.control import setpoint as sp_mod
from ehs_rt.record import TEL

CLI = [sys.executable, "-m", "ehs_rt.apps.cli"]
PERIOD_S = 0.005


def _run(request, *overrides: str, duration_s: float | None = None, case: str | None = None,
         backend: str = "virtual") -> runtime.RunResult:
    config = load_config(overrides=list(overrides))
    return runtime.run(config, runtime.RunOptions(
        case=case, backend=backend, channel=f"sp-{request.node.name}", lockstep=True,
        progress=False, duration_s=duration_s))


def _columns(outcome: runtime.RunResult) -> tuple[np.ndarray, ...]:
    tel = outcome.result.telemetry
    return (tel[:, TEL["time_s"]], tel[:, TEL["reference_m"]], tel[:, TEL["position1_m"]],
            tel[:, TEL["position2_m"]])


def _within_limits(reference: np.ndarray, config) -> None:
    limits = config.runtime.setpoint
    v = np.diff(reference) / PERIOD_S
    a = np.diff(v) / PERIOD_S
    assert np.abs(v).max() <= limits.velocity_max_m_s * (1 + 1e-9)
    assert np.abs(a).max() <= limits.acceleration_max_m_s2 * (1 + 1e-9)
    assert config.safety.soft_stroke_min_m <= reference.min()
    assert reference.max() <= config.safety.soft_stroke_max_m


# --- the limiter ------------------------------------------------------------------------------

def _limited(kind_kw: dict, n: int, targets=None, vmax=1.2, amax=5.0, stroke=(-1.35, 1.35),
             start_m=0.0) -> tuple[np.ndarray, np.ndarray]:
    sp = sp_mod.setpoint_vector(stroke_m=stroke, velocity_max_m_s=vmax,
                                acceleration_max_m_s2=amax, **kind_kw)
    table = sp_mod.EMPTY_TABLE
    ls = np.zeros(sp_mod.N_LIMIT_STATE)
    sp_mod.limit_start(sp, sp_mod.EMPTY_TABLE, ls, start_m, PERIOD_S)
    raw, out = np.empty(n), np.empty(n)
    for k in range(n):
        raw[k] = targets[k] if targets is not None else sp_mod.source_m(sp, table, k * PERIOD_S)
        out[k] = sp_mod.limit_setpoint(sp, ls, raw[k], PERIOD_S)
    return raw, out


def test_a_source_within_the_limits_passes_unchanged():
    config = load_config()
    from ehs_rt.control.trajectory import trajectory_vector
    tr = trajectory_vector(config.cases["sine"].trajectory)
    raw, out = _limited({"kind": sp_mod.SOURCE_FUNCTION, "trajectory": tr}, 4000)
    assert np.abs(out - raw).max() < 1e-12


def test_a_step_is_limited_in_velocity_and_acceleration_and_settles_on_its_target():
    targets = np.where(np.arange(2000) < 10, 0.0, 0.5)
    _raw, out = _limited({"kind": sp_mod.SOURCE_EXTERNAL}, 2000, targets=targets)
    v = np.diff(out) / PERIOD_S
    a = np.diff(v) / PERIOD_S
    assert np.abs(v).max() <= 1.2 + 1e-9 and np.abs(a).max() <= 5.0 + 1e-9
    assert v.max() > 1.1  # it does cruise at the limit
    assert out.max() <= 0.5 + 1e-3  # the braking curve: at most a millimetre past it
    assert out[-1] == pytest.approx(0.5, abs=1e-12)


def test_a_target_beyond_the_stroke_is_clipped_and_nan_keeps_the_last_target():
    targets = np.full(3000, 2.0)
    targets[1500:] = np.nan
    _raw, out = _limited({"kind": sp_mod.SOURCE_EXTERNAL}, 3000, targets=targets)
    assert out.max() <= 1.35
    assert out[-1] == pytest.approx(1.35, abs=1e-12)


# --- sources against the simulated plant ------------------------------------------------------

def test_hold_keeps_the_rods_where_they_were(request):
    outcome = _run(request, "runtime.setpoint.source=hold", duration_s=10.0)
    _t, ref, y1, y2 = _columns(outcome)
    assert outcome.final_state == "stopping" and not outcome.faults
    assert np.ptp(ref) == 0.0
    assert max(np.ptp(y1), np.ptp(y2)) < 1e-3


def test_hold_starts_wherever_the_rods_are(request):
    # Rods at 0.5 m: far from every case's start, which the sine would refuse
    # (activation_timeout); hold takes them where they are.
    overrides = ["plant.initial.position_m=0.5"]
    held = _run(request, *overrides, "runtime.setpoint.source=hold", duration_s=2.0)
    _t, ref, y1, _y2 = _columns(held)
    assert not held.faults and ref[0] == pytest.approx(0.5, abs=1e-5)
    assert np.abs(y1 - 0.5).max() < 1e-3
    refused = _run(request, *overrides, duration_s=2.0)
    assert refused.faults[0]["cause"] == "activation_timeout"


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_a_points_file_is_followed_linearly(request, tmp_path):
    f = _write(tmp_path / "sp.csv", "# a ramp out and back\ntime_s,position_m\n0,0\n"
                                    "2,0.2\n4,0.2\n6,0\n")
    outcome = _run(request, f"runtime.setpoint.source=file:{f}")
    t, ref, y1, y2 = _columns(outcome)
    assert outcome.cycles == round(6 / PERIOD_S) + 1  # the file's length, its last point too
    expected = np.interp(t, [0, 2, 4, 6], [0, 0.2, 0.2, 0])
    # 0.1 m/s within the limits; the corners are 0.1 m/s velocity steps, each rounded by
    # the acceleration limit (0.02 s at 5 m/s^2: 1 mm)
    assert np.abs(ref - expected).max() < 1.5e-3
    assert abs(ref[round(3 / PERIOD_S)] - 0.2) < 1e-9
    assert np.abs(y1 - ref).max() < 0.02 and np.abs(y2 - ref).max() < 0.02


def test_a_moves_file_becomes_a_trapezoid_profile_within_its_limits(request, tmp_path):
    f = _write(tmp_path / "moves.csv", "position_m,velocity_m_s,acceleration_m_s2\n0,,\n"
                                       "0.3,0.2,0.5\n-0.1,0.4,1.0\n")
    outcome = _run(request, f"runtime.setpoint.source=file:{f}")
    _t, ref, y1, _y2 = _columns(outcome)
    v = np.diff(ref) / PERIOD_S
    assert v.max() == pytest.approx(0.2, rel=1e-6) and v.min() == pytest.approx(-0.4, rel=1e-6)
    assert ref.max() == pytest.approx(0.3, abs=1e-9) and ref[-1] == pytest.approx(-0.1, abs=1e-9)
    assert np.abs(np.diff(v) / PERIOD_S).max() <= 1.0 + 1e-6
    # the rods follow, with the paper's PID's lag (37 mm at 1 m/s; here at most 0.4 m/s): 45 mm
    # with pid, 50 mm with pid_rise, whose force adjustment adds about a tenth to the common
    # mode's lag on such moves (docs/paper-notes.md section 3, the trapezoid)
    assert np.abs(y1 - ref).max() < 0.055


def test_a_moves_file_with_jerk_limits_becomes_an_s_curve_within_them(request, tmp_path):
    """The jerk column: each move's speed, acceleration and jerk (by differences of the
    run's set-point) within its row's limits, and each move ends where it was asked."""
    f = _write(tmp_path / "moves.csv",
               "position_m,velocity_m_s,acceleration_m_s2,jerk_m_s3\n0,,,\n"
               "0.3,0.2,0.5,2\n-0.1,0.4,1.0,10\n")
    outcome = _run(request, f"runtime.setpoint.source=file:{f}")
    _t, ref, y1, _y2 = _columns(outcome)
    v = np.diff(ref) / PERIOD_S
    a = np.diff(v) / PERIOD_S
    j = np.diff(a) / PERIOD_S
    turn = int(np.argmax(ref))  # the first move ends at its top
    assert ref[turn] == pytest.approx(0.3, abs=1e-9) and ref[-1] == pytest.approx(-0.1, abs=1e-9)
    assert v[:turn].max() <= 0.2 + 1e-9 and v.min() >= -0.4 - 1e-9
    assert np.abs(a[:turn]).max() <= 0.5 + 1e-6 and np.abs(a).max() <= 1.0 + 1e-6
    assert np.abs(j[:turn - 1]).max() <= 2.0 * (1 + 1e-6) and np.abs(j).max() <= 10 * (1 + 1e-6)
    # the trapezoid of the same moves steps its acceleration: a jerk of a / T
    trapezoid = sp_mod.moves_table(((0.0,), (0.3, 0.2, 0.5)), PERIOD_S)[:, 1]
    assert np.abs(np.diff(trapezoid, 3)).max() / PERIOD_S**3 > 50
    assert np.abs(y1 - ref).max() < 0.05


def test_a_file_faster_than_the_limits_is_limited(request, tmp_path):
    # 0.4 m in 0.1 s: 4 m/s asked, 1.2 m/s allowed
    f = _write(tmp_path / "fast.csv", "time_s,position_m\n0,0\n0.1,0.4\n3,0.4\n")
    config = load_config(overrides=[f"runtime.setpoint.source=file:{f}"])
    outcome = _run(request, f"runtime.setpoint.source=file:{f}")
    _t, ref, _y1, _y2 = _columns(outcome)
    _within_limits(ref, config)
    assert ref[-1] == pytest.approx(0.4, abs=1e-9)


@pytest.mark.parametrize(("text", "line", "words"), [
    ("time_s,position_m\n0,0\n1,0.5\n2,1.4\n", 4, "position_m 1.4 is outside the soft stroke"),
    ("# c\n\ntime_s,position_m\n0,0\n1,-2\n", 5, "outside the soft stroke [-1.35, 1.35]"),
    ("time_s,position_m\n0,0\n1,0.1\n1,0.2\n", 4, "time_s 1 is not after the previous"),
    ("time_s,position_m\n0.5,0\n", 2, "expected the first time_s 0"),
    ("time_s,position_m\n0,0\n1,x\n", 3, "expected finite numbers"),
    ("time_s,position_m\n0,0\n1\n", 3, "expected 2 values"),
    ("t,x\n0,0\n", 1, "expected the header time_s,position_m or"),
    ("position_m,velocity_m_s,acceleration_m_s2\n0,,\n0.2,0,1\n", 3, "a move needs"),
    ("position_m,velocity_m_s,acceleration_m_s2,jerk_m_s3\n0,,,\n0.2,0.1,1,0\n", 3,
     "a move needs velocity_m_s > 0, acceleration_m_s2 > 0, jerk_m_s3 > 0, got 0.1, 1, 0"),
])
def test_a_bad_file_is_refused_naming_its_line(tmp_path, text, line, words):
    f = _write(tmp_path / "bad.csv", text)
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[f"runtime.setpoint.source=file:{f}"])
    message = "\n".join(info.value.problems)
    assert f"{f}:{line}: " in message and words in message, message
    assert "runtime.yaml" in message  # and where the source was given


def test_run_refuses_a_bad_file_before_the_loop_with_exit_2(tmp_path):
    f = _write(tmp_path / "bad.csv", "time_s,position_m\n0,0\n1,1.5\n")
    proc = subprocess.run([*CLI, "run", "--backend", "virtual", "--lockstep", "--quiet",
                           "--setpoint", f"file:{f.name}"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert f"{f}:3: position_m 1.5 is outside the soft stroke" in proc.stderr
    assert '"to": "configured"' not in proc.stdout  # nothing opened


@pytest.mark.parametrize(("source", "words"), [
    ("triangle", "expected one of auto, hold, can, chirp, steps, case:NAME or file:PATH"),
    ("case:triangle", "unknown case 'triangle'"),
    ("file:/does/not/exist.csv", "/does/not/exist.csv: cannot read the set-point file"),
])
def test_a_bad_source_is_refused(source, words):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[f"runtime.setpoint.source={source}"])
    assert words in "\n".join(info.value.problems)


def test_chirp_excites_about_the_position_at_activation(request):
    config = load_config(overrides=["plant.initial.position_m=0.2",
                                    "runtime.setpoint.source=chirp",
                                    "runtime.setpoint.chirp.duration_s=8"])
    outcome = runtime.run(config, runtime.RunOptions(
        backend="virtual", channel="sp-chirp", lockstep=True, progress=False))
    t, ref, y1, _y2 = _columns(outcome)
    c = config.runtime.setpoint.chirp
    assert outcome.cycles == round(8 / PERIOD_S)
    base = ref[0]
    assert base == pytest.approx(0.2, abs=1e-5)
    phase = c.start_hz * t + 0.5 * (c.end_hz - c.start_hz) * t**2 / c.duration_s
    expected = base + c.amplitude_m * np.sin(2 * np.pi * phase)
    assert np.abs(ref - expected).max() < 1e-9  # within the limits: unchanged
    assert np.ptp(y1) > 1.5 * c.amplitude_m  # the rods did move with it
    _within_limits(ref, config)


def test_steps_hold_each_level_about_the_position_at_activation(request):
    config = load_config(overrides=["runtime.setpoint.source=steps"])
    outcome = runtime.run(config, runtime.RunOptions(
        backend="virtual", channel="sp-steps", lockstep=True, progress=False))
    _t, ref, y1, _y2 = _columns(outcome)
    st = config.runtime.setpoint.steps
    # at rest, each level, back at rest: a dwell each
    assert outcome.cycles == round((len(st.levels_m) + 2) * st.dwell_s / PERIOD_S)
    base = ref[0]
    for j, level in enumerate((0.0, *st.levels_m, 0.0)):
        # the end of each dwell: the limited step has arrived, and the rods near it (the
        # default gains' integral leaves ~3 mm after 2 s on the paper's plant)
        k = round((j + 1) * st.dwell_s / PERIOD_S) - 1
        assert ref[k] == pytest.approx(base + level, abs=1e-9)
        assert y1[k] == pytest.approx(base + level, abs=5e-3)
    _within_limits(ref, config)


def test_a_case_is_a_source_and_its_steps_are_limited(request):
    config = load_config()
    outcome = _run(request, "runtime.setpoint.source=case:square", duration_s=12.0)
    _t, ref, _y1, _y2 = _columns(outcome)
    _within_limits(ref, config)
    assert ref.max() == pytest.approx(0.1, abs=1e-3) and ref.min() == pytest.approx(-0.1, abs=1e-3)


# --- the default: nothing moves a rig unless asked ---------------------------------------------

def test_auto_is_the_sine_on_the_virtual_backend_and_hold_on_any_other():
    config = load_config()
    assert config.runtime.setpoint.source == "auto"
    virtual = runtime.RunOptions(backend="virtual")
    assert runtime.resolve_source(config, virtual) == "case:sine"
    for backend in ("socketcan", "udp_multicast", "pcan"):
        assert runtime.resolve_source(config, runtime.RunOptions(backend=backend)) == "hold"
        # a named case is motion asked for, on any backend
        named = runtime.RunOptions(backend=backend, case="square")
        assert runtime.resolve_source(config, named) == "case:square"
    held = load_config(overrides=["runtime.setpoint.source=hold"])
    assert runtime.resolve_source(held, virtual) == "hold"


def test_the_cli_takes_setpoint_or_case_not_both(tmp_path):
    proc = subprocess.run([*CLI, "run", "--backend", "virtual", "--lockstep", "--quiet",
                           "--case", "sine", "--setpoint", "hold"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 2
    assert "--case sine and --setpoint hold: give one" in proc.stderr


def test_the_cli_setpoint_runs_its_source(tmp_path):
    metrics = tmp_path / "m.json"
    proc = subprocess.run([*CLI, "run", "--backend", "virtual", "--lockstep", "--quiet",
                           "--setpoint", "hold", "--duration", "3", "--metrics-json",
                           str(metrics)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "set-point hold" in proc.stderr
    tracking = json.loads(metrics.read_text())["tracking_error_max_m"]
    assert max(tracking.values()) < 1e-4
    assert not math.isnan(max(tracking.values()))


# --- can: a PLC's set-point frame -------------------------------------------------------------

class Plc:
    """A PLC on the virtual backend's in-process bus: on each SYNC it sends PLC_SETPOINT with
    ``position_m(n)`` (n: SYNCs seen) and its counter; ``stop_after`` SYNCs it falls silent,
    ``stale_after`` its counter sticks."""

    def __init__(self, backend, position_m, stop_after: int | None = None,
                 stale_after: int | None = None):
        import can

        from ehs_rt.drivers.can_backend import INPROCESS, make_bus
        from ehs_rt.drivers.codec import SETPOINT_FRAME
        self.can = can
        self.bus = make_bus(INPROCESS, backend.channel)
        self.codec = backend.frame_map[SETPOINT_FRAME]
        self.sync_id = backend.frame_map["SYNC"].frame_id
        self.position_m, self.stop_after, self.stale_after = position_m, stop_after, stale_after
        self.syncs = 0
        self.sent: list[float] = []

    def poll(self) -> None:
        while (msg := self.bus.recv(0.0)) is not None:
            if msg.arbitration_id != self.sync_id:
                continue
            self.syncs += 1
            if self.stop_after is not None and self.syncs > self.stop_after:
                continue
            counter = self.syncs if self.stale_after is None else min(self.syncs,
                                                                      self.stale_after)
            values = [0.0] * len(self.codec.signals)
            values[self.codec.index["Position"]] = self.position_m(self.syncs)
            values[self.codec.index["Counter"]] = counter & 0xFF
            data = bytearray(self.codec.dlc)
            self.codec.encode(values, data)
            self.bus.send(self.can.Message(arbitration_id=self.codec.frame_id,
                                           is_extended_id=False, data=data))
            self.sent.append(values[self.codec.index["Position"]])


@pytest.fixture
def with_plc(monkeypatch):
    """Runs of the virtual backend with a Plc(**kw) beside the simulated plant, serviced
    right before it (both in the backend's peer call: deterministic in lockstep)."""
    from ehs_rt.drivers.virtual import VirtualBackend
    made: list[Plc] = []
    original = VirtualBackend.from_config.__func__

    def run(config, duration_s: float, **kw) -> tuple[runtime.RunResult, Plc]:
        def from_config(cls, *args, **kwargs):
            backend = original(cls, *args, **kwargs)
            plc = Plc(backend, **kw)
            plant = backend.peer
            backend.peer = lambda: (plc.poll(), plant())
            made.append(plc)
            return backend
        monkeypatch.setattr(VirtualBackend, "from_config", classmethod(from_config))
        outcome = runtime.run(config, runtime.RunOptions(
            backend="virtual", channel=f"plc-{len(made)}", lockstep=True, progress=False,
            duration_s=duration_s))
        return outcome, made[-1]
    return run


def _plc_ramp(n: int) -> float:
    return min(n * PERIOD_S * 0.05, 0.1)  # 0.05 m/s up to 0.1 m, then held


def test_a_plc_setpoint_is_followed_within_the_limits(with_plc):
    config = load_config(overrides=["runtime.setpoint.source=can"])
    outcome, plc = with_plc(config, 4.0, position_m=_plc_ramp)
    assert not outcome.faults, outcome.faults
    tel = outcome.result.telemetry
    received = tel[:, TEL["setpoint_m"]]
    assert np.isfinite(received).all()
    # each cycle's set-point is the PLC's answer to that cycle's SYNC (1 um frames)
    np.testing.assert_allclose(received, plc.sent[:len(received)], atol=5e-7)
    ref = tel[:, TEL["reference_m"]]
    assert np.abs(ref - received).max() < 1e-3  # 0.05 m/s: inside the limits
    assert ref[-1] == pytest.approx(0.1, abs=1e-6)
    assert tel[-1, TEL["position1_m"]] == pytest.approx(0.1, abs=5e-3)


def test_a_plc_setpoint_beyond_the_limits_is_limited(with_plc):
    config = load_config(overrides=["runtime.setpoint.source=can"])
    # a step to 2 m (the frame's range, beyond the soft stroke) at cycle 20: 1 s later the
    # set-point is on its way at the velocity limit, never faster
    outcome, _plc = with_plc(config, 1.0, position_m=lambda n: 2.0 if n > 20 else 0.0)
    assert not outcome.faults, outcome.faults
    ref = outcome.result.telemetry[:, TEL["reference_m"]]
    _within_limits(ref, config)
    v = np.diff(ref) / PERIOD_S
    assert v.max() == pytest.approx(config.runtime.setpoint.velocity_max_m_s, rel=1e-9)


@pytest.mark.parametrize(("kind", "status"), [("stop_after", "missing"),
                                              ("stale_after", "stale")])
def test_a_plc_setpoint_lost_is_held_then_a_latched_fault(with_plc, kind, status):
    config = load_config(overrides=["runtime.setpoint.source=can"])
    outcome, _plc = with_plc(config, 4.0, position_m=_plc_ramp, **{kind: 300})
    hold = config.runtime.setpoint.can_hold_cycles
    (fault,) = outcome.faults
    assert fault["cause"] == "setpoint_lost" and fault["code"] == 35
    assert fault["status"] == status
    # SYNC 300 is cycle 299's: the first cycle without a fresh set-point is 300 (silent, or
    # its counter repeated: stale), held for can_hold_cycles, then the fault
    first_missed = 300
    assert fault["cycle"] == first_missed + hold
    tel = outcome.result.telemetry
    held = tel[first_missed:fault["cycle"], TEL["reference_m"]]
    last = tel[first_missed - 1, TEL["setpoint_m"]]
    # the last set-point held: the limiter, at 0.05 m/s, stops within its acceleration limit
    # (v^2 / 2a = 0.25 mm past it), then rests on it
    assert np.abs(held - last).max() <= 0.05**2 / (2 * 5.0) + 1e-9
    assert held[-1] == pytest.approx(last, abs=1e-12)
    assert np.isnan(tel[first_missed:fault["cycle"], TEL["setpoint_m"]]).all()
    states = outcome.states[:, 0]
    assert np.all(states[fault["cycle"]:] == runtime.FAULT)  # latched
    safe = config.hardware.safe_command_v
    assert np.all(tel[fault["cycle"]:, TEL["command1_v"]] == safe)


def test_no_plc_at_all_holds_where_the_rods_are_then_faults(request):
    outcome = _run(request, "runtime.setpoint.source=can", duration_s=1.0)
    (fault,) = outcome.faults
    hold = load_config().runtime.setpoint.can_hold_cycles
    assert fault["cause"] == "setpoint_lost" and fault["cycle"] == hold
    ref = outcome.result.telemetry[:hold, TEL["reference_m"]]
    assert np.abs(ref).max() < 1e-5  # held at the rods' position, 0


def test_can_needs_the_frame_in_the_frame_map(tmp_path):
    import shutil

    from ehs_rt.runtime.preflight import preflight_problems
    shutil.copytree(Path(__file__).resolve().parents[1] / "config", tmp_path / "cfg")
    dbc = tmp_path / "cfg" / "ehs.dbc"
    text = dbc.read_text()
    start = text.index("BO_ 388 PLC_SETPOINT")
    end = text.index("BO_ 513")
    dbc.write_text(text[:start] + text[end:])
    config = load_config(tmp_path / "cfg", overrides=["runtime.setpoint.source=can"])
    problems = preflight_problems(config, "virtual")
    assert any("setpoint.source: can needs the message PLC_SETPOINT" in p for p in problems)
    assert not preflight_problems(load_config(tmp_path / "cfg"), "virtual")
