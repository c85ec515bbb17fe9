"""The cycle's frame work in numba: decode and check every sensor frame of a cycle in one call,
encode both valve frames in another (pure: arrays in, arrays out; no I/O, no clock).

Why: on a shared VM each cycle starts after a sleep with cold caches, and there every distinct
piece of Python the cycle runs costs several µs the first time (docs/performance.md,
``tools/cold_step.py``). Here the receive loop only copies each frame's bytes into a batch
buffer, and one call does what ``CanBackend`` documents: DLC, duplicate, counter (locked to
the SYNC count), DBC range, and the measurement slots.

A frame without a Counter signal (a standard CANopen device's PDO) counts for the SYNC it
follows: it is taken only inside this SYNC's receive window, a frame queued from an earlier
window is late (as with a counter), and a second one in the window withdraws the sensor for
the cycle (LATE: one of the two answered an earlier SYNC, and nothing tells which). A stale
device that repeats its values is then the frozen-value checks' to find (ehs_rt/safety).

The tables come from ``drivers.codec.FrameCodec`` (:func:`frame_table`), so the DBC stays
the one source of the layout, and the results are those of ``FrameCodec.decode`` /
``encode`` bit for bit (tests/test_fuzz.py checks both against it on random layouts and
values). Raw values are int64 and exact in float64: a hot-path signal may have at most
:data:`MAX_BITS` bits.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ehs_rt import hal, signals
from ehs_rt.drivers.codec import FrameMapError

MAX_BITS = 53  # float64 holds every integer up to 2**53 exactly, as the Python codec's ints
BATCH_FRAMES = 32  # frames one call takes; a receive loop with more calls again
FRAME_BYTES = 16  # per batch frame: [0] sensor index | DRAINED, [1] DLC ok, [8:16] data
DRAINED = 0x80  # the frame was queued from an earlier cycle: late, only its counter counts

# The table ``tab[j]`` of frame j (float64; integers are exact): row 0 describes the frame,
# row 1 + i its signal i. One array, so that a call has few arguments: on a cold cache each
# argument costs.
F_NSIG, F_DLC, F_BIG, F_COUNTER, F_COMMAND = 0, 1, 2, 3, 4  # row 0 (F_COMMAND: valves)
S_SHIFT, S_LEN, S_SIGNED, S_SLOT, S_RMIN, S_RMAX, S_SCALE, S_OFFSET = range(8)  # rows 1..
N_COLUMNS = 8
# Per sensor state (``st``): the last counter received, a frame taken this cycle, a frame
# came late this cycle, the counter offset to the SYNC count (-1: not learnt), the counter
# of the last frame taken and the SYNC count it was taken at, a second frame with a taken
# frame's counter came this cycle (a second source on the ID).
ST_LAST, ST_ARRIVED, ST_LATE, ST_OFFSET, ST_TAKEN, ST_TAKEN_SYNC, ST_SOURCES = range(7)
N_ST = 7
WITHDRAWN = 2  # ST_SOURCES of a counterless sensor with two frames in one window
# Reject causes (``rej``, cumulative counts), in FrameStats.rejected_by_cause's words.
# "duplicate": a second frame in the window with another SYNC's counter (a late one);
# "duplicate_source": a second frame with the counter of the frame taken for that SYNC.
REJECT_CAUSES = ("late", "counter_repeat", "counter_jump", "out_of_range", "duplicate",
                 "wrong_dlc", "duplicate_source")
R_LATE, R_REPEAT, R_JUMP, R_RANGE, R_DUPLICATE, R_DLC, R_SOURCE = range(len(REJECT_CAUSES))
# What accept_frames returns, besides the bit set of the sensors that have a frame taken.
CONTROL_OK = 1 << 8  # every signal the controller needs is valid
REJECTED = 1 << 9  # this call rejected a frame (rej changed)
_VALUES, _RX, _REJECTED = hal.ROW_VALUES, hal.ROW_RX_TIME_S, hal.ROW_REJECTED_VALUE
_COUNTER, _STATUS = hal.ROW_COUNTER, hal.ROW_STATUS


def frame_table(codecs: list, slots: list[dict[int, int]] | None = None) -> np.ndarray:
    """``tab`` for these frames: ``codecs[j]`` is frame j's FrameCodec, ``slots[j]`` maps its
    signal indices to measurement slots (signals not in it are decoded but go nowhere)."""
    slots = slots if slots is not None else [{} for _ in codecs]
    n_sig = max(len(c.signals) for c in codecs)
    tab = np.zeros((len(codecs), 1 + n_sig, N_COLUMNS))
    for j, codec in enumerate(codecs):
        tab[j, 0, :5] = (len(codec.signals), codec.dlc, codec.big_endian,
                         codec.index.get("Counter", -1), codec.index.get("Command", -1))
        for i, s in enumerate(codec.signals):
            if s.length_bits > MAX_BITS:
                raise FrameMapError(f"signal {s.name} of {codec.name} has {s.length_bits} "
                                    f"bits; the cycle's frames take at most {MAX_BITS}")
            tab[j, 1 + i] = (s.shift, s.length_bits, s.signed, slots[j].get(i, -1), s.raw_min,
                             s.raw_max, s.scale, s.offset)
    return tab


def new_state(n_sensors: int) -> np.ndarray:
    st = np.zeros((n_sensors, N_ST), dtype=np.int64)
    st[:, ST_LAST] = -1
    st[:, ST_OFFSET] = -1
    st[:, ST_TAKEN] = -1
    return st


@njit(cache=True)
def _frame_int(tab, j, frame) -> np.uint64:
    """The frame's data bytes (frame[8:8 + dlc]) as one integer in the frame's byte order."""
    dlc = int(tab[j, 0, F_DLC])
    big = tab[j, 0, F_BIG] != 0.0
    v = np.uint64(0)
    for b in range(dlc):
        shift = 8 * (dlc - 1 - b) if big else 8 * b
        v |= np.uint64(frame[8 + b]) << np.uint64(shift)
    return v


@njit(cache=True)
def _raw_of(tab, j, i, v) -> int:
    """Signal i's raw integer in the frame integer v (sign-extended when signed)."""
    sig = tab[j, 1 + i]
    length = int(sig[S_LEN])
    mask = (np.uint64(1) << np.uint64(length)) - np.uint64(1)
    raw = np.int64((v >> np.uint64(int(sig[S_SHIFT]))) & mask)
    if sig[S_SIGNED] != 0.0 and raw >= (np.int64(1) << (length - 1)):
        raw -= np.int64(1) << length
    return raw


@njit(cache=True)
def _value(tab, j, i, v) -> float:
    """Signal i's physical value in the frame integer v."""
    return float(_raw_of(tab, j, i, v)) * tab[j, 1 + i, S_SCALE] + tab[j, 1 + i, S_OFFSET]


@njit(cache=True)
def _out_of_range(tab, j, v) -> int:
    """The bit set of frame j's signals whose raw value in v is outside the DBC range."""
    flags = 0
    for i in range(int(tab[j, 0, F_NSIG])):
        raw = _raw_of(tab, j, i, v)
        if raw < tab[j, 1 + i, S_RMIN] or raw > tab[j, 1 + i, S_RMAX]:
            flags |= 1 << i
    return flags


@njit(cache=True)
def decode(tab, j, frame, out) -> int:
    """Frame j's physical values into out[0:n] (as FrameCodec.decode); the bit set of raw
    values out of range. accept_frames works with the same pieces."""
    v = _frame_int(tab, j, frame)
    for i in range(int(tab[j, 0, F_NSIG])):
        out[i] = _value(tab, j, i, v)
    return _out_of_range(tab, j, v)


@njit(cache=True)
def _set_status(tab, j, status, code) -> None:
    for i in range(int(tab[j, 0, F_NSIG])):
        slot = int(tab[j, 1 + i, S_SLOT])
        if slot >= 0 and status[slot] != signals.OK:  # a frame already taken stays taken
            status[slot] = code


@njit(cache=True)
def accept_frames(tab, st, rej, frames, times_s, n, first, syncs, active, mf, mi,
                  valid) -> int:
    """Take frames[0:n] in order into the measurements (``mf``, ``mi``, ``valid``: the
    blocks of ehs_rt.hal.Measurements); ``first``: the cycle's first call (the measurements
    and the per-cycle state are cleared). ``syncs``: SYNCs sent so far; ``active``: the
    backend is cycling (otherwise a counter that does not follow re-learns the offset).
    Returns the bit set of sensors with a frame taken, | CONTROL_OK, | REJECTED.

    A sensor sends one frame per SYNC. A second frame with the counter of the one taken
    for that SYNC (in this window, or drained from the last one's) means a second sender
    on the ID: the sensor's signals are DUPLICATE_SOURCE for the whole cycle, whichever
    frame came first, and none of them is used."""
    n_sensors = tab.shape[0]
    status = mi[_STATUS]
    if first:
        for slot in range(valid.shape[0]):
            mf[_VALUES, slot] = np.nan
            mf[_RX, slot] = np.nan
            mi[_COUNTER, slot] = -1
            status[slot] = signals.MISSING
            valid[slot] = False
        for j in range(n_sensors):
            st[j, ST_ARRIVED] = 0
            st[j, ST_LATE] = 0
            st[j, ST_SOURCES] = 0
    rejected = 0
    for k in range(n):
        frame = frames[k]
        j = frame[0] & 0x7F
        nsig = int(tab[j, 0, F_NSIG])
        dlc_ok = frame[1] != 0
        counted = tab[j, 0, F_COUNTER] >= 0.0
        if frame[0] & DRAINED:
            rejected = REJECTED
            if dlc_ok and counted:
                c = _counter(_value(tab, j, int(tab[j, 0, F_COUNTER]),
                                    _frame_int(tab, j, frame)))
                # Queued since the last window: the last SYNC's frame was taken, so a
                # second one with its counter came from another sender.
                if c == st[j, ST_TAKEN] and syncs - st[j, ST_TAKEN_SYNC] <= 1:
                    rej[R_SOURCE] += 1
                    st[j, ST_SOURCES] = 1
                    continue
                st[j, ST_LAST] = c  # its counter: a frame that repeats it is a stale one
            rej[R_LATE] += 1
            st[j, ST_LATE] = 1
            continue
        if not dlc_ok:
            rej[R_DLC] += 1
            rejected = REJECTED
            _set_status(tab, j, status, signals.WRONG_DLC)
            continue
        v = _frame_int(tab, j, frame)
        if not counted:
            if st[j, ST_ARRIVED] or st[j, ST_SOURCES]:
                rej[R_DUPLICATE] += 1
                rejected = REJECTED
                st[j, ST_SOURCES] = WITHDRAWN
                continue
            c = syncs & 0xFF  # recorded as its counter: the SYNC it counts for
        else:
            c = _counter(_value(tab, j, int(tab[j, 0, F_COUNTER]), v))
            if st[j, ST_ARRIVED]:
                rejected = REJECTED
                if c == st[j, ST_TAKEN]:
                    rej[R_SOURCE] += 1
                    st[j, ST_SOURCES] = 1
                else:
                    rej[R_DUPLICATE] += 1
                continue
            last = st[j, ST_LAST]
            st[j, ST_LAST] = c
            offset = st[j, ST_OFFSET]
            expected = (syncs + offset) & 0xFF
            if offset < 0:
                st[j, ST_OFFSET] = (c - syncs) & 0xFF  # the first frame: learn the offset
            elif c == expected:
                pass
            elif c == last:
                rej[R_REPEAT] += 1
                rejected = REJECTED
                _set_status(tab, j, status, signals.STALE)
                continue
            elif not active:
                st[j, ST_OFFSET] = (c - syncs) & 0xFF
            elif 0 < ((expected - c) & 0xFF) < 128:
                # Behind: sampled on an earlier SYNC; the offset stays, so a sensor that stays
                # behind stays rejected.
                rej[R_LATE] += 1
                rejected = REJECTED
                st[j, ST_LATE] = 1
                _set_status(tab, j, status, signals.LATE)
                continue
            else:
                # Ahead: frames were lost; this one is taken from the next cycle on.
                rej[R_JUMP] += 1
                rejected = REJECTED
                st[j, ST_OFFSET] = (c - syncs) & 0xFF
                _set_status(tab, j, status, signals.COUNTER_JUMP)
                continue
        if _out_of_range(tab, j, v):
            rej[R_RANGE] += 1
            rejected = REJECTED
            _set_status(tab, j, status, signals.OUT_OF_RANGE)
            for i in range(nsig):
                slot = int(tab[j, 1 + i, S_SLOT])
                if slot >= 0:
                    mf[_REJECTED, slot] = _value(tab, j, i, v)
            continue
        _take(tab, j, st, v, c, syncs, times_s[k], mf, mi, valid, status)
    taken = 0
    for j in range(n_sensors):
        if st[j, ST_SOURCES]:  # nothing more to wait for: none of its frames is used
            taken |= 1 << j
            code = signals.LATE if st[j, ST_SOURCES] == WITHDRAWN else signals.DUPLICATE_SOURCE
            for i in range(int(tab[j, 0, F_NSIG])):
                slot = int(tab[j, 1 + i, S_SLOT])
                if slot >= 0:
                    mf[_VALUES, slot] = np.nan
                    mf[_RX, slot] = np.nan
                    mi[_COUNTER, slot] = -1
                    valid[slot] = False
                    status[slot] = code
        elif st[j, ST_ARRIVED]:
            taken |= 1 << j
        elif st[j, ST_LATE]:  # no frame this cycle, but the last one came after its window
            for i in range(int(tab[j, 0, F_NSIG])):
                slot = int(tab[j, 1 + i, S_SLOT])
                if slot >= 0 and status[slot] == signals.MISSING:
                    status[slot] = signals.LATE
    control_ok = CONTROL_OK
    for slot in range(signals.N_CONTROL):
        if not valid[slot]:
            control_ok = 0
    return taken | control_ok | rejected


@njit(cache=True)
def _take(tab, j, st, v, c, syncs, time_s, mf, mi, valid, status) -> None:
    """Frame j (its integer v, counter c) taken as this SYNC's: its values into the slots.
    A frame without a counter is recorded with the SYNC count's low byte as its counter."""
    st[j, ST_ARRIVED] = 1
    st[j, ST_TAKEN] = c
    st[j, ST_TAKEN_SYNC] = syncs
    for i in range(int(tab[j, 0, F_NSIG])):
        slot = int(tab[j, 1 + i, S_SLOT])
        if slot >= 0:
            mf[_VALUES, slot] = _value(tab, j, i, v)
            mf[_RX, slot] = time_s
            mi[_COUNTER, slot] = c
            valid[slot] = True
            status[slot] = signals.OK


@njit(cache=True)
def _counter(value: float) -> int:
    # The counter as Python's int(value) gives it; a value no 8-bit counter has is kept
    # within int64, where it matches nothing.
    if not (-4.0e18 < value < 4.0e18):
        return -(1 << 62)
    return np.int64(value)


@njit(cache=True)
def _raw_for(tab, j, i, x) -> tuple:
    """The raw integer for physical x, saturated to the signal's range, and whether it had
    to be (FrameCodec.encode's rules; NaN encodes as the in-range value closest to 0)."""
    sig = tab[j, 1 + i]
    rmin = sig[S_RMIN]
    rmax = sig[S_RMAX]
    if x != x:
        z = np.rint(-sig[S_OFFSET] / sig[S_SCALE])
        return np.int64(min(max(z, rmin), rmax)), True
    r = (x - sig[S_OFFSET]) / sig[S_SCALE]
    if rmin <= r <= rmax:
        return np.int64(np.rint(r)), False
    if r < rmin - 0.5:
        return np.int64(rmin), True
    if r > rmax + 0.5:
        return np.int64(rmax), True
    raw = np.rint(r)
    if raw < rmin:
        return np.int64(rmin), True
    if raw > rmax:
        return np.int64(rmax), True
    return np.int64(raw), False


@njit(cache=True)
def encode(tab, j, values, out) -> int:
    """Frame j from values[0:n] into out[0:dlc] (as FrameCodec.encode); the bit set of the
    signals it saturated."""
    v = np.uint64(0)
    flags = 0
    for i in range(int(tab[j, 0, F_NSIG])):
        raw, saturated = _raw_for(tab, j, i, values[i])
        if saturated:
            flags |= 1 << i
        mask = (np.int64(1) << int(tab[j, 1 + i, S_LEN])) - 1
        v |= np.uint64(raw & mask) << np.uint64(int(tab[j, 1 + i, S_SHIFT]))
    dlc = int(tab[j, 0, F_DLC])
    big = tab[j, 0, F_BIG] != 0.0
    for b in range(dlc):
        shift = 8 * (dlc - 1 - b) if big else 8 * b
        out[b] = (v >> np.uint64(shift)) & np.uint64(0xFF)
    return flags


@njit(cache=True)
def encode_valves(tab, values, valve_v, counter, out0, out1) -> int:
    """Both valve frames: command ``valve_v[j]`` and ``counter`` into frame j's values
    ``values[j]``, encoded into out0 and out1. The number of frames with a saturated
    signal."""
    saturated = 0
    for j in range(2):
        values[j, int(tab[j, 0, F_COMMAND])] = valve_v[j]
        if tab[j, 0, F_COUNTER] >= 0.0:  # a CiA 408 set-point RPDO carries none
            values[j, int(tab[j, 0, F_COUNTER])] = counter
        if encode(tab, j, values[j], out0 if j == 0 else out1):
            saturated += 1
    return saturated
