"""``haptic router``: a real zenoh router process on 127.0.0.1 that clients meet through, with
mutual TLS held across it (issue 21, deliverable 1). Every process and session a test starts
is ended by it."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from test_cli import haptic_command
from zenoh_util import (
    endpoint,
    free_port,
    link,
    make_certs,
    raw_session,
    stderr_until,
    wait_for,
)

from firmware_iface.vehicle_messages import Keys
from firmware_iface.zenoh_session import LinkError, LinkParams
from haptic.link.router import router_listen
from haptic.processes import interrupt_and_reap

PREFIX = "ebsm"



@contextlib.contextmanager
def router(tmp_path: Path, listen: str, toml: str = "") -> Iterator[tuple[subprocess.Popen, str]]:
    """``haptic router --json`` listening on ``listen``, with ``toml`` as its config; yields
    the process and its first line, and ends it (SIGINT, then kill) whatever happens."""
    cfg = tmp_path / "router.toml"
    cfg.write_text(toml)
    proc = subprocess.Popen([*haptic_command(), "router", "--config", str(cfg), "--listen", listen,
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=tmp_path, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first.startswith("haptic router: listening on"), first + proc.stderr.read()
        yield proc, first
    finally:
        interrupt_and_reap(proc, 10.0)


def _client(ep: str, **kw: object) -> LinkParams:
    return link(connect=ep, mode="client", **kw)


def _exchanged(sender: LinkParams, receiver: LinkParams, key: str) -> list[bytes]:
    """What ``receiver`` got of the puts ``sender`` made on ``key`` within 3 s (one every 50
    ms until the first arrives: on a loaded machine a second may be in flight by then)."""
    got: list[bytes] = []
    arrived = threading.Event()

    def on(sample: zenoh.Sample) -> None:
        got.append(bytes(sample.payload.to_bytes()))
        arrived.set()

    with raw_session(receiver) as rx, raw_session(sender) as tx:
        sub = rx.declare_subscriber(key, on)
        try:
            wait_for(lambda: (tx.put(key, b"scan"), arrived.is_set())[1], 3.0, poll_s=0.05)
        finally:
            sub.undeclare()
    return got


def test_two_clients_meet_through_the_router_and_it_logs_the_fleet(tmp_path: Path) -> None:
    ep = endpoint(free_port())
    keys = Keys(PREFIX, "uav7")
    with router(tmp_path, ep) as (proc, first):
        assert f'connect = "{ep}"' in first and "no TLS" in first
        got = _exchanged(_client(ep), _client(ep), keys.scan)
        assert got and got[0] == b"scan"
        with raw_session(_client(ep)) as vehicle:
            token = vehicle.liveliness().declare_token(keys.alive("vehicle"))
            with raw_session(_client(ep)) as master:

                def tokens() -> list[str]:
                    replies = master.liveliness().get(f"{PREFIX}/*/alive/**")
                    return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)

                assert wait_for(lambda: tokens() == [keys.alive("vehicle")], 3.0, poll_s=0.05)
                token.undeclare()  # the router forgets it before its clients do
                assert wait_for(lambda: tokens() == [], 3.0, poll_s=0.05)
        logged = stderr_until(proc, "haptic router: - uav7 vehicle", 3.0)
        proc.send_signal(signal.SIGINT)
        out, rest = proc.communicate(timeout=10)
    assert "haptic router: + uav7 vehicle" in logged + rest
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["listen"] == [ep] and summary["tls"] is False
    assert summary["seen"] == [keys.alive("vehicle")] and summary["alive"] == []
    assert proc.returncode == 0


def test_mutual_tls_holds_across_the_router(tmp_path: Path) -> None:
    certs = make_certs(tmp_path)
    ep = endpoint(free_port(), "tls")
    toml = (f'[link]\ntls_root_ca = "{certs.ca}"\ntls_cert = "{certs.server[0]}"\n'
            f'tls_key = "{certs.server[1]}"\n')
    member = {"tls_root_ca": str(certs.ca), "tls_cert": str(certs.client[0]),
              "tls_key": str(certs.client[1])}
    key = Keys(PREFIX, "uav1").scan
    with router(tmp_path, ep, toml) as (_, first):
        assert "mutual TLS" in first
        got = _exchanged(_client(ep, **member), _client(ep, **member), key)
        assert got and set(got) == {b"scan"}  # the sender puts until one arrives: maybe two
        # trusts the CA but has no certificate: as a client it cannot even open its session,
        # and as a peer it opens alone and hears nothing
        with pytest.raises(LinkError, match="Unable to connect"):
            _exchanged(_client(ep, **member), _client(ep, tls_root_ca=str(certs.ca)), key)
        outsider = link(connect=ep, tls_root_ca=str(certs.ca))
        assert _exchanged(_client(ep, **member), outsider, key) == []


def test_plain_endpoints_are_refused_when_tls_is_set(tmp_path: Path) -> None:
    certs = make_certs(tmp_path)
    cfg = tmp_path / "tls.toml"
    cfg.write_text(f'[link]\ntls_root_ca = "{certs.ca}"\ntls_cert = "{certs.server[0]}"\n'
                   f'tls_key = "{certs.server[1]}"\n')
    proc = subprocess.run([*haptic_command(), "router", "--config", str(cfg), "--listen",
                           "tcp/127.0.0.1:7447", "--duration", "0.1"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "haptic: [link] listen must use tls/ endpoints when TLS is set, got "
        "'tcp/127.0.0.1:7447'"]


@pytest.mark.parametrize("listen", ["not an endpoint", "tcp/127.0.0.1:1,nope"])
def test_a_bad_endpoint_is_one_line(listen: str) -> None:
    proc = subprocess.run([*haptic_command(), "router", "--listen", listen, "--duration", "0.1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"haptic: router --listen must be comma-separated endpoints like "
        f"\"tcp/127.0.0.1:7447\", got {listen.split(',')[-1]!r}"]


def test_where_the_router_listens() -> None:
    assert router_listen(LinkParams(), None) == ["tcp/0.0.0.0:7447"]
    assert router_listen(LinkParams(listen="tcp/10.0.0.1:7000"), None) == ["tcp/10.0.0.1:7000"]
    assert router_listen(LinkParams(), ["tcp/a:1,tcp/b:2", "tcp/c:3"]) == [
        "tcp/a:1", "tcp/b:2", "tcp/c:3"]
