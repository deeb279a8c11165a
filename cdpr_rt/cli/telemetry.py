"""`cdpr-rt monitor` (a live view of a rig's telemetry), `cdpr-rt record` (to an MCAP file), `cdpr-rt foxglove`
(a live view in Foxglove, WebSocket) and `cdpr-rt plot` (figures from a recording): each handler takes the parsed
arguments and returns the exit code."""

from __future__ import annotations

from cdpr_rt.telemetry.foxglove_ws import foxglove_main
from cdpr_rt.telemetry.monitor import monitor_main
from cdpr_rt.telemetry.recorder import plot_main, record_main

__all__ = ["foxglove_main", "monitor_main", "plot_main", "record_main"]
