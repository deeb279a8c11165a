"""The hub's control commands (ping, stats, faults: drop, delay, error frames, bus-off, hold; extra commands a
node registers in Hub.commands), as HubControl sends them."""

from __future__ import annotations

import os
import random

from sim_bus.wire import CAN_ERR_PROT, CAN_ERR_PROT_STUFF, PROTOCOL_VERSION

from .channel import Channel


def _chan(hub, req: dict) -> Channel:
    name = req.get("channel")
    ch = hub.channels.get(name)
    if ch is None:
        raise KeyError(f"no channel {name!r}")
    return ch


def command(hub, req: dict, now: float) -> dict:
    """The reply to control request ``req`` (a JSON object with ``cmd``) at monotonic ``now``; raises on a bad
    request (the hub replies with the error)."""
    cmd = req.get("cmd")
    if cmd == "ping":
        return {
            "ok": True,
            "version": PROTOCOL_VERSION,
            "mode": hub.mode,
            "stuffing": hub.stuffing,
            "channels": sorted(hub.channels),
            "pid": os.getpid(),
        }
    if cmd == "stats":
        name = req.get("channel")
        chans = [_chan(hub, req)] if name is not None else list(hub.channels.values())
        return {
            "ok": True,
            "malformed": hub.malformed,
            "clients": len(hub.clients),
            "mode": hub.mode,
            "channels": {ch.name: ch.stats(now) for ch in chans},
        }
    if cmd == "reset_stats":
        name = req.get("channel")
        chans = [_chan(hub, req)] if name is not None else list(hub.channels.values())
        for ch in chans:
            ch.reset_stats(now)
        if name is None and req.get("malformed", True):
            hub.malformed = 0
        return {"ok": True}
    if cmd == "add_bus":
        hub.add_channel(
            str(req["name"]), int(req["bitrate"]), int(req["data_bitrate"]) if req.get("data_bitrate") else None
        )
        return {"ok": True}
    if cmd == "shutdown":
        hub._stopping = True
        return {"ok": True}
    extra = hub.commands.get(cmd)
    if extra is not None:
        return extra(req, now)
    ch = _chan(hub, req)
    hub._touched.add(ch)
    if cmd == "channel_state":
        return {"ok": True, "state": "bus_off" if ch.bus_off else "active"}
    if cmd == "drop":
        aid = req.get("arbitration_id")
        count, p = req.get("count"), req.get("probability")
        if count is None and p is None:
            raise ValueError("drop needs count or probability")
        if count is not None:
            ch.drop_next = int(count)
            ch.drop_next_id = None if aid is None else int(aid)
        if p is not None:
            if not 0.0 <= float(p) <= 1.0:
                raise ValueError("probability must be in [0, 1]")
            ch.drop_p = float(p)
            ch.drop_p_id = None if aid is None else int(aid)
            ch.rng = random.Random(req.get("seed", 0))
        return {"ok": True}
    if cmd == "delay":
        ms = float(req["ms"])
        if ms < 0:
            raise ValueError("delay must be >= 0 ms")
        ch.delay_s = ms / 1000.0
        count = req.get("count")
        ch.delay_left = None if count is None else int(count)
        aid = req.get("arbitration_id")
        ch.delay_id = None if aid is None else int(aid)
        return {"ok": True}
    if cmd == "error":
        count = int(req.get("count", 1))
        eclass = int(req.get("error_class", CAN_ERR_PROT))
        data = bytes(req.get("data", [0, 0, CAN_ERR_PROT_STUFF, 0, 0, 0, 0, 0]))
        if not 0 <= eclass <= 0x1FFFFFFF or len(data) > 8:
            raise ValueError("error_class must fit 29 bits and data at most 8 bytes")
        if ch.bus_off:
            raise ValueError(f"channel {ch.name!r} is bus-off")
        for _ in range(count):
            ch.err_q.append((now, eclass, data, None))
        return {"ok": True}
    if cmd == "bus_off":
        rec = req.get("recover_after_ms")
        ch.go_bus_off(now, None if rec is None else float(rec) / 1000.0)
        return {"ok": True}
    if cmd == "recover":
        ch.recover(now)
        return {"ok": True}
    if cmd == "hold":
        ch.held = True
        return {"ok": True}
    if cmd == "release":
        if ch.held:
            ch.held = False
            # the bus was blocked until now: everything queued meanwhile contends at this instant
            ch.busy_until = max(ch.busy_until, now)
        return {"ok": True}
    if cmd == "clear_faults":
        ch.clear_faults()
        return {"ok": True}
    raise ValueError(f"unknown command {cmd!r}")
