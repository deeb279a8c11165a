"""Gain tuning and the analyses behind it, on the offline simulation (cdpr_rt.sim.offline).

- :mod:`cdpr_rt.tune.variants`  a rig with some keys replaced (gains, disturbance, noise), validated like a file
- :mod:`cdpr_rt.tune.bias`      the mean tracking error against the leakage bias of eq. 27
- :mod:`cdpr_rt.tune.closure`   wrench-closure margin and tension headroom along the trajectory
- :mod:`cdpr_rt.tune.search`    the constrained gain search, the tuned rig file and its report

The command ``cdpr-rt tune`` is cdpr_rt/cli/tune.py (its options in cdpr_rt/cli/__init__.py).

The package imports the core, the offline simulation and scipy; never the runtime, drivers or sim_bus.
"""
