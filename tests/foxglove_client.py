#!/usr/bin/env python3
"""A minimal Foxglove WebSocket client for the tests.

It offers subprotocol `foxglove.sdk.v1` (the name the `foxglove` crate 0.30 negotiates; same
messages as the older `foxglove.websocket.v1`, which it offers too, for older servers): the
advertisement carries each channel's schema inline.

Usage: foxglove_client.py PORT COUNT [TOPIC]

Connects to ws://127.0.0.1:PORT, waits for serverInfo and the advertisement of TOPIC
(default /tspose/pose, a protobuf foxglove.PoseInFrame), subscribes, decodes COUNT
message-data frames (opcode 1: subscription id u32 LE, log time u64 LE, payload) and prints
one line each: "x y z qx qy qz qw frame_id log_time_ns". Exits non-zero on failure.
Needs `pip install websockets`.
"""

import asyncio
import json
import struct
import sys

from websockets.asyncio.client import connect


def fields(buf):
    """The (field number, wire type, value) of a protobuf message, in order."""
    i = 0
    while i < len(buf):
        key, i = varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = varint(buf, i)
        elif wire == 1:
            value = struct.unpack_from("<d", buf, i)[0]
            i += 8
        elif wire == 2:
            n, i = varint(buf, i)
            value = buf[i : i + n]
            i += n
        elif wire == 5:
            value = buf[i : i + 4]
            i += 4
        else:
            raise ValueError(f"wire type {wire}")
        yield number, wire, value


def varint(buf, i):
    shift = result = 0
    while True:
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


def doubles(buf, names):
    out = dict.fromkeys(names, 0.0)  # proto3 leaves zeros out
    for number, wire, value in fields(buf):
        if wire == 1 and 1 <= number <= len(names):
            out[names[number - 1]] = value
    return out


def pose_in_frame(payload):
    msg = {"frame_id": "", "position": doubles(b"", "xyz"), "orientation": doubles(b"", "xyzw")}
    for number, _, value in fields(payload):
        if number == 2:
            msg["frame_id"] = value.decode()
        elif number == 3:
            for n, _, v in fields(value):
                if n == 1:
                    msg["position"] = doubles(v, "xyz")
                elif n == 2:
                    msg["orientation"] = doubles(v, "xyzw")
    return msg


async def main(port, count, topic):
    offered = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
    async with connect(f"ws://127.0.0.1:{port}", subprotocols=offered) as ws:
        assert ws.subprotocol in offered, ws.subprotocol
        info, channel = None, None
        while channel is None:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg["op"] == "serverInfo":
                info = msg
            elif msg["op"] == "advertise":
                for c in msg["channels"]:
                    if c["topic"] == topic:
                        channel = c
        assert info is not None, "no serverInfo before advertise"
        print(f"# {ws.subprotocol} server {info.get('name')} channel {channel['id']} {channel['schemaName']} "
              f"{channel['encoding']}", file=sys.stderr)
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        got = 0
        while got < count:
            frame = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(frame, str) or frame[0] != 1:
                continue
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            assert sub == 7, sub
            payload = frame[13:]
            if channel["encoding"] == "json":
                m = json.loads(payload)
                p, q, frame_id = m["pose"]["position"], m["pose"]["orientation"], m["frame_id"]
            else:
                m = pose_in_frame(payload)
                p, q, frame_id = m["position"], m["orientation"], m["frame_id"]
            print(p["x"], p["y"], p["z"], q["x"], q["y"], q["z"], q["w"], frame_id, log_time, flush=True)
            got += 1


if __name__ == "__main__":
    asyncio.run(main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] if len(sys.argv) > 3 else "/tspose/pose"))
