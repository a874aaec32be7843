"""A managed node's lifecycle services, called from the test's :class:`Probe` the way
``ros2 lifecycle set`` and ``ros2 lifecycle get`` call them: :class:`Lifecycle`."""
from __future__ import annotations

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState

from support.probe import Probe


class Lifecycle:
    """The lifecycle services of node ``node`` (e.g. /tank/controller)."""

    def __init__(self, probe: Probe, node: str) -> None:
        self.probe, self.node = probe, node

    def state(self) -> int:
        """The current state's id (lifecycle_msgs/msg/State), as ``ros2 lifecycle get`` asks for it."""
        return self.probe.call(GetState, f"{self.node}/get_state", GetState.Request()).current_state.id

    def label(self) -> str:
        return self.probe.call(GetState, f"{self.node}/get_state", GetState.Request()).current_state.label

    def change(self, transition: int, label: str = "") -> bool:
        """ChangeState with the transition ``transition`` (any id, valid here or not, as a client
        that does not check first sends it); its ``success``."""
        request = ChangeState.Request(transition=Transition(id=transition, label=label))
        return self.probe.call(ChangeState, f"{self.node}/change_state", request, timeout=30.0).success

    def available(self) -> dict[str, int]:
        """The transitions of the current state, label -> id (GetAvailableTransitions)."""
        reply = self.probe.call(GetAvailableTransitions, f"{self.node}/get_available_transitions",
                                GetAvailableTransitions.Request())
        return {d.transition.label: d.transition.id for d in reply.available_transitions}

    def set(self, label: str) -> bool:
        """As ``ros2 lifecycle set NODE LABEL``: the transition looked up among the available
        ones and requested by id and label; False (nothing requested) if it is not available."""
        ids = self.available()
        if label not in ids:
            return False
        return self.change(ids[label], label)
