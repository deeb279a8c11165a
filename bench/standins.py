"""What the simulated robot costs per event, in this process with stub buses (no hub, no sockets): the numbers
that decide whether the stand-ins keep up with a 1 kHz controller on their one core (docs/realtime.md). Also
the machine's speed against a fixed reference workload (cdpr_rt.system.rtsched.machine_speed), so that figures
taken on different machines or days can be compared.

    python bench/standins.py [--rig config/sim_planar4.toml] [--n 2000] [--json]

Prints median and p99 (us) per event: the plant step of one period with numpy (Plant.advance) and with the
scalar stepper, at [simulation] plant_dt and at [sim_robot] realtime_plant_dt; an RPDO; a drive-bus SYNC that
steps the plant and answers with TPDOs; the second drive bus's SYNC (step reused); a load-cell SYNC; and the
per-millisecond sum the controller's frames cost the robot (compute only: receiving and sending each frame on
sim_bus come on top, see bench/sim_bus_throughput.py). With --json the last line is a JSON object of the same
figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import can  # noqa: E402
import numpy as np  # noqa: E402

from cdpr_rt.config import load_rig  # noqa: E402
from cdpr_rt.sim.plant import PlanarStepper, Plant, SpatialStepper  # noqa: E402
from cdpr_rt.system.rtsched import machine_speed  # noqa: E402
from drivers.bus import SYNC_ID  # noqa: E402
from drivers.cia402 import RPDO1, TPDO1_MAP  # noqa: E402
from sim_bus.sim_robot import SimRobot  # noqa: E402


def _stats(fn, n):
    ts = np.empty(n)
    for i in range(n):
        c = time.perf_counter()
        fn()
        ts[i] = time.perf_counter() - c
    return {"median_us": round(float(np.median(ts)) * 1e6, 1), "p99_us": round(float(np.percentile(ts, 99)) * 1e6, 1)}


class _StubBus:
    def send(self, msg, timeout=None):
        pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default=str(ROOT / "config" / "sim_planar4.toml"))
    ap.add_argument("--n", type=int, default=2000, help="repetitions per event (default 2000)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.n < 10:
        ap.error("--n must be >= 10")

    rig = load_rig(args.rig)
    T = rig.control["period"]
    out = {"machine_speed": machine_speed(0.5)}
    tau = np.array([1.6, 1.4, 1.5, 1.7])[: rig.n] if rig.n <= 4 else np.full(rig.n, 1.5)

    dts = {"plant_dt": rig.simulation["plant_dt"]}
    rt_dt = (rig.raw.get("sim_robot") or {}).get("realtime_plant_dt")
    if rt_dt:
        dts["realtime_plant_dt"] = float(rt_dt)
    for name, dt in dts.items():
        p = Plant(rig, plant_dt=dt)
        out[f"plant_numpy_{name}"] = _stats(lambda: p.advance(tau, T), max(10, args.n // 4))
        p2 = Plant(rig, plant_dt=dt)
        st = (PlanarStepper if rig.dof == 3 else SpatialStepper)(p2)
        out[f"plant_scalar_{name}"] = _stats(lambda: st.advance(p2, tau, T), args.n)

    r = SimRobot(rig, socket_path="/nonexistent/hub.sock", mode="realtime")
    r.buses = {b: _StubBus() for b in rig.raw["can"]["buses"]}
    cia = r.protocol == "cia402"
    if cia:
        for d in r.drives:  # mapped and enabled as the drivers leave them (set directly: no SDO round trips)
            d.nmt, d.state = 0x05, "OPERATION ENABLED"
            d._set(0x6061, 0, 10)
            d._set(0x1400, 2, 1)
            d._set(0x1600, 0, 2)
            d._set(0x1600, 2, 0x60710010)
            d._set(0x1800, 2, 1)
            d._set(0x1A00, 0, len(TPDO1_MAP))
            for k, e in enumerate(TPDO1_MAP):
                d._set(0x1A00, k + 1, e)
            d._pdo_cache.clear()
    r.frozen = False
    r.t0_mono = time.monotonic()
    sync = can.Message(arbitration_id=SYNC_ID, is_extended_id=False, data=b"")
    b0 = r.drive_buses[0]
    node0 = r.drives[r.devs_on[b0][0]].node
    rpdo = can.Message(arbitration_id=0x200 + node0, is_extended_id=False, data=RPDO1.pack(0x0F, 150))

    def step_sync():
        r._last_sync_step = -1.0  # force the plant step of a new cycle
        r._on_frame(b0, sync)

    if cia:
        out["rpdo"] = _stats(lambda: r._on_frame(b0, rpdo), args.n)
        out["drive_sync_with_plant_step"] = _stats(step_sync, args.n)
        if len(r.drive_buses) > 1:
            b1 = r.drive_buses[1]
            out["drive_sync_step_reused"] = _stats(lambda: r._on_frame(b1, sync), args.n)
    out["loadcell_sync"] = _stats(lambda: r._on_frame(r.lc_bus, sync), args.n)
    if cia:
        per_ms = (
            rig.n * out["rpdo"]["median_us"]
            + out["drive_sync_with_plant_step"]["median_us"]
            + (len(r.drive_buses) - 1) * out.get("drive_sync_step_reused", {"median_us": 0})["median_us"]
            + out["loadcell_sync"]["median_us"]
        )
        out["controller_frames_per_period_us"] = round(per_ms, 1)

    print(
        f"machine speed: fixed work {out['machine_speed']['fixed_work_median_us']} us, "
        f"{out['machine_speed']['slowdown']}x the reference"
    )
    for k, v in out.items():
        if isinstance(v, dict) and "median_us" in v:
            print(f"{k:34s} median {v['median_us']:8.1f} us   p99 {v['p99_us']:8.1f} us")
    for name in dts:
        a, b = out.get(f"plant_numpy_{name}"), out.get(f"plant_scalar_{name}")
        if a and b:
            print(
                f"plant step at {name} ({dts[name] * 1e3:g} ms): numpy / scalar = "
                f"{a['median_us'] / b['median_us']:.2f} (medians, same run)"
            )
    if "plant_scalar_realtime_plant_dt" in out:
        print(
            f"scalar plant step, plant_dt / realtime_plant_dt = "
            f"{out['plant_scalar_plant_dt']['median_us'] / out['plant_scalar_realtime_plant_dt']['median_us']:.2f}"
        )
    if "controller_frames_per_period_us" in out:
        print(
            f"robot compute for one controller period's frames: {out['controller_frames_per_period_us']} us "
            f"of {T * 1e6:.0f} us"
        )
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
