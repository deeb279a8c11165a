"""Codec cost on this machine: ``python bench/driver_codecs.py``.  Prints microseconds, asserts nothing.

Measures the hot path only: encode (clamp + scale + ``pack_into`` into the reused Messages) and decode
(``handle``: dict lookup + ``unpack_from`` + scaling), per cycle and per axis; no bus I/O.
"""

from __future__ import annotations

import struct
import time

import can
import numpy as np

from drivers.cia402 import Cia402Drives
from drivers.loadcell import LoadCells
from drivers.odrive import ODriveDrives
from drivers.vision import PoseMailbox, decode_pose, encode_pose


def _rig(protocol: str) -> dict:
    return {
        "control": {"period": 0.001},
        "actuator": {"pulley_radius": 0.05, "gear_ratio": 10.0, "rated_torque": 1.0, "max_torque": 8.0},
        "can": {
            "buses": {n: {"interface": "virtual", "bitrate": 1_000_000} for n in ("a", "b", "s")},
            "drives": {
                "protocol": protocol,
                "buses": ["a", "a", "b", "b"],
                "nodes": [1, 2, 3, 4],
                "winding_sign": [1, -1, 1, -1],
            },
            "loadcells": {"bus": "s", "offset": [0.0] * 4, "gain": [0.01] * 4},
        },
    }


def _time(fn, n: int = 20000) -> float:
    for _ in range(200):
        fn()
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def main() -> None:
    tau = np.array([1.0, -2.0, 3.0, 4.0])
    for cls, fb in (
        (Cia402Drives, (0x181, struct.pack("<Hi", 0x0237, 1234))),
        (ODriveDrives, ((1 << 5) | 0x09, struct.pack("<ff", 1.5, 2.5))),
    ):
        d = cls(_rig(cls.protocol))
        d.enabled[:] = True
        enc = _time(lambda: d.command_frames(tau))
        msg = can.Message(arbitration_id=fb[0], data=fb[1], is_extended_id=False)
        dec = _time(lambda: d.handle("a", msg, 1.0))
        print(
            f"{cls.protocol:7s} encode 4 axes {enc:6.2f} us ({enc / 4:5.2f} us/axis); "
            f"decode feedback frame {dec:5.2f} us"
        )
    lc = LoadCells(_rig("cia402"))
    m = can.Message(arbitration_id=0x50, data=struct.pack("<4h", 1, 2, 3, 4), is_extended_id=False)
    print(f"loadcells decode 4-cell frame {_time(lambda: lc.handle('s', m, 1.0)):5.2f} us")
    pkt = encode_pose(1, 1.0, [0.1, 0.2, 0.3])
    print(f"vision decode_pose {_time(lambda: decode_pose(pkt)):5.2f} us")
    mb = PoseMailbox(max_age=1e9)
    seq = [0]

    def feed():
        seq[0] += 1
        mb.feed(encode_pose(seq[0], 1.0, [0.1, 0.2, 0.3]), 1.0)

    print(f"vision encode + feed {_time(feed, 5000):5.2f} us")
    bus = can.Bus(interface="virtual", channel="bench")
    peer = can.Bus(interface="virtual", channel="bench")
    d = Cia402Drives(_rig("cia402"))
    frames = d.command_frames(tau)

    def send():
        for _, f in frames:
            bus.send(f)
        while peer.recv(0) is not None:
            pass

    print(f"(context) virtual-bus send of the 6 CiA frames + drain: {_time(send, 2000):6.2f} us")
    bus.shutdown()
    peer.shutdown()


if __name__ == "__main__":
    main()
