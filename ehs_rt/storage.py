"""Where a run's files go and how much of the disk they may take.

A run directory is named by the run's start (UTC, sortable: ``20261225T030000Z``) and, under
systemd, the invocation ID (``20261225T030000Z-<INVOCATION_ID>``), inside a state directory
(``ehs-rt run --runs-dir DIR``; the service's ``/var/lib/ehs-rt/runs``). Its telemetry and
its CAN recording rotate (the names of the parts: :func:`ehs_rt.ehst.part_path`), and
:class:`StorageCaps` keeps two totals within their caps (``runtime.yaml: storage``):

- ``max_run_bytes``, the run directory: the oldest closed parts (telemetry or recording,
  by the time they were closed) are deleted first;
- ``max_total_bytes``, the state directory: the oldest whole run directories (by name, i.e.
  start time) first, then, if this run alone is over, its own oldest closed parts.

The files being written and the running run's directory are never deleted; every deletion is
a ``storage_deleted`` warning saying what was deleted, its size, and which cap it kept. The
checks run in the writers' threads (at each rotation) and never in the control loop.
"""

from __future__ import annotations

import contextlib
import datetime
import os
import re
import shutil
import threading
from collections.abc import Callable
from pathlib import Path

from ehs_rt import log
from ehs_rt.ehst import part_base

ROTATE_MARGIN_BYTES = 4096  # a recording's part ends with the frame that reached its size
_RUN_DIR = re.compile(r"^\d{8}T\d{6}Z")  # what new_run_dir names (older runs: anything)


def run_dir_name(start_unix_s: float, invocation_id: str | None = None) -> str:
    """``20261225T030000Z``, or ``20261225T030000Z-<invocation id>`` under systemd."""
    stamp = datetime.datetime.fromtimestamp(start_unix_s, datetime.UTC).strftime(
        "%Y%m%dT%H%M%SZ")
    return f"{stamp}-{invocation_id}" if invocation_id else stamp


def new_run_dir(state_dir: str | os.PathLike[str], start_unix_s: float,
                invocation_id: str | None = None) -> Path:
    """A new run directory in ``state_dir`` (created, with its parents), named by
    :func:`run_dir_name`; a second start in the same second gets ``.1``, ``.2``, ... after
    the name (a restart never shares a directory with the run that crashed)."""
    state = Path(state_dir)
    state.mkdir(parents=True, exist_ok=True)
    name = run_dir_name(start_unix_s, invocation_id)
    n = 0
    while True:
        candidate = state / (name if n == 0 else f"{name}.{n}")
        try:
            candidate.mkdir()
            return candidate
        except FileExistsError:
            n += 1


def tree_bytes(path: Path) -> int:
    """Bytes of the regular files under ``path`` (a file: its own); what vanishes meanwhile
    counts 0."""
    try:
        if not path.is_dir():
            return path.stat().st_size
    except OSError:
        return 0
    total = 0
    for root, _dirs, files in os.walk(path):
        for name in files:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(root, name)).st_size
    return total


class StorageCaps:
    """Keeps a run directory, and the state directory it lies in, within their caps (0: no
    cap) by deleting what is oldest and not being written. ``current(name, path)`` tells
    which file a writer writes now (its closed parts become deletable); ``enforce(why)``
    checks both caps. Thread-safe: the telemetry writer and the recorder call it from their
    own threads. ``warn(event, **values)`` defaults to the run's log."""

    def __init__(self, run_dir: str | os.PathLike[str], max_run_bytes: int = 0,
                 state_dir: str | os.PathLike[str] | None = None, max_total_bytes: int = 0,
                 warn: Callable[..., object] | None = None):
        self.run_dir = Path(run_dir)
        self.state_dir = Path(state_dir) if state_dir is not None else None
        self.max_run_bytes = int(max_run_bytes)
        self.max_total_bytes = int(max_total_bytes) if state_dir is not None else 0
        self.deleted: list[dict] = []  # what was deleted, as logged
        self._warn = warn
        self._current: dict[str, Path] = {}
        self._limits: dict[str, int] = {}
        self._lock = threading.Lock()

    def current(self, name: str, path: str | os.PathLike[str], rotate_bytes: int = 0) -> None:
        """The file ``name`` (telemetry, recording) writes now: never deleted. It grows up
        to ``rotate_bytes`` before its next rotation: the caps keep room for that (0: it
        rotates by age only, and the periodic checks follow its growth)."""
        with self._lock:
            self._current[name] = Path(path).absolute()
            self._limits[name] = int(rotate_bytes)

    def _headroom(self) -> int:
        """What the files being written may still grow before they rotate, plus a margin for
        the last frame or chunk past the size (python-can rotates once it is reached)."""
        room = 0
        for name, path in self._current.items():
            limit = self._limits.get(name, 0)
            if limit > 0:
                room += max(limit - tree_bytes(path), 0) + ROTATE_MARGIN_BYTES
        return room

    @property
    def active(self) -> bool:
        return self.max_run_bytes > 0 or self.max_total_bytes > 0

    def enforce(self, why: str = "check") -> list[dict]:
        """Delete until both totals are within their caps (as far as deleting what is not
        being written can); returns what this call deleted."""
        if not self.active:
            return []
        with self._lock:
            done: list[dict] = []
            # Room for the files being written to reach their rotation: the cap holds until
            # the next check, not only at this one.
            room = self._headroom()
            if self.max_run_bytes > 0:
                self._trim_run(self.max_run_bytes - room, "max_run_bytes", self.max_run_bytes,
                               why, done)
            if self.max_total_bytes > 0 and self.state_dir is not None:
                self._trim_state(self.max_total_bytes - room, why, done)
            self.deleted += done
            return done

    def _closed_parts(self) -> list[Path]:
        """The run directory's closed parts, oldest first (by the time they were closed)."""
        current = set(self._current.values())
        bases = {part_base(p) for p in current}
        parts = []
        with contextlib.suppress(OSError):
            for entry in self.run_dir.iterdir():
                entry = entry.absolute()
                if entry in current or not entry.is_file():
                    continue
                if part_base(entry) in bases and part_base(entry) != entry:
                    with contextlib.suppress(OSError):
                        parts.append((entry.stat().st_mtime, entry.name, entry))
        return [p for _, _, p in sorted(parts)]

    def _trim_run(self, target: int, key: str, cap: int, why: str, done: list[dict],
                  over_by: int | None = None) -> int:
        """Delete the oldest closed parts until the run directory is within ``target`` (the
        cap ``key`` = ``cap`` less the room the files being written need; with ``over_by``:
        until that many bytes are freed); returns the bytes freed."""
        freed = 0
        total = tree_bytes(self.run_dir)
        for part in self._closed_parts():
            if (over_by is None and total <= target) or (over_by is not None
                                                         and freed >= over_by):
                break
            size = tree_bytes(part)
            try:
                part.unlink()
            except OSError as exc:
                self._say(path=str(part), bytes=size, cap=key, error=str(exc))
                continue
            done.append(self._say(path=str(part), bytes=size, cap=key, limit_bytes=cap,
                                  reason=f"{key} {cap}: {total} bytes, and "
                                         f"{max(cap - target, 0)} kept free for the files "
                                         f"being written to reach their rotation: the "
                                         f"oldest closed part deleted ({why})",
                                  total_bytes=total - size))
            total -= size
            freed += size
        return freed

    def _trim_state(self, target: int, why: str, done: list[dict]) -> None:
        cap, state = self.max_total_bytes, self.state_dir
        run_dir = self.run_dir.absolute()
        others = []
        with contextlib.suppress(OSError):
            for entry in state.iterdir():
                entry = entry.absolute()
                if entry != run_dir and entry.is_dir():
                    # Run directories by their start (the name); any other (an older scheme's
                    # invocation ID) by its time, before them.
                    key = entry.name if _RUN_DIR.match(entry.name) else ""
                    with contextlib.suppress(OSError):
                        others.append((key, entry.stat().st_mtime, entry))
        total = tree_bytes(state)
        for _key, _mtime, entry in sorted(others):
            if total <= target:
                return
            size = tree_bytes(entry)
            shutil.rmtree(entry, ignore_errors=True)
            freed = size - tree_bytes(entry)  # 0 if it could not be deleted
            total -= freed
            done.append(self._say(path=str(entry), bytes=size, cap="max_total_bytes",
                                  limit_bytes=cap,
                                  reason=f"max_total_bytes {cap}: {total + freed} bytes, and "
                                         f"{max(cap - target, 0)} kept free for the files "
                                         f"being written: the oldest run directory deleted "
                                         f"({why})", total_bytes=total))
        if total > target:  # this run alone is over: its own oldest closed parts
            self._trim_run(target, "max_total_bytes", cap, why, done, over_by=total - target)

    def _say(self, **values: object) -> dict:
        warn = self._warn if self._warn is not None else log.get().warning
        with contextlib.suppress(Exception):  # a report that fails must not stop a writer
            warn("storage_deleted", **values)
        return values
