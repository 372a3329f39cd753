"""The master's helper processes: starting them (the simulated joystick, the builder, the
recording's writer), ending them so that none outlives its parent (the simulated vehicle, the
master under a console), and keeping them behind the loop for the CPU."""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator

from firmware_iface.lines import LineWriter
from firmware_iface.realtime import AUTO_PRIORITY, realtime_permitted
from haptic.errors import UserError

JOYSTICK_START_S = 30.0
"""How long the simulated joystick may take to open its port and say where it is."""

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


def serve_helper(serve: Callable[[int, int], None]) -> None:
    """The entry point of a helper process started by :func:`spawn_piped` (``python -m
    module TO_CHILD_FD TO_PARENT_FD``): lower its priority, serve its two pipe ends, and end
    quietly on Ctrl-C or when the master is gone."""
    lower_priority()
    with contextlib.suppress(KeyboardInterrupt, BrokenPipeError):
        serve(int(sys.argv[1]), int(sys.argv[2]))


def interrupt_and_reap(proc: subprocess.Popen, timeout_s: float) -> None:
    """Ctrl-C a child process, kill it if it is still there after ``timeout_s``, reap it."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def free_tcp_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def console_fds() -> tuple[int, int]:
    """The console's pipe, taken off stdin and stdout (duplicated), with stdout then pointing
    at stderr: a stray print can no longer corrupt the protocol."""
    rx, tx = os.dup(sys.stdin.fileno()), os.dup(sys.stdout.fileno())
    sys.stdout.flush()
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    return rx, tx


@contextlib.contextmanager
def joystick_process(files: list[str], link_path: str, steer: bool = False,
                     transport: str = "serial", netft_port: int | None = None
                     ) -> Iterator[tuple[str, LineWriter | None]]:
    """``haptic device emulate`` (``transport``: our serial protocol, or an slcan adapter on
    the simulated CAN bus, on a pseudo-terminal; or a CAN-FD bus between processes, ``udp``,
    at ``link_path`` = GROUP:PORT) as a child process with the scenario's scripted hand, or
    with ``steer`` a hand steered through the yielded writer (its stdin), its Net F/T box (if
    the config has one) at ``netft_port``; yields where the master connects and that writer,
    always ends and reaps the process."""
    args = [sys.executable, "-m", "haptic.cli", "device", "emulate", "--transport", transport,
            "--link", link_path, *(["--steer"] if steer else []),
            *(["--netft-port", str(netft_port)] if netft_port is not None else [])]
    for f in files:
        args += ["--config", f]
    proc = subprocess.Popen(args, stdin=subprocess.PIPE if steer else subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], JOYSTICK_START_S)
        path = proc.stdout.readline().strip() if ready else ""
        if not path:
            raise UserError(f"the simulated joystick did not start: {proc.stderr.read()[-200:]}")
        yield path, None if proc.stdin is None else LineWriter(proc.stdin.fileno())
    finally:
        interrupt_and_reap(proc, 3.0)
        for stream in (proc.stdin, proc.stdout, proc.stderr):
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()
