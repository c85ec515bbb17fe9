"""The cycle's frame work in numba: decode and check every sensor frame of a cycle in one call,
encode both valve frames in another (pure: arrays in, arrays out; no I/O, no clock).

Why: on a shared VM each cycle starts after a sleep with cold caches, and there every distinct
piece of Python code the cycle runs costs 10-20 µs the first time (docs/performance.md):
decoding five frames one by one in Python took 43 µs after a 5 ms sleep and 6 µs back to
back. Here the receive loop only copies each frame's bytes into a batch buffer and one call
does what ``CanBackend`` documents: DLC, duplicate, counter (locked to the SYNC count), DBC
range, and the measurement slots.

The tables come from ``drivers.codec.FrameCodec`` (:func:`sensor_tables`,
:func:`encode_tables`), so the DBC stays the one source of the layout, and the results are
those of ``FrameCodec.decode`` / ``encode`` bit for bit (tests/test_fuzz.py checks both
against it on random layouts and values). Raw values are int64 and exact in float64: a
hot-path signal may have at most :data:`MAX_BITS` bits.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ehs_rt import hal

MAX_BITS = 53  # float64 holds every integer up to 2**53 exactly, as the Python codec's ints
BATCH_FRAMES = 32  # frames one call takes; a receive loop with more calls again
FRAME_BYTES = 16  # per batch frame: [0] sensor index | DRAINED, [1] DLC ok, [8:16] data
DRAINED = 0x80  # the frame was queued from an earlier cycle: late, only its counter counts

# Per frame (int table ``fi``).
F_NSIG, F_DLC, F_BIG, F_COUNTER = 0, 1, 2, 3
N_FI = 4
# Per signal (int table ``si``).
S_SHIFT, S_LEN, S_SIGNED, S_SLOT, S_RMIN, S_RMAX = 0, 1, 2, 3, 4, 5
N_SI = 6
# Per signal (float table ``sf``).
S_SCALE, S_OFFSET = 0, 1
N_SF = 2
# Per sensor state (``st``): the last counter received, a frame taken this cycle, a frame
# came late this cycle, the counter offset to the SYNC count (-1: not learnt).
ST_LAST, ST_ARRIVED, ST_LATE, ST_OFFSET = 0, 1, 2, 3
N_ST = 4
# Reject causes (``rej``, cumulative counts), in FrameStats.rejected_by_cause's words.
REJECT_CAUSES = ("late", "counter_repeat", "counter_jump", "out_of_range", "duplicate",
                 "wrong_dlc")
R_LATE, R_REPEAT, R_JUMP, R_RANGE, R_DUPLICATE, R_DLC = range(len(REJECT_CAUSES))
# What accept_frames returns, besides the bit set of the sensors that have a frame taken.
CONTROL_OK = 1 << 8  # every signal the controller needs is valid
REJECTED = 1 << 9  # this call rejected a frame (rej changed)


def sensor_tables(codecs: list, slots: list[dict[int, int]]) -> tuple[np.ndarray, ...]:
    """``fi``, ``si``, ``sf`` for the sensor frames: ``codecs[j]`` is frame j's FrameCodec,
    ``slots[j]`` maps its signal indices to measurement slots (signals not in it are
    decoded but go nowhere)."""
    n_sig = max(len(c.signals) for c in codecs)
    fi = np.zeros((len(codecs), N_FI), dtype=np.int64)
    si = np.zeros((len(codecs), n_sig, N_SI), dtype=np.int64)
    sf = np.zeros((len(codecs), n_sig, N_SF))
    for j, codec in enumerate(codecs):
        fi[j] = (len(codec.signals), codec.dlc, codec.big_endian, codec.index.get("Counter", -1))
        for i, s in enumerate(codec.signals):
            _check_bits(codec, s)
            si[j, i] = (s.shift, s.length_bits, s.signed, slots[j].get(i, -1), s.raw_min,
                        s.raw_max)
            sf[j, i] = (s.scale, s.offset)
    return fi, si, sf


def encode_tables(codecs: list) -> tuple[np.ndarray, ...]:
    """``fi``, ``si``, ``sf`` for frames to encode (the valves); S_SLOT unused."""
    return sensor_tables(codecs, [{} for _ in codecs])


def _check_bits(codec, s) -> None:
    from drivers.codec import FrameMapError

    if s.length_bits > MAX_BITS:
        raise FrameMapError(f"signal {s.name} of {codec.name} has {s.length_bits} bits; the "
                            f"cycle's frames take at most {MAX_BITS}")


def new_state(n_sensors: int) -> np.ndarray:
    st = np.zeros((n_sensors, N_ST), dtype=np.int64)
    st[:, ST_LAST] = -1
    st[:, ST_OFFSET] = -1
    return st


@njit(cache=True)
def _decode(fi, si, sf, j, frame, out) -> int:
    """Frame j's physical values into out[0:n]; the bit set of raw values out of range."""
    dlc = fi[j, F_DLC]
    v = np.uint64(0)
    for b in range(dlc):
        byte = np.uint64(frame[8 + b])
        if fi[j, F_BIG]:
            v |= byte << np.uint64(8 * (dlc - 1 - b))
        else:
            v |= byte << np.uint64(8 * b)
    flags = 0
    for i in range(fi[j, F_NSIG]):
        length = si[j, i, S_LEN]
        raw = np.int64((v >> np.uint64(si[j, i, S_SHIFT])) & ((np.uint64(1) << np.uint64(length))
                                                             - np.uint64(1)))
        if si[j, i, S_SIGNED] and raw >= (np.int64(1) << (length - 1)):
            raw -= np.int64(1) << length
        if raw < si[j, i, S_RMIN] or raw > si[j, i, S_RMAX]:
            flags |= 1 << i
        out[i] = float(raw) * sf[j, i, S_SCALE] + sf[j, i, S_OFFSET]
    return flags


@njit(cache=True)
def _set_status(si, j, nsig, status, code) -> None:
    for i in range(nsig):
        slot = si[j, i, S_SLOT]
        if slot >= 0 and status[slot] != hal.OK:  # a frame already taken stays taken
            status[slot] = code


@njit(cache=True)
def accept_frames(fi, si, sf, st, frames, times_s, n, first, syncs, active, scratch, values,
                  rx_time_s, counter, valid, status, rejected_value, rej) -> int:
    """Take frames[0:n] in order into the measurement arrays; ``first``: the cycle's first
    call (the arrays and the per-cycle state are cleared). ``syncs``: SYNCs sent so far;
    ``active``: the backend is cycling (otherwise a counter that does not follow re-learns
    the offset). Returns the bit set of sensors with a frame taken, | CONTROL_OK, | REJECTED."""
    n_sensors = fi.shape[0]
    if first:
        for slot in range(values.shape[0]):
            values[slot] = np.nan
            rx_time_s[slot] = np.nan
            counter[slot] = -1
            valid[slot] = False
            status[slot] = hal.MISSING
        for j in range(n_sensors):
            st[j, ST_ARRIVED] = 0
            st[j, ST_LATE] = 0
    rejected = 0
    for k in range(n):
        frame = frames[k]
        j = frame[0] & 0x7F
        nsig = fi[j, F_NSIG]
        dlc_ok = frame[1] != 0
        if frame[0] & DRAINED:
            rej[R_LATE] += 1
            rejected = REJECTED
            st[j, ST_LATE] = 1
            if dlc_ok:  # its counter: a frame that repeats it is a stale one
                _decode(fi, si, sf, j, frame, scratch)
                st[j, ST_LAST] = _counter(scratch[fi[j, F_COUNTER]])
            continue
        if not dlc_ok:
            rej[R_DLC] += 1
            rejected = REJECTED
            _set_status(si, j, nsig, status, hal.WRONG_DLC)
            continue
        if st[j, ST_ARRIVED]:
            rej[R_DUPLICATE] += 1
            rejected = REJECTED
            continue
        flags = _decode(fi, si, sf, j, frame, scratch)
        c = _counter(scratch[fi[j, F_COUNTER]])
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
            _set_status(si, j, nsig, status, hal.STALE)
            continue
        elif not active:
            st[j, ST_OFFSET] = (c - syncs) & 0xFF
        elif 0 < ((expected - c) & 0xFF) < 128:
            # Behind: sampled on an earlier SYNC; the offset stays, so a sensor that stays
            # behind stays rejected.
            rej[R_LATE] += 1
            rejected = REJECTED
            st[j, ST_LATE] = 1
            _set_status(si, j, nsig, status, hal.LATE)
            continue
        else:
            # Ahead: frames were lost; this one is taken from the next cycle on.
            rej[R_JUMP] += 1
            rejected = REJECTED
            st[j, ST_OFFSET] = (c - syncs) & 0xFF
            _set_status(si, j, nsig, status, hal.COUNTER_JUMP)
            continue
        if flags:
            rej[R_RANGE] += 1
            rejected = REJECTED
            _set_status(si, j, nsig, status, hal.OUT_OF_RANGE)
            for i in range(nsig):
                slot = si[j, i, S_SLOT]
                if slot >= 0:
                    rejected_value[slot] = scratch[i]
            continue
        st[j, ST_ARRIVED] = 1
        for i in range(nsig):
            slot = si[j, i, S_SLOT]
            if slot >= 0:
                values[slot] = scratch[i]
                rx_time_s[slot] = times_s[k]
                counter[slot] = c
                valid[slot] = True
                status[slot] = hal.OK
    taken = 0
    for j in range(n_sensors):
        if st[j, ST_ARRIVED]:
            taken |= 1 << j
        elif st[j, ST_LATE]:  # no frame this cycle, but the last one came after its window
            for i in range(fi[j, F_NSIG]):
                slot = si[j, i, S_SLOT]
                if slot >= 0 and status[slot] == hal.MISSING:
                    status[slot] = hal.LATE
    control_ok = CONTROL_OK
    for slot in range(hal.N_CONTROL):
        if not valid[slot]:
            control_ok = 0
    return taken | control_ok | rejected


@njit(cache=True)
def _counter(value: float) -> int:
    # The counter as Python's int(value) gives it; a value no 8-bit counter has is kept
    # within int64, where it matches nothing.
    if not (-4.0e18 < value < 4.0e18):
        return -(1 << 62)
    return np.int64(value)


@njit(cache=True)
def _raw(si, sf, j, i, x) -> tuple:
    """The raw integer for physical x, saturated to the signal's range, and whether it had
    to be (FrameCodec.encode's rules; NaN encodes as the in-range value closest to 0)."""
    rmin = si[j, i, S_RMIN]
    rmax = si[j, i, S_RMAX]
    scale = sf[j, i, S_SCALE]
    offset = sf[j, i, S_OFFSET]
    if x != x:
        z = np.rint(-offset / scale)
        return np.int64(min(max(z, float(rmin)), float(rmax))), True
    r = (x - offset) / scale
    if rmin <= r <= rmax:
        return np.int64(np.rint(r)), False
    if r < rmin - 0.5:
        return rmin, True
    if r > rmax + 0.5:
        return rmax, True
    raw = np.int64(np.rint(r))
    if raw < rmin:
        return rmin, True
    if raw > rmax:
        return rmax, True
    return raw, False


@njit(cache=True)
def encode_frame(fi, si, sf, j, values, out) -> int:
    """Frame j from values[0:n] into out[0:dlc]; the bit set of the signals it saturated."""
    v = np.uint64(0)
    flags = 0
    for i in range(fi[j, F_NSIG]):
        raw, saturated = _raw(si, sf, j, i, values[i])
        if saturated:
            flags |= 1 << i
        mask = (np.int64(1) << si[j, i, S_LEN]) - 1
        v |= np.uint64(raw & mask) << np.uint64(si[j, i, S_SHIFT])
    dlc = fi[j, F_DLC]
    for b in range(dlc):
        shift = 8 * (dlc - 1 - b) if fi[j, F_BIG] else 8 * b
        out[b] = (v >> np.uint64(shift)) & np.uint64(0xFF)
    return flags


@njit(cache=True)
def encode_valves(fi, si, sf, values, valve_v, counter, command_index, out0, out1) -> int:
    """Both valve frames: command ``valve_v[j]`` and ``counter`` into frame j's values (its
    signal indices in ``command_index[j]`` and ``fi[j, F_COUNTER]``), encoded into out0 and
    out1. Returns the number of frames with a saturated signal."""
    saturated = 0
    for j in range(2):
        values[j, command_index[j]] = valve_v[j]
        values[j, fi[j, F_COUNTER]] = counter
        if encode_frame(fi, si, sf, j, values[j], out0 if j == 0 else out1):
            saturated += 1
    return saturated
