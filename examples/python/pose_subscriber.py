#!/usr/bin/env python3
"""Subscribe to the poses of a running tspose pipeline from Python.

    pip install iceoryx2==0.10.0
    python3 examples/python/pose_subscriber.py demo [COUNT]

The ctypes layout (tspose_layout.py) mirrors ipc-types/README.md (tspose::Pose, 584 bytes,
align 8, layout_version 2).
"""
import sys

import iceoryx2 as iox2
from tspose_layout import LAYOUT_VERSION, Pose, describe


def main() -> int:
    instance = sys.argv[1] if len(sys.argv) > 1 else "demo"
    count = int(sys.argv[2]) if len(sys.argv) > 2 else None
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    name = iox2.ServiceName.new(f"tspose/{instance}/pose")
    subscriber = node.service_builder(name).publish_subscribe(Pose).open().subscriber_builder().create()
    listener = node.service_builder(name).event().open().listener_builder().create()
    waitset = iox2.WaitSetBuilder.new().create(iox2.ServiceType.Ipc)
    guard = waitset.attach_notification(listener)
    seen = 0
    while count is None or seen < count:
        ids, result = waitset.wait_and_process_with_timeout(iox2.Duration.from_secs(1))
        if result in (iox2.WaitSetRunResult.Interrupt, iox2.WaitSetRunResult.TerminationRequest):
            break
        if not any(i.has_event_from(guard) for i in ids):
            continue
        listener.try_wait()
        while (sample := subscriber.receive()) is not None:
            p = sample.payload().contents
            if p.layout_version != LAYOUT_VERSION:
                print(f"pose layout {p.layout_version}, this reader knows {LAYOUT_VERSION}", file=sys.stderr)
                return 1
            print(f"{p.time_ns} {describe(p)}", flush=True)
            sample.delete()
            seen += 1
            if count is not None and seen >= count:
                break
    return 0


if __name__ == "__main__":
    sys.exit(main())
