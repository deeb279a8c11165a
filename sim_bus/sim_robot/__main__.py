"""``python -m sim_bus.sim_robot``: the simulated robot's command line (sim_bus.sim_robot.cli)."""

import sys

from .cli import main

sys.exit(main())
