"""Running the simulated robot: on its own (run_sim_robot), or inside the sim_bus hub's loop (run_hosted); the
hub's channels for a rig (rig_bus_specs)."""

from __future__ import annotations

import logging
import threading

from cdpr_rt.config import load_rig
from cdpr_rt.system.rtsched import freeze_heap_if_main
from sim_bus.hub import Hub

from .robot import SimRobot

log = logging.getLogger("sim_robot")


def run_sim_robot(
    rig_path_or_rig,
    *,
    socket_path=None,
    mode: str = "lockstep",
    vision_port: int | None = None,
    zenoh_connect=None,
    ideal: bool | None = None,
    duration: float | None = None,
    status_file=None,
    stop_event: threading.Event | None = None,
    ready_event=None,
    barrier_timeout: float = 0.05,
    bus_interface: str = "sim_bus",
    trace=None,
) -> dict:
    """Run the simulated robot until ``stop_event`` is set, a ``stop`` control command, or ``duration`` seconds
    of sim time; returns the final status dict (also written to ``status_file``).  ``ready_event`` (optional)
    is set once the buses and the control channel are open.  ``bus_interface``: see :class:`SimRobot`."""
    robot = SimRobot(
        rig_path_or_rig,
        socket_path=socket_path,
        mode=mode,
        vision_port=vision_port,
        zenoh_connect=zenoh_connect,
        ideal=ideal,
        barrier_timeout=barrier_timeout,
        bus_interface=bus_interface,
        trace=trace,
    )
    robot.open()
    try:
        if ready_event is not None:
            ready_event.set()
        return robot.run(duration, stop_event, status_file)
    finally:
        robot.close()


def rig_bus_specs(rig) -> list[str]:
    """The hub's channel specs for the rig's [can.buses] ('NAME:BITRATE[:DATA_BITRATE]'). An FD bus without
    ``data_bitrate`` runs its data phase at the nominal bitrate, as the bus budget assumes (drivers/budget.py)."""
    specs = []
    for name, b in rig.raw["can"]["buses"].items():
        rate = int(b.get("bitrate", 1_000_000))
        spec = f"{b.get('channel', name)}:{rate}"
        if b.get("fd"):
            spec += f":{int(b.get('data_bitrate', rate))}"
        specs.append(spec)
    return specs


def run_hosted(
    rig_path_or_rig,
    *,
    socket_path,
    vision_port: int | None = None,
    zenoh_connect=None,
    ideal: bool | None = None,
    duration: float | None = None,
    status_file=None,
    hub_kwargs=None,
    on_serving=None,
    trace=None,
) -> dict:
    """The sim_bus hub and the simulated robot in one process and one loop (real time only): the robot is a node
    of the hub's loop (Hub.attach_node) on local buses, so a frame between them costs no socket, no wake-up of
    a second process and no python-can message. The controller and every other client reach the hub at
    ``socket_path`` as before; the robot's control channel is ``socket_path + ".simctl"`` as before.

    With ``vision_port`` (or a Zenoh endpoint) the robot starts at once; without, the hub serves and the robot
    waits for the hub control command ``robot_start`` (``vision_port``: the controller's UDP port, known only
    once it has opened it), so that real time (t = 0, the drives' boot-up, the vision feed) starts when the
    controller is ready for it. The hub command ``robot_status`` returns the robot's status. Ends on SIGTERM /
    SIGINT (Hub.stop), a ``stop`` command to the robot, or ``duration``; returns the robot's final status."""
    rig = rig_path_or_rig if hasattr(rig_path_or_rig, "raw") else load_rig(rig_path_or_rig)
    hub = Hub(socket_path, rig_bus_specs(rig), mode="realtime", auto_create=False, **(hub_kwargs or {}))
    robot = SimRobot(
        rig,
        socket_path=socket_path,
        mode="realtime",
        vision_port=vision_port,
        zenoh_connect=zenoh_connect,
        ideal=ideal,
        bus_interface="local",
        hub=hub,
        trace=trace,
    )
    state = {"started": False}

    def start(req=None, now=None):
        if state["started"]:
            raise ValueError("the simulated robot is already running")
        if req is not None and req.get("vision_port") is not None:
            vp = req["vision_port"]
            if isinstance(vp, bool) or not isinstance(vp, int) or not 0 < vp < 65536:
                raise ValueError(f"vision_port must be a UDP port number, got {vp!r}")
            robot.vision_port = vp
        robot.open()
        robot._rt_begin(duration, status_file)
        if status_file:
            robot.write_status(status_file)
        hub.attach_node(robot)
        state["started"] = True
        freeze_heap_if_main(collect=False)  # the robot's set-up objects, too (no collection: in the hub's loop)
        return {"ok": True}

    hub.commands["robot_start"] = start
    hub.commands["robot_status"] = lambda req, now: {"ok": True, "started": state["started"], "status": robot.status()}
    try:
        hub.bind()
        if robot.vision_port or robot._zenoh_wanted:
            start()
        else:
            log.info(
                "sim_bus hub at %s (channels %s) with the simulated robot inside; the robot starts on the hub "
                "command robot_start",
                socket_path,
                ", ".join(sorted(hub.channels)),
            )
        if on_serving is not None:
            on_serving(hub)
        hub.serve_forever()
    finally:
        st = robot._finish(status_file) if state["started"] else robot.status()
        robot.close()
        hub.stop()
    return st
