"""python-can's own configuration for the rig's buses (a config context, a table without ``interface``, the
environment, can.rc, the config files), and bus-off read from ``bus.state`` where the interface reports it."""

from __future__ import annotations

import os
import re
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from cdpr_rt.config import load_rig
from cdpr_rt.errors import ConfigError
from cdpr_rt.runtime.preflight import check_can
from drivers import budget as bud
from drivers.bus import FrameRouter, bus_kwargs, close_buses, open_buses, python_can_config, reports_state

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
PYCAN_ENV = ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")


@pytest.fixture
def pycan(monkeypatch, tmp_path):
    """python-can's configuration sources emptied: no can.rc, no CAN_* environment, one config file of our own
    (``conf``, absent until written), so the machine's ~/.canrc or /etc/can.conf cannot leak in."""
    monkeypatch.setattr(can, "rc", {})
    for name in list(os.environ):
        if name.startswith(PYCAN_ENV):
            monkeypatch.delenv(name)
    conf = tmp_path / "can.conf"
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(conf)])
    return conf


def _rig_without(tmp_path, drop=("interface",), extra="") -> Path:
    """config/sim_planar4.toml as one file with the keys ``drop`` removed from its bus tables and ``extra``
    added to each of them."""
    text = (CONFIG / "sim_planar4.toml").read_text()
    text = text.replace('extends = "paper_planar4.toml"', f'extends = "{CONFIG / "paper_planar4.toml"}"')
    text = text.replace('dbc = "can/loadcells.dbc"', f'dbc = "{CONFIG / "can/loadcells.dbc"}"')
    for key in drop:
        text = re.sub(rf"^{key} = .*\n", "", text, flags=re.M)
    if extra:
        text = re.sub(r"^(\[can\.buses\.\w+\]\n)", rf"\1{extra}\n", text, flags=re.M)
    p = tmp_path / "rig.toml"
    p.write_text(text)
    return p


# ================================================================================================= configuration
def test_table_without_interface_takes_python_can_environment(pycan, monkeypatch):
    chan = uuid.uuid4().hex[:8]
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    cfg = {"channel": chan}
    assert bus_kwargs("a", cfg) == {"channel": chan}  # python-can fills in the rest when it opens the bus
    assert python_can_config("a", cfg) == {"interface": "virtual", "channel": chan, "bitrate": 500000}
    buses = open_buses({"buses": {"a": cfg}})
    try:
        assert isinstance(buses["a"], can.interfaces.virtual.VirtualBus)
        peer = can.Bus(interface="virtual", channel=chan)
        peer.send(can.Message(arbitration_id=0x51, data=b"\x01", is_extended_id=False))
        assert buses["a"].recv(1.0).arbitration_id == 0x51
        peer.shutdown()
    finally:
        close_buses(buses)


def test_context_selects_a_section_of_the_config_file_and_its_environment(pycan, monkeypatch):
    chan = uuid.uuid4().hex[:8]
    pycan.write_text(f"[default]\ninterface = socketcan\n\n[cdprk]\ninterface = virtual\nchannel = {chan}\n")
    monkeypatch.setenv("CAN_BITRATE_cdprk", "250000")
    cfg = {"context": "cdprk"}
    assert bus_kwargs("a", cfg) == {"config_context": "cdprk"}
    assert python_can_config("a", cfg) == {"interface": "virtual", "channel": chan, "bitrate": 250000}
    # without the context the [default] section applies; the table's own keys win over every source
    assert python_can_config("a", {})["interface"] == "socketcan"
    assert python_can_config("a", {"context": "cdprk", "interface": "sim_bus"})["interface"] == "sim_bus"
    buses = open_buses({"buses": {"a": cfg}})
    try:
        assert buses["a"].channel_id == chan
    finally:
        close_buses(buses)


def test_can_rc_applies(pycan, monkeypatch):
    monkeypatch.setattr(can, "rc", {"interface": "virtual", "bitrate": 125000})
    assert python_can_config("a", {"channel": "x"})["bitrate"] == 125000


def test_missing_interface_names_the_key_and_where_python_can_looked(pycan):
    for cfg, needles in (
        ({"channel": "x"}, ("CAN_INTERFACE", str(pycan), "[default]")),
        ({"context": "cdprk"}, ("CAN_INTERFACE_cdprk", "CAN_INTERFACE /", str(pycan), "[cdprk] then [default]")),
        ({"interface": "virtual", "ignore_config": True, "context": "cdprk"}, ()),
    ):
        if cfg.get("ignore_config"):
            assert python_can_config("a", cfg)["interface"] == "virtual"
            continue
        with pytest.raises(ConfigError) as e:
            bus_kwargs("a", cfg)
        assert e.value.key == "can.buses.a.interface"
        assert str(e.value).startswith("[can.buses.a].interface is missing and python-can found no interface")
        for n in needles:
            assert n in str(e.value)
    with pytest.raises(ConfigError, match="ignore_config") as e:
        python_can_config("a", {"ignore_config": True})
    pycan.write_text("[default]\ninterface = no_such_interface_xyz\n")
    with pytest.raises(ConfigError, match="does not know the interface named in the table, can.rc") as e:
        bus_kwargs("a", {})
    assert e.value.key == "can.buses.a.interface"
    with pytest.raises(ConfigError, match="context must be a non-empty string") as e:
        bus_kwargs("a", {"interface": "virtual", "context": 3})
    assert e.value.key == "can.buses.a.context"


def test_malformed_can_config_environment_is_a_config_error(pycan, monkeypatch):
    monkeypatch.setenv("CAN_CONFIG", "{not json")
    with pytest.raises(ConfigError, match=r"\[can.buses.a\]: python-can's configuration .* is invalid") as e:
        python_can_config("a", {"interface": "virtual"})
    assert e.value.key == "can.buses.a"


def test_budget_takes_the_bitrate_python_can_resolves(pycan, monkeypatch):
    from tests.test_drivers import make_rig

    rig = make_rig("cia402", plan="split")
    ref = bud.compute_budget(rig)
    for b in rig["can"]["buses"].values():
        del b["bitrate"], b["interface"]
        b["context"] = "cdprk"
    monkeypatch.setenv("CAN_INTERFACE_cdprk", "virtual")
    with pytest.raises(ConfigError, match="neither the table nor python-can's configuration sets it") as e:
        bud.compute_budget(rig)
    assert e.value.key == "can.buses.drives_a.bitrate"
    monkeypatch.setenv("CAN_BITRATE_cdprk", "500000")
    got = bud.compute_budget(rig)
    for name, b in got.items():
        assert b.bitrate == 500_000
        assert b.load == pytest.approx(2 * ref[name].load)  # the same frames at half the bitrate
    monkeypatch.setenv("CAN_BITRATE_cdprk", "fast")
    with pytest.raises(ConfigError, match="from python-can's configuration"):
        bud.compute_budget(rig)


def test_preflight_refuses_a_rig_whose_buses_have_no_interface(pycan, monkeypatch, tmp_path):
    p = _rig_without(tmp_path, drop=("interface", "bitrate"), extra='context = "cdprk"')
    rig = load_rig(p)  # the schema accepts tables without interface and bitrate
    with pytest.raises(ConfigError) as e:
        check_can(rig)
    msg = str(e.value)
    assert msg.startswith(f"{p}: [can.buses.drives_a].interface is missing") and "CAN_INTERFACE_cdprk" in msg
    assert e.value.key == "can.buses.drives_a.interface"
    pycan.write_text("[cdprk]\ninterface = sim_bus\nbitrate = 1000000\n")
    budgets = check_can(rig)
    ref = check_can(load_rig(CONFIG / "sim_planar4.toml"))
    assert {n: (b.bitrate, round(b.load, 9)) for n, b in budgets.items()} == {
        n: (b.bitrate, round(b.load, 9)) for n, b in ref.items()
    }


# ================================================================================================= bus state
class StateBus(can.BusABC):
    """A bus whose interface reports its state (as ixxat or etas do): ``state`` is what the test sets."""

    def __init__(self, channel="state", **kwargs):
        self._st = can.BusState.ACTIVE
        self.reads = 0
        self.fail = False
        super().__init__(channel=channel, **kwargs)

    @property
    def state(self):
        self.reads += 1
        if self.fail:
            raise can.CanOperationError("adapter gone")
        return self._st

    @state.setter
    def state(self, st):
        self._st = st

    def send(self, msg, timeout=None):
        pass

    def _recv_internal(self, timeout):
        return None, False


def test_router_reads_bus_off_from_bus_state_every_state_every_drains():
    sb = StateBus()
    virt = can.Bus(interface="virtual", channel=uuid.uuid4().hex[:8])
    try:
        assert reports_state(sb) and not reports_state(virt)
        wrapped = can.ThreadSafeBus(interface="virtual", channel=uuid.uuid4().hex[:8])
        assert not reports_state(wrapped)
        wrapped.shutdown()
        router = FrameRouter({"s": sb, "v": virt}, [], state_every=10)
        assert router.state_polled == ["s"]
        for _ in range(9):
            router.drain(0.0)
        assert sb.reads == 0
        router.drain(0.0)
        assert sb.reads == 1 and not router.bus_off["s"]  # read at the 10th drain: ACTIVE
        sb.state = can.BusState.ERROR
        for _ in range(9):
            router.drain(0.0)
        assert not router.bus_off["s"] and sb.reads == 1  # not read between
        router.drain(0.0)
        assert router.bus_off == {"s": True, "v": False} and sb.reads == 2
        sb.state = can.BusState.PASSIVE  # error passive is not bus-off: the bus-off the state set clears
        for _ in range(10):
            router.drain(0.0)
        assert not router.bus_off["s"]
        # a bus-off an error frame reported waits for its "restarted" frame, whatever the state says
        router.dispatch("s", can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8)), 0.0)
        for _ in range(20):
            router.drain(0.0)
        assert router.bus_off["s"]
        router.dispatch("s", can.Message(arbitration_id=0x100, is_error_frame=True, data=bytes(8)), 0.0)
        assert not router.bus_off["s"]
        sb.fail = True
        for _ in range(10):
            router.drain(0.0)
        assert router.state_fail["s"] == 1 and not router.bus_off["s"]
    finally:
        virt.shutdown()
        sb.shutdown()


class _Reported:
    """What an interface that reports its state says: ERROR once ``off`` is set."""

    def __init__(self):
        self.off = False

    @property
    def state(self):
        return can.BusState.ERROR if self.off else can.BusState.ACTIVE


def test_bus_off_from_bus_state_trips_the_loop_in_lockstep(tmp_path):
    """The closed loop on the simulated rig, with the sensor bus's state read as an interface that reports it
    would be: bus-off read from ``bus.state`` trips ``bus_off`` within ``state_every`` cycles, the drives end
    disabled."""
    from tests.lockstep_rig import run_injected

    rep = _Reported()
    seen = {}

    def step(inj, tr):
        router = inj.rt.router
        if not seen:
            router.watch_state("sensors", rep)
            seen["every"] = router.state_every
        if tr >= 0.3:
            rep.off = True
            inj.mark()

    run = run_injected(step, 2.0, tmp_path=tmp_path)
    assert not run.hung and run.error is None, run.error
    assert (
        run.result["state"] == "fault" and run.trigger == "bus_off" and run.fault["reason"] == "bus sensors is bus-off"
    )
    assert run.t_inject <= run.t_fault <= run.t_inject + (seen["every"] + 2) * 1e-3
    assert run.runtime.router.bus_off["sensors"] and not run.runtime.router.bus_off["drives_a"]
    # the sensor bus is only read as bus-off: the drives' buses carry the safe sequence to its end
    drives = run.robot_final["drives"]
    assert all("OPERATION ENABLED" not in d for d in drives), drives
    assert np.allclose(run.robot_final["tau_m"], 0.0)
