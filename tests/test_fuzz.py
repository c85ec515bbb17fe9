"""Property / fuzz tests (hypothesis) of frame decoding and config loading.

The goal: no input crashes the runtime, and every bad input gives a clear error.

- ``drivers/codec.py``: encode -> decode round trips within half an LSB, out-of-range values
  saturate and are flagged (never wrap), random bytes decode to finite values within the
  DBC range or are flagged, random signal layouts (both byte orders) decode as cantools
  decodes them, and a mutated / garbled DBC either loads or raises FrameMapError naming the
  file.
- ``drivers/can_backend.py``: arbitrary frames (any ID, 11/29-bit, any DLC, data of any
  length, remote and error frames) never raise, every frame is counted exactly once, no
  signal is valid unless a frame that passes every check carried it, invalid signals are NaN.
- ``ehs_rt/config/loader.py`` and ``ehs-rt check-config``: a config directory with values
  replaced by arbitrary YAML data, keys deleted or added, files garbled, emptied, removed or
  not UTF-8 either loads or gives ConfigError lines ``FILE: key.path: ...`` naming the
  changed file; the command exits 0 or 2.

Bugs these properties found are pinned as strict xfail tests with their minimal example
(``reason="BUG: ..."``); the properties leave out exactly those inputs (each place says so,
grep "BUG pinned") so they keep guarding everything else. Set EHS_FUZZ_SCALE=10 for a soak
with ten times the examples.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
import itertools
import math
import os
import re
import shutil
import tempfile
from decimal import Decimal
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from ehs_rt import hal, signals
from ehs_rt.apps.cli import main
from ehs_rt.config import DEFAULT_CONFIG_DIR, Config, ConfigError, check_directory, load_config
from ehs_rt.config.loader import read_yaml
from ehs_rt.drivers import frame_kernel as fk
from ehs_rt.drivers.can_backend import CanBackend
from ehs_rt.drivers.codec import (
    DEFAULT_DBC,
    HEARTBEATS,
    REQUIRED,
    SENSOR_FRAMES,
    SENSOR_SLOTS,
    VALVE_FRAMES,
    FrameCodec,
    FrameMap,
    FrameMapError,
)
from ehs_rt.drivers.inprocess import InProcessBus

try:  # the fault-injection specs of hardware.yaml (sim_node.inject), where present
    from ehs_rt.config import inject as _inject
except ImportError:  # pragma: no cover
    _inject = None

SCALE = max(1, int(os.environ.get("EHS_FUZZ_SCALE", "1")))
NAN = float("nan")
PERIOD_S = 0.005


def fuzz(examples: int) -> settings:
    """Modest example counts, no deadline (a noisy shared machine), no health check on the
    slow-to-generate strategies."""
    return settings(max_examples=examples * SCALE, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                           HealthCheck.data_too_large])


MAP = FrameMap(DEFAULT_DBC)
CODECS = sorted(MAP.by_name.values(), key=lambda c: c.frame_id)
SENSOR_IDS = {MAP[n].frame_id: n for n in SENSOR_FRAMES}
OTHER_IDS = frozenset(MAP.by_id) - set(SENSOR_IDS)  # SYNC, valves, heartbeats
OWN_TX_IDS = frozenset([MAP["SYNC"].frame_id, *(MAP[n].frame_id for n in VALVE_FRAMES)])
HEARTBEAT_IDS = {MAP[n].frame_id: n for n in HEARTBEATS}


def _tol(s) -> float:
    """Float slack at the ends of a signal's range (its bounds are products of floats)."""
    return 1e-9 * max(1.0, abs(s.minimum), abs(s.maximum))


def _within(s, value: float) -> bool:
    return s.minimum - _tol(s) <= value <= s.maximum + _tol(s)


def _lsb(s) -> float:
    return abs(s.scale)


# ============================================================================================
# 1. The frame codec on the default DBC
# ============================================================================================

@st.composite
def _codec_and_values(draw):
    codec = draw(st.sampled_from(CODECS))
    values = [draw(st.floats(s.minimum, s.maximum)) for s in codec.signals]
    return codec, values


@fuzz(150)
@given(_codec_and_values())
def test_encode_then_decode_gives_the_quantized_value_within_half_an_lsb(case):
    codec, values = case
    frame = bytearray(codec.dlc)
    assert codec.encode(values, frame) == 0  # in range: nothing saturated
    assert len(frame) == codec.dlc
    out = [NAN] * len(codec.signals)
    assert codec.decode(frame, out) == 0
    for i, s in enumerate(codec.signals):
        assert abs(out[i] - values[i]) <= _lsb(s) / 2 * (1 + 1e-9), s.name
        assert out[i] == codec.quantize(i, values[i])
        assert _within(s, out[i])


@st.composite
def _one_value_beyond_the_range(draw):
    codec, values = draw(_codec_and_values())
    i = draw(st.integers(0, len(codec.signals) - 1))
    s = codec.signals[i]
    values[i] = draw(st.one_of(
        st.floats(min_value=s.maximum + _lsb(s)),  # up to +inf
        st.floats(max_value=s.minimum - _lsb(s)),  # down to -inf
        st.just(NAN)))
    return codec, values, i


@fuzz(150)
@given(_one_value_beyond_the_range())
def test_a_value_beyond_the_range_saturates_and_is_flagged_never_wraps(case):
    codec, values, i = case
    s = codec.signals[i]
    frame = bytearray(codec.dlc)
    assert codec.encode(values, frame) == 1 << i  # that signal, and only it, flagged
    out = [NAN] * len(codec.signals)
    assert codec.decode(frame, out) == 0  # the saturated value is in range
    x = values[i]
    if math.isnan(x):
        assert _within(s, out[i])
        assert abs(out[i]) <= max(abs(s.minimum), abs(s.maximum))
    elif x > s.maximum:
        assert out[i] == s.raw_max * s.scale + s.offset
        assert out[i] == pytest.approx(s.maximum, abs=_lsb(s) / 2)
    else:
        assert out[i] == s.raw_min * s.scale + s.offset
        assert out[i] == pytest.approx(s.minimum, abs=_lsb(s) / 2)
    for j, other in enumerate(codec.signals):
        if j != i:
            assert abs(out[j] - values[j]) <= _lsb(other) / 2 * (1 + 1e-9)


@fuzz(150)
@given(st.sampled_from(CODECS), st.data())
def test_any_float_encodes_without_raising_and_decodes_within_the_range(codec, data):
    values = [data.draw(st.floats(allow_nan=True, allow_infinity=True)) for _ in codec.signals]
    frame = bytearray(codec.dlc)
    flags = codec.encode(values, frame)
    out = [NAN] * len(codec.signals)
    assert codec.decode(frame, out) == 0
    for i, s in enumerate(codec.signals):
        x = values[i]
        assert math.isfinite(out[i]) and _within(s, out[i])  # never wraps
        if s.minimum <= x <= s.maximum:
            assert not flags >> i & 1
            assert abs(out[i] - x) <= _lsb(s) / 2 * (1 + 1e-9)
        elif not math.isfinite(x) or not (s.minimum - _lsb(s) <= x <= s.maximum + _lsb(s)):
            assert flags >> i & 1


@fuzz(150)
@given(st.sampled_from(CODECS), st.data())
def test_random_bytes_decode_to_finite_values_in_range_or_flagged(codec, data):
    frame = data.draw(st.binary(min_size=codec.dlc, max_size=codec.dlc))
    out = [NAN] * len(codec.signals)
    flags = codec.decode(frame, out)
    assert 0 <= flags < 1 << len(codec.signals)
    for i, s in enumerate(codec.signals):
        assert math.isfinite(out[i])
        assert bool(flags >> i & 1) == (not _within(s, out[i])), (s.name, out[i])


@fuzz(60)
@given(st.sampled_from(CODECS), st.binary(max_size=16))
def test_decoding_bytes_of_any_length_never_raises(codec, frame):
    out = [NAN] * len(codec.signals)
    codec.decode(frame, out)
    assert all(math.isfinite(v) for v in out)


# --- random signal layouts, checked against cantools' own decoder ----------------------------

SCALES = ("1", "2", "0.5", "0.25", "0.1", "0.01", "0.001", "0.03125", "10", "1000", "-0.1",
          "-2")
OFFSETS = ("0", "1", "-40", "0.5", "-273.15", "100", "-1.25")
MAX_RAW = 1 << 20  # raw values and offset/scale stay small: the BUG pinned in
# test_the_dbc_range_ends_are_in_range (beyond, the codec's range can lose an LSB)


def _dbc_number(x: Decimal) -> str:
    text = format(x.normalize(), "f")
    return text if text not in ("-0", "") else "0"


@st.composite
def _layouts(draw):
    """A one-message DBC: 1 to 3 signals, one byte order, placed without overlap, each with a
    physical range on its LSB grid written as a DBC editor writes it (exact decimals)."""
    dlc = draw(st.integers(1, 8))
    big = draw(st.booleans())
    nbits = 8 * dlc
    pos = 0
    signals = []
    for j in range(draw(st.integers(1, 3))):
        if pos >= nbits:
            break
        pos += draw(st.integers(0, min(3, nbits - pos - 1)))
        length = draw(st.integers(1, min(21, nbits - pos)))
        signed = length > 1 and draw(st.booleans())
        scale = Decimal(draw(st.sampled_from(SCALES)))
        offset = Decimal(draw(st.sampled_from(OFFSETS)))
        if signed:
            tmin, tmax = -(1 << length - 1), (1 << length - 1) - 1
        else:
            tmin, tmax = 0, (1 << length) - 1
        tmin, tmax = max(tmin, -MAX_RAW), min(tmax, MAX_RAW)
        ra = draw(st.integers(tmin, tmax))
        rb = draw(st.integers(ra, tmax))
        ends = sorted((ra * scale + offset, rb * scale + offset))
        if ends[0] == ends[1] == 0:  # [0|0] means "no range" in a DBC
            continue
        if big:  # DBC start = the MSB in sawtooth numbering
            msb = pos + length - 1
            start = (dlc - 1 - msb // 8) * 8 + msb % 8
        else:
            start = pos
        signals.append(dict(name=f"S{j}", start=start, length=length, signed=signed,
                            scale=scale, offset=offset, raw=(ra, rb), ends=ends))
        pos += length
    assume(signals)
    lines = ['VERSION ""', "NS_ :", "BS_:", "BU_: N", f"BO_ 100 M: {dlc} N"]
    for s in signals:
        lines.append(
            f" SG_ {s['name']} : {s['start']}|{s['length']}@{0 if big else 1}"
            f"{'-' if s['signed'] else '+'} ({_dbc_number(s['scale'])},{_dbc_number(s['offset'])})"
            f" [{_dbc_number(s['ends'][0])}|{_dbc_number(s['ends'][1])}] \"\" N")
    return dlc, signals, "\n".join(lines) + "\n"


def _codec_of(text: str) -> tuple[cantools.database.can.Message, FrameCodec]:
    message = cantools.database.load_string(text, database_format="dbc", strict=True).messages[0]
    return message, FrameCodec(message)


@fuzz(120)
@given(_layouts(), st.data())
def test_random_layouts_decode_as_cantools_does_and_flag_exactly_the_raw_range(layout, data):
    dlc, signals, text = layout
    message, codec = _codec_of(text)
    frame = data.draw(st.binary(min_size=dlc, max_size=dlc))
    raw = message.decode(frame, decode_choices=False, scaling=False)
    phys = message.decode(frame, decode_choices=False, scaling=True)
    out = [NAN] * len(codec.signals)
    flags = codec.decode(frame, out)
    for s in signals:
        i = codec.index[s["name"]]
        assert out[i] == pytest.approx(float(phys[s["name"]]), rel=1e-12, abs=1e-12)
        ra, rb = s["raw"]
        assert bool(flags >> i & 1) == (not ra <= raw[s["name"]] <= rb), (s, raw)


@fuzz(120)
@given(_layouts(), st.data())
def test_random_layouts_round_trip_in_range_values_and_cantools_reads_our_frames(layout, data):
    dlc, signals, text = layout
    message, codec = _codec_of(text)
    values = [NAN] * len(codec.signals)
    for s in signals:
        lo, hi = (float(e) for e in s["ends"])
        values[codec.index[s["name"]]] = data.draw(st.floats(lo, hi), label=s["name"])
    frame = bytearray(dlc)
    assert codec.encode(values, frame) == 0
    out = [NAN] * len(codec.signals)
    assert codec.decode(frame, out) == 0
    theirs = message.decode(bytes(frame), decode_choices=False, scaling=True)
    for s in signals:
        i = codec.index[s["name"]]
        assert abs(out[i] - values[i]) <= float(abs(s["scale"])) / 2 * (1 + 1e-9)
        assert out[i] == pytest.approx(float(theirs[s["name"]]), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("signal", [
    # hypothesis' minimal example: (-39.999999 + 40) / 1e-6 = 0.99999999975 floors to 0
    "0|1@1+ (0.000001,-40) [-40|-39.999999]",
    "0|8@1- (0.000001,1000) [1000|1000.000001]",
    "0|32@1- (0.01,0) [-21474836.47|21474836.47]",  # the full signed 32-bit range but one
    "0|28@1- (0.0001,0) [-13421.7688|13421.7688]",
])
def test_the_dbc_range_ends_are_in_range(signal):
    dbc = f'VERSION ""\nNS_ :\nBS_:\nBU_: N\nBO_ 100 M: 4 N\n SG_ S : {signal} "" N\n'
    _, codec = _codec_of(dbc)
    s = codec.signals[0]
    low, high = (float(v) for v in signal.split("[")[1].rstrip("]").split("|"))
    frame = bytearray(4)
    for end in (low, high):
        assert codec.encode([end], frame) == 0, f"{end} flagged as saturated"
        out = [NAN]
        assert codec.decode(frame, out) == 0
        assert out[0] == pytest.approx(end, abs=s.scale / 2)


def _kernel_decode(codec: FrameCodec, frame: bytes) -> tuple[list[float], int]:
    batch = np.zeros(fk.FRAME_BYTES, dtype=np.uint8)
    batch[8:8 + len(frame)] = np.frombuffer(frame, dtype=np.uint8)
    out = np.full(len(codec.signals), NAN)
    flags = fk.decode(fk.frame_table([codec]), 0, batch, out)
    return out.tolist(), flags


def _kernel_encode(codec: FrameCodec, values: list[float]) -> tuple[bytes, int]:
    out = np.zeros(codec.dlc, dtype=np.uint8)
    flags = fk.encode(fk.frame_table([codec]), 0, np.array(values, dtype=float), out)
    return out.tobytes(), flags


_ANY_FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                       st.floats(-1e6, 1e6), st.integers(-(1 << 40), 1 << 40).map(float))


@fuzz(150)
@given(_layouts(), st.data())
def test_the_frame_kernel_decodes_as_the_codec_bit_for_bit(layout, data):
    """drivers/frame_kernel.py (the cycle's hot path) against FrameCodec (the reference)."""
    dlc, _, text = layout
    _, codec = _codec_of(text)
    frame = data.draw(st.binary(min_size=dlc, max_size=dlc))
    ours = [NAN] * len(codec.signals)
    flags = codec.decode(frame, ours)
    assert _kernel_decode(codec, frame) == (ours, flags)


@fuzz(150)
@given(_layouts(), st.data())
def test_the_frame_kernel_encodes_as_the_codec_bit_for_bit(layout, data):
    dlc, _, text = layout
    _, codec = _codec_of(text)
    values = [data.draw(_ANY_FLOAT) for _ in codec.signals]
    frame = bytearray(dlc)
    flags = codec.encode(values, frame)
    assert _kernel_encode(codec, values) == (bytes(frame), flags)


@fuzz(100)
@given(st.sampled_from(CODECS), st.data())
def test_the_frame_kernel_matches_the_codec_on_the_default_dbc(codec, data):
    values = [data.draw(_ANY_FLOAT) for _ in codec.signals]
    frame = bytearray(codec.dlc)
    flags = codec.encode(values, frame)
    assert _kernel_encode(codec, values) == (bytes(frame), flags)
    raw = data.draw(st.binary(min_size=codec.dlc, max_size=codec.dlc))
    ours = [NAN] * len(codec.signals)
    assert _kernel_decode(codec, raw) == (ours, codec.decode(raw, ours))


# ============================================================================================
# 2. The DBC parser: mutated and garbled frame maps
# ============================================================================================

DBC_TEXT = DEFAULT_DBC.read_text()
DBC_LINES = DBC_TEXT.splitlines(keepends=True)
NUMBER = re.compile(r"-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")
IDENT = re.compile(r"\b[A-Z][A-Za-z0-9_]*\b")
NAMES = sorted({m for line in DBC_LINES for m in IDENT.findall(line)} | {"Foo", "SYNC2"})
NUMBERS = sorted({m for line in DBC_LINES for m in NUMBER.findall(line)})
SG_LINE = re.compile(r"SG_\s+\w+\s*:\s*(\d+)\|(\d+)@([01])([+-])\s*\(([^,()]+),([^()]+)\)\s*"
                     r"\[([^|\]]+)\|([^\]]+)\]")

_numbers = st.one_of(
    st.sampled_from(NUMBERS),  # another ID, length, scale, ... of the same file
    st.integers(-3, 70).map(str),
    st.integers(-(2**33), 2**33).map(str),
    st.floats(-1e6, 1e6, allow_nan=False).map(repr),
    st.sampled_from(["0", "-0", "0.0", "1E-006", "1e-320", "1E300", "1E999", "-1E999",
                     "2147484033", "536870911", "4294967295", "3.5", "-1"]))

_dbc_ops = st.one_of(
    st.tuples(st.just("delete"), st.integers(0, len(DBC_LINES) - 1)),
    st.tuples(st.just("duplicate"), st.integers(0, len(DBC_LINES) - 1)),
    st.tuples(st.just("swap"), st.integers(0, len(DBC_LINES) - 1),
              st.integers(0, len(DBC_LINES) - 1)),
    st.tuples(st.just("number"), st.integers(0, len(DBC_LINES) - 1), st.integers(0, 9),
              _numbers),
    st.tuples(st.just("name"), st.integers(0, len(DBC_LINES) - 1), st.integers(0, 5),
              st.sampled_from(NAMES)),
    st.tuples(st.just("flag"), st.integers(0, len(DBC_LINES) - 1),
              st.sampled_from(["@1+", "@1-", "@0+", "@0-", "@2+", "@1"])),
    st.tuples(st.just("insert"), st.integers(0, len(DBC_LINES)), st.text(max_size=30)),
    st.tuples(st.just("truncate"), st.integers(0, len(DBC_TEXT))),
)


def _mutate_dbc(ops: list[tuple]) -> bytes:
    lines = list(DBC_LINES)
    raw_tail = None
    for op in ops:
        kind, *args = op
        if not lines and kind not in ("insert", "truncate"):
            continue
        if kind in ("delete", "duplicate", "swap", "number", "name", "flag"):
            args[0] %= len(lines)
        if kind == "delete":
            del lines[args[0]]
        elif kind == "duplicate":
            lines.insert(args[0], lines[args[0]])
        elif kind == "swap":
            j = args[1] % len(lines)
            lines[args[0]], lines[j] = lines[j], lines[args[0]]
        elif kind in ("number", "name"):
            i, k, new = args
            pattern = NUMBER if kind == "number" else IDENT
            found = list(pattern.finditer(lines[i]))
            if found:
                m = found[k % len(found)]
                lines[i] = lines[i][:m.start()] + new + lines[i][m.end():]
        elif kind == "flag":
            lines[args[0]] = re.sub(r"@[01][+-]", args[1], lines[args[0]], count=1)
        elif kind == "insert":
            lines.insert(min(args[0], len(lines)), args[1] + "\n")
        elif kind == "truncate":
            raw_tail = args[0]
    text = "".join(lines)
    if raw_tail is not None:
        text = text[:raw_tail]
    return text.encode("cp1252", errors="replace")


def _known_bug_nonfinite_scaling(text: str) -> bool:
    """A signal with scale 0, or whose scaling or range is not finite in floats: the BUG pinned
    in test_a_dbc_with_degenerate_scaling_is_a_frame_map_error (ZeroDivisionError,
    OverflowError, NaN values)."""
    for m in SG_LINE.finditer(text):
        try:
            length = int(m[2])
            scale, offset, low, high = (float(v) for v in m.group(5, 6, 7, 8))
        except ValueError:
            continue  # cantools refuses that syntax
        if scale == 0:
            return True
        if low == high == 0 and 0 < length <= 64:  # no range: the type's
            n = length - (m[4] == "-")
            low, high = -(2**n) * scale + offset, 2**n * scale + offset
        if not all(math.isfinite(v) for v in (scale, offset, low, high, (low - offset) / scale,
                                               (high - offset) / scale)):
            return True
    return False


def _check_loaded_map(fm: FrameMap, data) -> None:
    for name, sigs in REQUIRED.items():
        assert name in fm.by_name
        assert all(sig in fm[name].index for sig in sigs)
    for codec in fm.by_name.values():
        frame = data.draw(st.binary(min_size=codec.dlc, max_size=codec.dlc))
        out = [NAN] * len(codec.signals)
        flags = codec.decode(frame, out)
        for i, s in enumerate(codec.signals):
            assert math.isfinite(out[i]), (codec, s)
            assert flags >> i & 1 or _within(s, out[i]), (codec, s, out[i])


@fuzz(150)
@given(st.lists(_dbc_ops, min_size=1, max_size=3), st.data())
def test_a_mutated_dbc_loads_or_raises_frame_map_error_naming_the_file(config, ops, data):
    dbc = _mutate_dbc(ops)
    assume(not _known_bug_nonfinite_scaling(dbc.decode("cp1252", errors="replace")))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mutated.dbc"
        path.write_bytes(dbc)
        try:
            fm = FrameMap(path)
        except FrameMapError as exc:
            message = str(exc)
            assert message.startswith(f"{path}: ")
            assert message[len(f"{path}: "):].strip()
            return
    _check_loaded_map(fm, data)
    # A map that loads serves the backend.
    bus = InProcessBus(channel="fuzz-unused")
    CanBackend(config.hardware, fm, PERIOD_S, bus=bus)
    bus.shutdown()


@pytest.mark.parametrize(("what", "old", "new"), [
    ("missing", "BO_ 387 LOADCELL_FORCE", "BO_ 387 LOADCELL_FORCES"),
    ("has no signal PressureRod",
     ' SG_ PressureRod : 16|16@1+ (1000,0) [0|40000000] "Pa" CONTROLLER\n', ""),
    ("share the number", "BO_ 386 AXIS2_POSITION", "BO_ 385 AXIS2_POSITION"),
    ("GenMsgCycleTime", 'BA_ "GenMsgCycleTime" BO_ 1794 100;\n', ""),
    ("does not fit", "BO_ 513 AXIS1_VALVE: 3", "BO_ 513 AXIS1_VALVE: 2"),
    ("not a valid DBC", "BO_ 128 SYNC: 1", "BO_ 128 SYNC 1"),
    # Found by the mutation property: cantools took minutes and tens of GB on these.
    ("AXIS1_POSITION has DLC 8589934592", "BO_ 385 AXIS1_POSITION: 4",
     "BO_ 385 AXIS1_POSITION: 8589934592"),
    ("signal Position at bit 0, 8589934592 bits long", "Position : 0|24@1-",
     "Position : 0|8589934592@1-"),
    ("signal Position at bit 2147484033", "Position : 0|24@1-", "Position : 2147484033|24@1-"),
    # The attribute's type unknown: cantools gives its values as strings.
    ("GenMsgCycleTime", 'BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;',
     'BA_DEF_ BO_ "GenMsgCycleTime" AXIS1 0 65535;'),
    ("GenMsgCycleTime", 'BA_ "GenMsgCycleTime" BO_ 1793 100;',
     'BA_ "GenMsgCycleTime" BO_ 1793 1E999;'),
])
def test_a_broken_dbc_names_the_problem(tmp_path, what, old, new):
    assert old in DBC_TEXT
    path = tmp_path / "broken.dbc"
    path.write_text(DBC_TEXT.replace(old, new, 1))
    with pytest.raises(FrameMapError) as info:
        FrameMap(path)
    assert str(info.value).startswith(f"{path}: ")
    assert what in str(info.value)


@pytest.mark.parametrize("scaling", [
    "(0,0) [-2|2]",  # ZeroDivisionError at codec.py:70
    "(1E-006,0) [-1E999|2]",  # OverflowError (math.ceil of -inf) at codec.py:71
    "(1E-006,0) [-1E303|2]",  # a finite minimum whose raw value overflows: the same
    "(1E999,0) [-2|2]",  # loads; decodes raw 0 as NaN unflagged (0 * inf)
])
def test_a_dbc_with_degenerate_scaling_is_a_frame_map_error(tmp_path, scaling):
    path = tmp_path / "degenerate.dbc"
    path.write_text(DBC_TEXT.replace("(1E-006,0) [-2|2]", scaling, 1))
    try:
        fm = FrameMap(path)
    except FrameMapError as exc:
        assert "Position" in str(exc)
        return
    out = [NAN, NAN]
    flags = fm["AXIS1_POSITION"].decode(bytes(4), out)
    assert flags & 1 or math.isfinite(out[0])


# ============================================================================================
# 3. The backend's receive path
# ============================================================================================

_channels = itertools.count()
CAUSE = re.compile(r"[a-z][a-z_]*")


class Devices:
    """Plays the bus's other nodes: on each SYNC it sends the next batch of frames. A sensor
    samples on SYNC, so its counter is the number of SYNCs seen plus a constant of its own."""

    def __init__(self, bus: can.BusABC, offsets: dict[str, int] | None = None):
        self.bus = bus
        self.batches: list[list] = []
        self.sent: list[list[can.Message]] = []
        self.offsets = offsets or dict.fromkeys(SENSOR_FRAMES, 0)
        self.syncs = 0

    def counter(self, name: str) -> int:
        return (self.syncs - 1 + self.offsets[name]) & 0xFF

    def frame(self, spec) -> can.Message:
        kind, *args = spec
        if kind == "msg":
            return args[0]
        name, payload = args
        codec = MAP[name]
        if kind == "good":  # physical values, encoded, with this SYNC's counter
            values = [*payload]
            values.insert(codec.signal("Counter"), self.counter(name))
            data = bytearray(codec.dlc)
            codec.encode(values, data)
        else:  # random bytes with this SYNC's counter in its place (Counter: the last byte)
            data = bytearray(payload)
            data[-1] = self.counter(name)
        return can.Message(arbitration_id=codec.frame_id, is_extended_id=False, data=data)

    def __call__(self) -> None:
        while (msg := self.bus.recv(0)) is not None:  # our SYNCs and valve frames
            if msg.arbitration_id == MAP["SYNC"].frame_id and not msg.is_extended_id:
                self.syncs += 1
        if self.batches:
            frames = [self.frame(spec) for spec in self.batches.pop(0)]
            for msg in frames:
                self.bus.send(msg)
            self.sent.append(frames)


def _heartbeats_seen(backend: CanBackend) -> set[str]:
    """The heartbeats the backend recorded (either API: names -> time, or cycle per node)."""
    if hasattr(backend, "heartbeat_rx_s"):
        return set(backend.heartbeat_rx_s)
    return {name for name, cycle in zip(backend.heartbeat_names, backend.heartbeat_cycle,
                                        strict=True) if cycle >= 0}


def _message(arbitration_id: int, extended: bool, data: bytes, dlc: int | None,
             remote: bool = False) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=extended, data=data,
                       dlc=dlc, is_remote_frame=remote, check=False)


_dlc = st.one_of(st.none(), st.integers(0, 15))
_ids_11 = st.one_of(st.sampled_from(sorted(MAP.by_id)), st.integers(0, 0x7FF))
# Left out, the BUG pinned in test_a_frame_that_is_not_a_heartbeat_or_sync_is_not_taken_
# for_one: a 29-bit frame with the number of an 11-bit non-sensor message.
_ids_29 = st.one_of(st.sampled_from(sorted(SENSOR_IDS)),
                    st.integers(0, 0x1FFFFFFF)).filter(lambda i: i not in OTHER_IDS)
_any_frame = st.one_of(
    st.builds(_message, _ids_11, st.just(False), st.binary(max_size=12), _dlc),
    st.builds(_message, _ids_29, st.just(True), st.binary(max_size=12), _dlc),
    st.builds(_message, _ids_11, st.just(False), st.binary(max_size=8), _dlc,
              remote=st.just(True)),
    st.builds(_message, _ids_29, st.just(True), st.binary(max_size=8), _dlc,
              remote=st.just(True)),
    st.builds(lambda i, data: can.Message(arbitration_id=i, is_error_frame=True, data=data,
                                          check=False),
              st.integers(0, 0x1FFFFFFF), st.binary(max_size=8)),
).map(lambda m: ("msg", m))


@st.composite
def _good(draw):
    name = draw(st.sampled_from(SENSOR_FRAMES))
    codec = MAP[name]
    c = codec.signal("Counter")
    return ("good", name, tuple(draw(st.floats(s.minimum, s.maximum))
                                for i, s in enumerate(codec.signals) if i != c))


@st.composite
def _sensor_bytes(draw):
    name = draw(st.sampled_from(SENSOR_FRAMES))
    return ("bytes", name, draw(st.binary(min_size=MAP[name].dlc, max_size=MAP[name].dlc)))


_batch = st.lists(st.one_of(_good(), _good(), _sensor_bytes(), _any_frame), max_size=10)


def _passes_every_stateless_check(msg: can.Message, codec: FrameCodec) -> bool:
    if msg.is_error_frame or msg.is_remote_frame:
        return False
    if msg.arbitration_id != codec.frame_id or msg.is_extended_id != codec.is_extended:
        return False
    if msg.dlc != codec.dlc or len(msg.data) != codec.dlc:
        return False
    return codec.decode(msg.data, [NAN] * len(codec.signals)) == 0


def _check_measurements(m: hal.Measurements, sent: list[can.Message],
                        aside_without_frame: list[int] | None = None) -> int:
    """Every valid signal came from a frame of this cycle that passes every check; every
    invalid one is NaN. Returns how many sensors had a frame taken, or set aside with its
    second source's (duplicate_source: received, not missing, not used). A sensor set aside
    although none of its frames came this cycle (its second source's frame came late, was
    drained at this cycle's start and counted rejected there) is also counted in
    ``aside_without_frame``, if given."""
    taken = 0
    mapped = set()
    for name in SENSOR_FRAMES:
        codec = MAP[name]
        slots = [(codec.index[sig], slot) for sig, slot in SENSOR_SLOTS[name]
                 if sig in codec.index]
        mapped.update(slot for _, slot in slots)
        assert len({bool(m.valid[slot]) for _, slot in slots}) == 1  # a frame's signals
        if m.status[slots[0][1]] == signals.DUPLICATE_SOURCE:
            taken += 1
            if aside_without_frame is not None and not any(
                    msg.arbitration_id == codec.frame_id and not msg.is_error_frame
                    for msg in sent):
                aside_without_frame.append(1)
            continue
        if not m.valid[slots[0][1]]:
            continue
        taken += 1
        counter = codec.signal("Counter")
        sources = []
        for msg in sent:
            if _passes_every_stateless_check(msg, codec):
                out = [NAN] * len(codec.signals)
                codec.decode(msg.data, out)
                sources.append(out)
        assert any(all(out[i] == m.values[slot] for i, slot in slots)
                   and int(out[counter]) == m.counter[slots[0][1]] for out in sources), name
    for slot in range(signals.N_SIGNALS):
        if m.valid[slot]:
            assert math.isfinite(m.values[slot])
            assert m.sync_time_s <= m.rx_time_s[slot]
            assert 0 <= m.counter[slot] <= 255
        else:
            assert math.isnan(m.values[slot]) and math.isnan(m.rx_time_s[slot])
            assert m.counter[slot] == -1
    assert not any(m.valid[slot] for slot in range(signals.N_SIGNALS) if slot not in mapped)
    assert m.control_valid() == bool(m.valid[:signals.N_CONTROL].all())
    status = getattr(m, "status", None)  # why a signal is invalid, where the backend says
    if status is not None:
        for slot in range(signals.N_SIGNALS):
            if status[slot] == signals.OK or not m.valid[slot]:
                assert (status[slot] == signals.OK) == bool(m.valid[slot])
            else:  # BUG pinned in test_a_bad_frame_after_the_taken_one_leaves_the_status_ok
                assert status[slot] == signals.WRONG_DLC
    return taken


def _bus_pair(kind: str) -> tuple[can.BusABC, can.BusABC]:
    channel = f"fuzz-{next(_channels)}"
    if kind == "inprocess":
        return InProcessBus(channel=channel), InProcessBus(channel=channel)
    return (can.Bus(interface="virtual", channel=channel, receive_own_messages=False),
            can.Bus(interface="virtual", channel=channel, receive_own_messages=False))


_offsets = st.fixed_dictionaries({name: st.integers(0, 255) for name in SENSOR_FRAMES})


_ALL_FIVE_THEN_A_SECOND_AXIS1 = [[("good", "AXIS1_POSITION", (0.0,)),
                                  ("good", "AXIS2_POSITION", (0.0,)),
                                  ("good", "AXIS1_PRESSURE", (0.0, 0.0)),
                                  ("good", "LOADCELL_FORCE", (0.0,)),
                                  ("good", "AXIS2_PRESSURE", (0.0, 0.0)),
                                  ("good", "AXIS1_POSITION", (0.0,))]]


@fuzz(100)
@given(kind=st.sampled_from(["inprocess", "virtual"]),
       batches=st.lists(_batch, min_size=1, max_size=4), offsets=_offsets)
# Found by this test: the read ends once all five have reported, so the second AXIS1_POSITION
# (same counter: another sender) is drained at the next cycle's start.
@example(kind="inprocess", batches=_ALL_FIVE_THEN_A_SECOND_AXIS1,
         offsets=dict.fromkeys(SENSOR_FRAMES, 0))
def test_any_frames_never_raise_and_are_each_counted_once(config, kind, batches, offsets):
    rx, tx = _bus_pair(kind)
    devices = Devices(tx, offsets)
    backend = CanBackend(config.hardware, MAP, PERIOD_S, bus=rx, peer=devices)
    try:
        backend.configure()
        backend.activate()
        devices.batches = [*copy.deepcopy(batches), []]  # the last cycle drains what is left
        taken = []
        aside = []  # sensors set aside for a late second source, none of their frames new
        for k in range(len(devices.batches)):
            m = backend.read(k, k * PERIOD_S)
            taken.append(_check_measurements(m, devices.sent[k], aside))
        assert rx.recv(0) is None  # every frame was read
    finally:
        backend.shutdown()
        rx.shutdown()
        tx.shutdown()

    frames = [msg for batch in devices.sent for msg in batch]
    errors = [msg for msg in frames if msg.is_error_frame]
    data = [msg for msg in frames if not msg.is_error_frame]
    stats = backend.stats
    assert stats.error_frames == len(errors)
    # Every frame counted once: frames on our own SYNC / valve IDs (these buses do not echo
    # what the backend sends) as foreign, every other one as received.
    own = [msg for msg in data if msg.arbitration_id in OWN_TX_IDS and not msg.is_extended_id]
    assert stats.foreign_frames == len(own)
    assert stats.received == len(data) - len(own)
    assert stats.rejected == sum(stats.rejected_by_cause.values())  # ... each with a cause
    assert all(CAUSE.fullmatch(cause) and n > 0 for cause, n in stats.rejected_by_cause.items())
    assert stats.missing == sum(len(SENSOR_FRAMES) - t for t in taken)
    # What is neither taken nor rejected is a heartbeat (or an invalid one, counted apart), as
    # docs/can.md says; a remote request on a heartbeat ID may be ignored or rejected.
    # A second source drained late is rejected there and sets the next cycle's sensor aside:
    # one frame, received once, in both rejected and taken.
    ignored = stats.received - stats.rejected - (sum(taken) - len(aside))
    others = [msg for msg in data if msg.arbitration_id in OTHER_IDS and not msg.is_extended_id]
    surely = [m for m in others if not m.is_remote_frame and m.arbitration_id not in OWN_TX_IDS]
    assert len(surely) <= ignored <= len(others)
    unknown = [msg for msg in data if msg.arbitration_id not in MAP.by_id]
    other_length = [msg for msg in data if msg.arbitration_id in SENSOR_IDS and msg.is_extended_id]
    assert len(unknown) <= stats.rejected_by_cause.get("unknown_id", 0)
    assert stats.rejected_by_cause.get("unknown_id", 0) <= len(unknown) + len(other_length)
    assert [f["cause"] for f in backend.faults() if f["cause"] != "foreign_transmitter"] == [
        "bus_off" if msg.arbitration_id & 0x40 else "error_frame" for msg in errors][:1000]
    assert _heartbeats_seen(backend) <= {HEARTBEAT_IDS[msg.arbitration_id] for msg in data
                                         if msg.arbitration_id in HEARTBEAT_IDS}


@fuzz(40)
@given(st.lists(st.lists(_good(), min_size=0, max_size=6), min_size=1, max_size=5), _offsets)
def test_well_formed_frames_in_sequence_are_all_taken(config, batches, offsets):
    """The other side of the coin: the checks reject nothing that is right (at most one frame
    per sensor per SYNC, its counter following the SYNCs, values in range)."""
    rx, tx = _bus_pair("inprocess")
    devices = Devices(tx, offsets)
    backend = CanBackend(config.hardware, MAP, PERIOD_S, bus=rx, peer=devices)
    batches = [list({spec[1]: spec for spec in batch}.values()) for batch in batches]
    try:
        backend.configure()
        backend.activate()
        devices.batches = copy.deepcopy(batches)
        for k, batch in enumerate(batches):
            m = backend.read(k, 0.0)
            assert _check_measurements(m, devices.sent[k]) == len(batch)
            for _, name, values in batch:
                codec = MAP[name]
                c = codec.signal("Counter")
                slots = dict(SENSOR_SLOTS[name])
                for (i, s), x in zip([(i, s) for i, s in enumerate(codec.signals) if i != c],
                                     values, strict=True):
                    assert m.values[slots[s.name]] == codec.quantize(i, x)
    finally:
        backend.shutdown()
        rx.shutdown()
        tx.shutdown()
    assert backend.stats.rejected == 0


def test_a_bad_frame_after_the_taken_one_leaves_the_status_ok(config):
    if not hasattr(hal, "OK"):
        pytest.skip("no per-signal status in this tree")
    rx, tx = _bus_pair("inprocess")
    devices = Devices(tx)
    backend = CanBackend(config.hardware, MAP, PERIOD_S, bus=rx, peer=devices)
    try:
        backend.configure()
        backend.activate()
        devices.batches = [[("good", "AXIS1_POSITION", (0.0,)),
                            ("msg", can.Message(arbitration_id=0x181, is_extended_id=False,
                                                data=b""))]]
        m = backend.read(0, 0.0)
    finally:
        backend.shutdown()
        rx.shutdown()
        tx.shutdown()
    assert m.valid[signals.POSITION1_M]  # the first, right frame was taken ...
    # ... so the signal is ok, whatever came after
    assert m.status[signals.POSITION1_M] == signals.OK


@pytest.mark.parametrize("frame", [
    can.Message(arbitration_id=0x701, is_extended_id=True, data=b"\x05"),  # a J1939 node, say
    can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1),
    can.Message(arbitration_id=0x080, is_extended_id=True, data=b"\x05"),
], ids=["29-bit 0x701", "RTR 0x701 (node guarding request)", "29-bit 0x080"])
def test_a_frame_that_is_not_a_heartbeat_or_sync_is_not_taken_for_one(config, frame):
    rx, tx = _bus_pair("inprocess")
    devices = Devices(tx)
    backend = CanBackend(config.hardware, MAP, PERIOD_S, bus=rx, peer=devices)
    try:
        backend.configure()
        backend.activate()
        devices.batches = [[("msg", frame)]]
        backend.read(0, 0.0)
    finally:
        backend.shutdown()
        rx.shutdown()
        tx.shutdown()
    assert _heartbeats_seen(backend) == set()  # not node 1's heartbeat
    if frame.is_extended_id:  # docs/can.md: an ID not in the DBC at all is unknown_id
        assert backend.stats.rejected_by_cause == {"unknown_id": 1}


# ============================================================================================
# 4. Config loading and check-config
# ============================================================================================

# The files load_config and check-config read: every YAML file of the directory but the
# scenario suites (scenarios*.yaml), which are ehs-rt evaluate's (their checks:
# tests/test_evaluate.py).
YAML_FILES = tuple(sorted(str(p.relative_to(DEFAULT_CONFIG_DIR))
                          for p in DEFAULT_CONFIG_DIR.rglob("*.yaml")
                          if not p.name.startswith("scenarios")))
BASE = {name: read_yaml(DEFAULT_CONFIG_DIR / name) for name in YAML_FILES}
KEY_LINE = re.compile(r"(?s)(?P<path>[^\n]+?): (?P<msg>.*\b(?:expected|missing|unknown|must|"
                      r"needs|takes|unexpected)\b.*)")
FILE_LINE = re.compile(r"(?s)file not found|cannot read: .+|not valid YAML: .+")


def _nodes(tree, path=()):
    """Every (path, node) of a parsed YAML document, the root first."""
    yield path, tree
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from _nodes(value, (*path, key))
    elif isinstance(tree, list):
        for i, value in enumerate(tree):
            yield from _nodes(value, (*path, i))


PATHS = {name: [p for p, _ in _nodes(tree)] for name, tree in BASE.items()}
# Mappings whose keys are names the file gives (a case; a profile's nodes, frames, signals,
# which the frame map checks), not keys of a schema.
NAMED = {("cases.yaml", ()), ("canopen/profile.yaml", ("nodes",)),
         ("canopen/profile.yaml", ("frames",))}
MAPPINGS = {name: [p for p, node in _nodes(tree) if isinstance(node, dict)
                   and (name, p) not in NAMED
                   and not (name == "canopen/profile.yaml" and p[-1:] == ("signals",))]
            for name, tree in BASE.items()}

# Strings stay short (at most 12 characters, < 255 bytes): a dbc_file name longer than a file
# name may be is the BUG pinned in test_a_too_long_dbc_file_name_is_a_config_error.
_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(), st.integers(-5, 5),
    st.floats(), st.floats(-1e3, 1e3), st.text(max_size=12), st.binary(max_size=4),
    st.dates(), st.sampled_from(["", " ", "yes", "0x10", "1e3", "7.0e6", ".inf", "~", "sine",
                                 "hydraulic", "virtual", "ehs.dbc", "gains", "plant.yaml"]))
_yaml_data = st.recursive(
    _scalars,
    lambda kids: st.one_of(
        st.lists(kids, max_size=3),
        st.dictionaries(st.one_of(st.text(max_size=8), st.integers(), st.booleans(), st.none()),
                        kids, max_size=3),
        st.frozensets(st.integers(0, 3), max_size=2).map(set)),
    max_leaves=6)
_files = st.sampled_from(YAML_FILES)


def _get(tree, path):
    for key in path:
        tree = tree[key]
    return tree


def _set(tree, path, value):
    if not path:
        return value
    _get(tree, path[:-1])[path[-1]] = value
    return tree


@st.composite
def _tree_op(draw, kinds=("replace", "delete", "add")):
    name = draw(_files)
    kind = draw(st.sampled_from(kinds))
    if kind == "add":
        return name, kind, draw(st.sampled_from(MAPPINGS[name])), draw(
            st.from_regex(r"fuzz_[a-z0-9_]{0,6}", fullmatch=True)), draw(_yaml_data)
    paths = PATHS[name][1:] if kind == "delete" else PATHS[name]
    return name, kind, draw(st.sampled_from(paths)), None, draw(_yaml_data)


def _apply_tree_ops(directory: Path, ops) -> set[str]:
    trees = {}
    for name, kind, path, key, value in ops:
        tree = trees.setdefault(name, copy.deepcopy(BASE[name]))
        try:
            node = _get(tree, path)
            if kind == "replace":
                trees[name] = _set(tree, path, value)
            elif kind == "delete":
                del _get(tree, path[:-1])[path[-1]]
            elif isinstance(node, dict):
                node[key] = value
        except (KeyError, IndexError, TypeError):
            continue  # an earlier op changed what this path leads to
    written = set()
    for name, tree in trees.items():
        if (directory / name).is_dir():
            continue  # an earlier op made the file a directory: that is the change to check
        (directory / name).write_text(yaml.safe_dump(tree, allow_unicode=True, sort_keys=False),
                                      encoding="utf-8")
        written.add(name)
    return written


_raw_op = st.one_of(
    st.tuples(_files, st.just("bytes"), st.binary(max_size=40)),
    st.tuples(_files, st.just("text"), st.text(max_size=40)),
    st.tuples(_files, st.just("text"), st.sampled_from(
        ["", "\n", "---\n", "[", "{a: 1", "a: b: c", "- 1\n- 2\n", "rate_hz: 200\nrate_hz: 300\n",
         "? [a]\n: 1\n", "*undefined", "!!python/object:os.system x", "\t- tab", "a:\n\t b",
         "--- 1\n--- 2\n", "%YAML 9.9\n---\nx", "a: &x 1\nb: *x\n", "\ufeffrate_hz: 200"])),
    st.tuples(_files, st.sampled_from(["empty", "missing", "directory"]), st.none()),
    st.tuples(_files, st.just("truncate"), st.floats(0, 1)),
    st.tuples(_files, st.just("insert_byte"), st.tuples(st.floats(0, 1), st.integers(0, 255))),
)


def _apply_raw_op(directory: Path, op) -> set[str]:
    name, kind, arg = op
    file = directory / name
    original = (DEFAULT_CONFIG_DIR / name).read_bytes()
    if file.is_dir():
        file.rmdir()
    elif file.exists():
        file.unlink()
    if kind == "bytes":
        file.write_bytes(arg)
    elif kind == "text":
        file.write_text(arg, encoding="utf-8")
    elif kind == "empty":
        file.write_bytes(b"")
    elif kind == "directory":
        file.mkdir()
    elif kind == "truncate":
        file.write_bytes(original[:int(arg * len(original))])
    elif kind == "insert_byte":
        at = int(arg[0] * len(original))
        file.write_bytes(original[:at] + bytes([arg[1]]) + original[at:])
    return {name}


@contextlib.contextmanager
def _config_copy():
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp) / "config"
        shutil.copytree(DEFAULT_CONFIG_DIR, directory)
        yield directory


def _assert_clear(problems: list[str], directory: Path, changed: set[str]) -> None:
    """Each problem names a file, then a key path and what was expected (or says the file is
    missing, unreadable or not YAML). The file is a changed one, or the line names the changed
    file it was checked against (a cross-file rule: "... of plant.yaml")."""
    assert problems
    files = sorted((str(directory / name) for name in YAML_FILES), key=len, reverse=True)
    for line in problems:
        assert isinstance(line, str)
        file = next((f for f in files if line.startswith(f + ": ")), None)
        assert file is not None, f"names no file of the directory: {line!r}"
        name = str(Path(file).relative_to(directory))
        assert name in changed or any(c in line[len(file):] for c in changed), \
            f"names {name}, changed: {sorted(changed)}: {line!r}"
        rest = line[len(file) + 2:]
        m = FILE_LINE.fullmatch(rest) or KEY_LINE.fullmatch(rest)
        assert m is not None, f"no key path / expectation: {line!r}"
        if "path" in m.groupdict():
            assert m["path"].strip()


def _load(directory: Path, changed: set[str]) -> Config | None:
    try:
        return load_config(directory)
    except ConfigError as exc:
        _assert_clear(exc.problems, directory, changed)
        return None


def test_the_unmodified_config_written_back_loads():
    """The baseline of the mutation tests: dumping the parsed files changes nothing."""
    with _config_copy() as directory:
        for name, tree in BASE.items():
            (directory / name).write_text(yaml.safe_dump(tree, allow_unicode=True,
                                                         sort_keys=False))
        assert check_directory(directory) == []
        assert load_config(directory) == dataclasses.replace(
            load_config(DEFAULT_CONFIG_DIR), directory=str(directory),
            gains_file=str(directory / "gains" / "default.yaml"))


@fuzz(80)
@given(st.lists(_tree_op(), min_size=1, max_size=3))
def test_arbitrary_values_load_or_give_clear_errors(ops):
    with _config_copy() as directory:
        changed = _apply_tree_ops(directory, ops)
        _load(directory, changed)
        problems = check_directory(directory)
        if problems:
            _assert_clear(problems, directory, changed)


@fuzz(80)
@given(st.lists(_raw_op, min_size=1, max_size=2))
def test_garbled_missing_or_unreadable_files_give_clear_errors(ops):
    with _config_copy() as directory:
        changed = set()
        for op in ops:
            changed |= _apply_raw_op(directory, op)
        _load(directory, changed)
        problems = check_directory(directory)
        if problems:
            _assert_clear(problems, directory, changed)


@fuzz(60)
@given(_tree_op(kinds=("add",)))
def test_an_unknown_key_is_reported_with_its_path(op):
    name, _, path, key, _ = op
    with _config_copy() as directory:
        _apply_tree_ops(directory, [op])
        problems = check_directory(directory)
    # A list item as the loader names it: sdo_writes[0].
    where = "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in (*path, key))[1:]
    assert any(line.startswith(f"{directory / name}: {where}: unknown key (known: ")
               for line in problems), problems


@fuzz(60)
@given(_tree_op(kinds=("delete",)))
def test_a_deleted_key_is_optional_or_named(op):
    name, _, path, _, _ = op
    # Without it the default (true) applies, and the paper's gains break Theorem 1: reported
    # under their own keys (force_adjust.kr), rightly.
    assume((name, path) != ("gains/paper.yaml", ("force_adjust", "enforce_stability_conditions")))
    deleted = _get(BASE[name], path)
    # The nearest key name (windows_s for windows_s[0][1]) and the keys inside what went.
    names = {next(str(k) for k in reversed(path) if isinstance(k, str)) if any(
        isinstance(k, str) for k in path) else str(path[-1])}
    names |= {str(k) for p, _ in _nodes(deleted) for k in p}
    with _config_copy() as directory:
        _apply_tree_ops(directory, [op])
        problems = check_directory(directory)
    if problems:
        _assert_clear(problems, directory, {name})
        assert any(n in line for line in problems for n in names), (names, problems)


_dbc_op = st.lists(_dbc_ops, min_size=1, max_size=2).map(lambda ops: ("ehs.dbc", "dbc", ops))


@fuzz(60)
@given(st.lists(st.one_of(_tree_op(), _raw_op, _dbc_op), min_size=1, max_size=2))
def test_check_config_exits_0_or_2_and_prints_each_problem(ops):
    with _config_copy() as directory:
        changed = set()
        for op in ops:
            if op[1] == "dbc":
                dbc = _mutate_dbc(op[2])
                assume(not _known_bug_nonfinite_scaling(dbc.decode("cp1252", errors="replace")))
                (directory / "ehs.dbc").write_bytes(dbc)
                changed.add("ehs.dbc")
            elif isinstance(op[1], str) and op[1] in ("replace", "delete", "add"):
                changed |= _apply_tree_ops(directory, [op])
            else:
                changed |= _apply_raw_op(directory, op)
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(["check-config", str(directory)])
        problems = check_directory(directory)
        assert rc in (0, 2)
        if rc == 0:
            assert problems == [] and out.getvalue() == "ok\n"
            return
        text = err.getvalue()
        if problems:
            _assert_clear(problems, directory, changed)
            assert all(line in text for line in problems)
        else:  # the config is right, the frame map it names is not
            assert text.startswith(str(directory) + "/") or text.startswith("/")
            problems = [text.rsplit("\n", 2)[0]]
        assert text.endswith(f"\n{len(problems)} problem(s)\n")


def _spec_like():
    kinds = sorted(_inject.KINDS) if _inject else ["drop"]
    targets = sorted({t for ts, _ in (_inject.KINDS.values() if _inject else []) for t in ts})
    junk = st.text(max_size=6)
    number = st.one_of(st.floats().map(repr), st.integers(-5, 10**6).map(str), junk,
                       st.sampled_from(["1e400", "nan", "-0", "inf", "1_0", " 2 "]))
    arg = st.one_of(number, st.sampled_from(["dlc", "range", "for=", "counter=stop",
                                             "counter=x", "x=1"]),
                    number.map(lambda n: f"for={n}"))
    return st.builds(
        lambda k, t, n, args, sep: f"{k}:{t}@{n}" + (sep + ",".join(args) if args else ""),
        st.one_of(st.sampled_from(kinds), junk), st.one_of(st.sampled_from(targets or ["x"]),
                                                           junk),
        number, st.lists(arg, max_size=3), st.sampled_from([":", "", "::"]))


@pytest.mark.skipif(_inject is None, reason="no fault injection in this tree")
@fuzz(200)
@given(st.one_of(_spec_like(), st.text(max_size=30), _yaml_data))
def test_an_injection_spec_parses_or_says_what_is_expected(spec):
    try:
        injection = _inject.parse_injection(spec)
    except _inject.InjectionError as exc:
        assert str(exc).strip()
        return
    assert injection.kind in _inject.KINDS
    if injection.kind in getattr(_inject, "NODE_KINDS", ()):
        # A CANopen device's fault: a node of the profile, checked against it by the
        # preflight (ehs_rt.runtime.preflight), not known to the parser.
        assert injection.target.isidentifier()
    else:
        assert injection.target in _inject.KINDS[injection.kind][0]
    assert math.isfinite(injection.time_s) and injection.time_s >= 0
    assert injection.duration_s > 0
    assert math.isnan(injection.value) or math.isfinite(injection.value)


@pytest.mark.parametrize("via", ["load_config", "check-config"])
def test_deeply_nested_yaml_is_a_config_error(tmp_path, via):
    directory = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, directory)
    (directory / "runtime.yaml").write_text("rate_hz: " + "[" * 1000 + "]" * 1000 + "\n")
    if via == "load_config":
        with pytest.raises(ConfigError) as info:
            load_config(directory)
        _assert_clear(info.value.problems, directory, {"runtime.yaml"})
    else:
        with contextlib.redirect_stderr(io.StringIO()):
            assert main(["check-config", str(directory)]) == 2


@pytest.mark.parametrize("via", ["load_config", "check-config"])
def test_a_too_long_dbc_file_name_is_a_config_error(tmp_path, via):
    directory = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, directory)
    hardware = directory / "hardware.yaml"
    hardware.write_text(hardware.read_text().replace("dbc_file: ehs.dbc", "dbc_file: " + "a" * 256))
    if via == "load_config":
        with pytest.raises(ConfigError) as info:
            load_config(directory)
        _assert_clear(info.value.problems, directory, {"hardware.yaml"})
        assert any(": dbc_file: " in line for line in info.value.problems)
    else:
        with contextlib.redirect_stderr(io.StringIO()):
            assert main(["check-config", str(directory)]) == 2


def test_yaml_merge_keys_work_as_in_safe_load(tmp_path):
    directory = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, directory)
    (directory / "cases.yaml").write_text(
        "sine: &sine\n  trajectory: {kind: sine, amplitude_m: 1.0, frequency_hz: 0.2}\n"
        "  duration_s: 50.0\nshort:\n  <<: *sine\n  duration_s: 5.0\n")
    cases = load_config(directory).cases
    assert cases["short"].duration_s == 5.0
    assert cases["short"].trajectory == cases["sine"].trajectory

