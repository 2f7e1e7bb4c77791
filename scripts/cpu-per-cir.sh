#!/usr/bin/env bash
# CPU time the edge-node daemon spends per CIR, end to end (read, filter, encode, publish on
# zenoh), to estimate a Raspberry Pi's load. Simulates 60 s of the four-device room, replays it
# as fast as possible through `edge-node run` publishing for every receiver (so the figure
# covers 12 channels), and reads the process's user + system CPU time from /proc when the
# replay has finished.
#
#   scripts/cpu-per-cir.sh            # release build of this tree
#   EDGE_NODE=/tmp/old/edge-node scripts/cpu-per-cir.sh
set -euo pipefail
cd "$(dirname "$0")/.."
# EDGE_NODE=path/to/edge-node measures another build (to compare two versions).
if [ -n "${EDGE_NODE:-}" ]; then
    bin=$EDGE_NODE
else
    cargo build --release -p cirrus-edge --bin edge-node >&2
    bin=target/release/edge-node
fi
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
$bin sim edge-node/scenes/four-devices-walker.toml --duration 60 --capture "$dir/c.jsonl" --truth "$dir/t.jsonl" 2>/dev/null
cirs=$(grep -c '"type":"cir"' "$dir/c.jsonl")
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
cat > "$dir/node.toml" <<TOML
site = "home"
device = 1
[source]
kind = "replay"
capture = "c.jsonl"
speed = "max"
all_devices = true
[zenoh]
listen = ["tcp/127.0.0.1:$port"]
TOML
RUST_LOG=info $bin run --config "$dir/node.toml" 2> "$dir/log" &
pid=$!
for _ in $(seq 600); do
    grep -q "replay finished" "$dir/log" && break
    sleep 0.1
done
read -r utime stime < <(awk '{print $14, $15}' /proc/$pid/stat)
kill -TERM $pid
wait $pid || true
hz=$(getconf CLK_TCK)
python3 - "$utime" "$stime" "$hz" "$cirs" <<'PY'
import sys
u, s, hz, n = (float(x) for x in sys.argv[1:])
cpu = (u + s) / hz
print(f"{int(n)} CIRs, CPU {cpu:.2f} s (user {u/hz:.2f}, system {s/hz:.2f}): {cpu / n * 1e6:.1f} µs per CIR")
print(f"a node receiving 564 CIRs/s (thesis P5: 3 peers × 188 Hz) needs {cpu / n * 564 * 100:.2f} % of one core of this machine")
PY
