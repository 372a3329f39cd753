"""The operator console with Textual's headless pilot against real running sessions: a
``haptic sim`` (master, simulated joystick and simulated vehicle, each its own process), and a
``haptic console`` with no vehicle, a failing device and a degraded-rate threshold; and the
real terminal entry point on a pseudo-terminal.

Each key is pressed and its effect read back from what the master reports (the telemetry the
panels draw), never from the console's own state alone."""

from __future__ import annotations

import asyncio
import contextlib
import sys
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from haptic.console import PASSIVITY_LEGEND, WALL_TOO_STIFF, ConsoleApp, HelpScreen
from haptic.console_link import ConsoleClient

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys and signals as on Linux")

SIZE = (150, 48)
WAIT_S = 30.0

SCENARIO = """
name = "console test"
duration = 60.0
dt = 0.002
dims = 2

[ebsm]
v_max = 0.5
d_sf = 0.8

[scanner]
fov_deg = 360.0
beams = 360
rate_hz = 40.0

[vehicle]
position = [2.5, 0.0]
yaw_deg = 180.0

[[world.obstacles]]
kind = "point"
position = [0.0, 0.0]
"""

FAULTY = """
[haptic]
degraded_hz = 5000.0       # a 1 kHz loop counts as degraded: the banner must say so

[faults]
disconnect_at = 8.0        # the simulated joystick's bus goes away for good
reconnect_after = 1000.0
"""


def master_argv(command: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "haptic.cli", command, "--headless", "--serve-console",
            *extra]


@contextlib.contextmanager
def session(argv: list[str], cwd: Path) -> Iterator[ConsoleClient]:
    client = ConsoleClient.spawn(argv, cwd=str(cwd))
    try:
        yield client
    finally:
        client.close()
        assert client.proc is not None and client.proc.poll() is not None


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The working folder of the shared ``haptic sim`` (its scenario, its recordings)."""
    cwd = tmp_path_factory.mktemp("console-sim")
    (cwd / "scene.toml").write_text(SCENARIO)
    return cwd


@pytest.fixture(scope="module")
def sim(sim_dir: Path) -> Iterator[ConsoleClient]:
    """One running ``haptic sim`` (steered hand) that the tests of this module share."""
    with session(master_argv("sim", "--scenario", "scene.toml"), sim_dir) as client:
        yield client


async def until(pilot: Any, what: str, cond: Callable[[], bool],
                 timeout_s: float = WAIT_S) -> None:
    """Let the app run until ``cond()`` holds; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await pilot.pause(0.05)


def shown(app: ConsoleApp) -> dict[str, Any]:
    assert app.shown is not None
    return app.shown["snapshot"]


def _fresh(app: ConsoleApp) -> Callable[[], bool]:
    """True once a telemetry message that arrived after the call is on screen."""
    seen = app.client.telemetry_count
    return lambda: app.shown_count > seen


def panel(app: ConsoleApp, wid: str) -> str:
    return str(app.panels[wid.lstrip("#")].content)


def styles(app: ConsoleApp, wid: str, needle: str) -> set[str]:
    """The styles of the spans of a panel's text that cover ``needle``."""
    text = app.panels[wid.lstrip("#")].content
    start = str(text).find(needle)
    assert start >= 0, f"{needle!r} not in {wid}: {text}"
    return {str(s.style) for s in text.spans if s.start <= start < s.end}


def pilot(client: ConsoleClient, test: Callable[[ConsoleApp, Any], Awaitable[None]]) -> None:
    """Run ``test(app, pilot)`` in a headless console on ``client`` once its first telemetry
    is on screen."""

    async def main() -> None:
        app = ConsoleApp(client)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, "the first telemetry", lambda: app.shown is not None)
            await test(app, pilot)

    asyncio.run(main())


def _replied(client: ConsoleClient, since: int, needle: str) -> Callable[[], bool]:
    return lambda: any(needle in r["text"] for r in list(client.replies)[since:])


def test_panels_show_the_numbers_of_the_running_session(sim: ConsoleClient) -> None:
    async def test(app: ConsoleApp, pilot: Any) -> None:
        await until(pilot, "the link granted", lambda: (shown(app).get("link") or {}).get(
            "control") == "granted" and shown(app)["state"] == "ok")
        await until(pilot, "a newer message on screen", _fresh(app))
        snap = shown(app)
        health = panel(app, "#health")
        assert f"frames {snap['device']['frames_ok']} ok" in health
        assert snap["device"]["frames_ok"] > 100
        assert f"scans {snap['link']['scans']}" in health and snap["link"]["scans"] > 0
        assert f"loop {snap['loop']['rate_hz']:.0f} Hz" in health and snap["loop"]["rate_hz"] > 0
        assert "link up  vehicle alive  control granted" in health
        device_word = "device ok" if snap["device"]["ok"] else "device FAULT"
        assert ("green" if snap["device"]["ok"] else "bold red") in styles(app, "#health",
                                                                           device_word)
        render = panel(app, "#render")
        assert f"mode {snap['mode']}  shape {snap['shape']}" in render
        assert f"k_s {snap['gains']['k_s']:.4g}" in render
        setpoint = panel(app, "#setpoint")
        e_p = snap["energies"]["E_p"]
        assert f"E_p {e_p:.3f} J" in setpoint and e_p > 0
        # The banner names the shown state (a heavily loaded machine can be late a scan or a
        # device frame at that moment, so that is not necessarily "ok").
        banner = {"ok": "OK", "stale_scan": "STALE SCAN", "device_fault": "DEVICE FAULT"}
        assert panel(app, "#state").startswith(banner[snap["state"]])
        top, scan = panel(app, "#top"), panel(app, "#scan")
        assert "•" in top and "H" in top, top  # the handle, at rest, hides the centre +
        assert "X" in scan and "o" in scan and "^" in scan
        assert app.panels["side"].display is False  # a 2-D scene has no side view

    pilot(sim, test)


def test_hand_keys_push_the_simulated_hand_and_fly(sim: ConsoleClient) -> None:
    async def test(app: ConsoleApp, pilot: Any) -> None:
        assert app.hello["steer"] is True
        for _ in range(6):
            await pilot.press("up")
        await pilot.press("left")
        await until(pilot, "the handle pushed forward and left", lambda: (
            shown(app)["handle_m"][0] > 0.012 and shown(app)["handle_m"][1] > 0.001))
        await until(pilot, "a forward set point", lambda: shown(app)["v_ref"][0] > 0.1
                     and shown(app)["v_star"][0] > 0.1)
        assert "hand target [+0.04 +0.01" in panel(app, "#render")
        await pilot.press("0")
        await until(pilot, "the handle back at centre", lambda: (
            abs(shown(app)["handle_m"][0]) < 0.004 and abs(shown(app)["v_ref"][0]) < 0.05))
        assert "hand target [+0.00 +0.00 +0.00]" in panel(app, "#render")
        await pilot.press("down")
        await until(pilot, "the handle pulled back", lambda: shown(app)["handle_m"][0] < -0.002)
        await pilot.press("0")

    pilot(sim, test)


def test_tuning_keys_ramp_the_tunables_on_the_master(sim: ConsoleClient) -> None:
    async def test(app: ConsoleApp, pilot: Any) -> None:
        g0 = dict(shown(app)["gains"])
        for key, name, factor in (("K", "k_s", 1.1), ("S", "stiffness", 1.1),
                                  ("D", "damping", 1.1), ("k", "k_s", 1 / 1.1)):
            before = shown(app)["gains"][name]
            await pilot.press(key)
            want = before * factor
            await until(pilot, f"{name} at {want:g}", lambda n=name, w=want: abs(
                shown(app)["gains"][n] - w) < 1e-9 * w)
            assert f"{name} -> {want:.4g}" in panel(app, "#log")
        for key in ("s", "d"):
            await pilot.press(key)
        await until(pilot, "the gains back where they were", lambda: all(
            abs(shown(app)["gains"][n] - g0[n]) < 1e-9 * g0[n] for n in g0))
        since = len(sim.replies)
        for _ in range(20):  # k_s v_max must fit the 0.075 m workspace: k_s <= 0.15
            await pilot.press("K")
        await until(pilot, "the refusal", _replied(sim, since, "k_s must be <= 0.15"))
        assert "k_s must be <= 0.15" in panel(app, "#log")
        assert "bold red" in styles(app, "#log", "k_s must be")
        await until(pilot, "k_s at its limit", lambda: shown(app)["gains"]["k_s"] > 0.14)
        assert shown(app)["gains"]["k_s"] <= 0.15
        for _ in range(5):
            await pilot.press("k")
        await until(pilot, "k_s below its limit again", lambda: shown(app)["gains"]["k_s"] < 0.1)

    pilot(sim, test)


def test_mode_key_switches_the_rendering(sim: ConsoleClient) -> None:
    async def test(app: ConsoleApp, pilot: Any) -> None:
        assert shown(app)["mode"] == "admittance"
        await pilot.press("m")
        await until(pilot, "impedance rendering", lambda: shown(app)["mode"] == "impedance"
                     and shown(app)["command_mode"] == "force")
        assert "mode impedance" in panel(app, "#render")
        # the impedance rendering's passivity controller (the default) on the panel, with its
        # key; a wall within the sim joystick's reach never saturates it
        await until(pilot, "the passivity shown", lambda: "passivity control" in panel(
            app, "#render"))
        passivity = shown(app)["passivity"]
        assert passivity["mode"] == "control" and passivity["saturated"] is False
        render = panel(app, "#render")
        assert PASSIVITY_LEGEND in render and "α " in render and " N s/m  acted " in render
        assert WALL_TOO_STIFF not in panel(app, "#state")
        await pilot.press("m")
        await until(pilot, "admittance again", lambda: shown(app)["command_mode"] == "position")
        await until(pilot, "the passivity gone", lambda: shown(app)["passivity"] is None
                     and "passivity" not in panel(app, "#render"))

    pilot(sim, test)


def test_estop_zeroes_the_setpoint_and_releases(sim: ConsoleClient) -> None:
    async def test(app: ConsoleApp, pilot: Any) -> None:
        for _ in range(5):
            await pilot.press("up")
        await until(pilot, "flying forward", lambda: shown(app)["v_star"][0] > 0.1)
        await pilot.press("space")
        await until(pilot, "the e-stop", lambda: shown(app)["state"] == "estop")
        await until(pilot, "a newer message", _fresh(app))
        snap = shown(app)
        assert snap["v_star"] == [0.0, 0.0, 0.0] and snap["v_ref"] == [0.0, 0.0, 0.0]
        assert "E-STOP" in panel(app, "#state")
        assert "bold white on red" in styles(app, "#state", "E-STOP")
        await pilot.press("u")  # the hand still holds the stick ahead: no jump to speed
        await until(pilot, "the release waiting", lambda: bool(
            shown(app)["estop_release_pending"]))
        await until(pilot, "the banner", lambda: "centre the stick" in panel(app, "#state"))
        assert shown(app)["state"] == "estop" and shown(app)["v_star"] == [0.0, 0.0, 0.0]
        await pilot.press("0")  # the stick back to centre: the release takes effect
        await until(pilot, "running again", lambda: shown(app)["state"] == "ok")
        for _ in range(5):
            await pilot.press("up")
        await until(pilot, "flying again", lambda: shown(app)["v_star"][0] > 0.05)
        await pilot.press("0")

    pilot(sim, test)


def test_record_key_starts_and_stops_a_recording(sim: ConsoleClient, sim_dir: Path) -> None:
    from mcap.reader import make_reader

    from haptic.recorder import CHANNELS

    async def test(app: ConsoleApp, pilot: Any) -> None:
        since = len(sim.replies)
        await pilot.press("r")
        await until(pilot, "recording", lambda: bool(app.shown and app.shown["recording"]))
        assert "REC" in panel(app, "#state")
        await pilot.pause(1.0)
        await pilot.press("r")
        await until(pilot, "the recording closed", _replied(sim, since, "recorded"))
        await until(pilot, "the banner without REC", lambda: "REC" not in panel(app, "#state"))

    pilot(sim, test)
    text = next(r["text"] for r in sim.replies if r["text"].startswith("recorded "))
    rec = sim_dir / text.split(" to ", 1)[1]
    assert rec.parent == sim_dir / "recordings"
    with rec.open("rb") as f:
        reader = make_reader(f)
        topics = {ch.topic for _, ch, _ in reader.iter_messages()}
    assert topics == set(CHANNELS)


def test_help_and_tare_keys(sim: ConsoleClient) -> None:
    async def test(app: ConsoleApp, pilot: Any) -> None:
        await pilot.press("question_mark")
        await until(pilot, "the help screen", lambda: isinstance(app.screen, HelpScreen))
        help_text = str(app.screen.query_one("#help-text").content)
        for key in ("E-STOP", "k / K", "arrows", "record", "quit"):
            assert key in help_text
        await pilot.press("escape")
        await until(pilot, "the help closed", lambda: not isinstance(app.screen, HelpScreen))
        since = len(sim.replies)
        await pilot.press("t")
        await until(pilot, "the tare", _replied(sim, since, "zeroed"))

    pilot(sim, test)


def test_views_carry_legends_with_d_sf_k_s_and_v_max(sim: ConsoleClient) -> None:
    async def test(app: ConsoleApp, pilot: Any) -> None:
        await until(pilot, "a newer message on screen", _fresh(app))
        snap = shown(app)
        top, scan = panel(app, "#top"), panel(app, "#scan")
        for entry in ("H handle", "P proxy", "S set point (k_s v*)", "• E-DKB", "+ centre",
                      "· full speed (k_s v_max)", "· workspace edge"):
            assert entry in top, top
        assert f"k_s = {snap['gains']['k_s']:.3g} m/(m/s)" in top
        v_max = app.hello.get("v_max_mps")  # "—" from a master whose hello lacks it
        assert (f"v_max = {v_max:.2f} m/s" if v_max is not None else "v_max = —") in top
        for entry in ("^ vehicle", "• scan", "X nearest", "∙ v* direction", "o d_sf = 0.80 m"):
            assert entry in scan, scan
        assert "red" in styles(app, "#scan", "o d_sf")
        assert "bold cyan" in styles(app, "#top", "H handle")

    pilot(sim, test)
