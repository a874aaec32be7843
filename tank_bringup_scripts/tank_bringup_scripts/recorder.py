"""ROS 2 node ``recorder``: writes a tank's topics to a rosbag2 bag (version 9, MCAP storage).

Subscribes to every topic of the stack (``STACK_TOPICS`` of the namespace, plus
/diagnostics and /clock) with the QoS their publishers offer and takes the serialized
(CDR) messages as they are, each with its DDS message info (the two-argument callback of
rclpy: ``source_timestamp``, the publisher's wall clock at publish).

Stamps by sample: each message is logged at the sim time of the sample it belongs to
(:class:`tank_bringup_scripts.bag_io.SampleClock`: the value of the latest /clock
published before it; exactly t_k in lockstep, where the plant publishes /clock = t_{k+1}
only after the sample's command, provided each node publishes the message that the loop
waits for last), on wall time (``use_sim_time`` false) at its publish time; its MCAP
publish time is the source timestamp. On sim time a message waits in
memory until a /clock published after it has arrived (the plant repeats /clock every 50 ms
while it waits), at most ``CLOCK_WAIT`` wall seconds, so a /clock that the executor happens
to take after the messages of its sample still stamps them.

Writing with public APIs only: rosbags' Writer can neither flush a chunk nor store a
publish time through its public API, so the bag is written with Foxglove's ``mcap`` writer
(:class:`tank_bringup_scripts.bag_io.BagWriter`: the schemas, channel metadata and
``metadata.yaml`` that rosbag2 writes), which ``ros2 bag info`` / ``ros2 bag play`` and
rosbags read. Every ``flush_period`` wall seconds the chunk in progress is closed and
written, so a recorder killed with SIGKILL leaves a file whose messages up to the last
flush are recovered by ``tank_bringup_scripts.bag_io.recover``. Prints ``recorder ready``
once every topic named in ``wait_for`` has a matched publisher.
"""
from __future__ import annotations

import sys
import time

from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import LivelinessPolicy, QoSProfile
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock as ClockMsg

from rclpy.expand_topic_name import expand_topic_name

from tank_bringup_scripts.bag_io import BagWriter, SampleClock
from tank_plant.ros.names import STACK_TOPICS, Topics, message_class
from tank_plant.ros.parameters import declare_parameters
from tank_plant.table import Setting
from tank_plant.ros.runner import run_node
SPECS = [
    Setting("bag", "output bag directory (must not exist)", read_only=True),
    Setting("topics", "relative topic names to record; empty: all of the stack", read_only=True),
    Setting("wait_for", "topics that must have a publisher before 'recorder ready' is printed", read_only=True),
    Setting("flush_period", "wall seconds between flushes of complete chunks to disk", minimum=0.01, read_only=True),
]
#: Longest wall time [s] a message waits for the /clock published after it.
CLOCK_WAIT = 1.0
TIMER_PERIOD = 0.02
#: RMW_DURATION_INFINITE as rosbag2 (Jazzy) writes it: what a publisher offers for an unset duration.
_INFINITE = {"sec": 9223372036, "nsec": 854775807}


def _bag_duration(duration: Duration) -> dict[str, int]:
    ns = duration.nanoseconds
    return dict(_INFINITE) if ns == 0 else {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def bag_qos(qos: QoSProfile) -> dict:
    """The rosbag2 (version 9) description of the QoS a publisher offers (for ``ros2 bag play``);
    unset durations and the system-default liveliness as Fast DDS offers them (infinite, automatic)."""
    liveliness = LivelinessPolicy.AUTOMATIC if qos.liveliness == LivelinessPolicy.SYSTEM_DEFAULT else qos.liveliness
    return {
        "history": qos.history.name.lower(), "depth": qos.depth, "reliability": qos.reliability.name.lower(),
        "durability": qos.durability.name.lower(), "deadline": _bag_duration(qos.deadline),
        "lifespan": _bag_duration(qos.lifespan), "liveliness": liveliness.name.lower(),
        "liveliness_lease_duration": _bag_duration(qos.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": qos.avoid_ros_namespace_conventions,
    }


class Recorder(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("recorder", namespace=kwargs.pop("namespace", "tank"), **kwargs)
        values = declare_parameters(self, SPECS, {"bag": "", "topics": [""], "wait_for": [""], "flush_period": 0.5})
        if not values["bag"]:
            raise ValueError("parameter 'bag' (output directory) is required")
        wanted = {t for t in values["topics"] if t}
        self.stamps = SampleClock(sim_time=self.get_parameter("use_sim_time").value)
        self.writer = BagWriter(values["bag"])
        self.counts: dict[str, int] = {}
        #: (source timestamp [ns], wall time of receipt [s], channel, CDR data), waiting for a later /clock
        self.pending: list[tuple[int, float, int, bytes]] = []
        self.subscriptions_by_topic = {}
        namespace = self.get_namespace()
        for topic, type_name, qos in STACK_TOPICS:
            if wanted and topic not in wanted:
                continue
            name = expand_topic_name(topic, self.get_name(), namespace)
            channel = self.writer.add_topic(name, type_name, [bag_qos(qos)])
            reader_qos = QoSProfile(depth=1000, reliability=qos.reliability, durability=qos.durability)
            self.subscriptions_by_topic[topic] = self.create_subscription(
                message_class(type_name), name, self._receiver(channel, name, topic == Topics.CLOCK), reader_qos,
                raw=True)
            self.counts[name] = 0
        self.wait_for = [t for t in values["wait_for"] if t]
        self.ready = False
        self.last_flush = time.monotonic()
        self.flush_period = values["flush_period"]
        self.create_timer(TIMER_PERIOD, self._on_timer, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _receiver(self, channel: int, name: str, is_clock: bool):
        def receive(data: bytes, info: dict) -> None:
            source = info["source_timestamp"]
            if is_clock:
                clock = deserialize_message(data, ClockMsg).clock
                self.stamps.add_clock(source, clock.sec * 1_000_000_000 + clock.nanosec)
            self.counts[name] += 1
            if self.stamps.sim_time:
                self.pending.append((source, time.monotonic(), channel, data))
            else:
                self.writer.write(channel, source, source, data)
        return receive

    def _write_pending(self, everything: bool = False) -> None:
        """Write, in the order of their publication, the messages whose stamp is final."""
        if not self.pending:
            return
        late = time.monotonic() - CLOCK_WAIT
        ready, waiting = [], []
        for entry in self.pending:
            (ready if everything or entry[1] < late or self.stamps.resolved(entry[0]) else waiting).append(entry)
        self.pending = waiting
        for source, _, channel, data in sorted(ready, key=lambda entry: entry[0]):
            self.writer.write(channel, self.stamps.log_time(source), source, data)

    def _on_timer(self) -> None:
        if not self.ready and all(self.subscriptions_by_topic[t].get_publisher_count() > 0 for t in self.wait_for):
            self.ready = True
            print("recorder ready", flush=True)
        self._write_pending()
        now = time.monotonic()
        if now - self.last_flush >= self.flush_period:
            self.last_flush = now
            self.writer.flush()

    def destroy_node(self) -> None:
        self._write_pending(everything=True)
        self.writer.close()
        total = sum(self.counts.values())
        print(f"recorder: wrote {total} messages: "
              + ", ".join(f"{k}={v}" for k, v in sorted(self.counts.items())), file=sys.stderr, flush=True)
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run_node(Recorder, args, drain=lambda recorder: sum(recorder.counts.values()))


if __name__ == "__main__":
    raise SystemExit(main())
