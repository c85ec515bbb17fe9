"""The adversarial harness in its reduced form (tools/adversarial.py --quick): every
terminating signal in the loop, a SIGUSR1 storm from the package's first line, stdout's
reader leaving or never reading, a fault run whose metrics hit a full disk. Each run is the
real command; each must end as docs/safety.md says, with the valves' last frames 0 V and
every cycle in the telemetry. The full run (10 runs a scenario at random moments) is
docs/safety.md's table."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_the_adversarial_harness_quick_passes(tmp_path):
    out = tmp_path / "outcomes.json"
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "adversarial.py"), "--quick",
                           "--json", str(out)], capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    table = proc.stdout
    for scenario in ("signal SIGTERM", "signal SIGINT", "signal SIGHUP", "signal SIGQUIT",
                     "SIGUSR1 storm", "stdout's reader leaves", "stdout never read",
                     "fault, metrics disk full"):
        assert f"| {scenario}" in table, table
    assert "FAILED" not in table
