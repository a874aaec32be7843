"""Core: whose inlet_flow commands the plant applies (tank_plant.command_source, no rclpy).
The graph is a list the test edits; each reading of it is counted."""
import pytest

from tank_plant.command_source import ANY, CONTROLLER, REFRESH_INTERVAL, UNATTRIBUTED_WAIT, UNKNOWN_NODE_NAME, \
    CommandSources, Publisher, check_command_sources

CONTROLLER_GID = bytes(range(16))
INTRUDER_GID = bytes(range(1, 17))
NEIGHBOUR_GID = bytes(range(2, 18))


class Graph:
    """The publishers of the command topic as a test's ROS graph would report them."""

    def __init__(self, *publishers: Publisher) -> None:
        self.publishers = list(publishers)
        self.readings = 0

    def __call__(self) -> list[Publisher]:
        self.readings += 1
        return list(self.publishers)


def controller(gid=CONTROLLER_GID, namespace="/tank3"):
    return Publisher(gid, "controller", namespace)


def accepted(sources, gid, now, matched=1):
    """A command from ``gid``: True if applied at once."""
    return sources.offer(("command", now), gid, now, matched) == [("command", now)]


def test_the_controller_of_the_namespace_is_accepted_and_nothing_else():
    graph = Graph(controller(), Publisher(INTRUDER_GID, "intruder", "/tank3"),
                  controller(NEIGHBOUR_GID, namespace="/tank4"))
    sources = CommandSources(CONTROLLER, "/tank3", graph)
    assert accepted(sources, CONTROLLER_GID, 0.0, 3)
    assert not accepted(sources, INTRUDER_GID, 0.01, 3)
    assert sources.last_refused == "/tank3/intruder"
    assert not accepted(sources, NEIGHBOUR_GID, 0.02, 3)  # /tank4's controller does not command /tank3's plant
    assert sources.last_refused == "/tank4/controller"
    assert sources.refused == 2 and not sources.pending
    assert sources.controller == "/tank3/controller"


def test_a_flood_from_a_known_foreign_publisher_reads_the_graph_once():
    graph = Graph(controller(), Publisher(INTRUDER_GID, "intruder", "/tank3"))
    sources = CommandSources(CONTROLLER, "tank3", graph)
    for i in range(10_000):
        assert not accepted(sources, INTRUDER_GID, i * 1e-4, 2)
    assert sources.refused == 10_000 and graph.readings == 1
    assert accepted(sources, CONTROLLER_GID, 1.0, 2) and graph.readings == 1


def test_unknown_publishers_read_the_graph_at_most_once_per_interval_and_are_refused_after_the_wait():
    graph = Graph()
    sources = CommandSources(CONTROLLER, "/tank", graph)
    gids = [bytes([i]) * 16 for i in range(100)]  # a new publisher each time: each unknown
    for i, gid in enumerate(gids):
        assert not accepted(sources, gid, i * REFRESH_INTERVAL / 10)
    assert graph.readings == 10 and sources.pending and sources.refused == 0
    assert sources.settle(9.9 * REFRESH_INTERVAL, 1) == [] and sources.refused == 0  # within the wait
    assert sources.settle(UNATTRIBUTED_WAIT + 9.9 * REFRESH_INTERVAL, 1) == []
    assert sources.refused == 100 and not sources.pending
    assert sources.last_refused == f"publisher {gids[-1].hex()} (its node not in the graph)"


def test_a_command_whose_node_the_graph_learns_late_is_applied_then():
    """The controller's first commands came before the graph had its node: they wait; once
    the graph shows it, the newest of them is applied, the older ones superseded."""
    graph = Graph(Publisher(CONTROLLER_GID, UNKNOWN_NODE_NAME, "_NODE_NAMESPACE_UNKNOWN_"))
    sources = CommandSources(CONTROLLER, "/tank", graph)
    assert sources.offer("first", CONTROLLER_GID, 0.0, 1) == []
    assert sources.offer("second", CONTROLLER_GID, 0.01, 1) == [] and sources.pending
    assert sources.settle(REFRESH_INTERVAL / 2, 1) == [] and graph.readings == 1  # throttled
    graph.publishers = [controller(namespace="/tank")]
    assert sources.settle(REFRESH_INTERVAL, 1) == ["second"]
    assert not sources.pending and sources.refused == 0 and graph.readings == 2
    assert sources.offer("third", CONTROLLER_GID, REFRESH_INTERVAL + 0.01, 1) == ["third"]


def test_a_waiting_command_from_a_foreign_node_is_refused_with_its_followers():
    graph = Graph()
    sources = CommandSources(CONTROLLER, "/tank", graph)
    for i in range(5):
        assert sources.offer(i, INTRUDER_GID, i * 0.01, 1) == []
    graph.publishers = [Publisher(INTRUDER_GID, "intruder", "/tank")]
    assert sources.settle(REFRESH_INTERVAL, 1) == []
    assert sources.refused == 5 and sources.last_refused == "/tank/intruder" and not sources.pending


def test_a_newer_command_supersedes_a_waiting_one():
    graph = Graph()
    sources = CommandSources(CONTROLLER, "/tank", graph)
    assert sources.offer("old", CONTROLLER_GID, 0.0, 1) == []
    graph.publishers = [controller(namespace="/tank")]
    assert sources.offer("new", CONTROLLER_GID, REFRESH_INTERVAL, 1) == ["new"]
    assert not sources.pending and sources.settle(2 * REFRESH_INTERVAL, 1) == []


def test_a_restarted_controller_is_accepted_at_its_first_command():
    graph = Graph(controller(namespace="/tank"))
    sources = CommandSources(CONTROLLER, "/tank", graph)
    assert accepted(sources, CONTROLLER_GID, 0.0)
    graph.publishers = [controller(NEIGHBOUR_GID, namespace="/tank")]  # a new GID, same node
    assert accepted(sources, NEIGHBOUR_GID, 5.0)
    assert not accepted(sources, CONTROLLER_GID, 5.5)  # the old one is gone from the graph: waits ...
    assert sources.settle(5.5 + UNATTRIBUTED_WAIT, 1) == [] and sources.refused == 1  # ... and is refused


def test_a_change_of_the_matched_publishers_reads_the_graph_again():
    graph = Graph(controller(namespace="/tank"))
    sources = CommandSources(CONTROLLER, "/tank", graph)
    assert accepted(sources, CONTROLLER_GID, 0.0) and graph.readings == 1
    assert accepted(sources, CONTROLLER_GID, 1.0) and graph.readings == 1
    assert accepted(sources, CONTROLLER_GID, 2.0, 2) and graph.readings == 2


def test_any_accepts_every_publisher_without_reading_the_graph():
    graph = Graph()
    sources = CommandSources(ANY, "/tank", graph)
    assert accepted(sources, INTRUDER_GID, 0.0) and sources.refused == 0 and graph.readings == 0
    assert not sources.controller_known()
    graph.publishers = [Publisher(INTRUDER_GID, "commander", "/")]
    sources.refresh(0.0, 1)
    assert sources.controller_known()  # any publisher will do


def test_controller_known_from_the_last_reading():
    graph = Graph(Publisher(INTRUDER_GID, "intruder", "/tank"), controller(namespace="/tank2"))
    sources = CommandSources(CONTROLLER, "/tank", graph)
    sources.refresh(0.0, 2)
    assert not sources.controller_known()
    graph.publishers.append(controller(namespace="/tank"))
    assert not sources.controller_known()  # not read again yet
    sources.refresh(0.1, 3)
    assert sources.controller_known()


@pytest.mark.parametrize("value", ["Controller", "all", "", 1, None])
def test_bad_policy_rejected_with_the_choices(value):
    assert check_command_sources(value) == f"command_sources must be one of controller, any, got {value!r}"
    with pytest.raises(ValueError, match="command_sources must be one of controller, any"):
        CommandSources(value, "/tank", Graph())
    assert check_command_sources("any") is None and check_command_sources("controller") is None
