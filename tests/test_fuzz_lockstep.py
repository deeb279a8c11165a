"""Seeded fuzz campaigns against a running lockstep loop on the simulated robot (harness: tests/lockstep_rig.py).

Each campaign injects for one second of run time: random and extreme frames on every bus and identifier (the
drives' own and the load cells' included, spoofed to the controller and put on the wire), drive state and NMT
changes, EMCY, vision packets with future and past capture times, replays, absurd and non-finite poses, and
hostile command-channel requests. For every campaign, whatever the input: the run ends (bounded), no exception
reaches a cycle, no torque beyond the drive limit reaches the plant, and no true cable tension stays below
t_min - 5 N for longer than the supervisor's bound (the tension_low trigger's cycles plus the longest sensor
timeout); the input is either counted and ignored (the run ends "stopped") or the loop faults and runs the safe
sequence to its end. ``pytest -s`` prints each campaign's row: outcome, time to the fault, time to the drives'
disable, lowest and highest true tension from the first injection to the safe state.
"""

from __future__ import annotations

import json
import math
import struct
import zlib

import numpy as np
import pytest

from cdpr_rt.control.trajectory import validate_trajectory
from cdpr_rt.telemetry.command import CommandChannel
from drivers.vision import BODY, MAGIC, VERSION, encode_pose
from tests.lockstep_rig import run_injected

pytestmark = pytest.mark.slow

T = 0.001
T_MIN, MAX_TORQUE = 10.0, 20.0
NODES = {1: "drives_a", 2: "drives_a", 3: "drives_b", 4: "drives_b"}
BUSES = ("drives_a", "drives_b", "sensors")
WINDOW = (500, 1500)  # ms of run time with injection


def _ms(tr):
    return round(tr / T)


def _raw_pose(seq, tcap, pose):
    """A packet with any float in it (NaN, inf) and a valid crc: the decoder must refuse it on its own."""
    body = BODY.pack(MAGIC, VERSION, 3, 1, seq & 0xFFFFFFFF, tcap, *(list(pose) + [0.0] * (6 - len(pose))))
    return body + struct.pack("<I", zlib.crc32(body))


def _extreme_bytes(rng, n):
    kind = rng.integers(4)
    if kind == 0:
        return bytes([0xFF]) * n
    if kind == 1:
        return bytes(n)
    if kind == 2:
        return bytes([0x7F if i % 2 else 0xFF for i in range(n)])
    return rng.integers(0, 256, n, dtype=np.uint8).tobytes()


def campaign_frames(rng):
    """Random frames, any identifier, any DLC, on every bus, 3 per cycle (spoofed to the controller)."""

    def step(inj, tr):
        if WINDOW[0] <= _ms(tr) < WINDOW[1]:
            for _ in range(3):
                bus = BUSES[rng.integers(3)]
                inj.frame(bus, int(rng.integers(0, 0x800)), _extreme_bytes(rng, int(rng.integers(0, 9))))

    return step


def campaign_own_ids(rng):
    """The drives' and load cells' own identifiers with random and extreme payloads, 1 per 5 cycles, and NMT /
    controlword frames on the wire (they reach the simulated drives)."""
    own = [(b, base + n) for n, b in NODES.items() for base in (0x180, 0x280, 0x080, 0x700)] + [("sensors", 0x050)]

    def step(inj, tr):
        ms = _ms(tr)
        if not WINDOW[0] <= ms < WINDOW[1] or ms % 5:
            return
        r = rng.random()
        if r < 0.8:
            bus, cid = own[rng.integers(len(own))]
            n = int(rng.choice([0, 1, 6, 8, int(rng.integers(0, 9))]))
            inj.frame(bus, cid, _extreme_bytes(rng, n))
        elif r < 0.9:
            node = int(rng.integers(0, 5))
            inj.wire(NODES.get(node, "drives_a"), 0x000, bytes([int(rng.choice([0x01, 0x02, 0x80, 0x81, 0x82])), node]))
        else:
            node = int(rng.integers(1, 5))
            inj.wire(
                NODES[node],
                0x200 + node,
                struct.pack("<Hh", int(rng.integers(0, 0x10000)), int(rng.integers(-32768, 32768))),
            )

    return step


def campaign_device(rng):
    """Drive state changes: a statusword out of OPERATION ENABLED, an NMT state, an EMCY: one per 50 cycles."""

    def step(inj, tr):
        ms = _ms(tr)
        if not WINDOW[0] <= ms < WINDOW[1] or ms % 50:
            return
        node = int(rng.integers(1, 5))
        bus = NODES[node]
        kind = rng.integers(3)
        if kind == 0:
            sw = int(rng.choice([0x0240, 0x0221, 0x0233, 0x0207, 0x0208, 0x0000]))
            inj.frame(bus, 0x180 + node, struct.pack("<Hi", sw, int(rng.integers(-1000, 1000))))
        elif kind == 1:
            inj.frame(bus, 0x700 + node, bytes([int(rng.choice([0x00, 0x04, 0x7F, 0x33]))]))
        else:
            inj.frame(bus, 0x080 + node, struct.pack("<HB5x", int(rng.integers(1, 0x10000)), 0x01))

    return step


def campaign_vision(rng):
    """Hostile vision packets, one per 10 cycles (the malformed third of them stays below the bad-frame rate):
    future and past capture times, replays, an old sequence with a fresh time, absurd, non-finite and jumping
    poses, random bytes. All are to be counted and dropped."""
    sent = {"n": 0}

    def step(inj, tr):
        ms = _ms(tr)
        if not WINDOW[0] <= ms < WINDOW[1] or ms % 10:
            return
        p = inj.rt.mailbox.latest()
        pose, seq, now = list(p.pose[:3]), p.seq, inj.now
        kind = int(rng.integers(9))
        if kind == 0:
            pkt = encode_pose(seq + 1, now + float(rng.uniform(0.02, 1e3)), pose, 3)  # future
        elif kind == 1:
            pkt = encode_pose(seq + 1, now - float(rng.uniform(0.06, 100.0)), pose, 3)  # past
        elif kind == 2:
            pkt = encode_pose(seq, p.capture_time, pose, 3)  # replay
        elif kind == 3:
            pkt = encode_pose(seq - int(rng.integers(1, 1000)), now, [pose[0] + 0.05] + pose[1:], 3)  # old seq
        elif kind == 4:
            pkt = encode_pose(seq + 1, now, list(rng.uniform(-1e3, 1e3, 3)), 3)  # absurd
        elif kind == 5:
            pkt = _raw_pose(seq + 1, now, [math.nan, math.inf, 0.0])  # non-finite
        elif kind == 6:
            pkt = encode_pose(seq + 1, now, [pose[0] + 0.3, pose[1] - 0.3, pose[2]], 3)  # jump
        elif kind == 7:
            pkt = _raw_pose(seq + 1, math.nan, pose)  # no time
        else:
            pkt = rng.integers(0, 256, int(rng.integers(0, 100)), dtype=np.uint8).tobytes()  # random bytes
        inj.vision(pkt)
        sent["n"] += 1

    step.sent = sent
    return step


def campaign_commands(rng):
    """Hostile command-channel requests, one per 10 cycles (validated in the loop's own thread here, so an
    unbounded check would stall the loop), then a start and, at the end, a stop."""
    state = {"replies": []}

    def requests(q):
        far = [q[0] + 5.0, q[1], q[2]]
        return [
            ("trajectory", {"poses": [{"t": 0, "q": q}, {"t": 1e300, "q": q}]}),
            ("trajectory", {"poses": [{"t": 0, "q": q}, {"t": 1e6, "q": q}]}),
            ("trajectory", {"poses": [{"t": 0, "q": q}, {"t": 3000.0, "q": q}]}),
            ("trajectory", {"poses": [{"t": 0, "q": q}, {"t": 1.0, "q": far}]}),
            ("trajectory", {"poses": [{"t": 0, "q": q}, {"t": 0.01, "q": [q[0] + 0.3, q[1], q[2]]}]}),
            ("trajectory", {"poses": [{"t": 1.0, "q": q}, {"t": 0.5, "q": q}]}),
            ("trajectory", {"poses": [{"t": 0, "q": q[:2]}, {"t": 1.0, "q": q[:2]}]}),
            ("trajectory", {"poses": [{"t": -1, "q": q}]}),
            ("trajectory", {"poses": "x" * 1000}),
            ("start", {"reason": 7}),
            ("stop", {"because": "x"}),
            ("launch", {}),
            ("trajectory", None),
        ]

    def step(inj, tr):
        ch = inj.rt.commands
        ms = _ms(tr)
        if WINDOW[0] <= ms < WINDOW[1] and ms % 10 == 0:
            q = [float(x) for x in inj.latest_pose()]
            kind, obj = requests(q)[int(rng.integers(13))]
            payload = b"\xff{not json" if obj is None else json.dumps(obj).encode()
            state["replies"].append(ch.handle(kind, payload))
            inj.mark()
        elif ms == WINDOW[1]:
            state["replies"].append(ch.handle("start", b"{}"))
        elif ms == WINDOW[1] + 500:
            state["replies"].append(ch.handle("stop", b'{"reason": "fuzz campaign over"}'))

    step.state = state
    return step


def campaign_mixed(rng):
    """All of the above at once, at lower rates."""
    parts = [campaign_frames(rng), campaign_vision(rng), campaign_device(rng)]

    def step(inj, tr):
        ms = _ms(tr)
        if ms % 3 == 0:
            parts[0](inj, tr) if rng.random() < 0.3 else None
        parts[1](inj, tr)
        if ms >= 1000:
            parts[2](inj, tr)

    return step


CAMPAIGNS = {
    "frames": (campaign_frames, 11),
    "own_ids": (campaign_own_ids, 12),
    "device": (campaign_device, 13),
    "vision": (campaign_vision, 14),
    "commands": (campaign_commands, 15),
    "mixed": (campaign_mixed, 16),
}


def _commands(rig):
    return CommandChannel(enabled=True, trajectory_validator=lambda t, q: validate_trajectory(rig, t, q), dof=rig.dof)


@pytest.mark.parametrize("name", list(CAMPAIGNS))
def test_fuzz_campaign(name, tmp_path):
    make, seed = CAMPAIGNS[name]
    step = make(np.random.default_rng(seed))
    run = run_injected(step, 2.5, tmp_path=tmp_path, commands=_commands if name == "commands" else None)
    print("\n" + run.row(name, T_MIN))
    # bounded, no traceback
    assert not run.hung, "the loop did not end"
    assert run.error is None, run.error
    res = run.result
    assert run.trigger != "exception", res["faults"]
    assert not any("Traceback" in line for line in run.logs), [x for x in run.logs if "Traceback" in x]
    assert run.t_inject is not None
    # no torque beyond the drive limit, at the plant or in the frames
    assert run.max_abs_torque() <= MAX_TORQUE + 1e-6
    # no cable below t_min - 5 N for longer than the supervisor's bound, from the injection to the fault (or,
    # without one, to the stop)
    safety = {"tension_cycles": 20, "timeouts": max(0.1, 0.1, 0.15)}
    bound = safety["tension_cycles"] * T + safety["timeouts"] + 2 * T
    assert run.longest_below(T_MIN - 5.0, until="fault") <= bound
    # counted and ignored, or a fault and the whole safe sequence
    if res["faults"]:
        assert res["state"] == "fault"
        run.assert_safe_end()
    else:
        assert res["state"] == "stopped"
    c = res["counters"]
    if name == "vision":
        # every hostile packet is counted as dropped, and the real feed went on: no fault
        assert res["faults"] == []
        v = c["vision"]
        dropped = sum(
            v[k]
            for k in (
                "malformed",
                "late",
                "future",
                "duplicate",
                "out_of_order",
                "out_of_bounds",
                "jump",
                "restart_pending",
            )
        )
        assert dropped >= step.sent["n"] == 100
        assert c["estimator"]["implausible"] == 0 and c["estimator"]["frames"] > 0.19 * 200 * 3.0
    if name == "commands":
        assert res["faults"] == []
        replies = step.state["replies"]
        refused = [r for ok, r in replies if not ok]
        assert len(refused) >= 0.8 * (len(replies) - 2)
        assert all(r.get("error") for r in refused)
    if name in ("frames", "own_ids"):
        dropped = sum(x["unclaimed"] for x in c["router"].values()) + c["drives"]["bad_dlc"] + c["loadcells"]["bad_dlc"]
        assert dropped > 0 or res["faults"]
    if name == "device":
        assert run.trigger in ("drive_state", "nmt_state", "emcy")
        assert run.t_fault - run.t_inject <= T + 1e-9
