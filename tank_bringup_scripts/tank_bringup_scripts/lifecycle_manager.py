"""The run script's lifecycle manager: it brings the stack's managed nodes (started with
``autostart:=false``) to active through their ``~/change_state`` services, as
``ros2 lifecycle set NODE configure`` then ``activate`` do: every node configured first, in
the order given (the plant, the estimator, the controller), then every node activated in the
same order; a transition that fails ends the run, naming the node, the transition and the
state it is left in.

rmw_fastrtps may drop the reply of a service whose response writer has not matched the client
yet (ros2/rmw_fastrtps#704): a reply that has not come within REPLY_WAIT s is looked for in the
node's state (GetState): reached, the transition is done; still where it was, it is asked again.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.node import Node

#: Wall seconds a transition's reply is waited for before the node's state is asked.
REPLY_WAIT = 3.0
#: (transition id, its label, the state it leads to), in the order they are made.
BRING_UP = ((Transition.TRANSITION_CONFIGURE, "configure", State.PRIMARY_STATE_INACTIVE),
            (Transition.TRANSITION_ACTIVATE, "activate", State.PRIMARY_STATE_ACTIVE))


class TransitionFailed(RuntimeError):
    """Node ``node`` refused or failed a transition."""

    def __init__(self, node: str, text: str) -> None:
        super().__init__(text)
        self.node = node


class LifecycleManager:
    """The clients of the lifecycle services of ``names`` (relative to ``node``'s namespace);
    ``spin(seconds)`` runs ``node``'s executor, ``check()`` raises if the run is to end."""

    def __init__(self, node: Node, names: Sequence[str], spin: Callable[[float], None],
                 check: Callable[[], None]) -> None:
        self.names, self.spin, self.check = list(names), spin, check
        self.change = {n: node.create_client(ChangeState, f"{n}/change_state") for n in self.names}
        self.get = {n: node.create_client(GetState, f"{n}/get_state") for n in self.names}

    def bring_up(self, deadline: float) -> None:
        """Configure every node, then activate every node (see the module docstring)."""
        for transition, label, goal in BRING_UP:
            for name in self.names:
                self._transition(name, transition, label, goal, deadline)

    def _wait(self, done: Callable[[], bool], until: float, deadline: float, what: str) -> bool:
        while not done():
            self.check()
            now = time.monotonic()
            if now > deadline:
                raise TimeoutError(f"timed out waiting for {what}")
            if now > until:
                return False
            self.spin(0.02)
        return True

    def _state(self, name: str, deadline: float) -> tuple[int, str]:
        client = self.get[name]
        while True:
            future = client.call_async(GetState.Request())
            if self._wait(future.done, time.monotonic() + REPLY_WAIT, deadline, f"the state of node '{name}'"):
                state = future.result().current_state
                return state.id, state.label

    def _transition(self, name: str, transition: int, label: str, goal: int, deadline: float) -> None:
        client = self.change[name]
        for ready in (client.service_is_ready, self.get[name].service_is_ready):
            self._wait(ready, deadline, deadline, f"the lifecycle services of node '{name}'")
        start, _ = self._state(name, deadline)

        def request():
            return client.call_async(ChangeState.Request(transition=Transition(id=transition, label=label)))

        futures = [request()]
        while True:
            replied = self._wait(lambda: any(f.done() for f in futures), time.monotonic() + REPLY_WAIT, deadline,
                                 f"node '{name}' to {label}")
            if replied and any(f.done() and f.result().success for f in futures):
                return
            state, state_label = self._state(name, deadline)
            if state == goal:  # a lost reply (or a repeated request refused once the first had done it)
                return
            if replied and all(f.done() for f in futures):
                raise TransitionFailed(name, f"node '{name}': lifecycle transition '{label}' failed "
                                             f"(now {state_label})")
            if state == start:  # not taken yet: asked again
                futures.append(request())
            elif state < State.TRANSITION_STATE_CONFIGURING:  # neither where it was nor in the transition
                raise TransitionFailed(name, f"node '{name}': lifecycle transition '{label}' left it {state_label}")
