"""The log of ``ehs-rt run`` as its readers get it: stdout carries the log events only, one JSON
object a line (the summary, the notes and the progress line go to stderr, the progress line
to a terminal only); in the journal (stdout and stderr the stream ``JOURNAL_STREAM`` names)
every line carries its sd-daemon priority; and every ``jq`` command of the docs runs on the
real output of a short run, fed as ``journalctl -o cat`` would give it.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ehs_rt import log

ROOT = Path(__file__).resolve().parents[1]
EHS_RT = Path(sys.executable).with_name("ehs-rt")
# A run with a fault (and the warnings before it) that then holds the safe state to its end.
RUN = ["run", "--backend", "virtual", "--lockstep", "--duration", "2",
       "--inject", "drop:position1@0.5", "--on-fault", "hold"]
PRIORITY = {"error": 3, "warning": 4, "info": 6}  # sd-daemon(3), by structlog level
# What journald adds to a unit's lines: systemd's own, at info, plain text.
SYSTEMD_LINES = ["Starting ehs-rt.service - ehs-rt real-time dual electro-hydraulic servo "
                 "controller...", "Started ehs-rt.service - ehs-rt real-time dual "
                 "electro-hydraulic servo controller."]
JQ_FILES = ["docs", "systemd", "tools/install.sh", "README.md"]


def _ehs_rt(args: list[str], *, journal: bool = False, **kw) -> subprocess.CompletedProcess:
    """``ehs-rt ARGS``, stdout and stderr apart; ``journal``: both into one pipe that
    JOURNAL_STREAM names, as systemd connects a unit's output to journald (its bytes come
    back as ``stdout``)."""
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    cmd = [sys.executable, "-m", "ehs_rt.apps.cli", *args]
    if not journal:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, **kw)
    read_end, write_end = os.pipe()
    st = os.fstat(write_end)
    env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
    with subprocess.Popen(cmd, stdout=write_end, stderr=write_end, env=env) as proc:
        os.close(write_end)
        with open(read_end, "rb") as reader:
            data = reader.read()
        proc.wait(timeout=300)
    return subprocess.CompletedProcess(cmd, proc.returncode, data.decode(), "")


def _journald(stream: str, unit_lines: list[str] = SYSTEMD_LINES) -> list[tuple[int, str]]:
    """What journald stores of a unit's stream: (priority, message) per line, the ``<N>``
    prefix taken off (SyslogLevelPrefix=yes), info for a line without one, after systemd's
    own lines about the unit."""
    out = [(6, line) for line in unit_lines]
    for line in stream.splitlines():
        match = re.match(r"<([0-7])>(.*)", line)
        out.append((int(match[1]), match[2]) if match else (6, line))
    return out


@pytest.fixture(scope="module")
def piped() -> subprocess.CompletedProcess:
    result = _ehs_rt(RUN)
    assert result.returncode == 3, result.stderr  # ended in the (held) fault
    return result


@pytest.fixture(scope="module")
def journal() -> subprocess.CompletedProcess:
    result = _ehs_rt(RUN, journal=True)
    assert result.returncode == 3, result.stdout
    return result


def test_stdout_is_one_json_event_a_line(piped):
    lines = piped.stdout.splitlines()
    events = [json.loads(line) for line in lines]  # every line, or this raises
    assert {"state", "warning", "fault"} <= {e["event"] for e in events}
    assert all(isinstance(e, dict) and "level" in e and "timestamp" in e for e in events)
    # The summary, the setup line and the notes are on stderr; no progress line off a tty.
    assert "cycles; frames sent" in piped.stderr and "max |y1-y2|" in piped.stderr
    assert "backend virtual" in piped.stderr
    assert "run: [" not in piped.stderr and "\r" not in piped.stderr + piped.stdout


def test_every_file_note_is_on_stderr(tmp_path):
    result = _ehs_rt(["run", "--backend", "virtual", "--lockstep", "--duration", "0.2",
                      "--run-dir", str(tmp_path / "run"), "--record", str(tmp_path / "f.log")])
    assert result.returncode == 0, result.stderr
    for line in result.stdout.splitlines():
        json.loads(line)
    assert "telemetry written to" in result.stderr and "frames recorded to" in result.stderr


def test_in_the_journal_each_line_has_its_priority(journal):
    lines = journal.stdout.splitlines()
    assert lines and all(re.match(r"<[0-7]>", line) for line in lines), lines
    events = 0
    for line in lines:
        priority, text = int(line[1]), line[3:]
        if text.startswith("{"):
            event = json.loads(text)
            assert priority == PRIORITY[event["level"]], line
            events += 1
        else:
            assert priority == 6, line  # the setup line and the summary: info
    assert events >= 4
    faults = [text for priority, text in _journald(journal.stdout) if priority <= 3]
    assert faults and all(json.loads(t)["event"] == "fault" for t in faults)


def test_a_stream_that_is_not_the_journal_gets_no_prefix():
    """JOURNAL_STREAM inherited by a process whose stdout went elsewhere (a pipe, a file)
    names another stream: no prefix there."""
    env = dict(os.environ, JOURNAL_STREAM="1:2")
    result = subprocess.run([sys.executable, "-m", "ehs_rt.apps.cli", *RUN],
                            capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 3
    assert not re.search(r"^<\d>", result.stdout + result.stderr, re.M)


def test_prefix_of_each_level_and_of_text(tmp_path, monkeypatch):
    path = tmp_path / "journal"
    with open(path, "w") as stream:
        st = os.fstat(stream.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        log.reset_journal()
        try:
            log.configure(stream, json=True)
            logger = log.get()
            logger.error("fault", cause="x")
            logger.warning("warning", kind="y")
            logger.info("state", to="active")
            logger.debug("detail")
            log.write_text(stream, "two\nlines\n", log.NOTICE)
            log.say("summary", stream=stream)
        finally:
            log.configure()
            log.reset_journal()
    lines = path.read_text().splitlines()
    assert [line[:3] for line in lines] == ["<3>", "<4>", "<6>", "<7>", "<5>", "<5>", "<6>"]
    assert json.loads(lines[0][3:])["event"] == "fault"
    assert lines[4:] == ["<5>two", "<5>lines", "<6>summary"]
    memory = io.StringIO()  # not a file at all: never the journal
    assert log.with_priority(memory, "x\n", log.ERR) == "x\n"


def _doc_jq_commands() -> list[tuple[str, str]]:
    """(file:line, command) of every ``| jq`` in the docs, the units and install.sh."""
    found = []
    for name in JQ_FILES:
        root = ROOT / name
        for path in sorted([root] if root.is_file() else root.rglob("*")):
            if not path.is_file() or path.suffix in (".png", ".svg", ".pdf", ".npz"):
                continue
            for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
                # A command: jq in a pipe, or a line that starts with it (prose that names
                # jq in backticks is neither).
                if re.search(r"\|\s*jq\b", line) or re.match(r"\s*#?\s*jq\b", line):
                    found.append((f"{path.relative_to(ROOT)}:{n}", line))
    return found


# journalctl ARGS -o cat | jq FLAGS 'FILTER', or ehs-rt run ARGS | jq FLAGS 'FILTER'; text
# after it (a comment, a description) is not part of the command.
JOURNALCTL = re.compile(r"journalctl((?: -[a-z] [\w-]+| -f)*) -o cat \| (jq(?: -[a-zA-Z]+)* "
                        r"'[^']*')")
PIPED = re.compile(r"(ehs-rt run [^|#']*)\| (jq(?: -[a-zA-Z]+)* '[^']*')")
# jq FILTER FILE.json ...: files a run's --metrics-json writes.
ON_FILES = re.compile(r"^\s*(jq ([.\w]+)((?: [\w-]+\.json)+))\s*$")


def test_the_docs_have_jq_commands_and_each_has_a_form_the_test_runs():
    commands = _doc_jq_commands()
    assert len(commands) >= 8, commands
    for where, line in commands:
        assert JOURNALCTL.search(line) or PIPED.search(line) or ON_FILES.match(line), (
            f"{where}: a jq command this test cannot run (write it as "
            f"journalctl ... -o cat | jq -R 'fromjson? | ...'): {line.strip()}")


def _objects(text: str) -> list:
    decoder, pos, out = json.JSONDecoder(), 0, []
    while (pos := _skip_space(text, pos)) < len(text):
        value, pos = decoder.raw_decode(text, pos)
        out.append(value)
    return out


def _skip_space(text: str, pos: int) -> int:
    while pos < len(text) and text[pos].isspace():
        pos += 1
    return pos


def _check_jq_output(where: str, jq_filter: str, output: str, *, errors_only: bool) -> None:
    objects = _objects(output)
    assert objects, f"{where}: no output"
    for key in ("event", "level"):
        wanted = re.search(rf'select\(\.{key} == "(\w+)"\)', jq_filter)
        if wanted:
            assert {o[key] for o in objects} == {wanted[1]}, (where, objects)
    if errors_only:
        assert {o["level"] for o in objects} <= {"error", "critical"}, (where, objects)


@pytest.mark.skipif(shutil.which("jq") is None, reason="jq is not installed (.ci/run installs it)")
@pytest.mark.parametrize(("where", "line"), _doc_jq_commands(), ids=lambda v: str(v)[:60])
def test_each_jq_command_of_the_docs_on_real_output(where, line, journal, tmp_path):
    on_files = ON_FILES.match(line)
    if on_files:
        # Each file as a short run's --metrics-json writes it, then the command as written.
        for name in on_files[3].split():
            run = _ehs_rt(["run", "--backend", "virtual", "--lockstep", "--duration", "0.1",
                           "--quiet", "--metrics-json", str(tmp_path / name)])
            assert run.returncode == 0, run.stderr
        result = subprocess.run(["sh", "-c", on_files[1]], capture_output=True, text=True,
                                timeout=60, cwd=tmp_path)
        assert result.returncode == 0, (where, result.stderr)
        values = _objects(result.stdout)
        assert len(values) == len(on_files[3].split()), (where, result.stdout)
        assert all(value is not None for value in values), (where, result.stdout)
        return
    piped = PIPED.search(line)
    if piped:
        # Run as written, with this checkout's ehs-rt first on the PATH.
        env = dict(os.environ, PATH=f"{EHS_RT.parent}{os.pathsep}{os.environ['PATH']}")
        env.pop("JOURNAL_STREAM", None)
        result = subprocess.run(["sh", "-c", f"{piped[1]}| {piped[2]}"], capture_output=True,
                                text=True, timeout=300, env=env, cwd=tmp_path)
        assert result.returncode == 0, (where, result.stderr)
        _check_jq_output(where, piped[2], result.stdout, errors_only=False)
        return
    match = JOURNALCTL.search(line)
    options, jq = match[1], match[2]
    if "-u ehs-sim" in options:
        # The sim node's stream as the journal has it: a short run of it on a bus of its own.
        sim = _ehs_rt(["sim-node", "--interface", "virtual", "--channel", "logs-sim",
                       "--duration", "0.3"], journal=True)
        assert sim.returncode == 0, sim.stdout
        stored = _journald(sim.stdout, ["Started ehs-sim.service - ehs-rt simulated plant."])
        # It logs no event in so short a run: the command must read its lines all the same.
        text = "\n".join(message for _, message in stored) + "\n"
        result = subprocess.run(["sh", "-c", jq], input=text, capture_output=True, text=True,
                                timeout=60)
        assert result.returncode == 0, (where, result.stderr)
        return
    errors_only = "-p err" in options
    stored = [m for p, m in _journald(journal.stdout) if not errors_only or p <= 3]
    result = subprocess.run(["sh", "-c", jq], input="\n".join(stored) + "\n",
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, (where, result.stderr)
    _check_jq_output(where, jq, result.stdout, errors_only=errors_only)


def test_ci_installs_jq():
    """The jq tests skip where jq is absent; CI must not be such a place."""
    ci = (ROOT / ".ci" / "run").read_text()
    installs = re.findall(r"apt-get install((?:[^\n]*\\\n)*[^\n]*)", ci)
    assert any(re.search(r"\bjq\b", packages) for packages in installs), installs
