"""drivers/: bus opening, budget, CiA 402 and ODrive round trips against sim_bus.devices, load cells.

All CAN traffic runs on python-can's in-process ``virtual`` interface (the kernel has no CAN).  Set-up paths that
block (canopen SDO) run against a device pump thread; everything whose numbers we check runs in lockstep: the
controller sends, the test hands the frames to the emulated device, the device's replies come back.
"""

from __future__ import annotations

import copy
import math
import random
import struct
import threading
import time
import uuid

import can
import numpy as np
import pytest

from cdpr_rt.errors import ConfigError, RigError
from drivers import budget as bud
from drivers.backends import make_drives
from drivers.bus import FrameRouter, bus_kwargs, close_buses, open_buses
from drivers.cia402 import Cia402Drives, state_name
from drivers.loadcell import LoadCells, compile_layout
from drivers.odrive import ODriveDrives
from sim_bus.devices import Cia402Device, LoadCellAmp, ODriveAxisDevice

DBC = "config/can/loadcells.dbc"
GEAR = 10.0
RATED = 1.0  # motor side, N m
TMAX = 8.0  # pulley side, N m
SIGNS = [1, -1, 1, -1]


def make_rig(protocol="cia402", plan="split", fd=False, nodes=(1, 2, 3, 4), lc_bus="sensors", **drive_opts):
    tag = uuid.uuid4().hex[:8]
    if plan == "single":
        names, per_axis = ("drives_a", "sensors"), ["drives_a"] * 4
    else:
        names, per_axis = ("drives_a", "drives_b", "sensors"), ["drives_a", "drives_a", "drives_b", "drives_b"]
    buses = {n: {"interface": "virtual", "channel": f"{tag}_{n}", "bitrate": 1_000_000} for n in names}
    if fd:
        for b in buses.values():
            b.update(fd=True, data_bitrate=5_000_000)
    drives = {"protocol": protocol, "buses": per_axis, "nodes": list(nodes), "winding_sign": list(SIGNS)}
    drives.update(drive_opts)
    return {
        "rig": {"name": "test_rig", "dof": 3},
        "control": {"period": 0.001},
        "actuator": {"pulley_radius": 0.05, "gear_ratio": GEAR, "rated_torque": RATED, "max_torque": TMAX},
        "can": {
            "buses": buses,
            "drives": drives,
            "loadcells": {
                "bus": lc_bus,
                "dbc": DBC,
                "message": "LoadCells",
                "offset": [1.0, -2.0, 0.5, 0.0],
                "gain": [0.01, 0.02, 0.01, 0.005],
            },
        },
        # the emulated ODrives here run without their watchdog (tests/test_odrive_watchdog.py checks it)
        "safety": {"drive_watchdog": "off"},
    }


class DeviceSide:
    """The devices' end of the virtual buses. ``pump()`` hands every pending frame to the devices (lockstep);
    ``start()`` does the same in a thread (for blocking set-up paths), with ``tick`` every ``tick_s``."""

    def __init__(self, rig, devices_by_bus, tick_s=None):
        self.devices = devices_by_bus
        self.buses = {
            n: can.Bus(interface="virtual", channel=rig["can"]["buses"][n]["channel"]) for n in devices_by_bus
        }
        self.tick_s = tick_s
        self.log: list[tuple[str, can.Message]] = []
        self._stop = threading.Event()
        self._thread = None

    def send_all(self, name, msgs):
        for m in msgs:
            self.buses[name].send(m)

    def pump(self, t=None) -> int:
        k = 0
        for name, bus in self.buses.items():
            while (m := bus.recv(0)) is not None:
                k += 1
                self.log.append((name, m))
                for d in self.devices[name]:
                    self.send_all(name, d.on_frame(m))
            if t is not None:
                for d in self.devices[name]:
                    self.send_all(name, d.tick(t))
        return k

    def boot(self):
        for name, devs in self.devices.items():
            for d in devs:
                if hasattr(d, "boot"):
                    self.send_all(name, d.boot())

    def _run(self):
        while not self._stop.is_set():
            if self.pump(time.monotonic() if self.tick_s else None) == 0:
                time.sleep(self.tick_s or 0.0005)

    def start(self):
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        if self._thread:
            self._thread.join(2.0)
        self._thread = None
        self._stop.clear()

    def close(self):
        self.stop()
        for b in self.buses.values():
            b.shutdown()


def cia_devices(rig, cls=Cia402Device):
    devs = {}
    d = rig["can"]["drives"]
    for i, (b, n) in enumerate(zip(d["buses"], d["nodes"])):
        devs.setdefault(b, []).append(cls(n, gear_ratio=GEAR, winding_sign=SIGNS[i], rated_torque=2.5))
    return devs


@pytest.fixture
def cia_rig():
    rig = make_rig("cia402")
    buses = open_buses(rig["can"])
    devs = cia_devices(rig)
    side = DeviceSide(rig, devs)
    side.boot()
    yield rig, buses, side, devs
    side.close()
    close_buses(buses)


def all_devices(devs):
    return [d for b in sorted(devs) for d in devs[b]]


def lockstep(drives, buses, side, tau, t=0.0, cycles=1):
    for k in range(cycles):
        drives.send(buses, tau)
        side.pump(t + k * 1e-3)
        drives.drain(buses, t + k * 1e-3)


def armed_cia(cia_rig):
    rig, buses, side, devs = cia_rig
    drives = make_drives(rig)
    side.start()
    try:
        drives.setup(buses, timeout=10.0)
    finally:
        side.stop()
    for k in range(20):  # lockstep enable
        if drives.poll_enable(buses, k * 1e-3):
            break
        lockstep(drives, buses, side, np.zeros(4), t=k * 1e-3)
    return drives


# ================================================================================================= bus opening
def test_bus_kwargs_strip_own_keys_and_fd_only_keys():
    kw = bus_kwargs(
        "a",
        {
            "interface": "virtual",
            "channel": "x",
            "bitrate": 500000,
            "budget_limit": 0.5,
            "data_bitrate": 2000000,
            "fd": False,
            "receive_own_messages": True,
        },
    )
    assert kw == {"interface": "virtual", "channel": "x", "bitrate": 500000, "receive_own_messages": True}
    kw = bus_kwargs("a", {"interface": "socketcan", "channel": "can0", "fd": True, "data_bitrate": 5000000})
    assert kw == {"interface": "socketcan", "channel": "can0", "fd": True, "data_bitrate": 5000000}


@pytest.mark.parametrize(
    "cfg, key",
    [
        ({"channel": "x"}, "[can.buses.a].interface"),
        ({"interface": "virtual", "budget_limit": 1.5}, "[can.buses.a].budget_limit"),
        ({"interface": "virtual", "bitrate": "1M"}, "[can.buses.a].bitrate"),
        ({"interface": "virtual", "fd": "yes"}, "[can.buses.a].fd"),
        ({"interface": "virtual", "bustype": "x"}, "[can.buses.a].bustype"),
    ],
)
def test_bus_config_errors_name_the_key(cfg, key):
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        bus_kwargs("a", cfg)


def test_open_buses_opens_virtual_and_reports_failures():
    rig = make_rig()
    buses = open_buses(rig["can"])
    try:
        assert set(buses) == {"drives_a", "drives_b", "sensors"}
        peer = can.Bus(interface="virtual", channel=rig["can"]["buses"]["sensors"]["channel"])
        peer.send(can.Message(arbitration_id=0x50, data=bytes(8), is_extended_id=False))
        assert buses["sensors"].recv(1.0).arbitration_id == 0x50
        peer.shutdown()
    finally:
        close_buses(buses)
    with pytest.raises(ConfigError, match=r"\[can.buses.bad\]"):
        open_buses(
            {"buses": {"ok": {"interface": "virtual", "channel": "z"}, "bad": {"interface": "no_such_interface_xyz"}}}
        )
    with pytest.raises(ConfigError, match=r"\[can.buses\]"):
        open_buses({})


# ================================================================================================= budget
def test_frame_bits_worst_case_stuffing():
    assert [bud.classic_bits(d) for d in (0, 4, 8)] == [55, 95, 135]
    assert bud.classic_bits(6) == 115
    assert bud.classic_bits(8, extended=True) == 67 + 64 + (54 + 64 - 1) // 4
    nominal, data, equiv = bud.fd_bits(8, 1_000_000, 5_000_000)
    assert nominal == 34 and equiv < bud.classic_bits(8)  # bit-rate switching pays off even at 8 bytes
    assert bud.fd_length(9) == 12 and bud.fd_length(64) == 64
    with pytest.raises(ValueError):
        bud.classic_bits(9)


def test_budget_four_cia402_axes_on_one_bus_refused():
    rig = make_rig("cia402", plan="single")
    b = bud.compute_budget(rig)["drives_a"]
    # 4 x (RPDO1 95 + TPDO1 115 bits) + SYNC 55 per ms, + TPDO2 115 bits at 100 Hz, heartbeat 65 bits at 10 Hz,
    # + the controller's heartbeat 65 bits at 100 Hz
    expected = (4 * (95 + 115) + 55 + 4 * 115 * 0.1 + 4 * 65 * 0.01 + 65 * 0.1) / 1000
    assert b.load == pytest.approx(expected)
    assert 0.81 <= b.load <= 0.98
    with pytest.raises(ConfigError) as ei:
        bud.check_budget(rig)
    msg = str(ei.value)
    assert "drives_a" in msg and "95.0 %" in msg
    for frame in ("RPDO1 axis3", "TPDO1 axis0", "SYNC", "id 0x181", "controller heartbeat", "id 0x77F"):
        assert frame in msg
    assert "sensors" not in msg.split("over budget")[1]  # only the offending bus is listed


def test_budget_split_plan_accepted_with_computed_loads():
    rig = make_rig("cia402", plan="split")
    budgets = bud.check_budget(rig)
    per_pair = (2 * (95 + 115) + 55 + 2 * 115 * 0.1 + 2 * 65 * 0.01 + 65 * 0.1) / 1000
    assert budgets["drives_a"].load == pytest.approx(per_pair)
    assert budgets["drives_b"].load == pytest.approx(per_pair)
    assert budgets["sensors"].load == pytest.approx(0.135)
    assert per_pair < 0.7
    names = [f[0] for f in budgets["drives_b"].frames]
    assert "SYNC" in names and "RPDO1 axis2" in names and "RPDO1 axis0" not in names


def test_budget_limit_per_bus_and_fd():
    rig = make_rig("cia402", plan="split")
    rig["can"]["buses"]["drives_a"]["budget_limit"] = 0.4
    with pytest.raises(ConfigError, match="drives_a"):
        bud.check_budget(rig)
    single_fd = make_rig("cia402", plan="single", fd=True)
    b = bud.compute_budget(single_fd)["drives_a"]
    assert b.fd and b.load < bud.compute_budget(make_rig("cia402", plan="single"))["drives_a"].load
    # lower position rate: the knob the error message names
    rig2 = make_rig("cia402", plan="single", position_divider=0)
    assert bud.compute_budget(rig2)["drives_a"].load == pytest.approx((4 * (95 + 115) + 55 + 4 * 0.65 + 6.5) / 1000)


def test_budget_odrive_and_id_conflicts():
    rig = make_rig("odrive", plan="split")
    budgets = bud.check_budget(rig)
    assert budgets["drives_a"].load == pytest.approx((2 * 135 + 2 * 135 + 2 * 135 * 0.01) / 1000)
    assert bud.compute_budget(make_rig("odrive", plan="single"))["drives_a"].load > 1.0
    # load cells (id 0x050 = ODrive node 2, command 0x10) on an ODrive bus with node 2: refused
    bad = make_rig("odrive", plan="split", lc_bus="drives_a")
    with pytest.raises(ConfigError, match="node 2"):
        bud.check_budget(bad)


# ================================================================================================= config
def test_drive_config_errors_name_the_key():
    rig = make_rig()
    r = copy.deepcopy(rig)
    r["can"]["drives"]["winding_sign"] = [1, 1, 1]
    with pytest.raises(ConfigError, match=r"winding_sign"):
        make_drives(r)
    r = copy.deepcopy(rig)
    r["can"]["drives"]["buses"][0] = "nope"
    with pytest.raises(ConfigError, match=r"\[can.drives\].buses names 'nope'"):
        make_drives(r)
    r = copy.deepcopy(rig)
    r["can"]["drives"]["protocol"] = "ethercat"
    with pytest.raises(ConfigError, match=r"protocol"):
        make_drives(r)
    r = copy.deepcopy(rig)
    del r["actuator"]["rated_torque"]
    with pytest.raises(ConfigError, match=r"\[actuator\].rated_torque"):
        make_drives(r)
    r = copy.deepcopy(rig)
    r["can"]["drives"]["nodes"] = [1, 1, 3, 4]
    with pytest.raises(ConfigError, match="node 1 appears twice"):
        make_drives(r)
    r = copy.deepcopy(rig)
    r["actuator"]["gear_ratio"] = [10.0, 10.0, 12.0]
    with pytest.raises(ConfigError, match=r"gear_ratio has 3 entries"):
        make_drives(r)


def test_config_errors_carry_the_dotted_key():
    """Every driver config error is the one ConfigError; ``key`` is the dotted key path its message names."""
    rig = make_rig()

    def key_of(fn, r):
        with pytest.raises(ConfigError) as ei:
            fn(r)
        return ei.value.key

    cases = []
    r = copy.deepcopy(rig)
    r["can"]["drives"]["winding_sign"] = [1, 1, 1]
    cases.append((make_drives, r, "can.drives.winding_sign"))
    r = copy.deepcopy(rig)
    r["can"]["drives"]["protocol"] = "ethercat"
    cases.append((make_drives, r, "can.drives.protocol"))
    cases.append((bud.frame_plan, r, "can.drives.protocol"))
    r = copy.deepcopy(rig)
    r["actuator"]["gear_ratio"] = [10.0, 10.0, 12.0]
    cases.append((make_drives, r, "actuator.gear_ratio"))
    r = copy.deepcopy(rig)
    r["safety"] = {"drive_watchdog": "maybe"}
    cases.append((make_drives, r, "safety.drive_watchdog"))
    cases.append(
        (lambda r: bus_kwargs("drives_a", {"interface": "virtual", "bitrate": -1}), rig, "can.buses.drives_a.bitrate")
    )
    cases.append((lambda r: bus_kwargs("drives_a", {"bitrate": 500_000}), rig, "can.buses.drives_a.interface"))
    r = copy.deepcopy(rig)
    r["can"]["loadcells"]["trigger"] = "sometimes"
    cases.append((LoadCells, r, "can.loadcells.trigger"))
    cases.append((bud.check_budget, make_rig("cia402", plan="single"), "can.buses.drives_a"))
    for fn, r, key in cases:
        assert key_of(fn, r) == key


# ================================================================================================= CiA 402
def test_cia402_setup_over_sdo_and_enable(cia_rig):
    rig, buses, side, devs = cia_rig
    drives = armed_cia(cia_rig)
    assert isinstance(drives, Cia402Drives)
    assert drives.axis_state_names() == ["OPERATION ENABLED"] * 4
    assert all(d.state == "OPERATION ENABLED" and d.nmt == 0x05 for d in all_devices(devs))
    for d in all_devices(devs):
        writes = {(i, s): v for op, i, s, v in d.sdo_log if op == "w"}
        assert writes[(0x6060, 0)] == 10
        assert writes[(0x6076, 0)] == 1000  # rated torque, mN m, from [actuator]
        assert writes[(0x6072, 0)] == 800  # 8 N m pulley / (10 * 1 N m) = 80 %
        assert d.rated_torque == RATED  # was 2.5 as shipped
        assert writes[(0x1600, 1)] == 0x60400010 and writes[(0x1600, 2)] == 0x60710010
        assert writes[(0x1A00, 2)] == 0x606C0020
        assert d._get(0x1400, 1) == 0x200 + d.node and d._get(0x1801, 2) == 10
        assert ("r", 0x6061, 0, 10) in d.sdo_log


def test_cia402_torque_arrives_with_value_sign_and_quantisation(cia_rig):
    rig, buses, side, devs = cia_rig
    drives = armed_cia(cia_rig)
    tau = np.array([1.234, 2.0, -0.5, 7.999])
    lockstep(drives, buses, side, tau)
    applied = np.array([d.torque for d in all_devices(devs)])
    # resolution: 0.1 % of 1 N m motor side = 1 mN m, times gear 10 = 0.01 N m at the pulley
    assert np.max(np.abs(applied - tau)) <= 0.005 + 1e-12
    assert np.allclose(drives.tau_sent, applied)
    motor = np.array([d.motor_torque for d in all_devices(devs)])
    assert np.allclose(motor, np.array(SIGNS) * tau / GEAR, atol=0.0005)  # winding sign reaches the drive
    raw = [d._get(0x6071) for d in all_devices(devs)]
    assert raw == [123, -200, -50, -800]


def test_cia402_clamps_and_never_forwards_nan(cia_rig):
    rig, buses, side, devs = cia_rig
    drives = armed_cia(cia_rig)
    c0 = drives.counters["clamped"]
    lockstep(drives, buses, side, np.array([100.0, -100.0, float("nan"), 3.0]))
    applied = [d.torque for d in all_devices(devs)]
    assert applied[0] == pytest.approx(TMAX) and applied[1] == pytest.approx(-TMAX)
    assert applied[2] == 0.0 and applied[3] == pytest.approx(3.0)
    assert drives.counters["clamped"] == c0 + 2 and drives.counters["nan_cmd"] == 1


def test_cia402_feedback_units_and_signs(cia_rig):
    rig, buses, side, devs = cia_rig
    drives = armed_cia(cia_rig)
    omega = np.array([3.0, -1.5, 0.25, 10.0])
    angle = np.array([1.0, 2.0, -3.0, 0.5])
    for d, w, a in zip(all_devices(devs), omega, angle):
        d.set_feedback(w, a)
    lockstep(drives, buses, side, np.zeros(4), cycles=10)  # TPDO2 comes every 10th SYNC
    # velocity resolution 0.001 motor rev/s = 2pi/1000/10 rad/s at the pulley
    assert np.allclose(drives.omega, omega, atol=2 * math.pi / 1000 / GEAR)
    assert np.allclose(drives.position, angle, atol=2 * math.pi / 65536 / GEAR)
    assert np.all(np.isfinite(drives.last_rx))
    assert np.allclose(drives.torque_actual, 0.0)


def test_cia402_torque_zero_until_enabled_and_quick_stop_disable(cia_rig):
    rig, buses, side, devs = cia_rig
    drives = armed_cia(cia_rig)
    lockstep(drives, buses, side, np.full(4, 2.0), t=1.0)
    assert all(abs(d.torque) > 1.9 for d in all_devices(devs))
    # quick stop with the 0x605A = 2 set-up wrote: the torque ramps to zero over the drive's quick-stop time
    # (0.01 s on the device's clock), then SWITCH ON DISABLED, where the holding brake engages
    drives.quick_stop(buses)
    side.pump()
    assert [d.state for d in all_devices(devs)] == ["QUICK STOP ACTIVE"] * 4
    assert all(abs(d.torque) > 1.9 and not d.brake_engaged and not d.torque_enabled for d in all_devices(devs))
    side.pump(1.005)
    assert all(abs(d.torque) == pytest.approx(1.0, abs=0.01) for d in all_devices(devs))
    side.pump(1.010)
    assert [d.state for d in all_devices(devs)] == ["SWITCH ON DISABLED"] * 4
    assert all(d.torque == 0.0 and d.brake_engaged for d in all_devices(devs))
    lockstep(drives, buses, side, np.full(4, 2.0), t=1.011, cycles=2)  # no re-enable without poll_enable
    assert all(d.torque == 0.0 for d in all_devices(devs))
    assert all(state_name(int(s)) == "SWITCH ON DISABLED" for s in drives.status)
    for k in range(10):
        if drives.poll_enable(buses, k):
            break
        lockstep(drives, buses, side, np.zeros(4), t=1.02)
    assert drives.enabled.all()
    drives.disable(buses)
    side.pump()
    assert [d.state for d in all_devices(devs)] == ["READY TO SWITCH ON"] * 4


def test_cia402_fault_emcy_counted_and_reset(cia_rig):
    rig, buses, side, devs = cia_rig
    drives = armed_cia(cia_rig)
    dev = devs["drives_b"][1]  # axis 3
    side.send_all("drives_b", dev.inject_fault(0x2310))
    lockstep(drives, buses, side, np.full(4, 1.0))
    assert drives.counters["emcy"] == 1
    assert drives.error[3] == 0x2310 and drives.last_emcy[3][0] == 0x2310
    assert drives.fault[3] and not drives.enabled[3] and drives.enabled[:3].all()
    assert dev.torque == 0.0
    steps = 0
    while not drives.poll_enable(buses, steps) and steps < 20:
        lockstep(drives, buses, side, np.full(4, 1.0))
        steps += 1
    assert drives.enabled.all() and dev.state == "OPERATION ENABLED" and steps >= 3  # reset, then 2, 3, 4
    lockstep(drives, buses, side, np.full(4, 1.0))
    assert dev.torque == pytest.approx(1.0, abs=0.005) and dev.motor_torque == pytest.approx(-0.1, abs=5e-4)


def test_cia402_garbage_counted_not_raised(cia_rig):
    rig, buses, side, devs = cia_rig
    drives = Cia402Drives(rig)
    m = lambda i, d, **k: can.Message(arbitration_id=i, data=d, is_extended_id=False, **k)
    assert drives.handle("drives_a", m(0x181, bytes(6)), 1.0) is True
    assert drives.counters["rx"] == 1 and drives.last_rx[0] == 1.0
    assert drives.handle("drives_a", m(0x181, bytes(5)), 2.0) is True  # wrong DLC
    assert drives.handle("drives_a", m(0x281, bytes(8)), 2.0) is True
    assert drives.handle("drives_a", m(0x081, bytes(3)), 2.0) is True  # short EMCY
    assert drives.counters["bad_dlc"] == 3 and drives.last_rx[0] == 1.0
    assert drives.handle("drives_a", m(0x183, bytes(6)), 2.0) is False  # node 3 lives on drives_b
    assert drives.handle("drives_a", m(0x5FF, bytes(8)), 2.0) is False
    assert drives.handle("nowhere", m(0x181, bytes(6)), 2.0) is False
    assert (
        drives.handle("drives_a", can.Message(arbitration_id=0x181, data=bytes(6), is_extended_id=True), 2.0) is False
    )
    assert drives.counters["unknown_id"] == 4
    assert drives.handle("drives_a", m(0x701, bytes([0x05])), 2.0) and drives.nmt_state[0] == "OPERATIONAL"


def test_cia402_sdo_abort_and_silent_drive_raise_drive_error():
    class NoTorqueMode(Cia402Device):
        def _check_write(self, index, sub, value):
            return 0x06090030 if index == 0x6060 else super()._check_write(index, sub, value)

    rig = make_rig("cia402")
    buses = open_buses(rig["can"])
    devs = cia_devices(rig)
    devs["drives_b"][0] = NoTorqueMode(3, gear_ratio=GEAR, winding_sign=1)
    side = DeviceSide(rig, devs)
    side.boot()
    side.start()
    try:
        with pytest.raises(RigError, match=r"axis 2 \(node 3 on drives_b\) refused 0x6060:0"):
            make_drives(rig).setup(buses, timeout=1.0)
        side.stop()
        del devs["drives_b"][1]  # node 4 gone
        devs["drives_b"][0] = Cia402Device(3, gear_ratio=GEAR)
        side.boot()
        side.start()
        with pytest.raises(RigError, match=r"node 4 on drives_b\) did not answer SDO"):
            make_drives(rig).setup(buses, timeout=1.0)
    finally:
        side.close()
        close_buses(buses)


def test_cia402_send_failure_is_counted_not_raised(cia_rig):
    rig, buses, side, devs = cia_rig
    drives = Cia402Drives(rig)

    class Full(can.BusABC):
        def __init__(self):
            super().__init__(channel="full")

        def send(self, msg, timeout=None):
            raise can.CanOperationError("Transmit buffer full")

        def _recv_internal(self, timeout):
            return None, False

    bad = dict(buses, drives_b=Full())
    fails = drives.send(bad, np.ones(4))
    assert fails == 3  # two RPDOs + SYNC on drives_b
    assert drives.counters["send_fail"] == 3 and drives.counters["sent"] == 3
    bad["drives_b"].shutdown()


# ================================================================================================= ODrive
def odrive_devices(rig):
    d = rig["can"]["drives"]
    devs = {}
    for i, (b, n) in enumerate(zip(d["buses"], d["nodes"])):
        devs.setdefault(b, []).append(
            ODriveAxisDevice(n, gear_ratio=GEAR, winding_sign=SIGNS[i], encoder_ms=1, heartbeat_ms=20)
        )
    return devs


@pytest.fixture
def odrive_rig():
    rig = make_rig("odrive", nodes=(0, 1, 2, 3))
    buses = open_buses(rig["can"])
    devs = odrive_devices(rig)
    side = DeviceSide(rig, devs, tick_s=0.001)
    yield rig, buses, side, devs
    side.close()
    close_buses(buses)


def armed_odrive(odrive_rig):
    rig, buses, side, devs = odrive_rig
    drives = make_drives(rig)
    side.start()
    try:
        drives.setup(buses, timeout=10.0)
    finally:
        side.stop()
    t0 = time.monotonic() + 1000.0  # lockstep time from here on: after the pump thread's clock
    side.pump(t0)
    for k in range(50):
        t = t0 + k * 0.1  # past retry_s and the heartbeat period each step
        if drives.poll_enable(buses, t):
            break
        side.pump(t)  # Set_Axis_State in; heartbeat (state 8) out
        drives.drain(buses, t)
    drives.t_lockstep = t + 1.0
    return drives


def test_odrive_setup_enable_and_torque(odrive_rig):
    rig, buses, side, devs = odrive_rig
    drives = armed_odrive(odrive_rig)
    assert isinstance(drives, ODriveDrives)
    assert drives.axis_state_names() == ["CLOSED_LOOP_CONTROL"] * 4
    assert all(d.control_mode == 1 and d.input_mode == 1 and d.axis_state == 8 for d in all_devices(devs))
    tau = np.array([1.234, 2.0, -0.5, 7.5])
    lockstep(drives, buses, side, tau)
    applied = np.array([d.torque for d in all_devices(devs)])
    assert np.allclose(applied, tau, rtol=1e-6)  # float32
    motor = np.array([d.input_torque for d in all_devices(devs)])
    assert np.allclose(motor, np.array(SIGNS) * tau / GEAR, rtol=1e-6)
    lockstep(drives, buses, side, np.array([50.0, -50.0, float("nan"), 0.0]))
    assert [d.torque for d in all_devices(devs)] == pytest.approx([TMAX, -TMAX, 0.0, 0.0])
    assert drives.counters["clamped"] == 2 and drives.counters["nan_cmd"] == 1


def test_odrive_feedback_units_and_signs(odrive_rig):
    rig, buses, side, devs = odrive_rig
    drives = armed_odrive(odrive_rig)
    omega = np.array([3.0, -1.5, 0.25, 10.0])
    angle = np.array([1.0, 2.0, -3.0, 0.5])
    for d, w, a in zip(all_devices(devs), omega, angle):
        d.set_feedback(w, a)
    lockstep(drives, buses, side, np.zeros(4), t=drives.t_lockstep, cycles=2)
    assert np.allclose(drives.omega, omega, rtol=1e-6)
    assert np.allclose(drives.position, angle, rtol=1e-6)


def test_odrive_errors_estop_and_recovery(odrive_rig):
    rig, buses, side, devs = odrive_rig
    drives = armed_odrive(odrive_rig)
    dev = devs["drives_a"][1]
    t = drives.t_lockstep
    side.send_all("drives_a", dev.inject_error(0x20))
    drives.drain(buses, t)
    assert drives.fault[1] and not drives.enabled[1] and drives.error[1] == 0x20
    assert "axis_error=0x00000020" in drives.axis_state_names()[1]
    for _k in range(20):
        t += 0.1
        if drives.poll_enable(buses, t):
            break
        side.pump(t)
        drives.drain(buses, t)
    assert drives.enabled.all() and dev.axis_state == 8 and dev.axis_error == 0
    drives.quick_stop(buses)
    side.pump(t)
    drives.drain(buses, t)
    assert all(d.axis_state == 1 and d.axis_error == ODriveAxisDevice.ESTOP_ERROR for d in all_devices(devs))
    assert drives.fault.all()
    drives.disable(buses)
    side.pump(t)
    assert all(d.torque == 0.0 for d in all_devices(devs))


def test_odrive_garbage_counted_not_raised(odrive_rig):
    rig, buses, side, devs = odrive_rig
    drives = ODriveDrives(rig)
    m = lambda i, d: can.Message(arbitration_id=i, data=d, is_extended_id=False)
    enc0 = (0 << 5) | 0x09
    assert drives.handle("drives_a", m(enc0, struct.pack("<ff", 1.0, 2.0)), 1.0)
    assert drives.last_rx[0] == 1.0 and drives.omega[0] == pytest.approx(2 * 2 * math.pi / GEAR)
    assert drives.handle("drives_a", m(enc0, struct.pack("<ff", float("nan"), 2.0)), 2.0)
    assert drives.counters["garbage"] == 1 and drives.last_rx[0] == 1.0
    assert drives.handle("drives_a", m(enc0, bytes(4)), 2.0)
    assert drives.handle("drives_a", m((1 << 5) | 0x01, bytes(3)), 2.0)
    assert drives.counters["bad_dlc"] == 2
    assert not drives.handle("drives_a", m((9 << 5) | 0x09, bytes(8)), 2.0)
    assert not drives.handle("drives_a", m((2 << 5) | 0x09, bytes(8)), 2.0)  # node 2 is on drives_b
    assert drives.counters["unknown_id"] == 2


def test_odrive_silent_axis_raises_naming_it(odrive_rig):
    rig, buses, side, devs = odrive_rig
    del devs["drives_b"][1]
    side.start()
    try:
        with pytest.raises(RigError, match=r"axis 3 \(node 3 on drives_b\)"):
            make_drives(rig).setup(buses, timeout=0.3)
    finally:
        side.stop()


# ================================================================================================= load cells
def test_loadcell_struct_codec_matches_cantools():
    import cantools

    db = cantools.database.load_file(DBC)
    rng = random.Random(7)
    layout = compile_layout(DBC, ["LoadCells", "LoadCells2"])
    assert [(n, cid, dlc) for n, cid, dlc, *_ in layout] == [("LoadCells", 0x50, 8), ("LoadCells2", 0x51, 8)]
    for _name, cid, dlc, st, names, *_ in layout:
        for _ in range(200):
            data = bytes(rng.getrandbits(8) for _ in range(dlc))
            ref = db.decode_message(cid, data, scaling=False)
            assert list(st.unpack(data)) == [ref[s] for s in names]
            vals = {s: rng.randint(-32768, 32767) for s in names}
            assert st.pack(*(vals[s] for s in names)) == db.encode_message(cid, vals)


def test_loadcells_tension_and_amplifier_inverse():
    rig = make_rig()
    lc = LoadCells(rig)
    amp = LoadCellAmp(DBC, ["LoadCells"], rig["can"]["loadcells"]["offset"], rig["can"]["loadcells"]["gain"])
    tension = [12.345, 100.0, 0.5, 55.55]
    amp.set_tension(tension)
    (frame,) = amp.frames()
    assert lc.handle("sensors", frame, 3.0)
    raw = struct.unpack("<4h", frame.data)
    assert np.allclose(lc.tension, [g * r + o for g, r, o in zip(lc.gain, raw, lc.offset)])
    assert np.all(np.abs(lc.tension - tension) <= np.array(lc.gain) / 2 + 1e-12)
    assert np.all(lc.last_rx == 3.0)
    amp.set_tension([1e6, 0, 0, 0])  # over range: saturates, flagged on both sides
    assert lc.handle("sensors", amp.frames()[0], 4.0)
    assert amp.saturated == 1 and lc.counters["saturated"] == 1
    # a saturated count is not a measurement: the cell keeps its last valid tension and time (the load-cell
    # timeout acts on a cell that stays saturated); the other cells are read
    assert lc.raw[0] == raw[0] and lc.tension[0] == pytest.approx(lc.gain[0] * raw[0] + lc.offset[0])
    assert lc.last_rx[0] == 3.0 and np.all(lc.last_rx[1:] == 4.0)
    assert lc.range_max == pytest.approx(min(g * 32766 + o for g, o in zip(lc.gain, lc.offset)))


def test_loadcells_bad_frames_and_config():
    rig = make_rig()
    lc = LoadCells(rig)
    assert lc.handle("sensors", can.Message(arbitration_id=0x50, data=bytes(6), is_extended_id=False), 1.0)
    assert lc.counters["bad_dlc"] == 1 and np.all(np.isinf(lc.last_rx))
    assert not lc.handle("sensors", can.Message(arbitration_id=0x51, data=bytes(8), is_extended_id=False), 1.0)
    assert not lc.handle("drives_a", can.Message(arbitration_id=0x50, data=bytes(8), is_extended_id=False), 1.0)
    assert lc.counters["unknown_id"] == 2
    r = copy.deepcopy(rig)
    r["can"]["loadcells"]["gain"] = [0.01] * 3
    with pytest.raises(ConfigError, match=r"\[can.loadcells\].gain must be a list of 4"):
        LoadCells(r)
    r = copy.deepcopy(rig)
    r["can"]["loadcells"]["message"] = "Nope"
    with pytest.raises(ConfigError, match="'Nope' is not in"):
        LoadCells(r)
    r = copy.deepcopy(rig)  # 8 cables: two frames
    r["can"]["loadcells"].update(message=["LoadCells", "LoadCells2"], offset=[0.0] * 8, gain=[0.1] * 8)
    lc8 = LoadCells(r)
    assert lc8.n == 8 and lc8.rx_ids() == {"sensors": [0x50, 0x51]}
    lc8.handle(
        "sensors", can.Message(arbitration_id=0x51, data=struct.pack("<4h", 1, 2, 3, 4), is_extended_id=False), 1.0
    )
    assert np.allclose(lc8.tension, [0, 0, 0, 0, 0.1, 0.2, 0.3, 0.4])


# ================================================================================================= router
def test_frame_router_dispatch_unclaimed_and_bus_off():
    rig = make_rig("cia402", plan="single", lc_bus="drives_a")
    buses = open_buses(rig["can"])
    peer = can.Bus(interface="virtual", channel=rig["can"]["buses"]["drives_a"]["channel"])
    try:
        drives, lc = Cia402Drives(rig), LoadCells(rig)
        router = FrameRouter(buses, [drives, lc])
        for m in (
            can.Message(arbitration_id=0x50, data=struct.pack("<4h", 100, 0, 0, 0), is_extended_id=False),
            can.Message(arbitration_id=0x182, data=struct.pack("<Hi", 0x0237, 1000), is_extended_id=False),
            can.Message(arbitration_id=0x333, data=b"x", is_extended_id=False),
            can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8)),
        ):
            peer.send(m)
        assert router.drain(5.0) == 4
        c = router.counters["drives_a"]
        assert c["rx"] == 4 and c["unclaimed"] == 1 and c["error_frames"] == 1
        assert router.bus_off["drives_a"]
        assert lc.tension[0] == pytest.approx(1.0 + 0.01 * 100)
        assert drives.enabled[1] and drives.omega[1] == pytest.approx(-1 * 2 * math.pi / GEAR)
        assert drives.counters["unknown_id"] == 0  # the router never offers other consumers' ids
        peer.send(can.Message(arbitration_id=0x100, is_error_frame=True, data=bytes(8)))
        router.drain(6.0)
        assert not router.bus_off["drives_a"]
        with pytest.raises(ConfigError, match="claimed twice"):
            FrameRouter(buses, [drives, Cia402Drives(rig)])
    finally:
        peer.shutdown()
        close_buses(buses)


def test_frame_router_reads_every_time_a_bus_it_does_not_read_from_its_socket():
    """A python-can bus with a descriptor of its own but frames buffered inside python-can (slcan's serial
    buffer, say) is not polled: its frames are read every drain, although its descriptor never becomes ready."""
    import os

    r, w = os.pipe()

    class Buffered(can.BusABC):
        def __init__(self):
            super().__init__(channel="buffered")
            self.queue = [can.Message(arbitration_id=0x50, data=struct.pack("<4h", 100, 0, 0, 0), is_extended_id=False)]

        def fileno(self):
            return r  # never readable

        def send(self, msg, timeout=None):
            pass

        def _recv_internal(self, timeout):
            return (self.queue.pop(0) if self.queue else None), False

    bus = Buffered()
    try:
        rig = make_rig("cia402", plan="single", lc_bus="drives_a")
        lc = LoadCells(rig)
        router = FrameRouter({"drives_a": bus}, [lc])
        assert not router._by_fd and len(router._unpolled) == 1
        assert router.drain(1.0) == 1 and lc.tension[0] == pytest.approx(1.0 + 0.01 * 100)
    finally:
        bus.shutdown()
        os.close(r)
        os.close(w)


def test_cia402_blocking_enable_and_timeout(cia_rig):
    rig, buses, side, devs = cia_rig
    drives = make_drives(rig)
    side.start()
    try:
        drives.setup(buses, timeout=10.0)
        drives.enable(buses, timeout=10.0)
        assert drives.enabled.all() and drives.axis_state_names() == ["OPERATION ENABLED"] * 4
        drives.disable(buses)
        devs["drives_a"][0].state = "FAULT"  # a fault that cannot be reset: latched below
        devs["drives_a"][0]._controlword = lambda cw: None
        with pytest.raises(RigError, match=r"axis 0 \(node 1 on drives_a\): FAULT"):
            drives.enable(buses, timeout=0.2)
    finally:
        side.stop()


# ================================================================================================= socketcan fast path
def test_socketcan_fast_reader_and_sender_on_a_stand_in_socket():
    """drivers.socketcan_fast on a Unix datagram socket carrying struct can_frame (the host has no AF_CAN; the
    VM test compares it with python-can on vcan0, kernel timestamps included): plain frames as (id, data, t),
    the others as python-can's Messages; the sender refreshes the payload of its reused frame; a full queue is
    a CanOperationError."""
    import socket

    from can.interfaces.socketcan.socketcan import build_can_frame

    from drivers import socketcan_fast as F

    class FakeBus:
        channel = "vcan0"

        def __init__(self, sock):
            self.socket = sock

        def send(self, msg, timeout=None):
            raise AssertionError("the fast sender used python-can's send without a timeout")

    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        bus = FakeBus(a)
        read = F.raw_reader(bus)
        assert read() is None
        frames = [
            can.Message(arbitration_id=0x181, data=bytes([0x37, 2, 16, 0, 0, 0]), is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDE, data=b"ext", is_extended_id=True),
            can.Message(arbitration_id=0x120, is_remote_frame=True, dlc=3, is_extended_id=False),
            can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8, data=bytes(8), is_extended_id=False),
        ]
        for m in frames:
            b.send(build_can_frame(m))
        got = [read() for _ in frames]
        assert read() is None
        # (no SO_TIMESTAMPNS on this socket: the plain frame too comes as a Message, stamped now)
        for g, m in zip(got, frames):
            assert isinstance(g, can.Message) and g.channel == "vcan0" and abs(g.timestamp - time.time()) < 5
            for slot in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc"):
                assert getattr(g, slot) == getattr(m, slot), slot
            assert bytes(g.data) == bytes(m.data)
        cmd = can.Message(arbitration_id=0x201, data=bytearray(4), is_extended_id=False)
        send = F.frame_sender(bus, cmd)
        for k in range(3):
            struct.pack_into("<Hh", cmd.data, 0, 0x0F, 100 * k - 100)
            send(0.0)
            assert b.recv(100) == build_can_frame(cmd)
        cmd.data = bytearray(b"\x01\x02\x03\x04\x05\x06")
        send(0.0)
        assert b.recv(100) == build_can_frame(cmd)
        a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1)  # fill the queue: a counted failure, no wait
        with pytest.raises(can.CanOperationError):
            for _ in range(100000):
                send(0.0)
        while True:  # empty b's queue, then close it: a
            try:  # read at end of file is an error
                b.recv(100, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
        b.close()
        with pytest.raises(can.CanOperationError, match="no CAN frame"):
            read()
    finally:
        a.close()
        b.close()


class _RecordingBus:
    """A bus that keeps what is sent to it."""

    def __init__(self):
        self.sent: list[can.Message] = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)


@pytest.mark.parametrize("cls", [Cia402Drives, ODriveDrives])
def test_frames_on_an_fd_bus_are_fd_with_brs_and_classic_elsewhere(cls):
    """fd = true on drives_a only: every frame the group sends there (command, SYNC, heartbeat, NMT start, ODrive
    commands) is CAN FD with bit rate switching, with the same id and bytes as the classic frame; drives_b
    stays classic."""
    protocol = "cia402" if cls is Cia402Drives else "odrive"
    classic_rig = make_rig(protocol, plan="split")
    fd_rig = copy.deepcopy(classic_rig)
    fd_rig["can"]["buses"]["drives_a"].update(fd=True, data_bitrate=5_000_000)
    groups = []
    for rig in (classic_rig, fd_rig):
        g = cls(rig)
        g.enabled[:] = True
        groups.append(g)
    tau = [1.5, -2.0, 3.25, 0.5]
    classic = [(b, m.arbitration_id, bytes(m.data), m.is_fd) for b, m in groups[0].command_frames(tau)]
    fd = [(b, m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch) for b, m in groups[1].command_frames(tau)]
    assert [c[:3] for c in classic] == [f[:3] for f in fd]
    assert not any(c[3] for c in classic)
    assert all(f[3] == f[4] == (f[0] == "drives_a") for f in fd)
    assert any(f[0] == "drives_a" for f in fd) and any(f[0] == "drives_b" for f in fd)
    if protocol == "cia402":
        assert any(f[1] == 0x080 and f[0] == "drives_a" and f[3] for f in fd)  # the drive bus's SYNC
        hb = groups[1]._hb_frames
        assert sorted(b for b, _ in hb) == ["drives_a", "drives_b"]
        assert all(m.is_fd == m.bitrate_switch == (b == "drives_a") for b, m in hb)
        buses = {"drives_a": _RecordingBus(), "drives_b": _RecordingBus()}
        groups[1].nmt_state = ["STOPPED"] * 4
        assert groups[1].start_stopped_nodes(buses) == [0, 1, 2, 3]
        assert [(m.arbitration_id, bytes(m.data), m.is_fd) for m in buses["drives_a"].sent] == [
            (0x000, bytes([1, 1]), True),
            (0x000, bytes([1, 2]), True),
        ]
        assert [m.is_fd for m in buses["drives_b"].sent] == [False, False]
    else:
        buses = {"drives_a": _RecordingBus(), "drives_b": _RecordingBus()}
        groups[1].quick_stop(buses)
        assert buses["drives_a"].sent and buses["drives_b"].sent
        assert all(m.is_fd and m.bitrate_switch for m in buses["drives_a"].sent)
        assert not any(m.is_fd for m in buses["drives_b"].sent)
