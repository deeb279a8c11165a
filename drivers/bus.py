"""Open the rig's CAN buses from its ``[can.buses.NAME]`` tables, and route received frames.

Every bus is opened through python-can's own configuration, ``can.Bus(**cfg)``, so the same code runs on
``socketcan`` (can0 on the rig, vcan0 in the VM), on sim_bus's hub and on python-can's in-process ``virtual``
interface used by the unit tests.  Keys that are ours (``budget_limit``) are stripped; ``fd`` and
``data_bitrate`` are passed only when ``fd = true`` (a classic bus refuses ``data_bitrate`` on some interfaces);
``context`` is python-can's config context (``config_context``: a section of the config file, a suffix of the
environment variables).  Every other key goes to python-can unchanged, and what the table leaves out
(``interface``, ``channel``, ``bitrate``, ...) python-can takes from its own configuration (can.rc, the
``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG`` environment, ``~/.canrc`` and the other
config files): :func:`python_can_config` resolves it at preflight, so a bus without an interface anywhere is
refused before any bus opens.

:class:`FrameRouter` is the loop's receive step (design section 2, step 2): it drains each bus with
``recv(0)`` until empty, offers every frame to the consumers in turn (drives, load cells), counts the frames no
one claimed, and watches error frames for bus-off (``BusABC.state`` is not reliable on socketcan). On a bus
whose interface reports its state (a python-can interface that overrides ``BusABC.state``: ixxat, etas, ...) and
that is neither socketcan nor sim_bus (both deliver error frames), the router also reads ``bus.state`` every
``state_every`` drains: ``BusState.ERROR`` is bus-off.
"""

from __future__ import annotations

import select
from collections.abc import Callable, Iterable, Mapping

import can

from cdpr_rt.errors import ConfigError
from drivers import socketcan_fast

#: keys of ``[can.buses.NAME]`` that are ours and never reach python-can
# CiA 301 SYNC COB-ID: the drives' PDO trigger and the load cells' sample trigger
SYNC_ID = 0x080

OWN_KEYS = ("budget_limit",)
#: keys passed only when ``fd = true``
FD_KEYS = ("data_bitrate",)

# SocketCAN error-frame classes (linux/can/error.h), carried in the arbitration id of an error frame
CAN_ERR_CRTL = 0x00000004
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_RESTARTED = 0x00000100
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20


def _check_table(name: str, cfg: Mapping) -> None:
    """The checks of a ``[can.buses.NAME]`` table that read nothing but the table."""
    where = f"[can.buses.{name}]"
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{where} must be a table, got {type(cfg).__name__}", key=f"can.buses.{name}")
    for key in ("interface", "context"):
        if key in cfg and (not isinstance(cfg[key], str) or not cfg[key]):
            raise ConfigError(
                f"{where}.{key} must be a non-empty string, got {cfg[key]!r}", key=f"can.buses.{name}.{key}"
            )
    if "bustype" in cfg:
        raise ConfigError(
            f"{where}.bustype is deprecated in python-can; use 'interface'", key=f"can.buses.{name}.bustype"
        )
    fd = cfg.get("fd", False)
    if not isinstance(fd, bool):
        raise ConfigError(f"{where}.fd must be true or false, got {fd!r}", key=f"can.buses.{name}.fd")
    for key in ("bitrate", "data_bitrate"):
        if key in cfg and (not isinstance(cfg[key], int) or isinstance(cfg[key], bool) or cfg[key] <= 0):
            raise ConfigError(
                f"{where}.{key} must be a positive integer (bit/s), got {cfg[key]!r}", key=f"can.buses.{name}.{key}"
            )
    limit = cfg.get("budget_limit", 0.7)
    if not isinstance(limit, (int, float)) or isinstance(limit, bool) or not 0 < limit <= 1:
        raise ConfigError(
            f"{where}.budget_limit must be a fraction in (0, 1], got {limit!r}", key=f"can.buses.{name}.budget_limit"
        )


def _table_kwargs(cfg: Mapping) -> dict:
    kw = {k: v for k, v in cfg.items() if k not in OWN_KEYS and k not in FD_KEYS and k not in ("fd", "context")}
    if cfg.get("fd", False):
        kw["fd"] = True
        for k in FD_KEYS:
            if k in cfg:
                kw[k] = cfg[k]
    return kw


def config_sources(context: str | None) -> str:
    """Where python-can looks for a bus's configuration (can.util.load_config), in its order, for messages."""
    files = ", ".join(can.util.CONFIG_FILES)
    if context:
        env = f"CAN_INTERFACE_{context} / CAN_CHANNEL_{context} / CAN_BITRATE_{context} / CAN_CONFIG_{context}, "
        sections = f"sections [{context}] then [default]"
    else:
        env, sections = "", "section [default]"
    return (
        f"the table, can.rc, the environment ({env}CAN_INTERFACE / CAN_CHANNEL / CAN_BITRATE / CAN_CONFIG) "
        f"and the files {files} ({sections})"
    )


def python_can_config(name: str, cfg: Mapping) -> dict:
    """The configuration python-can opens bus ``name`` with: the table's keys over can.rc, the environment and
    the config files, as ``can.util.load_config(config=..., context=cfg["context"])`` resolves them (only the
    table with ``ignore_config = true``). A bus python-can cannot resolve (no interface anywhere, an unknown
    one, a malformed ``CAN_CONFIG``) is a :class:`ConfigError` naming the key and where python-can looked."""
    _check_table(name, cfg)
    where, context = f"[can.buses.{name}]", cfg.get("context")
    kw = _table_kwargs(cfg)
    own_only = bool(kw.get("ignore_config"))
    looked = "the table (ignore_config = true)" if own_only else config_sources(context)
    missing = ConfigError(
        f"{where}.interface is missing and python-can found no interface in {looked}: set interface "
        f"(e.g. 'socketcan') or context, or configure python-can",
        key=f"can.buses.{name}.interface",
    )
    if own_only:
        if not kw.get("interface"):
            raise missing
        return dict(kw)
    try:
        merged = can.util.load_config(config=dict(kw), context=context)
    except can.CanInterfaceNotImplementedError as exc:
        # python-can's text is 'Unknown interface type "None"' where no source names an interface
        if not kw.get("interface") and '"None"' in str(exc):
            raise missing from None
        named = f"interface {kw['interface']!r}" if kw.get("interface") else f"the interface named in {looked}"
        raise ConfigError(
            f"{where}.interface: python-can does not know {named}: {exc}", key=f"can.buses.{name}.interface"
        ) from None
    except (ValueError, TypeError) as exc:
        raise ConfigError(
            f"{where}: python-can's configuration ({config_sources(context)}) is invalid: {exc}",
            key=f"can.buses.{name}",
        ) from None
    return dict(merged)


def bus_kwargs(name: str, cfg: Mapping) -> dict:
    """The keyword arguments ``can.Bus`` gets for bus ``name`` (validated, our own keys stripped; ``context``
    becomes python-can's ``config_context``). A table without ``interface`` leaves it to python-can's own
    configuration, which must then name one (:func:`python_can_config`, else ConfigError)."""
    _check_table(name, cfg)
    if "interface" not in cfg:
        python_can_config(name, cfg)
    kw = _table_kwargs(cfg)
    if "context" in cfg:
        kw["config_context"] = cfg["context"]
    return kw


def open_buses(can_cfg: Mapping) -> dict[str, can.BusABC]:
    """Open every ``[can.buses.NAME]`` of the rig's ``[can]`` table; returns ``{NAME: bus}``.

    On a failure the buses already opened are shut down and a :class:`ConfigError` names the bus.
    """
    if not isinstance(can_cfg, Mapping) or not isinstance(can_cfg.get("buses"), Mapping) or not can_cfg["buses"]:
        raise ConfigError(
            "[can.buses] is missing or empty: define at least one [can.buses.NAME] table", key="can.buses"
        )
    kwargs = {name: bus_kwargs(name, cfg) for name, cfg in can_cfg["buses"].items()}
    buses: dict[str, can.BusABC] = {}
    try:
        for name, kw in kwargs.items():
            try:
                buses[name] = can.Bus(**kw)
            except (can.CanError, OSError, ValueError, TypeError, ImportError, NotImplementedError) as exc:
                raise ConfigError(
                    f"[can.buses.{name}]: can.Bus({kw!r}) failed: {exc}", key=f"can.buses.{name}"
                ) from exc
    except BaseException:
        close_buses(buses)
        raise
    return buses


def close_buses(buses: Mapping[str, can.BusABC]) -> None:
    for bus in buses.values():
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001 - closing is best effort
            pass


def fast_recv(bus) -> Callable:
    """A non-blocking receive ``() -> Message | None`` for draining a bus: python-can's ``BusABC.recv(0)`` wraps
    ``_recv_internal`` with software filtering and a debug log per frame, about a third of the cost of a frame
    in the loop. When the bus has no software filters we call ``_recv_internal(0.0)`` directly (python-can 4.x
    interface API; a bus without it keeps ``recv``). Used by FrameRouter and the simulated robot."""
    internal = getattr(bus, "_recv_internal", None)
    if internal is None or getattr(bus, "_filters", None):
        return lambda: bus.recv(0)

    def recv():
        msg, _filtered = internal(0.0)
        return msg

    return recv


def cyclic_senders(buses: Mapping[str, can.BusABC], frames) -> list[tuple[Callable, int]]:
    """How to send a fixed list of ``(bus_name, Message)`` every cycle (the drives' command frames, whose
    Message objects are reused and only their data change): ``[(send(timeout), number of frames)]`` in order.
    Frames for one bus that come one after another form one entry where the bus has ``cyclic_batch`` (sim_bus:
    one datagram, encoded once); every other frame is one send (socketcan: drivers.socketcan_fast, its
    ``struct can_frame`` built once; elsewhere ``bus.send``). A send raises ``can.CanError`` or
    ``OSError`` as the bus does; the caller counts its frames as failed."""
    out = []
    i, n = 0, len(frames)
    while i < n:
        name = frames[i][0]
        bus = buses[name]
        j = i + 1
        while j < n and frames[j][0] == name:
            j += 1
        make = getattr(bus, "cyclic_batch", None)
        batch = None
        if make is not None and j - i > 1:
            try:
                batch = make([m for _, m in frames[i:j]])
            except can.CanError:  # a frame this bus refuses (e.g. FD on a classic bus): each send says so
                batch = None
        if batch is not None:
            out.append((batch.send, j - i))
        else:
            fast = socketcan_fast.is_socketcan(bus)
            for _, m in frames[i:j]:
                out.append(
                    (
                        socketcan_fast.frame_sender(bus, m)
                        if fast
                        else (lambda timeout, _send=bus.send, _m=m: _send(_m, timeout)),
                        1,
                    )
                )
        i = j
    return out


def raw_reader(bus) -> Callable:
    """The drain loop's receive for ``bus``: ``() -> None | (arbitration_id, data, timestamp) | can.Message``.
    A bus with ``raw_reader`` (sim_bus) gives plain frames as tuples, without a Message object, and so does
    socketcan (drivers.socketcan_fast); any other bus gives Messages (:func:`fast_recv`)."""
    return _direct_reader(bus) or fast_recv(bus)


def _direct_reader(bus) -> Callable | None:
    """The raw reader of a bus read straight from its socket (sim_bus, socketcan), whose socket's readiness is
    therefore the bus's; None for any other bus (and for one with python-can software filters)."""
    if getattr(bus, "_filters", None):
        return None
    make = getattr(bus, "raw_reader", None)
    if make is not None:
        return make()
    if socketcan_fast.is_socketcan(bus):
        return socketcan_fast.raw_reader(bus)
    return None


class FrameRouter:
    """Drain buses without blocking and hand each frame to the device group that owns its identifier.

    ``consumers`` are objects with ``rx_ids() -> {bus_name: iterable of arbitration ids}`` and
    ``handle(bus_name, msg, t) -> bool`` (:class:`drivers.drive.DriveGroup`, :class:`drivers.loadcell.LoadCells`);
    a consumer may also have ``raw_handlers() -> {bus_name: {id: fn(data, timestamp, t) -> bool}}`` for plain
    frames (classic, standard id, data) that a bus delivers without a Message (:func:`raw_reader`).
    Dispatch is one dict lookup per frame.  ``counters[bus]`` holds ``rx``, ``unclaimed`` (an identifier no
    consumer owns), ``error_frames``, ``recv_fail``; ``bus_off[bus]`` is set by a bus-off error frame and cleared
    by a "restarted" one, and on a bus in ``state_polled`` (:func:`reports_state`) also set while ``bus.state`` is
    ``BusState.ERROR`` (read every ``state_every`` drains; ``state_fail[bus]`` counts reads that raised);
    ``error_passive[bus]`` follows the controller-status byte of error frames.
    """

    def __init__(
        self, buses: Mapping[str, can.BusABC], consumers: Iterable, max_per_bus: int = 256, state_every: int = 100
    ):
        self.buses = dict(buses)
        self.max_per_bus = max_per_bus
        self.state_every = max(1, int(state_every))
        self.state_polled = [name for name, bus in self.buses.items() if reports_state(bus)]
        self.state_fail = {name: 0 for name in self.state_polled}
        self._state_off = {name: False for name in self.state_polled}
        self._state_src = {name: self.buses[name] for name in self.state_polled}
        self._since_state = 0
        self.counters = {name: {"rx": 0, "unclaimed": 0, "error_frames": 0, "recv_fail": 0} for name in self.buses}
        self.bus_off = {name: False for name in self.buses}
        self.error_passive = {name: False for name in self.buses}
        self._routes: dict[str, dict[int, Callable]] = {name: {} for name in self.buses}
        self._raw: dict[str, dict[int, Callable]] = {name: {} for name in self.buses}
        for consumer in consumers:
            raw = consumer.raw_handlers() if hasattr(consumer, "raw_handlers") else {}
            for bus_name, ids in consumer.rx_ids().items():
                if bus_name not in self._routes:
                    raise ConfigError(
                        f"{type(consumer).__name__} listens on bus {bus_name!r}, "
                        f"which is not in [can.buses] ({sorted(self.buses)})",
                        key="can.buses",
                    )
                table = self._routes[bus_name]
                raw_table = raw.get(bus_name, {})
                for i in ids:
                    if i in table and table[i] != consumer.handle:
                        raise ConfigError(
                            f"CAN id 0x{i:03X} on bus {bus_name!r} is claimed twice "
                            f"({type(consumer).__name__} and another consumer)",
                            key=f"can.buses.{bus_name}",
                        )
                    table[i] = consumer.handle
                    self._raw[bus_name][i] = raw_table.get(i) or _as_message(bus_name, i, consumer.handle)
        direct = {name: _direct_reader(bus) for name, bus in self.buses.items()}
        self._items = {
            name: (name, direct[name] or fast_recv(bus), self._raw[name], self.counters[name])
            for name, bus in self.buses.items()
        }
        # buses read straight from their socket (sim_bus, socketcan) are asked "anything waiting?" with one poll
        # for all of them, and only those with frames are read: a read that finds nothing costs a raised
        # BlockingIOError, and one poll covers every bus (bench/loop.py measures the cycle). Every other bus is
        # read every time (python-can may hold frames of its own there, e.g. slcan's serial buffer, that no poll
        # of its descriptor shows)
        self._poller = select.poll()
        self._by_fd = {}
        self._unpolled = []
        for name, bus in self.buses.items():
            fd = _fileno(bus) if direct[name] is not None else None
            if fd is None or fd in self._by_fd:
                self._unpolled.append(self._items[name])
            else:
                self._by_fd[fd] = self._items[name]
                self._poller.register(fd, select.POLLIN)

    def drain(self, t: float) -> int:
        """Receive everything waiting on every bus (at most ``max_per_bus`` each); returns frames received."""
        total = 0
        by_fd, m = self._by_fd, self.max_per_bus
        if by_fd:
            for fd, _ in self._poller.poll(0):
                total += self._drain(by_fd[fd], t, m)
        for item in self._unpolled:
            total += self._drain(item, t, m)
        if self.state_polled:
            self._since_state += 1
            if self._since_state >= self.state_every:
                self._since_state = 0
                self.poll_state()
        return total

    def watch_state(self, name: str, source=None) -> None:
        """Read the state of bus ``name`` too (``source``: the object whose ``state`` is read, default the bus),
        for an interface :func:`reports_state` does not know to report it."""
        if name not in self.buses:
            raise ConfigError(f"bus {name!r} is not in [can.buses] ({sorted(self.buses)})", key="can.buses")
        self._state_src[name] = self.buses[name] if source is None else source
        if name not in self.state_polled:
            self.state_polled.append(name)
            self.state_fail[name] = 0
            self._state_off[name] = False

    def poll_state(self) -> None:
        """Read ``bus.state`` of every bus in ``state_polled``: ERROR sets ``bus_off``; leaving ERROR clears a
        bus-off that the state set (one an error frame set waits for its "restarted" frame)."""
        for name in self.state_polled:
            try:
                off = self._state_src[name].state is can.BusState.ERROR
            except Exception:  # noqa: BLE001 - an interface's own error: counted, the error frames still count
                self.state_fail[name] += 1
                continue
            if off:
                self.bus_off[name] = self._state_off[name] = True
            elif self._state_off[name]:
                self.bus_off[name] = self._state_off[name] = False

    def receive(self, bus_name: str, t: float) -> bool:
        """Receive and dispatch at most one frame of ``bus_name`` without blocking; True if there was one."""
        return self._drain(self._items[bus_name], t, 1) > 0

    def _drain(self, item, t: float, max_n: int) -> int:
        name, read, raw, c = item
        k = 0
        while k < max_n:
            try:
                r = read()
            except (can.CanError, OSError):
                c["recv_fail"] += 1
                break
            if r is None:
                break
            k += 1
            if r.__class__ is tuple:
                c["rx"] += 1
                handle = raw.get(r[0])
                if handle is None or not handle(r[1], r[2], t):
                    c["unclaimed"] += 1
            else:
                self.dispatch(name, r, t)
        return k

    def dispatch(self, bus_name: str, msg: can.Message, t: float) -> None:
        """Count and hand on one Message received from ``bus_name`` outside :meth:`drain` (the loop's blocking
        lockstep wait), exactly as the drain does: error frames watched for bus-off, the rest to its consumer."""
        self.counters[bus_name]["rx"] += 1
        if msg.is_error_frame:
            self._error_frame(bus_name, msg)
            return
        handle = self._routes[bus_name].get(msg.arbitration_id)
        if handle is None or not handle(bus_name, msg, t):
            self.counters[bus_name]["unclaimed"] += 1

    def _error_frame(self, name: str, msg: can.Message) -> None:
        self.counters[name]["error_frames"] += 1
        cls = msg.arbitration_id
        if cls & CAN_ERR_BUSOFF:
            self.bus_off[name] = True
        if cls & CAN_ERR_RESTARTED:
            self.bus_off[name] = False
            self.error_passive[name] = False
        if cls & CAN_ERR_CRTL and len(msg.data) > 1:
            self.error_passive[name] = bool(msg.data[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE))


def reports_state(bus) -> bool:
    """True where the router reads ``bus.state`` for bus-off: the interface overrides ``BusABC.state`` (the base
    class always says ACTIVE) and is neither socketcan nor sim_bus, whose error frames arrive on their socket
    (and sim_bus's ``state`` is a round trip to its hub)."""
    inner = getattr(bus, "__wrapped__", bus)  # can.ThreadSafeBus forwards to the bus it wraps
    if socketcan_fast.is_socketcan(inner) or hasattr(inner, "raw_reader"):
        return False
    return getattr(type(inner), "state", None) is not can.BusABC.state


def _as_message(bus_name: str, aid: int, handle: Callable) -> Callable:
    """A raw handler for a consumer that has none: the plain frame as the Message python-can would make."""

    def h(data, ts, t):
        return handle(
            bus_name,
            can.Message(timestamp=ts, arbitration_id=aid, is_extended_id=False, data=data, channel=bus_name),
            t,
        )

    return h


def _fileno(bus) -> int | None:
    """The bus' file descriptor for poll, None where it has none (python-can's virtual bus raises)."""
    try:
        fd = bus.fileno()
    except Exception:  # noqa: BLE001 - NotImplementedError, or an interface's own error: read it every time
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None
