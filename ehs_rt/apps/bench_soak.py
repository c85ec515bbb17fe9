"""``ehs-rt bench --soak``: the controller as a process for a long run, watched from outside.

A leak or a slow drift shows only over minutes: resident memory that grows, file
descriptors or threads that pile up, timing that degrades as the heap or a queue grows. The
soak starts ``ehs-rt run --backend virtual`` (the real command, the simulated plant over the
in-process bus) for ``--soak-duration`` seconds, samples its /proc entry every second (RSS,
open fds, threads) and afterwards reads the run's telemetry (``--run-dir``) for the timing of
every cycle. It reports, per window of ``--soak-window`` seconds, the memory and fd figures
and the work and wake-up percentiles, each also as a ratio to the first window after warm-up
(the baseline of the same run), and the RSS trend in MB/h from a straight-line fit. The
machine is shared: absolute figures are what this run saw; the ratios and the trend are the
result.

With ``--soak-rotate BYTES`` the run also records every frame (``--record frames.log``) and
its telemetry and recording rotate at BYTES within a run-directory cap
(``--soak-cap BYTES``): afterwards every part is read back and the soak checks that no row
and no frame was lost across the files (the rows of the parts the cap deleted counted from
their rotation records, the rest read: consecutive cycle indices, one SYNC per cycle with
consecutive counters), that the run directory stayed within the cap (its size sampled every
second), and reports the longest cycle near each rotation against the rest of the run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ehs_rt import runtime
from ehs_rt.apps.bench_sim import machine_info
from ehs_rt.apps.run import format_fault
from ehs_rt.drivers.codec import frame_map
from ehs_rt.drivers.recorder import read_recording, recording_parts
from ehs_rt.ehst import read_parts
from ehs_rt.loop.stats import summarize_us
from ehs_rt.progress import Progress
from ehs_rt.storage import tree_bytes

SAMPLE_S = 1.0  # the /proc sampling interval

# What a soak passes: flat memory and descriptors, no timing trend. The RSS growth bound is
# what the in-memory window (runtime.MEMORY_WINDOW_S) allows before it is full plus margin;
# the p99 bound is the noise between minutes on this shared machine.
GOALS = {"rss_growth_mb_per_h_after_window": 20.0, "fd_growth": 0, "thread_growth": 0,
         "work_p99_ratio_max": 2.0, "fault_count": 0}


def _proc_sample(pid: int) -> tuple[float, int, int] | None:
    """RSS (MB), open fds and threads of a live process; None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    if "VmRSS" not in fields:  # exited, not yet reaped (a zombie has no memory)
        return None
    rss_mb = int(fields["VmRSS"].split()[0]) / 1024.0
    return rss_mb, fds, int(fields["Threads"])


ROTATION_WINDOW_S = (-0.5, 1.0)  # the cycles "near" a rotation: from its time, before, after
RECORDING = "frames.log"


def rotation_args(rotate_bytes: float, cap_bytes: float) -> tuple[str, ...]:
    """The run's flags of a soak with rotation: record, rotate both files, cap the run."""
    storage = {"telemetry_rotate_bytes": rotate_bytes, "recording_rotate_bytes": rotate_bytes,
               "max_run_bytes": cap_bytes}
    return ("--record", RECORDING, *(a for key, value in storage.items()
                                     for a in ("--set", f"runtime.storage.{key}={value:g}")))


def soak(duration_s: float, window_s: float, run_args: tuple[str, ...] = (),
         progress: bool = True, rotate_bytes: float = 0.0, cap_bytes: float = 0.0,
         config=None) -> dict:
    """Run and watch; the figures as a dict (see the module's docstring)."""
    with tempfile.TemporaryDirectory(prefix="ehs-soak-") as tmp:
        runs_dir = Path(tmp) / "runs"
        metrics_path = Path(tmp) / "metrics.json"
        if rotate_bytes > 0:
            run_args = (*run_args, *rotation_args(rotate_bytes, cap_bytes))
        cmd = [sys.executable, "-m", "ehs_rt.apps.cli", "run", "--backend", "virtual",
               "--quiet", "--duration", f"{duration_s:g}", "--channel", f"soak-{os.getpid()}",
               "--runs-dir", str(runs_dir), "--metrics-json", str(metrics_path), *run_args]
        started = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True)
        samples: list[tuple[float, float, int, int]] = []  # (s since start, rss, fds, threads)
        bar = Progress(duration_s, "soak", "s", enabled=progress, interval_s=1.0)
        dir_bytes_max = 0
        while proc.poll() is None:
            got = _proc_sample(proc.pid)
            if got is not None:
                t = time.monotonic() - started
                samples.append((t, *got))
                bar.update(min(t, duration_s))
            dir_bytes_max = max(dir_bytes_max, tree_bytes(runs_dir))
            time.sleep(SAMPLE_S)
        bar.close()
        err = proc.stderr.read()
        # A fault (exit 3) is a finding of the soak, not the end of it: with on_fault: hold
        # the run went on in the safe state, and its memory and descriptors still count.
        if proc.returncode not in (runtime.EXIT_OK, runtime.EXIT_FAULT):
            raise RuntimeError(f"the soaked run ended with status {proc.returncode}: "
                               f"{err.strip()[-2000:]}")
        metrics = json.loads(metrics_path.read_text())
        run_dir = Path(metrics["run_dir"])
        tel = read_parts(run_dir)
        figures = summarize(samples, tel, metrics, duration_s, window_s)
        if rotate_bytes > 0:
            figures["rotation"] = rotation_figures(run_dir, tel, metrics, cap_bytes,
                                                   dir_bytes_max, config)
    return figures


def _deleted_count(rotations: list[dict], deleted: set[str], key: str) -> int:
    return sum(r[key] for r in rotations if r["path"] in deleted)


def rotation_figures(run_dir: Path, tel, metrics: dict, cap_bytes: float,
                     dir_bytes_max: int, config=None) -> dict:
    """What the rotation kept and lost (module docstring): counts, SYNCs, the cap, and the
    longest cycles near the rotations."""
    storage = metrics["storage"]
    deleted = {d["path"] for d in storage.get("deleted", [])}
    cycles = int(metrics["cycles"])
    rows_deleted = _deleted_count(storage.get("telemetry_rotations", []), deleted, "rows")
    frames_deleted = _deleted_count(storage.get("recording_rotations", []), deleted, "frames")
    parts = recording_parts(run_dir / RECORDING)
    sync_id = frame_map(config)["SYNC"].frame_id if config is not None else 0x080
    # A SYNC counter that skips is a cycle the scheduler skipped (after an overrun) or a SYNC
    # lost from the recording: the skips must not exceed the run's missed cycles.
    frames_read = syncs = counter_skips = 0
    last_counter = None
    for msg in read_recording(run_dir / RECORDING):
        frames_read += 1
        if msg.arbitration_id == sync_id and not msg.is_error_frame:
            syncs += 1
            counter = msg.data[0]
            if last_counter is not None:
                counter_skips += (counter - last_counter - 1) % 256
            last_counter = counter
    row_index = tel.row_index
    consecutive = bool(len(row_index) == 0 or np.all(np.diff(row_index) == 1))
    # The cycles near each rotation, by its wall-clock time against the run's start.
    start_unix_s = float(tel.run.get("start_unix_s", float("nan")))
    period_s = float(tel.meta["period_s"])
    near = np.zeros(len(tel), dtype=bool)
    cycle_of_row = row_index
    times = [r["unix_s"] for key in ("telemetry_rotations", "recording_rotations")
             for r in storage.get(key, [])]
    for t in times:
        k = (t - start_unix_s) / period_s
        lo, hi = k + ROTATION_WINDOW_S[0] / period_s, k + ROTATION_WINDOW_S[1] / period_s
        near |= (cycle_of_row >= lo) & (cycle_of_row <= hi)
    period = tel["period_s"]
    work = tel["work_s"]

    def worst(mask: np.ndarray, column: np.ndarray) -> float:
        values = column[mask]
        values = values[np.isfinite(values)]
        return float(values.max() * 1e6) if len(values) else float("nan")

    return {
        "cycles": cycles, "telemetry_parts": storage.get("telemetry_parts"),
        "telemetry_parts_left": len(tel.parts), "rows_read": len(tel),
        "rows_in_deleted_parts": rows_deleted,
        "rows_lost": cycles - len(tel) - rows_deleted,
        "first_row_read": int(row_index[0]) if len(row_index) else None,
        "rows_consecutive": consecutive and (len(row_index) == 0
                                             or int(row_index[0]) == rows_deleted),
        "recording_parts": storage.get("recording_parts"), "recording_parts_left": len(parts),
        "frames_written": storage.get("recording_frames"), "frames_read": frames_read,
        "frames_in_deleted_parts": frames_deleted,
        "frames_lost": storage.get("recording_frames", 0) - frames_read - frames_deleted,
        "recording_lost": metrics.get("recording_lost"),
        "telemetry_lost": metrics.get("telemetry_lost"),
        "syncs_read": syncs, "sync_counter_skips": counter_skips,
        "missed_cycles": int(metrics["timing"].get("missed_cycles", 0)),
        "syncs_expected": cycles if frames_deleted == 0 else None,
        "deleted_files": len(deleted), "cap_bytes": cap_bytes,
        "run_dir_bytes_max_sampled": dir_bytes_max, "run_dir_bytes_end": tree_bytes(run_dir),
        "rotations": len(times), "cycles_near_rotations": int(near.sum()),
        "period_max_us_near_rotations": worst(near, period),
        "period_max_us_elsewhere": worst(~near, period),
        "work_max_us_near_rotations": worst(near, work),
        "work_max_us_elsewhere": worst(~near, work),
        "work_p99_us_elsewhere": (summarize_us(work[~near & np.isfinite(work)])["p99"]
                                  if (~near).any() else float("nan")),
    }


def format_rotation(r: dict) -> str:
    """The rotation check's figures and its verdict."""
    ok = (r["rows_lost"] == 0 and r["rows_consecutive"] and r["frames_lost"] == 0
          and r["recording_lost"] == 0 and r["telemetry_lost"] == 0
          and r["sync_counter_skips"] <= r["missed_cycles"]
          and r["syncs_expected"] in (None, r["syncs_read"])
          and (r["cap_bytes"] <= 0 or r["run_dir_bytes_max_sampled"] <= r["cap_bytes"]))
    return "\n".join([
        f"rotation: {r['rotations']} rotations; telemetry {r['telemetry_parts']} parts "
        f"({r['telemetry_parts_left']} left), recording {r['recording_parts']} parts "
        f"({r['recording_parts_left']} left), {r['deleted_files']} deleted by the cap",
        f"rows: {r['cycles']} cycles = {r['rows_read']} read + {r['rows_in_deleted_parts']} "
        f"in deleted parts; lost {r['rows_lost']}; consecutive from row "
        f"{r['first_row_read']}: {r['rows_consecutive']}",
        f"frames: {r['frames_written']} written = {r['frames_read']} read + "
        f"{r['frames_in_deleted_parts']} in deleted parts; lost {r['frames_lost']} (recorder: "
        f"{r['recording_lost']}); {r['syncs_read']} SYNCs read (one a cycle: "
        f"{r['syncs_expected'] if r['syncs_expected'] is not None else 'parts deleted'}), "
        f"counter skips {r['sync_counter_skips']} (cycles the scheduler skipped: "
        f"{r['missed_cycles']})",
        f"size: run directory at most {r['run_dir_bytes_max_sampled'] / 1e6:.1f} MB sampled, "
        f"{r['run_dir_bytes_end'] / 1e6:.1f} MB at the end; cap {r['cap_bytes'] / 1e6:g} MB",
        f"cycles near a rotation ({r['cycles_near_rotations']}): longest period "
        f"{r['period_max_us_near_rotations']:.0f} us, work {r['work_max_us_near_rotations']:.0f}"
        f" us; elsewhere: period {r['period_max_us_elsewhere']:.0f} us, work max "
        f"{r['work_max_us_elsewhere']:.0f} us (p99 {r['work_p99_us_elsewhere']:.0f} us)",
        f"rotation check: {'passed' if ok else 'FAILED'}"])


def summarize(samples: list[tuple[float, float, int, int]], tel, metrics: dict,
              duration_s: float, window_s: float) -> dict:
    """Per-window figures, ratios to the first window after warm-up, and the trends."""
    sample = np.array(samples, dtype=float).reshape(-1, 4)
    # The process's age at its first cycle: the /proc samples before it are start-up.
    first_cycle_s = float(metrics["timing"]["startup_to_first_cycle_s"])
    time_s = tel["time_s"]
    period_s = float(tel.meta["period_s"])
    windows = []
    n_windows = max(1, int(np.ceil(duration_s / window_s - 1e-9)))
    for w in range(n_windows):
        lo, hi = w * window_s, min((w + 1) * window_s, duration_s)
        rows = (time_s >= lo) & (time_s < hi)
        in_w = (sample[:, 0] >= first_cycle_s + lo) & (sample[:, 0] < first_cycle_s + hi)
        if not rows.any() or not in_w.any():
            continue
        work = summarize_us(tel["work_s"][rows])
        wake = summarize_us(tel["wake_latency_s"][rows])
        t = time_s[rows]
        # Cycles the scheduler skipped (after an overrun): gaps in the rows' times.
        missed = int(np.round(np.diff(t) / period_s).astype(int).clip(1).sum()
                     - (len(t) - 1)) if len(t) > 1 else 0
        windows.append({"from_s": lo, "to_s": hi, "cycles": int(rows.sum()),
                        "missed_cycles": missed,
                        "rss_mb_mean": float(sample[in_w, 1].mean()),
                        "rss_mb_max": float(sample[in_w, 1].max()),
                        "fds_max": int(sample[in_w, 2].max()),
                        "threads_max": int(sample[in_w, 3].max()),
                        "work_us": work, "wake_latency_us": wake})
    base = windows[1] if len(windows) > 2 else windows[0]  # the first is warm-up
    for w in windows:
        w["rss_ratio"] = w["rss_mb_mean"] / base["rss_mb_mean"]
        w["work_p99_ratio"] = w["work_us"]["p99"] / base["work_us"]["p99"]
        w["wake_p99_ratio"] = w["wake_latency_us"]["p99"] / base["wake_latency_us"]["p99"]
    # The trend after the in-memory window has filled (before it, memory grows by design).
    memory_window_s = runtime.MEMORY_WINDOW_S
    late = sample[:, 0] >= first_cycle_s + memory_window_s + window_s
    if late.sum() >= 10:
        slope_mb_per_s = float(np.polyfit(sample[late, 0], sample[late, 1], 1)[0])
        growth = slope_mb_per_s * 3600.0
    else:
        growth = float("nan")
    active = sample[:, 0] >= first_cycle_s
    figures = {
        "duration_s": duration_s, "window_s": window_s, "cycles": len(tel),
        "rate_hz": 1.0 / period_s, "memory_window_s": memory_window_s,
        "windows": windows, "baseline_window": windows.index(base),
        "rss_growth_mb_per_h_after_window": growth,
        "fd_growth": int(sample[active, 2].max() - sample[active, 2][0]),
        "thread_growth": int(sample[active, 3].max() - sample[active, 3][0]),
        "work_p99_ratio_max": max(w["work_p99_ratio"] for w in windows),
        "final_state": metrics["final_state"], "machine": machine_info(),
        "faults": metrics["faults"], "fault_count": len(metrics["faults"]),
    }
    # A figure the run was too short for (the trend needs the memory window filled) is not
    # measured: neither met nor failed.
    figures["goals"] = {key: {"limit": limit, "value": figures[key],
                              "met": None if figures[key] != figures[key]
                              else bool(figures[key] <= limit)}
                        for key, limit in GOALS.items()}
    return figures


def format_soak(f: dict) -> str:
    """The per-window table and the verdict."""
    lines = [f"soak: {f['duration_s']:g} s at {f['rate_hz']:g} Hz, {f['cycles']} cycles, "
             f"windows of {f['window_s']:g} s (ratios to window {f['baseline_window'] + 1})",
             f"{'window':>10} {'RSS MB':>8} {'ratio':>6} {'fds':>4} {'thr':>4} "
             f"{'work p50':>9} {'p99':>7} {'ratio':>6} {'wake p99':>9} {'ratio':>6} "
             f"{'missed':>6}"]
    for w in f["windows"]:
        lines.append(f"{w['from_s']:>4.0f}-{w['to_s']:<4.0f}s {w['rss_mb_mean']:>8.1f} "
                     f"{w['rss_ratio']:>6.3f} {w['fds_max']:>4} {w['threads_max']:>4} "
                     f"{w['work_us']['p50']:>9.1f} {w['work_us']['p99']:>7.1f} "
                     f"{w['work_p99_ratio']:>6.2f} {w['wake_latency_us']['p99']:>9.1f} "
                     f"{w['wake_p99_ratio']:>6.2f} {w['missed_cycles']:>6}")
    lines += [format_fault(fault) for fault in f["faults"]]
    for key, g in f["goals"].items():
        if g["met"] is None:
            lines.append(f"{key}: not measured (the run needs more than "
                         f"{f['memory_window_s']:g} s + one window)")
            continue
        value = g["value"]
        shown = f"{value:.2f}" if isinstance(value, float) else str(value)
        lines.append(f"{key}: {shown} (goal <= {g['limit']:g}) "
                     f"{'met' if g['met'] else 'NOT MET'}")
    return "\n".join(lines)


def bench_soak(duration_s: float, window_s: float, json_path: str | None = None,
               run_args: tuple[str, ...] = (), rotate_bytes: float = 0.0,
               cap_bytes: float = 0.0, config=None) -> int:
    """``ehs-rt bench --soak``: 0 when every goal measured is met (and, with rotation, the
    rotation check passed), 1 otherwise."""
    figures = soak(duration_s, window_s, run_args, rotate_bytes=rotate_bytes,
                   cap_bytes=cap_bytes, config=config)
    print(format_soak(figures))
    passed = all(g["met"] is not False for g in figures["goals"].values())
    if "rotation" in figures:
        text = format_rotation(figures["rotation"])
        print(text)
        passed = passed and text.endswith("passed")
    if json_path:
        Path(json_path).write_text(json.dumps(figures, indent=1) + "\n")
    return 0 if passed else 1
