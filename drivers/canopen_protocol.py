"""CANopen's vocabulary shared by the controller's side and the simulated devices.

CiA 301 (communication) and CiA 408 (fluid power: the valve amplifier's device state
machine) as constants, and the two pieces the controller runs every cycle, cheaply and with
nothing from a library: its own :class:`HeartbeatProducer` and :func:`decode_emcy`.
``canopen`` (the package) serves SDO, NMT commands and EDS parsing at bring-up
(:mod:`ehs_rt.drivers.canopen_bringup`) and in the simulated devices
(:mod:`ehs_rt.drivers.canopen_device`); none of it is in the 200 Hz path.
"""

from __future__ import annotations

import math
import struct

import can

# --- CiA 301 COB-IDs (pre-defined connection set) -------------------------------------------
NMT_COB_ID = 0x000
EMCY_BASE = 0x080
SDO_TX_BASE = 0x580  # server -> client (the device answers on it)
SDO_RX_BASE = 0x600  # client -> server
HEARTBEAT_BASE = 0x700
MIN_NODE_ID, MAX_NODE_ID = 1, 127
# Float slack when comparing times built from sums of periods (as simnode's).
TIME_EPS_S = 1e-9

# --- NMT ----------------------------------------------------------------------------------
NMT_BOOTUP = 0x00  # the boot-up message's one byte (state INITIALISING, left at once)
NMT_STOPPED = 0x04
NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F
NMT_STATE_NAMES = {NMT_BOOTUP: "INITIALISING", NMT_STOPPED: "STOPPED",
                   NMT_OPERATIONAL: "OPERATIONAL", NMT_PRE_OPERATIONAL: "PRE-OPERATIONAL"}
NMT_START = 0x01
NMT_STOP = 0x02
NMT_ENTER_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82

# struct formats of the objects CiA 301 and 408 type (UNSIGNED16, UNSIGNED32, INTEGER16)
FMT_U16, FMT_U32, FMT_I16 = "<H", "<L", "<h"

# --- CiA 301 objects ----------------------------------------------------------------------
OBJ_DEVICE_TYPE = 0x1000
OBJ_ERROR_REGISTER = 0x1001
OBJ_CONSUMER_HEARTBEAT = 0x1016
OBJ_PRODUCER_HEARTBEAT = 0x1017
OBJ_IDENTITY = 0x1018
IDENTITY_FIELDS = ((1, "vendor_id"), (2, "product_code"), (3, "revision"), (4, "serial"))
# PDO parameters: communication 0x1400.. (RPDO), 0x1800.. (TPDO); mapping 0x200 above each.
PDO_PARAMETERS = range(0x1400, 0x1C00)
PDO_INVALID = 0x80000000  # COB-ID bit 31: the PDO does not exist (may be reconfigured)


def is_pdo_mapping(index: int) -> bool:
    """0x1600..0x17FF (RPDO) or 0x1A00..0x1BFF (TPDO) mapping parameters."""
    return 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00


# Error register (0x1001) bits a simulated device sets with its EMCY.
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_COMMUNICATION = 0x10

# --- CiA 408 device control ---------------------------------------------------------------
OBJ_CONTROLWORD = 0x6040
OBJ_STATUSWORD = 0x6041
OBJ_SETPOINT = 0x6300  # sub 1: the spool position set-point
SETPOINT_SUBINDEX = 1
# Controlword bits (CiA 408): D, H, M enable the states DISABLED, HOLD and ACTIVE, each only
# with the ones below it set; R (rising edge) resets a fault. The statusword's low nibble
# R M H D acknowledges them (R there: ready, no fault).
CW_DISABLE = 0x0001  # D
CW_HOLD = 0x0002  # H
CW_ACTIVE = 0x0004  # M: device mode active
CW_RESET_FAULT = 0x0008  # R
CONTROLWORD_DISABLED = CW_DISABLE  # MHD = 001: the fail-safe spool
CONTROLWORD_HOLD = CW_DISABLE | CW_HOLD  # MHD = 011: the hold set-point
CONTROLWORD_ACTIVE = CW_DISABLE | CW_HOLD | CW_ACTIVE  # MHD = 111: set-points from the bus
STATUS_MASK = 0x000F
STATUS_READY = 0x0008
# Statusword RMHD -> state. NOT_READY and FAULT_INIT share 0000.
DSM_NOT_READY = 0b0000
DSM_INIT = 0b1000
DSM_DISABLED = 0b1001
DSM_HOLD = 0b1011
DSM_ACTIVE = 0b1111
DSM_FAULT_DISABLED = 0b0001
DSM_FAULT_HOLD = 0b0011
DSM_FAULT_REACTION = 0b0111
DSM_STATE_NAMES = {DSM_NOT_READY: "NOT_READY/FAULT_INIT", DSM_INIT: "INIT",
                   DSM_DISABLED: "DISABLED", DSM_HOLD: "HOLD", DSM_ACTIVE: "ACTIVE",
                   DSM_FAULT_DISABLED: "FAULT_DISABLED", DSM_FAULT_HOLD: "FAULT_HOLD",
                   DSM_FAULT_REACTION: "FAULT_REACTION"}

# CiA profiles by the device type's low 16 bits (0x1000).
PROFILE_NAMES = {301: "CiA 301 (no profile)", 401: "CiA 401 I/O", 402: "CiA 402 drive",
                 404: "CiA 404 measuring device", 406: "CiA 406 encoder",
                 408: "CiA 408 fluid power"}


def profile_of(device_type: int) -> int:
    """The CiA profile number of a device type (0x1000's low 16 bits): 408 for 0x00000198."""
    return device_type & 0xFFFF


def describe_device_type(device_type: int) -> str:
    """``0x00000198 (CiA 408 fluid power)``."""
    profile = profile_of(device_type)
    return f"0x{device_type:08X} ({PROFILE_NAMES.get(profile, f'profile {profile}')})"


def dsm_state(statusword: int) -> int:
    """The CiA 408 state a statusword shows (one of the DSM_* values)."""
    return statusword & STATUS_MASK


def describe_statusword(statusword: int) -> str:
    """``ACTIVE (statusword 0x000F)``."""
    name = DSM_STATE_NAMES.get(dsm_state(statusword), "an undefined state")
    return f"{name} (statusword 0x{statusword:04X})"


# --- EMCY ---------------------------------------------------------------------------------
EMCY_STRUCT = struct.Struct("<HB5s")  # error code, error register, manufacturer data
EMCY_ERROR_RESET = 0x0000
EMCY_HEARTBEAT = 0x8130
# CiA 301's generic error codes: an exact code first, then its class by the code's
# leading digits. A device's own codes are in its manual: the meaning names the class.
_EMCY_CODES = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x8100: "communication",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard error or heartbeat error",
    0x8140: "recovered from bus-off",
    0x8150: "CAN-ID collision",
    0x8200: "protocol error",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8230: "DAM MPDO not processed, destination object not available",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO time-out",
}
_EMCY_CLASSES = (  # (mask, value, meaning), the first match wins
    (0xFF00, 0xFF00, "device specific"),
    (0xFF00, 0x8100, "monitoring: communication"),
    (0xFF00, 0x8200, "monitoring: protocol error"),
    (0xF000, 0x8000, "monitoring"),
    (0xF000, 0x2000, "current"),
    (0xF000, 0x3000, "voltage"),
    (0xF000, 0x4000, "temperature"),
    (0xF000, 0x5000, "device hardware"),
    (0xF000, 0x6000, "device software"),
    (0xF000, 0x7000, "additional modules"),
    (0xF000, 0x9000, "external error"),
    (0xF000, 0xF000, "additional functions"),
    (0xF000, 0x1000, "generic error"),
)


def emcy_meaning(code: int) -> str:
    """CiA 301's meaning of an EMCY error code: ``0x8130`` -> "life guard error or
    heartbeat error", ``0x2310`` -> "current"."""
    exact = _EMCY_CODES.get(code)
    if exact is not None:
        return exact
    for mask, value, meaning in _EMCY_CLASSES:
        if code & mask == value:
            return meaning
    return "not a CiA 301 error code"


def decode_emcy(msg: can.Message) -> tuple[int, int, str] | None:
    """(node, error code, CiA 301 meaning) of an EMCY frame (0x081..0x0FF, 8 bytes), or None
    when ``msg`` is not one (the SYNC 0x080 shares the base: it is not an EMCY)."""
    cob_id = msg.arbitration_id
    node = cob_id - EMCY_BASE
    if (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame
            or not MIN_NODE_ID <= node <= MAX_NODE_ID or len(msg.data) != EMCY_STRUCT.size):
        return None
    code = msg.data[0] | msg.data[1] << 8
    return node, code, emcy_meaning(code)


def emcy_frame(node_id: int, code: int, error_register: int,
               manufacturer: bytes = b"") -> can.Message:
    """An EMCY frame as a device sends it."""
    return can.Message(arbitration_id=EMCY_BASE + node_id, is_extended_id=False,
                       data=EMCY_STRUCT.pack(code, error_register, manufacturer))


# --- heartbeats ---------------------------------------------------------------------------
def heartbeat_state(msg: can.Message) -> tuple[int, int] | None:
    """(node, NMT state) of a heartbeat or boot-up frame (0x701..0x77F, 1 byte), or None."""
    node = msg.arbitration_id - HEARTBEAT_BASE
    if (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame
            or not MIN_NODE_ID <= node <= MAX_NODE_ID or len(msg.data) != 1):
        return None
    return node, msg.data[0] & 0x7F


def consumer_entry(producer_node_id: int, time_ms: int) -> int:
    """A consumer heartbeat time entry (0x1016 sub n): the producer's node ID in bits
    16..23, its timeout in ms in bits 0..15."""
    if not MIN_NODE_ID <= producer_node_id <= MAX_NODE_ID:
        raise ValueError(f"a heartbeat producer's node ID is 1..127, got {producer_node_id}")
    if not 0 <= time_ms <= 0xFFFF:
        raise ValueError(f"a heartbeat time is 0..65535 ms, got {time_ms}")
    return producer_node_id << 16 | time_ms


class HeartbeatProducer:
    """The controller's own heartbeat: ``due(now_s)`` once a cycle gives the frame to send
    when one is due (else None). One preallocated frame; its state byte is the NMT state
    the controller reports (OPERATIONAL while it controls, PRE-OPERATIONAL otherwise).

    After a stall the missed heartbeats are skipped, not sent in a burst: the next one is
    due a period after the one sent late."""

    __slots__ = ("_msg", "_next_s", "node_id", "period_s")

    def __init__(self, node_id: int, period_s: float, state: int = NMT_PRE_OPERATIONAL):
        if not MIN_NODE_ID <= node_id <= MAX_NODE_ID:
            raise ValueError(f"the controller's node ID is 1..127, got {node_id}")
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"the heartbeat period must be > 0 s, got {period_s!r}")
        self.node_id = node_id
        self.period_s = float(period_s)
        self._msg = can.Message(arbitration_id=HEARTBEAT_BASE + node_id, is_extended_id=False,
                                data=bytearray([state]))
        self._next_s = -math.inf  # the first call sends at once

    @property
    def state(self) -> int:
        return self._msg.data[0]

    @state.setter
    def state(self, value: int) -> None:
        self._msg.data[0] = value

    def due(self, now_s: float) -> can.Message | None:
        if now_s + TIME_EPS_S < self._next_s:
            return None
        # A late call skips what it missed: the schedule restarts from now.
        next_s = self._next_s + self.period_s
        self._next_s = next_s if next_s > now_s + TIME_EPS_S else now_s + self.period_s
        return self._msg
