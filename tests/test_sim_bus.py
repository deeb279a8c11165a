"""sim_bus: the virtual CAN hub, its python-can plugin and its control client.

Every hub, bus and child process is created through a fixture or try/finally that stops it also on failure.
Socket files live under tmp_path. Assertions are on numbers (counts, orders, bit totals, clock arithmetic of the
hub), never on how fast something happened.
"""

from __future__ import annotations

import importlib.metadata
import itertools
import os
import random
import select
import signal
import socket
import struct
import subprocess
import sys
import time

import can
import numpy as np
import pytest
from can import BusState

from drivers.bus import FrameRouter
from drivers.cia402 import Cia402Drives
from drivers.loadcell import LoadCells
from sim_bus import timing, wire
from sim_bus.can_plugin import SimBus, received_message
from sim_bus.control import HubControl, HubError
from sim_bus.hub import Hub, start_hub_process, stop_hub_process
from sim_bus.wire import (
    CAN_ERR_BUSOFF,
    CAN_ERR_PROT,
    CAN_ERR_PROT_STUFF,
    CAN_ERR_RESTARTED,
    F_ECHO,
    F_FD,
    HDR,
    MAX_BATCH,
    T_CMD,
    T_FRAME,
    T_FRAMES,
    T_HELLO,
    T_HELLO_REPLY,
    pack_json,
)
from tests.test_drivers import make_rig


# --------------------------------------------------------------------------- fixtures
@pytest.fixture
def hub_proc(tmp_path):
    """Factory: start a hub process; every one started is stopped at teardown."""
    procs = []

    def start(*buses, mode="realtime", name="hub.sock", extra=()):
        path = str(tmp_path / name)
        procs.append(start_hub_process(path, buses, mode=mode, extra_args=extra))
        return path, procs[-1]

    yield start
    for p in procs:
        stop_hub_process(p)


@pytest.fixture
def hub(tmp_path):
    """Factory: an in-process hub (thread); stopped at teardown."""
    hubs = []

    def start(*buses, **kw):
        h = Hub(str(tmp_path / f"h{len(hubs)}.sock"), buses, **kw).start()
        hubs.append(h)
        return h.socket_path

    yield start
    for h in hubs:
        h.stop()


@pytest.fixture
def mkbus():
    made = []

    def make(path, channel, **kw):
        b = can.Bus(interface="sim_bus", channel=channel, socket_path=path, **kw)
        made.append(b)
        return b

    yield make
    for b in made:
        b.shutdown()


@pytest.fixture
def ctl_for():
    made = []

    def make(path):
        c = HubControl(path)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def msg(aid, data=b"", ext=False, **kw):
    return can.Message(arbitration_id=aid, is_extended_id=ext, data=data, **kw)


def recv_n(bus, n, timeout=10.0, skip_errors=False):
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        m = bus.recv(left)
        if m is None:
            break
        if skip_errors and m.is_error_frame:
            continue
        out.append(m)
    return out


# --------------------------------------------------------------------------- independent bit-count reference
def ref_bits(aid, ext, dlc, data, rtr=False):
    """Frame length built bit by bit (slow, straight from ISO 11898-1), to check sim_bus.timing against."""
    bits = [0]

    def put(v, n):
        bits.extend((v >> (n - 1 - i)) & 1 for i in range(n))

    if ext:
        put(aid >> 18, 11), put(1, 1), put(1, 1), put(aid & 0x3FFFF, 18), put(int(rtr), 1), put(0, 2)
    else:
        put(aid, 11), put(int(rtr), 1), put(0, 1), put(0, 1)
    put(dlc, 4)
    for b in b"" if rtr else data:
        put(b, 8)
    crc = 0
    for bit in bits:
        nxt = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    put(crc, 15)
    stuffed, run, last = 0, 0, None
    for bit in bits:
        if bit == last:
            run += 1
        else:
            last, run = bit, 1
        if run == 5:
            stuffed += 1
            last, run = 1 - bit, 1
    return len(bits) + stuffed + 13


def test_crc15_check_value():
    # CRC-15/CAN catalogue check value for "123456789"
    assert timing.crc15(int.from_bytes(b"123456789", "big"), 72) == 0x059E


def test_frame_bits_match_reference_and_formula():
    assert timing.frame_bits(0, False, 0, b"") == 53  # 34 zero bits -> 6 stuff bits, + 13
    assert [timing.worst_case_bits(n) for n in (0, 4, 8)] == [55, 95, 135]
    assert timing.frame_bits(0x123, False, 8, bytes(8), stuffing="none") == 47 + 64
    assert timing.frame_bits(0x123, True, 8, bytes(8), stuffing="none") == 67 + 64
    rng = random.Random(7)
    for _ in range(600):
        ext = rng.random() < 0.4
        aid = rng.getrandbits(29 if ext else 11)
        rtr = rng.random() < 0.1
        dlc = rng.randint(0, 8)
        data = b"" if rtr else bytes(rng.choice((0, 0xFF, rng.getrandbits(8))) for _ in range(dlc))
        got = timing.frame_bits(aid, ext, dlc, data, rtr)
        assert got == ref_bits(aid, ext, dlc, data, rtr), (hex(aid), ext, dlc, data.hex(), rtr)
        assert timing.frame_bits_reference(aid, ext, dlc, data, rtr) == got
        assert timing.frame_bits(aid, ext, dlc, data, rtr) == got  # the identifier's cached head
        n = 0 if rtr else dlc
        assert (67 if ext else 47) + 8 * n <= got <= timing.worst_case_bits(n, ext)


def test_fd_frame_bits_structure():
    nom, fast = timing.fd_frame_bits(0x123, False, bytes(range(64)), bitrate_switch=True)
    # arbitration phase: 17 bits + stuffing + ACK/EOF/IFS 12; data phase: ESI+DLC+512 data+33 CRC field + stuffing
    assert 29 <= nom <= 29 + 4
    assert 5 + 512 + 33 <= fast <= 5 + 512 + 33 + (517 // 4)
    total, zero = timing.fd_frame_bits(0x123, False, bytes(range(64)), bitrate_switch=False)
    assert zero == 0 and total == nom + fast
    n16, f16 = timing.fd_frame_bits(0x123, False, bytes(range(16)), bitrate_switch=True)
    assert f16 - (5 + 128) - 28 >= 0  # CRC-17 field: 4 + 17 + 6 fixed stuff + delimiter


def test_arbitration_key_order():
    k = timing.arbitration_key
    assert k(0x100, False) < k(0x100, False, True) < k(0x100 << 18, True) < k(0x101, False)
    assert k(0x000, False) < k(0x7FF, False)
    assert k((0x100 << 18) | 1, True) < k((0x100 << 18) | 1, True, True) < k((0x100 << 18) | 2, True)


# --------------------------------------------------------------------------- plugin basics
def test_entry_point_and_can_bus(hub, mkbus, monkeypatch):
    eps = [e for e in importlib.metadata.entry_points(group="can.interface") if e.name == "sim_bus"]
    assert len(eps) == 1 and eps[0].load() is SimBus
    path = hub("drives:1000000")
    a = mkbus(path, "drives")
    assert isinstance(a, SimBus) and a.bitrate == 1_000_000 and a.protocol is can.CanProtocol.CAN_20
    monkeypatch.setenv("CDPR_SIM_BUS_SOCKET", path)
    b = can.Bus(interface="sim_bus", channel="drives")
    try:
        a.send(msg(0x42, b"\x01\x02"))
        m = b.recv(5)
        assert m is not None and m.arbitration_id == 0x42 and bytes(m.data) == b"\x01\x02"
        assert m.channel == "drives" and m.is_rx and not m.is_extended_id
    finally:
        b.shutdown()


def test_receive_own_nonblocking_fileno_notifier(hub, mkbus):
    path = hub("b:500000")
    a = mkbus(path, "b", receive_own_messages=True)
    b = mkbus(path, "b")
    assert b.recv(0) is None
    assert select.select([b.fileno()], [], [], 0)[0] == []
    b.send(msg(0x10, b"own?"))  # b did not ask for its own frames
    a.send(msg(0x20, b"marker"))
    got_b = recv_n(b, 1)
    assert [m.arbitration_id for m in got_b] == [0x20] and got_b[0].is_rx
    got_a = recv_n(a, 2)
    assert [(m.arbitration_id, m.is_rx) for m in got_a] == [(0x10, True), (0x20, False)]
    # fileno is selectable
    a.send(msg(0x30, b"x"))
    assert select.select([b.fileno()], [], [], 10)[0] == [b.fileno()]
    assert b.recv(0).arbitration_id == 0x30
    # works under can.Notifier
    reader = can.BufferedReader()
    notifier = can.Notifier(b, [reader], timeout=0.05)
    try:
        a.send(msg(0x31, b"n"))
        m = reader.get_message(10)
        assert m is not None and m.arbitration_id == 0x31
    finally:
        notifier.stop()


def test_channel_checks(hub, mkbus):
    path = hub("classic:1000000", auto_create=False)
    with pytest.raises(can.CanInitializationError, match="1000000"):
        mkbus(path, "classic", bitrate=500000)
    with pytest.raises(can.CanInitializationError, match="no channel"):
        mkbus(path, "nope")
    with pytest.raises(can.CanInitializationError):
        mkbus(path + ".missing", "classic")
    a = mkbus(path, "classic", bitrate=1000000)
    with pytest.raises(can.CanOperationError, match="not CAN FD"):
        a.send(can.Message(arbitration_id=1, is_fd=True, is_extended_id=False, data=bytes(12)))


def test_can_fd_round_trip_and_bits(hub, mkbus, ctl_for):
    path = hub("fd:1000000:5000000")
    a = mkbus(path, "fd", fd=True)
    b = mkbus(path, "fd")
    assert a.protocol is can.CanProtocol.CAN_FD
    frames = [
        can.Message(
            arbitration_id=0x100 + i, is_extended_id=False, is_fd=True, bitrate_switch=bool(i % 2), data=bytes(range(n))
        )
        for i, n in enumerate((64, 12, 8, 0, 48))
    ]
    for f in frames:
        a.send(f)
    got = recv_n(b, len(frames))
    assert [(m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch) for m in got] == [
        (f.arbitration_id, bytes(f.data), True, f.bitrate_switch) for f in frames
    ]
    st = ctl_for(path).stats("fd")
    assert st["bits"] == sum(
        sum(timing.fd_frame_bits(f.arbitration_id, False, bytes(f.data), f.bitrate_switch)) for f in frames
    )
    busy = sum(
        n / 1e6 + d / 5e6
        for n, d in (timing.fd_frame_bits(f.arbitration_id, False, bytes(f.data), f.bitrate_switch) for f in frames)
    )
    assert st["busy_s"] == pytest.approx(busy, rel=1e-9)


# --------------------------------------------------------------------------- ordering, arbitration, load
SENDER = r"""
import struct, sys, can
path, n = sys.argv[1], int(sys.argv[2])
bus = can.Bus(interface="sim_bus", channel="order", socket_path=path)
try:
    for i in range(n):
        bus.send(can.Message(arbitration_id=0x100 + i % 7, is_extended_id=False,
                             data=struct.pack("<II", i, 0xA5A5A5A5)), timeout=10)
finally:
    bus.shutdown()
"""


def test_order_and_reliability_between_processes(hub_proc, mkbus, ctl_for):
    path, _ = hub_proc("order:1000000")
    r1 = mkbus(path, "order")
    r2 = mkbus(path, "order")
    n = 5000
    sender = subprocess.Popen([sys.executable, "-c", SENDER, path, str(n)])
    try:
        got1 = recv_n(r1, n, timeout=60)
        got2 = recv_n(r2, n, timeout=60)
        assert sender.wait(60) == 0
    finally:
        if sender.poll() is None:
            sender.kill()
            sender.wait()
    for got in (got1, got2):
        seq = [struct.unpack_from("<I", m.data)[0] for m in got]
        assert seq == list(range(n))
        assert all(m.arbitration_id == 0x100 + i % 7 for i, m in enumerate(got))
        ts = [m.timestamp for m in got]
        assert all(t1 > t0 for t0, t1 in zip(ts, ts[1:]))  # one bus: transmissions never overlap
    assert r1.recv(0) is None
    st = ctl_for(path).stats("order")
    assert st["frames"] == n and st["dropped"] == 0 and st["rx_overflow"] == 0


def test_arbitration_lowest_id_wins_fifo_per_node(hub, mkbus, ctl_for):
    path = hub("arb:1000000")
    ctl = ctl_for(path)
    rx = mkbus(path, "arb")
    A, B, C, D = (mkbus(path, "arb") for _ in range(4))
    ctl.hold("arb")
    A.send(msg(0x300, b"A1"))
    A.send(msg(0x050, b"A2"))  # queued behind A's 0x300: a node's own frames stay in order
    B.send(msg(0x100, b"B1"))
    C.send(msg((0x100 << 18) | 1, b"C1", ext=True))
    C.send(msg(0x200, b"C2"))
    D.send(can.Message(arbitration_id=0x100, is_extended_id=False, is_remote_frame=True, dlc=2))
    assert ctl.wait_pending("arb", 6)
    ctl.release("arb")
    got = recv_n(rx, 6)
    labels = [bytes(m.data) if not m.is_remote_frame else b"D-rtr" for m in got]
    # 0x100 data beats 0x100 RTR beats extended with base 0x100; then 0x200, 0x300, and A's 0x050 last
    assert labels == [b"B1", b"D-rtr", b"C1", b"C2", b"A1", b"A2"]
    # back-to-back after release: each frame starts when the previous one ends
    durs = [
        timing.frame_bits(m.arbitration_id, m.is_extended_id, m.dlc, bytes(m.data), m.is_remote_frame) / 1e6
        for m in got
    ]
    for i in range(1, 6):
        assert got[i].timestamp - got[i - 1].timestamp == pytest.approx(durs[i], abs=2e-6)


def test_load_matches_bit_count(hub_proc, mkbus, ctl_for):
    path, _ = hub_proc("load:1000000")
    ctl = ctl_for(path)
    tx = mkbus(path, "load")
    rx = mkbus(path, "load")
    rng = random.Random(3)
    frames = [msg(rng.getrandbits(11), bytes(rng.getrandbits(8) for _ in range(8))) for _ in range(1000)]
    t0a = time.monotonic()
    ctl.reset_stats("load")
    t0b = time.monotonic()
    for i, f in enumerate(frames):  # about 2000 frames/s, roughly 25 % load
        if i % 20 == 0:
            time.sleep(0.01)
        tx.send(f)
    got = recv_n(rx, 1000, timeout=60)
    t1a = time.monotonic()
    st = ctl.stats("load")
    t1b = time.monotonic()
    assert len(got) == 1000
    bits = sum(ref_bits(f.arbitration_id, False, 8, bytes(f.data)) for f in frames)
    assert 1000 * 111 <= bits <= 1000 * 135
    assert st["frames"] == 1000 and st["bits"] == bits
    busy = bits / 1e6
    assert st["busy_s"] == pytest.approx(busy, rel=1e-9)
    # the hub's elapsed time lies between our inner and outer wall-clock measurement of the same interval
    assert busy / (t1b - t0a) * 0.999 <= st["load"] <= busy / (t1a - t0b) * 1.001
    assert st["load"] == pytest.approx(busy / st["elapsed_s"], rel=1e-9)
    assert 0 < st["load_window"] <= 1.0


def test_instant_mode_accounts_bus_time(hub, mkbus, ctl_for):
    path = hub("lock:250000", mode="instant")
    tx, rx = mkbus(path, "lock"), mkbus(path, "lock")
    frames = [msg(0x200 + i, struct.pack("<Q", i * 0x0101)) for i in range(300)]
    for f in frames:
        tx.send(f)
    got = recv_n(rx, 300)
    assert [bytes(m.data) for m in got] == [bytes(f.data) for f in frames]
    st = ctl_for(path).stats("lock")
    assert st["bits"] == sum(ref_bits(f.arbitration_id, False, 8, bytes(f.data)) for f in frames)
    assert st["busy_s"] == pytest.approx(st["bits"] / 250000, rel=1e-9)


def test_worst_case_stuffing_mode(hub, mkbus, ctl_for):
    path = hub("w:1000000", stuffing="worst")
    tx, rx = mkbus(path, "w"), mkbus(path, "w")
    for n in (0, 4, 8):
        tx.send(msg(0x1, bytes(n)))
    assert len(recv_n(rx, 3)) == 3
    assert ctl_for(path).stats("w")["bits"] == 55 + 95 + 135


# --------------------------------------------------------------------------- faults
def seqs(frames):
    return [struct.unpack_from("<H", m.data)[0] for m in frames]


def test_drop_next_n_and_by_id(hub, mkbus, ctl_for):
    path = hub("f:1000000")
    ctl = ctl_for(path)
    tx, rx = mkbus(path, "f"), mkbus(path, "f")
    ctl.drop("f", count=3)
    for i in range(10):
        tx.send(msg(0x10, struct.pack("<H", i)))
    assert seqs(recv_n(rx, 7)) == list(range(3, 10))
    assert ctl.stats("f")["dropped"] == 3
    ctl.drop("f", probability=1.0, arbitration_id=0x10)
    for i in range(20):
        tx.send(msg(0x10 if i % 2 == 0 else 0x20, struct.pack("<H", i)))
    tx.send(msg(0x7FF, struct.pack("<H", 999)))
    got = recv_n(rx, 11)
    assert [m.arbitration_id for m in got] == [0x20] * 10 + [0x7FF]
    assert seqs(got) == list(range(1, 20, 2)) + [999]
    assert ctl.stats("f")["dropped"] == 13
    ctl.clear_faults("f")
    tx.send(msg(0x10, struct.pack("<H", 5)))
    assert seqs(recv_n(rx, 1)) == [5]


def test_drop_with_probability_is_seeded(hub, mkbus, ctl_for):
    path = hub("p:1000000")
    ctl = ctl_for(path)
    tx, rx = mkbus(path, "p"), mkbus(path, "p")
    kept = []
    for _ in range(2):
        ctl.drop("p", probability=0.5, seed=42, arbitration_id=0x10)
        for i in range(400):
            tx.send(msg(0x10, struct.pack("<H", i)))
        tx.send(msg(0x7FF, struct.pack("<H", 9999)))  # marker, another id: never dropped
        got = []
        while not got or seqs(got[-1:]) != [9999]:
            m = rx.recv(10)
            assert m is not None
            got.append(m)
        ctl.clear_faults("p")
        kept.append(seqs(got[:-1]))
    assert 0 < len(kept[0]) < 400 and kept[0] == sorted(kept[0])
    assert kept[0] == kept[1]  # same seed -> same frames dropped
    assert ctl.stats("p")["dropped"] == 2 * (400 - len(kept[0]))


def test_delay_lets_later_frames_overtake(hub, mkbus, ctl_for):
    path = hub("d:1000000")
    ctl = ctl_for(path)
    tx, rx = mkbus(path, "d"), mkbus(path, "d")
    ctl.hold("d")
    tx.send(msg(0x10, b"X"))
    tx.send(msg(0x20, b"Y"))
    assert ctl.wait_pending("d", 2)
    ctl.delay("d", ms=50, arbitration_id=0x10)
    ctl.release("d")
    got = recv_n(rx, 2)
    assert [bytes(m.data) for m in got] == [b"Y", b"X"]
    dur_y = timing.frame_bits(0x20, False, 1, b"Y") / 1e6
    # X ended at t, Y at t + dur_y, X delivered at t + 50 ms (hub clock arithmetic, not a wall-clock check)
    assert got[1].timestamp - got[0].timestamp == pytest.approx(0.050 - dur_y, abs=2e-6)
    assert ctl.stats("d")["delayed"] == 1
    ctl.hold("d")
    for i in range(3):
        tx.send(msg(0x30, struct.pack("<H", i)))
    assert ctl.wait_pending("d", 3)
    ctl.delay("d", ms=20, count=1)  # only the next frame
    ctl.release("d")
    assert seqs(recv_n(rx, 3)) == [1, 2, 0]
    assert ctl.stats("d")["delayed"] == 2


def test_error_frame_injection(hub, mkbus, ctl_for):
    path = hub("e:1000000")
    ctl = ctl_for(path)
    a, b = mkbus(path, "e"), mkbus(path, "e")
    a.send(msg(0x10, b"1"))
    got = recv_n(b, 1)
    ctl.inject_error("e", count=2)
    a.send(msg(0x11, b"2"))  # sent after the injection was acknowledged: the error frames come first
    got += recv_n(b, 3)
    assert [m.is_error_frame for m in got] == [False, True, True, False]
    for m in got[1:3]:
        assert m.arbitration_id == CAN_ERR_PROT and m.data[2] == CAN_ERR_PROT_STUFF
    assert [m.is_error_frame for m in recv_n(a, 2)] == [True, True]  # every node sees error frames
    st = ctl.stats("e")
    assert st["error_frames"] == 2 and st["bits"] == 2 * timing.ERROR_FRAME_BITS + timing.frame_bits(
        0x10, False, 1, b"1"
    ) + timing.frame_bits(0x11, False, 1, b"2")
    assert b.state is can.BusState.ACTIVE


def test_bus_off_and_recovery(hub, mkbus, ctl_for):
    path = hub("bo:1000000")
    ctl = ctl_for(path)
    a, b, c = mkbus(path, "bo"), mkbus(path, "bo"), mkbus(path, "bo")
    ctl.bus_off("bo")
    for bus in (a, b):
        m = bus.recv(10)
        assert m is not None and m.is_error_frame and m.arbitration_id & CAN_ERR_BUSOFF
    assert a.state is can.BusState.ERROR and ctl.channel_state("bo") == "bus_off"
    with pytest.raises(can.CanOperationError, match="bus-off"):
        a.send(msg(0x1, b"lost"))
    c._state = can.BusState.ACTIVE  # a node that has not read the error frame yet: its frame is rejected
    c.send(msg(0x2, b"lost"))
    deadline = time.monotonic() + 10
    while ctl.stats("bo")["rejected"] < 1 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert ctl.stats("bo")["rejected"] == 1
    ctl.recover("bo")
    m = b.recv(10)
    assert m.is_error_frame and m.arbitration_id == CAN_ERR_RESTARTED  # bus-off frame was read above
    assert b.state is can.BusState.ACTIVE
    assert a.state is can.BusState.ACTIVE  # asks the hub
    a.send(msg(0x3, b"back"))
    assert bytes(recv_n(b, 1)[0].data) == b"back"
    # automatic recovery (restart-ms)
    ctl.bus_off("bo", recover_after_ms=30)
    got = recv_n(b, 2)
    assert [m.arbitration_id for m in got] == [CAN_ERR_BUSOFF, CAN_ERR_RESTARTED]
    assert ctl.channel_state("bo") == "active"


def test_tx_queue_full_raises_and_loses_nothing(hub, mkbus, ctl_for):
    path = hub("q:1000000", tx_queue_len=8)
    ctl = ctl_for(path)
    tx, rx = mkbus(path, "q"), mkbus(path, "q")
    ctl.hold("q")
    sent = 0
    with pytest.raises(can.CanOperationError, match="TX queue full"):
        for i in range(200_000):
            tx.send(msg(0x10, struct.pack("<I", i)), timeout=0.05)
            sent += 1
    assert sent >= 8
    ctl.release("q")
    got = recv_n(rx, sent, timeout=60)
    assert [struct.unpack_from("<I", m.data)[0] for m in got] == list(range(sent))
    assert rx.recv(0.2) is None


# --------------------------------------------------------------------------- robustness
def test_hub_killed_client_raises_instead_of_hanging(hub_proc, mkbus):
    path, proc = hub_proc("k:1000000")
    bus = mkbus(path, "k")
    bus.send(msg(1, b"ok"))
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    with pytest.raises(can.CanOperationError, match="hub connection lost"):
        for _ in range(10):  # the first send after the peer died may still be accepted by the kernel
            bus.send(msg(1, b"x"), timeout=0.5)
    with pytest.raises(can.CanOperationError, match="hub"):
        bus.recv(1.0)


def test_hub_process_stops_cleanly(hub_proc, tmp_path):
    path, proc = hub_proc("c:125000", name="clean.sock")
    assert os.path.exists(path)
    t0 = time.monotonic()
    # SIGTERM -> exit 0; a generous bound before SIGKILL: on a loaded machine the 5 s default can run out
    rc = stop_hub_process(proc, timeout=15.0)
    assert rc == 0, f"hub exit code {rc} after {time.monotonic() - t0:.1f} s (-9: killed, SIGTERM not honoured)"
    assert not os.path.exists(path)
    with pytest.raises(RuntimeError, match="NAME:BITRATE"):
        start_hub_process(str(tmp_path / "bad.sock"), extra_args=["--bus", "bad"])


def test_malformed_datagrams_are_counted_and_dropped(hub, mkbus, ctl_for):
    path = hub("m:1000000")
    ctl = ctl_for(path)
    rx = mkbus(path, "m")
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    raw2 = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        raw.settimeout(5)
        raw.connect(path)
        raw.send(pack_json(T_HELLO, {"role": "bus", "channel": "m"}))
        reply = raw.recv(4096)
        assert reply[0] == T_HELLO_REPLY
        cid = 0
        bad = [
            b"\x01",  # too short
            b"\x99garbage",  # unknown type
            HDR.pack(T_FRAME, 0, cid + 1, 0x10, 0.0, 1) + b"x",  # wrong channel id
            HDR.pack(T_FRAME, 0, cid, 0x10, 0.0, 9) + bytes(9),  # classic DLC 9
            HDR.pack(T_FRAME, 0, cid, 0x10, 0.0, 4) + bytes(3),  # DLC / length mismatch
            HDR.pack(T_FRAME, 0, cid, 0x800, 0.0, 0),  # 12-bit standard id
            HDR.pack(T_FRAME, 0x80, cid, 0x10, 0.0, 0),  # unknown flag
            HDR.pack(T_FRAME, F_ECHO, cid, 0x10, 0.0, 0),  # echo flag from a client
            HDR.pack(T_FRAME, F_FD, cid, 0x10, 0.0, 9) + bytes(9),  # invalid FD length
            HDR.pack(T_FRAME, 0, cid, 0x10, 0.0, 8) + bytes(200),  # oversized
            pack_json(T_CMD, {"cmd": "ping"}),  # command on a bus connection
            pack_json(T_HELLO, {"role": "bus", "channel": "m"}),  # second HELLO
        ]
        for d in bad:
            raw.send(d)
        raw.send(HDR.pack(T_FRAME, 0, cid, 0x10, 0.0, 2) + b"ok")  # a valid frame still gets through
        raw2.settimeout(5)
        raw2.connect(path)
        raw2.send(b"\x10{not json")  # bad HELLO
        assert raw2.recv(4096)[0] == T_HELLO_REPLY
        got = recv_n(rx, 1)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x10, b"ok")]
        assert ctl.malformed() == len(bad) + 1
        with pytest.raises(HubError):
            ctl.request("no_such_command")
        # the hub still serves everyone
        a = mkbus(path, "m")
        a.send(msg(0x11, b"fine"))
        assert bytes(recv_n(rx, 1)[0].data) == b"fine"
    finally:
        raw.close()
        raw2.close()


def test_send_batch_is_one_datagram_queued_like_separate_sends(hub, mkbus, ctl_for):
    """SimBus.send_batch (wire FRAMES): the frames keep their order behind each other (a node's own frames),
    arbitrate against other nodes one by one, and take back-to-back bus time as if sent one by one."""
    path = hub("bt:1000000")
    ctl = ctl_for(path)
    rx = mkbus(path, "bt")
    A, B = mkbus(path, "bt"), mkbus(path, "bt")
    ctl.hold("bt")
    A.send_batch(
        [
            msg(0x300, b"A1"),
            msg(0x050, b"A2"),
            can.Message(arbitration_id=0x120, is_extended_id=False, is_remote_frame=True, dlc=3),
            msg(0x080),
        ]
    )
    B.send(msg(0x100, b"B1"))
    assert ctl.wait_pending("bt", 5)
    ctl.release("bt")
    got = recv_n(rx, 5)
    labels = [bytes(m.data) if not m.is_remote_frame else b"rtr" for m in got]
    assert labels == [b"B1", b"A1", b"A2", b"rtr", b""]  # B's 0x100 beats A's head 0x300; A in order
    assert got[3].is_remote_frame and got[3].dlc == 3 and got[4].arbitration_id == 0x080
    durs = [
        timing.frame_bits(m.arbitration_id, m.is_extended_id, m.dlc, bytes(m.data), m.is_remote_frame) / 1e6
        for m in got
    ]
    for i in range(1, 5):
        assert got[i].timestamp - got[i - 1].timestamp == pytest.approx(durs[i], abs=2e-6)
    # a batch larger than one hub read is split, nothing lost, order kept
    many = [msg(0x200 + k, bytes([k % 256]) * 8) for k in range(70)]
    A.send_batch(many)
    got = recv_n(rx, 70)
    assert [m.arbitration_id for m in got] == [0x200 + k for k in range(70)]
    assert ctl.malformed() == 0


def _recording_bus(fd=False):
    """A SimBus with no hub behind it whose datagrams are recorded instead of sent."""
    b = SimBus.__new__(SimBus)
    b.fd, b._cid, b._closed, b._state, b.channel = fd, 7, False, BusState.ACTIVE, "rec"
    b.sent = []
    b._send_pkt = lambda pkt, timeout: b.sent.append(bytes(pkt))
    return b


def test_cyclic_batch_sends_what_send_batch_sends_with_the_present_data():
    """SimBus.cyclic_batch encodes once and refreshes the payloads in place: every send is byte for byte the
    datagram(s) send_batch makes of the same messages at that moment, also split over several datagrams, with
    a remote frame and an empty SYNC among them, and after a payload changes length (re-encoded)."""
    a, b = _recording_bus(), _recording_bus()
    rpdo = [can.Message(arbitration_id=0x201 + k, is_extended_id=False, data=bytearray(4)) for k in range(2)]
    rtr = can.Message(arbitration_id=0x120, is_extended_id=False, is_remote_frame=True, dlc=3)
    sync = can.Message(arbitration_id=0x080, is_extended_id=False, data=b"")
    msgs = rpdo + [rtr, sync]
    batch = a.cyclic_batch(msgs)
    rng = random.Random(3)
    for _ in range(5):
        for m in rpdo:
            struct.pack_into("<Hh", m.data, 0, rng.randrange(65536), rng.randrange(-32768, 32768))
        batch.send(0.0)
        b.send_batch(msgs, 0.0)
        assert a.sent == b.sent and len(a.sent) == 1 and a.sent[0][0] == T_FRAMES
        a.sent.clear(), b.sent.clear()
    rpdo[1].data = bytearray(b"\x01\x02\x03\x04\x05\x06")  # a changed length: encoded afresh
    batch.send(0.0)
    b.send_batch(msgs, 0.0)
    assert a.sent == b.sent
    a.sent.clear(), b.sent.clear()
    many = [can.Message(arbitration_id=0x300 + k, is_extended_id=False, data=bytearray(8)) for k in range(70)]
    big = a.cyclic_batch(many)
    for k, m in enumerate(many):
        m.data[:] = bytes([k]) * 8
    big.send(0.0)
    b.send_batch(many, 0.0)
    assert a.sent == b.sent and len(a.sent) > 1
    a._closed = True
    with pytest.raises(can.CanOperationError, match="shut down"):
        batch.send(0.0)


def test_cyclic_batch_through_the_hub_delivers_each_cycles_data(hub, mkbus):
    path = hub("cb:1000000")
    rx, tx = mkbus(path, "cb"), mkbus(path, "cb")
    m1 = can.Message(arbitration_id=0x201, is_extended_id=False, data=bytearray(4))
    sync = can.Message(arbitration_id=0x080, is_extended_id=False, data=b"")
    batch = tx.cyclic_batch([m1, sync])
    for k in range(3):
        struct.pack_into("<Hh", m1.data, 0, 0x0F, 100 * k - 100)
        batch.send(0.0)
    got = recv_n(rx, 6)
    assert [m.arbitration_id for m in got] == [0x201, 0x080] * 3
    assert [struct.unpack("<Hh", bytes(m.data))[1] for m in got[::2]] == [-100, 0, 100]


def _read_all(read, n, timeout=5.0):
    out, end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        r = read()
        if r is not None:
            out.append(r)
    return out


def test_raw_reader_gives_plain_frames_as_tuples_and_every_other_frame_as_the_message_recv_gives(hub, mkbus, ctl_for):
    """SimBus.raw_reader (the loop's drain): a classic standard-id data frame from another node comes as
    (id, data, timestamp), equal to what recv() makes of it on a second node; remote, extended, FD, error and
    echoed frames come as python-can Messages, as recv() makes them; nothing waiting is None, at once."""
    path = hub("rr:1000000:2000000")
    ctl = ctl_for(path)
    raw_bus = mkbus(path, "rr", receive_own_messages=True, fd=True)
    ref = mkbus(path, "rr", fd=True)
    tx = mkbus(path, "rr", fd=True)
    read = raw_bus.raw_reader()
    t0 = time.monotonic()
    assert read() is None and time.monotonic() - t0 < 2.0  # does not wait for a frame (bounds a hang only)
    sent = [
        msg(0x181, b"\x37\x02\x10\x00\x00\x00"),
        msg(0x080),
        msg(0x1ABCDE, b"ext", ext=True),
        can.Message(arbitration_id=0x120, is_extended_id=False, is_remote_frame=True, dlc=3),
        can.Message(arbitration_id=0x300, is_extended_id=False, is_fd=True, data=bytes(range(12))),
    ]
    for m in sent:
        tx.send(m)
    ctl.inject_error("rr", error_class=0x008)
    raw_bus.send(msg(0x222, b"own"))  # echoed back: is_rx False, a Message
    got = _read_all(read, 7)
    want = recv_n(ref, 6)  # ref does not receive raw_bus' own frame
    assert len(got) == 7
    echo = [g for g in got if not isinstance(g, tuple) and not g.is_rx]
    assert len(echo) == 1 and echo[0].arbitration_id == 0x222 and bytes(echo[0].data) == b"own"
    got = [g for g in got if g is not echo[0]]
    plain = [not (w.is_extended_id or w.is_remote_frame or w.is_error_frame or w.is_fd) for w in want]
    assert [type(g) is tuple for g in got] == plain and sum(plain) == 2  # 0x181 and the SYNC
    for g, w in zip(got, want):
        if type(g) is tuple:
            aid, data, ts = g
            assert (aid, bytes(data), ts) == (w.arbitration_id, bytes(w.data), w.timestamp)
            assert not (w.is_extended_id or w.is_remote_frame or w.is_error_frame or w.is_fd)
        else:
            for slot in (
                "arbitration_id",
                "is_extended_id",
                "is_remote_frame",
                "is_error_frame",
                "is_fd",
                "dlc",
                "timestamp",
            ):
                assert getattr(g, slot) == getattr(w, slot), slot
            assert bytes(g.data) == bytes(w.data)
    assert read() is None
    raw_bus.shutdown()
    with pytest.raises(can.CanOperationError, match="shut down"):
        read()


def test_router_raw_path_leaves_the_consumers_as_the_message_path_does(hub, mkbus):
    """The same frames, drained by FrameRouter from sim_bus (raw tuples) and handed one by one as Messages to
    the consumers' handle(): the same drive and load-cell state and counters, including wrong-DLC, unknown-id
    and garbage frames."""

    rig = make_rig("cia402", plan="single", lc_bus="drives_a")
    path = hub("drives_a:1000000")
    bus, tx = mkbus(path, "drives_a"), mkbus(path, "drives_a")
    frames = [
        msg(0x50, struct.pack("<4h", 100, -20, 3, 4)),
        msg(0x181, struct.pack("<Hi", 0x0237, 1000)),
        msg(0x182, struct.pack("<Hi", 0x0208, -77)),
        msg(0x281, struct.pack("<ih", 12345, -6)),
        msg(0x181, bytes(5)),
        msg(0x50, bytes(3)),
        msg(0x333, b"x"),
        msg(0x701, b"\x05"),
        msg(0x081, struct.pack("<HB5s", 0x2310, 1, b"vend!")),
        msg(0x182, struct.pack("<Hi", 0x0237, 5)),
    ]
    a_drv, a_lc = Cia402Drives(rig), LoadCells(rig)
    router = FrameRouter({"drives_a": bus}, [a_drv, a_lc])
    b_drv, b_lc = Cia402Drives(rig), LoadCells(rig)
    for m in frames:
        tx.send(m)
    n, end = 0, time.monotonic() + 5
    while n < len(frames) and time.monotonic() < end:
        n += router.drain(2.5)
    assert n == len(frames)
    owner = {i: c for c in (b_drv, b_lc) for i in c.rx_ids()["drives_a"]}
    for m in frames:
        if m.arbitration_id in owner:
            owner[m.arbitration_id].handle("drives_a", m, 2.5)
    for attr in ("omega", "position", "torque_actual", "status", "error", "enabled", "fault", "last_rx"):
        assert np.array_equal(getattr(a_drv, attr), getattr(b_drv, attr), equal_nan=attr != "enabled"), attr
    assert a_drv.nmt_state == b_drv.nmt_state and a_drv.last_emcy == b_drv.last_emcy
    assert np.array_equal(a_lc.tension, b_lc.tension) and np.array_equal(a_lc.last_rx, b_lc.last_rx)
    assert a_lc.counters == b_lc.counters and a_lc.counters["bad_dlc"] == 1
    assert a_drv.counters == b_drv.counters and a_drv.counters["bad_dlc"] == 1 and a_drv.counters["emcy"] == 1
    assert router.counters["drives_a"]["unclaimed"] == 1 and router.counters["drives_a"]["rx"] == len(frames)


def test_router_polls_the_buses_with_a_descriptor_and_reads_the_others_every_time(tmp_path, mkbus):
    """FrameRouter.drain asks every bus with a file descriptor (sim_bus) "anything waiting?" with one poll and
    reads only those; a bus without one (python-can's virtual) is read every time; a hub that went away shows
    as a receive failure on its buses, counted each drain, not as silence."""

    class Sink:
        def __init__(self):
            self.got = []

        def rx_ids(self):
            return {"a": [0x10], "b": [0x20], "v": [0x30]}

        def handle(self, bus, m, t):
            self.got.append((bus, m.arbitration_id, bytes(m.data)))
            return True

    v, tv = can.Bus(interface="virtual", channel="pv"), can.Bus(interface="virtual", channel="pv")
    h = Hub(str(tmp_path / "p.sock"), ("a:1000000", "b:1000000")).start()
    try:
        a, b = mkbus(h.socket_path, "a"), mkbus(h.socket_path, "b")
        ta, tb = mkbus(h.socket_path, "a"), mkbus(h.socket_path, "b")
        sink = Sink()
        router = FrameRouter({"a": a, "b": b, "v": v}, [sink])
        assert sorted(router._by_fd) == sorted([a.fileno(), b.fileno()]) and len(router._unpolled) == 1
        assert router.drain(0.0) == 0
        tb.send(msg(0x20, b"b1"))
        tv.send(msg(0x30, b"v1"))
        ta.send(msg(0x10, b"a1"))
        ta.send(msg(0x10, b"a2"))
        n, end = 0, time.monotonic() + 5
        while n < 4 and time.monotonic() < end:
            n += router.drain(0.0)
        assert n == 4 and sorted(sink.got) == [
            ("a", 0x10, b"a1"),
            ("a", 0x10, b"a2"),
            ("b", 0x20, b"b1"),
            ("v", 0x30, b"v1"),
        ]
        assert router.drain(0.0) == 0 and all(c["recv_fail"] == 0 for c in router.counters.values())
        h.stop()
        end = time.monotonic() + 5
        while router.counters["a"]["recv_fail"] < 2 and time.monotonic() < end:
            router.drain(0.0)
        assert router.counters["a"]["recv_fail"] >= 2 and router.counters["b"]["recv_fail"] >= 2
        assert router.counters["v"]["recv_fail"] == 0
    finally:
        h.stop()
        v.shutdown()
        tv.shutdown()


def test_malformed_batches_are_counted_and_the_good_records_before_them_kept(hub, mkbus, ctl_for):
    path = hub("mb:1000000")
    ctl = ctl_for(path)
    rx = mkbus(path, "mb")
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        raw.settimeout(5)
        raw.connect(path)
        raw.send(pack_json(T_HELLO, {"role": "bus", "channel": "mb"}))
        assert raw.recv(4096)[0] == T_HELLO_REPLY
        cid = 0
        good = HDR.pack(T_FRAME, 0, cid, 0x10, 0.0, 2) + b"ok"
        bad = [
            bytes((T_FRAMES,)),  # no count
            bytes((T_FRAMES, 0)),  # zero records
            bytes((T_FRAMES, MAX_BATCH + 1)) + good * (MAX_BATCH + 1),  # too many records
            bytes((T_FRAMES, 2)) + good,  # fewer records than counted
            bytes((T_FRAMES, 1)) + good + b"x",  # trailing byte
            bytes((T_FRAMES, 2)) + good + HDR.pack(T_FRAME, 0, cid, 0x800, 0.0, 0),  # 2nd: 12-bit id
            bytes((T_FRAMES, 1)) + HDR.pack(T_HELLO, 0, cid, 0x10, 0.0, 0),  # record not a FRAME
        ]
        for d in bad:
            raw.send(d)
        raw.send(bytes((T_FRAMES, 2)) + good + HDR.pack(T_FRAME, 0, cid, 0x11, 0.0, 1) + b"!")
        got = recv_n(rx, 5)
        # the good records in front of a bad one went out: 3 from the bad batches, then the 2 of the last
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x10, b"ok")] * 4 + [(0x11, b"!")]
        assert ctl.malformed() == len(bad)
        assert recv_n(rx, 1, timeout=0.3) == []
    finally:
        raw.close()


# --------------------------------------------------------------------------- in-process nodes (Hub.local_bus)
class _EchoNode:
    """A node of the hub's loop: answers every frame on its local bus with id + 1 and the same data, sends what
    the test puts in ``to_send`` on its next poll, and polls itself every 2 ms."""

    def __init__(self, hub, channel, own=False):
        self.bus = hub.local_bus(channel, receive_own_messages=own)
        self.bus.handler = self.hub_frames
        self.got = []
        self.to_send = []
        self.polls = 0
        self.fail = False

    def hub_frames(self, frames):
        if self.fail:
            raise RuntimeError("node broke")
        self.got.extend(frames)
        self.bus.send_batch(
            [
                msg(f.arbitration_id + 1, bytes(f.data))
                for f in frames
                if f.is_rx and not f.is_error_frame and f.arbitration_id < 0x700
            ]
        )

    def hub_poll(self, now):
        self.polls += 1
        while self.to_send:
            self.bus.send(self.to_send.pop(0))
        return now + 0.002


def _wait(cond, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def test_local_bus_node_runs_in_the_hub_loop_with_bus_time(tmp_path, mkbus, ctl_for):
    """A node's local bus is a client of the channel like a socket client: it receives every frame at the end
    of its bit time (the attributes of a python-can Message), and its answers take their own bit time after."""
    h = Hub(str(tmp_path / "l.sock"), ["loc:1000000"])
    node = _EchoNode(h, "loc")
    h.attach_node(node)
    h.start()
    try:
        a = mkbus(h.socket_path, "loc")
        sent = [msg(0x100 + 2 * i, bytes([i] * (i % 9))) for i in range(20)]
        for m in sent:
            a.send(m)
        got = recv_n(a, 20)
        assert [m.arbitration_id for m in got] == [m.arbitration_id + 1 for m in sent]
        assert [bytes(m.data) for m in got] == [bytes(m.data) for m in sent]
        assert _wait(lambda: len(node.got) == 20)
        f = node.got[3]
        assert (f.arbitration_id, bytes(f.data), f.dlc, f.channel) == (0x106, bytes([3] * 3), 3, "loc")
        assert f.is_rx and not f.is_extended_id and not f.is_remote_frame and not f.is_error_frame
        # each answer starts once its request has been delivered and lasts its own bit time
        for req, ans in zip(node.got, got):
            bits = timing.frame_bits(ans.arbitration_id, False, ans.dlc, bytes(ans.data))
            assert ans.timestamp - req.timestamp >= bits / 1e6 - 1e-6
        assert node.polls > 0
        st = ctl_for(h.socket_path).stats("loc")
        assert st["frames"] == 40 and st["clients"] == 2
    finally:
        h.stop()


def test_local_bus_arbitrates_against_socket_clients_and_obeys_bus_off(tmp_path, mkbus, ctl_for):
    h = Hub(str(tmp_path / "l.sock"), ["loc:1000000"])
    node = _EchoNode(h, "loc")
    node.bus.handler = lambda frames: node.got.extend(frames)  # listen only
    h.attach_node(node)
    h.start()
    try:
        ctl = ctl_for(h.socket_path)
        a, rx = mkbus(h.socket_path, "loc"), mkbus(h.socket_path, "loc")
        ctl.hold("loc")
        a.send(msg(0x300, b"A"))
        node.to_send += [msg(0x050, b"L1"), msg(0x400, b"L2")]
        assert ctl.wait_pending("loc", 3)
        ctl.release("loc")
        got = recv_n(rx, 3)
        assert [bytes(m.data) for m in got] == [b"L1", b"A", b"L2"]  # lowest id first, then the rest
        ctl.bus_off("loc")
        node.to_send.append(msg(0x051, b"X"))
        assert _wait(lambda: not node.to_send)
        assert _wait(lambda: ctl.stats("loc")["rejected"] >= 1)
        ctl.recover("loc")
        # refused before anything is queued (so calling it from this thread is safe)
        with pytest.raises(can.CanError, match="not CAN FD"):
            node.bus.send(can.Message(arbitration_id=1, data=bytes(12), is_fd=True))
        with pytest.raises(can.CanError, match="out of range"):
            node.bus.send(can.Message(arbitration_id=0x800, is_extended_id=False))
        node.bus.shutdown()
        with pytest.raises(can.CanError, match="shut down"):
            node.bus.send(msg(0x10))
        assert ctl.stats("loc")["clients"] == 2
    finally:
        h.stop()


def test_a_failing_node_is_detached_and_the_hub_goes_on(tmp_path, mkbus, capfd):
    h = Hub(str(tmp_path / "l.sock"), ["loc:1000000"])
    node = _EchoNode(h, "loc")
    node.fail = True
    h.attach_node(node)
    h.start()
    try:
        a, rx = mkbus(h.socket_path, "loc"), mkbus(h.socket_path, "loc")
        a.send(msg(0x100, b"1"))
        assert _wait(lambda: node not in h._nodes)
        a.send(msg(0x102, b"2"))
        got = recv_n(rx, 2)
        assert [m.arbitration_id for m in got] == [0x100, 0x102]  # no answers, but the bus serves on
        assert "failed and is detached: RuntimeError: node broke" in capfd.readouterr().err
    finally:
        h.stop()


def test_received_message_equals_python_cans_constructor_slot_by_slot():
    """The plugin builds received Messages slot by slot (cheaper than the keyword call); for every flag
    combination and payload it is the Message the constructor makes, and it sets every slot python-can has."""

    slots = [s for s in can.Message.__slots__ if s != "__weakref__"]
    names = ("F_EXT", "F_RTR", "F_ERR", "F_FD", "F_ECHO", "F_BRS", "F_ESI")
    bits = [getattr(wire, n) for n in names]
    n_checked = 0
    for combo in itertools.product((0, 1), repeat=len(bits)):
        flags = sum(b for b, on in zip(bits, combo) if on)
        for payload in (b"", b"\x01", bytes(range(8)), bytes(range(64))):
            dgram = bytes(wire.HDR_SIZE) + payload
            dlc = 3 if flags & wire.F_RTR else len(payload)
            got = received_message(12.5, 0x1234, flags, dlc, dgram, "drives_a")
            want = can.Message(
                timestamp=12.5,
                arbitration_id=0x1234,
                is_extended_id=bool(flags & wire.F_EXT),
                is_remote_frame=bool(flags & wire.F_RTR),
                is_error_frame=bool(flags & wire.F_ERR),
                channel="drives_a",
                dlc=dlc,
                data=payload,
                is_fd=bool(flags & wire.F_FD),
                is_rx=not (flags & wire.F_ECHO),
                bitrate_switch=bool(flags & wire.F_BRS),
                error_state_indicator=bool(flags & wire.F_ESI),
            )
            for s in slots:
                a, b = getattr(got, s), getattr(want, s)
                assert a == b and type(a) is type(b), (s, names, combo, payload, a, b)
            assert got.equals(want, timestamp_delta=None)
            n_checked += 1
    assert n_checked == 2 ** len(bits) * 4


def test_fd_payload_between_fd_lengths_padded_as_hardware_does(hub, mkbus, ctl_for):
    """An FD frame of 10 (13, 33, 63) data bytes goes on the bus padded with zero bytes to the next FD length
    (12, 16, 48, 64), as a controller does: delivered, timed and counted at that length; also from a cyclic
    batch, whose padding stays zero while the data change."""
    path = hub("fd:1000000:2000000")
    a, b = mkbus(path, "fd", fd=True), mkbus(path, "fd")
    sizes = {10: 12, 13: 16, 33: 48, 63: 64, 8: 8, 12: 12}
    frames = [msg(0x100 + n, bytes(range(1, n + 1)), is_fd=True, bitrate_switch=True) for n in sizes]
    for f in frames:
        a.send(f)
    got = recv_n(b, len(frames))
    assert [(m.arbitration_id, len(m.data)) for m in got] == [(0x100 + n, p) for n, p in sizes.items()]
    for f, m in zip(frames, got):
        n = len(f.data)
        assert m.is_fd and m.bitrate_switch and bytes(m.data) == bytes(f.data) + bytes(len(m.data) - n)
    st = ctl_for(path).stats("fd")
    assert st["frames"] == st["fd_frames"] == len(frames) and st["dropped"] == st["rejected"] == 0
    padded = [bytes(m.data) for m in got]
    bits = [timing.fd_frame_bits(m.arbitration_id, False, d, True) for m, d in zip(got, padded)]
    assert st["bits"] == sum(n + d for n, d in bits)
    assert st["busy_s"] == pytest.approx(sum(n / 1e6 + d / 2e6 for n, d in bits), rel=1e-9)
    assert wire.message_fields(frames[0])[1:] == (12, bytes(frames[0].data) + bytes(2))
    m10 = msg(0x201, bytearray(10), is_fd=True, bitrate_switch=True)
    batch = a.cyclic_batch([m10, msg(0x080, b"", is_fd=True, bitrate_switch=True)])
    for k in range(3):
        m10.data[:] = bytes([k + 1]) * 10
        batch.send(0.0)
    got = recv_n(b, 6)
    assert [(m.arbitration_id, bytes(m.data)) for m in got[::2]] == [
        (0x201, bytes([k + 1]) * 10 + b"\0\0") for k in range(3)
    ]
    assert [len(m.data) for m in got[1::2]] == [0, 0, 0]


def test_fd_mismatch_with_the_channel_is_refused(hub, mkbus):
    """fd=False on a CAN FD channel and fd=True on a classic one are refused at open, as a bitrate mismatch is;
    fd not given takes the channel as it is."""
    path = hub("fd:1000000:5000000", "classic:1000000", auto_create=False)
    with pytest.raises(can.CanInitializationError, match="is a CAN FD bus"):
        mkbus(path, "fd", fd=False)
    with pytest.raises(can.CanInitializationError, match="is a CAN FD bus"):
        mkbus(path, "fd", fd="false")  # as a can.rc file writes it
    with pytest.raises(can.CanInitializationError, match="not a CAN FD bus"):
        mkbus(path, "classic", fd=True)
    assert mkbus(path, "fd").protocol is can.CanProtocol.CAN_FD
    assert mkbus(path, "fd", fd=True).protocol is can.CanProtocol.CAN_FD
    assert mkbus(path, "classic", fd=False).protocol is can.CanProtocol.CAN_20
