#!/usr/bin/env bash
# Install a Cirrus edge node on a Raspberry Pi (Raspberry Pi OS / Debian, 64-bit).
#
#   sudo deploy/install-pi.sh [path/to/edge-node]
#
# Builds the binary with cargo when none is given (needs a Rust toolchain on the Pi, or copy a
# binary built elsewhere with `cargo build --release -p cirrus-edge --target aarch64-unknown-linux-gnu`),
# creates the `cirrus` user (in `dialout` for the serial port), installs the example
# configuration if none exists, and enables the service.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
bin="${1:-}"
if [ -z "$bin" ]; then
    (cd "$here/.." && cargo build --release -p cirrus-edge --bin edge-node)
    bin="$here/../target/release/edge-node"
fi
# Stripped: the release build keeps line tables for backtraces, which a Pi does not need.
install -s -m 0755 "$bin" /usr/local/bin/edge-node
id cirrus >/dev/null 2>&1 || useradd --system --no-create-home --groups dialout --shell /usr/sbin/nologin cirrus
install -d -m 0755 /etc/cirrus
if [ ! -e /etc/cirrus/edge-node.toml ]; then
    install -m 0644 "$here/edge-node.toml" /etc/cirrus/edge-node.toml
    echo "Edit /etc/cirrus/edge-node.toml (site, device, port), then: systemctl restart cirrus-edge-node"
fi
install -m 0644 "$here/cirrus-edge-node.service" /etc/systemd/system/cirrus-edge-node.service
systemctl daemon-reload
systemctl enable --now cirrus-edge-node
systemctl --no-pager status cirrus-edge-node || true
