"""Which ROS discovery range and Fast DDS profile the stack's processes get, by mode.

Localhost only (the default of run and fleet): the range SYSTEM_DEFAULT, so that rmw_fastrtps
adds no transport of its own, and the profile fastdds_discovery.xml, whose only transports are
UDP on 127.0.0.1 and shared memory: no socket of the stack listens on another interface. ROS's
LOCALHOST range alone does not isolate the stack: rmw_fastrtps then listens on every interface,
and a participant on another host that names this host as its static peer matched the plant and
closed the valve (issue 18). Network discovery: the range SUBNET and fastdds_network.xml (Fast
DDS's own transports, every interface). Both profiles share the discovery and writer settings.
"""
from __future__ import annotations

from tank_plant.params import package_config

RANGE_VARIABLE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
PROFILE_VARIABLE = "FASTRTPS_DEFAULT_PROFILES_FILE"
#: The profiles (config/ of tank_bringup_scripts) and ranges: localhost only, network.
LOCALHOST_PROFILE, NETWORK_PROFILE = "fastdds_discovery.xml", "fastdds_network.xml"
LOCALHOST_RANGE, NETWORK_RANGE = "SYSTEM_DEFAULT", "SUBNET"


def discovery_environment(network: bool) -> dict[str, str]:
    """The range and profile variables of a process: on the network if ``network``, else on this host only."""
    profile = NETWORK_PROFILE if network else LOCALHOST_PROFILE
    return {RANGE_VARIABLE: NETWORK_RANGE if network else LOCALHOST_RANGE,
            PROFILE_VARIABLE: str(package_config("tank_bringup_scripts", profile))}
