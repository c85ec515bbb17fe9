"""Bus load of the frame map (drivers/busload.py), counted as can-utils' canbusload does."""

from __future__ import annotations

import cantools
import pytest

from ehs_rt.drivers.busload import bus_load, frame_bits_worst_case
from ehs_rt.drivers.codec import DEFAULT_DBC, FrameMap


def _worst_case_by_hand(n: int, extended: bool) -> int:
    """A classical frame bit by bit, stuffing every 4 bits of the stuffed region at worst."""
    header = 1 + 11 + 1 + 1 + 1 + 4 if not extended else 1 + 11 + 1 + 1 + 18 + 1 + 2 + 4
    stuffed_region = header + 8 * n + 15  # SOF .. CRC
    stuff_bits = (stuffed_region - 1) // 4
    tail = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, inter-frame space
    return stuffed_region + stuff_bits + tail


@pytest.mark.parametrize("n", range(9))
def test_frame_bits_match_canbusload_worst_case(n):
    # can-utils canframelen.c, CFL_WORSTCASE: (eff ? 80 : 55) + len * 10.
    assert frame_bits_worst_case(n) == 55 + 10 * n == _worst_case_by_hand(n, False)
    assert frame_bits_worst_case(n, extended=True) == 80 + 10 * n == _worst_case_by_hand(n, True)


def test_frame_bits_a_few_by_hand():
    assert frame_bits_worst_case(0) == 55  # a SYNC without data
    assert frame_bits_worst_case(1) == 65
    assert frame_bits_worst_case(8) == 135
    assert frame_bits_worst_case(0, extended=True) == 80
    assert frame_bits_worst_case(8, extended=True) == 160


@pytest.mark.parametrize("dlc", [-1, 9, 64])
def test_dlc_outside_classical_can_raises(dlc):
    with pytest.raises(ValueError, match=r"0\.\.8"):
        frame_bits_worst_case(dlc)


def _dlcs() -> dict[str, int]:
    db = cantools.database.load_file(str(DEFAULT_DBC))
    return {m.name: m.length for m in db.messages}


CYCLE = ("SYNC", "AXIS1_POSITION", "AXIS2_POSITION", "AXIS1_PRESSURE", "AXIS2_PRESSURE",
         "LOADCELL_FORCE", "AXIS1_VALVE", "AXIS2_VALVE")
HEARTBEATS = ("AXIS1_HEARTBEAT", "AXIS2_HEARTBEAT", "LOADCELL_HEARTBEAT")


def test_default_map_at_200_hz_on_500_kbit_s_is_under_30_percent():
    dlc = _dlcs()
    # By hand: every frame of the default map has an 11-bit ID: 55 + 10 n bits.
    per_cycle = sum(55 + 10 * dlc[name] for name in CYCLE)
    heartbeat_bits = sum(55 + 10 * dlc[name] for name in HEARTBEATS)
    assert per_cycle == 65 + 3 * 95 + 2 * 105 + 2 * 85 == 730
    assert heartbeat_bits == 3 * 65
    expected_bits_s = per_cycle * 200 + heartbeat_bits / 0.1  # 146000 + 1950
    expected_percent = 100 * expected_bits_s / 500_000

    frame_map = FrameMap()
    # The heartbeat period is the DBC's GenMsgCycleTime: 100 ms.
    assert all(frame_map[name].cycle_time_s == 0.1 for name in HEARTBEATS)
    load = bus_load(frame_map, 200, 500_000)
    assert load.bits_per_cycle == per_cycle
    assert load.heartbeat_bits_per_s == pytest.approx(heartbeat_bits / 0.1)
    assert load.bits_per_s == pytest.approx(expected_bits_s)
    assert load.percent == pytest.approx(expected_percent) == pytest.approx(29.59)
    assert load.percent < 30  # the requirement


def test_1_khz_needs_1_mbit_s():
    load_500k = bus_load(FrameMap(), 1000, 500_000)
    load_1m = bus_load(FrameMap(), 1000, 1_000_000)
    assert load_500k.percent == pytest.approx(100 * (730 * 1000 + 1950) / 500_000)  # 146.39 %
    assert load_500k.percent > 100
    assert load_1m.percent == pytest.approx(73.195)


def _variant(tmp_path, edit) -> FrameMap:
    path = tmp_path / "variant.dbc"
    path.write_text(edit(DEFAULT_DBC.read_text()))
    return FrameMap(path)


def test_sync_without_counter_is_a_dlc_0_frame(tmp_path):
    # The DBC decides: a SYNC of DLC 0 carries no counter.
    without = _variant(tmp_path, lambda t: t.replace(
        'BO_ 128 SYNC: 1 CONTROLLER\n SG_ Counter : 0|8@1+ (1,0) [0|255] "" AXIS1,AXIS2,LOADCELL\n',
        "BO_ 128 SYNC: 0 CONTROLLER\n").replace('CM_ SG_ 128 Counter "Increments by one per '
                                                'SYNC, wrapping 255 -> 0.";\n', ""))
    assert without["SYNC"].dlc == 0
    with_counter = bus_load(FrameMap(), 200, 500_000)
    assert with_counter.bits_per_cycle - bus_load(without, 200, 500_000).bits_per_cycle == 10
    assert bus_load(without, 200, 500_000).bits_per_cycle == 720


def test_a_map_without_heartbeats_adds_nothing(tmp_path):
    def drop_heartbeats(text: str) -> str:
        kept = [line for line in text.splitlines()
                if not any(f" {i}" in line and ("BO_ " in line or "BA_ " in line
                                                 or "VAL_ " in line or "CM_ BO_" in line)
                           for i in (1793, 1794, 1795))
                and not line.startswith(" SG_ State")]
        return "\n".join(kept) + "\n"

    frame_map = _variant(tmp_path, drop_heartbeats)
    assert not any(name in frame_map.by_name for name in HEARTBEATS)
    load = bus_load(frame_map, 200, 500_000)
    assert load.heartbeat_bits_per_s == 0.0
    assert load.bits_per_s == 730 * 200
    assert load.percent == pytest.approx(29.2)
