#!/usr/bin/env bash
# Build Cirrus for a Raspberry Pi on another machine, and pack a release archive.
#
#   deploy/cross-build.sh [--check] TARGET…
#
#   TARGET   pi64      64-bit Raspberry Pi OS (Pi 3, 4, 5, Zero 2 W): aarch64-unknown-linux-gnu
#            pi32      32-bit Raspberry Pi OS on a Pi 2, 3, 4 or 5: armv7-unknown-linux-gnueabihf
#            pi-armv6  32-bit Raspberry Pi OS on a Pi 1 or Zero (W): arm-unknown-linux-gnueabihf
#            host      this machine
#            or any Rust target triple
#   --check  only check that the tool chain is there, build nothing
#
# Needs, per target: the Rust standard library (`rustup target add TRIPLE`) and a C cross
# linker (Debian: gcc-aarch64-linux-gnu or gcc-arm-linux-gnueabihf; armv6 needs a Raspberry Pi
# tool chain, Debian's armhf compiler emits armv7). Binaries are linked against glibc: build on
# a Debian no newer than the Pi's OS (bookworm for Raspberry Pi OS 12), or they will ask the Pi
# for symbols its glibc lacks. Writes dist/cirrus-VERSION-TRIPLE.tar.gz (binaries, deploy
# kit); on the Pi: tar xzf …; sudo cirrus-*/deploy/install.sh edge-node
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/.." && pwd)"
check=0
targets=()
for a in "$@"; do
    case "$a" in
        --check) check=1 ;;
        -h|--help) sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        -*) echo "cross-build.sh: unknown option $a" >&2; exit 64 ;;
        *) targets+=("$a") ;;
    esac
done
if [ "${#targets[@]}" -eq 0 ]; then
    echo "usage: cross-build.sh [--check] pi64|pi32|pi-armv6|host|TRIPLE…" >&2
    exit 64
fi

host="$(rustc -vV | sed -n 's/^host: //p')"
triple_of() {
    case "$1" in
        pi64) echo aarch64-unknown-linux-gnu ;;
        pi32) echo armv7-unknown-linux-gnueabihf ;;
        pi-armv6) echo arm-unknown-linux-gnueabihf ;;
        host) echo "$host" ;;
        *-*-*) echo "$1" ;;
        *) return 1 ;;
    esac
}
linker_of() {
    case "$1" in
        "$host") echo cc ;;
        aarch64-unknown-linux-gnu) echo aarch64-linux-gnu-gcc ;;
        armv7-unknown-linux-gnueabihf | arm-unknown-linux-gnueabihf) echo arm-linux-gnueabihf-gcc ;;
        *) echo "${1%%-*}-linux-gnu-gcc" ;;
    esac
}
package_of() {
    case "$1" in
        aarch64-linux-gnu-gcc) echo gcc-aarch64-linux-gnu ;;
        arm-linux-gnueabihf-gcc) echo gcc-arm-linux-gnueabihf ;;
        *) echo "a C compiler providing $1" ;;
    esac
}

problems=0
checked=()
for t in "${targets[@]}"; do
    if ! triple="$(triple_of "$t")"; then
        echo "cross-build.sh: unknown target ${t@Q} (pi64, pi32, pi-armv6, host or a triple)" >&2
        exit 64
    fi
    linker="${CROSS_LINKER:-$(linker_of "$triple")}"
    ok=1
    if [ "$triple" != "$host" ]; then
        installed="$(rustup target list --installed 2>/dev/null || true)"
        if ! grep -qx "$triple" <<<"$installed"; then
            echo "$t: the Rust standard library for $triple is missing: rustup target add $triple" >&2
            ok=0
        fi
    fi
    if ! command -v "$linker" >/dev/null 2>&1; then
        echo "$t: the linker $linker is missing: apt-get install $(package_of "$linker") (or set CROSS_LINKER)" >&2
        ok=0
    fi
    if [ "$ok" = 1 ]; then
        echo "$t: ready ($triple, linker $linker)"
        checked+=("$triple:$linker")
    else
        problems=1
    fi
done
[ "$problems" = 0 ] || exit 69
[ "$check" = 0 ] || exit 0

version="$(sed -n 's/^version = "\(.*\)"/\1/p' "$repo/Cargo.toml" | head -1)"
for tl in "${checked[@]}"; do
    triple="${tl%%:*}"
    linker="${tl#*:}"
    env_triple="$(tr 'a-z-' 'A-Z_' <<<"$triple")"
    echo "building $triple"
    (cd "$repo" && env "CARGO_TARGET_${env_triple}_LINKER=$linker" \
        cargo build --release --locked --target "$triple" \
        -p cirrus-edge --bin edge-node -p cirrus-fusion --bin fusion-service)
    target_dir="${CARGO_TARGET_DIR:-$repo/target}"
    "$here/package.sh" "$triple" "$target_dir/$triple/release" "$repo/dist" "$version"
done
