"""A client nobody on the team wrote: the official Python binding of Zenoh (PyPI
`eclipse-zenoh`) subscribes to `<ns>/**` at a bridge for a while and parses every payload as
JSON. Prints one JSON object: messages per key, how many parsed, and the telemetry seen.

usage: zenoh_client.py ENDPOINT SECONDS [NAMESPACE]
"""
import json
import sys
import threading
import time

import zenoh

endpoint, seconds = sys.argv[1], float(sys.argv[2])
ns = sys.argv[3] if len(sys.argv) > 3 else "finstack"
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("listen/endpoints", "[]")
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("scouting/gossip/enabled", "false")
conf.insert_json5("connect/timeout_ms", "-1")
conf.insert_json5("connect/exit_on_failure", "false")

lock = threading.Lock()
counts, bad, telemetry = {}, [], []


def on_sample(sample):
    key = str(sample.key_expr)
    raw = sample.payload.to_bytes()
    try:
        value = json.loads(raw)
    except ValueError as e:
        with lock:
            bad.append(f"{key}: {e}")
        return
    with lock:
        counts[key] = counts.get(key, 0) + 1
        if key.endswith("/telemetry"):
            telemetry.append(value)


with zenoh.open(conf) as session:
    sub = session.declare_subscriber(f"{ns}/**", on_sample)
    time.sleep(seconds)
    sub.undeclare()
with lock:
    print(json.dumps({
        "counts": counts,
        "bad": bad,
        "telemetry": len(telemetry),
        "telemetry_fields": sorted(telemetry[-1].keys()) if telemetry else [],
        "telemetry_k": [t["k"] for t in telemetry],
    }))
