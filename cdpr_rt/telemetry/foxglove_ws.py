"""The live view: ``cdpr-rt foxglove`` serves a rig's Zenoh telemetry over the Foxglove WebSocket protocol v1.

The channels are the recorder's (recorder.py: state, stats, events, and the scene and tf with the rig's
geometry), the same JSON messages with the same JSON schemas and log times; only the sink differs:
:class:`FoxgloveServer` has the MCAP writer's ``register_schema`` / ``register_channel`` / ``add_message``, so a
:class:`~cdpr_rt.telemetry.recorder.ChannelWriter` writes into it.

Protocol subset (subprotocol ``foxglove.websocket.v1``): on connect the server sends ``serverInfo`` (no
capabilities, ``supportedEncodings: ["json"]``) and ``advertise`` of every channel (``encoding: "json"``,
``schemaName``, ``schema`` the JSON schema text, ``schemaEncoding: "jsonschema"``); a channel registered later
is advertised then, and one that replaces a topic's channel (a new state schema) unadvertises the old one. The
client's ``subscribe`` / ``unsubscribe`` are honoured; anything else gets a ``status`` error and is counted.
Each message to a subscription is a binary Message Data frame: opcode 0x01, uint32 LE subscription id, uint64
LE log time (ns), the JSON payload.

The loop never waits for a viewer: the Zenoh callback only queues the payload (receiver.py); the command's
thread decodes and hands each message to every subscribed client's bounded queue (oldest dropped and counted
when it is full) and returns; a background thread's asyncio loop sends the queues out, as fast as each client
reads.
"""

from __future__ import annotations

import asyncio
import collections
import ipaddress
import json
import struct
import sys
import threading
import time

from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed

from .attach import install_stop, open_receiver, restore, user_error
from .recorder import ChannelWriter, scene_for

SUBPROTOCOL = "foxglove.websocket.v1"
MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")  # opcode, subscription id, log time (ns)
STATUS_INFO, STATUS_WARNING, STATUS_ERROR = 0, 1, 2


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class _Client:
    """One viewer: its subscriptions (channel id -> subscription id), its bounded queue of data frames and the
    control messages (advertise, status; never dropped)."""

    def __init__(self, ws, queue_size: int):
        self.ws = ws
        self.subs: dict[int, int] = {}
        self.frames: collections.deque = collections.deque()
        self.queue_size = queue_size
        self.control: collections.deque = collections.deque()
        self.wake = asyncio.Event()
        self.sent = 0
        self.dropped = 0


class FoxgloveServer:
    """A Foxglove WebSocket (v1) server on ``host:port`` in a background thread, fed through the MCAP writer's
    interface from one other thread.

    ``queue_size`` bounds each client's queue of data frames; when it is full the oldest frame is dropped and
    counted (:meth:`stats`). ``port`` 0 picks a free port (:attr:`port` after :meth:`start`).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, name: str = "cdpr-rt", queue_size: int = 2048):
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.host, self.port, self.name, self.queue_size = host, port, name, queue_size
        self._lock = threading.Lock()
        self._schemas: dict[int, tuple[str, str, str]] = {}  # id -> (name, encoding, text)
        self._channels: dict[int, dict] = {}  # id -> the advertised channel
        self._clients: list[_Client] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.counters = collections.Counter()

    # ---- lifecycle -----------------------------------------------------------------------------------------
    def start(self, timeout: float = 10.0) -> None:
        """Bind and serve; raises OSError when the address cannot be bound."""
        self._thread = threading.Thread(target=self._run, name="foxglove-ws", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise OSError(f"the WebSocket server did not start within {timeout} s")
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # noqa: BLE001 - reported by start()
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(
            self._handle, self.host, self.port, subprotocols=[SUBPROTOCOL], compression=None, max_size=1 << 20
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:  # loop already closed
                pass
            self._thread.join(5.0)

    def stats(self) -> dict:
        with self._lock:
            clients = [{"subscriptions": len(c.subs), "sent": c.sent, "dropped": c.dropped} for c in self._clients]
            return {"clients": clients, **self.counters}

    # ---- the writer's interface (called from the feeding thread) -------------------------------------------
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        with self._lock:
            sid = len(self._schemas) + 1
            self._schemas[sid] = (name, encoding, data.decode())
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata=None) -> int:
        name, encoding, text = self._schemas[schema_id]
        with self._lock:
            cid = max(self._channels, default=0) + 1
            old = [i for i, ch in self._channels.items() if ch["topic"] == topic]
            for i in old:
                del self._channels[i]
            ch = {
                "id": cid,
                "topic": topic,
                "encoding": message_encoding,
                "schemaName": name,
                "schema": text,
                "schemaEncoding": encoding,
            }
            self._channels[cid] = ch
            for c in self._clients:
                if old:
                    for i in old:
                        c.subs.pop(i, None)
                    c.control.append(json.dumps({"op": "unadvertise", "channelIds": old}))
                c.control.append(json.dumps({"op": "advertise", "channels": [ch]}))
                self._wake(c)
        return cid

    def add_message(self, channel_id: int, log_time: int, publish_time: int, data: bytes, sequence: int = 0):
        """Queue ``data`` for every client subscribed to the channel; never blocks on a client."""
        with self._lock:
            for c in self._clients:
                sub = c.subs.get(channel_id)
                if sub is None:
                    continue
                if len(c.frames) >= c.queue_size:
                    c.frames.popleft()
                    c.dropped += 1
                c.frames.append(_HEADER.pack(MESSAGE_DATA, sub, log_time) + data)
                self._wake(c)
            self.counters["messages"] += 1

    def add_metadata(self, name: str, data: dict) -> None:
        """Metadata has no place in the protocol subset served here (no ``parameters`` capability)."""

    def _wake(self, c: _Client) -> None:
        if not c.wake.is_set():
            try:
                self._loop.call_soon_threadsafe(c.wake.set)
            except RuntimeError:  # the loop is closing
                pass

    # ---- one connection (asyncio thread) -------------------------------------------------------------------
    async def _handle(self, ws) -> None:
        if ws.subprotocol != SUBPROTOCOL:
            self.counters["refused_subprotocol"] += 1
            await ws.close(1002, f"subprotocol {SUBPROTOCOL} required")
            return
        c = _Client(ws, self.queue_size)
        with self._lock:
            info = {
                "op": "serverInfo",
                "name": self.name,
                "capabilities": [],
                "supportedEncodings": ["json"],
                "metadata": {},
                "sessionId": str(time.time_ns()),
            }
            c.control.append(json.dumps(info))
            c.control.append(json.dumps({"op": "advertise", "channels": list(self._channels.values())}))
            self._clients.append(c)
        self.counters["connections"] += 1
        c.wake.set()  # serverInfo and advertise go out first
        sender = asyncio.create_task(self._send_loop(c))
        try:
            async for msg in ws:
                self._on_message(c, msg)
                c.wake.set()
        except ConnectionClosed:
            pass
        finally:
            with self._lock:
                self._clients.remove(c)
                self.counters["sent"] += c.sent
                self.counters["dropped"] += c.dropped
            sender.cancel()

    async def _send_loop(self, c: _Client) -> None:
        try:
            while True:
                await c.wake.wait()
                c.wake.clear()
                while c.control or c.frames:
                    with self._lock:
                        msg = c.control.popleft() if c.control else c.frames.popleft()
                    await c.ws.send(msg)
                    if isinstance(msg, bytes):
                        c.sent += 1
        except ConnectionClosed:
            pass

    def _status(self, c: _Client, level: int, message: str) -> None:
        self.counters["client_errors"] += 1
        c.control.append(json.dumps({"op": "status", "level": level, "message": message}))

    def _on_message(self, c: _Client, msg) -> None:
        if isinstance(msg, bytes):
            return self._status(c, STATUS_ERROR, "binary client messages are not supported (no clientPublish)")
        try:
            d = json.loads(msg)
            op = d["op"]
        except (ValueError, TypeError, KeyError):
            return self._status(c, STATUS_ERROR, "not a JSON object with an op")
        if op == "subscribe":
            subs = d.get("subscriptions")
            if not isinstance(subs, list):
                return self._status(c, STATUS_ERROR, "subscribe: subscriptions must be a list")
            with self._lock:
                for s in subs:
                    sid = s.get("id") if isinstance(s, dict) else None
                    cid = s.get("channelId") if isinstance(s, dict) else None
                    if not _uint32(sid) or not _uint32(cid):
                        self._status(c, STATUS_ERROR, f"subscribe: bad subscription {s!r}")
                    elif cid not in self._channels:
                        self._status(c, STATUS_ERROR, f"subscribe: no channel {cid}")
                    elif sid in c.subs.values() or cid in c.subs:
                        self._status(c, STATUS_ERROR, f"subscribe: id {sid} or channel {cid} already subscribed")
                    else:
                        c.subs[cid] = sid
        elif op == "unsubscribe":
            ids = d.get("subscriptionIds")
            if not isinstance(ids, list):
                return self._status(c, STATUS_ERROR, "unsubscribe: subscriptionIds must be a list")
            with self._lock:
                for cid, sid in list(c.subs.items()):
                    if sid in ids:
                        del c.subs[cid]
        else:
            self._status(c, STATUS_WARNING, f"op {op!r} is not supported")


def _uint32(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 1 << 32


def foxglove_main(args) -> int:
    """``cdpr-rt foxglove``: serve the rig's telemetry to Foxglove on ``ws://HOST:PORT`` until a signal; prints
    a summary as one JSON line; the exit code."""
    if not is_loopback(args.host):
        print(
            f"cdpr-rt: warning: --host {args.host} is not a loopback address: the telemetry is served to the "
            "network without authentication",
            file=sys.stderr,
        )
    stop = threading.Event()
    old = install_stop(stop)
    server = FoxgloveServer(args.host, args.port, queue_size=args.queue)
    try:
        server.start()
    except OSError as exc:
        restore(old)
        return user_error(f"cannot serve on {args.host}:{args.port}: {exc}")
    print(f"cdpr-rt: serving {SUBPROTOCOL} on ws://{args.host}:{server.port}", file=sys.stderr, flush=True)
    rx = None
    try:
        rx = open_receiver(args, wait=args.wait)
        server.name = f"cdpr-rt {rx.rig}"
        scene, scene_from = scene_for(args, rx)
        out = ChannelWriter(server, rx.rig, scene)
        while not stop.is_set():
            if out._channels.get("state") is None and rx.decoder.schema is not None:
                out.set_schema(rx.decoder.schema)
            item = rx.poll(0.05)
            if item is not None:
                out.write_item(rx, item)
        summary = {
            "rig": rx.rig,
            "url": f"ws://{args.host}:{server.port}",
            "samples": out.count["state"],
            "scene": {"messages": out.count["scene"], "skipped": out.scene_skipped, "from": scene_from},
            "gaps": rx.decoder.gaps,
            "counters": dict(rx.counters),
            "server": server.stats(),
        }
    finally:
        if rx is not None:
            rx.close()
        server.stop()
        restore(old)
    print(json.dumps(summary), flush=True)
    return 0
