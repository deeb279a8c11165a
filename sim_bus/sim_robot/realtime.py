"""Real-time pacing of the simulated robot: its own 1 kHz monotonic clock, plant steps on the controller's SYNCs,
late SYNCs caught up, and the hooks that run it inside the hub's loop (Hub.attach_node)."""

from __future__ import annotations

import logging
import select
import time

from drivers.bus import fast_recv

from .adapters import SimCia402Device
from .bus import EPS, is_sync

log = logging.getLogger("sim_robot")


class RealtimePacing:
    """SimRobot's real-time mode (a mixin of :class:`~sim_bus.sim_robot.robot.SimRobot`): :meth:`_run_realtime`
    serves in its own loop, :meth:`hub_poll` / :meth:`hub_fds` inside a sim_bus hub's."""

    def _sync_time(self, msg) -> float:
        """The monotonic time a SYNC ended on the bus (its receive stamp; sim_bus and socketcan stamp frames on
        the wall clock), kept between the last SYNC step and now: a stamp from a clock that was stepped or
        slewed meanwhile must not move the plant backwards or ahead of the wall clock."""
        now = time.monotonic()
        ts = getattr(msg, "timestamp", None)
        if not ts:
            return now
        t = ts - self._epoch
        if t > now or t < self._last_sync_step or t < now - 0.25:
            return now
        return t

    def _step_to_sync(self, msg) -> None:
        """Real time, on a drive SYNC: advance the plant to the SYNC's time with the torques applied until then
        (the drives then apply the torques latched for this SYNC and report the state at this instant, as a
        synchronous drive samples and applies on SYNC). The second bus's SYNC of the same cycle, < T/2 later,
        reuses the step."""
        at = self._sync_time(msg)
        if at - self._last_sync_step < 0.5 * self.T:
            return
        self._last_sync_step = at
        c0 = time.perf_counter()
        t_target = at - self.t0_mono
        if t_target > self.t + EPS:
            self._advance(t_target - self.t)
            self._update_feedback()
            self.counters["sync_steps"] += 1
        self._account_cost(c0)

    def _catch_up_sync(self, bus_name: str, msg) -> None:
        """A SYNC the robot reached late, with a newer one of the same bus waiting behind it: what the drives
        do with it physically (the plant advanced to its time, the torques latched for it applied), without the
        answers (TPDOs, load-cell frames) that would all be stale by now. So the torques of a late stretch reach
        the plant at the times a drive would have applied them. Skipping these SYNCs altogether would integrate the
        whole stretch with the torque from before it: a delay of the actuation by the stretch, which the closed
        loop tolerates only up to a few periods (docs/sim_robot.md)."""
        idx = self.devs_on.get(bus_name)
        if not idx or not self.step_on_sync or self.lockstep:
            return
        self._step_to_sync(msg)
        for i in idx:
            d = self.drives[i]
            if isinstance(d, SimCia402Device) and not self.silent_drive[i]:
                d._apply_latched()

    def _on_batch(self, bus_name: str, batch: list) -> None:
        """Real time: the frames one bus had waiting, in order. When the robot fell behind (several SYNCs of
        the same bus waiting), only the newest SYNC is acted on: the RPDOs before the older ones are latched and
        overwritten as on the drive, but the older SYNCs' plant steps, TPDOs and load-cell answers, all stale
        by now, are skipped and counted (``sync_coalesced``). A stand-in that queued them would answer later
        and later, until the controller's sensor timeouts trip."""
        if len(batch) > 1:
            syncs = [j for j, msg in enumerate(batch) if is_sync(msg)]
            if len(syncs) > 1:
                self.counters["sync_coalesced"] += len(syncs) - 1
                skip = set(syncs[:-1])
                for j, msg in enumerate(batch):
                    if j in skip:
                        self.counters["frames_rx"] += 1
                        self._catch_up_sync(bus_name, msg)
                        continue
                    self._on_frame(bus_name, msg)
                return
        for msg in batch:
            self._on_frame(bus_name, msg)

    def _rt_begin(self, duration=None, status_file=None) -> None:
        """Real time starts now (t = 0 at this monotonic instant)."""
        self.t0_mono = time.monotonic()
        self._rt_k = 0
        self._rt_next = self.t0_mono
        self._rt_next_status = self.t0_mono + 1.0
        self._rt_next_lc = self.t0_mono
        self._rt_duration = duration
        self._rt_status_file = status_file

    def _rt_poll(self, now: float) -> float | None:
        """Real time: run the 1 kHz round if it is due at monotonic ``now``; returns when the next one is due, or
        None once the run is over (duration reached or a stop command)."""
        if self.stop_flag:
            return None
        if now < self._rt_next:
            return self._rt_next
        c0 = time.perf_counter()
        T = self.T
        t0 = self.t0_mono
        # plant step(s) to this deadline; missed deadlines are integrated in one go (plant time = wall)
        m = int((now - self._rt_next) // T)
        if m:
            self.counters["overruns"] += 1
        self._rt_k += m
        t_target = self._rt_k * T
        if now - self._last_sync_step > 1.5 * T and t_target > self.t + EPS:
            self._advance(t_target - self.t)
            self._update_feedback()
        t_wall = now - t0
        for i, d in enumerate(self.drives):
            self._send(self.drive_bus[i], d.tick(t_wall), axis=i)
        self._vision_step(self.t, t0)
        if self.lc_trigger != "sync" and now >= self._rt_next_lc:
            if not self.silent_loadcells:
                frames = self._loadcell_frames()
                self._send(self.lc_bus, frames)
                self.counters["loadcell_frames"] += len(frames)
            self._rt_next_lc += self.amp.period
            if self._rt_next_lc < now:
                self._rt_next_lc = now + self.amp.period
        self.counters["rounds"] += 1
        self._account_cost(c0)
        self._rt_k += 1
        self._rt_next = t0 + self._rt_k * T
        duration = self._rt_duration
        if duration is not None and self.t >= duration - EPS:
            log.info("duration %.3f s reached", duration)
            self.stop_flag = True
            return None
        if self._rt_status_file and now >= self._rt_next_status:
            self.write_status(self._rt_status_file)
            self._rt_next_status = now + 1.0
        return self._rt_next

    def _run_realtime(self, duration, stop_event, status_file) -> None:
        self._name_of = {id(bus): name for name, bus in self.buses.items()}
        self._fast_recv = {id(bus): fast_recv(bus) for bus in self.buses.values()}
        self._rt_begin(duration, status_file)
        while not (stop_event is not None and stop_event.is_set()):
            nxt = self._rt_poll(time.monotonic())
            if nxt is None:
                break
            timeout = max(0.0, nxt - time.monotonic())
            try:
                r, _, _ = select.select(
                    ([] if self._ctl is None else [self._ctl]) + list(self.buses.values()), [], [], timeout
                )
            except InterruptedError:
                continue
            for obj in r:
                if obj is self._ctl:
                    self._on_ctl()
                    continue
                name = self._name_of[id(obj)]
                recv = self._fast_recv[id(obj)]
                batch = []
                for _ in range(256):
                    msg = recv()
                    if msg is None:
                        break
                    batch.append(msg)
                self._on_batch(name, batch)

    # ---- inside the hub's process (bus_interface="local", sim_bus.hub.Hub.attach_node) -------------------------
    def hub_poll(self, now: float) -> float | None:
        nxt = self._rt_poll(now)
        if nxt is None and self._hub is not None:
            self._hub.detach_node(self)
            self._hub.stop()  # the robot is the rig: when it ends, its hub ends with it
        return nxt

    def hub_fds(self) -> dict:
        return {} if self._ctl is None else {self._ctl.fileno(): self._on_ctl}
