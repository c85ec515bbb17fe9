"""The .ehst reader on its own (ehs_rt.ehst): no numba, no runtime, nothing of ehs-rt; the
files of format version 1 still read; the units of the columns."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np

from ehs_rt import ehst
from ehs_rt.record import SAFETY_COLUMNS, TEL_COLUMNS
from ehs_rt.telemetry import TelemetryRing, TelemetryWriter

REPO = Path(__file__).resolve().parents[1]


def _write(path: Path, n: int = 100, meta: dict | None = None) -> np.ndarray:
    rows = np.arange(n * len(TEL_COLUMNS), dtype=float).reshape(n, len(TEL_COLUMNS))
    ring = TelemetryRing(TEL_COLUMNS, capacity_rows=256)
    with TelemetryWriter(ring, path, start=False, meta=meta or {"case": "sine"}) as writer:
        for row in rows:
            ring.push(row)
        writer.write_pending()
    return rows


def test_the_reader_loads_neither_numba_nor_the_runtime(tmp_path: Path) -> None:
    path = tmp_path / "telemetry.ehst"
    rows = _write(path)
    code = textwrap.dedent(f"""
        import sys
        from ehs_rt.ehst import read_telemetry
        data = read_telemetry({str(path)!r})
        assert data.rows.shape == {rows.shape}, data.rows.shape
        loaded = sorted(m for m in sys.modules if m == "numba" or m.startswith(("numba.",
                        "llvmlite", "ehs_rt.runtime", "ehs_rt.control", "ehs_rt.plant")))
        assert not loaded, loaded
        print("ok", len(data))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=tmp_path, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["ok", str(len(rows))]


def test_the_reader_is_a_file_of_its_own(tmp_path: Path) -> None:
    # Copied beside a script, without ehs-rt on the path: it needs numpy only.
    path = tmp_path / "telemetry.ehst"
    rows = _write(path)
    shutil.copy(REPO / "ehs_rt" / "ehst.py", tmp_path / "ehst.py")
    # Every path from which ehs_rt imports as a directory is dropped (not every path with
    # "ehs" in it: a checkout at /x/ehs-rt has its venv's site-packages, numpy's, there).
    code = ("import os, sys; sys.path = [p for p in sys.path if p and not "
            "os.path.isdir(os.path.join(p, 'ehs_rt'))];"
            "sys.path.insert(0, '.'); import ehst;"
            "d = ehst.read_telemetry('telemetry.ehst'); print(len(d), d.columns[2]);"
            "assert not any(m.startswith('ehs_rt') for m in sys.modules)")
    out = subprocess.run([sys.executable, "-I", "-c", code], capture_output=True, text=True,
                         cwd=tmp_path, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(len(rows)), TEL_COLUMNS[2]]


def test_importing_ehs_rt_still_points_numba_at_its_cache() -> None:
    for first in ("import ehs_rt.plant", "import numba; import ehs_rt.plant"):
        code = (f"{first}; import numba.core.config as c; from ehs_rt import jit_cache;"
                "assert c.CACHE_DIR == str(jit_cache.cache_dir()), (c.CACHE_DIR,"
                " jit_cache.cache_dir()); print('ok')")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0 and out.stdout.strip() == "ok", (first, out.stderr)


def test_a_version_1_file_reads(tmp_path: Path) -> None:
    # The same layout as version 1 wrote it: the header's version field is the difference.
    path = tmp_path / "old.ehst"
    rows = _write(path, meta={"case": "square"})
    raw = path.read_bytes()
    hb = ehst.FILE_HEADER.size
    _, json_len, _ = ehst.FILE_HEADER.unpack_from(raw)
    header = json.loads(raw[hb:hb + json_len])
    assert header["version"] == ehst.FORMAT_VERSION == 2
    header["version"] = 1
    new = json.dumps(header).encode()
    path.write_bytes(struct.pack("<8sII", ehst.FILE_MAGIC, len(new), zlib.crc32(new)) + new
                     + raw[hb + json_len:])
    data = ehst.read_telemetry(path)
    assert data.version == 1 and not data.truncated
    assert data.meta == {"case": "square"} and data.run == {}
    np.testing.assert_array_equal(data.rows, rows)
    header["version"] = 3
    new = json.dumps(header).encode()
    path.write_bytes(struct.pack("<8sII", ehst.FILE_MAGIC, len(new), zlib.crc32(new)) + new)
    try:
        ehst.read_telemetry(path)
    except ValueError as exc:
        assert "unsupported telemetry version" in str(exc)
    else:
        raise AssertionError("a version 3 file was read")


def test_every_column_of_a_run_has_its_unit() -> None:
    from ehs_rt.loop.stats import TIMING_COLUMNS

    units = {c: ehst.column_unit(c) for c in TEL_COLUMNS + SAFETY_COLUMNS + TIMING_COLUMNS}
    assert units["velocity1_m_s"] == "m/s" and units["position2_m"] == "m"
    assert units["p1_cyl2_pa"] == "Pa" and units["internal_force_n"] == "N"
    assert units["e_f"] == "N" and units["command1_v"] == "V" and units["work_s"] == "s"
    assert units["state"] == units["fault_code"] == ""
    assert all(units[c] for c in TEL_COLUMNS + TIMING_COLUMNS), units
