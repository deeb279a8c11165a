"""sim_bus: the stand-in hardware. A virtual CAN bus (``hub``, its python-can plugin ``can_plugin``, the control
client ``control``, frame ``timing`` and ``wire`` format), the emulated devices (``devices``) and the simulated
robot (``sim_robot``); see docs/sim_bus.md and docs/sim_robot.md."""
