"""``python -m sim_bus.hub``: the hub's command line (sim_bus.hub.cli)."""

import sys

from .cli import main

sys.exit(main())
