"""``ehs-rt export RUN --format parquet|csv|mcap|mf4``: a run's telemetry for the tools an
analysis uses (pandas / pyarrow, a spreadsheet, Foxglove, an MDF tool), with its metadata.

RUN is what ``ehs-rt plot`` reads (a run directory, its ``telemetry.ehst``, an ``.npz``). Every
column goes out with its unit: the telemetry, the safety columns (``state``, ``fault_code``
and their names ``state_name``, ``fault``) and the loop's timing, plus ``cycle``, the row's
cycle number (a jump is rows the writer lost). The metadata is the telemetry file's record of
the run (start, host, version, command line, CAN recording, the whole effective config) and
of the export (source, rows, units, a cut tail); where each format keeps it:

``parquet``  the file's key-value metadata ``ehs_rt``, JSON (pandas: ``df.attrs["ehs_rt"]``);
             each column's unit in its field metadata ``unit``
``csv``      a header line of column names (their units in the names), one line per cycle;
             the metadata beside it in ``FILE.json``
``mcap``     one JSON channel per signal group (/ehs_rt/reference, cylinder1, cylinder2,
             force, state, timing), a JSON schema each, one message per cycle, log time the
             cycle's wall-clock time (the run's start + time_s); the metadata record ``ehs_rt``
``mf4``      MDF 4.10 (asammdf), one channel group on time_s (its master channel, which
             asammdf names ``time``), units, value-to-text for
             state and fault_code; the metadata in the header's comment, its start time the
             run's

The output is written beside itself and moved into place when complete: an export that fails
leaves nothing, and an existing file is kept unless ``--force``. pyarrow, mcap and asammdf are
the optional extra ``export``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime
import json
import math
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape

import numpy as np

import ehs_rt
from ehs_rt.apps.runfile import (
    RunData,
    RunFileError,
    add_run_arg,
    cause_name,
    load_run,
    state_name,
    tell_notes,
)
from ehs_rt.ehst import column_unit
from ehs_rt.loop.stats import TIMING_COLUMNS
from ehs_rt.progress import Progress

# The library each format needs (the 'export' extra), and the suffix of its default file.
FORMATS = {"parquet": ("pyarrow", ".parquet"), "csv": (None, ".csv"),
           "mcap": ("mcap", ".mcap"), "mf4": ("asammdf", ".mf4")}
INSTALL_HINT = "pip install 'ehs-rt[export]'"
BLOCK_ROWS = 20_000  # rows written per step: the progress line's step, bounded memory
PROGRESS_MIN_ROWS = 60_000  # 5 min at 200 Hz: a shorter export takes no time worth a line
CODE_COLUMNS = ("state", "fault_code")  # integer codes; names beside them
METADATA_KEY = "ehs_rt"
# MCAP: one channel per signal group; a column in no group goes to /ehs_rt/other.
MCAP_GROUPS = (
    ("reference", ("reference_m", "setpoint_m")),
    ("cylinder1", ("position1_m", "velocity1_m_s", "p1_cyl1_pa", "p2_cyl1_pa", "command1_v")),
    ("cylinder2", ("position2_m", "velocity2_m_s", "p1_cyl2_pa", "p2_cyl2_pa", "command2_v")),
    ("force", ("internal_force_n", "force_adjust_v", "e_f")),
    ("state", ("state", "state_name", "fault_code", "fault")),
    ("timing", TIMING_COLUMNS),
)
MCAP_TOPIC_PREFIX = "/ehs_rt/"
MCAP_KEYS = ("cycle", "time_s")  # in every message of every channel


class ExportError(ValueError):
    """The export cannot be made: a missing library, an output in the way, a bad RUN."""


@dataclass
class Table:
    """The columns of an export, in order, and what is known of them."""

    columns: dict[str, np.ndarray]  # float64, int64 (cycle, codes) or str (names)
    units: dict[str, str]
    descriptions: dict[str, str]
    metadata: dict[str, Any]

    @property
    def rows(self) -> int:
        return len(self.columns["time_s"])

    @property
    def start_unix_s(self) -> float | None:
        start = self.metadata.get("run", {}).get("start_unix_s")
        return float(start) if start is not None else None

    def blocks(self) -> Iterator[tuple[int, int]]:
        """(first, end) row ranges of at most BLOCK_ROWS."""
        for first in range(0, self.rows, BLOCK_ROWS):
            yield first, min(first + BLOCK_ROWS, self.rows)


def _names(codes: np.ndarray, name: Callable[[int], str]) -> np.ndarray:
    unique, inverse = np.unique(codes, return_inverse=True)
    return np.array([name(int(c)) for c in unique], dtype=object)[inverse]


def build_table(run: RunData) -> Table:
    """The export's columns: ``cycle`` (if the file has it), every column of RUN in its order,
    state and fault codes as integers (-1: not recorded) with their names beside them."""
    columns: dict[str, np.ndarray] = {}
    descriptions: dict[str, str] = {}
    if run.row_index is not None:
        columns["cycle"] = run.row_index.astype(np.int64)
        descriptions["cycle"] = "the row's cycle number; a jump: rows lost by the writer"
    for name, values in run.columns.items():
        if name in CODE_COLUMNS:
            codes = np.nan_to_num(values, nan=-1).astype(np.int64)
            columns[name] = codes
            if name == "state":
                columns["state_name"] = _names(codes, lambda c: state_name(run, c))
                descriptions["state"] = "the runtime's state (state_name)"
            else:
                columns["fault"] = _names(codes, lambda c: cause_name(run, c) if c else "")
                descriptions["fault_code"] = "the latched fault's cause code, 0: none (fault)"
        else:
            columns[name] = np.asarray(values, dtype=np.float64)
    units = {name: column_unit(name) for name in columns
             if name not in ("cycle", "state_name", "fault")}
    metadata = {
        "format": "ehs-rt telemetry export",
        "exported_by": f"ehs-rt {ehs_rt.__version__}",
        "source": str(run.source),
        "source_kind": run.kind,
        "source_format_version": run.version,
        "rows": len(run),
        "truncated": run.truncated,
        "lost_rows": run.lost_rows,
        "missing_rows": run.missing_rows,
        "notes": list(run.notes),
        "columns": list(columns),
        "units": units,
        **run.meta,
    }
    return Table(columns, units, descriptions, metadata)


def metadata_json(table: Table) -> str:
    return json.dumps(table.metadata)


# --- the formats ------------------------------------------------------------------------------

def write_parquet(table: Table, path: Path, progress: Progress) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    def arrow_type(values: np.ndarray) -> pa.DataType:
        if values.dtype == object:
            return pa.string()
        return pa.int64() if values.dtype.kind == "i" else pa.float64()

    fields = [pa.field(name, arrow_type(values), metadata={
        "unit": table.units.get(name, ""), "description": table.descriptions.get(name, "")})
        for name, values in table.columns.items()]
    text = metadata_json(table)
    # PANDAS_ATTRS: pandas reads it into DataFrame.attrs (pd.read_parquet(f).attrs["ehs_rt"]).
    schema = pa.schema(fields, metadata={METADATA_KEY: text,
                                         "PANDAS_ATTRS": json.dumps({METADATA_KEY:
                                                                     table.metadata})})
    with pq.ParquetWriter(path, schema, compression="zstd") as writer:
        for first, end in table.blocks():
            writer.write_table(pa.table([values[first:end] for values in
                                         table.columns.values()], schema=schema))
            progress.update(end)


def _csv_cell(value: object) -> object:
    return "" if isinstance(value, float) and math.isnan(value) else value


def write_csv(table: Table, path: Path, progress: Progress) -> None:
    # Floats as Python writes them: the shortest text that reads back to the same double.
    with open(path, "w", newline="", encoding="utf-8") as f:
        out = csv.writer(f)
        out.writerow(table.columns)
        for first, end in table.blocks():
            block = [values[first:end].tolist() for values in table.columns.values()]
            out.writerows([_csv_cell(v) for v in row] for row in zip(*block, strict=True))
            progress.update(end)


def mcap_groups(table: Table) -> list[tuple[str, tuple[str, ...]]]:
    """(topic, columns) of each MCAP channel: the groups whose columns the run has, and
    /ehs_rt/other for any column in no group."""
    grouped = {c for _, cols in MCAP_GROUPS for c in cols} | set(MCAP_KEYS)
    groups = [(MCAP_TOPIC_PREFIX + name, tuple(c for c in cols if c in table.columns))
              for name, cols in MCAP_GROUPS]
    rest = tuple(c for c in table.columns if c not in grouped)
    if rest:
        groups.append((MCAP_TOPIC_PREFIX + "other", rest))
    return [(topic, cols) for topic, cols in groups if cols]


def _json_schema(table: Table, topic: str, columns: tuple[str, ...]) -> dict[str, Any]:
    def prop(name: str) -> dict[str, Any]:
        values = table.columns[name]
        kind = "string" if values.dtype == object else (
            "integer" if values.dtype.kind == "i" else "number")
        unit = table.units.get(name, "")
        text = " ".join(p for p in (unit and f"[{unit}]", table.descriptions.get(name, "")) if p)
        # NaN (a value not measured in that cycle) has no JSON number: it goes as null.
        return {"type": [kind, "null"] if kind == "number" else kind,
                **({"description": text} if text else {})}

    keys = tuple(k for k in MCAP_KEYS if k in table.columns)
    return {"title": f"ehs_rt.{topic.removeprefix(MCAP_TOPIC_PREFIX)}", "type": "object",
            "properties": {name: prop(name) for name in keys + columns}}


def _json_texts(values: np.ndarray) -> list[str]:
    """Each value as JSON text, the same as json.dumps writes it; a NaN or an infinity (no
    JSON number) as null. Formatted per column, not per message: a 1 h run is 4.3 million
    messages."""
    if values.dtype == object:
        names = {v: json.dumps(v) for v in set(values.tolist())}
        return [names[v] for v in values.tolist()]
    if values.dtype.kind == "i":
        return [str(v) for v in values.tolist()]
    return [repr(v) if math.isfinite(v) else "null" for v in values.tolist()]


def write_mcap(table: Table, path: Path, progress: Progress) -> None:
    from mcap.writer import Writer

    start_s = table.start_unix_s or 0.0  # a file without its start: log time from 0
    groups = mcap_groups(table)
    keys = tuple(k for k in MCAP_KEYS if k in table.columns)
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library=f"ehs-rt {ehs_rt.__version__}")
        channels = []
        for topic, columns in groups:
            schema = writer.register_schema(
                name=f"ehs_rt.{topic.removeprefix(MCAP_TOPIC_PREFIX)}", encoding="jsonschema",
                data=json.dumps(_json_schema(table, topic, columns)).encode())
            channels.append((writer.register_channel(topic=topic, message_encoding="json",
                                                     schema_id=schema), keys + columns))
        run = table.metadata.get("run", {})
        writer.add_metadata(METADATA_KEY, {
            "json": metadata_json(table),
            **{k: str(run[k]) for k in ("start_utc", "host", "ehs_rt_version", "record_file")
               if k in run},
            **{k: str(table.metadata[k]) for k in ("case", "controller", "gains")
               if k in table.metadata}})
        time_s = table.columns["time_s"]
        templates = ["{" + ",".join(f"{json.dumps(n)}:%s" for n in names) + "}"
                     for _, names in channels]
        for first, end in table.blocks():
            log_ns = np.round((start_s + time_s[first:end]) * 1e9).astype(np.int64).tolist()
            texts = {n: _json_texts(v[first:end]) for n, v in table.columns.items()}
            for (channel, names), template in zip(channels, templates, strict=True):
                for k, row in enumerate(zip(*(texts[n] for n in names), strict=True)):
                    writer.add_message(channel, log_time=log_ns[k], publish_time=log_ns[k],
                                       sequence=first + k, data=(template % row).encode())
            progress.update(end)
        writer.finish()


def _value_to_text(table: Table, name: str) -> dict[str, Any]:
    codes = np.unique(table.columns[name])
    names = table.columns["state_name" if name == "state" else "fault"]
    conversion: dict[str, Any] = {}
    for k, code in enumerate(codes):
        text = names[np.flatnonzero(table.columns[name] == code)[0]] or "none"
        conversion[f"val_{k}"] = int(code)
        conversion[f"text_{k}"] = str(text).encode()
    return conversion


def write_mf4(table: Table, path: Path, progress: Progress) -> Path:
    from asammdf import MDF, Signal

    mdf = MDF(version="4.10")
    start_s = table.start_unix_s
    if start_s is not None:
        mdf.header.start_time = datetime.datetime.fromtimestamp(start_s, datetime.UTC)
    mdf.header.comment = f"<HDcomment><TX>{escape(metadata_json(table))}</TX></HDcomment>"
    time_s = table.columns["time_s"]
    names = [n for n, v in table.columns.items() if n != "time_s" and v.dtype != object]
    conversions = {n: _value_to_text(table, n) for n in CODE_COLUMNS if n in table.columns}
    for first, end in table.blocks():
        if first == 0:
            mdf.append([Signal(table.columns[n][:end], time_s[:end], name=n,
                               unit=table.units.get(n, ""),
                               comment=table.descriptions.get(n, ""),
                               conversion=conversions.get(n)) for n in names],
                       comment="ehs-rt telemetry, one sample per cycle")
        else:
            mdf.extend(0, [(time_s[first:end], None)]
                       + [(table.columns[n][first:end], None) for n in names])
        progress.update(end)
    saved = Path(mdf.save(path, overwrite=True))
    mdf.close()
    return saved


WRITERS: dict[str, Callable[[Table, Path, Progress], object]] = {
    "parquet": write_parquet, "csv": write_csv, "mcap": write_mcap, "mf4": write_mf4}


# --- the command ------------------------------------------------------------------------------

def check_library(fmt: str) -> None:
    """ExportError naming the extra when the format's library is not installed."""
    library = FORMATS[fmt][0]
    if library is None:
        return
    try:
        __import__(library)
    except ImportError as exc:
        raise ExportError(f"--format {fmt} needs {library} ({exc}): {INSTALL_HINT}") from None


def default_out(run: RunData, fmt: str) -> Path:
    """Beside the telemetry: DIR/telemetry.ehst -> DIR/telemetry.parquet."""
    return run.source.with_suffix(FORMATS[fmt][1])


def _temporary(out: Path) -> Path:
    # In the output's directory (the final move is a rename), with the format's suffix
    # (asammdf names its file by the suffix), hidden until complete.
    return out.with_name(f".{out.name}.{os.getpid()}.part{out.suffix}")


def _place(tmp: Path, out: Path, force: bool) -> None:
    """Move the complete file into place; without ``force`` never over an existing one."""
    if force:
        os.replace(tmp, out)
        return
    try:
        os.link(tmp, out)  # fails if out appeared meanwhile
    except FileExistsError:
        raise ExportError(f"{out} exists (use --force to overwrite it)") from None
    except OSError:  # a file system without hard links
        if out.exists():
            raise ExportError(f"{out} exists (use --force to overwrite it)") from None
        os.replace(tmp, out)
        return
    tmp.unlink()


def export(run: RunData, fmt: str, out: Path, *, force: bool = False,
           progress: Progress | None = None) -> list[Path]:
    """Write RUN's export to ``out`` (and, for csv, its metadata to ``out``.json); the paths
    written. ExportError if a library is missing or an output exists (without ``force``)."""
    check_library(fmt)
    outputs = [out] + ([out.with_name(out.name + ".json")] if fmt == "csv" else [])
    for path in outputs:
        if path.is_dir():
            raise ExportError(f"--out {path}: is a directory, expected a file")
        if not path.parent.is_dir():
            raise ExportError(f"--out {path}: the directory {path.parent} does not exist")
        if path.exists() and not force:
            raise ExportError(f"{path} exists (use --force to overwrite it)")
    table = build_table(run)
    progress = progress or Progress(table.rows, f"export {fmt}", "rows", enabled=False)
    tmps = [_temporary(path) for path in outputs]
    try:
        saved = WRITERS[fmt](table, tmps[0], progress)
        if isinstance(saved, Path) and saved != tmps[0]:  # a library that chose its own name
            saved.rename(tmps[0])
        if fmt == "csv":
            tmps[1].write_text(json.dumps(table.metadata, indent=1) + "\n", encoding="utf-8")
        for tmp, path in zip(tmps, outputs, strict=True):
            _place(tmp, path, force)
    finally:
        progress.close()
        for tmp in tmps:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
    return outputs


def cmd_export(args: argparse.Namespace) -> int:
    try:
        check_library(args.format)  # before reading a large file
        run = load_run(args.run)
    except (ExportError, RunFileError) as exc:
        print(f"ehs-rt export: {exc}", file=sys.stderr)
        return 2
    tell_notes("export", run)
    out = Path(args.out) if args.out else default_out(run, args.format)
    progress = Progress(len(run), f"export {args.format}", "rows", interval_s=0.25,
                        enabled=not args.quiet and len(run) >= PROGRESS_MIN_ROWS)
    try:
        written = export(run, args.format, out, force=args.force, progress=progress)
    except ExportError as exc:
        print(f"ehs-rt export: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"ehs-rt export: cannot write {out}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # the partial file is gone already (export's finally)
        print(f"ehs-rt export: interrupted: {out} not written", file=sys.stderr)
        return 130
    for path in written:
        print(path)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``export`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser(
        "export", help="a run's telemetry, timing, states, faults and metadata as Parquet, "
                       "CSV, MCAP or MF4",
        description="Export a run directory (ehs-rt run --run-dir), its telemetry.ehst or an "
                    ".npz for pandas / pyarrow (parquet), a spreadsheet (csv, metadata in "
                    "FILE.json), Foxglove (mcap) or an MDF tool (mf4). Prints the paths "
                    f"written. parquet, mcap and mf4 need the extra: {INSTALL_HINT}.")
    add_run_arg(p)
    p.add_argument("--format", choices=tuple(FORMATS), required=True,
                   help="parquet (pandas, pyarrow), csv, mcap (Foxglove), mf4 (MDF tools)")
    p.add_argument("--out", metavar="FILE", default=None,
                   help="the output file (default: beside the telemetry, e.g. "
                        "DIR/telemetry.parquet)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=cmd_export)
