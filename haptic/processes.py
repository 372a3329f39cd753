"""The master's helper processes: ending them (the simulated joystick, the simulated vehicle,
the master under a console) so that none outlives its parent, and keeping them behind the loop
for the CPU."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys

from firmware_iface.realtime import AUTO_PRIORITY, realtime_permitted

HELPER_NICE = 10
"""The console, the boundary builder and the recording's writer lower their own CPU priority by
this much where the loop runs at normal scheduling: on a busy machine their work waits, the
1 kHz loop does not."""


def lower_priority() -> None:
    """Make this process yield the CPU to the master's loop (``HELPER_NICE``), unless the loop
    runs under SCHED_FIFO (where the OS permits it, ``rt_priority = -1``): that loop preempts
    every normal process anyway, and a niced helper would only lose to other programs (a busy
    machine's console frozen, its scans built late)."""
    if realtime_permitted(AUTO_PRIORITY):
        return
    with contextlib.suppress(OSError):
        os.nice(HELPER_NICE)


def spawn_piped(module: str) -> tuple[subprocess.Popen, int, int]:
    """``python -m module TO_CHILD_FD TO_PARENT_FD`` in its own session (the terminal's
    Ctrl-C is the master's to handle), with a pipe each way; returns the process, the write
    end toward it and the read end from it (the child's ends closed here)."""
    to_child_r, to_child_w = os.pipe()
    to_parent_r, to_parent_w = os.pipe()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", module, str(to_child_r), str(to_parent_w)],
            pass_fds=(to_child_r, to_parent_w), stdin=subprocess.DEVNULL,
            start_new_session=True)
    except BaseException:
        for fd in (to_child_w, to_parent_r):
            os.close(fd)
        raise
    finally:
        os.close(to_child_r)
        os.close(to_parent_w)
    return proc, to_child_w, to_parent_r


def interrupt_and_reap(proc: subprocess.Popen, timeout_s: float) -> None:
    """Ctrl-C a child process, kill it if it is still there after ``timeout_s``, reap it."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
