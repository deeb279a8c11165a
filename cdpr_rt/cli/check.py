"""`cdpr-rt check --rig FILE`: the resolved rig, every key with its value and where it came from, the CAN bus
budget and the trajectory check (cdpr_rt.runtime.check). Starts nothing, opens nothing. Exit code 0 when the rig
is good, 2 when it is refused (the first error, one line naming file, table and key)."""

from __future__ import annotations

import json
import sys

from cdpr_rt.runtime.check import check_rig, render


def cmd_check(args) -> int:
    res = check_rig(args.rig)
    if args.json:
        print(json.dumps(res, default=str))
    else:
        print(render(res))
        if not res["ok"]:
            print(f"cdpr-rt check: {res['error'].splitlines()[0]}", file=sys.stderr)
    return 0 if res["ok"] else 2
