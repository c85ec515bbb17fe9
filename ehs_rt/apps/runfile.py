"""A run's telemetry as the commands that read it back see it (plot, export, identify): a run
directory, its ``telemetry.ehst`` (or any of its rotated parts: all of them are read, in
order, as one run) or an ``.npz``, loaded with a message that says what is wrong with a
missing, empty, cut or corrupt file, or a part missing between two others."""

from __future__ import annotations

import argparse
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ehs_rt.ehst import PartGapError, lost_in_tail, part_paths, read_parts, read_telemetry
from ehs_rt.record import TEL_COLUMNS
from ehs_rt.runtime import STATE_NAMES, TELEMETRY_FILE
from ehs_rt.safety import CAUSE_NAMES


class RunFileError(ValueError):
    """RUN cannot be plotted: missing, empty, not telemetry, or without the columns."""


@dataclass
class RunData:
    """One run's columns (by TEL / SAFETY / TIMING column name) and what is known of it."""

    source: Path
    kind: str  # "telemetry" or "npz"
    columns: dict[str, np.ndarray]
    meta: dict
    truncated: bool = False
    lost_rows: int | None = 0  # rows in a damaged or cut tail (None: not known exactly)
    missing_rows: int = 0  # gaps inside the file (the writer fell a ring behind)
    row_index: np.ndarray | None = None  # the telemetry file's push number of each row
    notes: list[str] = field(default_factory=list)
    version: int = 0  # the telemetry file's format version (0: an .npz)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def has(self, name: str) -> bool:
        return name in self.columns

    def __len__(self) -> int:
        return len(self.columns["time_s"])

    @property
    def period_s(self) -> float:
        period = self.meta.get("period_s")
        if period:
            return float(period)
        t = self.columns["time_s"]
        return float(np.median(np.diff(t))) if len(t) > 1 else float("nan")

    @property
    def time_s(self) -> np.ndarray:
        return self.columns["time_s"]


# --- loading ------------------------------------------------------------------------------

def _load_telemetry(path: Path) -> RunData:
    try:
        data = read_parts(path)
    except PartGapError as exc:
        raise RunFileError(f"{exc}: the parts do not join into one run") from None
    except ValueError as exc:
        raise RunFileError(f"{exc} (corrupt, or another kind of file)") from None
    except OSError as exc:
        raise RunFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if data.file_bytes == 0:
        raise RunFileError(f"{path}: empty file (0 bytes): the run wrote nothing")
    if not data.columns:
        raise RunFileError(f"{path}: the file ends inside its header ({data.file_bytes} "
                           "bytes): the run stopped as it started; nothing to plot")
    missing = [c for c in TEL_COLUMNS if c not in data.columns]
    if missing:
        raise RunFileError(f"{path}: not the runtime's telemetry: no column(s) "
                           f"{', '.join(missing)}")
    lost, exact = 0, True
    for part in data.truncated_parts:  # each part's own readable prefix
        part_lost, part_exact = lost_in_tail(part, _valid_bytes(part))
        lost, exact = lost + part_lost, exact and part_exact
    what = f"{lost} row(s)" if exact else f"at least {lost} row(s)"  # in the headers left
    if len(data) == 0:
        raise RunFileError(f"{path}: no rows: the run wrote its header but no complete "
                           f"chunk of telemetry ({what} in a cut or damaged chunk)")
    run = RunData(path, "telemetry", data.as_dict(), dict(data.meta), data.truncated,
                  lost if exact else None, data.missing_rows, row_index=data.row_index,
                  version=data.version)
    if len(data.parts) > 1:
        run.notes.append(f"{len(data.parts)} rotated parts read as one run ("
                         f"{data.parts[0].name} to {data.parts[-1].name})")
    if data.first_part > 0:
        run.notes.append(f"parts 0 to {data.first_part - 1} are not here (deleted by the "
                         f"storage cap, docs/operator.md): the run's first "
                         f"{int(data.row_index[0]) if len(data) else '?'} rows are missing")
    if data.truncated:
        where = (f" ({', '.join(p.name for p in data.truncated_parts)})"
                 if len(data.parts) > 1 else "")
        run.notes.append(f"truncated file{where}: {len(data)} rows read; lost: the {what} "
                         f"of the cut or damaged chunk(s) in the last "
                         f"{data.file_bytes - data.valid_bytes} bytes, and any written after")
    if data.missing_rows:
        run.notes.append(f"{data.missing_rows} row(s) missing inside the file (the writer "
                         "fell a ring behind)")
    return run


def _valid_bytes(part: Path) -> int:
    return read_telemetry(part).valid_bytes


def _load_npz(path: Path) -> RunData:
    if path.stat().st_size == 0:
        raise RunFileError(f"{path}: empty file (0 bytes)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise RunFileError(f"{path}: not a readable .npz file: {exc}") from None
    missing = [c for c in TEL_COLUMNS if c not in arrays]
    if missing:
        raise RunFileError(f"{path}: not the telemetry of ehs-rt run/simulate --out: no "
                           f"column(s) {', '.join(missing)}")
    columns = {c: np.asarray(arrays[c], dtype=float) for c in TEL_COLUMNS}
    if len(columns["time_s"]) == 0:
        raise RunFileError(f"{path}: no rows")
    meta = {k: v.item() for k, v in arrays.items() if k not in columns and v.ndim == 0}
    run = RunData(path, "npz", columns, meta)
    run.notes.append(".npz: the TEL columns only (no states, faults or timing)")
    return run


def load_run(run: str | Path) -> RunData:
    """RUN as a run directory, a telemetry file or an .npz; RunFileError says what is wrong."""
    path = Path(run)
    if path.is_dir():
        if not part_paths(path / TELEMETRY_FILE):
            raise RunFileError(f"{path}: no {TELEMETRY_FILE} in this directory, nor a "
                               "rotated part of it (a run directory is written by ehs-rt run "
                               "--run-dir DIR or --runs-dir DIR)")
        path = path / TELEMETRY_FILE
    elif not path.exists() and not part_paths(path):
        raise RunFileError(f"{path}: no such file or directory")
    return _load_npz(path) if path.suffix == ".npz" else _load_telemetry(path)


def cause_name(run: RunData, code: int) -> str:
    """The fault cause of ``code`` (the run's own table, else today's)."""
    names = run.meta.get("causes") or CAUSE_NAMES
    return names[code] if 0 <= code < len(names) else f"code {code}"


def state_name(run: RunData, code: int) -> str:
    """The runtime state of ``code`` (the run's own table, else today's)."""
    names = run.meta.get("states") or STATE_NAMES
    return names[code] if 0 <= code < len(names) else f"state {code}"


def add_run_arg(p: argparse.ArgumentParser) -> None:
    """The RUN argument of a command that reads a run back (:func:`load_run`)."""
    p.add_argument("run", metavar="RUN",
                   help="a run directory, a telemetry.ehst file or any of its rotated parts "
                        "(all parts are read, in order, as one run), or an .npz file")


def tell_notes(command: str, run: RunData) -> None:
    """What the loading noticed (a cut tail, missing rows, an .npz's columns), on stderr."""
    for note in run.notes:
        print(f"ehs-rt {command}: {run.source}: {note}", file=sys.stderr)
