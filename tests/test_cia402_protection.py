"""Drive-side protection against a dead or frozen controller (docs/protocols.md, "Drive-side protection").

Two drives stand in for the hardware:

* an independent CANopen drive: the ``canopen`` package's ``LocalNode`` on an EDS of our own (tests/data/: one
  drive with 0x1016 / 0x6007 / 0x605A / 0x1029, one without 0x1016 / 0x6007), on python-can's in-process
  ``virtual`` interface. It checks what the project's driver (``Cia402Drives.setup``) writes, what it refuses and
  that the control cycle's heartbeat is a CANopen heartbeat canopen's own NMT master understands;
* the emulated drive of the simulated robot (``sim_bus.devices.Cia402Device``), set up by the same driver, run in
  simulated time (the device's clock is the ``t`` of its ticks): heartbeat loss, RPDO deadline, each 0x6007 and
  0x605A reaction, with the times they happen at.
"""

from __future__ import annotations

import struct
import threading
import time
import uuid
from pathlib import Path

import can
import canopen
import numpy as np
import pytest

from cdpr_rt.errors import ConfigError, RigError
from drivers.budget import compute_budget
from drivers.bus import close_buses, open_buses
from drivers.cia402 import Cia402Drives
from sim_bus.devices import EMCY_HEARTBEAT, EMCY_RPDO_TIMEOUT, Cia402Device
from tests.test_drivers import DeviceSide, all_devices, cia_devices, lockstep, make_rig

DATA = Path(__file__).parent / "data"
PROTECTED = DATA / "cia402_protected.eds"
UNPROTECTED = DATA / "cia402_unprotected.eds"
T = 1e-3  # control period of the test rigs
TIMEOUT = 0.1  # [safety] drive_watchdog_timeout default
QS_TIME = 0.01  # the emulated drive's quick-stop ramp


def local_rig(nodes, safety=None, can_extra=None):
    """One drive bus on python-can's virtual interface, one drive per node."""
    tag = uuid.uuid4().hex[:8]
    n = len(nodes)
    can_cfg = {
        "buses": {"drives": {"interface": "virtual", "channel": f"{tag}_drives", "bitrate": 1_000_000}},
        "drives": {"protocol": "cia402", "buses": ["drives"] * n, "nodes": list(nodes), "winding_sign": [1] * n},
    }
    can_cfg.update(can_extra or {})
    return {
        "rig": {"name": "protection_test", "dof": 3},
        "control": {"period": T},
        "actuator": {"pulley_radius": 0.05, "gear_ratio": 10.0, "rated_torque": 1.0, "max_torque": 8.0},
        "can": can_cfg,
        "safety": dict(safety or {}),
    }


class LocalDrives:
    """canopen LocalNodes on the devices' end of the virtual bus, each answering SDO from its EDS, with 0x6061
    following 0x6060 and, once NMT-started, a TPDO1 (statusword SWITCH ON DISABLED, velocity 0) on every SYNC."""

    def __init__(self, rig, eds_by_node, read_override=None):
        self.net = canopen.Network()
        self.net.connect(interface="virtual", channel=rig["can"]["buses"]["drives"]["channel"])
        self.nodes = {}
        self.frames = []  # (arbitration id, data) of everything the controller sends
        self._lock = threading.Lock()
        for node_id, eds in eds_by_node.items():
            local = canopen.LocalNode(node_id, str(eds))
            self.net.add_node(local)

            def mirror_mode(index, subindex, od, data, _n=local):
                if index == 0x6060:
                    _n.data_store.setdefault(0x6061, {})[0] = bytes(data)

            local.add_write_callback(mirror_mode)
            if read_override is not None:
                local.add_read_callback(read_override)
            self.nodes[node_id] = local
        self.net.subscribe(0x080, self._on_sync)
        self.net.notifier.add_listener(self._Recorder(self))

    class _Recorder(can.Listener):
        def __init__(self, owner):
            self.owner = owner

        def on_message_received(self, msg):
            with self.owner._lock:
                self.owner.frames.append((msg.arbitration_id, bytes(msg.data)))

        def stop(self):
            pass

    def _on_sync(self, can_id, data, timestamp):
        for node_id, local in self.nodes.items():
            if local.nmt.state == "OPERATIONAL":
                self.net.send_message(0x180 + node_id, struct.pack("<Hi", 0x0240, 0))

    def value(self, node_id, index, sub=0):
        """The value the LocalNode holds (its own SDO server's read path: stored data, else the EDS default)."""
        obj = self.nodes[node_id].object_dictionary[index]
        var = obj if sub == 0 and not hasattr(obj, "subindices") else obj[sub]
        return var.decode_raw(self.nodes[node_id].get_data(index, sub))

    def sent(self, can_id):
        with self._lock:
            return [d for i, d in self.frames if i == can_id]

    def close(self):
        for local in self.nodes.values():
            local.nmt.stop_heartbeat()
        self.net.disconnect()


@pytest.fixture
def local_side():
    opened = []

    def make(rig, eds_by_node, **kw):
        side = LocalDrives(rig, eds_by_node, **kw)
        buses = open_buses(rig["can"])
        opened.append((side, buses))
        return side, buses

    yield make
    for side, buses in opened:
        close_buses(buses)
        side.close()


# ================================================================================================ against canopen
def test_setup_writes_the_protection_into_an_independent_canopen_drive(local_side):
    rig = local_rig([5])
    side, buses = local_side(rig, {5: PROTECTED})
    drives = Cia402Drives(rig)
    drives.setup(buses, timeout=2.0)
    v = lambda index, sub=0: side.value(5, index, sub)  # noqa: E731
    assert v(0x1016, 1) == (127 << 16) | 100  # consumer heartbeat: controller node 127, 100 ms
    assert v(0x6007) == 2  # abort connection: disable voltage
    assert v(0x605A) == 2  # quick-stop ramp, then SWITCH ON DISABLED
    assert v(0x1029, 1) == 0  # communication error: to pre-operational
    assert v(0x1400, 5) == 100  # RPDO deadline, ms
    assert v(0x1006) == 1000  # communication cycle period, us
    assert (v(0x60C2, 1), v(0x60C2, 2)) == (1, -3)  # 1 * 10^-3 s
    # the COB-IDs keep the flag bit the drive reported (bit 30: no RTR on its TPDOs), valid where enabled
    assert v(0x1400, 1) == 0x205 and v(0x1800, 1) == 0x40000185 and v(0x1801, 1) == 0x40000285
    assert v(0x6060) == 10 and v(0x1600, 1) == 0x60400010 and v(0x1A00, 2) == 0x606C0020
    assert drives.protection[0][(0x1016, 1)] == (127 << 16) | 100 and drives.protection[0][(0x6007, 0)] == 2
    assert drives.warnings == []


def test_a_drive_without_0x1016_and_0x6007_is_refused_naming_drive_object_and_setting(local_side):
    rig = local_rig([5, 6])
    side, buses = local_side(rig, {5: PROTECTED, 6: UNPROTECTED})
    with pytest.raises(RigError) as ei:
        Cia402Drives(rig).setup(buses, timeout=2.0)
    msg = str(ei.value)
    assert "drive of cable 2, axis 1 (node 6 on drives)" in msg and "has no 0x1016:1" in msg
    assert 'drive_watchdog = "off"' in msg
    assert side.value(5, 0x1016, 1) == (127 << 16) | 100  # the first drive was protected before the refusal


def test_drive_watchdog_off_runs_an_unprotected_drive_and_warns(local_side):
    rig = local_rig([6], safety={"drive_watchdog": "off"})
    side, buses = local_side(rig, {6: UNPROTECTED})
    drives = Cia402Drives(rig)
    drives.setup(buses, timeout=2.0)
    text = "\n".join(drives.warnings)
    assert 'drive_watchdog = "off"' in drives.warnings[0]
    assert "node 6" in text and "has no 0x1016:1" in text and "has no 0x6007:0" in text
    # what it has is still set (0x605A, 0x1029); what it lacks and is optional (0x1400:5, 0x1006) is skipped
    assert side.value(6, 0x605A) == 2 and side.value(6, 0x1029, 1) == 0
    assert set(drives.protection[0]) == {(0x605A, 0), (0x1029, 1)}


def test_a_drive_that_keeps_another_value_is_refused(local_side):
    rig = local_rig([5])

    def keeps_six(index, subindex, od):  # a drive that stores 0x605A but reports its own 6
        return 6 if index == 0x605A else None

    side, buses = local_side(rig, {5: PROTECTED}, read_override=keeps_six)
    with pytest.raises(RigError, match=r"node 5 on drives\) reads back 0x605A:0 = 6 after writing 2"):
        Cia402Drives(rig).setup(buses, timeout=2.0)


def test_the_control_cycle_sends_a_canopen_heartbeat_canopen_understands(local_side):
    """The loop's send path (Runtime._send_cycle: torque frames, then the heartbeat when due): node 127's heartbeat,
    NMT state operational, every heartbeat_period (10 cycles at 1 kHz), seen by canopen's NMT master."""
    from cdpr_rt.runtime.loop import Runtime

    rig = local_rig([5])
    side, buses = local_side(rig, {5: PROTECTED})
    master = canopen.RemoteNode(127, canopen.ObjectDictionary())
    side.net.add_node(master)
    drives = Cia402Drives(rig)
    drives.setup(buses, timeout=2.0)
    rt = Runtime.__new__(Runtime)
    rt.drives, rt.buses, rt._sync_msgs = drives, buses, []
    for k in range(100):
        rt._k = k
        assert rt._send_cycle(np.zeros(1)) == 0
    deadline = time.monotonic() + 5.0
    while len(side.sent(0x77F)) < 10 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert side.sent(0x77F) == [b"\x05"] * 10 and drives.counters["heartbeat"] == 10
    assert master.nmt.state == "OPERATIONAL" and master.nmt.timestamp is not None  # canopen's heartbeat parser
    # the order in a cycle: RPDO1, SYNC, then the heartbeat
    with side._lock:
        ids = [i for i, _ in side.frames if i in (0x205, 0x080, 0x77F)]
    first = ids.index(0x77F)
    assert ids[first - 2 : first + 1] == [0x205, 0x080, 0x77F]


# ================================================================================================ config, budget
def test_heartbeat_and_watchdog_keys_are_checked_and_counted_in_the_budget():
    rig = local_rig([1, 2], can_extra={"controller_node": 100, "heartbeat_period": 0.005})
    plan = {name: (cid, rate) for bus, name, cid, dlc, rate in __import__("drivers.cia402").cia402.frame_plan(rig)}
    assert plan["controller heartbeat"] == (0x700 + 100, pytest.approx(200.0))
    b = compute_budget(rig)["drives"]
    share = [f for f in b.frames if f[0] == "controller heartbeat"][0]
    assert share[4] == 65 and share[5] == pytest.approx(200 * 65 / 1e6)
    for extra, safety, key in (
        ({"controller_node": 0}, {}, r"\[can\] controller_node"),
        ({"controller_node": 128}, {}, r"\[can\] controller_node"),
        ({"controller_node": 2}, {}, r"controller_node = 2 is also the node"),
        ({"heartbeat_period": -1}, {}, r"\[can\] heartbeat_period"),
        ({}, {"drive_watchdog": "maybe"}, r"\[safety\] drive_watchdog must be"),
        ({}, {"drive_watchdog_timeout": 0.015}, r"at least two \[can\] heartbeat_period"),
    ):
        with pytest.raises(ConfigError, match=key):
            Cia402Drives(local_rig([1, 2], safety=safety, can_extra=extra))


# ================================================================================================ emulated drive
@pytest.fixture
def emulated():
    """The project's driver sets up four emulated drives (sim_bus.devices.Cia402Device) and enables them; the
    test then runs cycles in simulated time with :func:`run`."""
    made = []

    def make(cls=Cia402Device, safety=None):
        rig = make_rig("cia402")
        rig["safety"] = dict(safety or {})
        buses = open_buses(rig["can"])
        devs = cia_devices(rig, cls)
        side = DeviceSide(rig, devs)
        made.append((side, buses))
        side.boot()
        drives = Cia402Drives(rig)
        side.start()
        try:
            drives.setup(buses, timeout=2.0)
        finally:
            side.stop()
        for _k in range(20):
            if drives.poll_enable(buses, 0.0):
                break
            lockstep(drives, buses, side, np.zeros(4))
        assert drives.enabled.all()
        return drives, buses, side, all_devices(devs)

    yield make
    for side, buses in made:
        side.close()
        close_buses(buses)


def run(drives, buses, side, k0, k1, tau, *, rpdo=True, heartbeat=True):
    """Cycles k0..k1-1 at t = k T: the controller's frames (torques + SYNC, heartbeat when due) unless switched
    off, then the devices take their frames and tick at t, then the controller drains their answers."""
    for k in range(k0, k1):
        if rpdo:
            drives.send(buses, tau)
        if heartbeat:
            drives.send_heartbeat(buses, k)
        side.pump(k * T)
        drives.drain(buses, k * T)


def last_heartbeat_cycle(k_dead, every=10):
    return (k_dead - 1) // every * every


@pytest.mark.parametrize("stall_rpdo", [True, False], ids=["controller_dead", "heartbeat_only_lost"])
def test_heartbeat_loss_disables_within_timeout_plus_one_step(emulated, stall_rpdo):
    drives, buses, side, devs = emulated()
    tau = np.full(4, 2.0)
    k_dead = 1005
    run(drives, buses, side, 0, k_dead, tau)
    assert all(d.torque_enabled and abs(d.torque) > 1.9 and not d.comm_errors for d in devs)
    assert all(d.heartbeats_seen == 101 for d in devs)
    assert all(d._get(0x1800, 1) == 0x40000180 + d.node for d in devs)  # the drive's no-RTR bit kept
    # the controller dies at cycle k_dead (kill -9): no heartbeat; with stall_rpdo=False its torques still come
    # (the heartbeat alone lost: the consumer alone must catch it)
    run(drives, buses, side, k_dead, k_dead + 200, tau, rpdo=not stall_rpdo, heartbeat=False)
    hb_t = last_heartbeat_cycle(k_dead) * T
    for d in devs:
        assert len(d.comm_errors) == 1
        t_react, code, reaction = d.comm_errors[0]
        assert code == EMCY_HEARTBEAT and reaction == "disable voltage"
        assert TIMEOUT < t_react - hb_t <= TIMEOUT + T + 1e-9
        assert d.state == "SWITCH ON DISABLED" and d.brake_engaged and d.torque == 0.0
        assert d.nmt == 0x7F  # 0x1029:1 = 0: pre-operational, PDOs off
    assert [e[0] for e in drives.last_emcy] == [EMCY_HEARTBEAT] * 4  # the EMCY reached the bus


def test_the_quick_stop_ramps_the_torque_to_zero_then_the_brake_engages(emulated):
    """0x6007 = 3 (not what set-up writes: docs/protocols.md says why) runs the drive's quick stop (0x605A = 2)."""
    drives, buses, side, devs = emulated()
    tau = np.full(4, 2.0)
    d = devs[0]
    d._set(0x6007, 0, 3)
    run(drives, buses, side, 0, 500, tau)
    k_react = 500
    while not d.comm_errors and k_react < 700:
        run(drives, buses, side, k_react, k_react + 1, tau, rpdo=False, heartbeat=False)
        k_react += 1
    assert d.state == "QUICK STOP ACTIVE" and not d.brake_engaged and d.comm_errors
    t0 = d.comm_errors[0][0]
    seen = []
    for k in range(k_react, k_react + 15):
        run(drives, buses, side, k, k + 1, tau, rpdo=False, heartbeat=False)
        seen.append((k * T - t0, abs(d.torque), d.state))
    for dt, tq, st in seen:
        if dt < QS_TIME - 1e-9:
            assert st == "QUICK STOP ACTIVE" and tq == pytest.approx(2.0 * (1 - dt / QS_TIME), abs=0.01)
        else:
            assert st == "SWITCH ON DISABLED" and tq == 0.0 and d.brake_engaged


def test_rpdo_deadline_stops_a_drive_whose_torques_stop(emulated):
    drives, buses, side, devs = emulated()
    tau = np.full(4, 1.0)
    run(drives, buses, side, 0, 300, tau)
    run(drives, buses, side, 300, 450, tau, rpdo=False)  # heartbeat still there, no RPDO (no SYNC)
    for d in devs:
        assert [(c, r) for _, c, r in d.comm_errors] == [(EMCY_RPDO_TIMEOUT, "disable voltage")]
        # the last RPDO came in cycle 299 (t = 0.299 on the device's clock)
        assert TIMEOUT < d.comm_errors[0][0] - 0.299 <= TIMEOUT + T + 1e-9
        assert d.state == "SWITCH ON DISABLED" and d.torque == 0.0


@pytest.mark.parametrize(
    "abort,qs,state,brake,torque",
    [
        (0, 2, "OPERATION ENABLED", False, 2.0),  # no reaction: the runaway this protection is for
        (1, 2, "FAULT", True, 0.0),
        (2, 2, "SWITCH ON DISABLED", True, 0.0),
        (3, 0, "SWITCH ON DISABLED", True, 0.0),
        (3, 1, "SWITCH ON DISABLED", True, 0.0),
        (3, 2, "SWITCH ON DISABLED", True, 0.0),
        (3, 5, "QUICK STOP ACTIVE", False, 0.0),
        (3, 6, "QUICK STOP ACTIVE", False, 0.0),  # zero torque, brake released: a torque drive drops its load
    ],
)
def test_abort_connection_and_quick_stop_options(emulated, abort, qs, state, brake, torque):
    drives, buses, side, devs = emulated()
    for d in devs:
        d._set(0x6007, 0, abort)
        d._set(0x605A, 0, qs)
        d._set(0x6087, 0, 20000)  # slow-down torque slope: 20 x rated per s (0.1 s from 2 N m here)
    tau = np.full(4, 2.0)
    run(drives, buses, side, 0, 300, tau)
    run(drives, buses, side, 300, 700, tau, heartbeat=False)
    for d in devs:
        assert d.comm_errors and d.comm_errors[0][1] == EMCY_HEARTBEAT
        assert d.state == state and d.brake_engaged == brake
        assert abs(d.torque) == pytest.approx(torque, abs=0.01)
    if abort == 1:
        assert all(d._get(0x603F) == EMCY_HEARTBEAT for d in devs)
    assert [e[0] for e in drives.last_emcy] == [EMCY_HEARTBEAT] * 4


def test_slow_down_ramp_follows_the_torque_slope(emulated):
    drives, buses, side, devs = emulated()
    d = devs[0]
    d._set(0x6007, 0, 3)  # abort connection: the quick stop of 0x605A
    d._set(0x605A, 0, 1)
    d._set(0x6087, 0, 2000)  # 2 x rated per s: 0.2 N m motor side = 200 per mille -> 0.1 s
    run(drives, buses, side, 0, 200, np.full(4, 2.0))
    k = 200
    while not d.comm_errors and k < 400:
        run(drives, buses, side, k, k + 1, np.full(4, 2.0), heartbeat=False)
        k += 1
    t0 = d.comm_errors[0][0]
    assert d.state == "QUICK STOP ACTIVE" and abs(d.torque) == pytest.approx(2.0, abs=0.01)
    k_half = int(round((t0 + 0.05) / T)) + 1
    run(drives, buses, side, k, k_half, np.zeros(4), rpdo=False, heartbeat=False)
    assert d.state == "QUICK STOP ACTIVE" and abs(d.torque) == pytest.approx(1.0, abs=0.03)
    run(drives, buses, side, k_half, k_half + 60, np.zeros(4), rpdo=False, heartbeat=False)
    assert d.state == "SWITCH ON DISABLED" and d.torque == 0.0


def test_a_device_that_was_itself_descheduled_does_not_trip_on_its_own_stall():
    """Real time: the robot process stalls 0.3 s; the heartbeats sent meanwhile are still queued when it ticks
    again. That tick judges nothing (more than half a timeout since the previous one); the next one, after the
    queued frames, sees a fresh heartbeat. A heartbeat that really stopped trips on that next tick."""

    def watching():
        d = Cia402Device(1)
        d._set(0x1016, 1, (127 << 16) | 100)
        d._consumer_config()
        return d

    beat = can.Message(arbitration_id=0x77F, is_extended_id=False, data=b"\x05")
    for alive in (True, False):
        d = watching()
        for k in range(1000):
            if k % 10 == 0:
                d.on_frame(beat)
            d.tick(k * T)
        d.tick(1.3)  # the first tick after the stall
        assert not d.comm_errors
        if alive:
            for _ in range(30):  # the heartbeats queued during the stall
                d.on_frame(beat)
        d.tick(1.301)
        assert bool(d.comm_errors) is not alive
        if not alive:
            assert d.comm_errors[0][1] == EMCY_HEARTBEAT


def test_readback_mismatch_and_missing_objects_on_the_emulated_drive(emulated):
    class RoundsTheTimeout(Cia402Device):  # keeps the consumer time in 50 ms steps
        def _consumer_config(self):
            v = self._get(0x1016, 1)
            self._set(0x1016, 1, (v & ~0xFFFF) | (v & 0xFFFF) // 50 * 50 + 50)
            super()._consumer_config()

    class NoAbortOption(Cia402Device):
        def _reset_od(self):
            super()._reset_od()
            del self.od[(0x6007, 0)]

    with pytest.raises(
        RigError,
        match=r"drive of cable 1, axis 0 \(node 1 on drives_a\) reads back 0x1016:1 "
        r"= 8323222 after writing 8323172",
    ):
        emulated(RoundsTheTimeout)
    with pytest.raises(
        RigError,
        match=r"drive of cable 1, axis 0 \(node 1 on drives_a\) has no 0x6007:0 "
        r"\(abort connection option code = 2 \(disable voltage\)\)",
    ):
        emulated(NoAbortOption)
    drives, buses, side, devs = emulated(NoAbortOption, safety={"drive_watchdog": "off"})
    assert len(drives.warnings) == 5 and all("has no 0x6007:0" in w for w in drives.warnings[1:])
    assert all(d._get(0x1016, 1) == (127 << 16) | 100 for d in devs)  # what the drive has is still set


# ================================================================================================ HIL, lockstep
@pytest.mark.slow
def test_lockstep_rig_the_emulated_drives_watch_the_loops_heartbeat_and_off_is_warned(tmp_path):
    """The whole rig in lockstep (hub, simulated robot, Runtime): set-up protects the simulated robot's drives,
    the loop's heartbeat reaches every drive throughout (no false trip), and ``drive_watchdog = "off"`` is a
    warning line at start."""
    from cdpr_rt.config import load_rig
    from cdpr_rt.runtime.loop import Runtime
    from sim_bus.rig import simulated_rig
    from tests.conftest import CONFIG

    path = CONFIG / "sim_planar4.toml"
    for mode in ("required", "off"):
        rig = load_rig(path)
        rig.raw.pop("telemetry", None)
        rig.raw.setdefault("safety", {})["drive_watchdog"] = mode
        logs = []
        with simulated_rig(
            path, rig, make_runtime=Runtime, lockstep=True, ideal=True, workdir=tmp_path / mode, log=logs.append
        ) as (rt, sim):
            res = rt.run(1.0)
        status = sim.robot_status()
        assert res["faults"] == [] and res["state"] == "stopped"
        assert res["counters"]["drives"]["heartbeat"] >= res["cycles"] // 10
        warned = [m for m in logs if "drive_watchdog" in m]
        if mode == "off":
            assert len(warned) == 1 and warned[0].startswith('WARNING: [safety] drive_watchdog = "off"')
        else:
            assert not warned
        assert len(status["drives"]) == 4
        for desc in status["drives"]:
            fields = dict(f.split("=") for f in desc.split() if "=" in f)
            # every heartbeat of the run but those sent after the robot's last round
            assert int(fields["heartbeats"]) >= res["cycles"] // 10 - 1, desc
            assert fields["comm_errors"] == "0", desc
