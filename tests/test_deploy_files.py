"""The deployment files: systemd units, networkd files, tools/install.sh, tools/setup-can.sh.

- ``systemd-analyze verify`` on both units, in a scratch root that has the programs they start
  (verify checks that ExecStart= names an executable), and on the units as install.sh rewrites
  them to a temporary prefix, against the real root;
- ``systemd-analyze security --offline=yes``: exposure <= 2.0;
- the keys the design relies on (notify + watchdog, restart policy, real-time limits, sandbox),
  and the command lines, parsed by the ``ehs-rt`` argument parser itself;
- the networkd files against the keys of systemd.network(5) / systemd.netdev(5) (verify does
  not take .network / .netdev files);
- install.sh into a temporary prefix, end to end, and --uninstall;
- setup-can.sh: usage, refusal without root, a clear message on a kernel without CAN.
"""

from __future__ import annotations

import errno
import gzip
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from ehs_rt.apps.cli import build_parser
from ehs_rt.config import load_config

ROOT = Path(__file__).resolve().parents[1]
SYSTEMD = ROOT / "systemd"
UNITS = ("ehs-rt.service", "ehs-sim.service")
INSTALL = ROOT / "tools" / "install.sh"
SETUP_CAN = ROOT / "tools" / "setup-can.sh"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed "
                                   "(Debian: apt-get install systemd)")
MAX_EXPOSURE = 2.0
# Where the units start their programs (tools/install.sh's default prefix).
PROGRAMS = ("opt/ehs-rt/venv/bin/ehs-rt", "opt/ehs-rt/bin/setup-can.sh")


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """section -> key -> values, in order (systemd allows a key more than once); comments and
    blank lines skipped, no line continuations (the units use none)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        assert not line.endswith("\\"), f"{path.name}: line continuation in {line!r}"
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
            continue
        assert current is not None, f"{path.name}: {line!r} before any section"
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}: not KEY=VALUE: {line!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def one(unit: dict, section: str, key: str) -> str:
    values = unit[section].get(key)
    assert values, f"[{section}] {key}= is missing"
    return values[-1]


def words(unit: dict, section: str, key: str) -> set[str]:
    return {w for v in unit[section].get(key, []) for w in v.split()}


def environment(unit: dict) -> dict[str, str]:
    """The unit's Environment= assignments (its defaults), then the shipped EnvironmentFile."""
    env = {}
    for value in unit["Service"].get("Environment", []):
        for item in shlex.split(value):
            key, _, val = item.partition("=")
            env[key] = val
    return env


def env_file(path: Path) -> dict[str, str]:
    out = {}
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if line and not line.startswith("#"):
            key, sep, value = line.partition("=")
            assert sep, f"{path.name}: not KEY=VALUE: {line!r}"
            out[key] = value.strip()
    return out


def command_line(value: str, env: dict[str, str]) -> list[str]:
    """ExecStart= as systemd runs it: ${VAR} replaced inside words, a word that is just $VAR
    split on whitespace (systemd.service(5), "Command lines")."""
    argv = []
    for word in shlex.split(value):
        bare = re.fullmatch(r"\$([A-Za-z_][A-Za-z0-9_]*)", word)
        if bare:
            argv.extend(env.get(bare.group(1), "").split())
        else:
            argv.append(re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}",
                               lambda m: env.get(m.group(1), ""), word))
    return argv


@pytest.fixture(scope="module")
def rt() -> dict:
    return parse_unit(SYSTEMD / "ehs-rt.service")


@pytest.fixture(scope="module")
def sim() -> dict:
    return parse_unit(SYSTEMD / "ehs-sim.service")


SYSTEMD_ENV = {"STATE_DIRECTORY": "/var/lib/ehs-rt", "RUNTIME_DIRECTORY": "/run/ehs-rt",
               "CACHE_DIRECTORY": "/var/cache/ehs-rt",
               "INVOCATION_ID": "0123456789abcdef0123456789abcdef"}


# --- systemd-analyze ------------------------------------------------------------------------

def _system_unit_dir() -> Path:
    for d in ("/usr/lib/systemd/system", "/lib/systemd/system"):
        if Path(d, "sysinit.target").exists():
            return Path(d)
    pytest.skip("no systemd unit directory with sysinit.target on this machine: "
                "systemd-analyze verify needs the system's units")


def _verify(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([ANALYZE, "verify", *args], capture_output=True, text=True,
                          timeout=60, env=dict(os.environ, SYSTEMD_COLORS="0"))


def _scratch_root(tmp_path: Path, units: dict[str, str]) -> Path:
    """A root for ``systemd-analyze verify --root``: the system's units (verify resolves
    sysinit.target and the rest inside the root), the programs the units start, the units."""
    root = tmp_path / "root"
    system = root / "usr/lib/systemd/system"
    shutil.copytree(_system_unit_dir(), system, symlinks=True)
    for program in PROGRAMS:
        path = root / program
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("#!/bin/sh\n")
        path.chmod(0o755)
    etc = root / "etc/systemd/system"
    etc.mkdir(parents=True)
    for name, text in units.items():
        (etc / name).write_text(text)
    return root


@needs_analyze
def test_units_pass_systemd_analyze_verify(tmp_path):
    units = {name: (SYSTEMD / name).read_text() for name in UNITS}
    root = _scratch_root(tmp_path, units)
    result = _verify([f"--root={root}", *UNITS])
    if "--root" in result.stderr and "unrecognized" in result.stderr:
        pytest.skip(f"this systemd-analyze has no verify --root: {result.stderr.strip()}")
    # verify exits 0 on mere warnings (an unknown key, a bad value): none may be printed.
    assert result.returncode == 0 and not result.stderr.strip() and not result.stdout.strip(), \
        result.stdout + result.stderr

    # The check can fail: a bad value and a missing program are reported.
    broken = units["ehs-rt.service"].replace("WatchdogSec=2s", "WatchdogSec=2 parsecs")
    (root / "etc/systemd/system/ehs-rt.service").write_text(broken)
    (root / PROGRAMS[1]).unlink()
    result = _verify([f"--root={root}", *UNITS])
    assert "WatchdogSec" in result.stderr or "parse" in result.stderr, result.stderr
    assert "setup-can.sh" in result.stderr, result.stderr


def _exposure(path: Path) -> float:
    result = subprocess.run([ANALYZE, "security", "--offline=yes", str(path)],
                            capture_output=True, text=True, timeout=60,
                            env=dict(os.environ, SYSTEMD_COLORS="0"))
    if "--offline" in result.stderr and "unrecognized" in result.stderr:
        pytest.skip(f"this systemd-analyze has no security --offline: {result.stderr.strip()}")
    found = re.search(r"Overall exposure level for \S+: ([0-9.]+)", result.stdout)
    assert found, result.stdout + result.stderr
    return float(found.group(1))


@needs_analyze
@pytest.mark.parametrize("name", UNITS)
def test_security_exposure_at_most_2(name):
    exposure = _exposure(SYSTEMD / name)
    assert exposure <= MAX_EXPOSURE, f"{name}: exposure {exposure} > {MAX_EXPOSURE}"


# --- the units' keys ------------------------------------------------------------------------

SANDBOX_YES = ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "PrivateDevices", "PrivateUsers",
               "PrivateIPC", "PrivateMounts", "ProtectHostname", "ProtectClock",
               "ProtectKernelTunables", "ProtectKernelModules", "ProtectKernelLogs",
               "ProtectControlGroups", "RestrictNamespaces", "RestrictSUIDSGID", "RemoveIPC",
               "LockPersonality")


@pytest.mark.parametrize("name", UNITS)
def test_sandbox(name):
    unit = parse_unit(SYSTEMD / name)
    service = unit["Service"]
    for key in SANDBOX_YES:
        assert one(unit, "Service", key) == "yes", key
    expect = {"ProtectSystem": "strict", "ProtectProc": "invisible", "DevicePolicy": "closed",
              "IPAddressDeny": "any", "KeyringMode": "private",
              "SystemCallArchitectures": "native", "SystemCallErrorNumber": "EPERM"}
    if name == "ehs-rt.service":
        # A user and group of its own, whose members (the operators) read the telemetry: a
        # dynamic user's state lies under /var/lib/private (0700), which no group enters.
        assert "DynamicUser" not in service
        assert one(unit, "Service", "User") == one(unit, "Service", "Group") == "ehs-rt"
        sysusers = (SYSTEMD / "ehs-rt.sysusers").read_text()
        assert re.search(r"^u ehs-rt ", sysusers, re.M)
        expect.update(UMask="0027", StateDirectoryMode="0750", RuntimeDirectoryMode="0700")
    else:
        expect.update(DynamicUser="yes", UMask="0077")
    for key, value in expect.items():
        assert one(unit, "Service", key) == value, key
    # No capabilities at all: CAN_RAW sockets need none; the interface is set up elsewhere.
    assert service["CapabilityBoundingSet"] == [""]
    assert service["AmbientCapabilities"] == [""]
    assert words(unit, "Service", "RestrictAddressFamilies") == {"AF_CAN", "AF_UNIX"}
    filters = service["SystemCallFilter"]
    assert filters[0] == "@system-service" and "@privileged" in filters[1]
    # Impossible here, on purpose: CAN lives in the host's network namespace; numba's JIT
    # needs writable-then-executable memory.
    assert one(unit, "Service", "PrivateNetwork") == "no" if "PrivateNetwork" in service \
        else True
    assert service.get("MemoryDenyWriteExecute", ["no"])[-1] == "no"
    for key in ("StateDirectory", "CacheDirectory"):
        assert one(unit, "Service", key) in ("ehs-rt", "ehs-sim")
    assert one(unit, "Service", "ConfigurationDirectory") == "ehs-rt"
    # numba's cache (ehs_rt/jit_cache.py) in the unit's CacheDirectory=.
    cache = one(unit, "Service", "CacheDirectory")
    assert environment(unit)["EHS_RT_NUMBA_CACHE"] == f"%C/{cache}"
    assert "EHS_RT_NUMBA_CACHE" in (ROOT / "ehs_rt/jit_cache.py").read_text()
    assert one(unit, "Service", "EnvironmentFile") == "-/etc/ehs-rt/ehs-rt.env"
    assert int(one(unit, "Unit", "StartLimitBurst")) >= 1
    assert one(unit, "Unit", "StartLimitIntervalSec")
    assert one(unit, "Service", "Restart") == "on-failure"
    assert one(unit, "Install", "WantedBy") == "multi-user.target"


def _seconds(value: str) -> float:
    units = {"ms": 1e-3, "s": 1.0, "min": 60.0, "": 1.0}
    m = re.fullmatch(r"([0-9.]+)\s*(ms|s|min|)", value)
    assert m, value
    return float(m.group(1)) * units[m.group(2)]


def test_controller_unit(rt):
    assert one(rt, "Service", "Type") == "notify"
    assert one(rt, "Service", "NotifyAccess") == "main"
    assert 0 < _seconds(one(rt, "Service", "WatchdogSec")) <= 10
    # A latched safety fault (3) must not be reset by a restart; a config error (2) would loop.
    assert {"2", "3"} <= words(rt, "Service", "RestartPreventExitStatus")
    assert "ExecReload" not in rt["Service"]  # a reload must never reset a fault
    assert "systemctl kill -s USR1" in (SYSTEMD / "ehs-rt.service").read_text()
    # Real time without capabilities: the runtime sets SCHED_FIFO, affinity and mlockall on its
    # loop thread, within these limits; RestrictRealtime=yes would refuse SCHED_FIFO.
    assert one(rt, "Service", "LimitMEMLOCK") == "infinity"
    rtprio = int(one(rt, "Service", "LimitRTPRIO"))
    assert one(rt, "Service", "RestrictRealtime") == "no"
    for env in (environment(rt), env_file(SYSTEMD / "ehs-rt.env")):
        args = build_parser().parse_args(["run", *env["EHS_RT_RT_ARGS"].split()])
        assert 1 <= args.fifo <= rtprio and args.mlock and args.cpus


@pytest.mark.parametrize("env_source", ["unit", "env-file"])
def test_controller_command_line(rt, env_source):
    env = dict(environment(rt), **SYSTEMD_ENV)
    if env_source == "env-file":
        env.update(env_file(SYSTEMD / "ehs-rt.env"))
    argv = command_line(one(rt, "Service", "ExecStart"), env)
    assert argv[0] == "/opt/ehs-rt/venv/bin/ehs-rt"
    args = build_parser().parse_args(argv[1:])  # every flag exists, as spelled in the unit
    assert args.command == "run" and args.backend == "socketcan" and args.channel == "can0"
    assert args.config == "/etc/ehs-rt" and args.quiet
    assert args.duration == 0  # until stopped
    # Each start's telemetry in a directory of its own, under StateDirectory=: the runtime
    # names it by the start and INVOCATION_ID (tests/test_rotation.py).
    assert args.runs_dir == "/var/lib/ehs-rt/runs" and args.run_dir is None
    assert (args.fifo, args.cpus, args.mlock) == (80, "1", True)
    # The operator's control socket (ehs-rt ctl) in RuntimeDirectory=.
    assert args.control_socket == "/run/ehs-rt/control.sock"
    assert one(rt, "Service", "RuntimeDirectory") == "ehs-rt"
    assert build_parser().parse_args(["ctl", "status"]).socket is None  # its default: there
    pre = rt["Service"]["ExecStartPre"]
    assert any("setup-can.sh --wait ${EHS_RT_CHANNEL}" in p for p in pre)


def test_sim_unit(sim, rt):
    assert one(sim, "Service", "Type") == "simple"
    assert "2" in words(sim, "Service", "RestartPreventExitStatus")
    assert one(sim, "Service", "CPUSchedulingPolicy") == "fifo"
    prio = int(one(sim, "Service", "CPUSchedulingPriority"))
    fifo = build_parser().parse_args(["run", *environment(rt)["EHS_RT_RT_ARGS"].split()]).fifo
    assert 1 <= prio < fifo  # below the controller when both share a machine
    # systemd sets SCHED_FIFO before the sandbox: the node itself may change nothing.
    assert one(sim, "Service", "RestrictRealtime") == "yes"
    assert "ehs-rt.service" in words(sim, "Unit", "Before")
    env = {**environment(sim), **SYSTEMD_ENV, "STATE_DIRECTORY": "/var/lib/ehs-sim"}
    argv = command_line(one(sim, "Service", "ExecStart"), env)
    args = build_parser().parse_args(argv[1:])
    assert (args.command, args.interface, args.channel, args.timing) == \
        ("sim-node", "socketcan", "can0", "realtime")
    assert args.config == "/etc/ehs-rt" and args.stats_json == "/var/lib/ehs-sim/stats.json"


def test_env_file_sets_only_what_the_units_read(rt, sim):
    used = set()
    for unit in (rt, sim):
        for key in ("ExecStart", "ExecStartPre"):
            for value in unit["Service"].get(key, []):
                used |= set(re.findall(r"\$\{?([A-Za-z_][A-Za-z0-9_]*)", value))
    shipped = env_file(SYSTEMD / "ehs-rt.env")
    assert set(shipped) <= used, set(shipped) - used
    assert shipped["EHS_RT_CHANNEL"] == environment(rt)["EHS_RT_CHANNEL"]


# --- networkd -------------------------------------------------------------------------------

# systemd 252's keys of the sections used (systemd.network(5), systemd.netdev(5)), for a
# machine without the man pages.
KEYS_252 = {
    ("network", "Match"): {"MACAddress", "PermanentMACAddress", "Path", "Driver", "Type",
                           "WLANInterfaceType", "SSID", "BSSID", "Name", "Property", "Host",
                           "Virtualization", "KernelCommandLine", "KernelVersion", "Credential",
                           "Architecture", "Firmware", "Kind"},
    ("network", "Link"): {"MACAddress", "MTUBytes", "ARP", "Multicast", "AllMulticast",
                          "Promiscuous", "Unmanaged", "Group", "RequiredForOnline",
                          "RequiredFamilyForOnline", "ActivationPolicy"},
    ("network", "CAN"): {"BitRate", "SamplePoint", "TimeQuantaNSec", "PropagationSegment",
                         "PhaseBufferSegment1", "PhaseBufferSegment2", "SyncJumpWidth",
                         "DataBitRate", "DataSamplePoint", "DataTimeQuantaNSec",
                         "DataPropagationSegment", "DataPhaseBufferSegment1",
                         "DataPhaseBufferSegment2", "DataSyncJumpWidth", "FDMode", "FDNonISO",
                         "RestartSec", "Termination", "TripleSampling", "BusErrorReporting",
                         "ListenOnly", "Loopback", "OneShot", "PresumeAck",
                         "ClassicDataLengthCode"},
    ("netdev", "NetDev"): {"Description", "Name", "Kind", "MTUBytes", "MACAddress"},
}


def _man_keys(page: str, section: str) -> set[str] | None:
    """The keys systemd.PAGE(5) documents for [SECTION], from the installed man page."""
    path = Path(f"/usr/share/man/man5/systemd.{page}.5.gz")
    if not path.exists():
        return None
    text = gzip.decompress(path.read_bytes()).decode("utf-8", "replace")
    heading = re.escape(f'.SH "[{section.upper()}] SECTION OPTIONS"')
    m = re.search(rf"^{heading}\n(.*?)^\.SH ", text, re.S | re.M)
    assert m, f"systemd.{page}(5) has no [{section}] section"
    return set(re.findall(r"\\fI([A-Za-z0-9]+)=\\fR", m.group(1)))


@pytest.mark.parametrize("name", ["80-can0.network", "80-vcan0.network", "80-vcan0.netdev"])
def test_networkd_keys(name):
    page = name.rsplit(".", 1)[1]
    parsed = parse_unit(SYSTEMD / "network" / name)
    for section, keys in parsed.items():
        known = _man_keys(page, section) or KEYS_252[(page, section)]
        assert set(keys) <= known, f"{name} [{section}]: unknown {set(keys) - known}"
    if page == "network":
        assert one(parsed, "Link", "RequiredForOnline") == "no"
        assert one(parsed, "Match", "Type") == "can"


def test_can0_network_matches_the_config():
    parsed = parse_unit(SYSTEMD / "network" / "80-can0.network")
    bitrate = one(parsed, "CAN", "BitRate")
    m = re.fullmatch(r"([0-9.]+)([KM]?)", bitrate)
    assert m, bitrate
    bit_s = float(m.group(1)) * {"": 1, "K": 1e3, "M": 1e6}[m.group(2)]
    assert bit_s == load_config(ROOT / "config").hardware.bitrate_bit_s
    assert 0 < _seconds(one(parsed, "CAN", "RestartSec")) <= 1  # bus-off: restart by itself
    assert one(parsed, "Match", "Name") == "can0"
    netdev = parse_unit(SYSTEMD / "network" / "80-vcan0.netdev")
    assert one(netdev, "NetDev", "Kind") == "vcan"


# --- install.sh -----------------------------------------------------------------------------

def _run(cmd: list, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)


def test_install_sh_usage():
    result = _run(["sh", INSTALL, "--help"], timeout=30)
    assert result.returncode == 0 and "--uninstall" in result.stdout
    for bad in (["--prefix", "relative"], ["--prefix", "/"], ["--purge"], ["--bogus"],
                ["--networkd=wifi"]):
        result = _run(["sh", INSTALL, *bad], timeout=30)
        assert result.returncode == 2, (bad, result.stdout, result.stderr)
        assert result.stderr.strip()


@pytest.mark.slow
def test_install_sh_end_to_end(tmp_path):
    """A venv under a temporary prefix that sees this interpreter's packages (nothing big is
    downloaded; pip only fetches the build backend), the config, the rewritten units, a short
    run of the installed command; then --uninstall."""
    prefix = tmp_path / "opt" / "ehs-rt"
    config = tmp_path / "etc" / "ehs-rt"
    units = tmp_path / "units"
    network = tmp_path / "network"
    base = ["sh", INSTALL, "--prefix", prefix, "--config-dir", config,
            "--python", sys.executable, "--system-site-packages"]
    result = _run([*base, "--no-systemd"], timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    ehs_rt = prefix / "venv" / "bin" / "ehs-rt"
    assert os.access(ehs_rt, os.X_OK)
    assert f"check-config {config}: ok" in result.stdout
    assert not units.exists()  # --no-systemd
    # A regular install, not the checkout: the package is imported from the prefix.
    where = _run([prefix / "venv/bin/python", "-c", "import ehs_rt; print(ehs_rt.__file__)"],
                 timeout=60, cwd=tmp_path)
    assert where.stdout.startswith(str(prefix)), where.stdout + where.stderr
    check = _run([ehs_rt, "check-config", config], timeout=120)
    assert check.returncode == 0 and check.stdout.strip() == "ok", check.stdout + check.stderr
    shipped = sorted(p.relative_to(ROOT / "config") for p in (ROOT / "config").rglob("*")
                     if p.is_file())
    for rel in shipped:
        assert (config / rel).read_bytes() == (ROOT / "config" / rel).read_bytes()
    assert (config / "ehs-rt.env").read_text() == (SYSTEMD / "ehs-rt.env").read_text()
    assert os.access(prefix / "bin" / "setup-can.sh", os.X_OK)

    # Again, with units and networkd files: the venv is reused, the package replaced (a file
    # lost from it comes back), a file of the user's is kept.
    installed_cli = Path(where.stdout.strip()).with_name("apps") / "cli.py"
    installed_cli.unlink()
    mine = config / "runtime.yaml"
    mine.write_text(mine.read_text() + "# edited by the user\n")
    cache = tmp_path / "numba"  # the units' cache would be /var/cache/ehs-rt
    result = _run([*base, "--units-dir", units, "--networkd=all", "--network-dir", network,
                   "--cache-dir", cache], timeout=900)
    assert result.returncode == 0, result.stdout + result.stderr
    # The service's numba cache is warmed by the install: it compiled, the service will not.
    assert f"warming the numba cache {cache}" in result.stdout
    assert "compiling the numba kernels (first run only" in result.stdout
    assert f"numba cache warm: {cache}" in result.stdout
    assert installed_cli.read_bytes() == (ROOT / "ehs_rt/apps/cli.py").read_bytes()
    assert "kept your runtime.yaml" in result.stdout
    assert mine.read_text().endswith("# edited by the user\n")
    assert "daemon-reload: done" not in result.stdout  # systemd never loads from units/
    assert sorted(p.name for p in network.iterdir()) == \
        ["80-can0.network", "80-vcan0.netdev", "80-vcan0.network"]
    for name in UNITS:
        text = (units / name).read_text()
        rest = text.replace(str(prefix), "PREFIX").replace(str(config), "CONFIG")
        assert "/opt/ehs-rt" not in rest and "/etc/ehs-rt" not in rest
        assert f"ExecStart={ehs_rt} " in text and f"--config {config} " in text
        assert "ConfigurationDirectory=" not in text  # not under /etc: systemd cannot own it
    if ANALYZE:  # the rewritten units verify against this machine's root: their programs exist
        result = _verify([str(units / name) for name in UNITS])
        assert result.returncode == 0 and not result.stderr.strip(), result.stderr
        assert _exposure(units / "ehs-rt.service") <= MAX_EXPOSURE

    # The installed command runs the controller (numba, drivers, the DBC of the config dir),
    # from the cache the install warmed: nothing is compiled.
    env = dict(os.environ, EHS_RT_NUMBA_CACHE=str(cache))
    run = _run([ehs_rt, "run", "--config", config, "--backend", "virtual", "--lockstep",
                "--duration", "0.5", "--quiet"], timeout=600, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "100 cycles" in run.stderr  # the summary (stdout: the log events)
    assert "compil" not in run.stderr, run.stderr

    result = _run(["sh", INSTALL, "--uninstall", "--prefix", prefix], timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert not prefix.exists()
    assert not any(units.iterdir()) and not any(network.iterdir())
    assert mine.exists() and (config / "ehs-rt.env").exists()  # the config stays
    again = _run(["sh", INSTALL, "--uninstall", "--prefix", prefix], timeout=60)
    assert again.returncode == 1 and "nothing of ehs-rt is installed" in again.stderr


# --- setup-can.sh ---------------------------------------------------------------------------

def _setup_can(*args: str, user: int | None = None) -> subprocess.CompletedProcess:
    if user is None:
        return subprocess.run(["sh", str(SETUP_CAN), *args], capture_output=True, text=True,
                              timeout=60)
    # Another user may not be able to read the checkout (a clone under a mode-0700
    # directory): it runs a copy of the script from a directory of its own that it can read.
    with tempfile.TemporaryDirectory(dir="/tmp") as tmp:
        os.chmod(tmp, 0o755)
        script = Path(tmp) / SETUP_CAN.name
        shutil.copy(SETUP_CAN, script)
        script.chmod(0o755)
        return subprocess.run(["setpriv", f"--reuid={user}", f"--regid={user}",
                               "--clear-groups", "sh", str(script), *args],
                              capture_output=True, text=True, timeout=60)


def _isolated(script: str) -> subprocess.CompletedProcess:
    """``script`` (sh, $S is setup-can.sh) as root in a network namespace of its own with its
    own /sys: whatever setup-can.sh does to interfaces there, the machine's stay as they are."""
    if os.geteuid() != 0:
        pytest.skip("setup-can.sh configures interfaces as root only")
    if shutil.which("unshare") is None:
        pytest.skip("no unshare (util-linux) for a network namespace of the test's own")
    probe = subprocess.run(["unshare", "--net", "--mount", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot make a network namespace here: {probe.stderr.decode().strip()}")
    wrapped = f"mount -t sysfs sysfs /sys || exit 99\nS={shlex.quote(str(SETUP_CAN))}\n{script}"
    result = subprocess.run(["unshare", "--net", "--mount", "sh", "-c", wrapped],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 99, result.stderr
    return result


def _statuses(result: subprocess.CompletedProcess) -> dict[str, int]:
    return {k: int(v) for k, v in re.findall(r"^(\w+)=(\d+)$", result.stdout, re.M)}


def _kernel_has_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return False
        raise
    return True


def test_setup_can_usage():
    result = _setup_can("--help")
    assert result.returncode == 0 and "--vcan IFACE" in result.stdout
    for bad in ([], ["--bogus", "can0"], ["--vcan", "vcan0", "500000"], ["can0", "fast"],
                ["a;b"], ["x" * 16], ["--wait", "can0", "soon"]):
        result = _setup_can(*bad)
        assert result.returncode == 2, (bad, result.stderr)
        assert "usage:" in result.stderr


def test_setup_can_refuses_without_root():
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("running as root and no setpriv to drop to an unprivileged user")
        user = 65534  # nobody
    else:
        user = None
    for args in (["--vcan", "vcan0"], ["can0", "500000"], ["--down", "can0"]):
        result = _setup_can(*args, user=user)
        assert result.returncode == 1, (args, result.stdout, result.stderr)
        assert "needs root" in result.stderr, result.stderr


def test_setup_can_wait_needs_no_root():
    result = _setup_can("--wait", "ehs-absent0", "0")
    assert result.returncode == 1 and "no interface ehs-absent0" in result.stderr


def test_setup_can_wait_and_other_interfaces():
    """--wait sees an interface come up; --down and a setup refuse any link that is not CAN
    (here the namespace's lo): a typo never takes the machine's network down."""
    result = _isolated('sh "$S" --wait lo 0; echo down_wait=$?\n'
                       'ip link set dev lo up; sh "$S" --wait lo 0; echo up_wait=$?\n'
                       'sh "$S" --down lo; echo down_lo=$?\n'
                       'sh "$S" lo 500000; echo setup_lo=$?\n'
                       'sh "$S" --vcan lo; echo vcan_lo=$?\n'
                       'cat /sys/class/net/lo/flags')
    assert _statuses(result) == {"down_wait": 1, "up_wait": 0, "down_lo": 1, "setup_lo": 1,
                                 "vcan_lo": 1}, result.stdout + result.stderr
    assert "lo is not up" in result.stderr
    assert "lo is not a CAN interface: leaving it alone" in result.stderr
    assert int(result.stdout.split()[-1], 16) & 1  # lo still up


def test_setup_can_on_this_kernel():
    """Without CAN in the kernel (this machine's): a clear refusal, non-zero. With it: a vcan
    created, left alone when asked again, refused a bitrate, deleted."""
    if not _kernel_has_can():
        result = _isolated('sh "$S" --vcan vcan0; echo vcan=$?\n'
                           'sh "$S" can0 500000; echo can=$?\n'
                           '[ -e /sys/class/net/vcan0 ]; echo vcan_exists=$?')
        assert _statuses(result) == {"vcan": 1, "can": 1, "vcan_exists": 1}, \
            result.stdout + result.stderr
        refusals = [line for line in result.stderr.splitlines()
                    if "this kernel has no SocketCAN support" in line]
        assert len(refusals) == 2, result.stderr
        assert "Unknown device type" in refusals[0] and "--backend virtual" in refusals[0]
        return
    result = _isolated('sh "$S" --vcan vcan0; echo first=$?\n'
                       'sh "$S" --vcan vcan0; echo second=$?\n'
                       'sh "$S" --wait vcan0 1; echo wait=$?\n'
                       'sh "$S" vcan0 500000; echo bitrate=$?\n'
                       'sh "$S" --down --vcan vcan0; echo down=$?\n'
                       '[ -e /sys/class/net/vcan0 ]; echo exists=$?')
    assert _statuses(result) == {"first": 0, "second": 0, "wait": 0, "bitrate": 1, "down": 0,
                                 "exists": 1}, result.stdout + result.stderr
    assert result.stdout.count("created vcan interface vcan0") == 1


@pytest.mark.parametrize("script", [INSTALL, SETUP_CAN], ids=lambda p: p.name)
def test_shell_scripts(script):
    assert _run(["sh", "-n", script], timeout=30).returncode == 0
    if shutil.which("shellcheck") is None:
        pytest.skip("shellcheck is not installed (apt-get install shellcheck)")
    result = _run(["shellcheck", script], timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
