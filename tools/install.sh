#!/bin/sh
# Install ehs-rt from this checkout for deployment under systemd (docs: systemd/README.md).
#
#   tools/install.sh [--prefix DIR] [--config-dir DIR] [--units-dir DIR] [--no-systemd]
#                    [--networkd[=can|vcan|all]] [--network-dir DIR]
#                    [--python PYTHON] [--system-site-packages] [--cache-dir DIR] [--no-warm]
#   tools/install.sh --uninstall [--purge] [--prefix DIR]
#
#   --prefix DIR            the virtual environment goes to DIR/venv, setup-can.sh to DIR/bin
#                           (default /opt/ehs-rt)
#   --config-dir DIR        config/ is copied there; files you already have are kept
#                           (default /etc/ehs-rt)
#   --units-dir DIR         ehs-rt.service and ehs-sim.service go there, their paths rewritten to
#                           the prefix and config dir (default /etc/systemd/system)
#   --no-systemd            no units, no network files, no systemctl
#   --networkd[=WHICH]      also the systemd-networkd files: can (80-can0.network, the default),
#                           vcan (80-vcan0.netdev and .network) or all, into --network-dir
#                           (default /etc/systemd/network)
#   --python PYTHON         the interpreter of the venv (default python3; 3.11 or newer); an
#                           existing DIR/venv is reused (--uninstall first for a new one)
#   --system-site-packages  the venv sees PYTHON's packages (numpy, numba, ... already there are
#                           not downloaded again)
#   --cache-dir DIR         the numba cache to warm: the kernels are compiled into it now, so the
#                           service's first start does not spend tens of seconds compiling
#                           (default /var/cache/ehs-rt, the units' EHS_RT_NUMBA_CACHE; the sim
#                           node's /var/cache/ehs-sim gets a copy); with --no-systemd nothing is
#                           warmed unless it is given
#   --no-warm               leave the numba cache cold
#   --uninstall             remove what an install put there (its list: DIR/share/ehs-rt/manifest);
#                           the config dir and the telemetry are kept, unless --purge
#
# pip's own settings apply (pip.conf, PIP_INDEX_URL, PIP_FIND_LINKS, ...). The checkout is
# installed as a regular (not editable) package: the service never runs code from here.
set -eu
umask 022

PROG=install.sh
PREFIX=/opt/ehs-rt
CONFIG_DIR=/etc/ehs-rt
UNITS_DIR=/etc/systemd/system
NETWORK_DIR=/etc/systemd/network
PYTHON=python3
SYSTEM_SITE=0
SYSTEMD=1
NETWORKD=
CACHE_DIR=
WARM=1
UNINSTALL=0
PURGE=0
UNITS="ehs-rt.service ehs-sim.service"

say() { echo "$PROG: $*"; }
die() { echo "$PROG: error: $*" >&2; exit 1; }
usage() { awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; }
bad_usage() { echo "$PROG: $*" >&2; echo "see: $PROG --help" >&2; exit 2; }

need_arg() { if [ $# -lt 2 ] || [ -z "$2" ]; then bad_usage "$1 needs a value"; fi; }

while [ $# -gt 0 ]; do
    case $1 in
        -h | --help) usage; exit 0 ;;
        --prefix) need_arg "$@"; PREFIX=$2; shift 2 ;;
        --prefix=*) PREFIX=${1#*=}; shift ;;
        --config-dir) need_arg "$@"; CONFIG_DIR=$2; shift 2 ;;
        --config-dir=*) CONFIG_DIR=${1#*=}; shift ;;
        --units-dir) need_arg "$@"; UNITS_DIR=$2; shift 2 ;;
        --units-dir=*) UNITS_DIR=${1#*=}; shift ;;
        --network-dir) need_arg "$@"; NETWORK_DIR=$2; shift 2 ;;
        --network-dir=*) NETWORK_DIR=${1#*=}; shift ;;
        --networkd) NETWORKD=can; shift ;;
        --networkd=*) NETWORKD=${1#*=}; shift ;;
        --no-systemd) SYSTEMD=0; shift ;;
        --python) need_arg "$@"; PYTHON=$2; shift 2 ;;
        --python=*) PYTHON=${1#*=}; shift ;;
        --system-site-packages) SYSTEM_SITE=1; shift ;;
        --cache-dir) need_arg "$@"; CACHE_DIR=$2; shift 2 ;;
        --cache-dir=*) CACHE_DIR=${1#*=}; shift ;;
        --no-warm) WARM=0; shift ;;
        --uninstall) UNINSTALL=1; shift ;;
        --purge) PURGE=1; shift ;;
        *) bad_usage "unknown argument: $1" ;;
    esac
done

case $NETWORKD in
    '' | can | vcan | all) ;;
    *) bad_usage "--networkd takes can, vcan or all, got '$NETWORKD'" ;;
esac
[ "$PURGE" = 0 ] || [ "$UNINSTALL" = 1 ] || bad_usage "--purge goes with --uninstall"
[ "$SYSTEMD" = 1 ] || [ -z "$NETWORKD" ] || bad_usage "--networkd and --no-systemd exclude each other"

# Paths end up in unit files and in sed expressions: absolute, and plain characters only.
for dir in "$PREFIX" "$CONFIG_DIR" "$UNITS_DIR" "$NETWORK_DIR" ${CACHE_DIR:+"$CACHE_DIR"}; do
    case $dir in
        /*) ;;
        *) bad_usage "paths must be absolute, got '$dir'" ;;
    esac
    case $dir in
        *[!A-Za-z0-9_./+-]*) bad_usage "only letters, digits and _ . / + - in paths, got '$dir'" ;;
    esac
done
PREFIX=${PREFIX%/}
CONFIG_DIR=${CONFIG_DIR%/}
UNITS_DIR=${UNITS_DIR%/}
NETWORK_DIR=${NETWORK_DIR%/}
for dir in "$PREFIX" "$CONFIG_DIR"; do
    case $dir in
        '' | /etc | /usr | /var | /opt | /home | /root | /tmp | /bin | /lib | /sbin | /boot | /srv)
            bad_usage "refusing '${dir:-/}' as a prefix or config dir: give a directory of ehs-rt's own" ;;
    esac
done

VENV=$PREFIX/venv
SHARE=$PREFIX/share/ehs-rt
MANIFEST=$SHARE/manifest

systemd_running() { [ -d /run/systemd/system ]; }  # sd_booted(3)

systemd_reads() {  # is $1 a directory the system manager loads units from?
    case $1 in
        /etc/systemd/system | /run/systemd/system | /usr/lib/systemd/system | /lib/systemd/system | \
            /usr/local/lib/systemd/system) return 0 ;;
    esac
    return 1
}

# --- uninstall ------------------------------------------------------------------------------
if [ "$UNINSTALL" = 1 ]; then
    [ -f "$MANIFEST" ] || die "nothing of ehs-rt is installed under $PREFIX (no $MANIFEST);" \
        "give the --prefix of the install"
    units=$(sed -n 's/^unit //p' "$MANIFEST")
    # Units where systemd loads them: the services may have run, with state and cache in /var.
    system_units=
    for file in $units; do
        if systemd_reads "$(dirname "$file")"; then
            system_units="$system_units $file"
        fi
    done
    if [ -n "$system_units" ] && systemd_running; then
        for unit in $UNITS; do
            if systemctl cat "$unit" >/dev/null 2>&1; then
                systemctl disable --now "$unit" || true
                what="--what=cache"
                [ "$PURGE" = 0 ] || what="--what=cache --what=state"
                # shellcheck disable=SC2086 # two options
                systemctl clean $what "$unit" 2>/dev/null || true
            fi
        done
    fi
    for file in $units; do
        rm -f "$file"
        say "removed $file"
    done
    if [ -n "$system_units" ] && systemd_running; then
        systemctl daemon-reload
    fi
    networks=$(sed -n 's/^network //p' "$MANIFEST")
    for file in $networks; do
        rm -f "$file"
        say "removed $file"
    done
    [ -z "$networks" ] || say "then: networkctl reload (the interfaces stay as they are)"
    config_dir=$(sed -n 's/^config-dir //p' "$MANIFEST")
    [ -n "$config_dir" ] || config_dir=$CONFIG_DIR
    config_files=$(sed -n 's/^config //p' "$MANIFEST")
    rm -rf "$VENV" "$SHARE"
    rm -f "$PREFIX/bin/setup-can.sh"
    rmdir "$PREFIX/bin" "$PREFIX/share" "$PREFIX" 2>/dev/null || true
    say "removed $VENV and the rest of $PREFIX"
    if [ "$PURGE" = 1 ]; then
        for file in $config_files; do
            rm -f "$file"
        done
        # Directories left empty go; anything of yours that is not ours stays.
        find "$config_dir" -depth -type d -exec rmdir {} \; 2>/dev/null || true
        if [ -d "$config_dir" ]; then
            say "purged ehs-rt's files from $config_dir; left what is not ours:"
            find "$config_dir" -type f | sed 's/^/  /'
        else
            say "purged $config_dir"
        fi
        if [ -n "$system_units" ] && ! systemd_running; then
            for dir in /var/lib/ehs-rt /var/lib/ehs-sim /var/lib/private/ehs-rt /var/lib/private/ehs-sim; do
                [ ! -e "$dir" ] || { rm -rf "$dir"; say "removed $dir"; }
            done
        fi
    else
        if [ -n "$system_units" ]; then
            say "kept $config_dir and the telemetry in /var/lib/ehs-rt: --uninstall --purge removes them"
        else
            say "kept $config_dir: --uninstall --purge removes it"
        fi
    fi
    if [ -n "$system_units" ] && ! systemd_running; then
        for dir in /var/cache/ehs-rt /var/cache/ehs-sim /var/cache/private/ehs-rt /var/cache/private/ehs-sim; do
            [ ! -e "$dir" ] || { rm -rf "$dir"; say "removed $dir"; }
        done
    fi
    exit 0
fi

# --- install --------------------------------------------------------------------------------
SRC=$(cd "$(dirname "$0")/.." && pwd)
if [ ! -f "$SRC/pyproject.toml" ] || [ ! -d "$SRC/ehs_rt" ] || [ ! -d "$SRC/config" ]; then
    die "$SRC is not an ehs-rt checkout (no pyproject.toml, ehs_rt/, config/)"
fi

command -v "$PYTHON" >/dev/null 2>&1 || die "no Python '$PYTHON': give one with --python"
"$PYTHON" -c '' 2>/dev/null || die "cannot run '$PYTHON': give another with --python"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' ||
    die "$PYTHON is Python $("$PYTHON" -c 'import platform; print(platform.python_version())');" \
        "ehs-rt needs 3.11 or newer: give one with --python"
"$PYTHON" -c 'import ensurepip, venv' 2>/dev/null ||
    die "$PYTHON cannot create virtual environments: on Debian, apt-get install python3-venv"

if [ "$SYSTEMD" = 1 ]; then
    # The units' sandbox hides /tmp, /var/tmp (PrivateTmp=) and /home, /root, /run/user
    # (ProtectHome=): neither the venv nor the interpreter it links to (nor, with
    # --system-site-packages, that interpreter's packages) may live there.
    base=$("$PYTHON" -c 'import os, sys; print(os.path.realpath(sys.base_prefix))')
    for path in "$PREFIX" "$base"; do
        case $path/ in
            /tmp/* | /var/tmp/* | /home/* | /root/* | /run/user/*)
                say "WARNING: the units' sandbox (PrivateTmp=, ProtectHome=) hides $path:" \
                    "the services will not start from there; use a Python and a --prefix" \
                    "outside /tmp, /var/tmp, /home, /root (e.g. --python /usr/bin/python3)" ;;
        esac
    done
fi

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT INT TERM

# 1. The virtual environment and the package. The sources are copied first (the packages of
#    pyproject.toml's [tool.setuptools.packages.find]), so the build leaves the checkout as it is.
if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c '' 2>/dev/null; then
    say "using the virtual environment $VENV"
else
    say "creating the virtual environment $VENV ($("$PYTHON" --version 2>&1))"
    rm -rf "$VENV"
    mkdir -p "$PREFIX"
    if [ "$SYSTEM_SITE" = 1 ]; then
        "$PYTHON" -m venv --system-site-packages "$VENV"
        # A --python that is itself a virtual environment: the new venv's "system" packages are
        # those of its base interpreter only, so its own site-packages are added as well.
        host_site=$("$PYTHON" -c 'import sys, sysconfig
if sys.prefix != sys.base_prefix:
    print("\n".join(sorted({sysconfig.get_path("purelib"), sysconfig.get_path("platlib")})))')
        if [ -n "$host_site" ]; then
            venv_site=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_path("purelib"))')
            echo "$host_site" >"$venv_site/ehs-rt-host-site-packages.pth"
        fi
    else
        "$PYTHON" -m venv "$VENV"
    fi
fi
mkdir -p "$tmp/src"
(cd "$SRC" && tar -cf - --exclude=__pycache__ --exclude='*.pyc' pyproject.toml README.md ehs_rt drivers) |
    (cd "$tmp/src" && tar -xf -)
# pip always reinstalls a package given as a local directory (the same version number may
# carry new code); the dependencies only when missing or too old.
say "building ehs-rt from $SRC and installing it, with its dependencies, into $VENV"
"$VENV/bin/python" -m pip --disable-pip-version-check --no-input install --quiet "$tmp/src" ||
    die "pip install failed (see above; without a package index, --system-site-packages" \
        "uses the packages of --python)"
[ -x "$VENV/bin/ehs-rt" ] || die "pip installed no $VENV/bin/ehs-rt"

mkdir -p "$PREFIX/bin" "$SHARE"
install -m 0755 "$SRC/tools/setup-can.sh" "$PREFIX/bin/setup-can.sh"
rm -rf "$SHARE/config" "$SHARE/systemd"
cp -R "$SRC/config" "$SHARE/config"
mkdir -p "$SHARE/systemd"
cp -R "$SRC/systemd/." "$SHARE/systemd/"
manifest=$tmp/manifest
echo "prefix $PREFIX" >"$manifest"
echo "config-dir $CONFIG_DIR" >>"$manifest"

# 2. The config: files the user already has are never overwritten.
installed=
unchanged=
kept=
copy_config() {  # SOURCE RELATIVE-NAME
    dest=$CONFIG_DIR/$2
    echo "config $dest" >>"$manifest"
    if [ ! -e "$dest" ]; then
        mkdir -p "$(dirname "$dest")"
        install -m 0644 "$1" "$dest"
        installed="$installed $2"
    elif cmp -s "$1" "$dest"; then
        unchanged="$unchanged $2"
    else
        kept="$kept $2"
    fi
}
mkdir -p "$CONFIG_DIR"
chmod 0755 "$CONFIG_DIR"
for file in $(cd "$SRC/config" && find . -type f ! -name '*.pyc' | sed 's|^\./||' | sort); do
    copy_config "$SRC/config/$file" "$file"
done
copy_config "$SRC/systemd/ehs-rt.env" ehs-rt.env
[ -z "$installed" ] || say "config: installed$installed into $CONFIG_DIR"
[ -z "$unchanged" ] || say "config: unchanged$unchanged"
if [ -n "$kept" ]; then
    say "config: kept your$kept (they differ from the shipped ones, which are in" \
        "$SHARE/config and $SHARE/systemd/ehs-rt.env: compare with diff)"
fi

# 3. The units, rewritten to this prefix and config dir.
if [ "$SYSTEMD" = 1 ]; then
    case $CONFIG_DIR in
        /etc/?*) config_directory="ConfigurationDirectory=${CONFIG_DIR#/etc/}" ;;
        *) config_directory= ;;  # not under /etc: systemd cannot manage it; it stays as it is
    esac
    mkdir -p "$UNITS_DIR"
    for unit in $UNITS; do
        sed -e "s|/opt/ehs-rt|$PREFIX|g" -e "s|/etc/ehs-rt|$CONFIG_DIR|g" \
            -e "s|^ConfigurationDirectory=.*|$config_directory|" \
            "$SRC/systemd/$unit" >"$tmp/$unit"
        install -m 0644 "$tmp/$unit" "$UNITS_DIR/$unit"
        echo "unit $UNITS_DIR/$unit" >>"$manifest"
        say "unit: $UNITS_DIR/$unit"
    done
    # The controller's user and group (its User=, Group=): only where systemd loads these
    # units, never for units written elsewhere. Kept by --uninstall, as users are.
    if systemd_reads "$UNITS_DIR"; then
        mkdir -p /etc/sysusers.d
        install -m 0644 "$SRC/systemd/ehs-rt.sysusers" /etc/sysusers.d/ehs-rt.conf
        if command -v systemd-sysusers >/dev/null 2>&1; then
            systemd-sysusers /etc/sysusers.d/ehs-rt.conf
        elif ! getent passwd ehs-rt >/dev/null 2>&1; then
            useradd --system --user-group --home-dir /var/lib/ehs-rt \
                --shell /usr/sbin/nologin ehs-rt
        fi
        say "user and group ehs-rt: who may read the telemetry joins the group" \
            "(usermod -aG ehs-rt NAME; docs/deploy.md)"
    fi
    if [ -n "$NETWORKD" ]; then
        case $NETWORKD in
            can) files="80-can0.network" ;;
            vcan) files="80-vcan0.netdev 80-vcan0.network" ;;
            all) files="80-can0.network 80-vcan0.netdev 80-vcan0.network" ;;
        esac
        mkdir -p "$NETWORK_DIR"
        for file in $files; do
            install -m 0644 "$SRC/systemd/network/$file" "$NETWORK_DIR/$file"
            echo "network $NETWORK_DIR/$file" >>"$manifest"
            say "networkd: $NETWORK_DIR/$file"
        done
    fi
fi
# An earlier install's entries stay listed too (a later --no-systemd install must not forget
# the units that are still there).
if [ -f "$MANIFEST" ]; then
    grep -e '^unit ' -e '^network ' "$MANIFEST" >>"$manifest" || true
fi
sort -u "$manifest" >"$MANIFEST"

if [ "$SYSTEMD" = 1 ]; then
    if systemd_running && systemd_reads "$UNITS_DIR"; then
        systemctl daemon-reload
        say "systemctl daemon-reload: done"
        for unit in $UNITS; do
            if systemctl is-active --quiet "$unit"; then
                say "$unit is running the old code: systemctl restart $unit"
            fi
        done
    elif ! systemd_reads "$UNITS_DIR"; then
        say "systemd does not load units from $UNITS_DIR: systemctl link them there, or" \
            "install with --units-dir /etc/systemd/system"
    else
        say "systemd is not running here (PID 1 is $(cat /proc/1/comm 2>/dev/null || echo '?')):" \
            "no daemon-reload"
    fi
fi

# 4. Check the config as the service will read it.
config_ok=1
check_status=0
"$VENV/bin/ehs-rt" check-config "$CONFIG_DIR" >"$tmp/check.out" 2>"$tmp/check.err" ||
    check_status=$?
# Its result and problems, without the notes of a cold numba cache (step 5 says those).
check=$(cat "$tmp/check.out"; grep -v -e '^compiling the numba kernels' -e '^  compiled ' \
    "$tmp/check.err" || true)
if [ "$check_status" = 0 ]; then
    say "ehs-rt check-config $CONFIG_DIR: $check"
else
    config_ok=0
    say "WARNING: the service will not start with this config (exit 2) until it is fixed:"
    echo "$check" | sed 's/^/  /' >&2
fi

# 5. Warm the numba cache the service reads (jit_cache.py): a short lockstep run against the
#    simulated plant compiles every kernel of the controller (and the plant's, which the sim
#    node uses), from the installed package, so that the cache matches what the service
#    loads. It is written as root; systemd hands the directory to the unit's user at its
#    start (CacheDirectory=, chowned recursively; the sim node's dynamic user's is moved
#    under /var/cache/private).
sim_cache=
if [ -z "$CACHE_DIR" ] && [ "$SYSTEMD" = 1 ]; then
    CACHE_DIR=/var/cache/ehs-rt
    sim_cache=/var/cache/ehs-sim
fi
if [ "$WARM" = 1 ] && [ -n "$CACHE_DIR" ]; then
    if [ "$config_ok" = 0 ]; then
        say "WARNING: the numba cache is not warmed (the config does not load): the service's" \
            "first start compiles"
    else
        say "warming the numba cache $CACHE_DIR (once; tens of seconds on a small machine)"
        mkdir -p "$CACHE_DIR"
        if EHS_RT_NUMBA_CACHE=$CACHE_DIR "$VENV/bin/ehs-rt" run --config "$CONFIG_DIR" \
            --backend virtual --lockstep --duration 0.1 --quiet >/dev/null 2>"$tmp/warm.err"; then
            grep -e 'compil' "$tmp/warm.err" | sed 's/^/  /' || true
            say "numba cache warm: $CACHE_DIR"
            if [ -n "$sim_cache" ]; then
                # Into the directory (or, after a start, the link systemd made to it).
                mkdir -p "$sim_cache"
                cp -R "$CACHE_DIR/." "$sim_cache/"
            fi
        else
            say "WARNING: warming the numba cache failed (the service's first start compiles):"
            sed 's/^/  /' "$tmp/warm.err" >&2
        fi
    fi
fi

cat <<EOF

ehs-rt is installed in $PREFIX ($VENV/bin/ehs-rt), its config in $CONFIG_DIR.
EOF
if [ "$SYSTEMD" = 1 ]; then
    cat <<EOF
Next:
  edit $CONFIG_DIR/ehs-rt.env (CAN interface, real-time flags) and $CONFIG_DIR/hardware.yaml
  bring the CAN interface up: systemd-networkd (--networkd), or $PREFIX/bin/setup-can.sh can0 500000
  systemctl enable --now ehs-rt                     start it, now and at every boot
  journalctl -u ehs-rt -f -o cat | jq -R 'fromjson?'   its log (JSON lines)
  systemctl kill -s USR1 --kill-whom=main ehs-rt    reset a latched safety fault
  systemctl status ehs-rt                           state; exit 3 = ended in a fault (not restarted)
  $PREFIX/bin/setup-can.sh --help, $SHARE/systemd/README.md
Uninstall: $SRC/tools/install.sh --uninstall --prefix $PREFIX [--purge]
EOF
else
    cat <<EOF
Run it: $VENV/bin/ehs-rt run --config $CONFIG_DIR --backend socketcan --channel can0
Uninstall: $SRC/tools/install.sh --uninstall --prefix $PREFIX [--purge]
EOF
fi
