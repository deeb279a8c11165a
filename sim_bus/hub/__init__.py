"""The sim_bus hub: several named virtual CAN buses (channels) behind one Unix SOCK_SEQPACKET socket.

Run it as ``python -m sim_bus.hub --socket PATH [--bus NAME:BITRATE[:DATA_BITRATE] ...] [--mode realtime|instant]``,
in-process with ``Hub(...).start()`` / ``.stop()`` (a thread, for tests), or as a child process with
``start_hub_process()`` / ``stop_hub_process()``. See docs/sim_bus.md for the timing model and the faults.

Modules: ``channel`` (bus timing: arbitration, bit time, delivery, faults, statistics of one bus), ``local``
(the in-process bus of a node in the hub's loop), ``server`` (Hub: the loop, clients, HELLO), ``commands`` (the
control commands), ``process`` (start/stop as a child process), ``cli`` (``python -m sim_bus.hub``).
"""

from .channel import parse_bus_spec
from .cli import main
from .local import LocalBus, LocalFrame
from .process import start_hub_process, stop_hub_process
from .server import Hub

__all__ = ["Hub", "LocalBus", "LocalFrame", "start_hub_process", "stop_hub_process", "parse_bus_spec", "main"]
