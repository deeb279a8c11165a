"""A Foxglove viewer stand-in for bench/loop_telemetry.py: connects to `cdpr-rt foxglove` on ws://127.0.0.1:PORT
(subprotocol foxglove.websocket.v1), subscribes to every advertised channel, reads every frame until SIGINT or
SIGTERM, then prints ``{"frames": N, "by_topic": {...}}`` as one JSON line.

    python bench/foxglove_viewer.py PORT

Prints ``subscribed`` on a line of its own once the server has handled the subscription (its status answer to an
op it does not support comes after it).
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

from websockets.sync.client import connect


def main(argv=None) -> int:
    port = int((argv or sys.argv[1:])[0])
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    url = f"ws://127.0.0.1:{port}"
    end = time.monotonic() + 60
    while True:
        try:
            ws = connect(url, subprotocols=["foxglove.websocket.v1"], open_timeout=10, max_size=None)
            break
        except OSError:
            if time.monotonic() > end:
                raise
            time.sleep(0.1)
    topics, by_topic, frames = {}, {}, 0
    with ws:
        json.loads(ws.recv(timeout=60))  # serverInfo
        ready = time.monotonic() + 30
        while len(topics) < 5 and time.monotonic() < ready:  # state, stats, events, scene, tf
            try:
                msg = json.loads(ws.recv(timeout=1))
            except TimeoutError:
                continue
            if msg["op"] == "advertise":
                topics.update({ch["id"]: ch["topic"] for ch in msg["channels"]})
        ids = list(topics)
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": i} for i in ids]}))
        ws.send(json.dumps({"op": "barrier"}))
        while True:
            msg = ws.recv(timeout=60)
            if isinstance(msg, str) and json.loads(msg)["op"] == "status":
                break
        print("subscribed", flush=True)
        while not stop.is_set():
            try:
                msg = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(msg, bytes) and msg[0] == 1:
                frames += 1
                t = topics.get(int.from_bytes(msg[1:5], "little"), "?")
                by_topic[t] = by_topic.get(t, 0) + 1
    print(json.dumps({"frames": frames, "by_topic": by_topic}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
