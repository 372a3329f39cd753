"""Ending child processes (the simulated joystick, the simulated vehicle, the master under a
console) so that none outlives its parent."""

from __future__ import annotations

import signal
import subprocess


def interrupt_and_reap(proc: subprocess.Popen, timeout_s: float) -> None:
    """Ctrl-C a child process, kill it if it is still there after ``timeout_s``, reap it."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
