#!/usr/bin/env bash
# Install a Cirrus daemon with its configuration and systemd unit.
#
#   sudo deploy/install.sh edge-node [BINARY]        # beside each radio (a Raspberry Pi)
#   sudo deploy/install.sh fusion-service [BINARY]   # once per home, on any Linux machine
#
#   --root DIR   install under DIR instead of / (for images and tests: no user is created
#                and systemd is not touched)
#   --no-start   do not enable and start the service
#
# BINARY defaults to the one beside this script in a release archive (../bin/NAME, made by
# deploy/cross-build.sh), else to target/release/NAME of the checkout, built with cargo when
# missing. The script creates the `cirrus` system user (in `dialout`, for the serial port),
# installs the example configuration only if none exists (mode 0640, group cirrus: it may hold
# the MQTT password), installs the unit and enables it. Run it again to upgrade: the
# configuration is kept.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root=/
start=1
args=()
while [ $# -gt 0 ]; do
    case "$1" in
        --root) root="${2:?--root needs a directory}"; shift 2 ;;
        --no-start) start=0; shift ;;
        -h|--help) sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        -*) echo "install.sh: unknown option $1" >&2; exit 64 ;;
        *) args+=("$1"); shift ;;
    esac
done
if [ "${#args[@]}" -lt 1 ] || [ "${#args[@]}" -gt 2 ]; then
    echo "usage: install.sh [--root DIR] [--no-start] edge-node|fusion-service [BINARY]" >&2
    exit 64
fi
name="${args[0]}"
case "$name" in
    edge-node) package=cirrus-edge; unit=cirrus-edge-node.service ;;
    fusion-service) package=cirrus-fusion; unit=cirrus-fusion-service.service ;;
    *) echo "install.sh: unknown daemon ${name@Q} (edge-node or fusion-service)" >&2; exit 64 ;;
esac
bin="${args[1]:-}"
if [ -z "$bin" ]; then
    if [ -x "$here/../bin/$name" ]; then
        bin="$here/../bin/$name"
    else
        bin="$here/../target/release/$name"
        [ -x "$bin" ] || (cd "$here/.." && cargo build --release --locked -p "$package" --bin "$name")
    fi
fi
[ -x "$bin" ] || { echo "install.sh: no executable at $bin" >&2; exit 66; }

dest="${root%/}"
install -d -m 0755 "$dest/usr/local/bin" "$dest/etc/cirrus" "$dest/etc/systemd/system"
install -m 0755 "$bin" "$dest/usr/local/bin/$name"
# The release build keeps line tables for backtraces; a Pi does not need them on disk.
if command -v strip >/dev/null 2>&1; then strip "$dest/usr/local/bin/$name" 2>/dev/null || true; fi

if [ "$root" = / ]; then
    if ! id cirrus >/dev/null 2>&1; then
        useradd --system --no-create-home --shell /usr/sbin/nologin cirrus
    fi
    # The serial port of the radio belongs to group dialout.
    if getent group dialout >/dev/null; then usermod -a -G dialout cirrus; fi
fi
config="$dest/etc/cirrus/$name.toml"
if [ -e "$config" ]; then
    echo "kept $config"
else
    install -m 0640 "$here/$name.toml" "$config"
    if [ "$root" = / ]; then chgrp cirrus "$config"; fi
    echo "installed $config: edit it (site, device, serial port or zones), then restart the service"
fi
install -m 0644 "$here/$unit" "$dest/etc/systemd/system/$unit"
echo "installed $dest/usr/local/bin/$name and $dest/etc/systemd/system/$unit"

if [ "$root" = / ] && [ "$start" = 1 ]; then
    systemctl daemon-reload
    systemctl enable --now "$unit"
    systemctl --no-pager status "$unit" || true
    echo "follow the log with: journalctl -u $unit -f"
fi
