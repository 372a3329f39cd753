"""A small client of Foxglove's WebSocket protocol (``foxglove.sdk.v1``, the SDK's; the older
``foxglove.websocket.v1`` offered too), for the live view's tests and the ``loop`` bench's
attached client. The Foxglove SDK for Python has a server and no client, so this one is built
on ``websockets`` (the ``test`` and ``bench`` extras).

What it speaks: the server's ``serverInfo`` and ``advertise`` (JSON text frames), the client's
``subscribe`` / ``unsubscribe``, and the server's binary message data frames (opcode 1, the
subscription id as uint32 and the log time as uint64 ns, little-endian, then the payload).
Payloads decode with the schema the channel advertises: ``json`` channels as JSON, ``protobuf``
channels with ``google.protobuf`` from the ``FileDescriptorSet`` the server sends (base64).

``python -m bench.foxglove_client URL --seconds S``: connect (retrying until the server is up),
subscribe to every channel, read for S seconds, print the messages per topic as JSON.
"""

from __future__ import annotations

import argparse
import base64
import collections
import contextlib
import functools
import json
import struct
import sys
import time
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 0x01
_DATA_HEAD = struct.Struct("<BIQ")


class FoxgloveClient:
    """One connection: ``channels`` (topic -> its advertisement) as advertised so far,
    ``server_info``, and the subscriptions made (subscription id -> topic)."""

    def __init__(self, url: str, open_timeout_s: float = 10.0, max_queue: int = 16) -> None:
        self._stack = contextlib.ExitStack()
        self.ws: ClientConnection = self._stack.enter_context(connect(
            url, subprotocols=list(SUBPROTOCOLS), open_timeout=open_timeout_s, max_size=None,
            max_queue=max_queue))
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[str, dict[str, Any]] = {}
        self.subscriptions: dict[int, str] = {}
        self.statuses: list[dict[str, Any]] = []
        """``status`` messages the server sent (warnings, errors)."""
        self._next_id = 1
        self._pending: collections.deque[tuple[str, int, bytes]] = collections.deque()

    def close(self) -> None:
        """Close the connection."""
        self._stack.close()

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _take(self, frame: str | bytes) -> None:
        """One frame from the server: a JSON op kept, or a message data frame queued."""
        if isinstance(frame, str):
            op = json.loads(frame)
            if op.get("op") == "serverInfo":
                self.server_info = op
            elif op.get("op") == "advertise":
                for ch in op["channels"]:
                    self.channels[ch["topic"]] = ch
            elif op.get("op") == "unadvertise":
                gone = set(op["channelIds"])
                self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
            elif op.get("op") == "status":
                self.statuses.append(op)
            return
        opcode, sub, log_time = _DATA_HEAD.unpack_from(frame)
        if opcode == MESSAGE_DATA and sub in self.subscriptions:
            self._pending.append((self.subscriptions[sub], log_time,
                                  bytes(frame[_DATA_HEAD.size:])))

    def _read(self, deadline: float) -> bool:
        """Take one frame arriving before ``deadline`` (monotonic s); False when none came."""
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        try:
            frame = self.ws.recv(timeout=left)
        except TimeoutError:
            return False
        self._take(frame)
        return True

    def advertised(self, topics: tuple[str, ...] | list[str], timeout_s: float = 10.0,
                   ) -> dict[str, dict[str, Any]]:
        """Wait until every one of ``topics`` is advertised; their advertisements (TimeoutError
        naming the missing ones)."""
        deadline = time.monotonic() + timeout_s
        while missing := [t for t in topics if t not in self.channels]:
            if not self._read(deadline):
                raise TimeoutError(f"not advertised within {timeout_s:g} s: {missing}")
        return {t: self.channels[t] for t in topics}

    def subscribe(self, topics: tuple[str, ...] | list[str]) -> list[int]:
        """Subscribe to advertised ``topics``; the subscription ids."""
        subs = []
        for topic in topics:
            self.subscriptions[self._next_id] = topic
            subs.append({"id": self._next_id, "channelId": self.channels[topic]["id"]})
            self._next_id += 1
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        return [s["id"] for s in subs]

    def unsubscribe(self, ids: list[int]) -> None:
        """End these subscriptions (messages already queued for them are dropped here)."""
        for i in ids:
            self.subscriptions.pop(i, None)
        self.ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": ids}))

    def message(self, timeout_s: float = 10.0) -> tuple[str, int, bytes] | None:
        """The next message on a subscription: (topic, log time ns, payload); None when none
        came within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not self._pending:
            if not self._read(deadline):
                return None
        return self._pending.popleft()

    def until(self, counts: dict[str, int], timeout_s: float = 30.0,
              ) -> dict[str, list[tuple[int, Any]]]:
        """Read until each topic of ``counts`` has had that many messages (decoded, with their
        log times); TimeoutError naming what is short."""
        deadline = time.monotonic() + timeout_s
        got: dict[str, list[tuple[int, Any]]] = {t: [] for t in counts}
        while short := {t: n for t, n in counts.items() if len(got[t]) < n}:
            m = self.message(deadline - time.monotonic())
            if m is None:
                have = {t: len(got[t]) for t in short}
                raise TimeoutError(f"within {timeout_s:g} s only {have} of {short}")
            topic, log_time, payload = m
            if topic in got:
                got[topic].append((log_time, self.decode(topic, payload)))
        return got

    def decode(self, topic: str, payload: bytes) -> Any:
        """A message of ``topic`` decoded with its channel's advertised schema: a JSON object,
        or a protobuf message as a dict (field names as in the ``.proto``)."""
        ch = self.channels[topic]
        if ch["encoding"] == "json":
            return json.loads(payload)
        if ch["encoding"] == "protobuf":
            from google.protobuf import json_format

            cls = _protobuf_class(ch["schemaName"], ch["schema"])
            return json_format.MessageToDict(cls.FromString(payload),
                                             preserving_proto_field_name=True)
        raise ValueError(f"{topic}: no decoder for encoding {ch['encoding']!r}")


@functools.cache
def _protobuf_class(name: str, schema_b64: str) -> Any:
    """The message class ``name`` of a base64 ``FileDescriptorSet`` (its own pool)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def connect_when_up(url: str, timeout_s: float) -> FoxgloveClient:
    """A client of ``url``, retrying while the server is not listening yet (for a run whose
    server starts in its own time)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return FoxgloveClient(url, open_timeout_s=max(0.1, deadline - time.monotonic()))
        except OSError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.2)


def watch(url: str, seconds: float, up_timeout_s: float = 60.0) -> dict[str, Any]:
    """Subscribe to every channel of ``url`` (then say ``subscribed`` on stdout) and read for
    ``seconds`` or until interrupted: messages and bytes per topic."""
    counts: collections.Counter[str] = collections.Counter()
    size: collections.Counter[str] = collections.Counter()
    with connect_when_up(url, up_timeout_s) as client:
        client.advertised(["/telemetry"])
        client.subscribe(list(client.channels))
        print("subscribed", flush=True)
        end = time.monotonic() + seconds
        try:
            while (left := end - time.monotonic()) > 0:
                m = client.message(left)
                if m is not None:
                    counts[m[0]] += 1
                    size[m[0]] += len(m[2])
        except (ConnectionClosed, KeyboardInterrupt):
            pass
    return {"messages": dict(counts), "bytes": dict(size)}


def main() -> None:
    """``python -m bench.foxglove_client URL --seconds S``."""
    p = argparse.ArgumentParser(prog="python -m bench.foxglove_client")
    p.add_argument("url")
    p.add_argument("--seconds", type=float, default=10.0)
    args = p.parse_args()
    print(json.dumps(watch(args.url, args.seconds)))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
