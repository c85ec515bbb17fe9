#!/bin/sh
# Bring up a CAN interface for ehs-rt on a system without systemd-networkd (with networkd:
# systemd/network/80-can0.network, 80-vcan0.netdev). Idempotent: an interface already up with
# the asked bitrate and restart delay is left alone (a real bus is never bounced needlessly).
#
#   setup-can.sh IFACE [BITRATE]     a real CAN interface: bitrate (default 500000), automatic
#                                    restart 100 ms after a bus-off, up
#   setup-can.sh --vcan IFACE        a virtual CAN interface (created if missing), up
#   setup-can.sh --down IFACE        down (a vcan: deleted with --down --vcan)
#   setup-can.sh --wait IFACE [S]    wait up to S seconds (default 30) until IFACE is up; needs no
#                                    privilege (ehs-rt.service runs it before the runtime)
#
# Exit status: 0 done, 1 failed (the message says why and what to do), 2 bad usage.
set -eu

PROG=setup-can.sh
RESTART_MS=100

usage() {  # the comment at the top of this file
    awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"
}

die() {
    echo "$PROG: $*" >&2
    exit 1
}

say() {
    echo "$PROG: $*"
}

bad_usage() {
    echo "$PROG: $*" >&2
    echo "usage: $PROG [--vcan] IFACE [BITRATE] | --down [--vcan] IFACE | --wait IFACE [SECONDS] | --help" >&2
    exit 2
}

is_up() {  # IFF_UP, bit 0 of the interface flags
    [ -r "/sys/class/net/$1/flags" ] || return 1
    flags=$(cat "/sys/class/net/$1/flags" 2>/dev/null) || return 1
    [ $((flags & 1)) -eq 1 ]
}

link_type() {  # can, vcan or vxcan; "" if not a CAN link
    # sysfs type 280 is ARPHRD_CAN; "ip -details" names the kind on a line of its own.
    [ "$(cat "/sys/class/net/$1/type" 2>/dev/null)" = 280 ] || return 0
    ip -details link show dev "$1" 2>/dev/null |
        awk '$1 == "can" || $1 == "vcan" || $1 == "vxcan" { print $1; exit }'
}

wait_up() {
    iface=$1
    seconds=$2
    case $seconds in '' | *[!0-9]*) bad_usage "--wait takes whole seconds, got '$seconds'" ;; esac
    # 5 polls a second: sleep 0.2 (coreutils and busybox both take fractions).
    polls=$((seconds * 5))
    while :; do
        if is_up "$iface"; then
            return 0
        fi
        [ "$polls" -gt 0 ] || break
        polls=$((polls - 1))
        sleep 0.2
    done
    if [ -e "/sys/class/net/$iface" ]; then
        die "$iface is not up after ${seconds} s: bring it up (systemd-networkd with" \
            "80-can0.network, or 'setup-can.sh $iface')"
    fi
    die "no interface $iface after ${seconds} s: is the CAN adapter there and its driver" \
        "loaded ('ip -details link show type can' lists CAN interfaces)? For a virtual bus:" \
        "'setup-can.sh --vcan $iface'"
}

need_root() {
    if [ "$(id -u)" -ne 0 ]; then
        die "configuring $1 needs root (CAP_NET_ADMIN, and modprobe for the kernel modules):" \
            "run it with sudo, or let systemd-networkd do it (systemd/network/)"
    fi
    command -v ip >/dev/null 2>&1 || die "the 'ip' command is missing: install iproute2"
}

load_modules() {  # can can_raw [vcan]: a missing modprobe or a built-in module is no error
    for module in "$@"; do
        if [ -d "/sys/module/$module" ]; then
            continue
        fi
        if command -v modprobe >/dev/null 2>&1; then
            modprobe "$module" 2>/dev/null || true
        fi
    done
}

no_can_kernel() {
    die "this kernel has no SocketCAN support ($1). Load it with 'modprobe can can_raw'" \
        "(and 'modprobe vcan' for a virtual interface): Debian's linux-image packages ship" \
        "the modules; a custom kernel needs CONFIG_CAN, CONFIG_CAN_RAW (and CONFIG_CAN_VCAN)." \
        "Without CAN, run the controller with --backend virtual."
}

setup_vcan() {
    iface=$1
    load_modules can can_raw vcan
    if [ ! -e "/sys/class/net/$iface" ]; then
        if ! out=$(ip link add dev "$iface" type vcan 2>&1); then
            case $out in
                *"Unknown device type"* | *"not supported"*)
                    no_can_kernel "'ip link add dev $iface type vcan': $out" ;;
            esac
            die "cannot create $iface: ip link add dev $iface type vcan: $out"
        fi
        say "created vcan interface $iface"
    else
        kind=$(link_type "$iface")
        case $kind in
            vcan) ;;
            '') die "$iface exists and is not a CAN interface: choose another name" ;;
            *) die "$iface is a $kind interface, not a vcan: 'setup-can.sh $iface [BITRATE]'" \
                "configures a real one" ;;
        esac
    fi
    if is_up "$iface"; then
        say "$iface is up (vcan)"
        return 0
    fi
    out=$(ip link set dev "$iface" up 2>&1) || die "cannot bring $iface up: $out"
    say "$iface is up (vcan)"
}

setup_can() {
    iface=$1
    bitrate=$2
    case $bitrate in '' | *[!0-9]*) bad_usage "BITRATE is bits per second, e.g. 500000, got '$bitrate'" ;; esac
    load_modules can can_raw
    if [ ! -e "/sys/class/net/$iface" ]; then
        if [ ! -d /proc/net/can ] && [ ! -d /sys/module/can ]; then
            no_can_kernel "no /proc/net/can, no 'can' module"
        fi
        die "no interface $iface: is the CAN adapter there and its driver loaded ('ip -details" \
            "link show type can' lists CAN interfaces)? For a virtual bus: 'setup-can.sh --vcan $iface'"
    fi
    kind=$(link_type "$iface")
    case $kind in
        can) ;;
        vcan | vxcan) die "$iface is a $kind interface: it has no bitrate; use 'setup-can.sh --vcan $iface'" ;;
        *) die "$iface is not a CAN interface" ;;
    esac
    details=$(ip -details link show dev "$iface")
    have_bitrate=$(echo "$details" | sed -n 's/.* bitrate \([0-9]*\).*/\1/p' | head -n 1)
    have_restart=$(echo "$details" | sed -n 's/.* restart-ms \([0-9]*\).*/\1/p' | head -n 1)
    if is_up "$iface" && [ "$have_bitrate" = "$bitrate" ] && [ "$have_restart" = "$RESTART_MS" ]; then
        say "$iface is up at $bitrate bit/s, restart-ms $RESTART_MS (unchanged)"
        return 0
    fi
    # The bit timing can only be changed while the interface is down.
    out=$(ip link set dev "$iface" down 2>&1) || die "cannot bring $iface down: $out"
    out=$(ip link set dev "$iface" type can bitrate "$bitrate" restart-ms "$RESTART_MS" 2>&1) ||
        die "cannot set $iface to $bitrate bit/s, restart-ms $RESTART_MS: $out (does the" \
            "controller support that bitrate? 'ip -details link show $iface' shows its limits)"
    out=$(ip link set dev "$iface" up 2>&1) || die "cannot bring $iface up: $out"
    say "$iface is up at $bitrate bit/s, restart-ms $RESTART_MS"
}

take_down() {
    iface=$1
    vcan=$2
    [ -e "/sys/class/net/$iface" ] || { say "no interface $iface: nothing to do"; return 0; }
    kind=$(link_type "$iface")
    # Only ever a CAN link: never take down (or delete) lo, eth0, ... by a typo.
    [ -n "$kind" ] || die "$iface is not a CAN interface: leaving it alone"
    if [ "$vcan" = 1 ]; then
        [ "$kind" = vcan ] || die "$iface is a $kind interface, not a vcan: not deleting it"
        out=$(ip link del dev "$iface" 2>&1) || die "cannot delete $iface: $out"
        say "deleted $iface"
        return 0
    fi
    out=$(ip link set dev "$iface" down 2>&1) || die "cannot bring $iface down: $out"
    say "$iface is down"
}

mode=up
vcan=0
while [ $# -gt 0 ]; do
    case $1 in
        -h | --help) usage; exit 0 ;;
        --vcan) vcan=1; shift ;;
        --down) mode=down; shift ;;
        --wait) mode="wait"; shift ;;
        --) shift; break ;;
        -*) bad_usage "unknown option $1" ;;
        *) break ;;
    esac
done
[ $# -ge 1 ] || bad_usage "which interface? e.g. can0"
iface=$1
shift
case $iface in
    '' | *[!A-Za-z0-9_.-]* | .*) bad_usage "not an interface name: '$iface'" ;;
esac
[ ${#iface} -le 15 ] || bad_usage "not an interface name (more than 15 characters): '$iface'"

case $mode in
    wait)
        [ $# -le 1 ] || bad_usage "--wait takes IFACE [SECONDS]"
        wait_up "$iface" "${1:-30}"
        ;;
    down)
        [ $# -eq 0 ] || bad_usage "--down takes only IFACE"
        need_root "$iface"
        take_down "$iface" "$vcan"
        ;;
    up)
        if [ "$vcan" = 1 ]; then
            [ $# -eq 0 ] || bad_usage "a vcan interface has no bitrate"
            need_root "$iface"
            setup_vcan "$iface"
        else
            [ $# -le 1 ] || bad_usage "too many arguments"
            need_root "$iface"
            setup_can "$iface" "${1:-500000}"
        fi
        ;;
esac
