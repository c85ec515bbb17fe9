"""The frame codec compiled from the DBC (drivers/codec.py), against the DBC and cantools.

Properties over every signal of config/ehs.dbc: an in-range value survives encode -> decode
within half an LSB; an out-of-range one saturates to the nearest range end, is flagged and
never wraps; a raw value outside the DBC range is flagged on decode. Our bytes and values
agree with cantools' own encoder/decoder, on the default map and on a synthetic DBC with
Motorola signals, unaligned bits, signed/unsigned, offsets and non-integer scales.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import cantools
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ehs_rt.drivers.codec import DEFAULT_DBC, REQUIRED, FrameCodec, FrameMap, FrameMapError

FM = FrameMap()
DB = cantools.database.load_file(str(DEFAULT_DBC), strict=True)
ALL_SIGNALS = [(codec.name, i) for codec in FM.by_name.values()
               for i in range(len(codec.signals))]
SIGNAL_IDS = [f"{name}.{FM[name].signals[i].name}" for name, i in ALL_SIGNALS]
FAST = settings(max_examples=60, deadline=None)


def _neutral(codec: FrameCodec) -> list[float]:
    """An in-range value per signal: the one closest to 0."""
    return [min(max(0.0, s.minimum), s.maximum) for s in codec.signals]


def _roundtrip(codec: FrameCodec, values: list[float]) -> tuple[int, int, list[float]]:
    frame = bytearray(codec.dlc)
    enc_flags = codec.encode(values, frame)
    assert len(frame) == codec.dlc
    out = [0.0] * len(codec.signals)
    dec_flags = codec.decode(frame, out)
    return enc_flags, dec_flags, out


def _sign(x: float) -> int:
    return (x > 0) - (x < 0)


# --- the default map: round trip, saturation, flags -------------------------------------------

def test_default_map_has_every_message_and_signal_of_the_dbc():
    assert {m.name for m in DB.messages} == set(FM.by_name)
    for message in DB.messages:
        codec = FM[message.name]
        assert codec.frame_id == message.frame_id
        assert codec.dlc == message.length
        assert [s.name for s in codec.signals] == [s.name for s in message.signals]
        assert FM.by_id[message.frame_id] is codec
    assert FM.ids() == sorted(m.frame_id for m in DB.messages)


@pytest.mark.parametrize(("name", "index"), ALL_SIGNALS, ids=SIGNAL_IDS)
@FAST
@given(data=st.data())
def test_in_range_value_round_trips_within_half_an_lsb(name, index, data):
    codec = FM[name]
    s = codec.signals[index]
    x = data.draw(st.floats(min_value=s.minimum, max_value=s.maximum), label="x")
    values = _neutral(codec)
    values[index] = x
    enc_flags, dec_flags, out = _roundtrip(codec, values)
    assert enc_flags == 0
    assert dec_flags == 0
    assert abs(out[index] - x) <= 0.5 * s.scale * (1 + 1e-6)
    for j, v in enumerate(_neutral(codec)):  # the other signals are untouched
        if j != index:
            assert out[j] == pytest.approx(v, abs=1e-12)


@pytest.mark.parametrize(("name", "index"), ALL_SIGNALS, ids=SIGNAL_IDS)
@FAST
@given(data=st.data())
def test_value_beyond_the_range_saturates_flags_and_never_wraps(name, index, data):
    codec = FM[name]
    s = codec.signals[index]
    above = data.draw(st.booleans(), label="above")
    # More than half an LSB beyond the end, up to "huge" (1e300).
    if above:
        x = data.draw(st.floats(min_value=s.maximum + s.scale, max_value=1e300), label="x")
        end = s.maximum
    else:
        x = data.draw(st.floats(min_value=-1e300, max_value=s.minimum - s.scale), label="x")
        end = s.minimum
    values = _neutral(codec)
    values[index] = x
    enc_flags, dec_flags, out = _roundtrip(codec, values)
    assert enc_flags == 1 << index  # only this signal is flagged
    assert dec_flags == 0  # what went on the wire is in range
    assert out[index] == pytest.approx(end, abs=1e-9 * max(1.0, abs(end)))
    assert _sign(out[index]) == _sign(end)  # no wrap-around to the other end


@pytest.mark.parametrize(("name", "index"), ALL_SIGNALS, ids=SIGNAL_IDS)
def test_nan_encodes_as_the_in_range_value_closest_to_zero_and_is_flagged(name, index):
    codec = FM[name]
    s = codec.signals[index]
    values = _neutral(codec)
    values[index] = math.nan
    enc_flags, dec_flags, out = _roundtrip(codec, values)
    assert enc_flags == 1 << index
    assert dec_flags == 0
    assert out[index] == min(max(0.0, s.minimum), s.maximum)


@pytest.mark.parametrize("x", [math.inf, -math.inf, 1.7e308, -1.7e308],
                         ids=["inf", "-inf", "1.7e308", "-1.7e308"])
def test_infinite_and_overflowing_values_saturate_to_the_range_end(x):
    for name, index in ALL_SIGNALS:
        codec = FM[name]
        s = codec.signals[index]
        values = _neutral(codec)
        values[index] = x
        enc_flags, _, out = _roundtrip(codec, values)
        end = s.maximum if x > 0 else s.minimum
        assert enc_flags == 1 << index, name
        assert out[index] == pytest.approx(end, abs=1e-9 * max(1.0, abs(end))), name


def _signals_with_headroom():
    """Signals whose bit field can hold raw values beyond the DBC range, with such a raw."""
    cases = []
    for name, index in ALL_SIGNALS:
        s = FM[name].signals[index]
        type_min = -(1 << (s.length_bits - 1)) if s.signed else 0
        type_max = (1 << (s.length_bits - 1)) - 1 if s.signed else (1 << s.length_bits) - 1
        # The raw range from the DBC, computed here by hand from cantools' numbers.
        sig = DB.get_message_by_name(name).signals[index]
        lo = round((sig.minimum - sig.offset) / sig.scale)
        hi = round((sig.maximum - sig.offset) / sig.scale)
        if hi < type_max:
            cases.append(pytest.param(name, index, hi + 1, id=f"{name}.{s.name}>max"))
            cases.append(pytest.param(name, index, type_max, id=f"{name}.{s.name}=type_max"))
        if lo > type_min:
            cases.append(pytest.param(name, index, lo - 1, id=f"{name}.{s.name}<min"))
            cases.append(pytest.param(name, index, type_min, id=f"{name}.{s.name}=type_min"))
    return cases


HEADROOM = _signals_with_headroom()


def test_the_range_checks_cover_every_physical_signal():
    covered = {p.values[0] + "." + FM[p.values[0]].signals[p.values[1]].name for p in HEADROOM}
    assert {"AXIS1_POSITION.Position", "AXIS2_POSITION.Position", "AXIS1_PRESSURE.PressureCap",
            "AXIS1_PRESSURE.PressureRod", "AXIS2_PRESSURE.PressureRod",
            "LOADCELL_FORCE.Force", "AXIS1_VALVE.Command", "AXIS2_VALVE.Command",
            "AXIS1_HEARTBEAT.State"} <= covered


@pytest.mark.parametrize(("name", "index", "raw"), HEADROOM)
def test_decode_flags_a_raw_value_outside_the_dbc_range(name, index, raw):
    message = DB.get_message_by_name(name)
    sig = message.signals[index]
    assert sig.byte_order == "little_endian"  # the default map: build the frame by hand
    frame_int = (raw & ((1 << sig.length) - 1)) << sig.start  # all other signals raw 0
    data = frame_int.to_bytes(message.length, "little")
    codec = FM[name]
    out = [0.0] * len(codec.signals)
    flags = codec.decode(data, out)
    assert flags == 1 << index
    # Reported as it is (for the rejection message), not clamped or wrapped.
    assert out[index] == pytest.approx(raw * sig.scale + sig.offset, rel=1e-12)
    assert out[index] > sig.maximum or out[index] < sig.minimum


def test_decode_of_in_range_frame_sets_no_flag():
    data = (123).to_bytes(1, "little")
    out = [0.0]
    assert FM["SYNC"].decode(data, out) == 0
    assert out == [123.0]


# --- agreement with cantools on the default map --------------------------------------------

def _in_range_values(message: cantools.database.can.Message):
    return st.fixed_dictionaries({
        s.name: st.floats(min_value=s.minimum, max_value=s.maximum) for s in message.signals})


@pytest.mark.parametrize("name", sorted(FM.by_name))
@FAST
@given(data=st.data())
def test_default_map_agrees_with_cantools(name, data):
    message = DB.get_message_by_name(name)
    values = data.draw(_in_range_values(message), label="values")
    codec = FM[name]
    frame = bytearray(codec.dlc)
    assert codec.encode([values[s.name] for s in codec.signals], frame) == 0
    assert bytes(frame) == message.encode(values, scaling=True)
    theirs = message.decode(bytes(frame), decode_choices=False, scaling=True)
    out = [0.0] * len(codec.signals)
    assert codec.decode(frame, out) == 0
    for i, s in enumerate(codec.signals):
        assert out[i] == pytest.approx(theirs[s.name], rel=1e-12, abs=1e-12)


# --- the generic path: a synthetic DBC ----------------------------------------------------

SYNTHETIC_DBC = """\
VERSION ""


NS_ :

BS_:

BU_: TX RX


BO_ 256 BE64: 8 TX
 SG_ S1 : 7|12@0- (0.05,-3) [-105.4|99.35] "u" RX
 SG_ S2 : 11|9@0+ (0.25,10) [10|137.75] "" RX
 SG_ S3 : 18|17@0- (0.001,0.5) [-50|60] "" RX
 SG_ S4 : 33|3@0+ (1,0) [0|7] "" RX
 SG_ S5 : 46|23@0- (1E-005,0) [0|0] "" RX

BO_ 257 BE_SHORT: 3 TX
 SG_ B1 : 5|10@0- (0.125,2.5) [-60|60] "" RX
 SG_ B2 : 19|4@0+ (1.5,-1) [-1|21.5] "" RX

BO_ 258 LE48: 6 TX
 SG_ U1 : 3|13@1+ (0.1,-50) [-50|300] "" RX
 SG_ U2 : 16|7@1- (2.5,0) [-160|157.5] "" RX
 SG_ U3 : 23|20@1- (0.0001,1.5) [-40|50] "" RX
 SG_ U4 : 43|5@1+ (0.3,0) [0|0] "" RX

BO_ 259 LE64: 8 TX
 SG_ W : 0|64@1- (0.5,100) [0|0] "" RX

BO_ 260 BE64ONE: 8 TX
 SG_ W : 7|64@0+ (1,0) [0|0] "" RX

BO_ 2415919104 EXT_BE: 8 TX
 SG_ E1 : 0|1@0+ (1,0) [0|1] "" RX
 SG_ E2 : 15|33@0- (3.3E-005,-7) [-100|100] "" RX
"""

MIXED_MESSAGE = """
BO_ 261 MIXED: 2 {sender}
 SG_ M1 : 0|8@1+ (1,0) [0|255] "" {receiver}
 SG_ M2 : 15|8@0+ (1,0) [0|255] "" {receiver}
"""


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> cantools.database.Database:
    path = tmp_path_factory.mktemp("dbc") / "synthetic.dbc"
    path.write_text(SYNTHETIC_DBC)
    return cantools.database.load_file(str(path), strict=True)  # strict: no overlaps


SYNTHETIC_NAMES = ["BE64", "BE_SHORT", "LE48", "LE64", "BE64ONE", "EXT_BE"]


def test_synthetic_dbc_has_the_layouts_it_claims(synthetic):
    be64 = synthetic.get_message_by_name("BE64")
    assert {s.byte_order for s in be64.signals} == {"big_endian"}
    assert sum(s.length for s in be64.signals) == 64  # every bit of the 64-bit frame used
    assert FrameCodec(be64).big_endian
    assert not FrameCodec(synthetic.get_message_by_name("LE48")).big_endian
    ext = FrameCodec(synthetic.get_message_by_name("EXT_BE"))
    assert ext.is_extended and ext.frame_id == 0x10000000
    assert FrameCodec(synthetic.get_message_by_name("LE64")).signals[0].length_bits == 64


@pytest.mark.parametrize("name", SYNTHETIC_NAMES)
@FAST
@given(data=st.data())
def test_synthetic_decode_of_any_bytes_agrees_with_cantools(synthetic, name, data):
    message = synthetic.get_message_by_name(name)
    codec = FrameCodec(message)
    frame = data.draw(st.binary(min_size=message.length, max_size=message.length), label="frame")
    theirs = message.decode(frame, decode_choices=False, scaling=True)
    out = [0.0] * len(codec.signals)
    flags = codec.decode(frame, out)
    for i, s in enumerate(message.signals):
        assert out[i] == pytest.approx(theirs[s.name], rel=1e-12, abs=1e-9 * s.scale), s.name
        tol = 1e-6 * s.scale
        outside = s.minimum is not None and not (
            s.minimum - tol <= theirs[s.name] <= s.maximum + tol)
        assert bool(flags >> i & 1) == outside, s.name


@pytest.mark.parametrize("name", SYNTHETIC_NAMES)
@FAST
@given(data=st.data())
def test_synthetic_encode_of_in_range_values_agrees_with_cantools(synthetic, name, data):
    message = synthetic.get_message_by_name(name)
    codec = FrameCodec(message)
    values = {}
    for s in codec.signals:  # the codec's range: the DBC's, or the bit field's if none
        values[s.name] = data.draw(st.floats(min_value=s.minimum, max_value=s.maximum),
                                   label=s.name)
    frame = bytearray(codec.dlc)
    flags = codec.encode([values[s.name] for s in codec.signals], frame)
    # Only the top of a 64-bit field, where the float cannot name the last raw, saturates.
    assume(flags == 0)
    assert bytes(frame) == message.encode(values, scaling=True, strict=False)
    out = [0.0] * len(codec.signals)
    assert codec.decode(frame, out) == 0
    for i, s in enumerate(codec.signals):
        assert abs(out[i] - values[s.name]) <= 0.5 * s.scale * (1 + 1e-6) + 1e-15 * abs(
            values[s.name])


@pytest.mark.parametrize("name", SYNTHETIC_NAMES)
@FAST
@given(data=st.data())
def test_synthetic_raw_values_round_trip_exactly(synthetic, name, data):
    message = synthetic.get_message_by_name(name)
    codec = FrameCodec(message)
    raws = {s.name: data.draw(st.integers(min_value=s.raw_min, max_value=s.raw_max), label=s.name)
            for s in codec.signals}
    frame = message.encode(raws, scaling=False)  # cantools lays the bits out
    out = [0.0] * len(codec.signals)
    assert codec.decode(frame, out) == 0
    for i, s in enumerate(codec.signals):
        assert out[i] == pytest.approx(raws[s.name] * s.scale + s.offset, rel=1e-12,
                                       abs=1e-12)


@pytest.mark.parametrize("name", SYNTHETIC_NAMES)
@FAST
@given(data=st.data())
def test_synthetic_saturation_never_wraps(synthetic, name, data):
    codec = FrameCodec(synthetic.get_message_by_name(name))
    index = data.draw(st.integers(0, len(codec.signals) - 1), label="index")
    s = codec.signals[index]
    above = data.draw(st.booleans(), label="above")
    span = max(s.scale, 1e-6 * abs(s.maximum if above else s.minimum))
    if above:
        x = data.draw(st.floats(min_value=s.maximum + span, max_value=1e300), label="x")
    else:
        x = data.draw(st.floats(min_value=-1e300, max_value=s.minimum - span), label="x")
    values = [min(max(0.0, t.minimum), t.maximum) for t in codec.signals]
    values[index] = x
    enc_flags, _, out = _roundtrip(codec, values)
    raw_end = s.raw_max if above else s.raw_min
    assert enc_flags == 1 << index
    assert out[index] == pytest.approx(raw_end * s.scale + s.offset, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("signal", ["U1", "U3"])
def test_nan_with_an_offset_encodes_as_the_physical_value_closest_to_zero(synthetic, signal):
    codec = FrameCodec(synthetic.get_message_by_name("LE48"))
    index = codec.signal(signal)
    values = [min(max(0.0, t.minimum), t.maximum) for t in codec.signals]
    values[index] = math.nan
    enc_flags, _, out = _roundtrip(codec, values)
    assert enc_flags == 1 << index
    assert out[index] == pytest.approx(0.0, abs=codec.signals[index].scale)


def test_a_message_mixing_byte_orders_is_rejected(tmp_path):
    text = SYNTHETIC_DBC + MIXED_MESSAGE.format(sender="TX", receiver="RX")
    path = tmp_path / "mixed.dbc"
    path.write_text(text)
    db = cantools.database.load_file(str(path), strict=True)
    with pytest.raises(FrameMapError, match="MIXED mixes byte orders"):
        FrameCodec(db.get_message_by_name("MIXED"))


FLOAT_MESSAGE = """
BO_ 300 FLOATS: 8 TX
 SG_ F : 0|32@1- (1,0) [0|0] "" RX
 SG_ G : 32|32@1- (1,0) [0|0] "" RX

SIG_VALTYPE_ 300 F : 1;
"""


def test_a_float_signal_is_rejected_or_decoded_as_cantools_does(tmp_path):
    path = tmp_path / "floats.dbc"
    path.write_text(SYNTHETIC_DBC + FLOAT_MESSAGE)
    message = cantools.database.load_file(str(path), strict=True).get_message_by_name("FLOATS")
    assert message.get_signal_by_name("F").is_float
    try:
        codec = FrameCodec(message)
    except FrameMapError:
        return  # rejecting the layout is fine
    out = [0.0, 0.0]
    codec.decode(message.encode({"F": 1.5, "G": 3}), out)
    assert out == [1.5, 3.0]


# --- quantize --------------------------------------------------------------------------------

@pytest.mark.parametrize(("name", "index"), ALL_SIGNALS, ids=SIGNAL_IDS)
@FAST
@given(x=st.floats(min_value=-1e300, max_value=1e300))
def test_quantize_equals_encode_then_decode(name, index, x):
    codec = FM[name]
    values = _neutral(codec)
    values[index] = x
    _, _, out = _roundtrip(codec, values)
    assert codec.quantize(index, x) == out[index]


@pytest.mark.parametrize("name", SYNTHETIC_NAMES)
@FAST
@given(data=st.data())
def test_quantize_equals_encode_then_decode_on_the_synthetic_dbc(synthetic, name, data):
    codec = FrameCodec(synthetic.get_message_by_name(name))
    index = data.draw(st.integers(0, len(codec.signals) - 1), label="index")
    x = data.draw(st.floats(min_value=-1e300, max_value=1e300), label="x")
    values = [min(max(0.0, t.minimum), t.maximum) for t in codec.signals]
    values[index] = x
    _, _, out = _roundtrip(codec, values)
    assert codec.quantize(index, x) == out[index]


@pytest.mark.parametrize("x", [math.nan, math.inf], ids=["nan", "inf"])
def test_quantize_of_non_finite_values_equals_encode_then_decode(x):
    codec = FM["AXIS1_VALVE"]
    expected = 0.0 if x != x else 10.0
    assert codec.quantize(codec.signal("Command"), x) == expected


# --- FrameMap errors ---------------------------------------------------------------------------

def _write_default_variant(tmp_path: Path, edit) -> Path:
    path = tmp_path / "variant.dbc"
    path.write_text(edit(DEFAULT_DBC.read_text()))
    return path


def _drop_message(text: str, frame_id: int) -> str:
    """The DBC without message ``frame_id``: its BO_ block and every line naming it."""
    text = re.sub(rf"BO_ {frame_id} \w+:.*?\n\n", "", text, flags=re.S)
    return "\n".join(line for line in text.splitlines()
                     if not re.search(rf"\b(BO_|SG_|VAL_) {frame_id}\b", line)) + "\n"


def test_the_default_map_loads_and_has_the_required_messages():
    for name, signals in REQUIRED.items():
        codec = FM[name]
        for sig in signals:
            codec.signal(sig)


def test_a_missing_required_message_is_a_frame_map_error_naming_it(tmp_path):
    path = _write_default_variant(tmp_path, lambda t: _drop_message(t, 387))
    assert "LOADCELL_FORCE" not in path.read_text()
    with pytest.raises(FrameMapError) as info:
        FrameMap(path)
    assert str(path) in str(info.value)
    assert "message LOADCELL_FORCE is missing" in str(info.value)


def test_missing_heartbeats_are_allowed(tmp_path):
    def edit(text):
        for frame_id in (1793, 1794, 1795):
            text = _drop_message(text, frame_id)
        return text

    fm = FrameMap(_write_default_variant(tmp_path, edit))
    assert fm.heartbeat("AXIS1_HEARTBEAT") is None


def test_a_missing_signal_is_a_frame_map_error_naming_signal_and_file(tmp_path):
    def edit(text):
        return (text.replace("BO_ 513 AXIS1_VALVE: 3 CONTROLLER\n SG_ Command :",
                             "BO_ 513 AXIS1_VALVE: 3 CONTROLLER\n SG_ Setpoint :")
                .replace("CM_ SG_ 513 Command", "CM_ SG_ 513 Setpoint"))

    path = _write_default_variant(tmp_path, edit)
    with pytest.raises(FrameMapError) as info:
        FrameMap(path)
    message = str(info.value)
    assert str(path) in message
    assert "message AXIS1_VALVE has no signal Command" in message
    assert "Setpoint" in message  # and says what it has instead


def test_a_mixed_byte_order_message_in_the_frame_map_is_an_error(tmp_path):
    path = _write_default_variant(tmp_path, lambda t: t.replace(
        "\n\nCM_ \"Frame map",
        MIXED_MESSAGE.format(sender="CONTROLLER", receiver="AXIS1") + "\n\nCM_ \"Frame map", 1))
    with pytest.raises(FrameMapError, match="MIXED mixes byte orders") as info:
        FrameMap(path)
    assert str(path) in str(info.value)


def test_a_non_existent_file_is_a_frame_map_error(tmp_path):
    path = tmp_path / "nope.dbc"
    with pytest.raises(FrameMapError, match="DBC file not found") as info:
        FrameMap(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("content", ["this is not a DBC file\n{[(\n",
                                     "BO_ 128 SYNC: 1 CONTROLLER\n SG_ Counter : x|y@1+\n"],
                         ids=["garbage", "broken-signal"])
def test_a_garbage_file_is_a_frame_map_error(tmp_path, content):
    path = tmp_path / "garbage.dbc"
    path.write_text(content)
    with pytest.raises(FrameMapError, match="not a valid DBC file") as info:
        FrameMap(path)
    assert str(path) in str(info.value)


def test_unknown_signal_lookup_names_what_the_message_has():
    with pytest.raises(FrameMapError, match=r"SYNC has no signal 'Nope' \(has: Counter\)"):
        FM["SYNC"].signal("Nope")
