"""The Foxglove layout of the package (``config/foxglove/tank.json``) against the tank's
parameters: the flow plot shows q_min and q_max as reference lines (a Plot path whose value is a
number is drawn as a horizontal line at it) inside its axis, the level plot's axis is the
tank's height, and every series path names a bridged topic."""
import json
from pathlib import Path

from tank_bringup_scripts.live import bridged_topics
from tank_plant.model import load_tank_parameters

LAYOUT = Path(__file__).resolve().parents[1] / "tank_bringup_scripts" / "config" / "foxglove" / "tank.json"


def _panels() -> dict:
    return json.loads(LAYOUT.read_text())["configById"]


def _is_number(value: str) -> bool:
    try:
        float(value)
    except ValueError:
        return False
    return True


def _reference_lines(panel: dict) -> dict[str, float]:
    """label -> value of the panel's constant series (what Foxglove draws as reference lines)."""
    return {p["label"]: float(p["value"]) for p in panel["paths"] if _is_number(p["value"])}


def test_flow_plot_has_q_min_and_q_max_reference_lines_of_the_tank():
    tank = load_tank_parameters()
    flow = _panels()["Plot!flow"]
    lines = _reference_lines(flow)
    assert lines == {"q_min": tank.q_min, "q_max": tank.q_max}, lines
    assert all(p["enabled"] for p in flow["paths"])
    span = tank.q_max - tank.q_min
    # both lines inside the axis (not on its edge, where the frame hides them), the axis about the limits
    assert tank.q_min - 0.1 * span <= flow["minYValue"] < tank.q_min
    assert tank.q_max < flow["maxYValue"] <= tank.q_max + 0.1 * span


def test_level_axes_are_the_tank_height_and_every_series_is_a_bridged_topic():
    tank = load_tank_parameters()
    panels = _panels()
    for name in ("Plot!level", "Plot!prediction"):
        assert (panels[name]["minYValue"], panels[name]["maxYValue"]) == (0, tank.h_max)
    topics = {topic for topic, _, _ in bridged_topics(["/tank"])}
    for panel in panels.values():
        for path in panel.get("paths", []):
            if not _is_number(path["value"]):
                assert path["value"].split(".")[0] in topics, path["value"]
