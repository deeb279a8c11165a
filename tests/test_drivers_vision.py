"""drivers/vision.py: packet codec, every drop reason of the mailbox, UDP and Zenoh transports on loopback."""

from __future__ import annotations

import math
import socket
import struct
import time
import zlib

import pytest

from cdpr_rt.errors import ConfigError, DecodeError
from drivers import vision as v


def test_packet_layout_and_round_trip():
    pkt = v.encode_pose(7, 12.5, [0.1, -0.2, 0.3])
    assert len(pkt) == v.SIZE == 72
    assert pkt[:4] == b"CDPV" and pkt[4] == 1 and pkt[5] == 3
    assert struct.unpack_from("<I", pkt, 8)[0] == 7
    assert struct.unpack_from("<d", pkt, 12)[0] == 12.5
    assert struct.unpack_from("<I", pkt, 68)[0] == zlib.crc32(pkt[:68])
    p = v.decode_pose(pkt)
    assert p.seq == 7 and p.capture_time == 12.5 and p.dof == 3 and p.flags == v.FLAG_VALID
    assert p.pose == (0.1, -0.2, 0.3, 0.0, 0.0, 0.0)
    p6 = v.decode_pose(v.encode_pose(2**32 + 5, 1.0, [1, 2, 3, 0.1, 0.2, 0.3]))
    assert p6.seq == 5 and p6.dof == 6 and p6.pose[3:] == (0.1, 0.2, 0.3)
    with pytest.raises(ValueError):
        v.encode_pose(1, 0.0, [1, 2])


def _corrupt(pkt: bytes, offset: int, value: bytes, fix_crc: bool = True) -> bytes:
    b = bytearray(pkt)
    b[offset : offset + len(value)] = value
    if fix_crc:
        b[68:72] = struct.pack("<I", zlib.crc32(bytes(b[:68])))
    return bytes(b)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda p: p[:-1], "71 bytes"),
        (lambda p: p + b"\0", "73 bytes"),
        (lambda p: _corrupt(p, 0, b"XXXX"), "magic"),
        (lambda p: _corrupt(p, 4, b"\x02"), "version 2"),
        (lambda p: _corrupt(p, 5, b"\x04"), "dof 4"),
        (lambda p: _corrupt(p, 20, b"\x01", fix_crc=False), "crc32"),
        (lambda p: _corrupt(p, 20, struct.pack("<d", math.nan)), "non-finite"),
        (lambda p: _corrupt(p, 12, struct.pack("<d", math.inf)), "non-finite"),
        (lambda p: _corrupt(p, 36, struct.pack("<d", -math.inf)), "non-finite"),
        (lambda p: _corrupt(p, 20, struct.pack("<2d", math.inf, -math.inf)), "non-finite"),  # sum: nan
        # finite but beyond any pose (the check sums the values; 2e308 overflows): refused as well
        (lambda p: _corrupt(p, 20, struct.pack("<2d", 1e308, 1e308)), "non-finite"),
    ],
)
def test_decode_errors_are_clear(make, match):
    with pytest.raises(DecodeError, match=match):
        v.decode_pose(make(v.encode_pose(1, 1.0, [0, 0, 0])))


def test_mailbox_drop_reasons():
    mb = v.PoseMailbox(max_age=0.05, clock=lambda: 0.0, dof=3)
    now = 10.0
    assert mb.take() is None and mb.latest() is None
    assert mb.feed(v.encode_pose(5, now - 0.01, [1, 0, 0]), now)
    assert mb.take().seq == 5 and mb.take() is None  # take: once per new pose
    assert not mb.feed(v.encode_pose(6, now - 0.06, [2, 0, 0]), now)  # late
    assert not mb.feed(v.encode_pose(5, now - 0.01, [1, 0, 0]), now)  # duplicate
    assert not mb.feed(v.encode_pose(4, now - 0.02, [0, 0, 0]), now)  # out of order
    assert not mb.feed(b"garbage", now)  # malformed
    assert not mb.feed(v.encode_pose(9, now, [0, 0, 0, 0, 0, 0]), now)  # wrong dof for this rig: malformed
    assert not mb.feed(None, now)  # not a buffer: malformed, no raise
    assert not mb.feed(v.encode_pose(7, now - 0.011, [0, 0, 0]), now)  # newer seq, older capture: dropped
    assert not mb.feed(v.encode_pose(8, now, [0, 0, 0], flags=0), now)  # not tracking
    assert mb.last_invalid.seq == 8
    assert mb.feed(v.encode_pose(9, now, [3, 0, 0]), now)
    assert mb.latest().pose[0] == 3 and mb.latest().recv_time == now
    assert mb.counters == {
        "accepted": 2,
        "malformed": 3,
        "late": 1,
        "future": 0,
        "duplicate": 1,
        "out_of_order": 2,
        "out_of_bounds": 0,
        "jump": 0,
        "restart_pending": 0,
        "restarts": 0,
        "not_tracking": 1,
    }
    assert "dof 6" in mb.last_error or "NoneType" in mb.last_error


def test_mailbox_seq_wraparound_and_sender_restart():
    mb = v.PoseMailbox(max_age=1.0)
    assert mb.feed(v.encode_pose(2**32 - 1, 1.0, [0, 0, 0]), 1.0)
    assert mb.feed(v.encode_pose(0, 1.004, [0, 0, 0]), 1.005)  # wrapped: newer
    assert not mb.feed(v.encode_pose(2**32 - 2, 1.002, [0, 0, 0]), 1.01)  # before the wrap: out of order
    assert mb.counters["out_of_order"] == 1 and mb.counters["accepted"] == 2 and mb.latest().seq == 0
    mb2 = v.PoseMailbox(max_age=1.0)
    assert mb2.feed(v.encode_pose(1000, 5.0, [0, 0, 0]), 5.0)
    # seq back, time forward: a restart of the sender, accepted on the third consecutive packet of the new
    # sequence (one replayed packet cannot pass for a restart)
    assert not mb2.feed(v.encode_pose(1, 5.2, [0, 0, 0]), 5.2)
    assert not mb2.feed(v.encode_pose(2, 5.205, [0, 0, 0]), 5.205)
    assert mb2.counters["restart_pending"] == 2 and mb2.latest().seq == 1000
    assert mb2.feed(v.encode_pose(3, 5.21, [0, 0, 0]), 5.21)
    assert mb2.counters["restarts"] == 1 and mb2.latest().seq == 3


def test_mailbox_clock_offset_for_another_host():
    mb = v.PoseMailbox(max_age=0.05, clock_offset=100.0)
    assert mb.feed(v.encode_pose(1, 0.0, [0, 0, 0]), 100.02)
    assert mb.latest().capture_time == 100.0
    assert not mb.feed(v.encode_pose(2, 0.0, [0, 0, 0]), 100.2)
    assert mb.counters["late"] == 1


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return False


def test_udp_transport_loopback():
    mb = v.PoseMailbox(max_age=5.0)
    with v.UdpPoseReceiver(mb, port=0) as rx:
        assert rx.port > 0
        tx = v.UdpPoseSender(rx.port)
        try:
            tx.send(b"\x00" * 10)
            pkts = {k: v.encode_pose(k, time.monotonic(), [k * 0.1, 0, 0]) for k in range(1, 4)}
            for k in range(1, 4):
                tx.send(pkts[k])
            tx.send(pkts[2])  # arrives again after 3: out of order, dropped
            assert _wait(lambda: mb.counters["out_of_order"] == 1)
        finally:
            tx.close()
    assert mb.latest().seq == 3 and mb.latest().pose[0] == pytest.approx(0.3)
    assert mb.counters["accepted"] == 3 and mb.counters["malformed"] == 1


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_zenoh_transport_loopback():
    zenoh = pytest.importorskip("zenoh")
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    sub_s = zenoh.open(v.zenoh_config(listen=[ep]))
    pub_s = zenoh.open(v.zenoh_config(connect=[ep]))
    try:
        mb = v.PoseMailbox(max_age=5.0)
        rx = v.ZenohPoseReceiver(sub_s, "test_rig", mb)
        assert rx.key == "cdpr/test_rig/vision/pose"
        pub = pub_s.declare_publisher(rx.key)
        seq = 0

        def publish_until_seen():
            nonlocal seq
            seq += 1
            pub.put(v.encode_pose(seq, time.monotonic(), [0.5, 0.25, 0.1]))
            return mb.latest() is not None

        assert _wait(publish_until_seen, timeout=10.0)  # the first puts may precede the route
        pub.put(b"short")
        assert _wait(lambda: mb.counters["malformed"] == 1)
        assert mb.latest().pose[:3] == (0.5, 0.25, 0.1)
        rx.close()
        pub.undeclare()
    finally:
        pub_s.close()
        sub_s.close()


def test_open_vision_from_rig_config():
    mb, rx = v.open_vision({"rig": {"name": "r", "dof": 3}, "vision": {"transport": "udp", "port": 0, "max_age": 5.0}})
    try:
        tx = v.UdpPoseSender(rx.port)
        tx.send(v.encode_pose(1, time.monotonic(), [0, 0, 0, 0, 0, 0]))  # dof 6 on a planar rig
        tx.send(v.encode_pose(2, time.monotonic(), [1, 2, 3]))
        tx.close()
        assert _wait(lambda: mb.latest() is not None)
        assert mb.latest().seq == 2 and mb.counters["malformed"] == 1 and mb.max_age == 5.0
    finally:
        rx.stop()
    with pytest.raises(ConfigError, match=r"\[vision\].transport"):
        v.open_vision({"vision": {"transport": "tcp"}})
    with pytest.raises(ConfigError, match=r"\[vision\].port"):
        v.open_vision({"vision": {"transport": "udp"}})
    with pytest.raises(ConfigError, match="session"):
        v.open_vision({"vision": {"transport": "zenoh"}})


@pytest.mark.parametrize("dof", (6, 3, None))
def test_mailbox_step_check_takes_an_angle_the_short_way_round(dof):
    """A yaw (spatial psi, planar phi) reported as pi - 0.002, then -pi + 0.002 5 ms later, stepped 0.004 rad, not
    2 pi: accepted. A real 0.5 rad step of the same angle is still a jump, and a position never wraps (a 6.28 m
    step is one). ``dof=None`` takes the angles from each packet's own dof."""
    n = dof or 6
    j = 5 if n == 6 else 2
    mb = v.PoseMailbox(max_age=0.05, dof=dof, max_speed=1.0, step_tol=0.02)
    pose = [0.0] * n
    pose[j] = math.pi - 0.002
    assert mb.feed(v.encode_pose(1, 0.0, pose), 0.001)
    pose[j] = -math.pi + 0.002
    assert mb.feed(v.encode_pose(2, 0.005, pose), 0.006)
    pose[j] = -math.pi + 0.502
    assert not mb.feed(v.encode_pose(3, 0.010, pose), 0.011)
    assert mb.counters["jump"] == 1 and f"coordinate {j} moved 0.5" in mb.last_error
    pose[j] = -math.pi + 0.002
    pose[0] = 2 * math.pi
    assert not mb.feed(v.encode_pose(4, 0.015, pose), 0.016)
    assert mb.counters["jump"] == 2 and "coordinate 0 moved 6.28" in mb.last_error
    assert mb.counters["accepted"] == 2
