"""The tspose message layouts for Python (ctypes), as ipc-types/README.md documents them.

Shared by the iceoryx2 example (pose_subscriber.py) and the Zenoh one (zenoh_pose_subscriber.py).
"""
import ctypes
import math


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
QUALITY_MASK = 0xFFFC  # tilt_degraded … clock_unsettled, see ipc-types/README.md


def describe(p: Pose) -> str:
    """One line per pose: position (m), angles (deg), σ of roll and yaw (deg), ok or flagged."""
    ok = p.flags & VALID and not p.flags & QUALITY_MASK
    sigma = lambda i: math.degrees(math.sqrt(max(p.covariance[i * 7], 0.0)))
    return (
        f"x={p.position_m[0]:.4f} y={p.position_m[1]:.4f} z={p.position_m[2]:.4f} m "
        f"roll={math.degrees(p.roll_rad):.4f} pitch={math.degrees(p.pitch_rad):.4f} "
        f"yaw={math.degrees(p.yaw_rad):.4f} deg σ_roll={sigma(3):.4f} σ_yaw={sigma(5):.5f} "
        f"{'ok' if ok else 'flagged'}"
    )
