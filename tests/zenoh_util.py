"""Zenoh on loopback for tests: free ports, link configs with scouting off, raw sessions,
openssl-made certificates, waiting on conditions (or on a child's stderr) with a deadline, and
runs in a thread."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import select
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import zenoh

from firmware_iface.zenoh_session import LinkParams, open_session


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bound to port 0, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int, proto: str = "tcp") -> str:
    """A loopback endpoint."""
    return f"{proto}/127.0.0.1:{port}"


def link(listen: str = "", connect: str = "", **kw: object) -> LinkParams:
    """Link params on loopback: multicast scouting off, explicit endpoints only."""
    return LinkParams(listen=listen, connect=connect, scouting=False, **kw)


@contextlib.contextmanager
def raw_session(params: LinkParams) -> Iterator[zenoh.Session]:
    """A bare session (to inject traffic), closed on exit."""
    with open_session(params) as s:
        yield s


def wait_for(cond: Callable[[], object], timeout_s: float, poll_s: float = 0.005) -> bool:
    """True as soon as ``cond()`` holds, False after ``timeout_s`` seconds without."""
    end = time.monotonic() + timeout_s
    while True:
        if cond():
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(poll_s)


def stderr_until(proc: subprocess.Popen, needle: str, timeout_s: float) -> str:
    """What ``proc`` wrote to stderr up to the end of the first line holding ``needle``. Read
    from the descriptor itself, so nothing waits unseen in the stream's buffer and
    ``communicate`` later reads the rest."""
    assert proc.stderr is not None
    fd = proc.stderr.fileno()
    got = b""
    deadline = time.monotonic() + timeout_s
    while (at := got.find(needle.encode())) < 0 or not re.search(b"[\r\n]", got[at:]):
        remaining = deadline - time.monotonic()
        if remaining <= 0 or not select.select([fd], [], [], remaining)[0]:
            raise AssertionError(f"no {needle!r} within {timeout_s:g} s: {got.decode()[-2000:]}")
        chunk = os.read(fd, 4096)
        if not chunk:
            raise AssertionError(f"stderr ended before {needle!r}: {got.decode()[-2000:]}")
        got += chunk
    return got.decode()


def line_holding(text: str, needle: str) -> str:
    """The first line of ``text`` holding ``needle`` (a status line's carriage returns split
    lines too)."""
    return next(line for line in re.split("[\r\n]", text) if needle in line)


def start_run(run: Callable[[], dict[str, Any]], name: str) -> tuple[threading.Thread, dict]:
    """``run`` started in a daemon thread ``name``, and the dict its summary lands in (or the
    exception that ended it, under ``"error"``)."""
    out: dict[str, Any] = {}

    def target() -> None:
        try:
            out.update(run())
        except BaseException as exc:
            out["error"] = exc

    thread = threading.Thread(target=target, name=name, daemon=True)
    thread.start()
    return thread, out


@dataclasses.dataclass(frozen=True)
class Certs:
    """PEM files: ``ca`` signs ``server`` and ``client``; ``rogue`` is signed by ``other_ca``."""

    ca: Path
    other_ca: Path
    server: tuple[Path, Path]
    client: tuple[Path, Path]
    rogue: tuple[Path, Path]


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=30)


def _ca(d: Path, name: str) -> Path:
    _openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", str(d / f"{name}.key"), "-out", str(d / f"{name}.pem"), "-days", "2",
        "-subj", f"/CN={name}", "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign",
    )
    return d / f"{name}.pem"


def _leaf(d: Path, name: str, ca: str, usage: str) -> tuple[Path, Path]:
    key, csr, pem, ext = (d / f"{name}{s}" for s in (".key", ".csr", ".pem", ".ext"))
    _openssl(
        "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}",
    )
    ext.write_text(
        "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\n"
        f"extendedKeyUsage={usage}\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n"
    )
    _openssl(
        "x509", "-req", "-in", str(csr), "-CA", str(d / f"{ca}.pem"), "-CAkey",
        str(d / f"{ca}.key"), "-CAcreateserial", "-out", str(pem), "-days", "2",
        "-extfile", str(ext),
    )
    return pem, key


def make_certs(d: Path) -> Certs:
    """A CA, a server (vehicle) certificate for 127.0.0.1/localhost, a client (master)
    certificate, and a rogue client certificate from another CA, made with ``openssl``."""
    ca, other = _ca(d, "ca"), _ca(d, "other_ca")
    return Certs(
        ca=ca,
        other_ca=other,
        server=_leaf(d, "server", "ca", "serverAuth,clientAuth"),
        client=_leaf(d, "client", "ca", "clientAuth"),
        rogue=_leaf(d, "rogue", "other_ca", "clientAuth"),
    )
