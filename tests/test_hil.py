"""Hardware-in-the-loop over the virtual CAN bus: the controller (this process), the sim_bus hub and the
simulated robot (child processes, stopped by PID in every case).

Lockstep runs check accuracy (against the offline simulation of the same rig) and every behaviour that does not
need the wall clock; real-time runs check only what a loaded machine cannot break: the loop ran on its own clock,
reported what it saw and went to the safe state. No assertion is on a wall-clock figure (a time, a rate, a
deadline-miss ratio, a latency) or on a real-time run having no fault: another process on the machine can stall
the stand-ins past the rig's sensor limits. Those figures are bench/loop.py's.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import struct
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from cdpr_rt.config import ConfigError, load_rig, parse_rig, read_rig_dict
from cdpr_rt.errors import RigError
from cdpr_rt.runtime.loop import Runtime
from cdpr_rt.safety.supervisor import State
from drivers.bus import FrameRouter
from sim_bus.rig import simulated_rig
from tests.conftest import CONFIG, ROOT, run_in_thread

RIG = CONFIG / "sim_planar4.toml"
pytestmark = pytest.mark.slow


def sim_runtime(*, lockstep: bool, ideal: bool = True, mutate=None, tmp_path=None, robot_in_hub=None):
    rig = load_rig(RIG)
    rig.raw.pop("telemetry", None)
    if mutate:
        mutate(rig)
    return simulated_rig(
        RIG, rig, make_runtime=Runtime, lockstep=lockstep, ideal=ideal, workdir=tmp_path, robot_in_hub=robot_in_hub
    )


def rms(t, e, a, b):
    m = (t >= a) & (t <= b)
    return float(np.sqrt(np.mean(np.asarray(e)[m] ** 2)))


def test_lockstep_ideal_matches_the_offline_simulation(tmp_path):
    """The same rig file, ideal sensors: the HIL run's rms error over 10-30 s is within 10 % of the offline one."""
    from cdpr_rt.sim.offline import run_scenario

    with sim_runtime(lockstep=True, ideal=True, tmp_path=tmp_path) as (rt, sim):
        res = rt.run(30.0)
    status = sim.robot_status()  # written by the simulated robot on exit
    assert res["faults"] == [] and res["state"] == "stopped"
    # lockstep: one plant period per controller cycle; the zero-torque + disable frames sent after the last
    # cycle may or may not make one or two more rounds before the robot is stopped
    assert res["cycles"] - 1 <= status["counters"]["run_rounds"] <= res["cycles"] + 2
    s = rt.series
    hil = rms(s["t"], s["e_norm"], 10.0, 30.0)
    assert hil == pytest.approx(res["rms_e_10_30"], rel=0.02)  # decimated series vs every cycle
    # the offline run with the plant clock started when the rig's trajectory started (after arming), so the
    # disturbance sin(t) has the same phase
    rig = load_rig(RIG)
    off = run_scenario(rig, "nominal", 30.0, plant_t0=res["run_t0"])["metrics"]["rms_e_10_30"]
    # measured 5 % (qdot from the winch encoders through the nominal J, 2 mm from the true anchors; 2.7 % with
    # [vision] velocity = "vision")
    assert hil == pytest.approx(off, rel=0.10), (hil, off)
    assert res["tau_min"] > 0.0
    assert res["counters"]["vision"]["accepted"] > 0.19 * 200 * 30  # 200 Hz vision fused throughout


# what a loaded machine can trip by itself in a real-time run (stand-ins or loop held off the CPU): sensor silence,
# overruns, and the slack cables / tracking error that late tensions make
LOAD_TRIGGERS = {
    "loadcell_timeout",
    "drive_timeout",
    "vision_timeout",
    "overruns",
    "tension_low",
    "tracking_error",
    "saturation",
    "workspace",
}


def _check_safe_end(rt, res):
    """A real-time run that ended in a fault: latched once, the whole safe sequence run on the loop's own clock
    (hold, then with brakes the disable from the held torque, without them the ramp to zero torque), the drives
    disabled from the fault state."""
    assert res["state"] == "fault" and len(res["faults"]) == 1, res["faults"]
    f = res["faults"][0]
    seq = rt.safety.hold_time + (0.0 if rt.brakes else rt.safety.ramp_time)
    assert res["t_end"] - f["t"] >= seq - 2 * rt.T
    if rt.brakes:
        assert np.any(rt.last_command != 0.0)  # the held torque: the brakes take it, never zero first
    else:
        assert np.all(rt.last_command == 0.0)
    assert rt.supervisor.state == State.FAULT


def _wait_running(rt, timeout=300.0, allow_fault=False):
    """True once the rig runs; with ``allow_fault`` False if it faulted before (a real-time run on a loaded
    machine), else that is an error. The timeout only bounds a hang."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sup = getattr(rt, "supervisor", None)
        if sup is not None and sup.state == State.RUNNING:
            return True
        if sup is not None and sup.state in (State.FAULT, State.STOPPED):
            if allow_fault and sup.state == State.FAULT:
                return False
            raise AssertionError(f"the rig ended before running: {sup.fault}")
        time.sleep(0.01)
    raise AssertionError(f"the rig did not reach the running state in {timeout:.0f} s")


def _garbage(sim, channel, frames):
    bus = can.Bus(interface="sim_bus", channel=channel, socket_path=sim.socket)
    try:
        for m in frames:
            bus.send(m)
        # the hub drops a node's queued frames when it disconnects: let them reach the bus first
        time.sleep(0.1 + 0.001 * len(frames))
    finally:
        bus.shutdown()


FAULTS = {
    # name: (inject(sim, rt), expected trigger)
    "garbage_and_wrong_dlc": (
        lambda sim, rt: _garbage(
            sim,
            "drives_a",
            [can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False) for _ in range(40)]
            + [can.Message(arbitration_id=0x050, data=b"\xff" * 3, is_extended_id=False) for _ in range(40)],
        ),
        "bad_frames",
    ),
    "unknown_identifier": (
        lambda sim, rt: _garbage(
            sim, "sensors", [can.Message(arbitration_id=0x5A5, data=bytes(8), is_extended_id=False) for _ in range(80)]
        ),
        "bad_frames",
    ),
    "silent_load_cell": (lambda sim, rt: sim_ctl(sim, "silence_loadcells", on=True), "loadcell_timeout"),
    "drive_stops_answering": (lambda sim, rt: sim_ctl(sim, "silence_drive", axis=2, on=True), "drive_timeout"),
    "sim_robot_killed": (
        lambda sim, rt: (sim.robot.send_signal(signal.SIGKILL), sim.robot.wait(10)),
        ("loadcell_timeout", "drive_timeout"),
    ),  # both go silent at once
    "vision_stops": (lambda sim, rt: sim_ctl(sim, "stop_vision", on=True), "vision_timeout"),
    "bus_off": (lambda sim, rt: hub_ctl(sim).bus_off("drives_b"), "bus_off"),
}


def sim_ctl(sim, cmd, **kw):
    from sim_bus.sim_robot import SimRobotControl

    c = SimRobotControl(sim.socket)
    try:
        return c.request(cmd, **kw) if hasattr(c, "request") else getattr(c, cmd)(**kw)
    finally:
        with contextlib.suppress(Exception):
            c.close()


def hub_ctl(sim):
    from sim_bus.control import HubControl

    return HubControl(sim.socket)


@pytest.mark.parametrize("fault", list(FAULTS))
def test_fault_is_detected_reported_and_the_robot_goes_safe(fault, tmp_path, realtime_machine):
    inject, trigger = FAULTS[fault]
    # the robot killed alone needs it in its own process; the other faults run on the default real-time rig,
    # the robot inside the hub's process
    in_hub = False if fault == "sim_robot_killed" else None
    with sim_runtime(lockstep=False, ideal=False, tmp_path=tmp_path, robot_in_hub=in_hub) as (rt, sim):
        assert sim.robot_in_hub == (fault != "sim_robot_killed")
        th, box = run_in_thread(rt, 20.0, sim)
        running = _wait_running(rt, allow_fault=True)
        if running:
            time.sleep(0.3)
            cycles_before = rt.heartbeat
            t_inject = time.monotonic()
            inject(sim, rt)
        th.join(60.0)
        assert not th.is_alive(), "the loop did not finish its safe sequence"
    assert "error" not in box, box.get("error")
    res = box["result"]
    # whatever tripped it, the loop went through the safe sequence to zero torque
    _check_safe_end(rt, res)
    f = res["faults"][0]
    triggers = trigger if isinstance(trigger, tuple) else (trigger,)
    if not running or f["t"] < t_inject or f["trigger"] not in triggers:
        # the loaded machine tripped a timing trigger of its own (before the injection, or before the injected
        # fault's limit ran out): the safe end is checked above; which trigger a fault sets off, within which
        # bound in cycles, is the lockstep fault tests' to check
        assert f["trigger"] in LOAD_TRIGGERS, res["faults"]
        return
    trigger = f["trigger"]
    # detected after the injection, on the loop's own clock; the bound here only catches a hang (the bound in
    # cycles is the lockstep tests')
    assert f["t"] - t_inject < 10.0
    # cycles lost to overruns are skipped, never caught up: no more cycles than periods since the injection
    safe_cycles = rt.heartbeat - cycles_before
    assert 0 < safe_cycles <= (res["t_end"] - t_inject) / rt.T + 2
    # the counters report it
    c = res["counters"]
    if trigger == "bad_frames":
        assert (
            sum(x["unclaimed"] for x in c["router"].values()) + c["drives"]["bad_dlc"] + c["loadcells"]["bad_dlc"]
            > rt.safety.bad_frame_limit
        )


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_a_few_bad_frames_are_counted_and_tolerated(tmp_path, lockstep, request):
    """Five wrong-DLC and five unknown-identifier frames while the trajectory runs: counted and dropped, no fault
    (lockstep: always; real time: unless the loaded machine tripped a timing trigger of its own, when the run
    must still have ended safely)."""
    if not lockstep:
        request.getfixturevalue("realtime_machine")
    with sim_runtime(lockstep=lockstep, ideal=False, tmp_path=tmp_path) as (rt, sim):
        th, box = run_in_thread(rt, 1.5, sim)
        running = _wait_running(rt, allow_fault=not lockstep)
        if running:
            _garbage(
                sim,
                "drives_a",
                [can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False)] * 5
                + [can.Message(arbitration_id=0x6F0, data=b"", is_extended_id=False)] * 5,
            )
        th.join(600.0)  # bounds a hang: lockstep on a loaded machine waits for the scheduler
        assert not th.is_alive(), "the loop did not finish"
    assert "error" not in box, box.get("error")
    res = box["result"]
    if not lockstep and res["faults"]:
        _check_safe_end(rt, res)
        assert res["faults"][0]["trigger"] in LOAD_TRIGGERS, res["faults"]
        return
    assert res["faults"] == [] and res["state"] == "stopped"
    assert res["counters"]["drives"]["bad_dlc"] == 5
    assert res["counters"]["router"]["drives_a"]["unclaimed"] == 5


def test_realtime_run_paces_itself_and_reports_its_timing(tmp_path, realtime_machine):
    """Real time: the loop runs on its own clock and stops (or, where the loaded machine tripped a timing
    trigger, goes safe); cycles run + cycles skipped on overruns never exceed the periods that elapsed (it never
    runs two cycles back to back to catch up), and the result carries its timing figures. Their values (miss
    ratio, sensor-to-command latency, SYNC-answer timeouts) are bench/loop.py's; that the law runs on the answer
    to its own cycle's SYNC is tested without a clock above (test_the_cycle_waits_for_its_own_syncs_answer...)."""
    with sim_runtime(lockstep=False, ideal=False, tmp_path=tmp_path) as (rt, sim):
        th, box = run_in_thread(rt, 3.0, sim)
        th.join(120.0)
        assert not th.is_alive(), "the loop did not finish"
    assert "error" not in box, box.get("error")
    res = box["result"]
    if res["faults"]:
        _check_safe_end(rt, res)
        assert res["faults"][0]["trigger"] in LOAD_TRIGGERS, res["faults"]
    else:
        assert res["state"] == "stopped"
    assert res["cycles"] > 0 and 0.0 <= res["deadline_miss_ratio"] < 1.0
    periods_run = res["cycles"] / (1.0 - res["deadline_miss_ratio"])  # run + skipped
    assert periods_run <= res["wall_s"] / rt.T + 20  # (wall_s is rounded to 10 ms)
    s = res["stats"]
    for k in ("cycle_median_us", "cycle_p99_us", "wake_late_p99_us", "sensor_to_cmd_median_us", "sensor_to_cmd_p99_us"):
        assert s[k] is not None and s[k] >= 0.0, (k, s)
    assert 0 <= res["counters"]["sensor_wait_timeouts"] <= res["cycles"]
    assert set(res["phases"]) == {"lc_wait", "drain", "sensors_control", "send", "supervise"}


# ---- configuration refused --------------------------------------------------------------------------------


def _rig(mutate):
    d = read_rig_dict(RIG)
    mutate(d)
    return parse_rig(d, "bad_rig.toml", CONFIG)


def test_a_rig_with_an_over_budget_bus_is_refused_listing_frame_costs():
    def all_on_one_bus(d):
        d["can"]["drives"]["buses"] = ["drives_a"] * 4

    rig = _rig(all_on_one_bus)
    with pytest.raises(ConfigError) as ei:
        Runtime(rig).configure()
    msg = str(ei.value)
    assert "budget" in msg and "drives_a" in msg and "RPDO1" in msg and "%" in msg


def test_a_cable_anchor_that_makes_the_trajectory_infeasible_is_refused():
    def move_anchor(d):
        d["geometry"]["anchors"][2] = [0.2, 0.6]  # an anchor inside the circle: no wrench closure there

    rig = _rig(move_anchor)
    with pytest.raises(RigError, match=r"trajectory refused at sample \d+ \(t = [\d.]+ s\)"):
        Runtime(rig).configure()


@pytest.mark.parametrize(
    "mutate,msg",
    [
        (lambda d: d["can"]["drives"].pop("protocol"), "protocol"),
        (lambda d: d["can"]["buses"]["sensors"].__setitem__("bitrate", "fast"), "bitrate"),
        (lambda d: d["safety"].__setitem__("vision_timeout", -1), r"\[safety\] vision_timeout"),
        (lambda d: d["vision"].__setitem__("transport", "carrier-pigeon"), r"\[vision\] transport"),
        (lambda d: d["can"]["loadcells"].__setitem__("sync_lead", "soon"), r"\[can.loadcells\].sync_lead"),
        (lambda d: d["can"]["loadcells"].__setitem__("sync_lead", -0.001), r"\[can.loadcells\].sync_lead"),
    ],
)
def test_bad_can_or_safety_config_is_refused_naming_the_key(mutate, msg):
    rig = _rig(mutate)
    with pytest.raises((ConfigError, RigError, ValueError), match=msg):
        Runtime(rig).configure()


def test_main_job_command_runs_and_prints_one_json_line(tmp_path, realtime_machine):
    """`cdpr-rt run --json` end to end, as README's main job (shortened)."""
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "cdpr_rt.cli",
            "run",
            "--rig",
            str(RIG),
            "--duration",
            "2",
            "--json",
            "--quiet",
            "--telemetry-port",
            str(_free_port()),
            "--out",
            str(tmp_path),
            "--realtime",
        ],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
    )
    # 0: no fault; 3: a supervisor fault, which a loaded machine can cause in real time (the stand-ins stalled
    # past the sensor limits): the command still ends cleanly with its summary, JSON line and files
    assert proc.returncode in (0, 3), proc.stderr[-3000:]
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["mode"] == "realtime"
    last = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(last) == {
        "rms_e_10_30",
        "rms_pos_10_30",
        "tau_min",
        "tau_max",
        "cycles",
        "deadline_miss_ratio",
        "cycle_p99_us",
        "bus_load",
        "faults",
    }
    assert (proc.returncode == 3) == bool(last["faults"])
    if last["faults"]:
        assert last["faults"][0]["trigger"] in LOAD_TRIGGERS, last["faults"]
    assert set(last["bus_load"]) == {"drives_a", "drives_b", "sensors"}
    # measured by the hub, within budget (over its last window: ~0 where a fault ended the run early)
    assert all(v is not None and 0.0 <= v <= 0.7 for v in last["bus_load"].values()), last
    assert last["cycles"] > 0
    # the figures of the trajectory, where it ran (a fault while arming leaves an empty record: no figures)
    assert (tmp_path / "run_xy_path.png").exists() == (result["record"]["samples"] > 0), result["faults"]
    assert not last["faults"] or result["state"] == "fault"
    assert "summary:" in proc.stderr


def test_loadcell_round_trip_is_measured_on_the_first_answer_after_each_sync():
    """The SYNC lead of "auto" phasing: the round trip is the answer's stamp minus the SYNC's send time, taken
    from the first load-cell frame stamped after each SYNC only (a second frame, one with no SYNC outstanding,
    or a late answer to an earlier SYNC still queued when this one went out, is not a round trip and not an
    answer); the median needs 16 of them."""
    from cdpr_rt.runtime import loop as loopmod

    class Inner:
        def rx_ids(self):
            return {"sensors": [0x50]}

        def handle(self, bus, msg, t):
            return True

    st = loopmod._Stamped(Inner())
    now = time.time() - 0.5  # stamps must be in the last second (wall clock)
    msg = can.Message(arbitration_id=0x50, data=bytes(8))
    rtts = [200e-6 + 10e-6 * k for k in range(21)]  # 200..400 us, median 300 us
    for k, rtt in enumerate(rtts):
        st.sync_wall = now + k * 1e-3
        msg.timestamp = st.sync_wall - 300e-6  # stamped before the SYNC: a late earlier answer
        assert st.handle("sensors", msg, 0.0)
        assert st.answers == k and st.sync_wall
        msg.timestamp = st.sync_wall + rtt
        assert st.handle("sensors", msg, 0.0)
        assert st.answers == k + 1
        msg.timestamp += 50e-6  # a second frame: no round trip
        st.handle("sensors", msg, 0.0)
        if k == 14:
            assert st.rtt_median() is None  # 15 measured
    assert st.rtt.n == 21 and st.frames == 63 and st.answers == 21
    assert st.rtt_median() == pytest.approx(300e-6, abs=1e-6)  # wall-clock doubles: ~0.2 us resolution
    assert st.stamp == pytest.approx(now + 20e-3 + 400e-6 + 50e-6, abs=1e-6)
    # the router's raw path (plain frames without a Message) stamps and counts the same way
    from drivers.loadcell import LoadCells
    from tests.test_drivers import make_rig

    lc = loopmod._Stamped(LoadCells(make_rig("cia402")))
    h = lc.raw_handlers()["sensors"][0x50]
    lc.sync_wall = now
    assert h(struct.pack("<4h", 100, 0, 0, 0), now - 1e-4, 0.5) and lc.answers == 0 and lc.frames == 1
    assert h(struct.pack("<4h", 200, 0, 0, 0), now + 2e-4, 0.6) and lc.answers == 1 and lc.frames == 2
    assert lc.rtt.a[0] == pytest.approx(2e-4, abs=1e-6) and lc.stamp == now + 2e-4
    assert lc.inner.tension[0] == pytest.approx(1.0 + 0.01 * 200) and lc.inner.last_rx[0] == 0.6  # offset 1 N
    assert h(bytes(3), now + 3e-4, 0.7) and lc.inner.counters["bad_dlc"] == 1


def test_the_cycle_waits_for_its_own_syncs_answer_not_a_late_one_still_queued():
    """A load-cell answer to the previous SYNC that is still queued when this cycle's SYNC goes out is not this
    SYNC's answer: the wait goes on until a frame stamped after the SYNC arrives (counting the late one had kept
    the loop running one answer behind, once one answer came late), and times out if none comes."""
    from cdpr_rt.runtime import loop as loopmod

    class Inner:
        def rx_ids(self):
            return {"sensors": [0x50]}

        def handle(self, bus, msg, t):
            return True

    class Bus:
        def __init__(self):
            self.queue, self.sent = [], []

        def send(self, msg, timeout=None):
            self.sent.append(msg)

        def recv(self, timeout=None):
            return self.queue.pop(0) if self.queue else None

    rt = Runtime.__new__(Runtime)
    rt.buses, rt.sensor_bus, rt.lockstep = {"sensors": Bus()}, "sensors", False
    rt._lc = loopmod._Stamped(Inner())
    rt.router = FrameRouter(rt.buses, [rt._lc])
    Router = rt.router
    rt._sensor_sync = can.Message(arbitration_id=loopmod.SYNC_ID, is_extended_id=False, data=b"")
    seen = rt._send_sensor_sync()
    sync_wall = rt._lc.sync_wall
    bus = rt.buses["sensors"]
    assert len(bus.sent) == 1 and sync_wall > 0
    late = can.Message(arbitration_id=0x50, data=bytes(8), timestamp=sync_wall - 400e-6)
    bus.queue.append(late)
    t0 = time.monotonic()
    assert not rt._wait_loadcells(seen, 0.05, answers=True)  # only the late one came: a timeout
    assert time.monotonic() - t0 >= 0.045
    assert rt._lc.frames == 1 and rt._lc.answers == seen and rt._lc.rtt.n == 0
    fresh = can.Message(arbitration_id=0x50, data=bytes(8), timestamp=sync_wall + 300e-6)
    bus.queue += [late, fresh]
    assert rt._wait_loadcells(seen, 0.05, answers=True)
    assert rt._lc.frames == 3 and rt._lc.answers == seen + 1 and not bus.queue
    assert rt._lc.rtt.a[0] == pytest.approx(300e-6, abs=1e-6)
    assert rt._lc.stamp == fresh.timestamp

    def refuse(msg, timeout=None):
        raise can.CanOperationError("TX queue full")

    bus.send = refuse  # a SYNC that did not go out ...
    seen = rt._send_sensor_sync()
    assert rt._lc.sync_wall == 0.0 and Router.counters["sensors"]["recv_fail"] == 1
    bus.queue.append(can.Message(arbitration_id=0x50, data=bytes(8), timestamp=time.time()))
    assert not rt._wait_loadcells(seen, 0.02, answers=True)  # ... has no answer
    assert rt._lc.answers == seen and rt._lc.frames == 4


def test_the_answer_wait_never_runs_into_the_next_sync():
    """The wait for the SYNC answer ends at sensor_wait T past the deadline, or earlier where the rest of the
    cycle (1.5 x its measured median) would then end after the next SYNC is due (T - lead); before 16 cycles
    are measured only sensor_wait applies, and the "ready" median that the auto lead subtracts is 0."""
    from cdpr_rt.runtime import loop as loopmod

    rt = Runtime.__new__(Runtime)
    rt.T, rt.sensor_wait, rt.sync_lead = 1e-3, 0.8, 150e-6
    rt._post, rt._ready = loopmod._Window(), loopmod._Window()
    rt._update_wait_limit()
    assert rt.wait_limit() == pytest.approx(800e-6)
    assert rt.ready_median() == 0.0
    for k in range(40):  # the rest of the cycle: 100..139 us, median 119.5 us
        rt._post.push(100e-6 + 1e-6 * k)
        rt._ready.push(130e-6)
    rt._update_wait_limit()
    assert rt.wait_limit() == pytest.approx(1e-3 - 150e-6 - 1.5 * 119.5e-6)
    assert rt.ready_median() == pytest.approx(130e-6)
    rt.sync_lead = 0.0  # SYNC at the cycle start: sensor_wait binds
    rt._update_wait_limit()
    assert rt.wait_limit() == pytest.approx(800e-6)
    rt.sync_lead = 0.95e-3  # no room at all: no wait, never negative
    rt._update_wait_limit()
    assert rt.wait_limit() == 0.0


def test_main_job_command_in_lockstep_runs_everywhere(tmp_path):
    """The same command with --lockstep (no wall-clock timing: it runs on a machine too slow for real time too):
    the JSON line, a clean stop and the figures."""
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "cdpr_rt.cli",
            "run",
            "--rig",
            str(RIG),
            "--duration",
            "1.5",
            "--lockstep",
            "--json",
            "--quiet",
            "--telemetry-port",
            str(_free_port()),
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    last = json.loads(proc.stdout.strip().splitlines()[-1])
    assert last["faults"] == [] and last["deadline_miss_ratio"] == 0.0
    # arming (~0.5 s ramp) + 1.5 s of trajectory + the stop sequence, one cycle per millisecond of rig time
    assert last["cycles"] > 1500
    assert 0 < last["tau_min"] < last["tau_max"] <= 150.0
    assert set(last["bus_load"]) == {"drives_a", "drives_b", "sensors"}
    assert all(0.0 < v <= 0.7 for v in last["bus_load"].values())
    assert (tmp_path / "run_xy_path.png").exists() and (tmp_path / "result.json").exists()


def test_main_job_on_a_machine_too_slow_for_real_time_runs_in_lockstep_and_says_so(tmp_path):
    """The README main job where the machine is measured too slow for the real-time simulated rig (forced here
    with CDPR_REALTIME_LIMIT): the same rig in lockstep, a warning before and the mode in the summary and in
    result.json; the JSON line keeps its keys."""
    env = dict(os.environ, CDPR_REALTIME_LIMIT="1e-6")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "cdpr_rt.cli",
            "run",
            "--rig",
            str(RIG),
            "--duration",
            "1",
            "--json",
            "--quiet",
            "--telemetry-port",
            str(_free_port()),
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "too slow for the real-time simulated rig" in proc.stderr and "LOCKSTEP instead" in proc.stderr
    assert "mode lockstep (machine too slow" in proc.stderr
    res = json.loads((tmp_path / "result.json").read_text())
    assert res["mode"] == "lockstep" and "limit 1e-06x" in res["lockstep_because"]
    last = json.loads(proc.stdout.strip().splitlines()[-1])
    assert last["faults"] == [] and last["deadline_miss_ratio"] == 0.0 and last["cycles"] > 1000
    assert set(last) == {
        "rms_e_10_30",
        "rms_pos_10_30",
        "tau_min",
        "tau_max",
        "cycles",
        "deadline_miss_ratio",
        "cycle_p99_us",
        "bus_load",
        "faults",
    }
    p = subprocess.run(
        [sys.executable, "-m", "cdpr_rt.cli", "run", "--lockstep", "--realtime"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert p.returncode == 2 and "not allowed with argument" in p.stderr


def test_bad_cli_arguments_give_clear_errors():
    p = subprocess.run(
        [sys.executable, "-m", "cdpr_rt.cli", "run", "--rig", "nope.toml"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert p.returncode == 2 and "cannot read rig file" in p.stderr
    p = subprocess.run(
        [sys.executable, "-m", "cdpr_rt.cli", "run", "--duration", "-3"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert p.returncode == 2 and "--duration" in p.stderr
    p = subprocess.run(
        [sys.executable, "-m", "cdpr_rt.cli", "simulate", "--rig", str(RIG), "--scenario", "x", "--out", "/tmp/x"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert p.returncode == 2 and "unknown scenario" in p.stderr


def _free_port():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p
