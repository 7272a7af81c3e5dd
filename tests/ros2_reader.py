#!/usr/bin/env python3
"""A real DDS peer for the ros2 service: a cyclonedds DataReader of the ROS 2 type
geometry_msgs/msg/PoseWithCovarianceStamped on DDS topic rt/<topic>, reliable, keep last 10.

    pip install cyclonedds==11.0.1
    python3 tests/ros2_reader.py /tspose/bridges/pose COUNT [DOMAIN]

Prints one JSON line per sample: stamp (ns), frame_id, position, orientation (x, y, z, w),
covariance (36).
"""
import json
import sys
from dataclasses import dataclass

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as t
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
class Time_(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: t.int32
    nanosec: t.uint32


@dataclass
class Header_(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time_
    frame_id: str


@dataclass
class Point_(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: t.float64
    y: t.float64
    z: t.float64


@dataclass
class Quaternion_(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: t.float64
    y: t.float64
    z: t.float64
    w: t.float64


@dataclass
class Pose_(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point_
    orientation: Quaternion_


@dataclass
class PoseWithCovariance_(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose_
    covariance: t.array[t.float64, 36]


@dataclass
class PoseWithCovarianceStamped_(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"):
    header: Header_
    pose: PoseWithCovariance_


def main() -> int:
    ros_topic = sys.argv[1]
    count = int(sys.argv[2])
    domain = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    dp = DomainParticipant(domain)
    topic = Topic(dp, "rt" + ros_topic, PoseWithCovarianceStamped_)
    qos = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(10))
    reader = DataReader(dp, topic, qos=qos)
    seen = 0
    for m in reader.take_iter(timeout=duration(seconds=20)):
        p, q = m.pose.pose.position, m.pose.pose.orientation
        line = {
            "stamp_ns": m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec,
            "frame_id": m.header.frame_id,
            "position": [p.x, p.y, p.z],
            "orientation": [q.x, q.y, q.z, q.w],
            "covariance": list(m.pose.covariance),
        }
        print(json.dumps(line), flush=True)
        seen += 1
        if seen >= count:
            return 0
    print(f"only {seen} of {count} samples", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
