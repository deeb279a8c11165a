"""Child processes that end when the process that started them dies, even by SIGKILL.

The parent starts a child with ``env=child_env()`` (its pid in ``$CDPR_PARENT_PID``); the child calls
:func:`die_with_parent` first thing. Two guards, because each alone has a gap:

- ``prctl(PR_SET_PDEATHSIG, SIGTERM)``: the kernel signals the child when its parent dies. It fires when the
  parent *thread* that forked the child ends (start children from a thread that lives as long as the process: the
  runner's main thread), and is lost if the parent died before the call (checked right after it: ``getppid()``
  no longer the pid the parent wrote);
- a daemon thread that checks ``getppid()`` twice a second: the parent's death reparents the child, so the
  check sees it whatever the kernel did with the signal.

Both send SIGTERM, so the child stops cleanly (the hub unlinks its socket, the simulated robot writes its status);
a child still alive 5 s later (its main loop frozen) exits at once from the watcher thread.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import threading
import time

ENV = "CDPR_PARENT_PID"
PR_SET_PDEATHSIG = 1


def child_env(env=None) -> dict:
    """The environment for a child that must die with this process. Called from a thread other than the main
    one, the child gets only the ``getppid()`` watch: PR_SET_PDEATHSIG would fire when that thread ends."""
    out = dict(os.environ if env is None else env)
    main = threading.current_thread() is threading.main_thread()
    out[ENV] = f"{os.getpid()}" + ("" if main else ":watch")
    return out


def _prctl_pdeathsig(sig: int) -> bool:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, ctypes.c_ulong(int(sig)), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch(ppid: int, sig: int, period: float, grace: float) -> None:
    while os.getppid() == ppid:
        time.sleep(period)
    os.kill(os.getpid(), sig)
    time.sleep(grace)
    os._exit(128 + int(sig))


def die_with_parent(sig: int = signal.SIGTERM, period: float = 0.5, grace: float = 5.0) -> int | None:
    """In a child started with :func:`child_env`: arrange to receive ``sig`` when the parent dies (see the
    module doc). Returns the parent's pid, or None when this process was not started that way (nothing done).
    ``$CDPR_PARENT_PID`` is removed from the environment, so this process's own children are not tied to its
    parent by mistake."""
    v = os.environ.pop(ENV, None)
    if not v:
        return None
    pid, _, how = v.partition(":")
    try:
        ppid = int(pid)
    except ValueError:
        return None
    if how != "watch":
        _prctl_pdeathsig(sig)
    if os.getppid() != ppid:  # the parent died before the prctl: the kernel will not tell us
        os.kill(os.getpid(), sig)
    threading.Thread(target=_watch, args=(ppid, sig, period, grace), name="lifeline", daemon=True).start()
    return ppid
