"""`cdpr-rt monitor` (a live view of a rig's telemetry), `cdpr-rt record` (to an MCAP file) and `cdpr-rt plot`
(figures from a recording): each handler takes the parsed arguments and returns the exit code."""
from __future__ import annotations

from cdpr_rt.telemetry.cli import cmd_monitor as monitor_main  # noqa: F401 - the monitor command's handler
from cdpr_rt.telemetry.cli import cmd_plot as plot_main  # noqa: F401 - the plot command's handler
from cdpr_rt.telemetry.cli import cmd_record as record_main  # noqa: F401 - the record command's handler
