"""The runtime as the systemd service runs it (`cdpr-rt service`): configure() in the foreground, the loop in a
thread after start(), request_stop() for the graceful stop (hold, ramp down, disable), `heartbeat` advancing once
per control cycle for the watchdog, `state` as a lower-case name.

With `[telemetry] command_channel = true` the service arms, holds, and waits for start / stop / trajectory
commands over Zenoh (validated before they are accepted); with it off it runs the configured trajectory once.
"""

from __future__ import annotations

import threading

from cdpr_rt.config import ConfigError, parse_rig
from cdpr_rt.runtime.loop import Runtime
from cdpr_rt.runtime.preflight import listen_remedy, preflight, telemetry_start_message
from cdpr_rt.runtime.runner import start_publisher
from cdpr_rt.telemetry.command import CommandChannel, command_channel_enabled
from cdpr_rt.telemetry.publisher import settings_from_rig


class ServiceRuntime:
    def __init__(self, rig_cfg: dict, *, lockstep: bool = False):
        source = rig_cfg.pop("__source__", "<rig>") if isinstance(rig_cfg, dict) else "<rig>"
        self.rig = parse_rig(rig_cfg, source, validate=True)  # the schema: unknown keys, types, lengths, ranges
        self.lockstep = bool(lockstep)  # `cdpr-rt service --lockstep`: a simulated robot in lockstep (tests)
        self.rt = None
        self.tele = None
        self.result = None
        self.error = None
        self._thread = None

    @property
    def heartbeat(self) -> int:
        return self.rt.heartbeat if self.rt is not None else 0

    @property
    def state(self) -> str:
        if self.error is not None:
            return "fault"
        if self.rt is None or not getattr(self.rt, "configured", False):
            return "configured"
        return self.rt.supervisor.state.name.lower()

    def configure(self):
        raw = self.rig.raw
        # the budget, trajectory, telemetry settings and free ports, before any bus or process is opened
        preflight(self.rig, telemetry=raw.get("telemetry") is not None, port_option=False)
        enabled = command_channel_enabled(raw)
        commands = CommandChannel(enabled=enabled, dof=self.rig.dof)
        self.rt = Runtime(self.rig, commands=commands, lockstep=self.lockstep)
        self.rt.configure()
        commands.validator = self.rt.validate_trajectory
        if raw.get("telemetry") is not None:
            st = settings_from_rig(raw)
            # [telemetry] process = true (default): the publisher, the command queryables and the trajectory
            # validation run in a child process; the loop polls the relayed commands
            try:
                self.tele = start_publisher(
                    self.rig,
                    self.rt,
                    st["session"],
                    st["rates"] or None,
                    process=st["process"],
                    commands=commands,
                    cpus=st["cpus"],
                )
            except Exception as exc:  # noqa: BLE001 - Zenoh's errors: one line, exit 2 (bad configuration)
                self.rt._shutdown_io()
                raise ConfigError(
                    telemetry_start_message(
                        exc, st["session"].get("listen"), listen_remedy(self.rig.source, port_option=False)
                    ),
                    key="telemetry",
                    source=self.rig.source,
                ) from None

    def _main(self):
        try:
            self.result = self.rt.run()
        except Exception as exc:  # noqa: BLE001 - reported through state and the log
            self.error = exc
        finally:
            if self.tele is not None:
                self.tele.stop()

    def start(self):
        self._thread = threading.Thread(target=self._main, name="cdpr-rt-loop", daemon=True)
        self._thread.start()

    def request_stop(self):
        if self.rt is not None:
            self.rt.request_stop("service stop (SIGTERM/SIGINT)")

    def request_fast_stop(self):
        if self.rt is not None:
            self.rt.request_stop("service stop (second signal): fast", fast=True)

    def wait(self, timeout):
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()


def make_runtime(rig_cfg: dict, **options) -> ServiceRuntime:
    """The service's runtime; ``options``: ``lockstep`` (`cdpr-rt service --lockstep`)."""
    return ServiceRuntime(rig_cfg, **options)
