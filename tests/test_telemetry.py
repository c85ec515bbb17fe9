"""Telemetry ring + writer: round trip, truncation at every byte, CRC, overflow, no allocation
per push, and what survives SIGKILL / SIGTERM of a process that is writing."""

from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ehs_rt.record import TEL_COLUMNS
from ehs_rt.telemetry import (
    CHUNK_HEADER_BYTES,
    TelemetryRing,
    TelemetryWriter,
    read_telemetry,
)

REPO = Path(__file__).resolve().parents[1]


def bits(a: np.ndarray) -> np.ndarray:
    # Compare bit patterns: NaN payloads, -0.0 and subnormals must survive unchanged.
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def test_round_trip_with_writer_thread(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    n = 5000
    rows = rng.standard_normal((n, len(TEL_COLUMNS)))
    rows[0, :4] = [np.nan, -0.0, np.inf, 5e-324]
    ring = TelemetryRing(TEL_COLUMNS, capacity_rows=8192)
    path = tmp_path / "run.tel"
    with TelemetryWriter(ring, path, flush_interval_s=0.01, meta={"period_s": 0.001}):
        for k in range(n):
            ring.push(rows[k])
            if k % 500 == 499:
                time.sleep(0.005)  # let the writer take several passes
    got = read_telemetry(path)
    assert got.columns == TEL_COLUMNS
    assert got.meta == {"period_s": 0.001}
    assert not got.truncated and got.chunks >= 1
    assert ring.dropped == 0 and got.missing_rows == 0
    np.testing.assert_array_equal(got.row_index, np.arange(n))
    np.testing.assert_array_equal(bits(got.rows), bits(rows))
    np.testing.assert_array_equal(bits(got["time_s"]), bits(rows[:, 0]))


def test_a_drain_lapped_during_its_copy_counts_each_row_once() -> None:
    # The race the concurrent test below meets now and then, made to happen: while the
    # consumer copies, the producer pushes more than a whole ring. Nothing of the copy is
    # kept, and every row is counted once, as written or as dropped.
    ring = TelemetryRing(("a",), capacity_rows=4)
    for k in range(4):
        ring.push(np.array([float(k)]))

    class Lapping(np.ndarray):
        armed = True

        def __getitem__(self, key):
            if Lapping.armed:
                Lapping.armed = False
                for k in range(4, 14):  # two and a half rings ahead
                    ring.push(np.array([float(k)]))
            return np.ndarray.__getitem__(self, key)

    ring._buf = ring._buf.view(Lapping)
    out = np.zeros((4, 1))
    _, n = ring.drain_into(out)
    assert n == 0
    first, n2 = ring.drain_into(out)
    assert (first, n2) == (10, 4) and out[:, 0].tolist() == [10.0, 11.0, 12.0, 13.0]
    assert n + n2 + ring.dropped == ring.pushed == 14


def test_small_ring_under_concurrent_writer_never_writes_a_torn_row(tmp_path: Path) -> None:
    # A ring far too small for the pace, drained in a tight loop by another thread with
    # thread switches forced often: rows get dropped, but every row in the file is one that
    # was pushed, whole, in order; rows read + dropped account for every push.
    ring = TelemetryRing(("a", "b", "c"), capacity_rows=16)
    path = tmp_path / "small.tel"
    writer = TelemetryWriter(ring, path, start=False)
    stop = threading.Event()

    def drain() -> None:
        while not stop.is_set():
            writer.write_pending()

    row = np.zeros(3)
    n = 50_000
    interval_s = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    drainer = threading.Thread(target=drain)
    drainer.start()
    try:
        for k in range(n):
            row[:] = k
            ring.push(row)
    finally:
        stop.set()
        drainer.join()
        sys.setswitchinterval(interval_s)
    writer.close()
    got = read_telemetry(path)
    assert got.chunks > 1
    assert len(got) + ring.dropped == n
    assert np.all(np.diff(got.row_index) > 0)
    np.testing.assert_array_equal(got.rows, np.repeat(got.row_index[:, None], 3, axis=1))


def three_chunk_file(path: Path) -> tuple[np.ndarray, list[int]]:
    """A file of chunks of 3, 1 and 2 rows; returns the rows and each chunk's end offset."""
    rows = np.arange(12, dtype=np.float64).reshape(6, 2) + 0.5
    ring = TelemetryRing(("x", "y"), capacity_rows=8)
    writer = TelemetryWriter(ring, path, start=False)
    ends = []
    for count in (3, 1, 2):
        for _ in range(count):
            ring.push(rows[ring.pushed])
        assert writer.write_pending() == count
        ends.append(path.stat().st_size)
    writer.close()
    return rows, ends


def test_truncation_at_every_byte_reads_the_complete_chunks(tmp_path: Path) -> None:
    path = tmp_path / "full.tel"
    rows, ends = three_chunk_file(path)
    data = path.read_bytes()
    header_end = ends[0] - CHUNK_HEADER_BYTES - 3 * 2 * 8
    cut = tmp_path / "cut.tel"
    rows_per_chunk = (3, 1, 2)
    for size in range(len(data) + 1):
        cut.write_bytes(data[:size])
        got = read_telemetry(cut)
        complete = sum(1 for end in ends if end <= size)
        n = sum(rows_per_chunk[:complete])
        assert got.chunks == complete, size
        assert got.truncated == (size not in (header_end, *ends)), size
        np.testing.assert_array_equal(got.row_index, np.arange(n))
        if size >= header_end:
            assert got.columns == ("x", "y")
            np.testing.assert_array_equal(got.rows, rows[:n])
        else:  # cut inside the file header: no columns known yet, nothing to read
            assert got.columns == () and len(got) == 0


@pytest.mark.parametrize("where", ["payload", "header"])
def test_corrupt_byte_in_last_chunk_drops_that_chunk(tmp_path: Path, where: str) -> None:
    path = tmp_path / "full.tel"
    rows, ends = three_chunk_file(path)
    data = path.read_bytes()
    last_start = ends[1]
    payload_start = last_start + CHUNK_HEADER_BYTES
    span = range(payload_start, ends[2]) if where == "payload" else range(last_start,
                                                                         payload_start)
    bad = tmp_path / "bad.tel"
    for offset in span:
        damaged = bytearray(data)
        damaged[offset] ^= 0x10
        bad.write_bytes(bytes(damaged))
        got = read_telemetry(bad)
        assert got.chunks == 2 and got.truncated, offset
        np.testing.assert_array_equal(got.rows, rows[:4])


def test_not_a_telemetry_file(tmp_path: Path) -> None:
    path = tmp_path / "other.npy"
    np.save(path, np.zeros(3))
    with pytest.raises(ValueError, match="not an ehs-rt telemetry file"):
        read_telemetry(path)


def test_existing_file_is_not_clobbered(tmp_path: Path) -> None:
    path = tmp_path / "run.tel"
    path.write_bytes(b"previous run")
    with pytest.raises(FileExistsError):
        TelemetryWriter(TelemetryRing(("x",), 4), path)
    assert path.read_bytes() == b"previous run"


def test_overflow_counts_dropped_rows_and_never_blocks(tmp_path: Path) -> None:
    ring = TelemetryRing(("k",), capacity_rows=8)
    writer = TelemetryWriter(ring, tmp_path / "o.tel", start=False)  # writer "stopped"
    row = np.zeros(1)
    for k in range(20):
        row[0] = k
        ring.push(row)  # returns at once even though nothing is being drained
    assert ring.pushed == 20 and ring.dropped == 12
    writer.close()
    got = read_telemetry(tmp_path / "o.tel")
    np.testing.assert_array_equal(got.row_index, np.arange(12, 20))  # the newest 8 survive
    np.testing.assert_array_equal(got["k"], np.arange(12, 20))
    assert ring.dropped == 12


def _net_blocks(ring: TelemetryRing, row: np.ndarray, n: int, leak: list | None) -> int:
    before = sys.getallocatedblocks()
    for _ in range(n):
        ring.push(row)
        if leak is not None:
            leak.append(row.copy())
    return sys.getallocatedblocks() - before


def test_push_allocates_nothing(tmp_path: Path) -> None:
    ring = TelemetryRing(TEL_COLUMNS, capacity_rows=4096)
    row = np.ones(len(TEL_COLUMNS))
    n = 10_000
    gc.collect()
    gc.disable()  # a collection during the measure would free unrelated blocks
    try:
        _net_blocks(ring, row, 1000, None)  # warm-up: counters past the small-int cache
        gen0 = gc.get_count()[0]
        quiet = _net_blocks(ring, row, n, None)
        tracked = gc.get_count()[0] - gen0  # GC-tracked objects created (GC pressure)
        leak: list = []
        leaky = _net_blocks(ring, row, n, leak)  # control: one kept array per push
    finally:
        gc.enable()
    assert leaky >= n, "the measure fails to see a leak of one object per push"
    assert quiet < 50, f"{quiet} blocks kept over {n} pushes"
    assert tracked < 50, f"{tracked} GC-tracked objects created over {n} pushes"


CHILD = textwrap.dedent("""
    import signal, sys, time
    import numpy as np
    from ehs_rt.telemetry import TelemetryRing, TelemetryWriter

    ring = TelemetryRing(("k", "k2", "k3"), capacity_rows=8192)
    writer = TelemetryWriter(ring, sys.argv[1], flush_interval_s=0.25)

    def on_term(signum, frame):
        writer.close()
        print("final", ring.pushed, flush=True)
        sys.stdout.flush()
        import os
        os._exit(0)

    signal.signal(signal.SIGTERM, on_term)
    row = np.zeros(3)
    period_s = 0.001
    next_s = time.monotonic()
    report_s = next_s
    print("ready", flush=True)
    for k in range(60_000):  # ends by itself after ~60 s should the parent die
        row[:] = k
        ring.push(row)
        now = time.monotonic()
        if now >= report_s:
            print("pushed", ring.pushed, flush=True)
            report_s = now + 0.1
        # No catch-up after a late cycle: at most 1 kHz, so <= ~1000 rows in any second.
        next_s = max(next_s + period_s, now)
        time.sleep(max(next_s - time.monotonic(), 0.0))
""")


def spawn(path: Path) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE,
                            text=True, env=env, cwd=REPO)


def wait_for_pushed(child: subprocess.Popen[str], rows: int) -> int:
    assert child.stdout is not None
    for line in child.stdout:
        word, *rest = line.split()
        if word == "pushed" and int(rest[0]) >= rows:
            return int(rest[0])
    raise AssertionError(f"child ended early with code {child.wait()}")


def assert_consecutive_k(path: Path) -> int:
    got = read_telemetry(path)
    n = len(got)
    np.testing.assert_array_equal(got.row_index, np.arange(n))
    np.testing.assert_array_equal(got.rows, np.repeat(np.arange(n, dtype=float)[:, None], 3, 1))
    return n


def test_sigkill_loses_at_most_about_one_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.tel"
    child = spawn(path)
    try:
        reported = wait_for_pushed(child, 1500)
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    finally:
        child.kill()
    on_disk = assert_consecutive_k(path)
    # At kill time the child had pushed >= reported rows, and at most ~1000 in the last
    # second (it never exceeds 1 kHz), so anything older than a second is >= this:
    print(f"SIGKILL: {on_disk} rows on disk, {reported} reported pushed before the kill")
    assert on_disk >= reported - 1000 - 50, (on_disk, reported)


def test_sigterm_puts_every_pushed_row_on_disk(tmp_path: Path) -> None:
    path = tmp_path / "term.tel"
    child = spawn(path)
    try:
        wait_for_pushed(child, 300)
        child.send_signal(signal.SIGTERM)
        out, _ = child.communicate(timeout=10)
    finally:
        child.kill()
    final = [int(line.split()[1]) for line in out.splitlines() if line.startswith("final")]
    assert child.returncode == 0 and len(final) == 1
    got = read_telemetry(path)
    assert not got.truncated
    assert assert_consecutive_k(path) == final[0] >= 300
