"""Helpers for tests that run commands inside the vcan VM (scripts/vm_run.sh, see docs/vcan_vm.md).

    from vmutil import run_in_vm, require_vm, vm_skip_or_fail

    def test_x(tmp_path):
        require_vm()                                    # skip (or fail in CI) if no VM can start
        rc, out, err, wall = run_in_vm([...], timeout=300, rwdirs=[tmp_path])
        vm_skip_or_fail(rc, err)                        # boot failure -> skip; else continue
        assert rc == 0, err

The guest has vcan0..vcan2 up, the repo at the same path (read-write), the project .venv first on
PATH, and sees every other host path read-only except the `rwdirs` given. Set CDPR_VM_REQUIRED=1
(CI does) to turn "VM unavailable" skips into failures.
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from functools import lru_cache
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VM_RUN = REPO / "scripts" / "vm_run.sh"
RC_UNAVAILABLE = 77  # the VM could not be started (qemu/kernel/vng missing, guest never booted)
RC_VCAN_SETUP = 78  # guest booted, modprobe vcan / ip link failed: a real failure
RC_TIMEOUT = 124
UNAVAILABLE_MARK = "vm_run: VM-UNAVAILABLE:"
# Host-side slack on top of vm_run.sh's own --timeout before we SIGTERM vm_run.sh itself.
_HOST_SLACK_S = 30.0


@lru_cache(maxsize=1)
def vm_available() -> tuple[bool, str]:
    """Cheap preflight (no boot): can scripts/vm_run.sh start a VM on this machine?

    Returns (True, "") or (False, reason). A boot that then fails is reported by run_in_vm (rc 77).
    """
    if not VM_RUN.exists():
        return False, f"{VM_RUN} missing"
    try:
        p = subprocess.run(
            ["bash", str(VM_RUN), "--check", "--quiet"],
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=60,
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        return False, f"vm_run.sh --check failed: {e}"
    if p.returncode == 0:
        return True, ""
    return False, unavailable_reason(p.returncode, p.stderr) or (
        f"vm_run.sh --check exit {p.returncode}: {p.stderr.strip()[-400:]}"
    )


def run_in_vm(
    cmd: Sequence[str],
    timeout: float,
    *,
    rwdirs: Iterable[os.PathLike | str] = (),
    env: Mapping[str, str] | None = None,
    nvcan: int = 3,
    fd: bool = False,
    memory: str = "2G",
    cpus: int = 2,
    cwd: os.PathLike | str | None = None,
) -> tuple[int, str, str, float]:
    """Boot the VM, run `cmd` inside it, return (returncode, stdout, stderr, wall_s).

    `timeout` bounds the whole run including the boot (~15-50 s on a 2-core TCG host); on expiry
    vm_run.sh kills its qemu and returncode is 124 (77 if the guest had not even booted).
    stderr holds the guest's stderr plus vm_run's own "vm_run: ..." lines. `rwdirs` are host dirs
    the guest may write (result files); the repo always is. `cwd` (default: the repo) is the
    directory the command starts in, inside the guest as on the host. `fd`: every vcan bus gets the CAN FD MTU
    (vm_run.sh --fd), so it carries FD frames as well as classic ones.
    """
    args = [
        "bash",
        str(VM_RUN),
        "--quiet",
        "--timeout",
        f"{timeout:g}",
        "--vcan",
        str(nvcan),
        *(["--fd"] if fd else []),
        "--memory",
        memory,
        "--cpus",
        str(cpus),
    ]
    for d in rwdirs:
        args += ["--rwdir", str(Path(d).resolve())]
    for k, v in (env or {}).items():
        args += ["--env", f"{k}={v}"]
    args += ["--", *map(str, cmd)]
    t0 = time.monotonic()
    # New session: if we must kill vm_run.sh, its trap kills qemu; the group kill is a backstop.
    proc = subprocess.Popen(
        args,
        cwd=str(cwd or REPO),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout + _HOST_SLACK_S)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)  # vm_run.sh traps it and kills its qemu by PID
        try:
            out, err = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            out, err = proc.communicate()
        err += f"\nvmutil: vm_run.sh did not finish within {timeout + _HOST_SLACK_S:.0f}s; killed\n"
        return RC_TIMEOUT, out, err, time.monotonic() - t0
    finally:
        if proc.poll() is None:  # e.g. KeyboardInterrupt during communicate()
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
    return proc.returncode, out, err, time.monotonic() - t0


def unavailable_reason(returncode: int, stderr: str) -> str | None:
    """The reason string if vm_run.sh said the VM cannot start (rc 77 and its marker), else None.

    Both are required so a command that itself exits 77 inside the guest is not taken for a skip.
    """
    if returncode != RC_UNAVAILABLE:
        return None
    for line in stderr.splitlines():
        if line.startswith(UNAVAILABLE_MARK):
            return line[len(UNAVAILABLE_MARK) :].strip()
    return None


def _skip_or_fail(reason: str) -> None:
    import pytest

    if os.environ.get("CDPR_VM_REQUIRED", "") not in ("", "0"):
        pytest.fail(f"VM required (CDPR_VM_REQUIRED) but unavailable: {reason}", pytrace=False)
    pytest.skip(f"vcan VM unavailable: {reason}")


def require_vm() -> None:
    """pytest: skip (fail if CDPR_VM_REQUIRED=1) when no VM can be started on this machine."""
    ok, reason = vm_available()
    if not ok:
        _skip_or_fail(reason)


def vm_skip_or_fail(returncode: int, stderr: str) -> None:
    """pytest: after run_in_vm, skip only if the VM could not start; otherwise return."""
    reason = unavailable_reason(returncode, stderr)
    if reason is not None:
        _skip_or_fail(reason)


def host_tmpdir(prefix: str = "vmres-") -> Path:
    """A fresh host temp dir (pass it in rwdirs) for result files outside pytest's tmp_path."""
    return Path(tempfile.mkdtemp(prefix=prefix))
