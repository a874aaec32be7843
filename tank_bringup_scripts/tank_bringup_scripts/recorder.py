"""ROS 2 node ``recorder``: writes a tank's topics to a rosbag2 bag (MCAP storage).

Subscribes to every topic of the stack (``STACK_TOPICS`` of the namespace, plus
/diagnostics and /clock) with the QoS their publishers offer, takes the
serialized (CDR) messages as they are and writes them with ``rosbags``, stamped
with the node clock at receipt (sim time with ``use_sim_time``), so
``ros2 bag info`` and ``ros2 bag play`` read the bag. Complete MCAP chunks are
flushed to disk every ``flush_period`` wall seconds, so a recorder killed with
SIGKILL leaves a file whose messages up to the last flush can be recovered
(``tank_bringup_scripts.bag_io.recover``). Prints ``recorder ready`` once every
topic named in ``wait_for`` has a matched publisher.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from MISSING import resolve
from tank_plant.ros.names import STACK_TOPICS, message_class
from tank_plant.ros.parameters import ParameterSpec, declare_parameters
from tank_plant.ros.runner import run_node
SPECS = [
    ParameterSpec("bag", "output bag directory (must not exist)", read_only=True),
    ParameterSpec("topics", "relative topic names to record; empty: all of the stack", read_only=True),
    ParameterSpec("wait_for", "topics that must have a publisher before 'recorder ready' is printed", read_only=True),
    ParameterSpec("flush_period", "wall seconds between flushes of complete chunks to disk", minimum=0.01, read_only=True),
]
_ZERO = QosTime(sec=0, nsec=0)
_INFINITE = QosTime(sec=2147483647, nsec=4294967295)


def bag_qos(qos: QoSProfile) -> Qos:
    """The rosbag2 description of the QoS a publisher offers (for ``ros2 bag play``)."""
    return Qos(
        history=QosHistory.KEEP_LAST, depth=qos.depth,
        reliability=QosReliability.RELIABLE if qos.reliability == ReliabilityPolicy.RELIABLE else QosReliability.BEST_EFFORT,
        durability=QosDurability.TRANSIENT_LOCAL if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL else QosDurability.VOLATILE,
        deadline=_INFINITE, lifespan=_INFINITE, liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_INFINITE, avoid_ros_namespace_conventions=False,
    )


class Recorder(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("recorder", namespace=kwargs.pop("namespace", "tank"), **kwargs)
        values = declare_parameters(self, SPECS, {"bag": "", "topics": [""], "wait_for": [""], "flush_period": 0.5})
        if not values["bag"]:
            raise ValueError("parameter 'bag' (output directory) is required")
        wanted = {t for t in values["topics"] if t}
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.writer = Writer(Path(values["bag"]), version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.counts: dict[str, int] = {}
        self.subscriptions_by_topic = {}
        namespace = self.get_namespace()
        for topic, type_name, qos in STACK_TOPICS:
            if wanted and topic not in wanted:
                continue
            name = resolve(namespace, topic)
            connection = self.writer.add_connection(name, type_name, typestore=self.typestore,
                                                    offered_qos_profiles=[bag_qos(qos)])
            reader_qos = QoSProfile(depth=1000, reliability=qos.reliability, durability=qos.durability)
            self.subscriptions_by_topic[topic] = self.create_subscription(
                message_class(type_name), name, self._writer_for(connection, name), reader_qos, raw=True)
            self.counts[name] = 0
        self.wait_for = [t for t in values["wait_for"] if t]
        self.ready = False
        self.last_flush = time.monotonic()
        self.flush_period = values["flush_period"]
        self.create_timer(0.02, self._on_timer, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _writer_for(self, connection, name: str):
        def write(data: bytes) -> None:
            self.writer.write(connection, self.get_clock().now().nanoseconds, data)
            self.counts[name] += 1
        return write

    def _on_timer(self) -> None:
        if not self.ready and all(self.subscriptions_by_topic[t].get_publisher_count() > 0 for t in self.wait_for):
            self.ready = True
            print("recorder ready", flush=True)
        now = time.monotonic()
        if now - self.last_flush >= self.flush_period:
            self.last_flush = now
            self.flush()

    def flush(self) -> None:
        """Write the pending chunk to disk (rosbags' MCAP writer keeps up to 1 MiB in memory)."""
        storage = self.writer.storage
        if storage is not None and storage.chunk.bio.tell():
            storage.close_chunk()
            storage.bio.flush()

    def destroy_node(self) -> None:
        self.writer.close()
        total = sum(self.counts.values())
        print(f"recorder: wrote {total} messages: "
              + ", ".join(f"{k}={v}" for k, v in sorted(self.counts.items())), file=sys.stderr, flush=True)
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run_node(Recorder, args, drain=lambda recorder: sum(recorder.counts.values()))


if __name__ == "__main__":
    raise SystemExit(main())
