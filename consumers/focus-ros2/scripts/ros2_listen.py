"""A ROS 2 subscriber on Eclipse Cyclone DDS (PyPI `cyclonedds`), for the ROS 2 bridge's
end-to-end test (tests/e2e/tests/ros2.rs) and latency benchmark (benches/latency.rs): an
implementation of DDS independent of the bridge's RustDDS.

The ROS 2 message types are declared here as IDL structs with the names ROS 2 gives them on
DDS (`sensor_msgs::msg::dds_::Image_` on topic `rt/<name>`). Every message received is written
as one JSON line to OUT/events.jsonl, stamped with `CLOCK_MONOTONIC` at arrival (the data-
available callback, before the sample is decoded); the first --save-images depth images are
also written raw (float32, little-endian) to OUT/image-<n>.f32. Runs until SIGTERM or
--seconds. With --only-scan it subscribes to the scan alone. Run it with CYCLONEDDS_URI naming
the interface to use.
"""

import argparse
import json
import math
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from cyclonedds.core import Listener, Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint8, uint32
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: uint32
    y_offset: uint32
    height: uint32
    width: uint32
    do_rectify: bool


@dataclass
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header
    height: uint32
    width: uint32
    distortion_model: str
    d: sequence[float64]
    k: array[float64, 9]
    r: array[float64, 9]
    p: array[float64, 12]
    binning_x: uint32
    binning_y: uint32
    roi: RegionOfInterest


@dataclass
class LaserScan(IdlStruct, typename="sensor_msgs::msg::dds_::LaserScan_"):
    header: Header
    angle_min: float32
    angle_max: float32
    angle_increment: float32
    time_increment: float32
    scan_time: float32
    range_min: float32
    range_max: float32
    ranges: sequence[float32]
    intensities: sequence[float32]


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: sequence[TransformStamped]


def finite(v: float):
    """JSON has no infinity: +inf is written as the string "inf", NaN as null."""
    if math.isnan(v):
        return None
    return v if math.isfinite(v) else ("inf" if v > 0 else "-inf")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--domain", type=int, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--depth-topic", required=True)
    ap.add_argument("--info-topic", required=True)
    ap.add_argument("--scan-topic", required=True)
    ap.add_argument("--confidence-topic", required=True)
    ap.add_argument("--slice-topic", default="")
    ap.add_argument("--slice-info-topic", default="")
    ap.add_argument("--save-images", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--only-scan", action="store_true")
    ap.add_argument("--reliability", choices=["reliable", "best-effort"], default="reliable")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    events = open(out / "events.jsonl", "w", buffering=1)
    lock = threading.Lock()
    saved = [0]

    def emit(kind: str, recv_ns: int, header: Header, **fields) -> None:
        stamp_ns = header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
        line = {"topic": kind, "recv_ns": recv_ns, "stamp_ns": stamp_ns,
                "frame_id": header.frame_id, **fields}
        with lock:
            events.write(json.dumps(line) + "\n")

    def on_image(reader):
        t = time.monotonic_ns()
        for s in reader.take(4):
            f = {"width": s.width, "height": s.height, "encoding": s.encoding,
                 "step": s.step, "is_bigendian": s.is_bigendian, "bytes": len(s.data)}
            if saved[0] < a.save_images:
                path = out / f"image-{saved[0]}.f32"
                path.write_bytes(bytes(s.data))
                f["file"] = str(path)
                saved[0] += 1
            emit("image", t, s.header, **f)

    def on_slice(reader):
        t = time.monotonic_ns()
        for s in reader.take(4):
            emit("slice", t, s.header, width=s.width, height=s.height, encoding=s.encoding,
                 step=s.step, bytes=len(s.data), mean=sum(s.data[::97]) / len(s.data[::97]))

    def on_slice_info(reader):
        t = time.monotonic_ns()
        for s in reader.take(4):
            emit("slice_info", t, s.header, width=s.width, height=s.height, k=list(s.k))

    def on_confidence(reader):
        t = time.monotonic_ns()
        for s in reader.take(4):
            emit("confidence", t, s.header, width=s.width, height=s.height,
                 encoding=s.encoding, bytes=len(s.data))

    def on_info(reader):
        t = time.monotonic_ns()
        for s in reader.take(4):
            emit("info", t, s.header, width=s.width, height=s.height, k=list(s.k),
                 d=list(s.d), p=list(s.p), distortion_model=s.distortion_model)

    def on_scan(reader):
        t = time.monotonic_ns()
        for s in reader.take(4):
            emit("scan", t, s.header, angle_min=s.angle_min, angle_max=s.angle_max,
                 angle_increment=s.angle_increment, range_min=finite(s.range_min),
                 range_max=finite(s.range_max), scan_time=s.scan_time,
                 ranges=[finite(r) for r in s.ranges],
                 intensities=[finite(v) for v in s.intensities])

    def on_tf(reader):
        t = time.monotonic_ns()
        for s in reader.take(4):
            for tr in s.transforms:
                q, p = tr.transform.rotation, tr.transform.translation
                emit("tf", t, tr.header, child=tr.child_frame_id,
                     translation=[p.x, p.y, p.z], rotation=[q.x, q.y, q.z, q.w])

    dp = DomainParticipant(a.domain)
    # Nav2's subscribers: reliable, volatile, the newest message only (or best-effort ones).
    reliability = (Policy.Reliability.BestEffort if a.reliability == "best-effort"
                   else Policy.Reliability.Reliable(0))
    qos = Qos(reliability, Policy.Durability.Volatile, Policy.History.KeepLast(1))
    tf_qos = Qos(Policy.Reliability.Reliable(0), Policy.Durability.TransientLocal,
                 Policy.History.KeepLast(1))
    readers = []
    wanted = [
        (a.depth_topic, Image, on_image, qos),
        (a.confidence_topic, Image, on_confidence, qos),
        (a.info_topic, CameraInfo, on_info, qos),
        (a.scan_topic, LaserScan, on_scan, qos),
        ("tf_static", TFMessage, on_tf, tf_qos),
    ]
    if a.slice_topic:
        wanted.append((a.slice_topic, Image, on_slice, qos))
    if a.slice_info_topic:
        wanted.append((a.slice_info_topic, CameraInfo, on_slice_info, qos))
    if a.only_scan:
        wanted = [w for w in wanted if w[1] is LaserScan]
    for name, kind, cb, q in wanted:
        topic = Topic(dp, "rt/" + name.lstrip("/"), kind)
        readers.append(DataReader(dp, topic, qos=q, listener=Listener(on_data_available=cb)))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    (out / "ready").write_text("subscribed\n")
    stop.wait(a.seconds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
