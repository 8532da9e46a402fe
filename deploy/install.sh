#!/usr/bin/env bash
# Install the shield-plc stack: binaries, systemd units, configs, udev rule,
# tmpfiles entry, limits note, the system user. See deploy/README.md.
#
# Usage: deploy/install.sh [--no-build] [--help]
#
# Environment:
#   DESTDIR         staging root (packaging, tests); nothing outside it is
#                   touched and no user is created, systemctl is not run
#   PREFIX          install prefix of binaries and docs (default /usr/local)
#   SKIP_BUILD=1    same as --no-build
#   SHIELD_BIN_DIR  where the built binaries are (default: the workspace's
#                   target/release, or $CARGO_TARGET_DIR/release)
#   CARGO           cargo to build with (default: cargo)
#
# Units always go to $DESTDIR/etc/systemd/system and configs to
# $DESTDIR/etc/shield-plc; an existing, edited config is never overwritten
# (the new default lands beside it as *.toml.new).
set -euo pipefail

SERVICE_USER=shield-plc
# the three services, and the offline workbench (no unit: run by hand)
BINS=(rt-controller plant-emulator hmi-bridge shield-workbench)
UNITS=(rt-controller.service plant-emulator.service hmi-bridge.service shield-plc.target)
# The layered files of config/: site.toml holds what all processes share, each
# process file only what that process changes and names site.toml; every
# other key has the shipped default (config/README.md, "Layers").
CONFIGS=(site.toml controller.toml emulator.toml hmi.toml)

usage() {
    sed -n '2,18p' "$0" | sed 's/^# \{0,1\}//'
}

say() {
    printf 'install.sh: %s\n' "$*"
}

die() {
    printf 'install.sh: error: %s\n' "$*" >&2
    exit 1
}

build=1
if [[ "${SKIP_BUILD:-0}" == 1 ]]; then
    build=0
fi
while (($# > 0)); do
    case "$1" in
    --no-build) build=0 ;;
    -h | --help)
        usage
        exit 0
        ;;
    *)
        printf 'install.sh: error: unknown argument %q (try --help)\n' "$1" >&2
        exit 2
        ;;
    esac
    shift
done

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/.." && pwd)
DESTDIR=${DESTDIR:-}
PREFIX=${PREFIX:-/usr/local}
PREFIX=${PREFIX%/}
[[ "$PREFIX" == /* ]] || die "PREFIX must be an absolute path, got '$PREFIX'"
if [[ -n "${SHIELD_BIN_DIR:-}" ]]; then
    bin_dir=$SHIELD_BIN_DIR
elif [[ -n "${CARGO_TARGET_DIR:-}" ]]; then
    bin_dir=$CARGO_TARGET_DIR/release
else
    bin_dir=$root/target/release
fi

live=0
if [[ -z "$DESTDIR" ]]; then
    live=1
    ((EUID == 0)) || die "installing into / needs root (or set DESTDIR=... to stage)"
fi

etc=$DESTDIR/etc
conf_dir=$etc/shield-plc
unit_dir=$etc/systemd/system
bin_dest=$DESTDIR$PREFIX/bin
doc_dir=$DESTDIR$PREFIX/share/doc/shield-plc

# --- build ------------------------------------------------------------------
if ((build)); then
    # The four packages by name: a workspace build would include the system
    # tests, whose dependency turns on rt-controller's test hooks (--debug-stall).
    say "building: (cd $root && ${CARGO:-cargo} build --release -p rt-controller -p plant-emulator -p hmi-bridge -p shield-workbench)"
    (cd "$root" && "${CARGO:-cargo}" build --release -p rt-controller -p plant-emulator -p hmi-bridge -p shield-workbench)
    if [[ -z "${SHIELD_BIN_DIR:-}" ]]; then
        bin_dir=${CARGO_TARGET_DIR:-$root/target}/release
    fi
else
    say "not building (--no-build); taking binaries from $bin_dir"
fi
for b in "${BINS[@]}"; do
    [[ -x "$bin_dir/$b" ]] || die "no executable $bin_dir/$b (build first, or set SHIELD_BIN_DIR)"
done

# --- the system user ----------------------------------------------------------
useradd_cmd=(useradd --system --user-group --home-dir /var/lib/shield-plc
    --no-create-home --shell /usr/sbin/nologin
    --comment "shield thrust soft-PLC" "$SERVICE_USER")
if ((live)); then
    if getent passwd "$SERVICE_USER" >/dev/null; then
        say "user $SERVICE_USER exists"
    else
        "${useradd_cmd[@]}"
        say "created system user: ${useradd_cmd[*]@Q}"
    fi
else
    say "DESTDIR install: would create the system user if missing: ${useradd_cmd[*]@Q}"
fi

# --- binaries -----------------------------------------------------------------
mkdir -p "$bin_dest"
for b in "${BINS[@]}"; do
    install -m 0755 "$bin_dir/$b" "$bin_dest/$b"
    say "installed binary $bin_dest/$b"
done

# --- units (ExecStart/Documentation paths follow PREFIX) ----------------------
mkdir -p "$unit_dir"
for u in "${UNITS[@]}"; do
    text=$(<"$here/$u")
    # Quoted replacement: no '&' or pattern magic from PREFIX.
    printf '%s\n' "${text//'/usr/local/'/"$PREFIX/"}" >"$unit_dir/$u.tmp"
    chmod 0644 "$unit_dir/$u.tmp"
    mv -f "$unit_dir/$u.tmp" "$unit_dir/$u"
    say "installed unit $unit_dir/$u (paths under $PREFIX)"
done

# --- configs: never overwrite an edited file ----------------------------------
mkdir -p "$conf_dir"
chmod 0750 "$conf_dir"
if ((live)); then
    chgrp "$SERVICE_USER" "$conf_dir"
fi
install_config() { # <source> <destination> <mode>
    local src=$1 dst=$2 mode=$3
    if [[ -e "$dst" ]]; then
        if cmp -s "$src" "$dst"; then
            say "config $dst is up to date"
            return
        fi
        install -m "$mode" "$src" "$dst.new"
        if ((live)); then chgrp "$SERVICE_USER" "$dst.new"; fi
        say "config $dst exists and differs: kept it, new default written to $dst.new (merge by hand)"
    else
        install -m "$mode" "$src" "$dst"
        if ((live)); then chgrp "$SERVICE_USER" "$dst"; fi
        say "installed config $dst"
    fi
}
for c in "${CONFIGS[@]}"; do
    # 0640 root:shield-plc: site settings are not for every local user.
    install_config "$root/config/$c" "$conf_dir/$c" 0640
done
if [[ -e "$conf_dir/hmi.env" ]]; then
    say "kept $conf_dir/hmi.env"
else
    install -m 0640 "$here/hmi.env" "$conf_dir/hmi.env"
    if ((live)); then chgrp "$SERVICE_USER" "$conf_dir/hmi.env"; fi
    say "created $conf_dir/hmi.env"
fi
# The operator accounts (hmi.users_file = "users.toml" beside hmi.toml), empty
# until `hmi-bridge user add`: the HMI is read-only until then. 0640
# root:shield-plc; the CLI keeps owner, group and mode when it rewrites it.
if [[ -e "$conf_dir/users.toml" ]]; then
    say "kept $conf_dir/users.toml"
else
    install -m 0640 /dev/null "$conf_dir/users.toml"
    if ((live)); then chgrp "$SERVICE_USER" "$conf_dir/users.toml"; fi
    say "created $conf_dir/users.toml (add operators with: hmi-bridge --config $conf_dir/hmi.toml user add NAME --role operator)"
fi

# --- host integration files ---------------------------------------------------
install -D -m 0644 "$here/99-shield-plc-cpu-dma-latency.rules" \
    "$etc/udev/rules.d/99-shield-plc-cpu-dma-latency.rules"
say "installed udev rule $etc/udev/rules.d/99-shield-plc-cpu-dma-latency.rules (group $SERVICE_USER rw on /dev/cpu_dma_latency)"
install -D -m 0644 "$here/shield-plc.tmpfiles" "$etc/tmpfiles.d/shield-plc.conf"
say "installed tmpfiles entry $etc/tmpfiles.d/shield-plc.conf (/run/shield-plc, /var/lib/shield-plc)"
install -D -m 0644 "$here/limits.conf" "$etc/security/limits.d/shield-plc.conf"
say "installed limits note $etc/security/limits.d/shield-plc.conf (rtprio/memlock for manual runs)"
install -D -m 0644 "$here/README.md" "$doc_dir/README.md"
say "installed docs $doc_dir/README.md"

# --- activate (live installs only) --------------------------------------------
if ((live)); then
    if command -v systemd-tmpfiles >/dev/null; then
        systemd-tmpfiles --create /etc/tmpfiles.d/shield-plc.conf
        say "ran systemd-tmpfiles --create /etc/tmpfiles.d/shield-plc.conf"
    fi
    if command -v udevadm >/dev/null && [[ -S /run/udev/control ]]; then
        udevadm control --reload
        udevadm trigger --name-match=cpu_dma_latency || true
        say "reloaded udev rules"
    fi
    if [[ -d /run/systemd/system ]]; then
        systemctl daemon-reload
        say "ran systemctl daemon-reload"
        say "enable and start the stack with: systemctl enable --now shield-plc.target"
    else
        say "systemd is not running here; on the target: systemctl daemon-reload && systemctl enable --now shield-plc.target"
    fi
else
    say "DESTDIR install done under $DESTDIR; on the target: systemctl daemon-reload && systemctl enable --now shield-plc.target"
fi
