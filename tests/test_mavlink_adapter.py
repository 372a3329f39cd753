"""The onboard node's MAVLink adapter (``onboard.mavlink.MavlinkVehicle``) against a raw
pymavlink peer playing the autopilot, on 127.0.0.1 (SPEC §9 "MAVLink").

The adapter listens on ``udpin:127.0.0.1:0`` (a free port the kernel picks; one test has it
send with ``udpout`` to a listening peer instead) and the peer is a connection made with
``firmware_iface.mavlink_link.connect``, so every message the adapter sends is decoded by
pymavlink's own parser. The adapter runs on a fake clock: the test calls ``poll`` itself and
decides how much time passes, so rates, timeouts and the 1 s of streaming before a mode request
are exact; waits for datagrams are ``select`` calls with deadlines. Every socket is closed.
"""

from __future__ import annotations

import dataclasses
import math
import select
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ebsm.geometry import ScanGrid, eta
from ebsm.scan import Scan
from firmware_iface import mavlink_link as ml
from onboard.adapters import ARMED_UNKNOWN
from onboard.mavlink import MavlinkVehicle
from onboard.params import MavlinkParams

mavutil = ml.mavutil()
MAV = mavutil.mavlink
RNG_SEED = 20260722
PX4, APM = ml.MAV_AUTOPILOT_PX4, ml.MAV_AUTOPILOT_ARDUPILOTMEGA
SPT = "SET_POSITION_TARGET_LOCAL_NED"
OD = "OBSTACLE_DISTANCE"
FREE, UNKNOWN = 1001, 65535
ON_GROUND, IN_AIR, TAKEOFF, LANDING = 1, 2, 3, 4
"""MAV_LANDED_STATE values."""
"""max_distance + 1 (max_distance 1000 cm) and UINT16_MAX."""

FLAVOURS = {
    "px4": {"autopilot": PX4, "start": ml.px4_custom_mode(ml.PX4_POSCTL),
            "offboard": ml.px4_custom_mode(ml.PX4_OFFBOARD), "param2": 6},
    "ardupilot": {"autopilot": APM, "start": ml.ARDUCOPTER_LOITER,
                  "offboard": ml.ARDUCOPTER_GUIDED, "param2": 4},
}
"""Per flavour: MAV_AUTOPILOT, the custom_mode it starts in (POSCTL / LOITER), the one that
flies our set points (OFFBOARD / GUIDED), and DO_SET_MODE's param2 asking for it."""

UNIT = {0: ((1.0, 0.0), (0.0, -1.0)), 90: ((0.0, 1.0), (1.0, 0.0)),
        180: ((-1.0, 0.0), (0.0, 1.0)), 270: ((0.0, -1.0), (-1.0, 0.0))}
"""NED yaw in degrees -> the (north, east) unit vectors of the body's forward and left axes:
facing north (0) left is west, facing east (90) left is north, and so on."""


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class Rig:
    """A ``MavlinkVehicle`` on a fake clock and a pymavlink peer acting as its autopilot."""

    def __init__(self, params: MavlinkParams, *, ranges_in: bool = True,
                 scan_timeout_s: float = 1.0, peer_key: bytes | None = None,
                 peer_system: int = 1, peer_component: int = 1,
                 adapter_listens: bool = True) -> None:
        self.clock = FakeClock()
        self.peer: Any = None
        self.vehicle: MavlinkVehicle | None = None
        try:
            self._open(params, ranges_in, scan_timeout_s, peer_key, peer_system,
                       peer_component, adapter_listens)
        except BaseException:
            self.close()
            raise
        self.t0 = self.clock.t
        self.inbox: list[tuple[float, Any]] = []
        self._own = (peer_system, peer_component)
        self.cmd = np.zeros(3)
        self._last: tuple[str, int | None, bool, int | None] = ("px4", None, True, IN_AIR)

    def _open(self, params: MavlinkParams, ranges_in: bool, scan_timeout_s: float,
              peer_key: bytes | None, peer_system: int, peer_component: int,
              adapter_listens: bool) -> None:
        if adapter_listens:
            params = dataclasses.replace(params, url="udpin:127.0.0.1:0")
        else:
            self.peer = ml.connect("udpin:127.0.0.1:0", peer_system, peer_component,
                                   key=peer_key)
            port = self.peer.port.getsockname()[1]
            params = dataclasses.replace(params, url=f"udpout:127.0.0.1:{port}")
        self.vehicle = MavlinkVehicle(params, scan_timeout_s, ranges_in=ranges_in,
                                      clock=self.clock)
        self.vehicle.open()
        assert self.vehicle.conn is not None, self.vehicle.stats()
        if adapter_listens:
            port = self.vehicle.conn.port.getsockname()[1]
            self.peer = ml.connect(f"udpout:127.0.0.1:{port}", peer_system, peer_component,
                                   key=peer_key)

    @property
    def v(self) -> MavlinkVehicle:
        assert self.vehicle is not None
        return self.vehicle

    def close(self) -> None:
        if self.vehicle is not None:
            self.vehicle.close()
        if self.peer is not None:
            self.peer.close()

    # --- driving the adapter ------------------------------------------------------------

    def poll(self, dt: float = 0.0) -> None:
        """One step of the node: poll, then the guarded velocity ``cmd`` (as
        ``onboard.node`` does), then collect what the peer got."""
        self.clock.t += dt
        self.v.poll(self.clock.t, dt)
        self.v.command(self.cmd, self.clock.t)
        self.collect()

    def collect(self) -> None:
        while (m := self.peer.recv_match(blocking=False)) is not None:
            self.inbox.append((self.clock.t, m))

    def until(self, pred: Callable[[], bool], what: str, dt: float = 0.0,
              each: Callable[[], None] | None = None, timeout_s: float = 5.0) -> None:
        """Poll (advancing the fake clock by ``dt`` each time, after ``each``) until ``pred``;
        between polls wait for a datagram on either socket (at most 20 ms)."""
        deadline = time.monotonic() + timeout_s
        while True:
            if each is not None:
                each()
            self.poll(dt)
            if pred():
                return
            if time.monotonic() > deadline:
                pytest.fail(f"timed out waiting for {what}: {self.v.stats()}")
            select.select([self.v.conn.port, self.peer.port], [], [], 0.02)

    def count(self, key: str) -> int:
        return self.v.stats()["mavlink"].get(key, 0)

    def rejected(self, key: str) -> int:
        return self.v.stats()["mavlink_rejected"].get(key, 0)

    def received(self, kind: str) -> list[Any]:
        return [m for _, m in self.inbox if m.get_type() == kind]

    def setpoints(self) -> list[Any]:
        return self.received(SPT)

    def mode_requests(self) -> list[tuple[float, Any]]:
        """The DO_SET_MODE commands received, with when (the stream requests left out)."""
        return [(t, m) for t, m in self.inbox if m.get_type() == "COMMAND_LONG"
                and m.command == ml.MAV_CMD_DO_SET_MODE]

    # --- the autopilot's side -----------------------------------------------------------

    @contextmanager
    def source(self, system: int, component: int) -> Iterator[None]:
        """Send as another system / component for a while."""
        mav = self.peer.mav
        old = mav.srcSystem, mav.srcComponent
        mav.srcSystem, mav.srcComponent = system, component
        try:
            yield
        finally:
            mav.srcSystem, mav.srcComponent = old

    def heartbeat(self, flavour: str = "px4", custom_mode: int | None = None,
                  armed: bool = True, mav_type: int = ml.MAV_TYPE_QUADROTOR,
                  autopilot: int | None = None, landed: int | None = IN_AIR) -> None:
        """A HEARTBEAT, followed (unless ``landed`` is None) by EXTENDED_SYS_STATE with that
        landed state, as an autopilot streams it once asked."""
        f = FLAVOURS[flavour]
        mode = f["start"] if custom_mode is None else custom_mode
        if (self.peer.mav.srcSystem, self.peer.mav.srcComponent) == self._own:
            self._last = (flavour, mode, armed, landed)
        base = ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 16 | (128 if armed else 0)
        self.peer.mav.heartbeat_send(mav_type, f["autopilot"] if autopilot is None else autopilot,
                                     base, mode, 4 if armed else 3)
        if landed is not None:
            self.peer.mav.extended_sys_state_send(0, landed)

    def sync(self, what: str = "the messages before it") -> None:
        """Repeat the last HEARTBEAT and poll until the adapter has handled it: everything
        sent before it (one socket, in order) has been handled too."""
        n = self.count("heartbeats")
        flavour, mode, armed, landed = self._last
        self.heartbeat(flavour, mode, armed, landed=landed)
        self.until(lambda: self.count("heartbeats") > n, what)

    def hello(self, flavour: str = "px4", custom_mode: int | None = None,
              armed: bool = True) -> None:
        """The autopilot's first HEARTBEAT, handled: the adapter knows its autopilot."""
        self.heartbeat(flavour, custom_mode, armed)
        self.until(lambda: self.v.status().alive, "the autopilot's heartbeat")

    def attitude(self, yaw: float) -> None:
        self.peer.mav.attitude_send(int((self.clock.t - self.t0) * 1000), 0.01, -0.02, yaw,
                                    0.0, 0.0, 0.0)

    def obstacle_distance(self, distances: list[int], *, increment: int = 0,
                          increment_f: float = 5.0, angle_offset: float = 0.0,
                          frame: int = 12, min_distance: int = 20,
                          max_distance: int = 1000) -> None:
        self.peer.mav.obstacle_distance_send(0, 0, distances, increment, min_distance,
                                             max_distance, increment_f, angle_offset, frame)

    def distance_sensor(self, orientation: int, current_cm: int, min_cm: int = 10,
                        max_cm: int = 1000) -> None:
        self.peer.mav.distance_sensor_send(0, min_cm, max_cm, current_cm, 0, orientation,
                                           orientation, 255)

    def reading_after(self, send: Callable[[], None]) -> Any:
        """``send``, then poll until the adapter has handled it; its new reading."""
        before = self.v.reading()
        seq = -1 if before is None else before.seq
        send()
        self.sync("the range messages")
        r = self.v.reading()
        assert r is not None and r.seq > seq, self.v.stats()
        return r


@pytest.fixture
def rigs() -> Iterator[Callable[..., Rig]]:
    made: list[Rig] = []

    def make(params: MavlinkParams | None = None, **kwargs: Any) -> Rig:
        rig = Rig(params or MavlinkParams(), **kwargs)
        made.append(rig)
        return rig

    yield make
    for rig in made:
        rig.close()


def velocity(sp: Any) -> tuple[float, float, float]:
    return (sp.vx, sp.vy, sp.vz)


def nonzero(sp: Any) -> bool:
    return any(abs(x) > 1e-9 for x in velocity(sp))


def check_setpoint(sp: Any, target: tuple[int, int] = (1, 1)) -> None:
    assert sp.get_msgbuf()[0] == 0xFD  # MAVLink 2
    assert (sp.get_srcSystem(), sp.get_srcComponent()) == (1, ml.MAV_COMP_ID_ONBOARD_COMPUTER)
    assert sp.coordinate_frame == ml.MAV_FRAME_LOCAL_NED == 1
    assert sp.type_mask == 0x0DC7
    assert (sp.target_system, sp.target_component) == target
    assert (sp.x, sp.y, sp.z, sp.afx, sp.afy, sp.afz, sp.yaw, sp.yaw_rate) == (0.0,) * 8


def assert_all_decoded(rig: Rig) -> None:
    """Everything the peer's parser got from the adapter is a known, well-formed message."""
    kinds = {m.get_type() for _, m in rig.inbox}
    assert "BAD_DATA" not in kinds
    assert kinds <= {"HEARTBEAT", SPT, OD, "COMMAND_LONG", "REQUEST_DATA_STREAM"}, kinds
    for _, m in rig.inbox:
        assert m.get_msgbuf()[0] == 0xFD
        assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)


def range_at(scan: Scan, az_deg: float, el_deg: float = 0.0) -> float:
    """The range of the beam centred on bearing (``az_deg``, ``el_deg``) of a scan."""
    az, el = math.radians(az_deg), math.radians(el_deg)
    idx = int(scan.grid.beam_index(np.array([az]), np.array([el]))[0])
    assert idx >= 0, f"no beam at azimuth {az_deg}"
    np.testing.assert_allclose(scan.grid.bearings().reshape(-1, 3)[idx], eta(az, el),
                               atol=1e-5, err_msg=f"no beam centred on {az_deg}")
    return float(scan.ranges_m.reshape(-1)[idx])


def bins(values: dict[int, int], fill: int = FREE) -> list[int]:
    d = [fill] * 72
    for j, v in values.items():
        d[j] = v
    return d


# --- what the adapter sends ----------------------------------------------------------------

@pytest.mark.parametrize("adapter_listens", [True, False], ids=["udpin", "udpout"])
def test_heartbeat_as_onboard_controller_at_1_hz(rigs: Callable[..., Rig],
                                                 adapter_listens: bool) -> None:
    rig = rigs(adapter_listens=adapter_listens)
    if adapter_listens:  # udpin answers only peers it has heard
        rig.hello()
    else:  # udpout speaks first; nothing but heartbeats before an autopilot is heard
        rig.until(lambda: bool(rig.received("HEARTBEAT")), "the adapter's heartbeat")
        for _ in range(5):
            rig.poll(0.1)
        assert {m.get_type() for _, m in rig.inbox} == {"HEARTBEAT"}
        rig.hello()
    rig.inbox.clear()
    for _ in range(30):  # 3 s
        rig.poll(0.1)
    hbs = rig.received("HEARTBEAT")
    assert 2 <= len(hbs) <= 3
    stamps = [t for t, m in rig.inbox if m.get_type() == "HEARTBEAT"]
    assert all(1.0 - 1e-6 <= g <= 1.1 + 1e-6 for g in np.diff(stamps)), np.diff(stamps)
    for hb in hbs:
        assert hb.type == ml.MAV_TYPE_ONBOARD_CONTROLLER == 18
        assert hb.autopilot == ml.MAV_AUTOPILOT_INVALID == 8
        assert (hb.base_mode, hb.custom_mode) == (0, 0)
        assert hb.system_status == ml.MAV_STATE_ACTIVE
        assert hb.mavlink_version == 3
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 191)
    assert rig.setpoints()  # and the autopilot, now known, gets set points
    assert_all_decoded(rig)


@pytest.mark.parametrize("yaw_deg", [0, 90, 180, 270])
@pytest.mark.parametrize(("command", "v_body"), [("forward", (1.5, 0.0, 0.0)),
                                                 ("left", (0.0, 0.8, 0.0))])
def test_setpoint_is_the_body_velocity_rotated_by_the_attitude_yaw(
        rigs: Callable[..., Rig], yaw_deg: int, command: str, v_body: tuple) -> None:
    rig = rigs()
    rig.hello()
    rig.cmd = np.array(v_body)
    yaw = math.remainder(math.radians(yaw_deg), 2.0 * math.pi)  # ATTITUDE: -pi..pi
    rig.until(lambda: any(nonzero(sp) for sp in rig.setpoints()), "a rotated set point",
              dt=0.06, each=lambda: rig.attitude(yaw))
    for _ in range(3):
        rig.attitude(yaw)
        rig.poll(0.06)
    fwd, left = UNIT[yaw_deg]
    speed = v_body[0] + v_body[1]
    want = np.array([*(speed * np.array(fwd if command == "forward" else left)), 0.0])
    sps = rig.setpoints()
    moving = [sp for sp in sps if nonzero(sp)]
    assert len(moving) >= 4
    for sp in sps:
        check_setpoint(sp)
    for sp in moving:
        np.testing.assert_allclose(velocity(sp), want, atol=1e-5)
    assert [nonzero(sp) for sp in sps] == sorted(nonzero(sp) for sp in sps)  # 0s, then moving
    times = [sp.time_boot_ms for sp in sps]
    assert times == sorted(times)
    assert_all_decoded(rig)


def test_setpoint_targets_the_autopilot_it_heard(rigs: Callable[..., Rig]) -> None:
    rig = rigs(peer_system=42, peer_component=1)
    rig.hello()
    for _ in range(3):
        rig.poll(0.06)
    assert rig.setpoints()
    for sp in rig.setpoints():
        check_setpoint(sp, target=(42, 1))
    assert rig.v.stats()["target"] == [42, 1]


def test_zero_velocity_without_a_recent_attitude(rigs: Callable[..., Rig]) -> None:
    rig = rigs(MavlinkParams(attitude_timeout_s=0.5))
    rig.cmd = np.array([1.0, 0.5, 0.2])
    rig.hello()
    for _ in range(5):
        rig.poll(0.06)
    sps = rig.setpoints()
    assert len(sps) >= 5
    assert all(velocity(sp) == (0.0, 0.0, 0.0) for sp in sps)
    assert rig.count("zero sent: yaw unknown") == rig.count("setpoints sent")
    # a NaN yaw is refused, not used
    rig.attitude(math.nan)
    rig.sync()
    assert rig.rejected("attitude not finite") == 1
    rig.poll(0.06)
    assert not nonzero(rig.setpoints()[-1])
    # a fresh ATTITUDE (yaw 0): the velocity goes out, in NED (z down)
    rig.until(lambda: nonzero(rig.setpoints()[-1]), "a moving set point", dt=0.06,
              each=lambda: rig.attitude(0.0))
    np.testing.assert_allclose(velocity(rig.setpoints()[-1]), (1.0, -0.5, -0.2), atol=1e-6)
    # the ATTITUDE stream stops: once it is 0.5 s old the set points are zero again
    last_attitude = rig.clock.t
    rig.inbox.clear()
    for _ in range(15):
        rig.poll(0.06)
    for t, sp in [(t, m) for t, m in rig.inbox if m.get_type() == SPT]:
        if t - last_attitude >= 0.5 + 0.06 + 1e-9:  # (one poll of slack)
            assert velocity(sp) == (0.0, 0.0, 0.0), t - last_attitude
        elif t - last_attitude < 0.5 - 1e-9:
            assert nonzero(sp), t - last_attitude


def setpoint_times(rig: Rig) -> np.ndarray:
    """The adapter's own clock (s, from time_boot_ms) at each set point the peer got."""
    return np.array([sp.time_boot_ms for sp in rig.setpoints()]) / 1000.0


@pytest.mark.parametrize(("poll_hz", "rate_hz"), [(100.0, 20.0), (50.0, 20.0), (33.0, 20.0),
                                                  (100.0, 30.0)])
def test_setpoint_rate(rigs: Callable[..., Rig], poll_hz: float, rate_hz: float) -> None:
    """``setpoint_rate_hz`` on a fixed grid, whatever the (faster) step rate: over 3 s the
    count is the rate's, no two set points closer than half a period, and no gap longer than
    a period and one step."""
    rig = rigs(MavlinkParams(setpoint_rate_hz=rate_hz))
    rig.hello()
    for _ in range(round(3.0 * poll_hz)):
        rig.poll(1.0 / poll_hz)
    t = setpoint_times(rig)
    period, step = 1.0 / rate_hz, 1.0 / poll_hz
    assert abs(len(t) - 3.0 * rate_hz) <= 2, len(t)
    gaps = np.diff(t)
    assert gaps.min() >= 0.5 * period - 0.002, gaps.min()
    assert gaps.max() <= period + step + 0.002, gaps.max()
    assert abs(np.median(gaps) - period) <= step, np.median(gaps)


def test_a_slow_step_sends_every_step(rigs: Callable[..., Rig]) -> None:
    rig = rigs(MavlinkParams(setpoint_rate_hz=20.0))
    rig.hello()
    rig.inbox.clear()
    for _ in range(20):  # steps 60 ms apart, slower than the 50 ms period
        rig.poll(0.06)
    assert len(rig.setpoints()) == 20


def ring72(values: dict[float, float], default: float = math.inf) -> Scan:
    grid = ScanGrid.from_fov(360.0, 72)
    r = np.full(72, default)
    for az_deg, value in values.items():
        r[round((az_deg + 180.0) / 5.0) % 72] = value
    return Scan(grid, r, 0.2, 10.0)


def test_obstacle_distance_out(rigs: Callable[..., Rig]) -> None:
    rig = rigs(MavlinkParams(obstacle_rate_hz=10.0), ranges_in=False)
    rig.hello()
    for _ in range(10):
        rig.poll(0.02)
    assert not rig.received(OD)  # nothing to say before the node has a scan
    scan = ring72({0.0: 2.5, 90.0: 1.234, 180.0: -math.inf, -90.0: math.nan, 45.0: 0.15,
                   -45.0: 12.0})
    rig.v.ranges_out(scan, rig.clock.t)
    rig.inbox.clear()
    for _ in range(50):  # 1 s
        rig.poll(0.02)
    msgs = rig.received(OD)
    assert 9 <= len(msgs) <= 11
    want = [FREE] * 72
    want[0] = 250  # ahead
    want[54] = 123  # left: 270 clockwise
    want[36] = 0  # behind, closer than the sensor can measure: the only 0
    want[18] = UNKNOWN  # right, unknown
    want[63] = UNKNOWN  # below range_min: unknown
    want[9] = FREE  # beyond range_max
    for m in msgs:
        assert m.frame == 12  # MAV_FRAME_BODY_FRD
        assert len(m.distances) == 72
        assert m.increment_f == 5.0 and m.increment == 5 and m.angle_offset == 0.0
        assert (m.min_distance, m.max_distance) == (20, 1000)
        assert list(m.distances) == want
    stamps = [m.time_usec for m in msgs]
    assert stamps == sorted(stamps) and stamps[-1] - stamps[0] >= 800_000
    assert rig.count("obstacle_distance sent") >= len(msgs)
    assert_all_decoded(rig)


def test_no_obstacle_distance_out_when_the_ranges_come_from_the_autopilot(
        rigs: Callable[..., Rig]) -> None:
    rig = rigs(ranges_in=True)
    rig.hello()
    rig.v.ranges_out(ring72({0.0: 1.0}), rig.clock.t)
    for _ in range(30):
        rig.poll(0.02)
    assert rig.setpoints() and not rig.received(OD)


def test_close_sends_a_last_zero_setpoint_and_closes_once(rigs: Callable[..., Rig]) -> None:
    rig = rigs()
    rig.hello()
    rig.cmd = np.array([1.0, 0.0, 0.0])
    rig.until(lambda: nonzero(rig.setpoints()[-1]), "a moving set point", dt=0.06,
              each=lambda: rig.attitude(0.3))
    n = len(rig.setpoints())
    rig.v.close()
    deadline = time.monotonic() + 5.0
    while len(rig.setpoints()) == n and time.monotonic() < deadline:
        select.select([rig.peer.port], [], [], 0.05)
        rig.collect()
    assert len(rig.setpoints()) == n + 1
    assert velocity(rig.setpoints()[-1]) == (0.0, 0.0, 0.0)
    assert rig.v.conn is None
    rig.v.close()  # twice: fine


# --- ranges in -----------------------------------------------------------------------------

def test_obstacle_distance_body_frd_in(rigs: Callable[..., Rig]) -> None:
    rig = rigs()
    rig.hello()
    assert rig.v.reading() is None
    d = bins({0: 300, 18: 150, 54: 200, 36: UNKNOWN})
    r = rig.reading_after(lambda: rig.obstacle_distance(d))
    assert r.age_s == 0.0
    s = r.scan
    assert range_at(s, 0.0) == pytest.approx(3.0)  # ahead
    assert range_at(s, -90.0) == pytest.approx(1.5)  # right: clockwise 90
    assert range_at(s, 90.0) == pytest.approx(2.0)  # left: clockwise 270
    assert math.isnan(range_at(s, 180.0))  # unknown behind
    assert range_at(s, 45.0) == math.inf  # max + 1: free
    assert np.count_nonzero(np.isfinite(s.ranges_m)) == 3
    assert (s.range_min_m, s.range_max_m) == (0.2, 10.0)
    rig.poll(0.25)
    assert rig.v.reading().age_s == pytest.approx(0.25)
    r2 = rig.reading_after(lambda: rig.obstacle_distance(bins({})))
    assert r2.seq == r.seq + 1 and np.all(np.isposinf(r2.scan.ranges_m))


def test_increment_f_wins_over_increment_and_negative_is_counterclockwise(
        rigs: Callable[..., Rig]) -> None:
    rig = rigs()
    rig.hello()
    d = bins({9: 300, 18: 200, 40: 400})
    s = rig.reading_after(lambda: rig.obstacle_distance(d, increment=10, increment_f=0.0)).scan
    assert s.grid.size == 36  # 10-degree bins: 36 of them, bin 40 is not read
    assert range_at(s, -90.0) == pytest.approx(3.0) and range_at(s, 180.0) == pytest.approx(2.0)
    assert np.count_nonzero(np.isfinite(s.ranges_m)) == 2
    s = rig.reading_after(lambda: rig.obstacle_distance(d, increment=10, increment_f=5.0)).scan
    assert s.grid.size == 72
    assert range_at(s, -45.0) == pytest.approx(3.0) and range_at(s, -90.0) == pytest.approx(2.0)
    assert range_at(s, 160.0) == pytest.approx(4.0)  # clockwise 200
    s = rig.reading_after(lambda: rig.obstacle_distance(d, increment=10, increment_f=-5.0)).scan
    assert range_at(s, 45.0) == pytest.approx(3.0) and range_at(s, 90.0) == pytest.approx(2.0)
    assert range_at(s, -160.0) == pytest.approx(4.0)  # counterclockwise 200
    # an angle offset: bin 0 at 45 degrees left
    s = rig.reading_after(lambda: rig.obstacle_distance(bins({0: 110, 9: 120}),
                                                        angle_offset=-45.0)).scan
    assert range_at(s, 45.0) == pytest.approx(1.1) and range_at(s, 0.0) == pytest.approx(1.2)


@pytest.mark.parametrize("frame", [0, 1], ids=["GLOBAL", "LOCAL_NED"])
@pytest.mark.parametrize("yaw_deg", [0, 90, 180, 270])
def test_north_aligned_obstacle_distance_is_rotated_by_the_yaw(
        rigs: Callable[..., Rig], frame: int, yaw_deg: int) -> None:
    rig = rigs()
    rig.hello()
    yaw = math.remainder(math.radians(yaw_deg), 2.0 * math.pi)
    # an obstacle due north (bin 0) and one due east (bin 18)
    d = bins({0: 250, 18: 400})

    def send() -> None:
        rig.attitude(yaw)
        rig.obstacle_distance(d, frame=frame)

    s = rig.reading_after(send).scan
    north_az = {0: 0.0, 90: 90.0, 180: 180.0, 270: -90.0}[yaw_deg]  # our azimuth of north
    assert range_at(s, north_az) == pytest.approx(2.5)
    assert range_at(s, north_az - 90.0) == pytest.approx(4.0)  # east: 90 clockwise of north
    assert np.count_nonzero(np.isfinite(s.ranges_m)) == 2


def test_obstacle_distance_values_in(rigs: Callable[..., Rig]) -> None:
    rig = rigs()
    rig.hello()
    d = bins({0: UNKNOWN, 1: 1001, 2: 60000, 3: 19, 4: 20, 5: 1000, 6: 0, 7: 0, 8: 0})
    s = rig.reading_after(lambda: rig.obstacle_distance(d, min_distance=20,
                                                        max_distance=1000)).scan
    assert math.isnan(range_at(s, 0.0))  # UINT16_MAX: unknown
    assert range_at(s, -5.0) == math.inf  # max + 1: free
    assert range_at(s, -10.0) == math.inf  # above max: free
    assert math.isnan(range_at(s, -15.0))  # below min_distance: unknown
    assert range_at(s, -20.0) == pytest.approx(0.2)
    assert range_at(s, -25.0) == pytest.approx(10.0)
    for j in (6, 7, 8):  # 0 cm: unknown, and counted
        assert math.isnan(range_at(s, -5.0 * j))
    assert rig.rejected("obstacle_distance: 0 cm readings") == 3


def test_distance_sensor_orientations(rigs: Callable[..., Rig]) -> None:
    rig = rigs(scan_timeout_s=1.0)
    rig.hello()

    def horizontal() -> None:
        for k in range(8):
            rig.distance_sensor(k, 100 + 10 * k)

    s = rig.reading_after(horizontal).scan
    assert s.grid.planar
    for k in range(8):  # orientation k: 45 k degrees clockwise from forward
        assert range_at(s, -45.0 * k) == pytest.approx(1.0 + 0.1 * k), k
    s = rig.reading_after(lambda: (rig.distance_sensor(24, 250),
                                   rig.distance_sensor(25, 30))).scan
    assert range_at(s, 0.0, 90.0) == pytest.approx(2.5)  # PITCH_90: up
    assert range_at(s, 0.0, -90.0) == pytest.approx(0.3)  # PITCH_270: down
    assert range_at(s, -90.0) == pytest.approx(1.2)  # the ring is still there
    # free, unknown and a 0 reading; then an old sector times out
    s = rig.reading_after(lambda: (rig.distance_sensor(0, 1001), rig.distance_sensor(1, 0),
                                   rig.distance_sensor(2, UNKNOWN))).scan
    assert range_at(s, 0.0) == math.inf
    assert math.isnan(range_at(s, -45.0)) and math.isnan(range_at(s, -90.0))
    assert rig.rejected("distance_sensor: 0 cm reading") == 1
    rig.poll(1.5)
    s = rig.reading_after(lambda: rig.distance_sensor(4, 222)).scan
    assert range_at(s, 180.0) == pytest.approx(2.22)
    assert math.isnan(range_at(s, 0.0)) and math.isnan(range_at(s, -135.0))
    # an orientation that is neither a sector, up nor down
    rig.distance_sensor(12, 100)
    rig.sync()
    assert rig.rejected("distance_sensor: orientation 12 unsupported") == 1


# --- status --------------------------------------------------------------------------------

@pytest.mark.parametrize(("flavour", "custom_mode", "mode", "offboard"), [
    ("px4", ml.px4_custom_mode(6), "OFFBOARD", True),
    ("px4", ml.px4_custom_mode(3), "POSCTL", False),
    ("px4", ml.px4_custom_mode(2), "ALTCTL", False),
    ("px4", ml.px4_custom_mode(1), "MANUAL", False),
    ("px4", ml.px4_custom_mode(4, 3), "AUTO.LOITER", False),
    ("px4", ml.px4_custom_mode(4, 4), "AUTO.MISSION", False),
    ("px4", ml.px4_custom_mode(4, 6), "AUTO.LAND", False),
    ("ardupilot", 4, "GUIDED", True),
    ("ardupilot", 5, "LOITER", False),
    ("ardupilot", 0, "STABILIZE", False),
    ("ardupilot", 6, "RTL", False),
    ("ardupilot", 16, "POSHOLD", False),
    ("ardupilot", 99, "MODE(99)", False),
])
@pytest.mark.parametrize("armed", [True, False])
def test_status_from_the_heartbeat(rigs: Callable[..., Rig], flavour: str, custom_mode: int,
                                   mode: str, offboard: bool, armed: bool) -> None:
    rig = rigs()
    st = rig.v.status()
    assert (st.kind, st.alive, st.armed, st.offboard) == ("none", False, ARMED_UNKNOWN, False)
    rig.hello(flavour, custom_mode, armed)
    st = rig.v.status()
    assert st.kind == flavour
    assert st.alive and st.mode == mode and st.offboard is offboard
    assert st.armed == (1 if armed else 0)


def test_status_follows_mode_changes_and_reports_position(rigs: Callable[..., Rig]) -> None:
    rig = rigs()
    rig.hello("px4", ml.px4_custom_mode(3))
    rig.heartbeat("px4", ml.px4_custom_mode(6), armed=True)
    rig.until(lambda: rig.v.status().mode == "OFFBOARD", "OFFBOARD")
    assert rig.v.status().offboard
    # 1 m north, 2 m east, 3 m up, moving north while facing east: moving left
    rig.peer.mav.local_position_ned_send(0, 1.0, 2.0, -3.0, 1.0, 0.0, 0.0)
    rig.attitude(math.pi / 2)
    rig.sync()
    st = rig.v.status()
    np.testing.assert_allclose(st.position_world, (2.0, 1.0, 3.0), atol=1e-6)
    np.testing.assert_allclose(st.velocity_body, (0.0, 1.0, 0.0), atol=1e-6)
    rig.peer.mav.command_ack_send(ml.MAV_CMD_DO_SET_MODE, ml.MAV_RESULT_TEMPORARILY_REJECTED)
    rig.sync()
    assert rig.v.status().note == "mode change temporarily rejected"
    rig.peer.mav.statustext_send(4, b"Offboard lost")
    rig.sync()
    assert rig.v.status().note == "autopilot: Offboard lost"


# --- taking control ------------------------------------------------------------------------

@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_take_control_asks_for_the_mode_after_one_second_of_setpoints(
        rigs: Callable[..., Rig], flavour: str) -> None:
    rig = rigs(MavlinkParams(take_control=True, setpoint_rate_hz=20.0))
    rig.hello(flavour)
    for i in range(60):  # 3.6 s, polls 60 ms apart (every poll sends a set point)
        if i % 8 == 0:
            rig.heartbeat(flavour)
        rig.poll(0.06)
    start = rig.t0 + rig.setpoints()[0].time_boot_ms / 1000.0  # streaming starts
    asks = [(t, m) for t, m in rig.mode_requests()]
    assert len(asks) == 2  # at 1 s of streaming, and again 2 s later (no answer)
    for _, cmd in asks:
        assert (cmd.target_system, cmd.target_component) == (1, 1)
        assert cmd.command == ml.MAV_CMD_DO_SET_MODE == 176
        assert cmd.confirmation == 0
        assert cmd.param1 == 1.0  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert cmd.param2 == FLAVOURS[flavour]["param2"]
        assert (cmd.param3, cmd.param4, cmd.param5, cmd.param6, cmd.param7) == (0.0,) * 5
    (t1, _), (t2, _) = asks
    assert 1.0 <= t1 - start <= 1.0 + 0.06 + 0.002, t1 - start  # at the first step after 1 s
    assert 2.0 - 1e-9 <= t2 - t1 <= 2.0 + 0.06 + 1e-9, t2 - t1
    before = [sp for sp in rig.setpoints() if rig.t0 + sp.time_boot_ms / 1000.0 < t1]
    assert len(before) >= 16  # 1 s of set points, 60 ms apart
    assert rig.count("mode requests") == 2
    assert rig.v.status().note.endswith("requested")
    assert_all_decoded(rig)
    # the autopilot switches: no more requests
    rig.heartbeat(flavour, FLAVOURS[flavour]["offboard"])
    rig.peer.mav.command_ack_send(ml.MAV_CMD_DO_SET_MODE, ml.MAV_RESULT_ACCEPTED)
    rig.until(lambda: rig.v.status().offboard, "offboard")
    assert rig.v.status().note == "mode change accepted"
    rig.inbox.clear()
    for i in range(60):
        if i % 8 == 0:
            rig.heartbeat(flavour, FLAVOURS[flavour]["offboard"])
        rig.poll(0.06)
    assert not rig.mode_requests()


def test_take_control_waits_for_the_full_second(rigs: Callable[..., Rig]) -> None:
    rig = rigs(MavlinkParams(take_control=True))
    rig.hello("px4")
    for _ in range(19):  # 0.95 s of streaming
        rig.poll(0.05)
    assert rig.setpoints() and not rig.mode_requests()
    rig.poll(0.06)
    assert len(rig.mode_requests()) == 1


def test_take_control_streams_a_second_again_to_a_returned_autopilot(
        rigs: Callable[..., Rig]) -> None:
    """An autopilot that was gone (a rebooted flight controller, a cut cable) received none of
    the set points streamed meanwhile; PX4 takes OFFBOARD "only after receiving the signal
    for more than a second" (facts §1.3). So after its return the node streams for 1 s again
    before it asks (SPEC §9: "it streams set points for 1 s first and asks")."""
    rig = rigs(MavlinkParams(take_control=True, heartbeat_timeout_s=3.0))
    rig.hello("px4")
    for i in range(25):  # 1.5 s: the first request, unanswered
        if i % 8 == 0:
            rig.heartbeat("px4")
        rig.poll(0.06)
    assert len(rig.mode_requests()) == 1
    for _ in range(10):  # 5 s of silence: lost
        rig.poll(0.5)
    assert not rig.v.status().alive
    rig.inbox.clear()
    rig.heartbeat("px4")
    rig.until(lambda: rig.v.status().alive, "the return")
    back = rig.clock.t
    for i in range(40):  # 2.4 s
        if i % 8 == 0:
            rig.heartbeat("px4")
        rig.poll(0.06)
    asks = [t - back for t, _ in rig.mode_requests()]
    assert asks, "no request after the return"
    assert min(asks) >= 1.0 - 1e-9, f"asked {min(asks):.2f} s after the autopilot returned"


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_no_mode_request_without_take_control(rigs: Callable[..., Rig], flavour: str) -> None:
    rig = rigs(MavlinkParams(take_control=False))
    rig.hello(flavour)
    for i in range(80):  # 4.8 s
        if i % 8 == 0:
            rig.heartbeat(flavour)
        rig.poll(0.06)
    kinds = {m.get_type() for _, m in rig.inbox}
    assert kinds <= {"HEARTBEAT", SPT, "COMMAND_LONG", "REQUEST_DATA_STREAM"}
    assert {"HEARTBEAT", SPT} <= kinds
    assert not rig.mode_requests()
    assert rig.count("mode requests") == 0
    assert rig.v.status().mode == ("POSCTL" if flavour == "px4" else "LOITER")


# --- bad input -----------------------------------------------------------------------------

def test_garbage_bytes_are_counted_and_survived(rigs: Callable[..., Rig]) -> None:
    rig = rigs()
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(5):
        junk = rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8)
        rig.peer.write(bytes(junk[(junk != 0xFD) & (junk != 0xFE)]))
    frame = bytearray(rig.peer.mav.heartbeat_encode(2, PX4, 1, 0, 4).pack(rig.peer.mav))
    frame[12] ^= 0x5A  # payload changed: the CRC no longer matches
    rig.peer.write(bytes(frame))
    rig.hello()
    assert rig.rejected("bad data") >= 6
    assert rig.count("heartbeats") == 1
    # random bytes with magic bytes in them too: never a crash, the link goes on
    for _ in range(20):
        rig.peer.write(bytes(rng.integers(0, 256, int(rng.integers(1, 400)), dtype=np.uint8)))
    n = rig.count("heartbeats")

    def beat() -> None:
        rig.heartbeat()

    rig.until(lambda: rig.count("heartbeats") > n, "a heartbeat after the garbage", each=beat)
    assert rig.v.status().alive


BAD_OBSTACLE_DISTANCE = [
    ("nan angle_offset", {"angle_offset": math.nan}, "angle_offset not finite"),
    ("no increment", {"increment": 0, "increment_f": 0.0}, "increment invalid"),
    ("nan increment_f", {"increment_f": math.nan}, "increment invalid"),
    ("unsupported frame 8", {"frame": 8}, "frame 8 unsupported"),
    ("unsupported frame 20", {"frame": 20}, "frame 20 unsupported"),
    ("north without attitude", {"frame": 1},
     "north-aligned ranges without the vehicle's attitude"),
    ("global without attitude", {"frame": 0},
     "north-aligned ranges without the vehicle's attitude"),
    ("min above max", {"min_distance": 500, "max_distance": 100}, "range limits absurd"),
    ("max UINT16_MAX", {"max_distance": UNKNOWN}, "range limits absurd"),
]


@pytest.mark.parametrize(("case", "fields", "reason"), BAD_OBSTACLE_DISTANCE,
                         ids=[c[0] for c in BAD_OBSTACLE_DISTANCE])
def test_bad_obstacle_distance_is_a_counted_rejection(
        rigs: Callable[..., Rig], case: str, fields: dict, reason: str) -> None:
    rig = rigs()
    rig.hello()
    rig.obstacle_distance(bins({0: 100}), **fields)
    rig.sync()
    assert rig.rejected(f"obstacle_distance: {reason}") == 1, rig.v.stats()
    assert rig.v.reading() is None
    # and the next good one is read
    s = rig.reading_after(lambda: rig.obstacle_distance(bins({0: 100}))).scan
    assert range_at(s, 0.0) == pytest.approx(1.0)


def test_north_aligned_with_a_stale_attitude_is_rejected(rigs: Callable[..., Rig]) -> None:
    rig = rigs(MavlinkParams(attitude_timeout_s=0.5))
    rig.hello()
    s = rig.reading_after(lambda: (rig.attitude(0.0), rig.obstacle_distance(bins({0: 100}),
                                                                            frame=1))).scan
    assert range_at(s, 0.0) == pytest.approx(1.0)
    rig.poll(0.6)
    rig.obstacle_distance(bins({0: 100}), frame=1)
    rig.sync()
    assert rig.rejected("obstacle_distance: north-aligned ranges without the vehicle's "
                        "attitude") == 1


def test_non_finite_telemetry_is_refused(rigs: Callable[..., Rig]) -> None:
    rig = rigs()
    rig.hello()
    rig.peer.mav.local_position_ned_send(0, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0)
    rig.attitude(math.inf)
    rig.sync()
    assert rig.rejected("local position not finite") == 1
    assert rig.rejected("attitude not finite") == 1
    assert rig.v.status().position_world is None


def test_a_flood_is_read_at_most_max_messages_per_step(rigs: Callable[..., Rig]) -> None:
    rig = rigs(MavlinkParams(max_messages_per_step=100))
    rig.hello()
    mav = rig.peer.mav
    frames = [mav.heartbeat_encode(2, PX4, 129, 6 << 16, 4).pack(mav) for _ in range(3000)]
    for i in range(0, 3000, 1000):  # three datagrams of 1000 heartbeats each
        rig.peer.write(b"".join(frames[i:i + 1000]))
    select.select([rig.v.conn.port], [], [], 2.0)
    read: list[int] = []
    deadline = time.monotonic() + 20.0
    while rig.count("heartbeats") < 3001 and time.monotonic() < deadline:
        n = rig.count("heartbeats")
        rig.poll(0.02)
        read.append(rig.count("heartbeats") - n)
    assert rig.count("heartbeats") == 3001
    assert max(read) == 100 and read[0] == 100
    assert sum(1 for n in read if n) >= 30
    assert rig.v.status().mode == "OFFBOARD"


def test_the_autopilot_vanishes_and_returns(rigs: Callable[..., Rig]) -> None:
    rig = rigs(MavlinkParams(heartbeat_timeout_s=3.0))
    rig.hello("px4", ml.px4_custom_mode(6))
    assert rig.v.status().offboard
    for _ in range(5):  # 2.5 s without a heartbeat: still there
        rig.poll(0.5)
    assert rig.v.status().alive
    for _ in range(2):  # 3.5 s: lost
        rig.poll(0.5)
    st = rig.v.status()
    assert not st.alive and not st.offboard
    assert rig.count("autopilot lost") == 1
    for _ in range(4):
        rig.poll(0.5)
    assert rig.count("autopilot lost") == 1  # counted once
    rig.heartbeat("px4", ml.px4_custom_mode(3))
    rig.until(lambda: rig.v.status().alive, "the autopilot's return")
    assert rig.count("autopilot returned") == 1
    assert rig.v.status().mode == "POSCTL" and rig.v.status().kind == "px4"


def test_a_second_autopilot_is_ignored_and_counted(rigs: Callable[..., Rig]) -> None:
    rig = rigs()
    rig.hello("px4", ml.px4_custom_mode(3))
    rig.cmd = np.array([1.0, 0.0, 0.0])
    with rig.source(2, 1):
        rig.heartbeat("ardupilot", ml.ARDUCOPTER_GUIDED, landed=None)
        rig.attitude(1.0)
        rig.obstacle_distance(bins({0: 100}))
    rig.sync()
    assert rig.rejected("heartbeat of a second autopilot") == 1
    assert rig.count("messages from other systems") == 2
    st = rig.v.status()
    assert (st.kind, st.mode, st.offboard) == ("px4", "POSCTL", False)
    assert rig.v.stats()["target"] == [1, 1]
    assert rig.v.reading() is None
    rig.poll(0.06)
    sp = rig.setpoints()[-1]
    check_setpoint(sp, (1, 1))
    assert velocity(sp) == (0.0, 0.0, 0.0)  # the other system's ATTITUDE is not our yaw


def test_a_ground_station_heartbeat_is_not_an_autopilot(rigs: Callable[..., Rig]) -> None:
    rig = rigs()
    with rig.source(255, 190):
        rig.peer.mav.heartbeat_send(6, ml.MAV_AUTOPILOT_INVALID, 0, 0, 4)  # a GCS
    with rig.source(1, 192):
        rig.peer.mav.heartbeat_send(18, PX4, 0, 0, 4)  # an onboard controller
    rig.hello("ardupilot")
    assert rig.v.stats()["target"] == [1, 1]
    assert rig.count("heartbeats") == 1


def test_target_system_picks_the_autopilot(rigs: Callable[..., Rig]) -> None:
    rig = rigs(MavlinkParams(target_system=2))
    rig.heartbeat("px4")  # system 1: not ours
    with rig.source(2, 1):
        rig.heartbeat("ardupilot", ml.ARDUCOPTER_GUIDED)
    rig.until(lambda: rig.v.status().alive, "system 2")
    assert rig.rejected("heartbeat of a second autopilot") == 1
    assert rig.v.status().kind == "ardupilot"
    rig.poll(0.06)
    check_setpoint(rig.setpoints()[-1], (2, 1))


def test_attitude_of_another_component_is_not_the_vehicles_yaw(
        rigs: Callable[..., Rig]) -> None:
    """The set point is rotated by *the autopilot's* yaw (SPEC §9): the autopilot is the
    (system, component) whose HEARTBEAT was taken, and set points go to that component. An
    ATTITUDE from another component of the same system (a gimbal, 154) must not rotate them."""
    rig = rigs()
    rig.hello()
    rig.cmd = np.array([1.0, 0.0, 0.0])

    def attitudes() -> None:
        rig.attitude(0.0)  # the autopilot faces north
        with rig.source(1, 154):
            rig.attitude(math.pi / 2)  # the gimbal looks east

    rig.until(lambda: any(nonzero(sp) for sp in rig.setpoints()), "a moving set point",
              dt=0.06, each=attitudes)
    np.testing.assert_allclose(velocity(rig.setpoints()[-1]), (1.0, 0.0, 0.0), atol=1e-6)


def test_a_link_that_cannot_open_is_retried() -> None:
    clock = FakeClock()
    v = MavlinkVehicle(MavlinkParams(url="udpin:127.0.0.1"), 1.0, clock=clock)
    v.open()
    assert v.conn is None and v.stats()["mavlink"]["open failures"] == 1
    assert "cannot open" in v.status().note
    v.poll(clock.t, 0.0)  # retries at once (the first retry is due)...
    v.poll(clock.t + 0.5, 0.5)  # ...then once a second
    assert v.stats()["mavlink"]["open failures"] == 2
    v.poll(clock.t + 1.1, 0.6)
    assert v.stats()["mavlink"]["open failures"] == 3
    assert not v.status().alive and v.reading() is None
    v.close()


# --- signing -------------------------------------------------------------------------------

@pytest.fixture
def key_file(tmp_path: Path) -> tuple[Path, bytes]:
    key = np.random.default_rng(RNG_SEED).bytes(32)
    path = tmp_path / "mavlink.key"
    path.write_bytes(key)
    return path, key


def test_signed_both_ways(rigs: Callable[..., Rig], key_file: tuple[Path, bytes]) -> None:
    path, key = key_file
    rig = rigs(MavlinkParams(signing_key=str(path)), peer_key=key)
    rig.hello("px4", ml.px4_custom_mode(6))
    rig.cmd = np.array([0.5, 0.0, 0.0])
    rig.until(lambda: any(nonzero(sp) for sp in rig.setpoints()), "a moving set point",
              dt=0.06, each=lambda: rig.attitude(0.0))
    for _ in range(20):
        rig.attitude(0.0)
        rig.poll(0.06)
    assert rig.received("HEARTBEAT") and rig.setpoints()
    for _, m in rig.inbox:
        assert m.get_type() != "BAD_DATA"
        assert m.get_signed(), m.get_type()  # verified with the key by the peer's parser
    assert rig.rejected("invalid signature") == 0
    assert rig.v.status().offboard
    np.testing.assert_allclose(velocity(rig.setpoints()[-1]), (0.5, 0.0, 0.0), atol=1e-6)


def test_signing_key_as_hex_digits(rigs: Callable[..., Rig], key_file: tuple[Path, bytes],
                                   tmp_path: Path) -> None:
    _, key = key_file
    hex_path = tmp_path / "mavlink.hex"
    hex_path.write_text(key.hex() + "\n")
    assert ml.signing_key(str(hex_path)) == key
    rig = rigs(MavlinkParams(signing_key=str(hex_path)), peer_key=key)
    rig.hello()
    short = tmp_path / "short.key"
    short.write_bytes(key[:31])
    with pytest.raises(ValueError, match="32 bytes"):
        ml.signing_key(str(short))


def test_unsigned_and_wrongly_signed_peers_are_refused_and_counted(
        rigs: Callable[..., Rig], key_file: tuple[Path, bytes]) -> None:
    path, key = key_file
    rig = rigs(MavlinkParams(signing_key=str(path)), peer_key=None)  # the peer signs nothing
    rig.heartbeat()
    rig.attitude(0.0)
    rig.until(lambda: rig.rejected("invalid signature") >= 2, "the refusals")
    assert not rig.v.status().alive and rig.v.stats()["target"] is None
    rig.peer.setup_signing(bytes(reversed(key)), sign_outgoing=True)  # a wrong key
    rig.heartbeat()
    rig.until(lambda: rig.rejected("invalid signature") >= 3, "the refusal")
    assert not rig.v.status().alive
    assert rig.count("heartbeats") == 0
    # with the right key it is heard
    rig.peer.setup_signing(key, sign_outgoing=True)
    rig.hello()
    assert rig.count("heartbeats") == 1


def test_a_replayed_signed_message_is_refused(rigs: Callable[..., Rig],
                                              key_file: tuple[Path, bytes]) -> None:
    path, key = key_file
    rig = rigs(MavlinkParams(signing_key=str(path)), peer_key=key)
    mav = rig.peer.mav
    frame = mav.heartbeat_encode(2, PX4, 129, ml.px4_custom_mode(3), 4).pack(mav)
    rig.peer.write(frame)
    rig.until(lambda: rig.v.status().alive, "the signed heartbeat")
    rig.peer.write(frame)  # the same bytes again
    rig.until(lambda: rig.rejected("invalid signature") == 1, "the replay's refusal")
    assert rig.count("heartbeats") == 1


# --- streams asked for, and when set points flow (SPEC §9 Streams; issue 19) ----------------

def stream_requests(rig: Rig) -> list[Any]:
    return [m for _, m in rig.inbox if m.get_type() == "COMMAND_LONG"
            and m.command == 511]


def test_an_autopilot_that_sends_nothing_is_asked_for_what_the_node_reads(
        rigs: Callable[..., Rig]) -> None:
    """ArduPilot on a companion port sends almost nothing until asked: after a second of
    listening the node asks for each message with SET_MESSAGE_INTERVAL, one at a time."""
    rig = rigs(MavlinkParams(setpoint_rate_hz=20.0))
    rig.hello("ardupilot")
    for _ in range(9):
        rig.poll(0.1)
    assert not stream_requests(rig)
    asked: list[int] = []
    for _ in range(20):
        rig.poll(0.1)
        for m in stream_requests(rig)[len(asked):]:
            asked.append(int(m.param1))
            assert (m.target_system, m.target_component) == (1, 1)
            assert m.param2 == pytest.approx(1e6 / (40.0 if m.param1 in (30, 32) else 5.0)
                                             if m.param1 in (30, 32, 245) else 1e6 / 50.0)
            rig.peer.mav.command_ack_send(511, 0)
        rig.sync()
    assert asked == [30, 32, 245, 132, 330]
    streams = rig.v.stats()["streams"]
    assert streams["acknowledged"] == dict.fromkeys(
        ["ATTITUDE", "LOCAL_POSITION_NED", "EXTENDED_SYS_STATE", "DISTANCE_SENSOR",
         "OBSTACLE_DISTANCE"], 1)


def test_a_refused_interval_falls_back_to_request_data_stream(rigs: Callable[..., Rig]) -> None:
    rig = rigs(MavlinkParams(setpoint_rate_hz=20.0), ranges_in=False)
    rig.hello("ardupilot")
    rig.until(lambda: bool(stream_requests(rig)), "the first request", dt=0.1)
    rig.peer.mav.command_ack_send(511, 3)  # MAV_RESULT_UNSUPPORTED
    rig.until(lambda: bool(rig.received("REQUEST_DATA_STREAM")), "the fallback", dt=0.05)
    rds = rig.received("REQUEST_DATA_STREAM")[0]
    assert (rds.req_stream_id, rds.req_message_rate, rds.start_stop) == (10, 40, 1)
    assert (rds.target_system, rds.target_component) == (1, 1)
    assert rig.v.stats()["streams"]["refused"] == {"ATTITUDE: unsupported": 1}


def test_missing_attitude_is_said_in_one_line_with_the_fix(rigs: Callable[..., Rig]) -> None:
    rig = rigs(MavlinkParams(setpoint_rate_hz=20.0), ranges_in=False)
    rig.hello("ardupilot")
    for i in range(60):  # 6 s of heartbeats and positions, never an ATTITUDE
        if i % 5 == 0:
            rig.heartbeat("ardupilot")
            rig.peer.mav.local_position_ned_send(0, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)
        rig.poll(0.1)
    st = rig.v.status()
    assert st.missing == ("ATTITUDE",)
    assert st.problems == (
        f"autopilot sends no ATTITUDE on {rig.v.params.url}: allow message-interval requests "
        "or set its stream rate (SRn_EXTRA1 / MAVn_EXTRA1, n its port)",)
    rig.attitude(0.0)
    rig.sync()
    assert rig.v.status().missing == ()


@pytest.mark.parametrize(("landed", "held"), [
    (ON_GROUND, "on the ground"), (TAKEOFF, "taking off"), (LANDING, "landing")])
def test_no_setpoints_while_the_autopilot_flies_itself(rigs: Callable[..., Rig], landed: int,
                                                       held: str) -> None:
    """ArduCopter in GUIDED takes any velocity set point, zeros included, as its new target
    (a takeoff in progress ends): on the ground, taking off and landing the node sends none,
    not even the last zero at close; in the air they flow."""
    rig = rigs(MavlinkParams(setpoint_rate_hz=20.0))
    rig.heartbeat("ardupilot", ml.ARDUCOPTER_GUIDED, landed=landed)
    rig.until(lambda: rig.v.status().alive, "the autopilot's heartbeat")
    rig.attitude(0.0)
    for _ in range(40):
        rig.poll(0.05)
    assert not rig.setpoints()
    assert rig.v.status().held == held
    assert rig.count(f"setpoints held: {held}") >= 30
    rig.heartbeat("ardupilot", ml.ARDUCOPTER_GUIDED, landed=IN_AIR)
    rig.attitude(0.0)
    rig.until(lambda: bool(rig.setpoints()), "set points in the air", dt=0.05)
    assert rig.v.status().held == ""
    rig.heartbeat("ardupilot", ml.ARDUCOPTER_LAND, landed=LANDING)
    rig.sync()
    rig.inbox.clear()
    rig.v.close()
    rig.collect()
    assert not rig.setpoints()


def test_without_a_landed_state_setpoints_flow_when_armed_after_a_wait(
        rigs: Callable[..., Rig]) -> None:
    rig = rigs(MavlinkParams(setpoint_rate_hz=20.0))
    rig.heartbeat("px4", landed=None)
    rig.until(lambda: rig.v.status().alive, "the autopilot's heartbeat")
    for i in range(70):  # 3.5 s: still waiting for a landed state
        if i % 10 == 0:
            rig.heartbeat("px4", landed=None)
            rig.attitude(0.0)
        rig.poll(0.05)
    assert not rig.setpoints()
    assert rig.v.status().held == "waiting for its landed state"
    for i in range(20):
        if i % 10 == 0:
            rig.heartbeat("px4", landed=None)
            rig.attitude(0.0)
        rig.poll(0.05)
    assert rig.setpoints() and rig.v.status().held == ""
    rig.heartbeat("px4", armed=False, landed=None)
    rig.sync()
    rig.inbox.clear()
    for _ in range(5):
        rig.poll(0.05)
    assert not rig.setpoints() and rig.v.status().held == "disarmed"


def test_a_downward_range_finder_adds_its_row_and_never_replaces_the_ring(
        rigs: Callable[..., Rig]) -> None:
    """Every PX4 sends its downward range finder as DISTANCE_SENSOR (PITCH_270, the height)
    beside the obstacle sensor's OBSTACLE_DISTANCE: the down row joins the horizontal ranges;
    alone it makes no scan (the guard then calls the ranges stale, rightly)."""
    rig = rigs(scan_timeout_s=1.0)
    rig.hello()
    rig.distance_sensor(25, 300, 0, 10000)
    rig.sync()
    assert rig.v.reading() is None
    s = rig.reading_after(lambda: rig.obstacle_distance(bins({0: 150})))
    assert range_at(s.scan, 0.0) == pytest.approx(1.5)
    assert range_at(s.scan, 0.0, -90.0) == pytest.approx(3.0)
    s = rig.reading_after(lambda: rig.distance_sensor(25, 280, 0, 10000))
    assert range_at(s.scan, 0.0) == pytest.approx(1.5)  # still the OBSTACLE_DISTANCE ring
    assert range_at(s.scan, 90.0) == math.inf
    assert range_at(s.scan, 0.0, -90.0) == pytest.approx(2.8)
