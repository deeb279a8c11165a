"""Checks of a loaded rig that `cdpr-rt run`, `service` and `check` make before any process starts or any bus,
socket or Zenoh session is opened: the CAN tables as the drivers read them (with python-can's own configuration
resolved for each bus, so a bus no source gives an interface is refused here), the bus budget, the trajectory, the
telemetry settings, and whether the ports the rig listens on are free.

Every problem is a :class:`cdpr_rt.config.ConfigError` with a message naming the file and the key (or, for a
port in use, the resource and the key or option that changes it), so the command line prints one line and
exits 2. (The over-budget message also lists the cost of every frame on the offending bus.)
"""

from __future__ import annotations

import errno
import ipaddress
import math
import socket
from dataclasses import dataclass, field

from cdpr_rt.config import ConfigError
from cdpr_rt.control.trajectory import TrajectoryError, TrajectoryReport, check_trajectory, make_trajectory
from cdpr_rt.telemetry.publisher import settings_from_rig
from cdpr_rt.telemetry.zenoh_session import config_dict
from drivers.backends import make_drives
from drivers.budget import check_budget, compute_budget
from drivers.bus import bus_kwargs, python_can_config
from drivers.loadcell import LoadCells


@dataclass
class Preflight:
    budgets: dict = field(default_factory=dict)  # bus name -> drivers.budget.BusBudget ({} without [can])
    trajectory: TrajectoryReport | None = None
    telemetry_listen: list = field(default_factory=list)


def check_can(rig) -> dict:
    """The [can] tables as the drivers read them (bus kwargs, drives, load cells and their DBC) and the bus
    budget; returns the budgets. Raises ConfigError."""
    raw, src = rig.raw, rig.source
    if not isinstance(raw.get("can"), dict):
        raise ConfigError(f"{src}: [can]: missing required table (buses, drives, load cells)", key="can", source=src)
    try:
        for name, cfg in raw["can"].get("buses", {}).items():
            bus_kwargs(name, cfg)
            python_can_config(name, cfg)  # can.rc, the environment, the config files: an interface named
        budgets = compute_budget(raw)
        make_drives(raw)
        LoadCells(raw)
    except ConfigError as exc:
        raise ConfigError(f"{src}: {exc}", key=exc.key, source=src) from None
    try:
        check_budget(raw, budgets)
    except ConfigError as exc:
        raise ConfigError(f"{src}: CAN bus budget exceeded:\n{exc}", key="can.buses", source=src) from None
    return budgets


def check_rig_trajectory(rig) -> TrajectoryReport:
    """The rig's own trajectory checked as Runtime.configure checks it (every 20 ms over its duration)."""
    try:
        traj = make_trajectory(rig)
    except TrajectoryError as exc:
        raise ConfigError(f"{rig.source}: [trajectory] file: {exc}", key="trajectory.file", source=rig.source) from None
    dur = traj.duration if math.isfinite(traj.duration) else rig.simulation["duration"]
    return check_trajectory(rig, traj, duration=dur, dt=0.02)


def telemetry_listen(rig, telemetry_port: int | None = None) -> list[str]:
    """The endpoints the telemetry session will listen on (``--telemetry-port`` replaces [telemetry] listen)."""
    src = rig.source
    try:
        st = settings_from_rig(rig.raw)
    except ValueError as exc:
        raise ConfigError(f"{src}: {exc}", key="telemetry", source=src) from None
    sess = dict(st["session"])
    if telemetry_port is not None:
        sess["listen"] = [f"tcp/127.0.0.1:{telemetry_port}"]
    try:
        d = config_dict(sess.get("listen"), sess.get("connect"), sess.get("mode", "peer"))
    except ConfigError as exc:
        raise ConfigError(f"{src}: [telemetry] {exc}", key="telemetry", source=src) from None
    return d["listen"]["endpoints"]


def _host(h: str):
    h = h.strip("[]")
    if h == "localhost":
        return "127.0.0.1", socket.AF_INET
    try:
        ip = ipaddress.ip_address(h)
    except ValueError:
        return None, None  # a host name: not probed (Zenoh resolves it)
    return str(ip), socket.AF_INET6 if ip.version == 6 else socket.AF_INET


def port_in_use(kind: int, host: str, port: int) -> bool:
    """True if ``port`` on ``host`` cannot be bound now because another socket has it (TCP as a listener binds:
    with SO_REUSEADDR, so a connection in TIME_WAIT does not count; UDP without, as the vision receiver)."""
    addr, family = _host(host)
    if addr is None or port == 0:
        return False
    s = socket.socket(family, kind)
    try:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((addr, port))
    except OSError as exc:
        return exc.errno == errno.EADDRINUSE
    finally:
        s.close()
    return False


def listen_remedy(source, telemetry_port: int | None = None, port_option: bool = True) -> str:
    """What changes the telemetry listen endpoint: the option, or the key (and the option where there is one)."""
    if telemetry_port is not None:
        return "choose another --telemetry-port"
    return f"change [telemetry] listen in {source}" + (" or pass --telemetry-port PORT" if port_option else "")


def listen_in_use(endpoints, remedy: str) -> str:
    eps = ", ".join(endpoints) if isinstance(endpoints, (list, tuple)) else str(endpoints)
    return f"telemetry: {eps} is in use (another cdpr-rt run, service or Zenoh router listens there): {remedy}"


def telemetry_start_message(exc, endpoints, remedy: str) -> str:
    """One line for a telemetry start-up failure (the child's Zenoh error): a listen port taken after the check
    names the endpoint and ``remedy``; anything else is the error's first line."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if "Address already in use" in text or "os error 98" in text:
        return listen_in_use(endpoints or "tcp/127.0.0.1:7447", remedy)
    return text


def check_telemetry_ports(rig, endpoints, telemetry_port: int | None = None, port_option: bool = True) -> None:
    for ep in endpoints:
        if not ep.startswith("tcp/"):
            continue
        host, _, port = ep.split("/", 1)[1].split("#", 1)[0].rpartition(":")
        if port.isdigit() and port_in_use(socket.SOCK_STREAM, host, int(port)):
            raise ConfigError(
                listen_in_use(ep, listen_remedy(rig.source, telemetry_port, port_option)),
                key="telemetry.listen",
                source=rig.source,
            )


def check_vision_port(rig, override: int | None = None) -> None:
    vis = rig.raw.get("vision") or {}
    port = override if override is not None else vis.get("port", 0)
    if (
        vis.get("transport", "udp") == "udp"
        and isinstance(port, int)
        and port > 0
        and port_in_use(socket.SOCK_DGRAM, "127.0.0.1", port)
    ):
        raise ConfigError(
            f"vision: UDP port {port} on 127.0.0.1 is in use (another cdpr-rt run?): change "
            f"[vision] port in {rig.source} (0 picks a free port)",
            key="vision.port",
            source=rig.source,
        )


def preflight(
    rig,
    *,
    telemetry: bool = False,
    telemetry_port: int | None = None,
    ports: bool = True,
    vision_port: int | None = None,
    port_option: bool = True,
) -> Preflight:
    """Everything `cdpr-rt run` / `service` check before starting anything: [can] and the budget, the
    trajectory, [telemetry] (when ``telemetry``), and with ``ports`` that the telemetry and vision ports are
    free (``port_option``: the command has --telemetry-port). Raises ConfigError (for a port in use, ``key`` is
    the key that changes it)."""
    out = Preflight()
    out.budgets = check_can(rig)
    out.trajectory = check_rig_trajectory(rig)
    if not out.trajectory.ok:
        raise ConfigError(f"{rig.source}: {out.trajectory}", key="trajectory", source=rig.source)
    if telemetry:
        out.telemetry_listen = telemetry_listen(rig, telemetry_port)
    if ports:
        check_ports(rig, out, telemetry_port, vision_port, port_option)
    return out


def check_ports(
    rig, pre: Preflight, telemetry_port: int | None = None, vision_port: int | None = None, port_option: bool = True
) -> None:
    """The telemetry listen endpoints of ``pre`` and the rig's vision UDP port are free (else ConfigError)."""
    check_telemetry_ports(rig, pre.telemetry_listen, telemetry_port, port_option)
    check_vision_port(rig, vision_port)
