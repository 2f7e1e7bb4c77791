#!/usr/bin/env python3
"""A Cirrus consumer in Python (eclipse-zenoh, PyPI): query a site's state, then print presence
changes as they arrive. See docs/consumers.md.

    pip install eclipse-zenoh==1.10.2
    python3 docs/examples/cirrus_client.py --connect tcp/127.0.0.1:7448 --site home

Each line printed is one JSON object: {"state": "<part>", ...the part's JSON} for each reply of
the state query, then {"presence": ...Occupancy} for each zone change (and periodic report).
"""

import argparse
import json
import sys
import time

import zenoh


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", required=True, help="zenoh endpoint of fusion-service or a router")
    ap.add_argument("--site", default="home")
    ap.add_argument("--seconds", type=float, default=0, help="stop after this long (0: never)")
    args = ap.parse_args()

    zenoh.init_log_from_env_or("error")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")

    def out(obj):
        print(json.dumps(obj), flush=True)

    with zenoh.open(conf) as session:
        # Everything the service knows, one reply per part: map, tracks, zones, nodes.
        for reply in session.get(f"cirrus/{args.site}/state/**"):
            if reply.ok is None:
                print(f"error reply: {reply.err.payload.to_string()}", file=sys.stderr)
                continue
            part = str(reply.ok.key_expr).rsplit("/", 1)[-1]
            out({"state": part, **json.loads(reply.ok.payload.to_string())})

        # Presence as it changes (and each zone every 10 s).
        def on_presence(sample: zenoh.Sample):
            out({"presence": json.loads(sample.payload.to_string())})

        session.declare_subscriber(f"cirrus/{args.site}/presence/*", on_presence)
        start = time.monotonic()
        try:
            while args.seconds <= 0 or time.monotonic() - start < args.seconds:
                time.sleep(0.1)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
