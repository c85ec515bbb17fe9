"""The ``.ehst`` telemetry file of a run directory: its format, and a reader.

Standard library and numpy only, and nothing of ehs-rt: ``import ehs_rt.ehst`` loads neither
numba nor the runtime (``ehs_rt/__init__`` defers numba's set-up to numba's own import), and
the file can be copied on its own beside an analysis script. The writer is
:class:`ehs_rt.telemetry.TelemetryWriter`.

File format (all integers little-endian)::

    file header : b"EHSTEL01" | u32 json_len | u32 crc32(json) | json (utf-8)
                  json = {"format": "ehs-rt telemetry", "version": 2, "dtype": "<f8",
                          "columns": [...], "meta": {...}}
    chunk       : 32-byte header | payload
                  header  = b"TCHK" | u32 n_rows | u64 first_row | u32 n_cols
                            | u32 crc32(payload) | u32 reserved (0) | u32 crc32(header[:28])
                  payload = n_rows * n_cols float64, little-endian, row-major
                  first_row = push sequence number of the chunk's first row, so rows lost to
                  ring overflow show up as a gap instead of silently shifting time.

Versions: 1 and 2 have the same layout; a version 2 file's ``meta`` also holds the run's
provenance (``meta["run"]``: wall-clock start, host, ehs-rt version, command line, the CAN
recording's file name, ...) and its complete effective config (``meta["config"]``). Both are
read; a version 1 file has neither.

A long run's file rotates (``runtime.yaml: storage``): the file being written is always
``telemetry.ehst``; at a rotation it is closed, renamed to its part's name
(:func:`part_path`: ``telemetry.part0000.ehst``, ``.part0001``, ...) and a new
``telemetry.ehst`` begins with the same header, whose ``meta["part"]`` says which part it
is (``number``), the push number of its first row (``first_row``) and the run it belongs to
(``run_id``). Each part is a complete file (:func:`read_telemetry` reads it alone);
:func:`read_parts` reads a run's parts in order as one, and a part missing between two
others is an error that names it (:class:`PartGapError`).

Every chunk carries its own length and two CRCs, so a file cut at any byte (or with a damaged
tail) reads back exactly the chunks before the damage: :func:`read_telemetry` stops at the
first chunk that is incomplete or fails a check and says so (``truncated``). The payload is
plain ``<f8``: ``np.frombuffer(payload, "<f8").reshape(n_rows, n_cols)`` is all numpy needs.
"""

from __future__ import annotations

import json
import os
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FILE_MAGIC = b"EHSTEL01"
FORMAT_VERSION = 2  # what the writer writes
READABLE_VERSIONS = (1, 2)
FILE_HEADER = struct.Struct("<8sII")  # magic, json_len, crc32(json)
CHUNK_MAGIC = b"TCHK"
CHUNK_HEADER = struct.Struct("<4sIQIIII")  # magic, n_rows, first_row, n_cols, crc, 0, hcrc
CHUNK_HEADER_BYTES = CHUNK_HEADER.size  # 32
DTYPE = np.dtype("<f8")  # fixed byte order: the file reads the same on any host
TELEMETRY_FILE = "telemetry.ehst"  # a run directory's telemetry (the part being written)

# The unit of a column from its name's suffix (the project's rule: names carry units); the
# longest suffix first, so velocity1_m_s is m/s and not s.
_UNIT_SUFFIXES = (("_m_s", "m/s"), ("_pa", "Pa"), ("_m", "m"), ("_s", "s"), ("_n", "N"),
                  ("_v", "V"))
_UNITS = {"e_f": "N"}  # the force-adjustment's force signal (ehs_rt/control/force_adjust.py)


def column_unit(name: str) -> str:
    """The SI unit of a telemetry column ("m", "m/s", "Pa", "N", "V", "s"); "" for a code
    (state, fault_code) or a name without a unit suffix."""
    if name in _UNITS:
        return _UNITS[name]
    for suffix, unit in _UNIT_SUFFIXES:
        if name.endswith(suffix):
            return unit
    return ""


def file_header(columns: tuple[str, ...], meta: dict[str, Any]) -> bytes:
    """The file header of a telemetry file with ``columns`` and ``meta`` (JSON-able)."""
    header = json.dumps({"format": "ehs-rt telemetry", "version": FORMAT_VERSION,
                         "dtype": DTYPE.str, "columns": list(columns),
                         "meta": meta}).encode()
    return FILE_HEADER.pack(FILE_MAGIC, len(header), zlib.crc32(header)) + header


def chunk_header(n_rows: int, first_row: int, n_cols: int, payload: memoryview) -> bytes:
    """The 32-byte header of a chunk of ``n_rows`` rows whose payload is ``payload``."""
    header = CHUNK_HEADER.pack(CHUNK_MAGIC, n_rows, first_row, n_cols, zlib.crc32(payload),
                               0, 0)
    return header[:-4] + struct.pack("<I", zlib.crc32(header[:-4]))


@dataclass
class TelemetryData:
    """What ``read_telemetry`` found: ``rows[k]`` is push number ``row_index[k]``."""

    columns: tuple[str, ...]
    rows: np.ndarray  # (n, n_cols) float64
    row_index: np.ndarray  # (n,) int64; a jump means rows dropped by ring overflow
    chunks: int  # complete, valid chunks read
    truncated: bool  # the file ends in an incomplete or damaged part (cut or corrupt tail)
    valid_bytes: int  # length of the readable prefix
    file_bytes: int
    meta: dict[str, Any] = field(default_factory=dict)
    version: int = FORMAT_VERSION  # of the file's header (0: the header itself is cut)
    # A run read from its rotated parts (read_parts): each part's path, in order, and what
    # of each was cut or damaged; first_part > 0: the parts before it were deleted.
    parts: tuple[Path, ...] = ()
    truncated_parts: tuple[Path, ...] = ()
    first_part: int = 0

    def __getitem__(self, name: str) -> np.ndarray:
        return self.rows[:, self.columns.index(name)]

    def __len__(self) -> int:
        return self.rows.shape[0]

    @property
    def missing_rows(self) -> int:
        """Rows between the first and the last one read that are not in the file."""
        if len(self) == 0:
            return 0
        return int(self.row_index[-1] - self.row_index[0] + 1 - len(self))

    @property
    def run(self) -> dict[str, Any]:
        """The run's provenance (a version 2 file; {} for version 1)."""
        return dict(self.meta.get("run", {}))

    def as_dict(self) -> dict[str, np.ndarray]:
        return {name: self.rows[:, j] for j, name in enumerate(self.columns)}


def _empty(file_bytes: int) -> TelemetryData:
    return TelemetryData((), np.zeros((0, 0)), np.zeros(0, dtype=np.int64), 0, True, 0,
                         file_bytes, version=0)


def read_telemetry(path: str | os.PathLike[str]) -> TelemetryData:
    """Every complete, valid chunk of a telemetry file, up to the first bad or partial one.

    A file cut inside its own header (only possible while the writer opened it) reads as
    empty with ``truncated=True``. Raises ``ValueError`` for a file that is not telemetry,
    or of a version this reader does not know.
    """
    data = Path(path).read_bytes()
    size = len(data)
    hb = FILE_HEADER.size
    if size < hb:
        if not FILE_MAGIC.startswith(data[: len(FILE_MAGIC)]):
            raise ValueError(f"{path}: not an ehs-rt telemetry file")
        return _empty(size)
    magic, json_len, json_crc = FILE_HEADER.unpack_from(data)
    if magic != FILE_MAGIC:
        raise ValueError(f"{path}: not an ehs-rt telemetry file")
    raw = data[hb:hb + json_len]
    if len(raw) < json_len or zlib.crc32(raw) != json_crc:
        return _empty(size)
    header = json.loads(raw)
    if header.get("version") not in READABLE_VERSIONS or header.get("dtype") != DTYPE.str:
        raise ValueError(f"{path}: unsupported telemetry version/dtype {header!r}")
    columns = tuple(header["columns"])
    n_cols = len(columns)
    view = memoryview(data)
    pos = hb + json_len
    spans: list[tuple[int, int, int]] = []  # (payload offset, n_rows, first_row)
    next_row = 0
    while pos + CHUNK_HEADER_BYTES <= size:
        magic, n, first_row, cols, crc, _reserved, hcrc = CHUNK_HEADER.unpack_from(data, pos)
        if (magic != CHUNK_MAGIC or zlib.crc32(view[pos:pos + CHUNK_HEADER_BYTES - 4]) != hcrc
                or cols != n_cols or n == 0 or first_row < next_row):
            break
        start = pos + CHUNK_HEADER_BYTES
        end = start + n * n_cols * DTYPE.itemsize
        if end > size or zlib.crc32(view[start:end]) != crc:
            break
        spans.append((start, n, first_row))
        next_row = first_row + n
        pos = end
    total = sum(n for _, n, _ in spans)
    rows = np.empty((total, n_cols), dtype=np.float64)
    row_index = np.empty(total, dtype=np.int64)
    k = 0
    for start, n, first_row in spans:
        rows[k:k + n] = np.frombuffer(data, DTYPE, n * n_cols, start).reshape(n, n_cols)
        row_index[k:k + n] = np.arange(first_row, first_row + n)
        k += n
    return TelemetryData(columns, rows, row_index, len(spans), pos != size, pos, size,
                         header.get("meta", {}), int(header["version"]))


def lost_in_tail(path: str | os.PathLike[str], valid_bytes: int) -> tuple[int, bool]:
    """Rows in the part of a telemetry file after its readable prefix, and whether that count
    is exact: the row counts of the chunk headers still intact there (a chunk cut short
    keeps its header); what follows a damaged header cannot be counted."""
    raw = Path(path).read_bytes()
    pos, lost = valid_bytes, 0
    while pos + CHUNK_HEADER_BYTES <= len(raw):
        magic, n, _first, cols, _crc, _reserved, hcrc = CHUNK_HEADER.unpack_from(raw, pos)
        if magic != CHUNK_MAGIC or zlib.crc32(raw[pos:pos + CHUNK_HEADER_BYTES - 4]) != hcrc:
            break
        lost += n
        pos += CHUNK_HEADER_BYTES + n * cols * DTYPE.itemsize
    return lost, pos >= len(raw)


# --- rotated parts ----------------------------------------------------------------------

_PART = re.compile(r"\.part(\d{4,})$")


class PartGapError(ValueError):
    """A run's parts are not one sequence: a part is missing between two others, or a part
    belongs to another run."""


def part_path(base: str | os.PathLike[str], number: int) -> Path:
    """The name part ``number`` of a rotating file ``base`` takes when it is closed:
    ``telemetry.ehst`` -> ``telemetry.part0003.ehst`` (the recordings' parts are named the
    same way: ``frames.blf`` -> ``frames.part0003.blf``)."""
    base = Path(base)
    return base.with_name(f"{base.stem}.part{number:04d}{base.suffix}")


def part_base(path: str | os.PathLike[str]) -> Path:
    """The rotating file a part belongs to (``telemetry.part0003.ehst`` ->
    ``telemetry.ehst``); any other path as it is."""
    path = Path(path)
    match = _PART.search(path.stem)
    if match is None:
        return path
    return path.with_name(path.stem[:match.start()] + path.suffix)


def part_paths(path: str | os.PathLike[str]) -> list[Path]:
    """Every part of the rotating file ``path`` (the base, or any of its parts) that exists,
    in order: the closed parts by number, then the base (the part written last)."""
    base = part_base(path)
    numbered = []
    if base.parent.is_dir():
        for entry in base.parent.iterdir():
            match = _PART.search(entry.stem)
            if (match is not None and entry.suffix == base.suffix
                    and entry.stem[:match.start()] == base.stem):
                numbered.append((int(match.group(1)), entry))
    found = [entry for _, entry in sorted(numbered)]
    if base.exists():
        found.append(base)
    return found


def part_info(data: TelemetryData) -> tuple[int, int, str | None]:
    """(part number, first row, run id) of a file's header; a file that never rotated (or
    was written before rotation existed) is part 0 from row 0 of no named run."""
    part = data.meta.get("part") or {}
    return int(part.get("number", 0)), int(part.get("first_row", 0)), part.get("run_id")


def read_parts(path: str | os.PathLike[str]) -> TelemetryData:
    """A run's telemetry from all its parts, in order, as one: ``path`` is a run directory,
    its ``telemetry.ehst`` or any of its parts. The parts' rows are joined (``row_index``
    goes on across them; a gap there is rows the writer lost, ``missing_rows``); the meta is
    the first part's. Raises :class:`PartGapError` when a part is missing between two others
    or belongs to another run, and FileNotFoundError when there is no part at all."""
    path = Path(path)
    base = path / TELEMETRY_FILE if path.is_dir() else path
    paths = part_paths(base)
    if not paths:
        raise FileNotFoundError(f"{base}: no such file (nor any part of it)")
    datas = [read_telemetry(p) for p in paths]
    if len(datas) == 1:
        one = datas[0]
        one.parts = (paths[0],)
        one.truncated_parts = (paths[0],) if one.truncated else ()
        one.first_part = part_info(one)[0]
        return one
    infos = [part_info(d) for d in datas]
    for j in range(1, len(paths)):
        prev_path, prev, this_path, this = paths[j - 1], infos[j - 1], paths[j], infos[j]
        if this[0] != prev[0] + 1:
            missing = (f"part {prev[0] + 1}" if this[0] == prev[0] + 2
                       else f"parts {prev[0] + 1} to {this[0] - 1}")
            raise PartGapError(f"{this_path.parent}: {missing} of the run missing between "
                               f"{prev_path.name} (part {prev[0]}) and {this_path.name} (part "
                               f"{this[0]}): rows from {this[1]} back are not all here")
        if this[2] != prev[2]:
            raise PartGapError(f"{this_path}: part {this[0]} of another run (run id "
                               f"{this[2]}, not {prev[2]} of {prev_path.name})")
    columns = datas[0].columns
    for p, d in zip(paths, datas, strict=True):
        if d.columns != columns:
            raise PartGapError(f"{p}: other columns than {paths[0].name}")
    joined = TelemetryData(
        columns, np.concatenate([d.rows for d in datas]),
        np.concatenate([d.row_index for d in datas]), sum(d.chunks for d in datas),
        any(d.truncated for d in datas), sum(d.valid_bytes for d in datas),
        sum(d.file_bytes for d in datas), datas[0].meta, datas[0].version,
        parts=tuple(paths),
        truncated_parts=tuple(p for p, d in zip(paths, datas, strict=True) if d.truncated),
        first_part=infos[0][0])
    return joined
