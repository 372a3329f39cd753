"""The live view in Foxglove (issue 22): the pure scene (``haptic.live.scene``), the server
(``haptic.live.server``) spoken to by a real WebSocket client of Foxglove's protocol
(``bench.foxglove_client``), its process fed over a pipe (``haptic.live.view``), and a real ``haptic
sim --headless --foxglove`` run. No timing assertions but the system test's cadence, read from
the messages' own stamps (the master's clock), not from this machine's."""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import signal
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from zenoh_util import line_holding, stderr_until

from bench.foxglove_client import SUBPROTOCOLS, FoxgloveClient
from haptic.config import ConfigError, parse
from haptic.live import scene as ls
from haptic.live.server import (
    FLEET_TOPIC,
    SCAN_TOPIC,
    SCENE_TOPIC,
    TF_TOPIC,
    TOPICS,
    LiveServer,
)
from haptic.live.view import DEFAULT_LISTEN, LiveProcess, parse_listen
from haptic.processes import free_tcp_port, interrupt_and_reap
from haptic.recorder import SCHEMAS, scan_ranges
from haptic.session import RECORD_PERIOD_S

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 30.0
"""How long a test waits for an event before failing (a slow, shared machine)."""

OUTLINE = {"shape": "halfspace", "k_s": 0.1, "n": 4, "bearing_deg": [0.0, 90.0, 180.0, 270.0],
           "extent_m": [0.05, 0.04, 0.03, -0.01], "radius_m": 0.05, "d_sf_m": 0.5,
           "v_max_mps": 0.5, "rows": 3, "rejected": 0,
           "nearest": {"lambda_m": 1.2, "bearing": [0.0, 1.0, 0.0], "azimuth_rad": math.pi / 2}}
SIDE = {"n": 4, "bearing_deg": [0.0, 90.0, 180.0, 270.0], "extent_m": [0.05, 0.02, 0.05, 0.02],
        "radius_m": 0.05}
SCAN = {"azimuth_rad": [0.0262, 1.5446], "range_m": [1.25, 1.2]}
FLEET = {"selected": "uav1", "vehicles": [
    {"name": "uav1", "selected": True, "position": [1.0, 2.0, 0.0]},
    {"name": "uav2", "selected": False, "position": [4.0, -1.0, 0.5]},
    {"name": "uav3", "selected": False, "position": None}]}


def snap(t: float, pad: str = "") -> dict:
    """A telemetry snapshot with what the scene reads (and ``pad`` to make it large)."""
    out = {"t": t, "vehicle_name": "uav1", "v_ref": [0.3, 0.0, 0.0], "v_star": [0.2, 0.1, 0.0],
           "state": "ok", "vehicle": {"position": [1.0, 2.0, 0.0]}}
    return out | ({"pad": pad} if pad else {})


def parts(t: float, pad: str = "", fleet: dict | None = FLEET) -> dict:
    return {"snapshot": snap(t, pad), "outline": OUTLINE, "scan": SCAN, "fleet": fleet,
            "side": None}


def rotate(q: tuple[float, float, float, float], v: tuple) -> np.ndarray:
    """``v`` rotated by the unit quaternion ``q`` (x, y, z, w)."""
    x, y, z, w = q
    u = np.array([x, y, z])
    v = np.asarray(v, dtype=float)
    return 2 * np.dot(u, v) * u + (w * w - np.dot(u, u)) * v + 2 * w * np.cross(u, v)


def rss_kb(pid: int | str = "self") -> int:
    """The resident memory of a process, kB."""
    status = Path(f"/proc/{pid}/status").read_text()
    return int(status.split("VmRSS:")[1].split()[0])


# --- the pure scene ----------------------------------------------------------------------


def test_polar_loop_puts_each_extent_on_its_bearing_and_a_negative_one_at_the_origin() -> None:
    pts = ls.polar_loop([0.0, 90.0, 180.0, 270.0], [1.0, 2.0, 0.5, -0.3], 2.0)
    assert np.allclose(pts, [(2.0, 0.0, 0.0), (0.0, 4.0, 0.0), (-1.0, 0.0, 0.0),
                             (0.0, 0.0, 0.0)], atol=1e-12)
    side = ls.polar_loop([0.0, 90.0], [1.0, None], 1.0, "xz")
    assert np.allclose(side, [(1.0, 0.0, 0.0), (0.0, 0.0, 0.0)], atol=1e-12)


def test_the_velocity_set_is_metres_of_travel_in_the_horizon_and_the_edkb_metres_of_deflection(
) -> None:
    (vset,) = ls.velocity_set_lines(OUTLINE)
    (edkb,) = ls.edkb_lines(OUTLINE)
    # extent_m = k_s v: 0.05 m of deflection at k_s = 0.1 s is 0.5 m/s, 0.5 m in 1 s
    assert vset.points[0] == pytest.approx((0.05 / 0.1 * ls.HORIZON_S, 0.0, 0.0))
    assert edkb.points[0] == pytest.approx((0.05, 0.0, 0.0))
    assert vset.points[1] == pytest.approx((0.0, 0.4 * ls.HORIZON_S, 0.0), abs=1e-12)
    assert vset.points[3] == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)  # the origin outside
    assert len(ls.velocity_set_lines(OUTLINE, SIDE)) == 2
    assert ls.velocity_set_lines(OUTLINE, SIDE)[1].points[1] == pytest.approx(
        (0.0, 0.0, 0.2 * ls.HORIZON_S), abs=1e-12)
    assert ls.velocity_set_lines(OUTLINE | {"k_s": 0.0}) == []


@pytest.mark.parametrize("d", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (-1, 0, 0), (0.3, -0.2, 0.5),
                               (-0.5, 0.01, -0.2)])
def test_an_arrow_points_along_its_velocity_and_is_its_speed_times_the_horizon_long(d) -> None:
    arrow = ls.velocity_arrow(list(d), ls.BLUE)
    assert arrow is not None
    speed = float(np.linalg.norm(d))
    assert arrow.length_m == pytest.approx(speed * ls.HORIZON_S)
    assert np.linalg.norm(arrow.orientation) == pytest.approx(1.0)
    assert np.allclose(rotate(arrow.orientation, (1.0, 0.0, 0.0)), np.asarray(d) / speed,
                       atol=1e-12)


def test_no_arrow_for_an_unknown_or_zero_velocity() -> None:
    assert ls.velocity_arrow(None, ls.BLUE) is None
    assert ls.velocity_arrow([None, 0.0, 0.0], ls.BLUE) is None
    assert ls.velocity_arrow([0.0, 0.0, 0.0], ls.BLUE) is None


def test_the_vehicle_entities_in_base_link() -> None:
    two = {e.id: e for e in ls.vehicle_entities(snap(1.0), OUTLINE, None, dims=2)}
    assert set(two) == {"velocity_set", "edkb", "d_sf", "nearest", "v_ref", "v_star"}
    assert {e.frame_id for e in two.values()} == {ls.BASE_FRAME}
    (ring,) = two["d_sf"].lines  # a ring in 2-D, of radius d_sf
    assert np.allclose(np.linalg.norm(ring.points, axis=1), OUTLINE["d_sf_m"])
    (nearest,) = two["nearest"].spheres
    assert nearest.position == pytest.approx((0.0, 1.2, 0.0))
    three = {e.id: e for e in ls.vehicle_entities(snap(1.0), OUTLINE, SIDE, dims=3)}
    (sphere,) = three["d_sf"].spheres  # a sphere in 3-D, of diameter 2 d_sf
    assert sphere.size_m == pytest.approx(2 * OUTLINE["d_sf_m"]) and not three["d_sf"].lines
    assert len(three["edkb"].lines) == 2
    # no boundary yet: only the arrows
    assert {e.id for e in ls.vehicle_entities(snap(1.0), None, None, 2)} == {"v_ref", "v_star"}


def test_the_fleet_markers_are_the_others_where_their_position_is_known() -> None:
    (marker,) = ls.fleet_entities(FLEET)
    assert marker.id == "fleet/uav2" and marker.frame_id == ls.WORLD_FRAME
    assert marker.spheres[0].position == (4.0, -1.0, 0.5)
    assert marker.texts[0].text == "uav2"
    assert ls.fleet_entities(None) == []


def test_the_laser_scan_is_the_recordings_scan_bins_and_the_pose_the_states_position() -> None:
    laser = ls.laser(SCAN)
    ranges = scan_ranges(SCAN)
    assert laser.ranges == [float(r) for r in ranges]
    step = (laser.end_rad - laser.start_rad) / (len(ranges) - 1)
    assert laser.start_rad == pytest.approx(-math.pi + step / 2)
    assert ls.position_of(snap(1.0)) == (1.0, 2.0, 0.0)
    assert ls.position_of({"t": 1.0, "vehicle": {"position": [None, 0.0, 0.0]}}) is None
    assert ls.position_of({"t": 1.0}) is None


def test_listen_addresses_and_the_config_key() -> None:
    assert parse_listen(DEFAULT_LISTEN) == ("127.0.0.1", 8765)
    assert parse_listen("[::1]:0") == ("::1", 0)
    for bad in ("8765", "host:", ":8765", "host:http", "host:70000"):
        with pytest.raises(ValueError, match="is not HOST:PORT"):
            parse_listen(bad)
    assert parse({}).foxglove.listen == ""
    assert parse({"foxglove": {"listen": "0.0.0.0:9000"}}).foxglove.listen == "0.0.0.0:9000"
    with pytest.raises(ConfigError) as err:
        parse({"foxglove": {"listen": "nowhere"}}, "m.toml")
    assert str(err.value).startswith("m.toml: [foxglove] listen must be")
    assert "\n" not in str(err.value)


# --- the server, and a client of Foxglove's protocol ---------------------------------------


@pytest.fixture
def server() -> Iterator[LiveServer]:
    srv = LiveServer("127.0.0.1", 0, backlog=16, dims=2, wall_offset_s=1000.0)
    try:
        yield srv
    finally:
        srv.close()


def client_of(srv: LiveServer) -> FoxgloveClient:
    return FoxgloveClient(f"ws://127.0.0.1:{srv.port}", open_timeout_s=WAIT_S)


def test_the_server_advertises_the_recordings_channels_with_its_schemas_and_the_3d_ones(
        server: LiveServer) -> None:
    with client_of(server) as client:
        assert client.subprotocol == SUBPROTOCOLS[0]
        adv = client.advertised(TOPICS, WAIT_S)
        assert client.server_info is not None and client.server_info["name"] == "ebsm-haptics"
    for topic, schema in SCHEMAS.items():
        ch = adv[topic]
        assert (ch["encoding"], ch["schemaEncoding"]) == ("json", "jsonschema")
        assert ch["schemaName"] == schema["title"]
        assert json.loads(ch["schema"]) == schema  # one source of truth: the recorder's
    assert {t: (adv[t]["encoding"], adv[t]["schemaName"]) for t in
            (SCAN_TOPIC, SCENE_TOPIC, FLEET_TOPIC, TF_TOPIC)} == {
        SCAN_TOPIC: ("protobuf", "foxglove.LaserScan"),
        SCENE_TOPIC: ("protobuf", "foxglove.SceneUpdate"),
        FLEET_TOPIC: ("protobuf", "foxglove.SceneUpdate"),
        TF_TOPIC: ("protobuf", "foxglove.FrameTransform")}


def test_a_subscriber_gets_the_poll_decoded_with_the_advertised_schemas(
        server: LiveServer) -> None:
    topics = ["/setpoint", "/scan", SCAN_TOPIC, SCENE_TOPIC, FLEET_TOPIC, TF_TOPIC]
    with client_of(server) as client:
        client.advertised(topics, WAIT_S)
        client.subscribe(topics)
        assert server.wait_subscribed(len(topics), WAIT_S)
        server.publish(parts(2.5))
        got = client.until(dict.fromkeys(topics, 1), WAIT_S)
    stamp_ns = round((2.5 + 1000.0) * 1e9)  # the master's clock on the wall clock
    assert {got[t][0][0] for t in topics} == {stamp_ns}
    assert got["/setpoint"][0][1]["v_star"] == [0.2, 0.1, 0.0]
    assert got["/scan"][0][1]["range_m"] == SCAN["range_m"]
    laser = got[SCAN_TOPIC][0][1]
    assert laser["frame_id"] == "base_link"
    ranges = np.array([float(r) for r in laser["ranges"]])
    assert np.array_equal(ranges, scan_ranges(SCAN).astype(float))
    scene = got[SCENE_TOPIC][0][1]
    assert scene["deletions"] == [{"timestamp": scene["deletions"][0]["timestamp"],
                                   "type": "ALL"}]
    entities = {e["id"]: e for e in scene["entities"]}
    assert set(entities) == {"velocity_set", "edkb", "d_sf", "nearest", "v_ref", "v_star"}
    assert all(e["frame_id"] == "base_link" for e in entities.values())
    assert entities["velocity_set"]["lines"][0]["type"] == "LINE_LOOP"
    assert entities["velocity_set"]["lines"][0]["points"][0]["x"] == pytest.approx(0.5)
    (arrow,) = entities["v_star"]["arrows"]
    length = arrow.get("shaft_length", 0.0) + arrow["head_length"]  # protobuf leaves out 0
    assert length == pytest.approx(math.hypot(0.2, 0.1) * ls.HORIZON_S)
    (nearest,) = entities["nearest"]["spheres"]
    assert nearest["pose"]["position"]["y"] == pytest.approx(1.2)
    (marker,) = got[FLEET_TOPIC][0][1]["entities"]
    assert marker["frame_id"] == "world" and marker["texts"][0]["text"] == "uav2"
    tf = got[TF_TOPIC][0][1]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "base_link")
    assert tf["translation"] == {"x": 1.0, "y": 2.0}  # protobuf leaves out z = 0
    assert tf["rotation"] == {"w": 1.0}
    assert server.counts["/telemetry"] == 1 and server.counts[TF_TOPIC] == 1


def test_a_stalled_client_loses_messages_past_its_backlog_and_holds_no_memory(
        server: LiveServer) -> None:
    published = 3000
    pad = "x" * 20_000  # 60 MB in all: held, it would show
    with client_of(server) as stalled, client_of(server) as fresh:
        stalled.advertised(["/telemetry"], WAIT_S)
        fresh.advertised(["/telemetry"], WAIT_S)
        stalled.subscribe(["/telemetry"])
        assert server.wait_subscribed(1, WAIT_S)
        before = rss_kb()
        for k in range(published):  # the stalled client reads none of them meanwhile
            server.publish(parts(k * RECORD_PERIOD_S, pad, fleet=None))
        grown_kb = rss_kb() - before
        fresh.subscribe(["/telemetry"])
        assert server.wait_subscribed(2, WAIT_S)
        server.publish(parts(published * RECORD_PERIOD_S, fleet=None))
        (last,) = fresh.until({"/telemetry": 1}, WAIT_S)["/telemetry"]
        assert last[1]["t"] == pytest.approx(published * RECORD_PERIOD_S)  # still served
        ts = []
        while (m := stalled.message(2.0)) is not None:
            ts.append(json.loads(m[2])["t"])
    assert grown_kb < 20_000, grown_kb
    dropped = published + 1 - len(ts)
    assert dropped > published // 2  # counted: the stalled client's gaps
    assert ts == sorted(ts) and ts[-1] == pytest.approx(published * RECORD_PERIOD_S)


def test_a_client_flooding_subscriptions_costs_the_others_nothing(server: LiveServer) -> None:
    with client_of(server) as flood, client_of(server) as quiet:
        flood.advertised(TOPICS, WAIT_S)
        quiet.advertised(["/setpoint"], WAIT_S)
        for _ in range(200):
            flood.unsubscribe(flood.subscribe(list(TOPICS)))
        quiet.subscribe(["/setpoint"])
        assert server.wait_subscribed(200 * len(TOPICS) + 1, WAIT_S)
        server.publish(parts(1.0))
        (msg,) = quiet.until({"/setpoint": 1}, WAIT_S)["/setpoint"]
    assert msg[1]["t"] == 1.0


# --- the server's process, fed over a pipe -----------------------------------------------


def test_the_live_process_serves_what_it_is_handed_and_reports_it() -> None:
    live = LiveProcess("127.0.0.1:0", dims=2, backlog=16, clock_s=0.0)
    try:
        for k in range(3):
            live.offer(parts(k * RECORD_PERIOD_S))
        deadline = time.monotonic() + WAIT_S
        while live.port is None and time.monotonic() < deadline:
            select.select([live._reader.fd], [], [], deadline - time.monotonic())
            live.notices()
        with FoxgloveClient(live.url or "", open_timeout_s=WAIT_S) as client:
            client.advertised(["/setpoint"], WAIT_S)
            client.subscribe(["/setpoint"])
            got = None
            for k in range(3, 3 + 10 * int(WAIT_S)):  # until the subscription takes
                live.offer(parts(k * RECORD_PERIOD_S))
                if (got := client.message(0.1)) is not None:
                    break
            assert got is not None and got[0] == "/setpoint"
    finally:
        report = live.close()
    assert report["error"] is None and report["dropped"] == 0 and report["clients"] == 1
    assert report["handed"] >= 4 and report["messages"]["/telemetry"] == report["handed"]
    assert report["url"] == f"ws://127.0.0.1:{live.port}"


def test_a_port_in_use_is_reported_in_one_line_and_the_poll_goes_on() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        live = LiveProcess(f"127.0.0.1:{port}", dims=2, backlog=16, clock_s=0.0)
        try:
            deadline = time.monotonic() + WAIT_S
            while live.error is None and time.monotonic() < deadline:
                select.select([live._reader.fd], [], [], deadline - time.monotonic())
                live.notices()
            assert not live.hand(b"")  # nothing more is handed once failed
        finally:
            report = live.close()
    assert report["error"] == f"live view on 127.0.0.1:{port}: Failed to bind port: Address " \
                              "already in use (os error 98)"
    assert report["url"] is None and report["handed"] == 0


def test_a_dead_server_process_is_reported_and_offers_return_at_once() -> None:
    live = LiveProcess("127.0.0.1:0", dims=2, backlog=16, clock_s=0.0)
    try:
        os.kill(live.pid, signal.SIGKILL)
        live._proc.wait()
        for k in range(5):
            live.offer(parts(k * 0.05))
    finally:
        report = live.close()
    assert report["error"] == "live view stopped: its server process is gone"


# --- the whole system --------------------------------------------------------------------


@contextlib.contextmanager
def sim(port: int, duration_s: float) -> Iterator[subprocess.Popen]:
    """``haptic sim --headless --foxglove 127.0.0.1:PORT --json`` as a child process, ended
    and reaped by the end."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "haptic.cli", "sim", "--headless", "--json", "--duration",
         str(duration_s), "--foxglove", f"127.0.0.1:{port}"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        interrupt_and_reap(proc, WAIT_S)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def test_a_real_sim_serves_the_session_live_at_the_recordings_rate() -> None:
    port = free_tcp_port()
    topics = ["/setpoint", "/vehicle", "/scan", SCAN_TOPIC, SCENE_TOPIC, TF_TOPIC]
    with sim(port, 12.0) as proc:
        line = line_holding(stderr_until(proc, "live view: open", 60.0), "live view: open")
        assert f"ws://127.0.0.1:{port}" in line and "layout.json" in line
        with FoxgloveClient(f"ws://127.0.0.1:{port}", open_timeout_s=WAIT_S) as client:
            adv = client.advertised(TOPICS, WAIT_S)
            assert json.loads(adv["/telemetry"]["schema"]) == SCHEMAS["/telemetry"]
            client.subscribe(topics)
            got = client.until(dict.fromkeys(topics, 40), 60.0)
        out, err = proc.communicate(timeout=120.0)
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads(out)
    live = summary["live"]
    assert live["error"] is None and live["clients"] == 1 and live["handed"] > 40
    assert live["url"] == f"ws://127.0.0.1:{port}"
    assert live["messages"]["/setpoint"] == live["handed"]
    # the recording's cadence, on the master's own clock (the JSON messages' t)
    ts = [m["t"] for _, m in got["/setpoint"]]
    assert statistics.median(np.diff(ts)) == pytest.approx(RECORD_PERIOD_S, rel=0.25)
    # every channel of one poll carries that poll's values: same stamp, same numbers
    by_stamp = {topic: dict(got[topic]) for topic in topics}
    common = set.intersection(*(set(v) for v in by_stamp.values()))
    assert common, "no poll seen on every channel"
    for stamp in sorted(common):
        setpoint, vehicle = by_stamp["/setpoint"][stamp], by_stamp["/vehicle"][stamp]
        assert setpoint["vehicle_name"] == vehicle["vehicle_name"] == "uav1"
        laser = by_stamp[SCAN_TOPIC][stamp]
        expected = scan_ranges(by_stamp["/scan"][stamp]).astype(float)
        assert np.array_equal([float(r) for r in laser["ranges"]], expected)
        tf = by_stamp[TF_TOPIC][stamp]["translation"]
        assert [tf.get(k, 0.0) for k in "xyz"] == pytest.approx(vehicle["position"])
        entities = {e["id"]: e for e in by_stamp[SCENE_TOPIC][stamp]["entities"]}
        assert {"velocity_set", "edkb", "d_sf", "nearest"} <= set(entities)
        v_star = setpoint["v_star"]
        if "v_star" in entities:
            (arrow,) = entities["v_star"]["arrows"]
            assert arrow.get("shaft_length", 0.0) + arrow["head_length"] == pytest.approx(
                math.hypot(*v_star) * ls.HORIZON_S)
        else:
            assert math.hypot(*v_star) < 1e-6


def test_the_shipped_layout_shows_what_the_live_view_serves() -> None:
    layout = json.loads((ROOT / "examples/foxglove/layout.json").read_text())
    panels = layout["configById"]
    three_d = panels["3D!live"]
    assert three_d["followTf"] == ls.BASE_FRAME
    assert set(three_d["topics"]) == {SCAN_TOPIC, SCENE_TOPIC, FLEET_TOPIC}
    paths = [p["value"] for p in panels["Plot!setpoint"]["paths"]]
    assert paths == [f"/setpoint.{f}[{i}]" for f in ("v_ref", "v_star") for i in range(3)]
    assert {"v_ref", "v_star"} <= set(SCHEMAS["/setpoint"]["properties"])
    assert panels["RawMessages!telemetry"]["topicPath"] in TOPICS

    def leaves(node: object) -> list[str]:
        if isinstance(node, str):
            return [node]
        assert isinstance(node, dict)
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
