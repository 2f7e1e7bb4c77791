#!/usr/bin/env bash
# Pack a release archive from built binaries (deploy/cross-build.sh calls it after building).
#
#   deploy/package.sh TRIPLE BIN_DIR OUT_DIR [VERSION]
#
# Writes OUT_DIR/cirrus-VERSION-TRIPLE.tar.gz holding cirrus-VERSION-TRIPLE/bin/ (edge-node and
# fusion-service, whichever BIN_DIR has; at least one), deploy/ (configurations, units,
# install.sh, make-certs.sh, make-acl.sh, zenohd.json5), README.md, LICENSE files and SHA256SUMS.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/.." && pwd)"
if [ $# -lt 3 ] || [ $# -gt 4 ]; then
    echo "usage: package.sh TRIPLE BIN_DIR OUT_DIR [VERSION]" >&2
    exit 64
fi
triple="$1"
bins="$2"
out="$3"
version="${4:-$(sed -n 's/^version = "\(.*\)"/\1/p' "$repo/Cargo.toml" | head -1)}"
name="cirrus-$version-$triple"
stage="$(mktemp -d)"
trap 'rm -rf "$stage"' EXIT
install -d "$stage/$name/bin" "$stage/$name/deploy"
found=0
for b in edge-node fusion-service; do
    if [ -x "$bins/$b" ]; then
        install -m 0755 "$bins/$b" "$stage/$name/bin/$b"
        found=1
    fi
done
[ "$found" = 1 ] || { echo "package.sh: neither edge-node nor fusion-service in $bins" >&2; exit 66; }
for f in "$here"/*; do
    case "$f" in
        */package.sh | */cross-build.sh) ;;
        *) install -m "$([ -x "$f" ] && echo 0755 || echo 0644)" "$f" "$stage/$name/deploy/" ;;
    esac
done
for f in "$repo"/README.md "$repo"/LICENSE*; do
    [ -e "$f" ] && install -m 0644 "$f" "$stage/$name/"
done
(cd "$stage/$name" && find . -type f ! -name SHA256SUMS | sort | xargs sha256sum >SHA256SUMS)
install -d "$out"
tar -C "$stage" -czf "$out/$name.tar.gz" "$name"
echo "wrote $out/$name.tar.gz"
