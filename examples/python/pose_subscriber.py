#!/usr/bin/env python3
"""Subscribe to the poses of a running tspose pipeline from Python.

    pip install iceoryx2==0.10.0
    python3 examples/python/pose_subscriber.py demo [COUNT]

The ctypes layout mirrors ipc-types/README.md (tspose::Pose, 584 bytes, align 8, layout_version 2).
"""
import ctypes
import math
import sys

import iceoryx2 as iox2


class StageTrail(ctypes.Structure):
    _fields_ = [("stamps_ns", ctypes.c_uint64 * 8)]

    @staticmethod
    def type_name() -> str:
        return "tspose::StageTrail"


class Pose(ctypes.Structure):
    _fields_ = [
        ("sequence", ctypes.c_uint64),
        ("time_ns", ctypes.c_uint64),
        ("frame_sequence", ctypes.c_uint64),
        ("position_m", ctypes.c_double * 3),
        ("roll_rad", ctypes.c_double),
        ("pitch_rad", ctypes.c_double),
        ("yaw_rad", ctypes.c_double),
        ("quaternion_wxyz", ctypes.c_double * 4),
        ("sigma", ctypes.c_double * 6),
        ("input_age_ns", ctypes.c_int64 * 3),
        ("input_sequence", ctypes.c_uint64 * 3),
        ("beam_elevation_mismatch_rad", ctypes.c_double),
        ("flags", ctypes.c_uint32),
        ("policy", ctypes.c_uint32),
        ("model_status", ctypes.c_uint32),
        ("_pad", ctypes.c_uint32),
        ("trail", StageTrail),
        ("covariance", ctypes.c_double * 36),
        ("layout_version", ctypes.c_uint32),
        ("_pad2", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "tspose::Pose"


assert ctypes.sizeof(Pose) == 584, ctypes.sizeof(Pose)
LAYOUT_VERSION = 2
VALID = 1
QUALITY_MASK = 0x7FFC  # tilt_degraded … estimator_reset, see ipc-types/README.md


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
            ok = p.flags & VALID and not p.flags & QUALITY_MASK
            print(
                f"{p.time_ns} x={p.position_m[0]:.4f} y={p.position_m[1]:.4f} z={p.position_m[2]:.4f} m "
                f"roll={math.degrees(p.roll_rad):.4f} pitch={math.degrees(p.pitch_rad):.4f} "
                f"yaw={math.degrees(p.yaw_rad):.4f} deg σ_roll={math.degrees(math.sqrt(max(p.covariance[21], 0.0))):.4f} "
                f"{'ok' if ok else 'flagged'}",
                flush=True,
            )
            sample.delete()
            seen += 1
            if count is not None and seen >= count:
                break
    return 0


if __name__ == "__main__":
    sys.exit(main())
