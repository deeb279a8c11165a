"""The CAN FD rig (config/sim_planar4_fd.toml: four CiA 402 axes on one FD bus): within the bus budget where the
same bus classic is refused, and the closed loop on sim_bus in lockstep with every frame on that bus CAN FD and
the bus time it took under 70 % of the simulated time."""

from __future__ import annotations

import collections
import copy
import threading

import can
import numpy as np
import pytest

from cdpr_rt.config import load_rig
from cdpr_rt.errors import ConfigError
from cdpr_rt.runtime.loop import Runtime
from drivers import budget as bud
from sim_bus.control import HubControl
from sim_bus.rig import simulated_rig
from tests.conftest import CONFIG

RIG = CONFIG / "sim_planar4_fd.toml"
DRIVE_BUS = "drives_a"
pytestmark = pytest.mark.slow


def test_fd_rig_passes_the_budget_that_refuses_it_classic():
    rig = load_rig(RIG)
    b = bud.check_budget(rig.raw)[DRIVE_BUS]
    assert b.fd and 0.4 < b.load < 0.7, b.load
    classic = copy.deepcopy(rig.raw)
    classic["can"]["buses"][DRIVE_BUS]["fd"] = False
    with pytest.raises(ConfigError, match=DRIVE_BUS):
        bud.check_budget(classic)


class _Tap(can.Listener):
    """Counts every frame another node put on the bus, by (id, is_fd, bitrate_switch)."""

    def __init__(self):
        self.seen = collections.Counter()
        self.lock = threading.Lock()

    def on_message_received(self, msg):
        if not msg.is_error_frame:
            with self.lock:
                self.seen[(msg.arbitration_id, msg.is_fd, msg.bitrate_switch)] += 1


def _lockstep_run(path, workdir, duration, during=None):
    """A lockstep closed-loop run of the rig at ``path``: (result, series, what ``during(sim, rt, run)``
    returned, the period)."""
    rig = load_rig(path)
    rig.raw.pop("telemetry", None)
    workdir.mkdir()
    with simulated_rig(path, rig, make_runtime=Runtime, lockstep=True, ideal=True, workdir=workdir) as (rt, sim):
        res, extra = during(sim, rt, lambda: rt.run(duration)) if during else (rt.run(duration), None)
        T = rt.T
    return res, {k: np.asarray(v) for k, v in rt.series.items()}, extra, T


def test_fd_rig_closed_loop_in_lockstep_sends_only_fd_frames_under_70_percent(tmp_path):
    """The FD rig runs the same closed loop as the classic default rig (lockstep, ideal sensors: every series
    bit-identical; the buses carry the same bytes), every frame on its FD bus, set-up included, is CAN FD with
    bit rate switching, and those frames took under 70 % of the simulated time on the bus."""
    duration = 2.0

    def tapped(sim, rt, run):
        tap_bus = can.Bus(interface="sim_bus", channel=DRIVE_BUS, socket_path=sim.socket)
        tap = _Tap()
        notifier = can.Notifier(tap_bus, [tap], timeout=0.05)
        try:
            with HubControl(sim.socket, timeout=10.0) as hc:
                hc.reset_stats(DRIVE_BUS)
                res = run()
                return res, (tap, hc.stats(DRIVE_BUS), hc.stats("sensors"))
        finally:
            notifier.stop()
            tap_bus.shutdown()

    ref, ref_series, _, _ = _lockstep_run(CONFIG / "sim_planar4.toml", tmp_path / "classic", duration)
    res, series, (tap, st, sensors), T = _lockstep_run(RIG, tmp_path / "fd", duration, tapped)
    assert res["faults"] == [] and res["state"] == "stopped", res["faults"]
    assert res["cycles"] == ref["cycles"]
    assert series.keys() == ref_series.keys() and len(series["t"]) > 0.9 * duration * 100
    for k in series:
        assert np.array_equal(series[k], ref_series[k]), k
    # every frame on the FD bus, set-up (SDO, NMT) included, was CAN FD with bit rate switching
    assert st["fd"] and st["frames"] > 8 * res["cycles"] and st["fd_frames"] == st["frames"], st
    assert st["dropped"] == st["rejected"] == 0
    with tap.lock:
        seen = dict(tap.seen)
    classic = {k: n for k, n in seen.items() if not (k[1] and k[2])}
    assert classic == {}, classic
    ids = {k[0] for k in seen}
    cyclic = {0x080, 0x77F} | {base + n for base in (0x180, 0x200, 0x280, 0x700) for n in (1, 2, 3, 4)}
    assert cyclic <= ids, sorted(cyclic - ids)
    # the load-cell bus stays classic
    assert sensors["frames"] > 0 and sensors["fd_frames"] == 0
    # bus time the frames took (at the nominal and data bitrates) over the simulated time they covered
    load = st["busy_s"] / (res["cycles"] * T)
    assert 0.3 < load < 0.7, load


def test_load_cells_on_an_fd_bus_send_and_answer_fd(tmp_path):
    """The load-cell bus made FD as well: the controller's SYNC there and the amplifier's frames are FD frames
    with bit rate switching, and the closed loop is the classic one's, bit for bit."""
    duration = 1.0

    # a rig file (the simulated robot, a process of its own, reads the rig from its file)
    rig_file = tmp_path / "sensors_fd.toml"
    rig_file.write_text(f'extends = "{RIG}"\n\n[can.buses.sensors]\nfd = true\ndata_bitrate = 2000000\n')

    def stats(sim, rt, run):
        # the SYNC the loop sends on the load-cell bus in real time (in lockstep the robot samples on its own)
        sync = rt._sensor_sync
        assert sync is not None and sync.is_fd and sync.bitrate_switch and sync.arbitration_id == 0x080
        with HubControl(sim.socket, timeout=10.0) as hc:
            hc.reset_stats("sensors")
            res = run()
            return res, hc.stats("sensors")

    ref, ref_series, _, _ = _lockstep_run(CONFIG / "sim_planar4.toml", tmp_path / "classic", duration)
    res, series, st, _ = _lockstep_run(rig_file, tmp_path / "fd", duration, stats)
    assert res["faults"] == [] and res["cycles"] == ref["cycles"]
    for k in series:
        assert np.array_equal(series[k], ref_series[k]), k
    # the amplifier's frame every cycle, all FD (the hub counts FD frames as it times them at both bitrates)
    assert st["fd"] and st["data_bitrate"] == 2_000_000
    assert st["frames"] >= res["cycles"] - 1 and st["fd_frames"] == st["frames"], st
