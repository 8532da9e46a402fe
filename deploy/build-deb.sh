#!/usr/bin/env bash
# Build the Debian package of the shield-plc stack (shield-plc_<version>_<arch>.deb)
# from the release binaries, with dpkg-deb. Build it on a build machine, copy
# the .deb to the industrial PC and install it there with
#   apt install ./shield-plc_*.deb
# See deploy/README.md ("Install from the Debian package").
#
# Usage: deploy/build-deb.sh [--no-build] [--out DIR] [--help]
#
#   --no-build      do not run cargo; take the binaries as they are
#   --out DIR       where the .deb goes (default: target/deb)
#
# Environment:
#   SHIELD_BIN_DIR  where the built binaries are (default: the workspace's
#                   target/release, or $CARGO_TARGET_DIR/release)
#   CARGO           cargo to build with (default: cargo)
#
# Needs dpkg-deb and dpkg-shlibdeps (Debian: dpkg-dev), binutils (strip,
# objcopy), gzip. The version is the top entry of deploy/debian/changelog,
# whose upstream part must equal the workspace version in Cargo.toml. The
# debug information stripped from the binaries is kept beside the .deb in
# DIR/debug/<binary>.debug (for a post-mortem; gdb finds it by build id).
set -euo pipefail
umask 022

# the three services, and the offline workbench (no unit: run by hand)
BINS=(rt-controller plant-emulator hmi-bridge shield-workbench)
UNITS=(rt-controller.service plant-emulator.service hmi-bridge.service shield-plc.target)

say() { printf 'build-deb.sh: %s\n' "$*"; }
die() {
    printf 'build-deb.sh: error: %s\n' "$*" >&2
    exit 1
}

build=1
out=
while (($# > 0)); do
    case "$1" in
    --no-build) build=0 ;;
    --out)
        (($# > 1)) || die "--out needs a directory"
        out=$2
        shift
        ;;
    -h | --help)
        sed -n '2,23p' "$0" | sed 's/^# \{0,1\}//'
        exit 0
        ;;
    *)
        printf 'build-deb.sh: error: unknown argument %q (try --help)\n' "$1" >&2
        exit 2
        ;;
    esac
    shift
done

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
src=$(cd "$here/.." && pwd)
deb=$here/debian
target=${CARGO_TARGET_DIR:-$src/target}
out=${out:-$target/deb}
bin_dir=${SHIELD_BIN_DIR:-$target/release}

for tool in dpkg-deb dpkg-shlibdeps dpkg-parsechangelog strip objcopy gzip; do
    command -v "$tool" >/dev/null ||
        die "$tool not found (Debian: apt-get install dpkg-dev binutils gzip)"
done

# --- version --------------------------------------------------------------------
version=$(dpkg-parsechangelog -l "$deb/changelog" -S Version)
maintainer=$(dpkg-parsechangelog -l "$deb/changelog" -S Maintainer)
changelog_epoch=$(dpkg-parsechangelog -l "$deb/changelog" -S Timestamp)
cargo_version=$(sed -n '/^\[workspace.package\]/,/^\[/s/^version *= *"\(.*\)"/\1/p' "$src/Cargo.toml")
[[ "${version%-*}" == "$cargo_version" ]] ||
    die "deploy/debian/changelog is at $version but Cargo.toml at $cargo_version: add a changelog entry"
arch=$(dpkg --print-architecture)

# --- binaries -------------------------------------------------------------------
if ((build)); then
    # The four packages by name: a workspace build would include the system
    # tests, whose dependency turns on rt-controller's test hooks (--debug-stall).
    say "building: (cd $src && ${CARGO:-cargo} build --release --locked -p rt-controller -p plant-emulator -p hmi-bridge -p shield-workbench)"
    (cd "$src" && "${CARGO:-cargo}" build --release --locked -p rt-controller -p plant-emulator -p hmi-bridge -p shield-workbench)
fi
for b in "${BINS[@]}"; do
    [[ -x "$bin_dir/$b" ]] || die "no executable $bin_dir/$b (build first, or set SHIELD_BIN_DIR)"
done
# Reproducible: file dates and gzip headers from the changelog's date. Exported
# only after the build: the C parts' build scripts (cc: zstd, lz4, ring) rerun
# when SOURCE_DATE_EPOCH changes, so exporting it for cargo would compile them and
# everything above them again, and the next plain build once more.
export SOURCE_DATE_EPOCH=${SOURCE_DATE_EPOCH:-$changelog_epoch}

# --- configuration: the four layered files once they exist, else the default ----
# (each process reads the sections it owns; separate files let a site tune
# one process without touching the others)
if [[ -f "$src/config/site.toml" ]]; then
    configs=(site.toml controller.toml emulator.toml hmi.toml)
    for c in "${configs[@]}"; do
        [[ -f "$src/config/$c" ]] || die "config/site.toml exists but config/$c does not"
    done
    config_src() { printf '%s' "$src/config/$1"; }
else
    configs=(controller.toml emulator.toml hmi.toml)
    config_src() { printf '%s' "$src/config/default.toml"; }
fi

# --- the tree ---------------------------------------------------------------------
mkdir -p "$out"
# Absolute: the steps below change directory (dpkg-shlibdeps runs in $work/src).
out=$(cd "$out" && pwd)
work=$(mktemp -d "$out/.build-deb.XXXXXX")
trap 'rm -rf "$work"' EXIT
root=$work/root
doc=$root/usr/share/doc/shield-plc
mkdir -p "$root/DEBIAN" "$root/usr/bin" "$doc"

mkdir -p "$out/debug"
for b in "${BINS[@]}"; do
    install -m 0755 "$bin_dir/$b" "$root/usr/bin/$b"
    objcopy --only-keep-debug "$root/usr/bin/$b" "$out/debug/$b.debug"
    # As dh_strip does: no symbol table, no debug sections, no .comment/.note.
    strip --remove-section=.comment --remove-section=.note --strip-unneeded "$root/usr/bin/$b"
done

# Units: the package's binaries and docs are under /usr, not /usr/local.
unit_dir=$root/usr/lib/systemd/system
mkdir -p "$unit_dir"
for u in "${UNITS[@]}"; do
    {
        printf '# Installed by the shield-plc package: binaries in /usr/bin, this guide in\n'
        printf '# /usr/share/doc/shield-plc/deploy.md. Override settings with\n'
        # The backticks are quoting in the unit's comment, not a command.
        # shellcheck disable=SC2016
        printf '# `systemctl edit %s`, not by editing this file.\n' "$u"
        sed -e 's|^\(ExecStart\(Pre\)\{0,1\}=\)/usr/local/bin/|\1/usr/bin/|' \
            -e 's|^Documentation=file:///usr/local/share/doc/shield-plc/README.md|Documentation=file:///usr/share/doc/shield-plc/deploy.md|' \
            "$here/$u"
    } >"$unit_dir/$u"
    chmod 0644 "$unit_dir/$u"
    if grep -n '^[A-Za-z]*=.*/usr/local/' "$unit_dir/$u"; then
        die "$u still refers to /usr/local after rewriting"
    fi
done

install -D -m 0644 "$deb/sysusers.conf" "$root/usr/lib/sysusers.d/shield-plc.conf"
install -D -m 0644 "$here/shield-plc.tmpfiles" "$root/usr/lib/tmpfiles.d/shield-plc.conf"
install -D -m 0644 "$here/99-shield-plc-cpu-dma-latency.rules" \
    "$root/usr/lib/udev/rules.d/99-shield-plc-cpu-dma-latency.rules"

# Conffiles: everything under /etc (dpkg keeps a site's edits on upgrade and asks).
install -D -m 0644 "$here/limits.conf" "$root/etc/security/limits.d/shield-plc.conf"
mkdir -p "$root/etc/shield-plc"
for c in "${configs[@]}"; do
    install -m 0644 "$(config_src "$c")" "$root/etc/shield-plc/$c"
done
install -m 0644 "$here/hmi.env" "$root/etc/shield-plc/hmi.env"
(cd "$root" && find etc -type f | sort | sed 's|^|/|') >"$root/DEBIAN/conffiles"

# --- docs -------------------------------------------------------------------------
install -m 0644 "$src/README.md" "$doc/README.md"
install -m 0644 "$here/README.md" "$doc/deploy.md"
install -m 0644 "$src/config/README.md" "$doc/config.md"
install -m 0644 "$deb/copyright" "$doc/copyright"
gzip -9nc "$deb/changelog" >"$doc/changelog.Debian.gz"
chmod 0644 "$doc/changelog.Debian.gz"
install -D -m 0644 "$here/nginx/shield-hmi.conf" "$doc/examples/nginx/shield-hmi.conf"
install -D -m 0644 "$here/nftables/shield-hmi.nft" "$doc/examples/nftables/shield-hmi.nft"
# The crates linked into the binaries, for the copyright file's note.
if command -v "${CARGO:-cargo}" >/dev/null; then
    (cd "$src" && "${CARGO:-cargo}" tree --locked --offline -e normal --prefix none \
        -f '{p} {l}' -p rt-controller -p plant-emulator -p hmi-bridge -p shield-workbench 2>/dev/null) |
        grep -v '(/' | sed 's/ (\*)$//' | sort -u >"$doc/third-party-crates.txt" ||
        die "cargo tree failed: cannot list the linked crates"
else
    die "cargo not found: needed to list the linked crates (third-party-crates.txt)"
fi
[[ -s "$doc/third-party-crates.txt" ]] || die "no crates listed in third-party-crates.txt"

# Manual pages from each binary's --help (lintian wants one per /usr/bin program).
man_dir=$root/usr/share/man/man1
mkdir -p "$man_dir"
man_date=$(date -u -d "@$SOURCE_DATE_EPOCH" +%Y-%m-%d)
for b in "${BINS[@]}"; do
    help=$("$bin_dir/$b" --help) || die "$b --help failed"
    summary=$(printf '%s\n' "$help" | head -n1)
    {
        printf '.TH %s 1 "%s" "shield-plc %s" "shield-plc"\n' "${b^^}" "$man_date" "$cargo_version"
        printf '.SH NAME\n%s \\- %s\n' "$b" "${summary//-/\\-}"
        printf '.SH SYNOPSIS\n.B %s\n[\\fIOPTIONS\\fR]\n' "$b"
        printf '.SH DESCRIPTION\nThe output of \\fB%s \\-\\-help\\fR:\n.PP\n.nf\n' "$b"
        printf '%s\n' "$help" | tail -n +2 | sed -e 's/\\/\\\\/g' -e 's/^\./\\\&./' -e "s/^'/\\\\\&'/"
        if [[ " ${UNITS[*]} " == *" $b.service "* ]]; then
            printf '.fi\n.SH FILES\n/etc/shield-plc/ (configuration), /usr/lib/systemd/system/%s.service\n' "$b"
        else
            printf '.fi\n.SH FILES\n/etc/shield-plc/ (configuration)\n'
        fi
        printf '.SH SEE ALSO\n/usr/share/doc/shield-plc/deploy.md, /usr/share/doc/shield-plc/config.md\n'
    } | gzip -9n >"$man_dir/$b.1.gz"
    chmod 0644 "$man_dir/$b.1.gz"
done

# --- control ----------------------------------------------------------------------
# Shared-library dependencies of the binaries (libc6, libgcc-s1) from
# dpkg-shlibdeps, which wants a debian/control of a source package to read.
mkdir -p "$work/src/debian"
printf 'Source: shield-plc\n\nPackage: shield-plc\nArchitecture: any\n' >"$work/src/debian/control"
shlibs=$(cd "$work/src" && dpkg-shlibdeps -O "${BINS[@]/#/$root/usr/bin/}" 2>"$work/shlibdeps.err") ||
    die "dpkg-shlibdeps failed: $(cat "$work/shlibdeps.err")"
shlibs=${shlibs#shlibs:Depends=}
[[ -n "$shlibs" ]] || die "dpkg-shlibdeps found no dependencies"
# systemd: sysusers/tmpfiles in the postinst and the units; passwd: userdel on purge.
depends="$shlibs, systemd, passwd"

installed_size=$(du -s -k --apparent-size --exclude=DEBIAN "$root" | cut -f1)
sed -e "s|@VERSION@|$version|" -e "s|@ARCH@|$arch|" -e "s|@MAINTAINER@|$maintainer|" \
    -e "s|@INSTALLED_SIZE@|$installed_size|" -e "s|@DEPENDS@|$depends|" \
    "$deb/control.in" >"$root/DEBIAN/control"
for s in postinst prerm postrm; do
    install -m 0755 "$deb/$s" "$root/DEBIAN/$s"
done
(cd "$root" && find . -path ./DEBIAN -prune -o -type f -printf '%P\0' | sort -z |
    xargs -0 md5sum) >"$root/DEBIAN/md5sums"
chmod 0644 "$root/DEBIAN/control" "$root/DEBIAN/conffiles" "$root/DEBIAN/md5sums"
find "$root" -newermt "@$SOURCE_DATE_EPOCH" -exec touch -h -d "@$SOURCE_DATE_EPOCH" {} +

pkg=$out/shield-plc_${version}_${arch}.deb
dpkg-deb --root-owner-group -Zxz --build "$root" "$pkg" >/dev/null
say "built $pkg ($(du -h "$pkg" | cut -f1); Depends: $depends)"
say "install it on the target with: apt install ./$(basename "$pkg")"
