"""The adversarial harness: the process-level abuse of `ehs-rt run`, repeated at random times.

    python tools/adversarial.py [--runs N] [--seed S] [--quick] [--json FILE] [--only NAME ...]

Each scenario starts the real command (`python -m ehs_rt.apps.cli run --backend virtual`,
the simulated plant over the in-process bus, with `--record` and `--run-dir`) and abuses it
the way a deployment can: a terminating signal at a random moment (start-up included), a
storm of SIGUSR1, a stdout reader that goes away or never reads, a disk that is full. After
each run it checks what the issue of record asks for: the exit status, the valves' last
frames on the bus (the safe command, 0 V), and that the telemetry file holds every cycle the
run counted (no rows lost). `--quick` is the reduced form that CI runs
(tests/test_adversarial.py): one run per scenario at fixed moments. The full run's table is
in docs/safety.md ("The adversarial harness"). Bus abuse (a third node, floods, clock steps)
lives in tests/test_bus_integrity.py, tests/test_two_process.py and
tests/test_flood_and_stalls.py, where a test controls the bus itself.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(REPO))

from ehs_rt import runtime  # noqa: E402  (after the path: a checkout without an install)
from ehs_rt.config import load_config  # noqa: E402
from ehs_rt.drivers.codec import FrameMap  # noqa: E402
from ehs_rt.drivers.recorder import last_valve_commands  # noqa: E402
from ehs_rt.telemetry import read_telemetry  # noqa: E402

GIVE_UP_S = 180.0  # a bound for a broken run, not a timing check
SAFE = {"AXIS1_VALVE": 0.0, "AXIS2_VALVE": 0.0}
STOP_SIGNALS = {"TERM": signal.SIGTERM, "INT": signal.SIGINT, "HUP": signal.SIGHUP,
                "QUIT": signal.SIGQUIT}


@dataclass
class Outcome:
    """One run: what happened and whether it is what must happen."""

    scenario: str
    ok: bool
    status: int | None
    detail: str
    figures: dict = field(default_factory=dict)


def _default_signals() -> None:
    """In the child before exec: SIGUSR1 back to its default. This harness imported ehs_rt,
    which ignores it, and an ignored signal stays ignored across exec: the command would
    start protected, hiding the window it must close itself."""
    signal.signal(signal.SIGUSR1, signal.SIG_DFL)


class Run:
    """One `ehs-rt run` in a directory of its own, with --record and --run-dir."""

    def __init__(self, tmp: Path, name: str, *extra: str, stdout: object = subprocess.DEVNULL,
                 duration_s: float = 30.0, metrics: Path | None = None):
        self.dir = tmp / name
        self.dir.mkdir()
        self.record = self.dir / "frames.log"
        self.telemetry = self.dir / "run" / runtime.TELEMETRY_FILE
        self.metrics = metrics or self.dir / "m.json"
        self.started = time.monotonic()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ehs_rt.apps.cli", "run", "--backend", "virtual",
             "--quiet", "--duration", f"{duration_s:g}", "--channel", f"adv-{os.getpid()}-{name}",
             "--record", str(self.record), "--run-dir", str(self.dir / "run"),
             "--metrics-json", str(self.metrics),
             # The stop paths are under test, not the machine: a loaded host stalls a cycle
             # past the 50 ms of max_stall_s now and then (cycle_stall has its own test).
             "--set", "safety.max_stall_s=1.0", *extra],
            stdout=stdout, stderr=subprocess.PIPE, text=True, cwd=REPO,
            preexec_fn=_default_signals)

    def age_s(self) -> float:
        return time.monotonic() - self.started

    def wait(self) -> tuple[int, str]:
        try:
            _out, err = self.proc.communicate(timeout=GIVE_UP_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _out, err = self.proc.communicate()
            return -9, "did not end within the harness's bound: " + err[-500:]
        return self.proc.returncode, err

    def check(self, scenario: str, status: int, err: str, expected: int) -> Outcome:
        """The status, the valves' last frames, the telemetry against the metrics."""
        figures: dict = {}
        problems = []
        if status != expected:
            faults = (json.loads(self.metrics.read_text())["faults"] if self.metrics.is_file()
                      else [])
            problems.append(f"status {status}, expected {expected}, faults "
                            f"{[f['cause'] for f in faults]}: {err.strip()[-300:]}")
        if self.record.exists():
            last = last_valve_commands(str(self.record), _frame_map())
            figures["last_valve_v"] = last
            if last and last != SAFE:
                problems.append(f"last valve frames {last}, not the safe command")
        if self.metrics.is_file() and self.telemetry.exists():
            cycles = json.loads(self.metrics.read_text())["cycles"]
            rows = len(read_telemetry(self.telemetry))
            figures.update(cycles=cycles, telemetry_rows=rows)
            if rows != cycles:
                problems.append(f"telemetry holds {rows} rows of {cycles} cycles")
        return Outcome(scenario, not problems, status, "; ".join(problems) or "ok", figures)


_FRAME_MAP: list[FrameMap] = []


def _frame_map() -> FrameMap:
    if not _FRAME_MAP:
        _FRAME_MAP.append(FrameMap(load_config().dbc_path))
    return _FRAME_MAP[0]


def _telemetry_started(run: Run) -> bool:
    return run.telemetry.exists() and read_telemetry(run.telemetry).chunks >= 1


def stop_signal(tmp: Path, name: str, sig: signal.Signals, at_s: float | None) -> Outcome:
    """``sig`` ``at_s`` after exec (None: once the loop runs, its first telemetry chunk
    written). Before run's handler it may end the process by signal: then no valve frame may
    have been sent (the bus was not open yet). After it: the stop path, exit 0, the safe
    command last, every row in the telemetry."""
    run = Run(tmp, name)
    while run.proc.poll() is None and run.age_s() < GIVE_UP_S:
        if (run.age_s() >= at_s) if at_s is not None else _telemetry_started(run):
            break
        time.sleep(0.002)
    at_s = run.age_s()
    run.proc.send_signal(sig)
    status, err = run.wait()
    scenario = f"signal {sig.name}"
    # Before run's handler: the signal's default ends the process (SIGINT's, Python's own,
    # raises KeyboardInterrupt wherever start-up is: status 1 and a traceback).
    if status == -sig or (sig == signal.SIGINT and status == 1 and "KeyboardInterrupt" in err):
        sent = run.record.exists() and last_valve_commands(str(run.record), _frame_map())
        return Outcome(scenario, not sent, status,
                       "ended by the signal before the bus opened" if not sent
                       else "ended by the signal after valve frames were sent",
                       {"at_s": round(at_s, 3), "before_handler": True})
    outcome = run.check(scenario, status, err, runtime.EXIT_OK)
    outcome.figures.update(at_s=round(at_s, 3), before_handler=False)
    return outcome


def _ignores_usr1(pid: int) -> bool:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    mask = next(int(line.split()[1], 16) for line in text.splitlines()
                if line.startswith("SigIgn:"))
    return bool(mask & 1 << (signal.SIGUSR1 - 1))


def usr1_storm(tmp: Path, name: str, interval_s: float) -> Outcome:
    """SIGUSR1 every ``interval_s`` from the moment the package ignores it (its first line)
    to the end of a 2 s run: never killed, exit 0. Also measures when that moment comes."""
    run = Run(tmp, name, duration_s=2.0)
    while not _ignores_usr1(run.proc.pid):
        if run.proc.poll() is not None or run.age_s() > GIVE_UP_S:
            break
        time.sleep(0.0005)
    ignored_at_s = run.age_s()
    sent = 0
    while run.proc.poll() is None:
        run.proc.send_signal(signal.SIGUSR1)
        sent += 1
        time.sleep(interval_s)
    status, err = run.wait()
    outcome = run.check("SIGUSR1 storm", status, err, runtime.EXIT_OK)
    outcome.figures.update(sent=sent, ignored_from_ms=round(ignored_at_s * 1e3, 1))
    return outcome


def stdout_gone(tmp: Path, name: str, lines: int) -> Outcome:
    """`ehs-rt run | head -n LINES`: the reader leaves after LINES lines."""
    run = Run(tmp, name, "--lockstep", stdout=subprocess.PIPE, duration_s=4.0)
    for _ in range(lines):
        if not run.proc.stdout.readline():
            break
    run.proc.stdout.close()
    status, err = run.wait()
    return run.check("stdout's reader leaves (head -n N)", status, err, runtime.EXIT_OK)


def stdout_stuck(tmp: Path, name: str) -> Outcome:
    """A stdout pipe full from the start, read only after the run's last row is in the
    telemetry: the loop must get there without anyone reading."""
    read_end, write_end = os.pipe()
    fcntl.fcntl(write_end, 1031, 4096)  # F_SETPIPE_SZ
    os.set_blocking(write_end, False)
    try:
        while True:
            os.write(write_end, b"x" * 512)
    except BlockingIOError:
        pass
    os.set_blocking(write_end, True)
    cycles = 800
    run = Run(tmp, name, "--lockstep", stdout=write_end, duration_s=cycles / 200)
    os.close(write_end)
    reached = False
    while run.proc.poll() is None and run.age_s() < GIVE_UP_S:
        if run.telemetry.exists() and len(read_telemetry(run.telemetry)) == cycles:
            reached = True
            break
        time.sleep(0.05)
    with open(read_end, "rb") as r:
        r.read()
    status, err = run.wait()
    outcome = run.check("stdout never read", status, err, runtime.EXIT_OK)
    if not reached:
        outcome.ok = False
        outcome.detail = "the loop did not finish while stdout was not read; " + outcome.detail
    return outcome


def metrics_disk_full(tmp: Path, name: str) -> Outcome:
    """A run that ends in a fault, its --metrics-json on a full disk (/dev/full): exit 3."""
    run = Run(tmp, name, "--lockstep", "--inject", "drop:position1@0.5", "--on-fault", "exit",
              duration_s=2.0, metrics=Path("/dev/full"))
    status, err = run.wait()
    outcome = run.check("fault, metrics disk full", status, err, runtime.EXIT_FAULT)
    if "No space left on device" not in err:
        outcome.ok = False
        outcome.detail = "the failed write was not said on stderr; " + outcome.detail
    return outcome


SCENARIOS: dict[str, Callable[[Path, random.Random, int, bool], list[Outcome]]] = {}


def scenario(name: str):
    def register(fn):
        SCENARIOS[name] = fn
        return fn
    return register


@scenario("signals")
def _signals(tmp: Path, rng: random.Random, runs: int, quick: bool) -> list[Outcome]:
    out = []
    for sig_name, sig in STOP_SIGNALS.items():
        # Quick: once the loop runs. Full: at random moments from 0.05 s (the interpreter
        # starting) to 5 s (in the loop on an idle machine), and once the loop runs.
        times = [None] if quick else [rng.uniform(0.05, 5.0) for _ in range(runs)] + [None]
        out += [stop_signal(tmp, f"{sig_name}-{i}", sig, t) for i, t in enumerate(times)]
    return out


@scenario("usr1")
def _usr1(tmp: Path, rng: random.Random, runs: int, quick: bool) -> list[Outcome]:
    return [usr1_storm(tmp, f"usr1-{i}", 0.005) for i in range(1 if quick else runs)]


@scenario("stdout")
def _stdout(tmp: Path, rng: random.Random, runs: int, quick: bool) -> list[Outcome]:
    counts = [2] if quick else [rng.randint(0, 6) for _ in range(runs)]
    out = [stdout_gone(tmp, f"head-{i}", n) for i, n in enumerate(counts)]
    return out + [stdout_stuck(tmp, f"stuck-{i}") for i in range(1 if quick else runs)]


@scenario("disk")
def _disk(tmp: Path, rng: random.Random, runs: int, quick: bool) -> list[Outcome]:
    return [metrics_disk_full(tmp, f"full-{i}") for i in range(1 if quick else runs)]


def run_all(names: list[str], runs: int, seed: int, quick: bool,
            progress: Callable[[Outcome], None] | None = None) -> list[Outcome]:
    rng = random.Random(seed)
    outcomes: list[Outcome] = []
    with tempfile.TemporaryDirectory(prefix="ehs-adversarial-") as tmp:
        for name in names:
            for outcome in SCENARIOS[name](Path(tmp), rng, runs, quick):
                outcomes.append(outcome)
                if progress:
                    progress(outcome)
    return outcomes


def table(outcomes: list[Outcome]) -> str:
    """Per scenario: runs, passed, and what the runs showed."""
    rows = ["| scenario | runs | as required | exit statuses | notes |", "|---|---|---|---|---|"]
    by: dict[str, list[Outcome]] = {}
    for o in outcomes:
        by.setdefault(o.scenario, []).append(o)
    for name, group in by.items():
        statuses = sorted({o.status for o in group}, key=lambda s: (s is None, s))
        notes = []
        early = sum(1 for o in group if o.figures.get("before_handler"))
        if early:
            notes.append(f"{early} ended by the signal before the bus opened")
        safe = sum(1 for o in group if o.figures.get("last_valve_v") == SAFE)
        with_frames = sum(1 for o in group if o.figures.get("last_valve_v"))
        if with_frames:
            notes.append(f"last valve frames 0 V in {safe} of {with_frames}")
        lost = [o.figures["cycles"] - o.figures["telemetry_rows"] for o in group
                if "cycles" in o.figures]
        if lost:
            notes.append(f"telemetry rows lost: {sum(lost)}")
        ignored = [o.figures["ignored_from_ms"] for o in group if "ignored_from_ms" in o.figures]
        if ignored:
            notes.append(f"SIGUSR1 ignored from {min(ignored):.0f}-{max(ignored):.0f} ms "
                         f"after exec, {sum(o.figures['sent'] for o in group)} sent")
        failed = [o.detail for o in group if not o.ok]
        notes += [f"FAILED: {d}" for d in failed[:3]]
        rows.append(f"| {name} | {len(group)} | {sum(o.ok for o in group)} | "
                    f"{', '.join(str(s) for s in statuses)} | {'; '.join(notes)} |")
    return "\n".join(rows)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=10, help="runs per scenario (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="one run each, fixed moments (CI)")
    p.add_argument("--only", nargs="*", choices=sorted(SCENARIOS), default=list(SCENARIOS))
    p.add_argument("--json", metavar="FILE", default=None, help="every run's outcome")
    args = p.parse_args()
    if args.runs < 1:
        p.error("--runs must be at least 1")

    def show(o: Outcome) -> None:
        print(f"{'ok  ' if o.ok else 'FAIL'} {o.scenario}: {o.detail}", file=sys.stderr,
              flush=True)

    outcomes = run_all(args.only, args.runs, args.seed, args.quick, show)
    print(table(outcomes))
    if args.json:
        Path(args.json).write_text(json.dumps([o.__dict__ for o in outcomes], indent=1))
    return 0 if all(o.ok for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
