"""Real socketcan over vcan0, inside the QEMU VM of scripts/vm_run.sh (docs/vcan_vm.md).

Skips only when the VM cannot start on this machine (no qemu, no kernel image, ...; fails instead
with CDPR_VM_REQUIRED=1). Anything that goes wrong inside the VM fails the test.
"""

from __future__ import annotations

import json
import sys
import textwrap

import pytest

try:
    from vmutil import require_vm, run_in_vm, vm_skip_or_fail
except ImportError:  # tests/ imported as a package
    from tests.vmutil import require_vm, run_in_vm, vm_skip_or_fail

pytestmark = pytest.mark.vm

N_FRAMES = 100

# Runs inside the guest with the project .venv python. Writes its findings to argv[1] (a host dir
# shared read-write); the host test asserts on them.
GUEST_SCRIPT = textwrap.dedent(
    r'''
    import json, logging, socket, sys, time
    import can
    from can.interfaces.socketcan import constants as C

    out_path, n = sys.argv[1], int(sys.argv[2])
    logged = []

    class Keep(logging.Handler):
        def emit(self, record):
            logged.append(f"{record.levelname}: {record.getMessage()}")

    logging.getLogger("can").addHandler(Keep(level=logging.WARNING))
    res = {"python": sys.version.split()[0], "can_version": can.__version__}

    def err_filter(bus):
        raw = bus.socket.getsockopt(C.SOL_CAN_RAW, C.CAN_RAW_ERR_FILTER, 4)
        return int.from_bytes(raw, sys.byteorder)

    try:
        tx = can.Bus(interface="socketcan", channel="vcan0")
        rx = can.Bus(interface="socketcan", channel="vcan0")
        # Same channel, error frames ignored: CAN_RAW_ERR_FILTER stays 0.
        rx_noerr = can.Bus(interface="socketcan", channel="vcan0", ignore_rx_error_frames=True)
        res["channel_info"] = rx.channel_info
        res["err_filter_default"] = err_filter(rx)
        res["err_filter_ignored"] = err_filter(rx_noerr)

        sent = []
        for i in range(n):
            arb = 0x100 + i
            data = bytes([i & 0xFF, (i >> 8) & 0xFF, 0xA5, 0x5A, i % 7, 0, 0, 0xFF])[: 1 + i % 8]
            tx.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
            sent.append([arb, data.hex()])
        recv = []
        deadline = time.monotonic() + 20
        while len(recv) < n and time.monotonic() < deadline:
            m = rx.recv(timeout=1.0)
            if m is not None and not m.is_error_frame:
                recv.append([m.arbitration_id, bytes(m.data).hex()])
        res["sent"], res["recv"] = sent, recv
        res["recv_channel"] = m.channel if recv else None
        # The sender does not see its own frames (receive_own_messages=False).
        res["tx_own"] = tx.recv(timeout=0.2) is not None
        # rx_noerr also got all data frames; drain them so only the error frame test remains.
        noerr_data = 0
        while rx_noerr.recv(timeout=0.2) is not None:
            noerr_data += 1
        res["noerr_data_frames"] = noerr_data

        # Error frame: sent on vcan with CAN_ERR_FLAG; delivered only where the filter allows.
        err_msg = can.Message(arbitration_id=0x40,  # CAN_ERR_BUSOFF
                              is_error_frame=True, is_extended_id=False, dlc=8, data=bytes(8))
        try:
            tx.send(err_msg)
            res["err_send"] = "ok"
        except can.CanError as e:
            res["err_send"] = f"{type(e).__name__}: {e}"
        got = rx.recv(timeout=2.0)
        res["err_rx_default"] = None if got is None else {
            "is_error_frame": got.is_error_frame, "arbitration_id": got.arbitration_id}
        res["err_rx_ignored"] = rx_noerr.recv(timeout=0.5) is not None
        for b in (tx, rx, rx_noerr):
            b.shutdown()
    except Exception as e:  # reported to the host, which fails the test with it
        res["exception"] = f"{type(e).__name__}: {e}"
    res["log"] = logged
    with open(out_path, "w") as f:
        json.dump(res, f)
    print(f"guest: wrote {out_path}")
    sys.exit(1 if "exception" in res else 0)
    '''
)


def test_socketcan_vcan0_send_recv_and_error_frames(tmp_path):
    require_vm()
    script = tmp_path / "guest_vcan.py"
    script.write_text(GUEST_SCRIPT)
    result = tmp_path / "result.json"

    rc, out, err, wall = run_in_vm(
        ["python", str(script), str(result), str(N_FRAMES)], timeout=300, rwdirs=[tmp_path]
    )
    vm_skip_or_fail(rc, err)
    print(f"VM wall time {wall:.1f}s\n--- stdout\n{out}\n--- stderr\n{err}", file=sys.stderr)
    assert result.exists(), f"guest wrote no result file (rc={rc})\nstdout:\n{out}\nstderr:\n{err}"
    res = json.loads(result.read_text())
    assert "exception" not in res, res["exception"] + "\n" + err
    assert rc == 0, f"guest exit {rc}\n{err}"
    assert res["log"] == [], f"python-can logged warnings/errors: {res['log']}"

    # 100 frames, received in the order sent, with ids and payloads intact.
    assert len(res["sent"]) == N_FRAMES
    assert len(res["recv"]) == N_FRAMES, f"received {len(res['recv'])}/{N_FRAMES}"
    assert res["recv"] == res["sent"]
    assert [a for a, _ in res["recv"]] == [0x100 + i for i in range(N_FRAMES)]
    assert res["recv_channel"] == "vcan0"
    assert res["tx_own"] is False
    assert res["noerr_data_frames"] == N_FRAMES

    # Error-frame reception settings: python-can enables all error classes by default and leaves
    # the filter at 0 with ignore_rx_error_frames=True; the kernel honours both.
    assert res["err_filter_default"] == 0x1FFFFFFF
    assert res["err_filter_ignored"] == 0
    assert res["err_send"] == "ok", res["err_send"]
    assert res["err_rx_default"] is not None, "error frame not received with error filter on"
    assert res["err_rx_default"]["is_error_frame"] is True
    assert res["err_rx_ignored"] is False, "error frame delivered despite ignore_rx_error_frames"
