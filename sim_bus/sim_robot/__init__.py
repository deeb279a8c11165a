"""The simulated robot: a process that stands in for the rig hardware on the sim_bus virtual CAN bus.

It integrates the true plant (:class:`cdpr_rt.sim.plant.Plant`, the rig's ``[plant]`` parameters) and speaks
the rig's own protocols: one emulated drive per winch (CiA 402 or ODrive CANSimple, ``[can.drives]`` nodes,
buses and winding signs), one load-cell amplifier (``[can.loadcells]``), and a vision feed (UDP datagrams to
127.0.0.1 or Zenoh).  Two modes:

* ``lockstep``: driven by the controller's SYNC frames, one period ``[control].period`` per round,
  deterministic;
* ``realtime``: paced by its own 1 kHz monotonic clock.

The handshake, the control channel (fault hooks) and the status file are described in docs/sim_robot.md.

Modules: ``robot`` (SimRobot: set-up, plant, sensors, frames, commands, status), ``lockstep`` and ``realtime``
(its two pacings), ``faults`` (fault injection), ``brakes`` (holding brakes, BrakedPlant), ``adapters`` (the
emulated drives with their lockstep hooks), ``bus`` (SYNC test, socketcan echo-aware bus), ``control_channel``
(SimRobotControl, the client), ``trace`` (the fail-safe log read back), ``launch`` (run_sim_robot, run_hosted),
``cli`` (``cdpr-rt sim-robot``, ``python -m sim_bus.sim_robot``). The names below are the public ones.
"""

from .adapters import ENABLED_STATES, SimCia402Device, SimODriveAxis, brake_wanted, drive_state_name
from .brakes import BrakedPlant, brake_options
from .bus import BUS_INTERFACES
from .cli import add_arguments, main, run_from_args
from .control_channel import CTL_SUFFIX, SimRobotControl, ctl_path
from .faults import FAULT_COMMANDS
from .launch import rig_bus_specs, run_hosted, run_sim_robot
from .robot import SimRobot
from .trace import failsafe_figures, read_trace

__all__ = [
    "BUS_INTERFACES",
    "CTL_SUFFIX",
    "ENABLED_STATES",
    "FAULT_COMMANDS",
    "BrakedPlant",
    "SimCia402Device",
    "SimODriveAxis",
    "SimRobot",
    "SimRobotControl",
    "add_arguments",
    "brake_options",
    "brake_wanted",
    "ctl_path",
    "drive_state_name",
    "failsafe_figures",
    "main",
    "read_trace",
    "rig_bus_specs",
    "run_from_args",
    "run_hosted",
    "run_sim_robot",
]
