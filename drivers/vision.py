"""Vision pose feed: one binary packet layout, two transports (UDP datagrams on loopback, Zenoh).

Packet (little endian, 72 bytes, ``struct`` format ``<4sBBHId6dI``):

======  ====  ======  =====================================================================================
offset  size  type    field
======  ====  ======  =====================================================================================
0       4     bytes   magic ``b"CDPV"``
4       1     u8      version (1)
5       1     u8      dof: 3 (planar: pose = x, y, phi, 0, 0, 0) or 6 (x, y, z, phi, theta, psi; ZYX)
6       2     u16     flags: bit 0 tracking valid, bit 1 pose from prediction/interpolation; others 0
8       4     u32     seq: +1 per frame, wraps at 2**32
12      8     f64     capture_time: seconds on the sender's CLOCK_MONOTONIC (same host, or PTP-disciplined)
20      48    6 f64   pose: m and rad, base frame
68      4     u32     crc32 (zlib) of bytes 0..67
======  ====  ======  =====================================================================================

Zenoh key: ``cdpr/<rig>/vision/pose`` (:func:`zenoh_key`), payload = the packet.  UDP: one packet per datagram
to ``127.0.0.1:[vision].port``.

:class:`PoseMailbox` is the receive side: :meth:`PoseMailbox.feed` validates a packet and puts the newest valid
pose in a one-slot mailbox (a single reference assignment: the control loop reads it with
:meth:`PoseMailbox.latest` / :meth:`PoseMailbox.take` without a lock and without blocking).  Dropped and counted
in ``counters``: ``malformed`` (size, magic, version, dof, crc, non-finite), ``late`` (older than ``max_age`` at
arrival), ``future`` (captured more than ``max_future`` after the receiver's clock says now), ``duplicate`` (same
seq as the newest accepted), ``out_of_order`` (older seq than the newest accepted), ``out_of_bounds`` (a pose
outside the rig's ``bounds``), ``jump`` (a step from the newest accepted pose beyond ``max_speed`` x the time
between them + ``step_tol``; an angle's step is taken the short way round, so a yaw reported as +pi then -pi
is a step of 0, not 2 pi: cdpr_rt/estimation/estimator.py filters the angles unwrapped), ``restart_pending`` (a
packet of a new, lower sequence with a later capture time: a restart of the sender is accepted only after
``restart_packets`` consecutive packets of the new sequence, so one replayed packet cannot pass as a restart);
plus ``accepted``, ``restarts`` (restarts accepted) and ``not_tracking`` (flag bit 0 clear; accepted into
``last_invalid`` only, never the mailbox). Transports: :class:`UdpPoseReceiver` (a thread on a loopback socket)
and :class:`ZenohPoseReceiver` (a Zenoh subscriber callback).
"""

from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time
import zlib
from collections.abc import Callable, Sequence
from typing import NamedTuple

import zenoh

from cdpr_rt.errors import ConfigError, DecodeError
from cdpr_rt.estimation.estimator import angle_indices

MAGIC = b"CDPV"
VERSION = 1
FLAG_VALID = 0x1
FLAG_PREDICTED = 0x2
PACKET = struct.Struct("<4sBBHId6dI")
BODY = struct.Struct("<4sBBHId6d")
SIZE = PACKET.size  # 72
_TAU = 2.0 * math.pi


class Pose(NamedTuple):
    seq: int
    capture_time: float
    pose: tuple  # 6 floats (planar: x, y, phi, 0, 0, 0)
    dof: int
    flags: int
    recv_time: float = math.nan


def zenoh_key(rig_name: str) -> str:
    return f"cdpr/{rig_name}/vision/pose"


def encode_pose(
    seq: int, capture_time: float, pose: Sequence[float], dof: int | None = None, flags: int = FLAG_VALID
) -> bytes:
    """Pack one pose packet; ``pose`` has 3 (planar) or 6 entries."""
    p = [float(v) for v in pose]
    if dof is None:
        dof = len(p)
    if dof not in (3, 6) or len(p) not in (3, 6) or (dof == 6 and len(p) != 6):
        raise ValueError(f"pose must have 3 (planar) or 6 entries matching dof, got {len(p)} with dof={dof}")
    p += [0.0] * (6 - len(p))
    body = BODY.pack(MAGIC, VERSION, dof, flags & 0xFFFF, seq & 0xFFFFFFFF, float(capture_time), *p)
    return body + struct.pack("<I", zlib.crc32(body))


def decode_pose(buf: bytes | bytearray | memoryview, recv_time: float = math.nan) -> Pose:
    """Unpack and validate one packet; raises :class:`DecodeError` saying what is wrong."""
    if len(buf) != SIZE:
        raise DecodeError(f"vision packet has {len(buf)} bytes, expected {SIZE}")
    magic, version, dof, flags, seq, tcap, *rest = PACKET.unpack(buf)
    if magic != MAGIC:
        raise DecodeError(f"vision packet magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise DecodeError(f"vision packet version {version}, this receiver speaks {VERSION}")
    crc = rest[6]
    if zlib.crc32(memoryview(buf)[: BODY.size]) != crc:
        raise DecodeError("vision packet crc32 mismatch")
    if dof not in (3, 6):
        raise DecodeError(f"vision packet dof {dof}, expected 3 or 6")
    pose = tuple(rest[:6])
    # (a sum of finite numbers is finite unless it overflows, which no pose or time in seconds comes near)
    s = tcap + sum(pose)
    if s - s != 0.0:
        raise DecodeError("vision packet has a non-finite capture time or pose")
    return Pose(seq, tcap, pose, dof, flags, recv_time)


def _seq_newer(a: int, b: int) -> int:
    """+1 if seq a is after b, -1 if before, 0 if equal (serial-number arithmetic mod 2**32)."""
    d = (a - b) & 0xFFFFFFFF
    if d == 0:
        return 0
    return 1 if d < 0x80000000 else -1


class PoseMailbox:
    """Validate incoming packets and keep the newest valid pose in a one-slot mailbox.

    ``max_age`` (s): a packet whose ``now - capture_time`` exceeds it at arrival is dropped as late.
    ``clock``: the receiver's monotonic clock (``time.monotonic``; injectable for tests).
    ``clock_offset``: added to capture times (sender clock -> receiver clock) when the sender is another host.
    ``dof``: if given, packets of another dof are malformed for this rig.
    Plausibility (each None: not checked): ``max_future`` (s) a capture time may lie ahead of ``now``;
    ``bounds`` = (lo, hi), per pose coordinate (the first ``dof`` of the packet's six), the box a real pose lies
    in (its angles: the rig's ``[vision] max_angle``); ``max_speed`` (m/s and rad/s) and ``step_tol`` (m and
    rad): the largest step between two accepted poses is ``max_speed * dt + step_tol``; ``restart_packets``:
    consecutive packets of a new sequence that make a restart (default 3).
    """

    def __init__(
        self,
        max_age: float = 0.05,
        clock: Callable[[], float] = time.monotonic,
        clock_offset: float = 0.0,
        dof: int | None = None,
        *,
        max_future: float | None = None,
        bounds=None,
        max_speed: float | None = None,
        step_tol: float = 0.01,
        restart_packets: int = 3,
    ):
        self.max_age = float(max_age)
        self.clock = clock
        self.clock_offset = float(clock_offset)
        self.dof = dof
        self.max_future = None if max_future is None else float(max_future)
        self.bounds = (
            None if bounds is None else (tuple(float(x) for x in bounds[0]), tuple(float(x) for x in bounds[1]))
        )
        self.max_speed = None if max_speed is None else float(max_speed)
        self.step_tol = float(step_tol)
        self.restart_packets = max(1, int(restart_packets))
        # the angle coordinates of this rig's pose (their step is taken modulo 2 pi); None: the packet's dof says
        self._angles = frozenset(angle_indices(dof)) if dof in (3, 6) else None
        self.counters = {
            "accepted": 0,
            "malformed": 0,
            "late": 0,
            "future": 0,
            "duplicate": 0,
            "out_of_order": 0,
            "out_of_bounds": 0,
            "jump": 0,
            "restart_pending": 0,
            "restarts": 0,
            "not_tracking": 0,
        }
        self.last_error = ""
        self.last_invalid: Pose | None = None
        self._slot: Pose | None = None  # written by the receiver thread, read by the loop: one reference
        self._taken_seq: int | None = None
        self._restart: tuple[int, float, int] | None = None  # (seq, capture time, packets) of a new sequence

    def rejected(self) -> int:
        """Well-formed packets refused as implausible (future, out of bounds, jump, pending restart)."""
        c = self.counters
        return c["future"] + c["out_of_bounds"] + c["jump"] + c["restart_pending"]

    def feed(self, buf, now: float | None = None) -> bool:
        """Offer one packet; True if it became the newest pose.  Never raises."""
        now = self.clock() if now is None else now
        try:
            p = decode_pose(buf, now)
        except DecodeError as exc:
            self.counters["malformed"] += 1
            self.last_error = str(exc)
            return False
        except Exception as exc:  # noqa: BLE001 - e.g. a non-buffer payload
            self.counters["malformed"] += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return False
        if self.dof is not None and p.dof != self.dof:
            self.counters["malformed"] += 1
            self.last_error = f"vision packet dof {p.dof}, this rig has dof {self.dof}"
            return False
        tcap = p.capture_time + self.clock_offset
        if tcap != p.capture_time:
            p = p._replace(capture_time=tcap)
        if now - tcap > self.max_age:
            self.counters["late"] += 1
            return False
        if self.max_future is not None and tcap - now > self.max_future:
            self.counters["future"] += 1
            self.last_error = f"vision packet captured {tcap - now:.3g} s in the future"
            return False
        b = self.bounds
        if b is not None:
            pose, lo, hi = p.pose, b[0], b[1]
            for j in range(len(lo)):
                if not lo[j] <= pose[j] <= hi[j]:
                    self.counters["out_of_bounds"] += 1
                    self.last_error = f"vision pose coordinate {j} = {pose[j]:.4g} outside [{lo[j]}, {hi[j]}]"
                    return False
        cur = self._slot
        restart = False
        if cur is not None:
            order = _seq_newer(p.seq, cur.seq)
            if order == 0:
                self.counters["duplicate"] += 1
                return False
            if order < 0:
                if tcap <= cur.capture_time:
                    self.counters["out_of_order"] += 1
                    return False
                # a lower seq with a later capture time: a restarted sender, or a replay. Accepted only as the
                # restart_packets-th of consecutive packets of the new sequence
                r = self._restart
                if r is not None and p.seq == (r[0] + 1) & 0xFFFFFFFF and tcap > r[1]:
                    r = (p.seq, tcap, r[2] + 1)
                else:
                    r = (p.seq, tcap, 1)
                if r[2] < self.restart_packets:
                    self._restart = r
                    self.counters["restart_pending"] += 1
                    return False
                restart = True
            elif tcap < cur.capture_time:  # seq forward but time backward: reordered or bogus, drop
                self.counters["out_of_order"] += 1
                return False
            if self.max_speed is not None and not restart:
                lim = self.max_speed * (tcap - cur.capture_time) + self.step_tol
                n = len(b[0]) if b is not None else (self.dof or 6)
                a, c = p.pose, cur.pose
                angles = self._angles if self._angles is not None else angle_indices(p.dof)
                for j in range(n):
                    step = a[j] - c[j]
                    if j in angles and (step > math.pi or step < -math.pi):
                        step = math.remainder(step, _TAU)  # through +-pi: the short way round
                    if abs(step) > lim:
                        self.counters["jump"] += 1
                        self.last_error = (
                            f"vision pose coordinate {j} moved {step:.4g} in "
                            f"{tcap - cur.capture_time:.4g} s (limit {lim:.4g})"
                        )
                        return False
        if not p.flags & FLAG_VALID:
            self.counters["not_tracking"] += 1
            self.last_invalid = p
            return False
        if restart:
            self.counters["restarts"] += 1
        self._restart = None
        self.counters["accepted"] += 1
        self._slot = p
        return True

    def latest(self) -> Pose | None:
        """The newest accepted pose (or None), without blocking."""
        return self._slot

    def take(self) -> Pose | None:
        """The newest accepted pose if the loop has not seen it yet, else None."""
        p = self._slot
        if p is None or p.seq == self._taken_seq:
            return None
        self._taken_seq = p.seq
        return p


class UdpPoseReceiver:
    """A daemon thread receiving pose datagrams on ``host:port`` (loopback by default) into ``mailbox``.

    ``port = 0`` picks a free port (see :attr:`port` after :meth:`start`)."""

    def __init__(self, mailbox: PoseMailbox, port: int = 0, host: str = "127.0.0.1"):
        self.mailbox = mailbox
        self.host = host
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self._sock.settimeout(0.05)
        self.port = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vision-udp", daemon=True)
        self.errors = 0

    def start(self) -> UdpPoseReceiver:
        self._thread.start()
        return self

    def _run(self) -> None:
        buf = bytearray(2048)
        while not self._stop.is_set():
            try:
                n = self._sock.recv_into(buf)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    break
                self.errors += 1
                continue
            self.mailbox.feed(bytes(buf[:n]))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self._sock.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


class UdpPoseSender:
    """Send pose packets to ``127.0.0.1:port`` (the simulated vision feed, and tests)."""

    def __init__(self, port: int, host: str = "127.0.0.1"):
        self.addr = (host, port)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(self, packet: bytes) -> None:
        self._sock.sendto(packet, self.addr)

    def close(self) -> None:
        self._sock.close()


def zenoh_config(listen: Sequence[str] = (), connect: Sequence[str] = ()):
    """A Zenoh peer config with multicast and gossip scouting off and only the explicit endpoints given
    (e.g. ``["tcp/127.0.0.1:7447"]``)."""
    cfg = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
    }
    return zenoh.Config.from_json5(json.dumps(cfg))


class ZenohPoseReceiver:
    """Subscribe to ``cdpr/<rig>/vision/pose`` on an open Zenoh ``session``; the callback feeds ``mailbox``."""

    def __init__(self, session, rig_name: str, mailbox: PoseMailbox):
        self.mailbox = mailbox
        self.key = zenoh_key(rig_name)
        self._sub = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            buf = sample.payload.to_bytes()
        except Exception:  # noqa: BLE001
            self.mailbox.counters["malformed"] += 1
            return
        self.mailbox.feed(buf)

    def close(self) -> None:
        self._sub.undeclare()


def open_vision(rig_cfg, session=None):
    """Mailbox + started receiver from ``[vision]``: ``transport = "udp"`` (``port``, loopback) or ``"zenoh"``
    (needs an open ``session``; key ``cdpr/<[rig].name>/vision/pose``); ``max_age`` (s, default 0.05).
    Returns ``(mailbox, receiver)``; call ``receiver.stop()`` / ``receiver.close()`` at shutdown."""
    vis = rig_cfg.get("vision")
    if not isinstance(vis, dict):
        raise ConfigError("[vision] is missing", key="vision")
    max_age = vis.get("max_age", 0.05)
    if not isinstance(max_age, (int, float)) or isinstance(max_age, bool) or not max_age > 0:
        raise ConfigError(f"[vision].max_age must be > 0 s, got {max_age!r}", key="vision.max_age")
    dof = rig_cfg.get("rig", {}).get("dof")
    mailbox = PoseMailbox(max_age=max_age, dof=dof if dof in (3, 6) else None)
    transport = vis.get("transport", "udp")
    if transport == "udp":
        port = vis.get("port")
        if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port <= 65535:
            raise ConfigError(f"[vision].port must be a UDP port number, got {port!r}", key="vision.port")
        return mailbox, UdpPoseReceiver(mailbox, port=port).start()
    if transport == "zenoh":
        if session is None:
            raise ConfigError("[vision].transport = 'zenoh' needs an open Zenoh session", key="vision.transport")
        return mailbox, ZenohPoseReceiver(session, rig_cfg.get("rig", {}).get("name", "rig"), mailbox)
    raise ConfigError(f"[vision].transport must be 'udp' or 'zenoh', got {transport!r}", key="vision.transport")
