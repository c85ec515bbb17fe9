"""Bus load of the frame map, counted as can-utils' canbusload counts it.

canbusload's default (CFL_WORSTCASE in can-utils' canframelen.h) charges a classical frame
with n data bytes 55 + 10 n bits for an 11-bit ID and 80 + 10 n bits for a 29-bit ID: the
frame with its worst-case stuff bits and the 3-bit inter-frame space.
"""

from __future__ import annotations

from dataclasses import dataclass

from ehs_rt.drivers.codec import SENSOR_FRAMES, VALVE_FRAMES, FrameCodec, FrameMap


def frame_bits_worst_case(dlc: int, extended: bool = False) -> int:
    """Bits on the wire for one classical CAN frame of ``dlc`` bytes, worst-case stuffing."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"a classical CAN frame carries 0..8 bytes, not {dlc}")
    return (80 if extended else 55) + 10 * dlc


@dataclass(frozen=True)
class BusLoad:
    bits_per_cycle: int
    heartbeat_bits_per_s: float
    bits_per_s: float
    bitrate_bit_s: float

    @property
    def percent(self) -> float:
        return 100.0 * self.bits_per_s / self.bitrate_bit_s


def _bits(codec: FrameCodec) -> int:
    return frame_bits_worst_case(codec.dlc, codec.is_extended)


def bus_load(frame_map: FrameMap, rate_hz: float, bitrate_bit_s: float) -> BusLoad:
    """Load of one control cycle per period (SYNC, sensor frames, valve frames) plus the
    heartbeats of every node at their DBC period (GenMsgCycleTime), as a share of the
    bitrate."""
    per_cycle = sum(_bits(frame_map[n]) for n in ("SYNC", *SENSOR_FRAMES, *VALVE_FRAMES))
    heartbeat = sum(_bits(frame_map[n]) / frame_map[n].cycle_time_s
                    for n in frame_map.heartbeats)
    return BusLoad(bits_per_cycle=per_cycle, heartbeat_bits_per_s=heartbeat,
                   bits_per_s=per_cycle * rate_hz + heartbeat, bitrate_bit_s=bitrate_bit_s)
