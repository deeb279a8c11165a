import sys
import threading
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

CONFIG = ROOT / "config"


@pytest.fixture(scope="session")
def planar_rig():
    from cdpr_rt.config import load_rig
    return load_rig(CONFIG / "paper_planar4.toml")


@pytest.fixture(scope="session")
def spatial_rig():
    from cdpr_rt.config import load_rig
    return load_rig(CONFIG / "spatial8.toml")


def run_in_thread(rt, duration, sim=None):
    """rt.run(duration) on its own thread: (thread, box), box["result"] or box["error"] once it ends. With ``sim``
    (a SimRig) the thread is pinned to the controller's cores as `cdpr-rt run` pins its loop: unpinned, the
    scheduler may put it on the core of the SCHED_FIFO hub and robot, which keep it waiting (a CI run tripped
    `overruns`, 10 late cycles in a row, while arming)."""
    box = {}

    def main():
        try:
            if sim is not None:
                sim.pin_controller()   # this thread only
            box["result"] = rt.run(duration)
        except BaseException as exc:  # noqa: BLE001 - reported to the test
            box["error"] = exc
    th = threading.Thread(target=main, name="test-loop", daemon=True)
    th.start()
    return th, box
