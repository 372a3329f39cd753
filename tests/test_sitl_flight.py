"""The onboard node flying real autopilot firmware (issue 19): ArduCopter SITL and PX4 SITL (SIH)
from ``../shared/autopilots`` (or ``$HAPTIC_AUTOPILOTS``), skipped with the reason elsewhere.

- ``haptic sim --vehicle ardupilot-sitl|px4-sitl`` on the paper's static scenario: the whole
  chain, the vehicle at rest within 0.2 m of d_sf, no collision.
- The node (``haptic vehicle``, a process) with the scenario's world around the firmware
  (``sensor = "sim"``) and a master (``tests/setpoint_master.py``, a process): the set points
  are flown; with the master stopped (SIGSTOP) the vehicle holds within 1.5 s; with the node
  stopped the firmware's own loss behaviour follows (ArduCopter flies the last set point for
  GUID_TIMEOUT, then brakes; PX4 leaves OFFBOARD after COM_OF_LOSS_T and holds, with
  COM_OBL_RC_ACT = 5); then the vehicle stops at d_sf from the scenario's wall. On ArduCopter
  with ``PRX1_TYPE = 2`` the prearm "PRX1: No Data" clears once the node streams its
  OBSTACLE_DISTANCE.
- ArduCopter's own proximity (``PRX1_TYPE = 10`` sees the inclusion fence) as the node's
  ranges (``sensor = "mavlink"``, stock stream rates: the node asks): it stops before the wall.

Every flight uses the default ``[onboard] response_s = "auto"``: the node identifies the
firmware's velocity response itself and stops within ``OVERSHOOT_M`` of d_sf. Speeds are the
autopilot's own estimate (what it holds on), the fence clearance the simulator's truth
(ArduCopter SIM_STATE), read through the ground station's link. Every process is ended by the
test. The overshoot past d_sf is printed for the README.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from zenoh_util import endpoint, free_port

from haptic.vehicle import summary_of, vehicle_process
from sim_device import sitl

REPO = Path(__file__).resolve().parents[1]
D_SF, V_MAX = 0.8, 0.5
WALL_AHEAD_M = 7.0
OVERSHOOT_M = 0.05
"""The most a flight may come inside d_sf with the default config (issue 29)."""
"""The scenario's wall is this far ahead of the vehicle's start."""

SCENARIO = f"""
name = "a wall ahead of a SITL vehicle"
duration = 120.0
dims = 2

[ebsm]
v_max = {V_MAX}
d_sf = {D_SF}

[scanner]
rate_hz = 20.0

[vehicle]
position = [{WALL_AHEAD_M}, 0.0]
yaw_deg = 180.0

[[world.obstacles]]
kind = "segment"
start = [0.0, -8.0]
end = [0.0, 8.0]
"""

NODE = """
[ebsm]
v_max = {v_max}
d_sf = {d_sf}

[onboard]
autopilot = "mavlink"
sensor = "{sensor}"

[mavlink]
url = "{url}"
take_control = true
setpoint_rate_hz = 50.0
"""


HOLD_S = {"ardupilot": 1.5, "px4": 3.0}
"""s from the master's SIGSTOP to the vehicle below 0.15 m/s: the node's part is
``setpoint_timeout_s`` (0.3 s) and a zero set point; the rest is the firmware's braking.
ArduCopter measured 1.0 s. PX4 SIH brakes from 0.5 m/s at 0.15 to 0.6 m/s^2 (measured 0.8 s
to over 1.5 s), so it is given 3 s."""


def firmware(kind: str) -> Path:
    try:
        return sitl.find_autopilots(None, kind)
    except sitl.SitlNotFound as error:
        pytest.skip(str(error))


def scaled(seconds: float) -> float:
    return seconds * sitl.timeout_scale()


# --- the whole chain: haptic sim --vehicle *-sitl ---------------------------------------------


@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_haptic_sim_flies_the_real_firmware_to_d_sf(kind: str) -> None:
    path = firmware(kind)
    scenario = REPO / "examples/scenarios/paper_static.toml"
    cmd = [sys.executable, "-m", "haptic.cli", "sim", "--vehicle", f"{kind}-sitl", "--sitl",
           str(path), "--scenario", str(scenario), "--headless", "--json", "--duration", "20"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=scaled(400),
                          stdin=subprocess.DEVNULL, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    s = json.loads(done.stdout.strip().splitlines()[-1])
    ap = s["autopilot"]
    assert (ap["kind"], ap["mode"]) == (kind, "GUIDED" if kind == "ardupilot" else "OFFBOARD")
    assert ap["streams"]["missing"] == [] and not ap["sitl"]["killed"]
    assert "stopped" not in s
    assert not s["collision"]
    # the default response_s = "auto": the node's own model of the firmware's lag
    # short of d_sf by at most 0.2 m, plus the margin the guard keeps for the estimator's
    # drift (reported: (L + tau) times its RMS, some 0.2 m on PX4 SIH under the prior)
    far = D_SF + 0.2 + ap["response"]["drift_margin_m"]
    assert D_SF - OVERSHOOT_M <= s["min_distance"] <= far, (s["min_distance"], ap["response"])
    # identification was fed (whether it is confident by now depends on how much the
    # flight excited it and on PX4 SIH's estimator noise: tests/test_response.py checks the fit)
    assert ap["response"]["samples"] > 0, ap["response"]
    print(f"\n{kind}: haptic sim min_distance {s['min_distance']:.3f} m "
          f"(overshoot past d_sf {D_SF - s['min_distance']:.3f} m), max speed "
          f"{s['max_speed']:.3f} m/s")


# --- the node and a master as processes, on a flight the test prepares --------------------------


class Processes:
    """The node and the master of one test, each a process; ``signal`` stops and continues
    them; everything ends with the test."""

    def __init__(self, stack: contextlib.ExitStack, tmp: Path) -> None:
        self.stack, self.tmp = stack, tmp
        self.node: subprocess.Popen | None = None
        self.master: subprocess.Popen | None = None
        self.link_ep = endpoint(free_port())

    def start_node(self, kind: str, url: str, sensor: str) -> subprocess.Popen:
        node_toml = self.tmp / "node.toml"
        node_toml.write_text(NODE.format(v_max=V_MAX, d_sf=D_SF, sensor=sensor, url=url))
        scenario = self.tmp / "scenario.toml"
        scenario.write_text(SCENARIO)
        files = [str(scenario), str(node_toml)] if sensor == "sim" else [str(node_toml)]
        self.node = self.stack.enter_context(vehicle_process(files, self.link_ep, None,
                                                             "vehicle"))
        return self.node

    def start_master(self, v: tuple[float, float, float]) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, str(REPO / "tests/setpoint_master.py"), self.link_ep, str(D_SF),
             str(V_MAX), *map(str, v)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)
        self.stack.callback(_end, proc)
        self.master = proc
        line = proc.stdout.readline() if proc.stdout else ""
        assert line.strip() == "ready", (line, proc.stderr.read() if proc.poll() else "")
        return proc

    def node_summary(self) -> dict[str, Any]:
        assert self.node is not None
        return summary_of(self.node, "the onboard node")


def _end(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(signal.SIGCONT)
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def speed_mps(gcs: sitl.GroundStation) -> float:
    """The vehicle's horizontal speed now (m/s) as the autopilot estimates it (its
    LOCAL_POSITION_NED: what its controller holds on). PX4 SIH's truth drifted from its
    estimate by up to 0.25 m/s on a loaded machine; positions are checked against the truth."""
    gcs.catch_up()
    msg = gcs.wait_message("LOCAL_POSITION_NED", 3.0)
    return math.hypot(msg.vx, msg.vy)


def wait_speed(gcs: sitl.GroundStation, ok: Callable[[float], bool], timeout_s: float,
               what: str) -> float:
    """Seconds until ``ok(speed)``; fails with what was seen after ``timeout_s``."""
    t0 = time.monotonic()
    seen: list[float] = []
    while time.monotonic() - t0 < timeout_s:
        v = speed_mps(gcs)
        seen.append(round(v, 3))
        if ok(v):
            return time.monotonic() - t0
    pytest.fail(f"{gcs.kind}: {what} within {timeout_s:.1f} s; speeds {seen[-12:]}")


@contextlib.contextmanager
def stopped(proc: subprocess.Popen) -> Iterator[None]:
    proc.send_signal(signal.SIGSTOP)
    try:
        yield
    finally:
        proc.send_signal(signal.SIGCONT)


def boot(kind: str, params: dict[str, float], fence: list[tuple[float, float]] | None,
         stack: contextlib.ExitStack) -> tuple[sitl.SitlProcess, sitl.GroundStation]:
    """The firmware booted (ArduCopter fast, at speedup 10) and its ground station."""
    path = firmware(kind)
    bench = sitl.ARDUPILOT_BENCH_PARAMS if kind == "ardupilot" else sitl.PX4_BENCH_PARAMS
    boot_params = {**bench, **params}
    proc = (sitl.ArduCopterSitl(path, boot_params) if kind == "ardupilot" else
            sitl.Px4Sitl(path, boot_params))
    stack.callback(proc.stop)
    gcs = sitl.GroundStation(proc.gcs_url, kind, proc.check_alive)
    stack.callback(gcs.close)
    gcs.wait_heartbeat()
    if kind == "ardupilot":
        gcs.request_streams(sitl.ARDUPILOT_STREAMS_HZ)
    gcs.check_params(boot_params)
    if fence:
        gcs.upload_fence(fence)
    gcs.request_truth()
    return proc, gcs


def take_off(gcs: sitl.GroundStation, altitude_m: float = 3.0) -> None:
    """Ready, at speed 1, armed and hovering (ArduCopter in GUIDED, PX4 in AUTO.LOITER)."""
    gcs.wait_ready_to_arm()
    if gcs.kind == "ardupilot":
        gcs.set_speedup(1.0)
        gcs.set_mode("GUIDED")
    deadline = time.monotonic() + scaled(20.0)
    while True:  # the prearm checks run about once a second: a cleared one may lag
        try:
            gcs.arm()
            break
        except sitl.SitlError:
            if time.monotonic() > deadline:
                raise
            gcs.recv(1.0)
    gcs.takeoff(altitude_m)
    gcs.wait_hover(altitude_m, mode="GUIDED" if gcs.kind == "ardupilot" else "AUTO.LOITER")


def prearm_says(gcs: sitl.GroundStation, words: str, timeout_s: float) -> bool:
    """True once a STATUSTEXT containing ``words`` has arrived."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(words in text for text in gcs.statustexts):
            return True
        gcs.recv(0.5)
    return False


@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_the_node_flies_the_firmware_which_holds_without_the_master_and_takes_over_without_the_node(
        kind: str, tmp_path: Path) -> None:
    # MAVLink proximity fed by the node; AVOID_ENABLE = 0, else ArduCopter's own avoidance
    # (this second layer) stops it at AVOID_MARGIN (2 m, measured 1.84 m), before d_sf
    params = {"PRX1_TYPE": 2, "AVOID_ENABLE": 0} if kind == "ardupilot" else {}
    with contextlib.ExitStack() as stack:
        fw, gcs = boot(kind, params, None, stack)
        run = Processes(stack, tmp_path)
        if kind == "ardupilot":  # MAVLink proximity: no data until the node streams it
            assert prearm_says(gcs, "PRX1: No Data", scaled(60.0)), list(gcs.statustexts)
        if kind == "ardupilot":  # ready to arm only once the node's OBSTACLE_DISTANCE flows
            node = run.start_node(kind, fw.node_url, "sim")
            assert gcs.set_message_interval(132, 5.0) == 0  # they come back out as sectors
            gcs.wait_message("DISTANCE_SENSOR", scaled(60.0), "the node's ranges as proximity",
                             lambda m: m.orientation < 8)
            take_off(gcs)
        else:  # the node takes OFFBOARD as soon as PX4 is in the air: after the takeoff
            take_off(gcs)
            node = run.start_node(kind, fw.node_url, "sim")
        master = run.start_master((V_MAX, 0.0, 0.0))
        wait_speed(gcs, lambda v: v > 0.3, scaled(30.0), "flying the master's set point")

        with stopped(master):  # the master stops: v_in = 0 after setpoint_timeout_s
            held_s = wait_speed(gcs, lambda v: v < 0.15, HOLD_S[kind], "holding without the "
                                "master")
        wait_speed(gcs, lambda v: v > 0.3, scaled(15.0), "flying again")

        with stopped(node):  # the node stops: the firmware's own loss behaviour
            t0 = time.monotonic()
            if kind == "ardupilot":  # GUID_TIMEOUT 3 s: the last set point, then it brakes
                time.sleep(2.0)
                assert speed_mps(gcs) > 0.3, "ArduCopter stopped before GUID_TIMEOUT"
                wait_speed(gcs, lambda v: v < 0.15, 6.0, "braking after GUID_TIMEOUT")
                assert gcs.mode() == "GUIDED"
            else:  # COM_OF_LOSS_T 1 s, then COM_OBL_RC_ACT = 5: hold
                wait_speed(gcs, lambda v: v < 0.15, 4.0, "holding after COM_OF_LOSS_T")
                gcs.wait_message("HEARTBEAT", 3.0, "AUTO.LOITER",
                                 lambda m: gcs.mode() == "AUTO.LOITER")
            loss_s = time.monotonic() - t0
        # the node is back: it asks for OFFBOARD again (PX4), and flies on to the wall
        wait_speed(gcs, lambda v: v > 0.3, scaled(20.0), "flying after the node's return")
        wait_speed(gcs, lambda v: v < 0.05, scaled(40.0), "at rest before the wall")
        time.sleep(2.0)
        s = run.node_summary()
    assert not s["collision"]
    overshoot = D_SF - s["min_distance"]
    short = 0.2 + s["autopilot"]["response"]["drift_margin_m"]  # as in the flight above
    assert -short <= overshoot <= OVERSHOOT_M, (s["min_distance"], s["autopilot"]["response"])
    assert s["autopilot"]["response"]["samples"] > 0, s["autopilot"]["response"]
    if kind == "ardupilot":
        assert s["autopilot"]["mavlink"]["obstacle_distance sent"] > 0
    print(f"\n{kind}: held {held_s:.2f} s after the master stopped; with the node stopped it "
          f"stopped {loss_s:.2f} s later; at rest {s['min_distance']:.3f} m from the wall "
          f"(overshoot past d_sf {overshoot:.3f} m); response {s['autopilot']['response']}")


def test_arducopter_proximity_stops_the_vehicle_before_the_fence(tmp_path: Path) -> None:
    """Stock stream rates on SERIAL1 (the node asks for what it reads) and the autopilot's own
    proximity as the node's ranges: 8 sectors of DISTANCE_SENSOR seeing the fence."""
    half_m = 6.0
    fence = [(half_m, half_m), (half_m, -half_m), (-half_m, -half_m), (-half_m, half_m)]
    with contextlib.ExitStack() as stack:
        # AVOID_ENABLE = 0: ArduCopter's own avoidance would stop it at FENCE_MARGIN (2 m)
        fw, gcs = boot("ardupilot", {"PRX1_TYPE": 10, "AVOID_ENABLE": 0}, fence, stack)
        run = Processes(stack, tmp_path)
        run.start_node("ardupilot", fw.node_url, "mavlink")
        take_off(gcs)
        run.start_master((V_MAX, 0.0, 0.0))  # forward: north, toward the fence
        wait_speed(gcs, lambda v: v > 0.3, scaled(30.0), "flying the master's set point")
        wait_speed(gcs, lambda v: v < 0.05, scaled(40.0), "at rest before the fence")
        north, _, _ = gcs.truth_ned_m()
        s = run.node_summary()
    clearance = half_m - north
    streams = s["autopilot"]["streams"]
    assert {"ATTITUDE", "DISTANCE_SENSOR"} <= set(streams["acknowledged"])
    assert streams["missing"] == []
    assert 0.5 * D_SF <= clearance <= D_SF + 0.5, clearance  # the guard's stop, not the fence's
    print(f"\nardupilot fence: at rest {clearance:.3f} m from the fence (d_sf {D_SF})")
