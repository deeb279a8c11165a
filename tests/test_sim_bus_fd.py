"""The CAN FD edges of sim_bus where a simulated bus could differ from a real one: a payload between two FD
lengths from an in-process node (padded as a controller pads it, not dropped), a classic client on an FD bus
(refused, whichever way the channel came to be), and the data-phase bitrate of an FD bus whose rig table gives
none (the nominal one, in the hub as in the bus budget). Unit style: an in-process hub, a few frames each."""

from __future__ import annotations

import copy
import time
from types import SimpleNamespace

import can
import pytest

from cdpr_rt.config import load_rig
from drivers import budget as bud
from sim_bus import timing
from sim_bus.control import HubControl
from sim_bus.hub import Hub
from sim_bus.sim_robot import rig_bus_specs
from tests.conftest import CONFIG


def _recv_n(bus, n, timeout=10.0):
    out, end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        m = bus.recv(0.2)
        if m is not None and not m.is_error_frame:
            out.append(m)
    return out


class _Sender:
    """A node of the hub's loop that sends the frames the test gives it on its next poll, and keeps the errors
    its local bus raised."""

    def __init__(self, hub, channel):
        self.bus = hub.local_bus(channel)
        self.bus.handler = lambda frames: None
        self.to_send = []
        self.errors = []

    def hub_poll(self, now):
        while self.to_send:
            try:
                self.bus.send(self.to_send.pop(0))
            except can.CanError as exc:
                self.errors.append(str(exc))
        return now + 0.002


@pytest.fixture
def fd_hub(tmp_path):
    h = Hub(str(tmp_path / "fd.sock"), ["fd:1000000:2000000", "classic:1000000"])
    node = _Sender(h, "fd")
    classic = _Sender(h, "classic")
    h.attach_node(node)
    h.attach_node(classic)
    h.start()
    buses = []
    try:
        yield h, node, classic, buses
    finally:
        for b in buses:
            b.shutdown()
        h.stop()


def test_local_node_fd_payload_between_lengths_goes_on_the_bus_padded(fd_hub):
    """An in-process node (Hub.local_bus: the hosted robot's path) sending FD frames of 10 and 13 bytes puts
    them on the bus as 12 and 16 bytes with zero padding, counted and timed at that length, none dropped."""
    h, node, _, buses = fd_hub
    rx = can.Bus(interface="sim_bus", channel="fd", socket_path=h.socket_path, fd=True)
    buses.append(rx)
    with HubControl(h.socket_path) as ctl:
        ctl.reset_stats("fd")
        sent = [
            can.Message(
                arbitration_id=0x181, data=bytes(range(1, 11)), is_extended_id=False, is_fd=True, bitrate_switch=True
            ),
            can.Message(
                arbitration_id=0x182, data=bytes(range(1, 14)), is_extended_id=False, is_fd=True, bitrate_switch=True
            ),
        ]
        node.to_send.extend(sent)
        got = _recv_n(rx, 2)
        st = ctl.stats("fd")
    assert node.errors == []
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (0x181, bytes(range(1, 11)) + bytes(2)),
        (0x182, bytes(range(1, 14)) + bytes(3)),
    ]
    assert all(m.is_fd and m.bitrate_switch for m in got)
    assert st["frames"] == st["fd_frames"] == 2 and st["dropped"] == st["rejected"] == 0
    want = sum(
        timing.frame_duration(
            m.arbitration_id,
            False,
            len(m.data),
            bytes(m.data),
            is_fd=True,
            bitrate_switch=True,
            bitrate=1_000_000,
            data_bitrate=2_000_000,
        )[0]
        for m in got
    )
    assert st["busy_s"] == pytest.approx(want, rel=1e-9)


def test_local_node_fd_frame_on_a_classic_bus_is_refused_and_counted(fd_hub):
    """An FD frame from an in-process node on a classic channel: the node's send raises (as python-can's does on
    a bus without FD), the channel counts it rejected, nothing reaches the bus."""
    h, _, classic, buses = fd_hub
    rx = can.Bus(interface="sim_bus", channel="classic", socket_path=h.socket_path)
    buses.append(rx)
    with HubControl(h.socket_path) as ctl:
        classic.to_send.append(can.Message(arbitration_id=0x181, data=bytes(10), is_extended_id=False, is_fd=True))
        classic.to_send.append(can.Message(arbitration_id=0x182, data=b"ok", is_extended_id=False))
        got = _recv_n(rx, 1)
        st = ctl.stats("classic")
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x182, b"ok")]
    assert len(classic.errors) == 1 and "not CAN FD" in classic.errors[0]
    assert st["rejected"] == 1 and st["fd_frames"] == 0


def test_classic_client_refused_on_an_fd_channel_declared_or_auto_created(tmp_path):
    """fd=False on an FD channel is refused at open (docs/sim_bus.md), for a channel the hub was started with
    and for one an FD client created; the refusal names the channel and the hub keeps serving."""
    h = Hub(str(tmp_path / "r.sock"), ["fd:1000000:5000000"]).start()
    made = []
    try:
        made.append(can.Bus(interface="sim_bus", channel="auto", socket_path=h.socket_path, fd=True))
        for ch in ("fd", "auto"):
            with pytest.raises(can.CanInitializationError, match=f"{ch}.*is a CAN FD bus"):
                can.Bus(interface="sim_bus", channel=ch, socket_path=h.socket_path, fd=False)
        b = can.Bus(interface="sim_bus", channel="fd", socket_path=h.socket_path)  # fd not given: as it is
        made.append(b)
        assert b.protocol is can.CanProtocol.CAN_FD
    finally:
        for b in made:
            b.shutdown()
        h.stop()


def test_fd_bus_without_data_bitrate_runs_its_data_phase_at_the_nominal_rate_as_the_budget_assumes(tmp_path):
    """A rig's FD bus without ``data_bitrate``: the bus budget times its data phase at ``bitrate``, and so does
    the hub the simulated rig starts (rig_bus_specs) and a hub channel an FD client creates. A frame then takes
    on the hub exactly frame_duration at those rates, and at most the budget's worst case for its length."""
    rig = load_rig(CONFIG / "sim_planar4_fd.toml")
    raw = copy.deepcopy(rig.raw)
    del raw["can"]["buses"]["drives_a"]["data_bitrate"]
    specs = rig_bus_specs(SimpleNamespace(raw=raw))
    assert "drives_a:1000000:1000000" in specs
    assert "drives_a:1000000:5000000" in rig_bus_specs(rig)  # given: used
    # the budget of that table is the one with data_bitrate = bitrate written out
    explicit = copy.deepcopy(raw)
    explicit["can"]["buses"]["drives_a"]["data_bitrate"] = 1_000_000
    assert bud.compute_budget(raw)["drives_a"].load == bud.compute_budget(explicit)["drives_a"].load
    assert bud.compute_budget(raw)["drives_a"].load > bud.compute_budget(rig.raw)["drives_a"].load

    h = Hub(str(tmp_path / "d.sock"), [s for s in specs if s.startswith("drives_a")]).start()
    made = []
    try:
        a = can.Bus(interface="sim_bus", channel="drives_a", socket_path=h.socket_path)
        b = can.Bus(interface="sim_bus", channel="drives_a", socket_path=h.socket_path)
        auto = can.Bus(interface="sim_bus", channel="new_fd", socket_path=h.socket_path, fd=True, bitrate=500_000)
        made += [a, b, auto]
        with HubControl(h.socket_path) as ctl:
            assert ctl.stats("drives_a")["data_bitrate"] == 1_000_000
            assert ctl.stats("new_fd")["fd"] and ctl.stats("new_fd")["data_bitrate"] == 500_000
            ctl.reset_stats("drives_a")
            frames = [
                can.Message(
                    arbitration_id=0x201 + k,
                    data=bytes([0x5A] * n),
                    is_extended_id=False,
                    is_fd=True,
                    bitrate_switch=True,
                )
                for k, n in enumerate((0, 4, 8, 12, 64))
            ]
            for m in frames:
                a.send(m)
            assert len(_recv_n(b, len(frames))) == len(frames)
            st = ctl.stats("drives_a")
        exact = [
            timing.frame_duration(
                m.arbitration_id,
                False,
                len(m.data),
                bytes(m.data),
                is_fd=True,
                bitrate_switch=True,
                bitrate=1_000_000,
                data_bitrate=None,
            )[0]
            for m in frames
        ]
        assert st["busy_s"] == pytest.approx(sum(exact), rel=1e-9)
        for m, t in zip(frames, exact):
            assert t <= bud.fd_bits(len(m.data), 1_000_000, None)[2] / 1_000_000 + 1e-12
    finally:
        for x in made:
            x.shutdown()
        h.stop()
