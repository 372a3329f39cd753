"""ROS 2 through rmw_zenoh's wire (SPEC §9 "ROS 2"): keys, liveliness tokens, attachments and
CDR against rmw_zenoh's documented examples and hand-made bytes; LaserScan to scan (REP 117);
and the onboard adapter (``onboard.ros2``) end to end against the ROS 2 double
(``sim_device.ros2_double``, whose wire code is written independently of the adapter's).

Sessions are on 127.0.0.1 with multicast scouting off, each closed by its test. Where nothing
can be waited on (the adapter's ring is polled) the tests poll with a deadline.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import struct
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore
from zenoh_util import endpoint, free_port, wait_for

from ebsm.boundary import build_boundary
from ebsm.guard import DISCHARGE, MODULATED, guard
from ebsm.params import EbsmParams
from ebsm.scan import clean_ranges
from firmware_iface import rmw_zenoh as rz
from firmware_iface.vehicle_messages import MAX_BEAMS
from firmware_iface.zenoh_session import LinkParams
from onboard.node import OnboardNode
from onboard.params import OnboardParams
from onboard.ros2 import SCAN_RING, Ros2Vehicle
from onboard.ros2_params import Ros2Params
from sim_device.ros2_double import Ros2Double

TS = get_typestore(Stores.ROS2_JAZZY)
EBSM = EbsmParams()
STRING = "std_msgs/msg/String"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
HASHES = {
    rz.LASER_SCAN: "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
    rz.TWIST: "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    rz.TWIST_STAMPED: "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
}
"""The fact sheet's table (matching ``ros2 topic info -v`` output found in public material)."""
FAN_BEAMS = 1081
FAN_INC = 1.5 * math.pi / (FAN_BEAMS - 1)
FAN_MIN = -0.75 * math.pi


def fan(obstacle_m: float) -> np.ndarray:
    """A 270-degree LaserScan's ranges: one return ``obstacle_m`` straight ahead, else free."""
    r = np.full(FAN_BEAMS, np.inf)
    r[FAN_BEAMS // 2] = obstacle_m
    return r


# --- keys and tokens (docs/design.md examples) ------------------------------------------------


def test_talker_key_is_rmw_zenohs_example() -> None:
    assert rz.topic_key(17, "/chatter", STRING) == (
        "17/chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
    assert rz.topic_key(0, "/chatter", STRING) == (
        f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}")


def test_namespaced_keys_keep_their_slashes() -> None:
    want = f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert rz.topic_key(0, "chatter", STRING, "/robot1") == want
    assert rz.topic_key(0, "/robot1/chatter", STRING) == want
    assert rz.topic_key(0, "/scan", rz.LASER_SCAN, "/robot1") == (
        f"0/scan/sensor_msgs::msg::dds_::LaserScan_/{HASHES[rz.LASER_SCAN]}")
    assert rz.topic_key_any_hash(3, "/cmd_vel", rz.TWIST) == (
        "3/cmd_vel/geometry_msgs::msg::dds_::Twist_/*")
    for bad_ns, bad_topic in (("robot1", "/x"), ("/", "a//b"), ("/", "x/"), ("/", ""),
                              ("/a b", "x"), ("/", "~/x"), ("/", "1x")):
        with pytest.raises(rz.WireError):
            rz.topic_key(0, bad_topic, STRING, bad_ns)
    with pytest.raises(rz.WireError):
        rz.topic_key(233, "/x", STRING)


def test_rihs01_hashes_come_from_rosbags() -> None:
    for ros_type, h in HASHES.items():
        assert rz.type_hash(ros_type) == h
    assert rz.type_hash(STRING) == STRING_HASH
    with pytest.raises(rz.WireError):
        rz.type_hash("nope_msgs/msg/Nothing")


def test_liveliness_tokens_are_the_design_docs() -> None:
    listener = rz.NodeInfo(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "", "listener")
    assert rz.node_token(listener) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener")
    assert rz.endpoint_token(listener, 10, rz.SUBSCRIPTION, "/chatter", STRING) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
        f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,10:,:,:,,")
    talker = rz.NodeInfo(2, "8b20917502ee955ac4476e0266340d5c", 0, "/", "talker")
    assert rz.endpoint_token(talker, 10, rz.PUBLISHER, "chatter", STRING, rz.Qos(depth=7)) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
    assert rz.discovery_key(2) == "@ros2_lv/2/**"


def test_names_are_mangled_in_tokens_only() -> None:
    node = rz.NodeInfo(0, "a0b0c", 3, "/robot1/arm", "scanner", enclave="/sros/x")
    assert rz.node_token(node) == "@ros2_lv/0/a0b0c/3/3/NN/%sros%x/%robot1%arm/scanner"
    tok = rz.endpoint_token(node, 4, rz.PUBLISHER, "scan", rz.LASER_SCAN, rz.SENSOR_DATA_QOS)
    assert tok.split("/")[9:] == ["%robot1%arm%scan", "sensor_msgs::msg::dds_::LaserScan_",
                                  HASHES[rz.LASER_SCAN], "2::,5:,:,:,,"]
    for zid in ("0a0b", "ABC", "", "g1"):
        with pytest.raises(rz.WireError):
            rz.NodeInfo(0, zid, 0, "", "n")
    with pytest.raises(rz.WireError):
        rz.NodeInfo(0, "a1", 0, "", "bad-name")


def test_qos_strings_are_rmw_zenohs() -> None:
    assert rz.Qos().keyexpr() == "::,10:,:,:,,"
    assert rz.SENSOR_DATA_QOS.keyexpr() == "2::,5:,:,:,,"
    assert rz.Qos(durability=rz.TRANSIENT_LOCAL, depth=1).keyexpr() == ":1:,1:,:,:,,"
    assert rz.Qos(history=rz.KEEP_ALL, depth=0).keyexpr() == "::2,:,:,:,,"
    assert rz.Qos(durability=rz.TRANSIENT_LOCAL, depth=1000, lifespan=(10, 0)).keyexpr() == (
        ":1:,1000:,:10,0:,,")


def test_gids_are_stable_and_tell_entities_apart() -> None:
    talker0 = ("@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
               f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
    g = rz.gid(talker0)
    assert len(g) == rz.GID_BYTES and g == rz.gid(talker0)
    assert g.hex() == hashlib.blake2b(talker0.encode(), digest_size=16).hexdigest()
    assert rz.gid(talker0.replace("/10/MP/", "/11/MP/")) != g


# --- attachment -------------------------------------------------------------------------------


def test_attachment_round_trip_and_layout() -> None:
    gid = bytes(range(16))
    att = rz.Attachment(7, 1_700_000_000_123_456_789, gid)
    raw = rz.encode_attachment(att)
    assert raw == struct.pack("<qq", 7, 1_700_000_000_123_456_789) + b"\x10" + gid
    assert len(raw) == 33
    assert rz.decode_attachment(raw) == att
    assert rz.decode_attachment(memoryview(raw)) == att
    extreme = rz.Attachment(-(2**63), 2**63 - 1, b"\xff" * 16)
    assert rz.decode_attachment(rz.encode_attachment(extreme)) == extreme
    with pytest.raises(rz.WireError):
        rz.encode_attachment(rz.Attachment(1, 2, b"short"))
    with pytest.raises(rz.WireError):
        rz.encode_attachment(rz.Attachment(2**63, 2, gid))


def test_malformed_attachments_are_refused_with_a_reason() -> None:
    good = rz.encode_attachment(rz.Attachment(1, 2, bytes(16)))
    old = (b"\x0fsequence_number" + struct.pack("<q", 1) + b"\x10source_timestamp"
           + struct.pack("<q", 2) + b"\x0asource_gid\x10" + bytes(16))
    cases = {
        None: "attachment missing",
        b"": "attachment length is not 33 bytes",
        good[:32]: "attachment length is not 33 bytes",
        good + b"\x00": "attachment length is not 33 bytes",
        good[:16] + b"\x0f" + good[17:]: "attachment gid length is not 16",
        old: "attachment in the old string-keyed format (rmw_zenoh before 0.2.4)",
    }
    assert len(old) == 77
    for raw, reason in cases.items():
        with pytest.raises(ValueError, match="^" + reason.replace("(", r"\(").replace(")", r"\)")
                           + "$"):
            rz.decode_attachment(raw)


# --- CDR --------------------------------------------------------------------------------------


def _rosbags_header(stamp_ns: int, frame: str) -> object:
    t = TS.types
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](
        sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame)


def test_cdr_bytes_are_rosbags() -> None:
    t = TS.types
    ranges = np.array([1.0, np.inf, -np.inf, np.nan, 0.25], dtype=np.float32)
    stamp = 1_700_000_001_000_000_002
    ours = rz.encode_laser_scan(rz.LaserScanMsg(stamp, "laser", -1.0, 1.0, 0.5, 0.001, 0.1,
                                                0.1, 10.0, ranges, np.arange(5.0)))
    theirs = bytes(TS.serialize_cdr(t[rz.LASER_SCAN](
        header=_rosbags_header(stamp, "laser"), angle_min=-1.0, angle_max=1.0,
        angle_increment=0.5, time_increment=0.001, scan_time=0.1, range_min=0.1, range_max=10.0,
        ranges=ranges, intensities=np.arange(5.0, dtype=np.float32)), rz.LASER_SCAN))
    assert ours == theirs and ours[:4] == rz.CDR_LE_HEADER
    v3 = t["geometry_msgs/msg/Vector3"]
    tw = t[rz.TWIST](linear=v3(x=0.5, y=-0.25, z=0.125), angular=v3(x=0.0, y=0.0, z=0.3))
    msg = rz.TwistMsg((0.5, -0.25, 0.125), (0.0, 0.0, 0.3), stamp, "base_link")
    assert rz.encode_twist(msg) == bytes(TS.serialize_cdr(tw, rz.TWIST))
    stamped = t[rz.TWIST_STAMPED](header=_rosbags_header(stamp, "base_link"), twist=tw)
    raw = rz.encode_twist(msg, stamped=True)
    assert raw == bytes(TS.serialize_cdr(stamped, rz.TWIST_STAMPED)) and len(raw) == 76


def test_twist_cdr_by_hand() -> None:
    raw = rz.encode_twist(rz.TwistMsg((0.5, 0.0, 0.0), (0.0, 0.0, 0.3)))
    assert raw == bytes.fromhex("00010000") + struct.pack("<6d", 0.5, 0, 0, 0, 0, 0.3)
    assert raw.hex() == ("00010000" "000000000000e03f" + "00" * 32 + "333333333333d33f")
    back = rz.decode_twist(raw)
    assert back.linear_mps == (0.5, 0.0, 0.0) and back.angular_radps == (0.0, 0.0, 0.3)
    assert back.stamp_ns is None


def test_round_trips_and_garbage() -> None:
    stamp = 1_700_000_000_000_000_001
    tw = rz.decode_twist(rz.encode_twist(rz.TwistMsg((1.0, 2.0, 3.0), stamp_ns=stamp,
                                                     frame_id="base_link"), True), True)
    assert tw == rz.TwistMsg((1.0, 2.0, 3.0), (0.0, 0.0, 0.0), stamp, "base_link")
    ranges = np.array([0.5, np.inf, np.nan, -np.inf])
    ls = rz.decode_laser_scan(rz.encode_laser_scan(rz.LaserScanMsg(
        stamp, "laser", -0.5, 0.5, 1 / 3, 0.0, 0.1, 0.1, 30.0, ranges)))
    assert ls.stamp_ns == stamp and ls.frame_id == "laser" and ls.intensities.size == 0
    np.testing.assert_array_equal(ls.ranges_m, ranges)
    assert ls.angle_increment_rad == pytest.approx(1 / 3, rel=1e-7)
    good = rz.encode_laser_scan(rz.LaserScanMsg(0, "", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
                                                np.ones(1)))
    for raw, reason in ((b"", "LaserScan CDR header invalid"),
                        (b"\x01\x01\x00\x00" + good[4:], "LaserScan CDR header invalid"),
                        (good[:-1], "LaserScan CDR unreadable (SerdeError)"),
                        (good + b"\x00" * 8, "LaserScan CDR unreadable (SerdeError)"),
                        (rz.CDR_LE_HEADER + b"\xff" * 40, "LaserScan CDR unreadable (SerdeError)")):
        with pytest.raises(rz.WireError) as err:
            rz.decode_laser_scan(raw)
        assert str(err.value) == reason
    with pytest.raises(rz.WireError, match=r"^Twist CDR unreadable"):
        rz.decode_twist(rz.CDR_LE_HEADER + b"\x00" * 8)


def test_odometry_round_trip_and_its_heading() -> None:
    yaw = 0.7
    q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    od = rz.OdometryMsg(1_700_000_000_000_000_001, "odom", "base_link", (1.0, -2.0, 3.0), q,
                        (0.5, 0.1, 0.0), (0.0, 0.0, 0.2))
    back = rz.decode_odometry(rz.encode_odometry(od))
    assert back == od and back.yaw_rad == pytest.approx(yaw)
    bad = rz.encode_odometry(dataclasses.replace(od, linear_mps=(math.nan, 0.0, 0.0)))
    with pytest.raises(rz.WireError, match=r"^Odometry not finite$"):
        rz.decode_odometry(bad)
    with pytest.raises(rz.WireError, match=r"^Odometry CDR unreadable"):
        rz.decode_odometry(rz.CDR_LE_HEADER + b"\x00" * 8)


# --- LaserScan -> scan (REP 117) --------------------------------------------------------------


def test_rep117_values_keep_the_projects_meaning() -> None:
    raw = [np.inf, -np.inf, np.nan, 0.05, 40.0, 1.2, -0.5]
    scan = rz.scan_from_laser_scan(-0.3, 0.1, raw, 0.1, 30.0)
    np.testing.assert_array_equal(scan.ranges_m[0],
                                  [np.inf, -np.inf, np.nan, 0.05, np.inf, 1.2, -0.5])
    assert (scan.range_min_m, scan.range_max_m) == (0.1, 30.0)
    np.testing.assert_allclose(scan.grid.azimuth_rad, -0.3 + 0.1 * np.arange(7), atol=1e-12)
    clean = clean_ranges(scan)
    # +inf free, above range_max free, -inf touching (0); NaN, below range_min, negative unknown
    np.testing.assert_array_equal(clean.lambda_m[0, [0, 1, 4, 5]], [np.inf, 0.0, np.inf, 1.2])
    np.testing.assert_array_equal(clean.unknown[0], [0, 0, 1, 1, 0, 0, 1])
    assert clean.rejected == 1


def test_fans_become_ascending_grids() -> None:
    scan = rz.scan_from_laser_scan(FAN_MIN, FAN_INC, fan(1.2), 0.1, 30.0)
    az = scan.grid.azimuth_rad
    assert az.size == FAN_BEAMS and az[540] == pytest.approx(0.0, abs=1e-12)
    assert scan.ranges_m[0, 540] == 1.2 and not scan.grid.full_circle
    # the same fan swept clockwise: the same scan
    rev = rz.scan_from_laser_scan(-FAN_MIN, -FAN_INC, fan(1.2)[::-1], 0.1, 30.0)
    np.testing.assert_allclose(rev.grid.azimuth_rad, az, atol=1e-12)
    np.testing.assert_array_equal(rev.ranges_m, scan.ranges_m)
    # a rear-facing fan crosses +-pi: its azimuths run on past pi, ascending
    rear = rz.scan_from_laser_scan(0.75 * math.pi, 0.01, np.ones(100), 0.1, 30.0)
    assert np.all(np.diff(rear.grid.azimuth_rad) > 0) and rear.grid.azimuth_rad[0] < math.pi
    # a whole turn from 0 (360 beams): starts at -pi, beam 0 (forward) lands at azimuth 0
    ring = np.arange(360.0) + 1.0
    full = rz.scan_from_laser_scan(0.0, 2 * math.pi / 360, ring, 0.1, 1000.0)
    assert full.grid.full_circle and full.grid.azimuth_rad[0] == pytest.approx(-math.pi)
    k = int(np.argmin(np.abs(full.grid.azimuth_rad)))
    assert full.ranges_m[0, k] == 1.0
    # -pi..pi inclusive (Gazebo's samples = 360): the last beam repeats the first, nearest wins
    dup = np.full(360, 5.0)
    dup[-1] = 2.0
    g = rz.scan_from_laser_scan(-math.pi, 2 * math.pi / 359, dup, 0.1, 30.0)
    assert g.grid.azimuth_rad.size == 359 and g.ranges_m[0, 0] == 2.0 and g.grid.full_circle
    one = rz.scan_from_laser_scan(0.0, 0.0, [3.0], 0.1, 30.0)  # one beam needs no increment
    assert one.ranges_m.shape == (1, 1)


@pytest.mark.parametrize(("args", "reason"), [
    ((0.0, math.nan, [1.0, 1.0], 0.1, 30.0), "angle_increment not finite"),
    ((0.0, math.inf, [1.0, 1.0], 0.1, 30.0), "angle_increment not finite"),
    ((math.nan, 0.1, [1.0, 1.0], 0.1, 30.0), "angle_min not finite"),
    ((0.0, 0.0, [1.0, 1.0, 1.0], 0.1, 30.0), "angle_increment degenerate (below 1e-5 rad)"),
    ((-math.pi, math.radians(1.0), np.ones(400), 0.1, 30.0), "fan beyond a full turn"),
    ((0.0, 0.1, [], 0.1, 30.0), "ranges empty"),
    ((0.0, 1e-5, np.ones(MAX_BEAMS + 1), 0.1, 30.0), "more beams than a scan may have (65536)"),
    ((0.0, 0.1, [1.0, 1.0], math.nan, 30.0), "range_min invalid"),
    ((0.0, 0.1, [1.0, 1.0], -1.0, 30.0), "range_min invalid"),
    ((0.0, 0.1, [1.0, 1.0], 0.1, 0.1), "range_max invalid"),
    ((0.0, 0.1, [1.0, 1.0], 0.1, math.inf), "range_max invalid"),
])
def test_scans_that_cannot_be_are_refused(args: tuple, reason: str) -> None:
    with pytest.raises(ValueError) as err:
        rz.scan_from_laser_scan(*args)
    assert str(err.value) == reason


def test_message_level_checks() -> None:
    base = rz.LaserScanMsg(0, "laser", 0.0, 0.1, 0.1, 0.0, 0.1, 0.1, 30.0, np.ones(2))
    assert rz.scan_from_message(base).ranges_m.shape == (1, 2)
    with pytest.raises(rz.WireError, match=r"^angle_max not finite$"):
        rz.scan_from_message(rz.LaserScanMsg(0, "", 0.0, math.nan, 0.1, 0.0, 0.1, 0.1, 30.0,
                                             np.ones(2)))
    with pytest.raises(rz.WireError, match=r"^intensities length differs from ranges$"):
        rz.scan_from_message(rz.LaserScanMsg(0, "", 0.0, 0.1, 0.1, 0.0, 0.1, 0.1, 30.0,
                                             np.ones(2), np.ones(3)))


# --- decoders on arbitrary bytes --------------------------------------------------------------

_BYTES = st.one_of(st.binary(max_size=200),
                   st.binary(max_size=200).map(lambda b: rz.CDR_LE_HEADER + b))


@settings(derandomize=True, max_examples=100)
@given(a0=st.floats(allow_nan=True, allow_infinity=True),
       inc=st.floats(allow_nan=True, allow_infinity=True),
       ranges=st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=50))
def test_any_laser_scan_fields_give_a_scan_or_a_value_error(a0: float, inc: float,
                                                           ranges: list[float]) -> None:
    try:
        scan = rz.scan_from_laser_scan(a0, inc, ranges, 0.1, 30.0)
    except ValueError:
        return
    az = scan.grid.azimuth_rad
    assert -math.pi <= az[0] < math.pi and np.all(np.diff(az) > 0)
    step = scan.grid.azimuth_step_rad
    assert az.size == 1 or az.size * step <= 2 * math.pi + 0.5 * step + 1e-9


# --- end to end: the adapter and the double ---------------------------------------------------


def _poll_until(adapter: Ros2Vehicle, cond: Callable[[], bool], timeout_s: float = 5.0,
                each: Callable[[], None] | None = None) -> bool:
    """Poll the adapter (as the node's loop would) until ``cond`` holds or the deadline."""
    def step() -> bool:
        if each is not None:
            each()
        adapter.poll(time.monotonic(), 0.02)
        return cond()

    return wait_for(step, timeout_s, poll_s=0.002)


@contextlib.contextmanager
def rig(cmd_vel_type: str = "Twist", via_router: bool = False, odom_topic: str = ""
        ) -> Iterator[tuple[Ros2Vehicle, Ros2Double]]:
    """The adapter listening as a peer with the double connected to it, or (``via_router``)
    the adapter a client of a zenoh router that the double (a peer) reaches too."""
    port = free_port()
    router = None
    if via_router:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"router"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", f'["{endpoint(port)}"]')
        router = zenoh.open(cfg)
        params = Ros2Params(connect=endpoint(port), cmd_vel_type=cmd_vel_type)
    else:
        params = Ros2Params(connect="", listen=endpoint(port), cmd_vel_type=cmd_vel_type)
    adapter = Ros2Vehicle(params, scan_timeout_s=0.5)
    double = Ros2Double(connect=endpoint(port), cmd_vel_type=cmd_vel_type, odom_topic=odom_topic)
    try:
        adapter.open()
        assert adapter.session is not None, adapter.stats()
        double.start()
        yield adapter, double
    finally:
        double.stop()
        adapter.close()
        if router is not None:
            router.close()


def _first_scan(adapter: Ros2Vehicle, double: Ros2Double, obstacle_m: float = 1.2) -> None:
    assert double.wait_scan_subscriber(5.0)
    double.publish_scan(fan(obstacle_m), FAN_MIN, FAN_INC)
    assert _poll_until(adapter, lambda: adapter.reading() is not None), adapter.stats()


def test_scan_in_guarded_twist_out_and_the_graph_sees_us() -> None:
    with rig() as (adapter, double):
        assert adapter.status().alive is False
        _first_scan(adapter, double)
        reading = adapter.reading()
        assert reading is not None and reading.seq == 0 and reading.age_s < 0.5
        scan = reading.scan
        k = int(np.argmin(np.abs(scan.grid.azimuth_rad)))
        assert scan.ranges_m[0, k] == pytest.approx(1.2) and scan.grid.azimuth_rad.size == 1081
        # the onboard guard on this scan: straight at 1.2 m with d_sf 0.8, v_max 0.5 -> 0.30
        step = guard(np.array([0.5, 0.0, 0.0]), build_boundary(scan, EBSM))
        assert step.status == MODULATED
        np.testing.assert_allclose(step.v_cmd, [0.3, 0.0, 0.0], atol=1e-6)  # float32 angles
        assert _poll_until(adapter, lambda: adapter.status().offboard)  # the double listens
        before_ns = time.time_ns()
        adapter.command(step.v_cmd, time.monotonic())
        assert double.wait_twists(1, 5.0)
        got = double.latest_twist
        assert got is not None
        assert got.linear_mps == tuple(step.v_cmd)  # float64 on the wire: exact
        assert got.linear_mps == pytest.approx((0.3, 0.0, 0.0), abs=1e-6)
        assert got.angular_radps == (0.0, 0.0, 0.0)
        assert got.sequence_number == 1 and before_ns <= got.source_timestamp_ns <= time.time_ns()
        assert got.key == f"0/cmd_vel/geometry_msgs::msg::dds_::Twist_/{HASHES[rz.TWIST]}"
        mp = next(t for t in adapter.tokens if "/MP/" in t)
        assert got.gid == rz.gid(mp)
        adapter.command(np.array([0.1, -0.2, 0.05]), time.monotonic())
        assert double.wait_twists(2, 5.0)
        got = double.latest_twist
        assert got is not None and got.sequence_number == 2 and double.lost == 0
        assert got.linear_mps == pytest.approx((0.1, -0.2, 0.05))  # FLU, as the guard gives it
        status = adapter.status()
        assert (status.kind, status.alive, status.mode) == ("ros2", True, "Twist")
        zid = str(adapter.session.info.zid())
        base = f"@ros2_lv/0/{zid}/0"
        want = {
            f"{base}/0/NN/%/%/haptic_vehicle",
            f"{base}/1/MS/%/%/haptic_vehicle/%scan/sensor_msgs::msg::dds_::LaserScan_/"
            f"{HASHES[rz.LASER_SCAN]}/2::,5:,:,:,,",
            f"{base}/2/MP/%/%/haptic_vehicle/%cmd_vel/geometry_msgs::msg::dds_::Twist_/"
            f"{HASHES[rz.TWIST]}/::,10:,:,:,,",
        }
        graph = set(double.graph())
        assert want <= graph
        assert {t for t in graph if double.zid in t} == set(double.tokens)
    assert double.latest_twist is not None


def test_garbage_and_floods_are_counted_not_fatal() -> None:
    with rig() as (adapter, double):
        _first_scan(adapter, double)
        marker = threading.Event()
        sub = adapter.session.declare_subscriber("test/marker", lambda _s: marker.set())
        # the marker follows the samples on the same link, reliable and at the same priority
        pub = double.session.declare_publisher("test/marker",
                                               reliability=zenoh.Reliability.RELIABLE,
                                               congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            assert wait_for(lambda: pub.matching_status.matching, 5.0)
            good_att = struct.pack("<qqB16s", 1, 0, 16, b"\xee" * 16)
            payload = rz.encode_laser_scan(rz.LaserScanMsg(
                0, "laser", 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 30.0, np.ones(1)))
            bad_angles = rz.encode_laser_scan(rz.LaserScanMsg(
                0, "laser", math.nan, 0.0, 0.1, 0.0, 0.0, 0.1, 30.0, np.ones(3)))
            double.publish_raw(b"\x00\x01\x00\x00garbage", good_att)
            double.publish_raw(payload, None)
            double.publish_raw(payload, b"\x01\x02")
            double.publish_raw(bad_angles, struct.pack("<qqB16s", 2, 0, 16, b"\xee" * 16))
            pub.put(b"")
            assert marker.wait(5.0)
            adapter.poll(time.monotonic(), 0.02)
            assert adapter.rejected == {
                "LaserScan CDR unreadable (SerdeError)": 1, "attachment missing": 1,
                "attachment length is not 33 bytes": 1, "angle_min not finite": 1}
            assert adapter.reading() is not None and adapter.reading().seq == 0
            # a flood: 50 scans before the next poll; the ring keeps the newest 8
            marker.clear()
            last = 0
            for i in range(50):
                last = double.publish_scan(fan(1.0 + 0.01 * i), FAN_MIN, FAN_INC)
            pub.put(b"")
            assert marker.wait(5.0)
            adapter.poll(time.monotonic(), 0.02)
            assert last == 51 and adapter.dropped == 50 - SCAN_RING
            assert adapter.stats()["ros2"]["ring full at poll"] >= 1
            reading = adapter.reading()
            assert reading is not None and reading.seq == 1
            k = int(np.argmin(np.abs(reading.scan.grid.azimuth_rad)))
            assert reading.scan.ranges_m[0, k] == pytest.approx(1.49, abs=1e-6)
            # a flood of garbage: bounded work per poll, every one counted, nothing dropped
            marker.clear()
            for i in range(40):
                double.publish_raw(bytes([i]) * 30, None)
            pub.put(b"")
            assert marker.wait(5.0)
            adapter.poll(time.monotonic(), 0.02)
            assert adapter.rejected["attachment missing"] == 1 + SCAN_RING
            assert adapter.stats()["ros2"]["ring full at poll"] >= 2
            adapter.poll(time.monotonic(), 0.02)  # the 32 older ones are gone, unseen
            assert adapter.rejected["attachment missing"] == 1 + SCAN_RING
            assert adapter.dropped == 50 - SCAN_RING and adapter.reading().seq == 1
        finally:
            pub.undeclare()
            sub.undeclare()


def test_twist_stamped_through_a_router_as_a_client() -> None:
    with rig("TwistStamped", via_router=True) as (adapter, double):
        assert adapter.params.mode == "client"
        _first_scan(adapter, double, 3.0)
        assert _poll_until(adapter, lambda: adapter.status().offboard)
        before_ns = time.time_ns()
        adapter.command(np.array([0.2, 0.1, 0.0]), time.monotonic())
        assert double.wait_twists(1, 5.0)
        got = double.latest_twist
        assert got is not None and got.frame_id == "base_link"
        assert got.linear_mps == pytest.approx((0.2, 0.1, 0.0))
        assert got.stamp_ns is not None and before_ns <= got.stamp_ns <= time.time_ns()
        assert got.key.startswith("0/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/RIHS01_5f0f")
        assert adapter.status().mode == "TwistStamped"


def test_the_node_flies_the_adapter_and_a_hovering_vehicle_backs_away() -> None:
    with rig() as (adapter, double):
        node = OnboardNode(LinkParams(), EBSM, OnboardParams(), adapter, adapter)
        _first_scan(adapter, double, 0.5)  # inside d_sf, no master: discharge (Lemma 2)
        assert _poll_until(adapter, lambda: adapter.status().offboard)

        def discharging() -> bool:
            double.publish_scan(fan(0.5), FAN_MIN, FAN_INC)
            return node.step(time.monotonic(), 0.02).status == DISCHARGE

        assert wait_for(discharging, 5.0, poll_s=0.002)
        v_cmd = node.last_step.v_cmd
        assert v_cmd[0] < -0.1
        # the step's command went out at once: the double takes exactly it
        assert wait_for(lambda: (t := double.latest_twist) is not None
                        and t.linear_mps == tuple(v_cmd), 5.0)
        assert double.twist_count >= 1 and double.rejected == {}


def test_odometry_in_is_the_autopilots_velocity_and_pose() -> None:
    """The robot's Odometry (REP 105: twist in the body frame, pose in odom) is the status'
    velocity (what the response identification reads), position and heading; a new sample
    is a new velocity_seq; garbage is counted."""
    with rig(odom_topic="/odom") as (adapter, double):
        assert adapter.status().velocity_body is None
        want = rz.topic_key(0, "/odom", rz.ODOMETRY)
        assert double.odom_key == want and adapter.odom_key.startswith(want.rsplit("/", 1)[0])

        def heard() -> bool:
            double.publish_odometry((1.0, 2.0, 0.5), 0.3, (0.4, -0.1, 0.0))
            return adapter.status().velocity_body is not None

        assert _poll_until(adapter, heard)
        status = adapter.status()
        assert status.velocity_body == pytest.approx((0.4, -0.1, 0.0))
        assert status.position_world == pytest.approx((1.0, 2.0, 0.5))
        assert status.yaw_world_rad == pytest.approx(0.3)
        seq = status.velocity_seq
        double.publish_odometry((1.1, 2.0, 0.5), 0.3, (0.2, 0.0, 0.0))
        # (the first sample may have been published more than once while the poll waited:
        # its copies still in flight count as readings too, so wait for the new value)
        assert _poll_until(adapter, lambda: adapter.status().velocity_body == pytest.approx(
            (0.2, 0.0, 0.0)))
        assert adapter.status().velocity_seq > seq
        assert any("/3/MS/" in t and "nav_msgs::msg::dds_::Odometry_" in t
                   for t in adapter.tokens)


def test_the_adapter_retries_when_no_router_is_there() -> None:
    adapter = Ros2Vehicle(Ros2Params(connect=endpoint(free_port())))
    try:
        adapter.open()
        assert adapter.session is None and adapter.stats()["ros2"]["open failures"] == 1
        assert adapter.status().alive is False and adapter.reading() is None
        adapter.command(np.zeros(3), 0.0)  # nothing to publish on: no error
        adapter.poll(adapter.clock() + 2.0, 0.02)
        assert adapter.stats()["ros2"]["open failures"] == 2
        assert "cannot open the zenoh session" in adapter.stats()["note"]
    finally:
        adapter.close()
        adapter.close()


def test_params() -> None:
    p = Ros2Params()
    assert (p.connect, p.listen, p.domain_id, p.namespace, p.node_name) == (
        "tcp/127.0.0.1:7447", "", 0, "", "haptic_vehicle")
    assert (p.scan_topic, p.cmd_vel_topic, p.cmd_vel_type, p.frame_id, p.mode) == (
        "/scan", "/cmd_vel", "Twist", "base_link", "client")
    assert Ros2Params(listen="tcp/127.0.0.1:0").mode == "peer"
    from ebsm.params import ParamError, from_table

    assert from_table(Ros2Params, {"domain_id": 232, "namespace": "/uav1"}).domain_id == 232
    for bad in ({"domain_id": 233}, {"cmd_vel_type": "Pose"}, {"namespace": "uav1"},
                {"scan_topic": "/a//b"}, {"node_name": "9lives"}, {"connect": "nope"},
                {"connect": "", "listen": ""}):
        with pytest.raises(ParamError):
            from_table(Ros2Params, bad)
