"""Zenoh session configuration: explicit endpoints only, no multicast scouting, no gossip.

Zenoh's defaults listen on every interface (``tcp/[::]:0``) and scout by UDP multicast; on a rig PC we want the
opposite: the controller listens on loopback only, and a remote monitor is an explicit config change.
"""
from __future__ import annotations

import json
import re

DEFAULT_PORT = 7447
DEFAULT_LISTEN = f"tcp/127.0.0.1:{DEFAULT_PORT}"
MODES = ("peer", "client", "router")

_ENDPOINT_RE = re.compile(r"^(tcp|tls|quic|udp|unixsock-stream)/(\S+)$")


class ZenohConfigError(ValueError):
    pass


def _endpoints(name, value):
    if value is None:
        return None
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple)):
        raise ZenohConfigError(f"{name} must be a list of endpoints like 'tcp/127.0.0.1:7447', got {value!r}")
    out = []
    for ep in value:
        if not isinstance(ep, str) or not _ENDPOINT_RE.match(ep):
            raise ZenohConfigError(f"{name}: bad endpoint {ep!r} (expected e.g. 'tcp/127.0.0.1:7447')")
        if ep.startswith(("tcp/", "tls/", "quic/", "udp/")):
            hostport = ep.split("/", 1)[1].split("#", 1)[0]
            host, sep, port = hostport.rpartition(":")
            if not sep or not port.isdigit() or not (0 <= int(port) <= 65535) or not host:
                raise ZenohConfigError(f"{name}: bad endpoint {ep!r}: needs host:port")
        out.append(ep)
    return out


def config_dict(listen=None, connect=None, mode: str = "peer") -> dict:
    """The JSON5-able dict that :func:`make_config` applies (useful for status replies and docs).

    ``listen=None`` means ``[DEFAULT_LISTEN]`` when nothing is to be connected, else no listener at all (a
    monitor that only connects). ``connect=None`` means no outgoing connection.
    """
    if mode not in MODES:
        raise ZenohConfigError(f"mode must be one of {MODES}, got {mode!r}")
    connect = _endpoints("connect", connect) or []
    listen = _endpoints("listen", listen)
    if listen is None:
        listen = [] if connect else [DEFAULT_LISTEN]
    if mode == "client" and listen:
        raise ZenohConfigError("a client does not listen: pass listen=[] with mode='client'")
    if mode == "client" and not connect:
        raise ZenohConfigError("mode='client' needs a connect endpoint")
    return {
        "mode": mode,
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


def make_config(listen=None, connect=None, mode: str = "peer"):
    """Build a ``zenoh.Config`` with multicast scouting and gossip off and explicit endpoints."""
    import zenoh

    d = config_dict(listen, connect, mode)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(d["mode"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps(d["listen"]["endpoints"]))
    cfg.insert_json5("connect/endpoints", json.dumps(d["connect"]["endpoints"]))
    return cfg


def load_config_file(path):
    """Load a json5 Zenoh config file (e.g. config/zenoh/rig.json5) and force scouting off.

    The file may open endpoints to other hosts (that is the point of a file); multicast scouting and gossip stay
    off regardless, so a rig never announces itself on a LAN by accident.
    """
    import zenoh

    cfg = zenoh.Config.from_file(str(path))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    return cfg


def open_session(listen=None, connect=None, mode: str = "peer", config=None):
    """Open a Zenoh session. ``config`` (a ready ``zenoh.Config``) overrides the other arguments."""
    import zenoh

    cfg = config if config is not None else make_config(listen, connect, mode)
    return zenoh.open(cfg)


def session_from(spec):
    """Open a session from a ``zenoh.Config``, a dict of :func:`make_config` kwargs, or None (defaults)."""
    import zenoh

    if spec is None:
        return open_session()
    if isinstance(spec, zenoh.Config):
        return zenoh.open(spec)
    if isinstance(spec, dict):
        unknown = set(spec) - {"listen", "connect", "mode"}
        if unknown:
            raise ZenohConfigError(f"unknown zenoh session keys: {sorted(unknown)}")
        return open_session(**spec)
    raise ZenohConfigError(f"session config must be a zenoh.Config, a dict or None, got {type(spec).__name__}")
