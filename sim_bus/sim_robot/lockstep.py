"""Lockstep pacing of the simulated robot: one round per controller SYNC (reply, barrier, load cells), and the
free run that advances sim time when the controller is gone or frozen."""

from __future__ import annotations

import logging
import select
import time
from collections import deque

import can

from drivers.bus import SYNC_ID
from sim_bus.control import HubControl

from .adapters import SimCia402Device, brake_wanted, drive_state_name
from .bus import EPS

log = logging.getLogger("sim_robot")


class LockstepPacing:
    """SimRobot's lockstep mode (a mixin of :class:`~sim_bus.sim_robot.robot.SimRobot`): the controller's SYNCs
    on every drive bus make a round; :meth:`_run_lockstep` serves until stopped."""

    def _reply(self) -> None:
        """One reply round at sim time self.t: drive feedback, queued event frames, vision, barrier, load cells."""
        self._update_feedback()
        t = self.t
        for b in self.drive_buses:
            out = list(self._queued.pop(b, ()))
            if out:
                self._send(b, out)
            for i in self.devs_on[b]:
                d = self.drives[i]
                frames = d.sync_frames() if isinstance(d, SimCia402Device) else []
                frames += d.tick(t)
                self._send(b, frames, axis=i)
        for b, out in list(self._queued.items()):
            self._send(b, out)
        self._queued.clear()
        self._vision_step(t, 0.0)
        w1 = time.perf_counter()
        self._barrier()
        self._barrier_s += time.perf_counter() - w1
        if not self.silent_loadcells:
            frames = self._loadcell_frames()
            self._send(self.lc_bus, frames, count_echo=False)
            self.counters["loadcell_frames"] += len(frames)

    def _barrier(self) -> None:
        """Wait until the hub has delivered our drive frames of this round (their echoes are back)."""
        if not any(self._outstanding.values()):
            return
        deadline = time.monotonic() + self.barrier_timeout
        while any(self._outstanding.values()):
            left = deadline - time.monotonic()
            if left <= 0:
                self.counters["barrier_timeouts"] += 1
                for b in self._outstanding:
                    self._outstanding[b] = 0
                return
            fds = [self.buses[b] for b, n in self._outstanding.items() if n > 0]
            try:
                r, _, _ = select.select(fds, [], [], left)
            except InterruptedError:
                continue
            for bus in r:
                name = self._name_of[id(bus)]
                while self._outstanding[name] > 0:
                    msg = bus.recv(0)
                    if msg is None:
                        break
                    if msg.is_rx:  # a controller frame during our reply (unusual): keep it for the round logic
                        self._early.setdefault(name, deque()).append(msg)
                    else:
                        self._on_frame(name, msg)

    def _round(self) -> None:
        """Every drive bus has delivered its SYNC: one lockstep round."""
        c0 = time.perf_counter()
        self._barrier_s = 0.0
        self.counters["rounds"] += 1
        cycle, self._cmd_seen = self._cmd_seen, False
        if not cycle:
            # bare SYNC round (no command frame): drive feedback only, no time, no vision, no load cells
            self.counters["bare_rounds"] += 1
            self._update_feedback()
            for b in self.drive_buses:
                for i in self.devs_on[b]:
                    d = self.drives[i]
                    if isinstance(d, SimCia402Device):
                        self._send(b, d.sync_frames(), axis=i)
            return
        if self.started:
            self.counters["run_rounds"] += 1
            self._advance(self.T)
        else:
            self.counters["setup_rounds"] += 1
            if self.all_enabled():
                self.started = True
                log.info(
                    "all drives enabled: t = 0 round (setup rounds before it: %d)", self.counters["setup_rounds"] - 1
                )
            # while not started: plant frozen, time stays 0; keep the tensions in step with the torques
            p = self.plant
            p.tau_m = self.applied_torque()
            p.measure()
        self._reply()
        self._account_cost(c0, self._barrier_s)  # our work, not the wait for the hub

    # ---- free run (lockstep without a controller) -------------------------------------------------------------
    def controller_gone(self) -> bool:
        """Lockstep on a sim_bus hub: True when no client but this robot is left on any drive bus (the hub's
        per-channel client count); False when it cannot tell (another bus interface, the hub unreachable)."""
        if self.bus_interface != "sim_bus" or self.socket_path is None:
            return False
        try:
            with HubControl(self.socket_path, timeout=1.0) as hc:
                chans = hc.request("stats")["channels"]
        except (OSError, RuntimeError, KeyError):
            return False
        names = {b: self.raw["can"]["buses"][b].get("channel", b) for b in self.drive_buses}
        return all(int(chans.get(ch, {}).get("clients", 0)) <= 1 for ch in names.values())

    def free_run(self, duration: float) -> dict:
        """Lockstep: advance sim time by ``duration`` (whole periods) as if the controller's SYNCs kept coming
        with no new command: per period every CiA 402 drive gets a SYNC (its latched RPDO, i.e. the last
        command, stays applied), the plant, the brakes and the fail-safe log advance, and every drive's clock
        ticks (ODrive watchdog, heartbeat consumers). The drives' answers are counted, not sent: nobody is there
        to read them, and a stopped controller's socket would only fill up. For a controller that died (run
        after its hub clients left, ``[sim_robot] free_run``) or froze (the control command ``free_run``), so
        that the drive-side timeouts, which count sim time, can fire."""
        if not self.lockstep:
            raise ValueError("free_run is for lockstep: in real time the simulated robot's clock runs anyway")
        if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not 0 < duration <= 3600:
            raise ValueError(f"free_run duration must be in (0, 3600] s, got {duration!r}")
        n = int(round(duration / self.T))
        sync = can.Message(arbitration_id=SYNC_ID, is_extended_id=False, data=b"", is_rx=True, timestamp=time.time())
        frames = 0
        t0 = self.t
        for _ in range(n):
            for d in self.drives:
                if isinstance(d, SimCia402Device):
                    frames += len(d.on_frame(sync))
            self._advance(self.T)
            self._update_feedback()
            for d in self.drives:
                out = d.sync_frames() if isinstance(d, SimCia402Device) else []
                frames += len(out) + len(d.tick(self.t))
        self._log_drive_states()
        self._event(t0, -1, free_run=float(duration))
        self.free_runs += 1
        self.counters["free_run_rounds"] += n
        self.counters["free_run_frames"] += frames
        log.info("free run: t %.4f -> %.4f s, drives %s", t0, self.t, [drive_state_name(d) for d in self.drives])
        return {"t0": t0, "t": self.t, "rounds": n, "drives": [drive_state_name(d) for d in self.drives]}

    def _run_lockstep(self, duration, stop_event, status_file) -> None:
        synced = {b: False for b in self.drive_buses}
        self._name_of = {id(bus): name for name, bus in self.buses.items()}
        self._early: dict[str, deque] = {}
        all_buses = list(self.buses.items())
        ctl = [] if self._ctl is None else [self._ctl]
        next_status = time.monotonic() + 1.0
        idle_since, next_probe = None, 0.0
        while not self.stop_flag and not (stop_event is not None and stop_event.is_set()):
            if duration is not None and self.t >= duration - EPS:
                log.info("duration %.3f s of sim time reached", duration)
                break
            # frames kept from a barrier wait first
            for name, q in list(self._early.items()):
                while q and not synced.get(name, False):
                    if self._on_frame(name, q.popleft()) and name in synced:
                        synced[name] = True
            if synced and all(synced.values()):
                self._round()
                for b in synced:
                    synced[b] = False
                continue
            fds = ctl + [bus for name, bus in all_buses if not synced.get(name, False)]
            try:
                r, _, _ = select.select(fds, [], [], 0.05)
            except InterruptedError:
                continue
            if any(obj is not self._ctl for obj in r):  # control commands do not count: a frame does
                idle_since = None
            elif self.started and self.free_run_after_disconnect > 0 and not self._gone_handled:
                now = time.monotonic()
                idle_since = now if idle_since is None else idle_since
                if now - idle_since >= 0.25 and now >= next_probe:
                    next_probe = now + 0.25
                    if self.controller_gone():
                        # drives still enabled: their own timeouts must get the time to fire; all disabled (a
                        # controller that stopped properly): only the brakes' time to lock
                        dur = self.free_run_after_disconnect
                        if all(brake_wanted(d) for d in self.drives):
                            dur = min(dur, self.brakes["delay"] + self.brakes["rise"] + 10 * self.T)
                        log.warning(
                            "the controller has left the drive buses at t=%.4f s: free run of %.3f s", self.t, dur
                        )
                        self._gone_handled = True
                        self.free_run(dur)
                        for b in synced:
                            synced[b] = False
            for obj in r:
                if obj is self._ctl:
                    self._on_ctl()
                    continue
                name = self._name_of[id(obj)]
                for _ in range(256):
                    if synced.get(name, False):
                        break  # frames after this bus' SYNC belong to the next round: leave them queued
                    msg = obj.recv(0)
                    if msg is None:
                        break
                    if self._on_frame(name, msg) and name in synced:
                        synced[name] = True
            if status_file and time.monotonic() >= next_status:
                self.write_status(status_file)
                next_status = time.monotonic() + 1.0
