"""ODrive CANSimple firmware identification, frame layouts per firmware, and the axis watchdog: the driver's check
over RxSdo/TxSdo and the emulated axis' reaction (drivers/odrive.py, sim_bus/devices.py ODriveAxisDevice)."""

from __future__ import annotations

import struct
import threading
import time
import uuid

import can
import pytest

from cdpr_rt.errors import RigError
from drivers.odrive import AXIS_ERROR_WATCHDOG_TIMER_EXPIRED, CMD_HEARTBEAT, ODriveDrives, can_id, watchdog_policy
from sim_bus.devices import ODriveAxisDevice

EP = (310, 311)
SIGNS = [1, -1, 1, -1]


def _rig(watchdog="required", timeout=0.1, endpoints=EP, firmware="auto"):
    tag = uuid.uuid4().hex[:8]
    drives = {
        "protocol": "odrive",
        "buses": ["d", "d", "d", "d"],
        "nodes": [1, 2, 3, 4],
        "winding_sign": SIGNS,
        "firmware": firmware,
    }
    if endpoints is not None:
        drives["watchdog_endpoints"] = list(endpoints)
    return {
        "rig": {"name": "wd", "dof": 3},
        "control": {"period": 0.001},
        "actuator": {"pulley_radius": 0.04, "gear_ratio": 10.0, "rated_torque": 2.0, "max_torque": 20.0},
        "can": {
            "buses": {"d": {"interface": "virtual", "channel": f"{tag}_d", "bitrate": 1_000_000}},
            "drives": drives,
        },
        "safety": {"drive_watchdog": watchdog, "drive_watchdog_timeout": timeout},
    }


class _Side:
    """The axes' end of a python-can virtual bus, served from a thread with a tick every ms of wall time."""

    def __init__(self, rig, devs):
        self.bus = can.Bus(interface="virtual", channel=rig["can"]["buses"]["d"]["channel"])
        self.devs = devs
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        t0 = time.monotonic()
        while not self._stop.is_set():
            while (m := self.bus.recv(0)) is not None:
                for d in self.devs:
                    for r in d.on_frame(m):
                        self.bus.send(r)
            for d in self.devs:
                for r in d.tick(time.monotonic() - t0):
                    self.bus.send(r)
            time.sleep(0.001)

    def __enter__(self):
        self._th.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._th.join(2.0)
        self.bus.shutdown()


def _devs(firmware=(0, 6, 9), wd=True, wdt=0.05, endpoints=EP):
    return [
        ODriveAxisDevice(
            n,
            gear_ratio=10.0,
            winding_sign=SIGNS[n - 1],
            encoder_ms=1,
            heartbeat_ms=20,
            firmware=firmware,
            enable_watchdog=wd,
            watchdog_timeout=wdt,
            endpoints=endpoints,
        )
        for n in (1, 2, 3, 4)
    ]


def _setup(rig, devs):
    buses = {"d": can.Bus(interface="virtual", channel=rig["can"]["buses"]["d"]["channel"])}
    drives = ODriveDrives(rig)
    try:
        with _Side(rig, devs):
            drives.setup(buses, timeout=1.0)
    finally:
        buses["d"].shutdown()
    return drives


def test_setup_reads_version_and_accepts_a_fitting_watchdog():
    drives = _setup(_rig(), _devs())
    assert drives.firmware == [(0, 6, 9)] * 4 and not any(drives._fw05)


@pytest.mark.parametrize(
    "wd,wdt,what",
    [(False, 0.05, "watchdog off"), (True, 0.5, "watchdog_timeout 0.5 s"), (True, 0.001, "watchdog_timeout 0.001 s")],
)
def test_setup_refuses_a_watchdog_that_does_not_fit(wd, wdt, what):
    with pytest.raises(RigError) as e:
        _setup(_rig(), _devs(wd=wd, wdt=wdt))
    msg = str(e.value)
    assert what in msg and "odrv0.axis0.config.enable_watchdog = True" in msg and "axis 0 (node 1)" in msg


def test_firmware_05_is_refused_naming_odrivetool_and_decoded_in_its_layout():
    with pytest.raises(RigError, match="firmware 0.5 has no parameter access.*odrivetool.*drive_watchdog"):
        _setup(_rig(), _devs(firmware=(0, 5, 6)))
    drives = _setup(_rig(watchdog="off"), _devs(firmware=(0, 5, 6)))
    assert drives._fw05 == [True] * 4 and drives.firmware == [None] * 4
    # 0.5 heartbeat: axis_error, axis_state, motor/encoder flags, controller flag bit 0, trajectory done bit 7
    hb = struct.pack("<IBBBB", 0x800, 1, 1, 0, 0x81)
    drives.handle("d", can.Message(arbitration_id=can_id(2, CMD_HEARTBEAT), is_extended_id=False, data=hb), 1.0)
    assert drives.error[1] == 0x800 and drives.status[1] == 1 and drives.fault[1] and drives.trajectory_done[1]
    # the same bytes in 0.6 layout: byte 5 is procedure_result, byte 6 trajectory_done
    d6 = _setup(_rig(), _devs())
    d6.handle(
        "d",
        can.Message(
            arbitration_id=can_id(2, CMD_HEARTBEAT), is_extended_id=False, data=struct.pack("<IBBBx", 0, 8, 0, 1)
        ),
        1.0,
    )
    assert d6.enabled[1] and d6.trajectory_done[1]


def test_missing_endpoints_refused_off_warns(caplog):
    with pytest.raises(RigError, match="watchdog_endpoints"):
        _setup(_rig(endpoints=None), _devs())
    with caplog.at_level("WARNING", logger="drivers.odrive"):
        _setup(_rig(watchdog="off", endpoints=None), _devs())
    assert any(
        "drive_watchdog" in r.getMessage() and "odrv0.axis0.config.enable_watchdog" in r.getMessage()
        for r in caplog.records
    )


def test_policy_keys_are_checked():
    assert watchdog_policy({}) == ("required", 0.1)
    with pytest.raises(ValueError, match="drive_watchdog"):
        watchdog_policy({"safety": {"drive_watchdog": "maybe"}})
    with pytest.raises(ValueError, match="drive_watchdog_timeout"):
        watchdog_policy({"safety": {"drive_watchdog_timeout": -1}})


def test_emulated_watchdog_expires_without_input_frames():
    """Closed loop, torque frames every ms: running; the frames stop: IDLE with WATCHDOG_TIMER_EXPIRED one
    timeout later (tick clock), heartbeat at once, torque 0, brake engaged; re-arming needs Clear_Errors."""
    d = ODriveAxisDevice(1, enable_watchdog=True, watchdog_timeout=0.05)
    mk = lambda cmd, data=b"": can.Message(arbitration_id=can_id(1, cmd), is_extended_id=False, data=data)  # noqa: E731
    d.on_frame(mk(0x0B, struct.pack("<II", 1, 1)))
    d.on_frame(mk(0x07, struct.pack("<I4x", 8)))
    assert d.axis_state == 8 and not d.brake_engaged
    t = 0.0
    for _ in range(200):
        t += 0.001
        d.on_frame(mk(0x0E, struct.pack("<f4x", 0.5)))
        d.tick(t)
    assert d.axis_state == 8 and d.motor_torque == pytest.approx(0.5)
    t_last = t
    out = []
    while d.axis_state == 8 and t < 1.0:
        t += 0.001
        out = d.tick(t)
    assert d.axis_state == 1 and d.axis_error & AXIS_ERROR_WATCHDOG_TIMER_EXPIRED
    assert t - t_last == pytest.approx(0.051, abs=1.5e-3)
    assert any(m.arbitration_id == can_id(1, CMD_HEARTBEAT) for m in out)
    assert d.torque == 0.0 and d.brake_engaged
    d.on_frame(mk(0x07, struct.pack("<I4x", 8)))
    assert d.axis_state == 1  # refused while the error is latched
    d.on_frame(mk(0x18, b"\x00"))
    d.on_frame(mk(0x07, struct.pack("<I4x", 8)))
    assert d.axis_state == 8


def test_emulated_watchdog_off_keeps_running():
    d = ODriveAxisDevice(1, enable_watchdog=False, watchdog_timeout=0.05)
    d.control_mode, d.axis_state, d.input_torque = 1, 8, 0.5
    for k in range(1000):
        d.tick(k * 0.001)
    assert d.axis_state == 8 and d.motor_torque == 0.5


def test_emulated_sdo_read_write_and_version():
    d = ODriveAxisDevice(3, firmware=(0, 6, 10), enable_watchdog=False, watchdog_timeout=0.0, endpoints=EP)
    mk = lambda cmd, data=b"", rtr=False: can.Message(
        arbitration_id=can_id(3, cmd),
        is_extended_id=False,  # noqa: E731
        data=data,
        is_remote_frame=rtr,
        dlc=8 if rtr else len(data),
    )
    v = d.on_frame(mk(0x00, rtr=True))[0]
    assert tuple(v.data[4:7]) == (0, 6, 10)
    assert d.on_frame(mk(0x04, struct.pack("<BHB4s", 1, EP[0], 0, b"\x01\0\0\0"))) == []
    assert d.on_frame(mk(0x04, struct.pack("<BHB4s", 1, EP[1], 0, struct.pack("<f", 0.08)))) == []
    r = d.on_frame(mk(0x04, struct.pack("<BHB4s", 0, EP[1], 0, b"\0\0\0\0")))[0]
    assert r.arbitration_id == can_id(3, 0x05)
    _z, ep, _z2, val = struct.unpack("<BHB4s", bytes(r.data))
    assert ep == EP[1] and struct.unpack("<f", val)[0] == pytest.approx(0.08) and d.enable_watchdog
    assert d.on_frame(mk(0x04, struct.pack("<BHB4s", 0, 999, 0, b"\0\0\0\0"))) == []  # unknown endpoint
    old = ODriveAxisDevice(3, firmware=(0, 5, 6))
    assert old.on_frame(mk(0x00, rtr=True)) == []
