"""Bags read as Foxglove reads them: ``mcap`` + ``mcap-ros2-support``, not rosbags."""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

#: Published once per sample: plant (3), estimator (3), controller (2).
PER_SAMPLE = ("level", "true_level", "applied_inlet_flow", "state_estimate", "level_estimate",
              "disturbance_estimate", "inlet_flow", "predicted_level")
#: Of PER_SAMPLE, the plant's: published with its sample's /clock.
PLANT_PER_SAMPLE = PER_SAMPLE[:3]


def read_mcap(bag: Path) -> dict[str, list[tuple[int, int, object]]]:
    """topic -> [(log time, publish time, decoded message)] in log-time order; /diagnostics split
    into ``diagnostics:<status name>`` for each status it carries."""
    out: dict[str, list] = defaultdict(list)
    (path,) = bag.glob("*.mcap")
    with path.open("rb") as f:
        for _, channel, message, ros in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if channel.topic == "/diagnostics":
                for status in ros.status:
                    values = {kv.key: kv.value for kv in status.values}
                    out[f"diagnostics:{status.name}"].append((message.log_time, message.publish_time, values))
            else:
                out[channel.topic].append((message.log_time, message.publish_time, ros))
    return out
