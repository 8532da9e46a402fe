#!/usr/bin/env bash
# Remove what deploy/install.sh installed. Keeps /etc/shield-plc (the site's
# configs, hmi.env and the operator accounts (users.toml)), the system user and /var/lib/shield-plc unless
# --purge is given.
#
# Usage: deploy/uninstall.sh [--purge] [--help]
#
# Environment: DESTDIR and PREFIX as for install.sh (they must match the
# install). With DESTDIR set nothing outside it is touched: no systemctl,
# no userdel.
set -euo pipefail

SERVICE_USER=shield-plc
# the three services, and the offline workbench (no unit: run by hand)
BINS=(rt-controller plant-emulator hmi-bridge shield-workbench)
UNITS=(rt-controller.service plant-emulator.service hmi-bridge.service shield-plc.target)

say() {
    printf 'uninstall.sh: %s\n' "$*"
}

die() {
    printf 'uninstall.sh: error: %s\n' "$*" >&2
    exit 1
}

purge=0
while (($# > 0)); do
    case "$1" in
    --purge) purge=1 ;;
    -h | --help)
        sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//'
        exit 0
        ;;
    *)
        printf 'uninstall.sh: error: unknown argument %q (try --help)\n' "$1" >&2
        exit 2
        ;;
    esac
    shift
done

DESTDIR=${DESTDIR:-}
PREFIX=${PREFIX:-/usr/local}
PREFIX=${PREFIX%/}
[[ "$PREFIX" == /* ]] || die "PREFIX must be an absolute path, got '$PREFIX'"

live=0
if [[ -z "$DESTDIR" ]]; then
    live=1
    ((EUID == 0)) || die "uninstalling from / needs root (or set DESTDIR=...)"
fi
etc=$DESTDIR/etc
systemd_up=0
if ((live)) && [[ -d /run/systemd/system ]]; then
    systemd_up=1
fi

remove() { # <path>: remove a file if present and say so
    if [[ -e "$1" || -L "$1" ]]; then
        rm -f -- "$1"
        say "removed $1"
    fi
}

# Stop first: a running controller puts the thrust into its safe state on
# SIGTERM; removing the binaries under it would not.
if ((systemd_up)); then
    systemctl disable --now "${UNITS[@]}" || true
    say "stopped and disabled ${UNITS[*]}"
fi

for u in "${UNITS[@]}"; do
    remove "$etc/systemd/system/$u"
done
for b in "${BINS[@]}"; do
    remove "$DESTDIR$PREFIX/bin/$b"
done
remove "$etc/udev/rules.d/99-shield-plc-cpu-dma-latency.rules"
remove "$etc/tmpfiles.d/shield-plc.conf"
remove "$etc/security/limits.d/shield-plc.conf"
remove "$DESTDIR$PREFIX/share/doc/shield-plc/README.md"
rmdir -- "$DESTDIR$PREFIX/share/doc/shield-plc" 2>/dev/null || true

if ((purge)); then
    if [[ -d "$etc/shield-plc" ]]; then
        rm -rf -- "$etc/shield-plc"
        say "purged $etc/shield-plc"
    fi
    if ((live)); then
        rm -rf -- /var/lib/shield-plc /run/shield-plc
        rm -f -- /dev/shm/shield_plc_*
        say "purged /var/lib/shield-plc, /run/shield-plc and the stack's shared memory (/dev/shm/shield_plc_*)"
        if getent passwd "$SERVICE_USER" >/dev/null; then
            userdel "$SERVICE_USER"
            say "deleted user $SERVICE_USER"
        fi
    else
        say "DESTDIR uninstall: would delete user $SERVICE_USER, /var/lib/shield-plc and /run/shield-plc"
    fi
else
    say "kept $etc/shield-plc (configs, hmi.env, users.toml) and the user $SERVICE_USER; --purge removes them"
fi

if ((systemd_up)); then
    systemctl daemon-reload
    say "ran systemctl daemon-reload"
fi
if ((live)) && command -v udevadm >/dev/null && [[ -S /run/udev/control ]]; then
    udevadm control --reload
    say "reloaded udev rules"
fi
