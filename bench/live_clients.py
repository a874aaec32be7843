"""The live bench's WebSocket clients, a process of their own (``python -m bench.live_clients
URL N``): N clients of the Foxglove server, each subscribed to every channel and reading
everything, until SIGINT or SIGTERM; then the messages each got as one JSON line on stdout
(and at each SIGUSR1).
A process of their own, so that the bench can give them a scheduling policy (they stand for
the operators' machines, which are not the loop's) and take their CPU apart from the rest."""
from __future__ import annotations

import json
import signal
import sys
import threading
import time

#: How long the clients try to connect while the server starts [s].
CONNECT_TIMEOUT = 60.0


class Clients:
    """``n`` WebSocket clients, each subscribed to every channel and reading everything."""

    def __init__(self, url: str, n: int) -> None:
        from websockets.sync.client import connect

        self.counts = [0] * n
        self.sockets = []
        deadline = time.monotonic() + CONNECT_TIMEOUT
        for _ in range(n):
            while True:
                try:
                    self.sockets.append(connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None))
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.1)
        self.threads = [threading.Thread(target=self._read, args=(i,), daemon=True) for i in range(n)]
        for t in self.threads:
            t.start()

    def _read(self, i: int) -> None:
        ws = self.sockets[i]
        try:
            for frame in ws:
                if isinstance(frame, str):
                    message = json.loads(frame)
                    if message["op"] == "advertise":
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": c["id"], "channelId": c["id"]} for c in message["channels"]]}))
                else:
                    self.counts[i] += 1
        except Exception:  # noqa: BLE001 - the socket closed
            pass

    def close(self) -> None:
        for ws in self.sockets:
            ws.close()


def main(argv: list[str]) -> int:
    url, n = argv[0], int(argv[1])
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    clients = Clients(url, n)
    signal.signal(signal.SIGUSR1, lambda *_: print(json.dumps({"counts": clients.counts}), flush=True))
    print(json.dumps({"connected": n}), flush=True)
    while not stop.wait(1.0):
        pass
    clients.close()
    print(json.dumps({"counts": clients.counts}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
