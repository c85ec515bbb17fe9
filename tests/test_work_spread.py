"""tools/work_spread.py: its runs alternate over checkouts and spins, pass the spin on to
`ehs-rt run`, and read the figures the run wrote. The checkouts here are stand-ins whose
`.venv/bin/ehs-rt` writes a metrics file, so the test times nothing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TOOL = REPO / "tools" / "work_spread.py"

FAKE = '''#!{python}
import glob, json, sys
args = sys.argv[1:]
with open({log!r}, "a") as f:
    f.write(json.dumps(args) + "\\n")
spin = float(args[args.index("--spin") + 1]) if "--spin" in args else 0.0
work = {work}
for cmdline in glob.glob("/proc/[0-9]*/cmdline"):  # tools/busy.py running beside this run
    try:
        if b"busy.py" in open(cmdline, "rb").read():
            work += {busy_add}
            break
    except OSError:
        pass
timing = {{"work_us": {{"p50": work + 1000 * spin, "p99": 2 * work}},
          "wake_latency_us": {{"p50": 1.0, "p99": 2.0}}, "startup_to_first_cycle_s": 0.0}}
with open(args[args.index("--metrics-json") + 1], "w") as f:
    json.dump({{"timing": timing}}, f)
'''


def _checkout(root: Path, name: str, work_us: float, log: Path, busy_add_us: float = 0.0
              ) -> Path:
    exe = root / name / ".venv" / "bin" / "ehs-rt"
    exe.parent.mkdir(parents=True)
    exe.write_text(FAKE.format(python=sys.executable, log=str(log), work=work_us,
                               busy_add=busy_add_us))
    exe.chmod(0o755)
    return exe.parents[2]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True,
                          timeout=120, env={**os.environ})


def test_spins_alternate_and_reach_the_run(tmp_path):
    log = tmp_path / "calls.jsonl"
    a = _checkout(tmp_path, "a", 50.0, log)
    b = _checkout(tmp_path, "b", 80.0, log)
    proc = _run("--runs", "2", "--seconds", "1", "--spin", "0,0.002", str(a), str(b))
    assert proc.returncode == 0, proc.stderr
    calls = [json.loads(line) for line in log.read_text().splitlines()]
    spins = [c[c.index("--spin") + 1] for c in calls]
    assert spins == ["0.0", "0.002"] * 4  # per run: a at each spin, then b at each spin
    out = proc.stdout
    # The median lines: each variant's own figures (the stand-in adds 1000 x spin to p50).
    assert f"[1] {a} spin 0.002 s: median of p50 52.0 us" in out, out
    assert f"[2] {b} spin 0 s: median of p50 80.0 us" in out, out
    assert f"[3] {b} spin 0.002 s: median of p50 82.0 us" in out, out
    assert "wake-up p99 2.0 us" in out


def test_without_spin_the_run_keeps_the_configs(tmp_path):
    log = tmp_path / "calls.jsonl"
    a = _checkout(tmp_path, "a", 50.0, log)
    proc = _run("--runs", "1", "--seconds", "1", str(a))
    assert proc.returncode == 0, proc.stderr
    assert "--spin" not in log.read_text()
    assert f"[0] {a}: median of p50 50.0 us" in proc.stdout


def test_a_bad_spin_is_refused_with_what_is_allowed(tmp_path):
    a = _checkout(tmp_path, "a", 50.0, tmp_path / "calls.jsonl")
    for bad, said in (("fast", "seconds, comma-separated"), ("0,0.02", "below 0.01 s"),
                      ("-0.001", "from 0")):
        proc = _run("--runs", "1", "--seconds", "1", "--spin", bad, str(a))
        assert proc.returncode != 0
        assert said in proc.stderr, proc.stderr
    assert not (tmp_path / "calls.jsonl").exists()  # refused before any run


def test_busy_runs_alternate_and_the_shifts_are_compared(tmp_path):
    """--busy: each checkout quiet, then beside tools/busy.py (the stand-in's work grows by
    its busy_add while a busy.py process exists), and the shifts against the first's."""
    log = tmp_path / "calls.jsonl"
    old = _checkout(tmp_path, "old", 100.0, log, busy_add_us=40.0)
    new = _checkout(tmp_path, "new", 60.0, log, busy_add_us=10.0)
    proc = _run("--runs", "2", "--seconds", "1", "--busy", "1", str(old), str(new))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert f"[1] {old} busy 1: median of p50 140.0 us" in out, out
    assert f"[2] {new}: median of p50 60.0 us" in out, out
    assert f"{old}: busy 1 moves the median of p50 by +40.0 us (100.0 -> 140.0)" in out, out
    assert (f"{new}: busy 1 moves the median of p50 by +10.0 us (60.0 -> 70.0), 0.25 x the "
            "first checkout's +40.0 us") in out, out
    assert len(log.read_text().splitlines()) == 8  # 2 rounds x 2 checkouts x quiet, busy


def test_one_checkout_given_twice_is_compared_with_itself(tmp_path):
    """`. .` with --busy: two checkouts by position, so the second's shift is set against
    the first's (1.00 x), not merged with it."""
    a = _checkout(tmp_path, "a", 50.0, tmp_path / "calls.jsonl", busy_add_us=20.0)
    proc = _run("--runs", "1", "--seconds", "1", "--busy", "1", str(a), str(a))
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stdout.splitlines() if "moves the median" in line]
    assert lines == [f"{a}: busy 1 moves the median of p50 by +20.0 us (50.0 -> 70.0)",
                     f"{a}: busy 1 moves the median of p50 by +20.0 us (50.0 -> 70.0), 1.00 x "
                     "the first checkout's +20.0 us"], proc.stdout
