"""`python -m cdpr_rt.cli`: the cdpr-rt command line."""

import sys

from cdpr_rt.cli import main

sys.exit(main())
