"""Zenoh session configuration: explicit endpoints only, no multicast scouting, no gossip.

Zenoh's defaults listen on every interface (``tcp/[::]:0``) and scout by UDP multicast; on a rig PC we want the
opposite: the controller listens on loopback only, and a remote monitor is an explicit config change.
"""

from __future__ import annotations

import json
import re

import zenoh

from cdpr_rt.errors import ConfigError

DEFAULT_PORT = 7447
DEFAULT_LISTEN = f"tcp/127.0.0.1:{DEFAULT_PORT}"
MODES = ("peer", "client", "router")

_ENDPOINT_RE = re.compile(r"^(tcp|tls|quic|udp|unixsock-stream)/(\S+)$")


def _key(name: str) -> str:
    """The key path of a session setting: a command-line option as given, else its ``[telemetry]`` key."""
    return name if name.startswith("-") else f"telemetry.{name}"


def check_endpoints(name, value):
    """``value`` (one endpoint or a list, None for none) as a list of valid endpoints; a :class:`ConfigError`
    naming ``name`` (a ``[telemetry]`` key or a command-line option) otherwise."""
    if value is None:
        return None
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple)):
        raise ConfigError(
            f"{name} must be a list of endpoints like 'tcp/127.0.0.1:7447', got {value!r}", key=_key(name)
        )
    out = []
    for ep in value:
        if not isinstance(ep, str) or not _ENDPOINT_RE.match(ep):
            raise ConfigError(f"{name}: bad endpoint {ep!r} (expected e.g. 'tcp/127.0.0.1:7447')", key=_key(name))
        if ep.startswith(("tcp/", "tls/", "quic/", "udp/")):
            hostport = ep.split("/", 1)[1].split("#", 1)[0]
            host, sep, port = hostport.rpartition(":")
            if not sep or not port.isdigit() or not (0 <= int(port) <= 65535) or not host:
                raise ConfigError(f"{name}: bad endpoint {ep!r}: needs host:port", key=_key(name))
        out.append(ep)
    return out


def config_dict(listen=None, connect=None, mode: str = "peer") -> dict:
    """The JSON5-able dict that :func:`make_config` applies (useful for status replies and docs).

    ``listen=None`` means ``[DEFAULT_LISTEN]`` when nothing is to be connected, else no listener at all (a
    monitor that only connects). ``connect=None`` means no outgoing connection.
    """
    if mode not in MODES:
        raise ConfigError(f"mode must be one of {MODES}, got {mode!r}", key="telemetry.mode")
    connect = check_endpoints("connect", connect) or []
    listen = check_endpoints("listen", listen)
    if listen is None:
        listen = [] if connect else [DEFAULT_LISTEN]
    if mode == "client" and listen:
        raise ConfigError("a client does not listen: pass listen=[] with mode='client'", key="telemetry.listen")
    if mode == "client" and not connect:
        raise ConfigError("mode='client' needs a connect endpoint", key="telemetry.connect")
    return {
        "mode": mode,
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


def make_config(listen=None, connect=None, mode: str = "peer"):
    """Build a ``zenoh.Config`` with multicast scouting and gossip off and explicit endpoints."""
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
    cfg = zenoh.Config.from_file(str(path))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    return cfg


def open_session(listen=None, connect=None, mode: str = "peer", config=None):
    """Open a Zenoh session. ``config`` (a ready ``zenoh.Config``) overrides the other arguments."""
    cfg = config if config is not None else make_config(listen, connect, mode)
    return zenoh.open(cfg)


def session_from(spec):
    """Open a session from a ``zenoh.Config``, a dict of :func:`make_config` kwargs, or None (defaults)."""
    if spec is None:
        return open_session()
    if isinstance(spec, zenoh.Config):
        return zenoh.open(spec)
    if isinstance(spec, dict):
        unknown = set(spec) - {"listen", "connect", "mode"}
        if unknown:
            raise ConfigError(f"unknown zenoh session keys: {sorted(unknown)}", key="telemetry")
        return open_session(**spec)
    raise ConfigError(
        f"session config must be a zenoh.Config, a dict or None, got {type(spec).__name__}", key="telemetry"
    )
