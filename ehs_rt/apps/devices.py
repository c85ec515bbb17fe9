"""``ehs-rt devices [--interface I --channel C] [--check]``: the CANopen nodes on a bus.

Every node ID 1..127 is asked for its device type (SDO upload of 0x1000, all requests at
once, one short wait); each one that answers is asked for its identity (0x1018 vendor and
product), and the heartbeats seen meanwhile give its NMT state. The table lists them;
``--check`` compares them with the nodes the controller expects (the profile's
``nodes:``, each with its EDS's device type and identity) and exits 1 on a difference.
The scan only reads: it sends no NMT command and writes nothing.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import canopen
import yaml
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from ehs_rt.apps.options import add_set_arg
from ehs_rt.config import load_config
from ehs_rt.config.schema import CanopenProfile
from ehs_rt.drivers import canopen_protocol as cp
from ehs_rt.drivers.can_backend import make_bus
from ehs_rt.drivers.canopen_bringup import start_notifier, stop_notifier

SCAN_TIMEOUT_S = 0.2  # every node answers an expedited upload well within this
LISTEN_S = 0.3  # at least this long for heartbeats (a typical producer time is 100 ms)
_UPLOAD_0x1000 = bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0])
_SDO_UPLOAD_RESPONSE = 0x40
_SDO_ABORT = 0x80


@dataclass
class FoundNode:
    """A node that answered the scan."""

    node_id: int
    device_type: int | None  # None: the upload was aborted
    vendor_id: int | None = None
    product_code: int | None = None
    nmt_state: int | None = None  # from its heartbeat; None: none seen


@dataclass(frozen=True)
class ExpectedNode:
    """A node of the profile: its name, ID and what its EDS says it is."""

    name: str
    node_id: int
    device_type: int
    vendor_id: int | None
    product_code: int | None


def scan(bus: can.BusABC, timeout_s: float = SCAN_TIMEOUT_S, listen_s: float = LISTEN_S,
         node_ids: range = range(cp.MIN_NODE_ID, cp.MAX_NODE_ID + 1)) -> list[FoundNode]:
    """The nodes on ``bus`` that answer an SDO upload of 0x1000, by node ID."""
    network = canopen.Network(bus)
    lock = threading.Lock()
    answers: dict[int, int | None] = {}
    states: dict[int, int] = {}

    def on_sdo(can_id: int, data: bytearray, timestamp: float) -> None:
        node = can_id - cp.SDO_TX_BASE
        if len(data) != 8 or data[1:4] != _UPLOAD_0x1000[1:4]:
            return
        with lock:
            if data[0] & 0xE0 == _SDO_UPLOAD_RESPONSE:
                answers[node] = int.from_bytes(data[4:8], "little")
            elif data[0] == _SDO_ABORT:
                answers[node] = None

    def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) == 1:
            with lock:
                states[can_id - cp.HEARTBEAT_BASE] = data[0] & 0x7F

    for node in node_ids:
        network.subscribe(cp.SDO_TX_BASE + node, on_sdo)
        network.subscribe(cp.HEARTBEAT_BASE + node, on_heartbeat)
    start_s = time.monotonic()
    start_notifier(network)
    try:
        for node in node_ids:
            network.send_message(cp.SDO_RX_BASE + node, _UPLOAD_0x1000)
        time.sleep(timeout_s)
        with lock:
            found = [FoundNode(n, answers[n]) for n in sorted(answers)]
        for row in found:
            remote = canopen.RemoteNode(row.node_id, canopen.ObjectDictionary())
            network.add_node(remote)
            remote.sdo.RESPONSE_TIMEOUT = timeout_s
            for sub, attr in ((1, "vendor_id"), (2, "product_code")):
                try:
                    value = int.from_bytes(remote.sdo.upload(cp.OBJ_IDENTITY, sub)[:4], "little")
                except (SdoAbortedError, SdoCommunicationError):
                    continue
                setattr(row, attr, value)
        time.sleep(max(0.0, start_s + listen_s - time.monotonic()))
        with lock:
            for row in found:
                row.nmt_state = states.get(row.node_id)
    finally:
        stop_notifier(network)
    return found


def _hex(value: int | None) -> str:
    return "-" if value is None else f"0x{value:08X}"


def format_table(found: list[FoundNode]) -> str:
    """One line per node: ID, device type, profile, vendor, product, NMT state."""
    lines = [f"{'node':>4}  {'device type':<11}  {'profile':<26}  {'vendor':<10}  "
             f"{'product':<10}  NMT state"]
    for row in found:
        profile = ("SDO aborted" if row.device_type is None else
                   cp.PROFILE_NAMES.get(cp.profile_of(row.device_type),
                                        f"profile {cp.profile_of(row.device_type)}"))
        state = ("no heartbeat" if row.nmt_state is None else
                 cp.NMT_STATE_NAMES.get(row.nmt_state, f"0x{row.nmt_state:02X}"))
        lines.append(f"{row.node_id:>4}  {_hex(row.device_type):<11}  {profile:<26}  "
                     f"{_hex(row.vendor_id):<10}  {_hex(row.product_code):<10}  {state}")
    if not found:
        lines.append("(no node answered)")
    return "\n".join(lines)


def expected_nodes(profile: CanopenProfile) -> list[ExpectedNode]:
    """The nodes of the config's profile (loaded and checked with the config: each EDS's
    device type and identity)."""
    return [ExpectedNode(name, node.node_id, node.device_type, node.vendor_id,
                         node.product_code) for name, node in profile.nodes.items()]


def load_expected(file: Path) -> list[ExpectedNode]:
    """The nodes of a profile YAML (``nodes: NAME: {node_id: N, eds: FILE}``, the EDS
    relative to the file): device type and identity from each EDS's 0x1000 and 0x1018.
    ValueError naming the file and the key on anything else."""
    try:
        data = yaml.safe_load(file.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"{file}: cannot read it: {exc}") from exc
    nodes = data.get("nodes") if isinstance(data, dict) else None
    if not isinstance(nodes, dict) or not nodes:
        raise ValueError(f"{file}: nodes: expected a mapping NAME: {{node_id, eds}}")
    expected = []
    for name, node in nodes.items():
        if not isinstance(node, dict) or not isinstance(node.get("node_id"), int) or not (
                cp.MIN_NODE_ID <= node["node_id"] <= cp.MAX_NODE_ID):
            raise ValueError(f"{file}: nodes.{name}.node_id: expected an integer 1..127")
        if not isinstance(node.get("eds"), str):
            raise ValueError(f"{file}: nodes.{name}.eds: expected the EDS file name")
        eds = file.parent / node["eds"]
        try:
            od = canopen.import_od(str(eds), node["node_id"])
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(f"{file}: nodes.{name}.eds: cannot read {eds}: {exc}") from exc
        identity = od.get(cp.OBJ_IDENTITY)
        expected.append(ExpectedNode(
            str(name), node["node_id"], od[cp.OBJ_DEVICE_TYPE].default or 0,
            identity[1].default if identity is not None and 1 in identity else None,
            identity[2].default if identity is not None and 2 in identity else None))
    return expected


def compare(found: list[FoundNode], expected: list[ExpectedNode]) -> list[str]:
    """Each difference between the bus and the profile, one line (empty: they agree)."""
    by_id = {row.node_id: row for row in found}
    problems = []
    for node in expected:
        label = f"node {node.node_id} ({node.name})"
        row = by_id.get(node.node_id)
        if row is None:
            problems.append(f"{label}: expected {cp.describe_device_type(node.device_type)}, "
                            "no answer")
            continue
        if row.device_type != node.device_type:
            got = ("an aborted SDO read of 0x1000" if row.device_type is None
                   else cp.describe_device_type(row.device_type))
            problems.append(f"{label}: device type {got}, expected "
                            f"{cp.describe_device_type(node.device_type)}")
        for attr in ("vendor_id", "product_code"):
            want, got = getattr(node, attr), getattr(row, attr)
            if want is not None and got != want:
                problems.append(f"{label}: 0x1018 {attr} {_hex(got)}, expected {_hex(want)}")
    known = {node.node_id for node in expected}
    for row in found:
        if row.node_id not in known:
            problems.append(f"node {row.node_id}: on the bus but not in the profile "
                            f"({'device type ' + _hex(row.device_type)})")
    return problems


def cmd_devices(args: argparse.Namespace) -> int:
    config = load_config(args.config, overrides=args.overrides)
    channel = args.channel or config.hardware.channel
    expected = None
    if args.check:
        if not args.nodes and config.hardware.profile == "ehs":
            raise ValueError("--check: the ehs profile has no CANopen nodes; give --profile "
                             "canopen (or --nodes FILE)")
        if args.nodes:
            file = Path(args.nodes)
            if not file.is_file():
                raise ValueError(f"--check: no file {file}: give the expected nodes with "
                                 "--nodes FILE (nodes: NAME: {node_id: N, eds: FILE})")
            expected = load_expected(file)
        else:
            expected = expected_nodes(config.hardware.canopen)
    bus = make_bus(args.interface, channel)
    try:
        found = scan(bus, timeout_s=args.timeout, listen_s=args.listen)
    finally:
        bus.shutdown()
    print(format_table(found))
    if expected is None:
        return 0
    problems = compare(found, expected)
    for line in problems:
        print(line, file=sys.stderr)
    if problems:
        print(f"{len(problems)} difference(s) from the profile", file=sys.stderr)
        return 1
    print(f"ok: the {len(expected)} nodes of the profile")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``devices`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser("devices", help="scan the CANopen nodes on a bus by SDO; "
                                              "--check compares them with the profile")
    p.add_argument("--interface", default="socketcan", help="python-can interface")
    p.add_argument("--channel", default=None,
                   help="CAN channel (default: config/hardware.yaml channel)")
    p.add_argument("--check", action="store_true",
                   help="compare with the profile's nodes; exit 1 on a difference")
    p.add_argument("--config", metavar="DIR", default=None,
                   help="config directory (default: the package's config/)")
    add_set_arg(p)
    p.add_argument("--nodes", metavar="FILE", default=None,
                   help="the expected nodes from this YAML instead (nodes: NAME: "
                        "{node_id: N, eds: FILE})")
    p.add_argument("--timeout", type=float, default=SCAN_TIMEOUT_S, metavar="S",
                   help=f"wait for SDO answers this long (default {SCAN_TIMEOUT_S:g})")
    p.add_argument("--listen", type=float, default=LISTEN_S, metavar="S",
                   help=f"listen for heartbeats at least this long (default {LISTEN_S:g})")
    p.set_defaults(func=cmd_devices)
