"""An independent foxglove.websocket.v1 client for tests/foxglove.rs (PyPI `websockets`,
`mcap-ros2-support`), written from the published protocol, not from the server's code:

- the client connects with the subprotocol `foxglove.websocket.v1`, or its new name
  `foxglove.sdk.v1` (the same protocol; the Foxglove SDK's servers accept only the new name);
- the server sends JSON text messages: `serverInfo` first, then `advertise` (channels with
  id, topic, encoding, schemaName, schema, schemaEncoding), and `status` messages;
- the client subscribes with `{"op": "subscribe", "subscriptions": [{"id", "channelId"}]}`;
- the server sends binary frames: opcode 0x01, u32 LE subscription id, u64 LE log time (ns),
  then the message payload (here ROS 2 CDR, decoded with the channel's ros2msg schema).

Usage:
  foxglove_client.py URL view SECONDS TOPIC[,TOPIC...]
      subscribes to the topics; once the first message arrives, collects for SECONDS more
      (20 s at most in all); prints one JSON line with serverInfo and the channels, then one
      line per message {"topic", "log_time", "msg"}, then {"done": true, "statuses": [...]}.
  foxglove_client.py URL publish
      tries to write: advertises a client channel and sends a message on it, asks for
      parameters and calls a service; prints {"serverInfo", "statuses", "open"} as one line.
  foxglove_client.py URL legacy
      offers only the old name `foxglove.websocket.v1`; prints {"accepted", "status"}.
"""

import json
import struct
import sys
import time

from mcap_ros2._dynamic import generate_dynamic
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def handshake(ws, wanted, timeout=10.0):
    """serverInfo and the advertised channels (by id), until every wanted topic is there."""
    info, channels, statuses = None, {}, []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if info is not None and all(any(c["topic"] == t for c in channels.values()) for t in wanted):
            break
        try:
            raw = ws.recv(timeout=max(0.05, end - time.monotonic()))
        except TimeoutError:
            break
        if isinstance(raw, bytes):
            continue
        m = json.loads(raw)
        if m["op"] == "serverInfo":
            info = m
        elif m["op"] == "advertise":
            for c in m["channels"]:
                channels[c["id"]] = c
        elif m["op"] == "status":
            statuses.append(m)
    return info, channels, statuses


def plain(msg):
    """A decoded message's fields (the generated classes keep them in __slots__)."""
    names = getattr(msg, "__slots__", None) or list(vars(msg))
    return {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in ((n, getattr(msg, n)) for n in names)}


def view(url, seconds, topics):
    out = sys.stdout
    with connect(url, subprotocols=SUBPROTOCOLS, max_size=None) as ws:
        assert ws.subprotocol in SUBPROTOCOLS, ws.subprotocol
        info, channels, statuses = handshake(ws, topics)
        print(json.dumps({"serverInfo": info, "subprotocol": ws.subprotocol,
                          "channels": sorted(channels.values(), key=lambda c: c["id"])}), file=out)
        subs, decoders = {}, {}
        for sub_id, t in enumerate(topics, start=1):
            ch = next(c for c in channels.values() if c["topic"] == t)
            subs[sub_id] = ch
            decoders[sub_id] = generate_dynamic(ch["schemaName"], ch["schema"])[ch["schemaName"]]
        ws.send(json.dumps({"op": "subscribe",
                            "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in subs.items()]}))
        first, end = None, time.monotonic() + 20.0
        while time.monotonic() < end and (first is None or time.monotonic() < first + seconds):
            try:
                raw = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(raw, str):
                m = json.loads(raw)
                if m["op"] == "status":
                    statuses.append(m)
                continue
            if raw[0] != 0x01:
                continue
            sub_id, log_time = struct.unpack_from("<IQ", raw, 1)
            payload = raw[13:]
            msg = plain(decoders[sub_id](payload))
            if first is None:
                first = time.monotonic()
            print(json.dumps({"topic": subs[sub_id]["topic"], "log_time": log_time, "msg": msg}), file=out)
        print(json.dumps({"done": True, "statuses": statuses}), file=out)


def legacy(url):
    try:
        with connect(url, subprotocols=["foxglove.websocket.v1"]) as ws:
            print(json.dumps({"accepted": True, "status": 101, "subprotocol": ws.subprotocol}))
    except InvalidStatus as e:
        print(json.dumps({"accepted": False, "status": e.response.status_code}))


def publish(url):
    with connect(url, subprotocols=SUBPROTOCOLS, max_size=None) as ws:
        info, channels, statuses = handshake(ws, [])
        command = next((c for c in channels.values() if c["topic"].endswith("/command")), None)
        ws.send(json.dumps({"op": "advertise", "channels": [{
            "id": 7, "topic": command["topic"] if command else "/fin/0/command", "encoding": "cdr",
            "schemaName": "finstack/msg/CommandSample",
        }]}))
        # a client message on that channel: opcode 0x01, u32 channel id, payload (CDR_LE header)
        ws.send(bytes([0x01]) + struct.pack("<I", 7) + bytes([0, 1, 0, 0]) + bytes(64))
        ws.send(json.dumps({"op": "getParameters", "parameterNames": [], "id": "p"}))
        ws.send(json.dumps({"op": "setParameters", "parameters": [{"name": "controller.k", "value": 1}]}))
        # a service call request: opcode 0x02, u32 service id, u32 call id, u32 encoding length
        ws.send(bytes([0x02]) + struct.pack("<III", 1, 1, 4) + b"json" + b"{}")
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            try:
                raw = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                break
            if isinstance(raw, str):
                m = json.loads(raw)
                if m["op"] == "status":
                    statuses.append(m)
        still_open = True
        try:
            ws.ping().wait(2)
        except Exception:
            still_open = False
        print(json.dumps({"serverInfo": info, "statuses": statuses, "open": still_open}))


if __name__ == "__main__":
    url, mode = sys.argv[1], sys.argv[2]
    if mode == "view":
        view(url, float(sys.argv[3]), sys.argv[4].split(","))
    elif mode == "legacy":
        legacy(url)
    else:
        publish(url)
