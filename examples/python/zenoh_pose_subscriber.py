#!/usr/bin/env python3
"""Receive the poses of a tspose instance over Zenoh (its `zenoh` bridge, e.g. launch/bridges.toml).

    pip install eclipse-zenoh==1.10.2
    python3 examples/python/zenoh_pose_subscriber.py bridges tcp/127.0.0.1:7447 [COUNT]

Key `tspose/<instance>/pose`; payload: the repr(C) tspose::Pose bytes (tspose_layout.py);
encoding `application/octet-stream;tspose::Pose`; attachment (24 bytes, little-endian): the
pose's time on the sender's wall clock (u64 ns), the sender's wall − monotonic offset (i64 ns),
the layout version (u32) and the payload size (u32). See ipc-types/README.md, "Zenoh".
"""
import json
import struct
import sys
import time

import zenoh
from tspose_layout import LAYOUT_VERSION, Pose, describe

ENCODING = "application/octet-stream;tspose::Pose"


def main() -> int:
    instance = sys.argv[1] if len(sys.argv) > 1 else "bridges"
    endpoint = sys.argv[2] if len(sys.argv) > 2 else "tcp/127.0.0.1:7447"
    count = int(sys.argv[3]) if len(sys.argv) > 3 else None
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    seen = 0
    with zenoh.open(conf) as session:
        subscriber = session.declare_subscriber(f"tspose/{instance}/pose")
        for sample in subscriber:
            if str(sample.encoding) != ENCODING:
                print(f"encoding {sample.encoding}, this reader knows {ENCODING}", file=sys.stderr)
                return 1
            if sample.attachment is None:
                print("sample without attachment", file=sys.stderr)
                return 1
            time_wall_ns, _offset_ns, layout, size = struct.unpack("<QqII", sample.attachment.to_bytes())
            payload = sample.payload.to_bytes()
            if layout != LAYOUT_VERSION or size != len(payload) or size != len(bytes(Pose())):
                print(f"pose layout {layout} of {size} bytes, this reader knows {LAYOUT_VERSION}", file=sys.stderr)
                return 1
            p = Pose.from_buffer_copy(payload)
            age_ms = (time.time_ns() - time_wall_ns) * 1e-6
            print(f"{p.sequence} {time_wall_ns} {describe(p)} age={age_ms:.1f}ms", flush=True)
            seen += 1
            if count is not None and seen >= count:
                break
    return 0


if __name__ == "__main__":
    sys.exit(main())
