"""The operator console (``haptic console``, ``haptic sim``): a Textual UI in its own process.

The master runs as a child process serving the console on a pipe (``haptic.console.pipe``),
so rendering the screen never takes the loop's GIL. The screen shows the joystick workspace
from above (and from the side in 3-D) with the E-DKB, the handle, the proxy and the set point;
the vehicle's scan with the d_sf circle; v_ref, v*, the energies; the rendering and its
tunables; the health of the loop, the device and the link (with the vehicle flown), in green
when fine, yellow when degraded and red on a fault; and, for a master with a link, the fleet:
every vehicle heard under ``[link] prefix``, numbered as the number keys pick them, with who
holds it, its guard, its nearest range and the age of its scan. Keys switch the rendering
mode, tune k_s, stiffness and damping (ramped on the master), stop and release, record, fly
another vehicle of the fleet (next, previous, by number, none), and in ``haptic sim`` steer
the simulated hand.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Collection, Sequence
from typing import Any, ClassVar

import numpy as np
from rich.console import Console
from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, VerticalScroll
from textual.screen import ModalScreen
from textual.widgets import Footer, Header, Static

from ebsm import guard
from haptic import frame
from haptic.console.draw import scan_panel, workspace_panel
from haptic.console.keys import KEYS, bindings, help_lines, key_for, none_flown_note
from haptic.console.pipe import ConsoleClient
from haptic.link.fleet import ANOTHER_MASTER, FREE, THIS_MASTER
from haptic.loop import LoopState, handover_note
from haptic.processes import lower_priority
from onboard.streams import fix_for

REFRESH_S = 0.1
TELEMETRY_LATE_S = 1.0
"""Telemetry older than this turns the banner red: what the panels show is out of date."""
TUNE_STEP = 1.1
"""Each tuning key multiplies the tunable's target by this (or divides it)."""
STEER_STEPS = 12
"""The hand keys move the hand's target by the workspace radius over this many presses."""
OK, WARN, BAD = "green", "yellow", "bold red"
BANNERS: dict[LoopState, tuple[str, str]] = {
    LoopState.OK: ("OK", OK),
    LoopState.STALE_SCAN: ("STALE SCAN: zero set point", BAD),
    LoopState.DEVICE_FAULT: ("DEVICE FAULT: forces off, zero set point", BAD),
    LoopState.EXCEPTION: ("EXCEPTION: forces off, zero set point", BAD),
    LoopState.ESTOP: ("E-STOP: forces off, zero set point (u releases)", "bold white on red"),
    LoopState.HANDOVER: ("HAND-OVER: forces off, zero set point: bring the stick to centre",
                         "bold black on yellow"),
}
"""The banner's words and colour for each state of the loop (every one has its own)."""
GUARD_STYLES: dict[str | None, str] = {
    guard.FREE: OK, guard.MODULATED: OK, guard.DISCHARGE: WARN, guard.NO_SETPOINT: WARN,
    guard.SENSOR_STALE: BAD,
}
"""The colour of each status of the onboard guard (``ebsm.guard.STATUSES``)."""
WAITING_TO_ENGAGE = ("FORCES OFF, zero set point: let go of the handle (bring it to centre) "
                     "to engage")
"""Said while the safe engage waits for a free handle (at start, after a fault or a mode
switch): nothing moves until the hand lets go, however hard it pushes."""
_LOWER_STIFFNESS = key_for("tune('stiffness', -1)")
WALL_TOO_STIFF = ("WALL TOO STIFF for this device even with the passivity controller: lower "
                  f"the stiffness ({_LOWER_STIFFNESS}, or [haptic] stiffness)")
"""Said while the passivity controller is saturated at the device's max_damping on a real
energy deficit (``haptic.passivity``): the wall creates more energy than the device can
dissipate, so it may buzz or throw the hand."""
PASSIVITY_LEGEND = "E: port energy balance, absorbed +; α: passivity damping"
"""The rendering panel's key to its passivity lines (``E``, ``α``)."""

FLEET_ROWS = 9
"""The fleet panel lists at most this many vehicles (a window about the one flown, so that a
large fleet does not push the views off the screen); ``]`` / ``[`` reach the others."""
SCAN_OLD_S = 0.5
"""s; a vehicle whose newest scan is older than this shows its scan age in the warning
colour: its onboard guard is working from old ranges (and hovers once they time out)."""
NO_FLEET_VEHICLE = "no vehicle heard under the prefix yet"
"""The fleet panel of a master whose link has heard no vehicle (``[link] prefix``)."""
NO_FLEET_VEHICLE_NOW = "no vehicle heard under the prefix now"
"""The fleet panel once every vehicle heard before has gone silent."""
LOG_ROWS = 3
"""Rows of the log panel: the newest replies and master log lines that fit, once wrapped."""
LOG_KEPT = 10
"""Log lines the console keeps to fill the log panel from."""
NONE_FLOWN = "none selected: zero set point"
"""Said where the link is shown while the master flies no vehicle (``x``, or ``[link] vehicle``
empty): every vehicle hovers on its own guard."""
FLOWN, HELD_ELSEWHERE = "bold", "dim"
"""The fleet panel's row of the vehicle flown, and of one another master holds."""
FLEET_GUARD_STYLES: dict[str | None, str | None] = {
    guard.FREE: None, guard.MODULATED: None, guard.NO_SETPOINT: None, guard.DISCHARGE: WARN,
    guard.SENSOR_STALE: BAD,
}
"""The colour of a fleet vehicle's guard status: only the ones that tell of trouble stand out
(a vehicle nobody flies has ``no_setpoint`` as it should; the flown one is warned of it)."""
HOLDER_STYLES: dict[str | None, str | None] = {THIS_MASTER: OK, ANOTHER_MASTER: WARN, FREE: None}
"""The colour of who holds a fleet vehicle (``haptic.link.fleet.HOLDERS``)."""

HELP_WIDTH = 82
"""Cells of the help screen's text: its box is 90 wide, less the border, the padding and a
scroll bar (on a terminal too short for all of it)."""
HELP_NOTES = ("Tunables are checked against the device's limits on the master; a refused value "
              "leaves the old one in place and says why below. Colours: green fine, yellow "
              "degraded, red fault.")


def help_text(width: int = HELP_WIDTH) -> Text:
    """The help screen: the key table made from :data:`haptic.console.keys.KEYS` (as the
    footer and the README's table are), then how tuning and the colours work."""
    text = Text("Keys\n\n", "bold")
    text.append_text(help_lines(width))
    text.append("\n\n" + HELP_NOTES)
    return text


def _f(x: float | None, fmt: str = "+.3f", none: str = "—") -> str:
    return none if x is None else format(x, fmt)


def _v(v: list[float | None] | None, dims: int = 3) -> str:
    if v is None:
        return "—"
    return "[" + " ".join(_f(x, "+.2f") for x in v[:dims]) + "]"


def vehicle_warnings(vehicle: frame.Vehicle | None) -> list[tuple[str, str]]:
    """What the vehicle's state flags tell the pilot beyond the guard's status: data its
    autopilot does not send (with the fix), set points it is not flying (in its colour)."""
    if vehicle is None:
        return []
    kind = vehicle.autopilot or ""
    out = []
    if vehicle.no_attitude:
        out.append((f"AUTOPILOT SENDS NO ATTITUDE (set points go out as zero): "
                    f"{fix_for('ATTITUDE', kind)}", BAD))
    if vehicle.no_ranges:
        out.append((f"AUTOPILOT SENDS NO RANGES (the vehicle hovers): {fix_for('ranges', kind)}",
                    BAD))
    if vehicle.setpoints_held:
        out.append(("AUTOPILOT FLIES ITSELF (on the ground, taking off or landing): set points "
                    "held", "bold black on yellow"))
    return out


def passivity_text(snap: frame.TelemetryFrame) -> Text:
    """The rendering panel's passivity lines (impedance only): the mode, the port's energy
    balance E and its lowest (mJ), the controller's damping α (N s/m), the share of ticks it
    acted on (%) and how many it was saturated on (red while it is), then
    :data:`PASSIVITY_LEGEND`; "passivity off" when impedance renders without it."""
    p = snap.passivity
    t = Text()
    if p is None:
        if snap.mode == "impedance":
            t.append("passivity off\n")
        return t
    mj = None if p.energy_j is None else p.energy_j * 1e3
    least = None if p.min_energy_j is None else p.min_energy_j * 1e3
    acted = (100.0 * p.acted_ticks / p.ticks
             if p.acted_ticks is not None and p.ticks else None)
    t.append(f"passivity {p.mode}  E {_f(mj, '+.3f')} mJ (min {_f(least, '+.3f')})\n")
    t.append(f"α {_f(p.damping_nspm, '.2f')} N s/m  acted {_f(acted, '.1f')} %  "
             f"saturated {_f(p.saturated_ticks, 'd')}\n", BAD if p.saturated else None)
    t.append(f"{PASSIVITY_LEGEND}\n", "dim")
    return t


def _row_keys(action: str) -> str:
    """The keys of the :data:`haptic.console.keys.KEYS` row whose first key runs an action
    starting ``action``, as the pilot reads them (``1 … 9`` for ``select_index``)."""
    return next(row.shown_as for row in KEYS if row.keys[0].action.startswith(action))


FLEET_STEP_KEYS = f"{key_for('select_step(1)')} next  {key_for('select_step(-1)')} previous"
FLEET_KEYS = (f"{FLEET_STEP_KEYS}  {_row_keys('select_index')} by number  "
              f"{key_for('select_none')} let go")
"""The fleet panel's reminder of its keys (made from the key table, so never out of date)."""
NO_VEHICLE_FLOWN = "FLYING NO VEHICLE"
"""How the banner's note starts while a master with a link flies no vehicle (the note is
:func:`haptic.console.keys.none_flown_note`: the vehicles seen and how to pick one)."""


def response_line(v: frame.Vehicle) -> str | None:
    """The node's model of its autopilot's velocity response (docs/method.md, "Lag"): the
    identified one, or the conservative prior it flies until then; None when the state
    carries none."""
    if v.response_tau_s is None:
        return None
    how = (f"identified, fit {_f(v.response_fit, '.2f')}" if v.response_identified
           else "the prior, until identified")
    return (f"response: dead time {_f(v.response_dead_s, '.2f')} s, lag "
            f"{_f(v.response_tau_s, '.2f')} s ({how})")


def _fleet_window(count: int, selected: int | None) -> range:
    """Which of ``count`` vehicles the panel lists: all of them, or :data:`FLEET_ROWS` about
    the one flown (index ``selected``; the first ones when none is)."""
    if count <= FLEET_ROWS:
        return range(count)
    start = 0 if selected is None else min(max(selected - FLEET_ROWS // 2, 0),
                                           count - FLEET_ROWS)
    return range(start, start + FLEET_ROWS)


def _fleet_row(t: Text, number: str, width: int, v: frame.FleetEntry,
               d_sf_m: float | None) -> None:
    """One vehicle's line of the fleet panel, appended to ``t`` (see :func:`fleet_text`):
    ``number`` already padded, the name padded to ``width``."""
    row = FLOWN if v.selected else HELD_ELSEWHERE if v.holder == ANOTHER_MASTER else None

    def put(words: str, style: str | None = None) -> None:
        t.append(words, " ".join(s for s in (row, style) if s) or None)

    put("▶ " if v.selected else "  ", "cyan")
    put(f"{number} {v.name or '?':<{width}}  ")
    put(f"{v.holder or '—':<14}", HOLDER_STYLES.get(v.holder))
    guard_style = FLEET_GUARD_STYLES.get(v.guard, WARN)
    if v.selected and v.guard == guard.NO_SETPOINT:
        guard_style = WARN  # flown, yet not (or not yet) flying this master's set points
    put("  guard ")
    put(f"{v.guard or '—':<12}", guard_style)
    put("  ")
    put("hovering" if v.hovering else "flying  ", None if v.hovering else OK)
    near = v.nearest_m
    put("  nearest ")
    put("      —" if near is None else f"{near:5.2f} m",
        WARN if near is not None and d_sf_m is not None and near < d_sf_m else None)
    age = v.scan_age_s
    put("  scan ")
    put("      —" if age is None else f"{age * 1e3:4.0f} ms",
        WARN if age is None or age > SCAN_OLD_S else None)


def fleet_text(fleet: frame.Fleet, d_sf_m: float | None = None,
               heard_before: Collection[str] = ()) -> Text:
    """The fleet panel: one line per vehicle heard, by name, numbered from 1 as the number
    keys pick them: ``▶`` and bold for the one flown, who holds it (green this master, yellow
    another master, whose row is dim: it cannot be taken), its guard's status (yellow
    discharging, red on a stale sensor, yellow ``no_setpoint`` on the one flown), hovering or
    flying, its nearest range (yellow inside ``d_sf_m``) and the age of its newest scan
    (yellow past :data:`SCAN_OLD_S` or before the first); then how many a long fleet's window
    leaves out, the vehicle flown when it is not heard (yet), and those of ``heard_before``
    not heard now (silent past ``[link] link_timeout_s``, or gone): the numbers count only the
    vehicles heard now, as the master does when a number key picks one."""
    vehicles = fleet.vehicles or []
    names = [v.name for v in vehicles]
    silent = sorted(set(heard_before) - set(names) - {fleet.selected})
    t = Text(no_wrap=True, overflow="ellipsis")
    if not vehicles:
        t.append(NO_FLEET_VEHICLE_NOW if heard_before else NO_FLEET_VEHICLE, WARN)
    at = names.index(fleet.selected) if fleet.selected in names else None
    window = _fleet_window(len(vehicles), at)
    width = max((len(n or "?") for n in names), default=0)
    digits = len(str(len(vehicles)))
    for i in window:
        if i != window.start:
            t.append("\n")
        _fleet_row(t, f"{i + 1:>{digits}}", width, vehicles[i], d_sf_m)
    if len(window) < len(vehicles):
        t.append(f"\n  {window.start} above, {len(vehicles) - window.stop} below of "
                 f"{len(vehicles)} ({FLEET_STEP_KEYS} reach them)", "dim")
    if fleet.selected is not None and at is None:
        t.append(f"\n▶ {fleet.selected}: not heard under the prefix (waiting for it)", WARN)
    if silent:
        t.append(f"\n  not heard now: {', '.join(silent)} (the numbers skip them)", WARN)
    return t


def log_text(messages: Sequence[tuple[bool, str]], width: int, rows: int = LOG_ROWS) -> Text:
    """The log panel: the newest of ``messages`` (``(ok, line)``, oldest first) that fit
    ``rows`` lines of ``width`` cells once wrapped, oldest first, the errors in red; the
    newest always, so that the last reply or refusal is never the one cut off."""
    width = max(width, 20)
    console = Console(width=width, color_system=None)
    chosen: list[tuple[bool, str]] = []
    used = 0
    for ok, line in reversed(messages):
        lines = len(Text(line).wrap(console, width))
        if chosen and used + lines > rows:
            break
        chosen.append((ok, line))
        used += lines
    text = Text()
    for i, (ok, line) in enumerate(reversed(chosen)):
        text.append(("" if i == 0 else "\n") + line, None if ok else BAD)
    return text


def scheduling_text(s: frame.LoopScheduling) -> Text:
    """The loop thread's scheduling line: its policy and how it got it (green), or normal
    scheduling with the reason (yellow: the loop runs, late when the machine is busy)."""
    rt = s.policy in ("SCHED_FIFO", "SCHED_RR")
    how = {"direct": "", "rtkit": " via rtkit"}.get(s.how or "", "")
    text = f"sched {s.policy} {s.priority}{how}" if rt else "sched normal (no real time)"
    text += f"  wait {s.wait}" + (f"  cpu {s.cpu}" if s.cpu is not None and s.cpu >= 0 else "")
    if s.revoked:
        text += f"  revoked {s.revoked}x"
    if s.reason:
        text += f"  ({s.reason})"
    return Text(text + "\n", OK if rt else WARN)


def flown_text(snap: frame.TelemetryFrame) -> Text:
    """The vehicle flown, for the link's lines: ``flying`` and its name, or
    :data:`NONE_FLOWN` (yellow)."""
    if snap.vehicle_name is not None:
        return Text.assemble("flying ", (snap.vehicle_name, "bold"), "\n")
    return Text(NONE_FLOWN + "\n", WARN)


def rtt_note(link: frame.LinkHealth) -> str | None:
    """What the pilot must expect while the round trip to the vehicle is above ``[link]
    rtt_warn_ms`` (``link.rtt_high``), naming it; None while it is not."""
    if not link.rtt_high or link.rtt_ms_p50 is None:
        return None
    lead = link.predict_lead_ms
    lags = ("the felt wall lags the vehicle by about that" if lead is None else
            f"the felt wall is drawn {lead:.0f} ms ahead, where the vehicle is, but moves "
            "late")
    return (f"LINK ROUND TRIP {link.rtt_ms_p50:.0f} ms: {lags}; the vehicle hovers on its "
            "own guard when set points stop coming")


def banner(tele: frame.ConsoleTelemetry) -> Text:
    """The state banner of one telemetry message: the loop's state in its colour, then what
    else the pilot must know now (forces waiting for a free handle, a degraded loop, a wall
    too stiff for the device even with the passivity controller, no vehicle flown, the
    vehicle's stale sensor, a round trip past ``[link] rtt_warn_ms`` (:func:`rtt_note`), the
    vehicle's differing rules, the recording)."""
    snap = tele.snapshot
    assert snap is not None
    state = LoopState(snap.state)
    words, style = BANNERS[state]
    if state is LoopState.ESTOP and snap.estop_release_pending:
        words = "E-STOP released: centre the stick to resume"
    elif state is LoopState.HANDOVER:
        words = handover_note(snap.vehicle_name, snap.scan_age_s is not None)
    text = Text()
    text.append(words, style)
    if state is LoopState.OK and snap.gain is not None and snap.gain <= 0.0:
        text.append(f"   {WAITING_TO_ENGAGE}", "bold black on yellow")
    if snap.degraded:
        text.append("   DEGRADED LOOP", "bold black on yellow")
    if snap.passivity is not None and snap.passivity.saturated:
        text.append(f"   {WALL_TOO_STIFF}", BAD)
    if tele.fleet is not None and snap.vehicle_name is None:
        seen = [v.name for v in tele.fleet.vehicles or [] if v.name is not None]
        text.append(f"   {none_flown_note(seen)}", "bold black on yellow")
    if snap.vehicle is not None and snap.vehicle.sensor_stale:
        text.append("   VEHICLE SENSOR STALE: it hovers", BAD)
    for words, style in vehicle_warnings(snap.vehicle):
        text.append(f"   {words}", style)
    slow = None if snap.link is None else rtt_note(snap.link)
    if slow is not None:
        text.append(f"   {slow}", "bold black on yellow")
    differs = None if snap.link is None else snap.link.ebsm_differences
    if differs:
        text.append(f"   VEHICLE [ebsm] DIFFERS (its own rules): {'; '.join(differs)}",
                    "bold black on yellow")
    if tele.recording:
        text.append(f"   ● REC {tele.recording}", "bold red")
    if tele.recording_error:
        text.append(f"   RECORDING FAILED: {tele.recording_error} (r closes it)", BAD)
    return text


class HelpScreen(ModalScreen[None]):
    """The key reference, scrolling on a terminal too short for it."""

    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("escape", "dismiss", "close"),
        Binding("question_mark", "dismiss", "close"),
    ]

    def compose(self) -> ComposeResult:
        with VerticalScroll(id="help-box"):
            yield Static(help_text(), id="help-text")


class ConsoleApp(App[dict | None]):
    """The console on one :class:`ConsoleClient` (which the caller closes)."""

    TITLE = "ebsm-haptics"
    CSS = """
    Screen { layout: vertical; }
    #views { height: 1fr; min-height: 12; }
    .view { width: 1fr; height: 100%; border: round $primary-darken-2; padding: 0 1; }
    #numbers { height: auto; }
    .panel { width: 1fr; border: round $primary-darken-2; padding: 0 1; height: auto; }
    #state { height: 1; content-align: center middle; text-style: bold; }
    #log { border: round $primary-darken-3; padding: 0 1; }
    HelpScreen { align: center middle; }
    #help-box { width: 90; height: auto; max-height: 100%; border: thick $accent;
                background: $surface; padding: 1 2; }
    #help-text { height: auto; }
    """
    BINDINGS: ClassVar[list[BindingType]] = bindings()

    def __init__(self, client: ConsoleClient, quit_after_s: float | None = None,
                 exit_with_master: bool = False) -> None:
        super().__init__()
        self.client = client
        self.quit_after_s = quit_after_s
        self.exit_with_master = exit_with_master
        self.shown: dict[str, Any] | None = None
        self.shown_count = 0
        """How many telemetry messages had arrived when the one shown did."""
        """The telemetry message the panels show now (tests read it)."""
        self.messages: list[tuple[bool, str]] = []
        self.fleet_heard: set[str] = set()
        """Every vehicle the fleet panel has listed (to name those not heard any more)."""
        self.hand_target: np.ndarray | None = None
        self.panels: dict[str, Static] = {}
        """The main screen's panels by id (the help screen may be on top of it)."""

    def compose(self) -> ComposeResult:
        yield Header(show_clock=True)
        yield Static("starting the master…", id="state")
        with Horizontal(id="views"):
            yield Static(id="top", classes="view")
            yield Static(id="side", classes="view")
            yield Static(id="scan", classes="view")
        with Horizontal(id="numbers"):
            yield Static(id="setpoint", classes="panel")
            yield Static(id="render", classes="panel")
            yield Static(id="health", classes="panel")
        yield Static(id="fleet", classes="panel")
        yield Static(id="log")
        yield Footer()

    def on_mount(self) -> None:
        titles = {"top": "joystick from above", "side": "joystick from the side",
                  "scan": "scan", "setpoint": "set point", "render": "rendering",
                  "health": "health", "fleet": "fleet", "state": None, "log": None}
        for name, title in titles.items():
            self.panels[name] = self.query_one(f"#{name}", Static)
            if title is not None:
                self.panels[name].border_title = title
        self.panels["side"].display = False
        self.panels["log"].styles.height = LOG_ROWS + 2  # and its border
        self.panels["fleet"].display = False  # until a telemetry message has a fleet
        self.panels["fleet"].border_subtitle = Text(FLEET_KEYS)
        self.set_interval(REFRESH_S, self.refresh_panels)
        self.client.send({"cmd": "ready"})
        if self.quit_after_s is not None:
            self.set_timer(self.quit_after_s, self.action_quit_console)

    # -- the picture ------------------------------------------------------------------------

    @property
    def hello(self) -> dict[str, Any]:
        """What the master said of itself at start (empty until it did)."""
        return self.client.hello or {}

    def refresh_panels(self) -> None:
        """Show the newest telemetry, replies and log lines."""
        if not self.panels:
            return
        self._drain_messages()
        hello = self.hello
        if hello:
            self.sub_title = f"{self._flown_name(hello)} · {hello.get('config', '')}"
            self.panels["side"].display = hello["dims"] == 3
        tele = self.client.telemetry
        if tele is not None and tele is not self.shown:
            self.shown = tele
            self.shown_count = self.client.telemetry_count
            self._draw(tele)
        if self.client.closed.is_set():
            if self.exit_with_master:
                self.exit(None)
            self.panels["state"].update(Text.assemble(("the master ended (q quits)", BAD)))
        elif tele is not None:
            silent = time.monotonic() - self.client.telemetry_at
            if silent > TELEMETRY_LATE_S:
                self.panels["state"].update(Text.assemble(
                    (f"NO TELEMETRY for {silent:.0f} s: the master is not answering", BAD)))

    def _flown_name(self, hello: dict[str, Any]) -> str:
        """The vehicle the title names: the one the newest telemetry shown says is flown, or
        before any the one the master started with."""
        if self.shown is not None and "snapshot" in self.shown:
            name = (self.shown["snapshot"] or {}).get("vehicle_name")
        else:
            name = hello.get("vehicle")
        return name or "no vehicle flown"

    def _draw(self, message: dict[str, Any]) -> None:
        tele = frame.from_message(frame.ConsoleTelemetry, message)
        assert tele is not None and tele.snapshot is not None
        hello = self.hello
        ws = float(hello["workspace_radius_m"])
        v_max = hello.get("v_max_mps")
        for wid, horizontal in (("top", True), ("side", False)):
            widget = self.panels[wid]
            if widget.display:
                size = widget.content_size
                widget.update(workspace_panel(tele, ws, size.width, size.height, horizontal,
                                              v_max))
        scan = self.panels["scan"]
        size = scan.content_size
        scan.update(scan_panel(tele, float(hello["d_sf_m"]), size.width, size.height))
        snap = tele.snapshot
        self.panels["state"].update(banner(tele))
        self.panels["setpoint"].update(self.setpoint_text(snap))
        self.panels["render"].update(self.render_text(snap))
        self.panels["health"].update(self.health_text(snap, tele))
        fleet = self.panels["fleet"]
        fleet.display = tele.fleet is not None
        if tele.fleet is not None:
            fleet.update(fleet_text(tele.fleet, hello.get("d_sf_m"), self.fleet_heard))
            self.fleet_heard.update(v.name for v in tele.fleet.vehicles or [] if v.name)

    def setpoint_text(self, snap: frame.TelemetryFrame) -> Text:
        """v_ref, v*, whether modulated, and the energies."""
        dims = int(self.hello["dims"])
        e = snap.energies or frame.Energies()
        t = Text()
        t.append(f"v_ref {_v(snap.v_ref, dims)} m/s\n")
        t.append(f"v*    {_v(snap.v_star, dims)} m/s", "bold yellow")
        t.append("  modulated\n" if snap.modulated else "\n")
        t.append(f"E_p {_f(e.E_p, '.3f')} J  E_k_hat {_f(e.E_k_hat, '.3f')} J  "
                 f"E_d {_f(e.E_d, '.3f')} J\n")
        v = snap.vehicle or frame.Vehicle()
        t.append(f"clearance {_f(v.clearance_m, '.3f')} m  "
                 f"least {_f(v.min_clearance_m, '.3f')} m\n")
        t.append(f"onboard guard {v.guard or '—'}  v_cmd {_v(v.v_cmd, dims)} m/s  "
                 f"nearest {_f(v.nearest_m, '.2f')} m", GUARD_STYLES.get(v.guard, OK))
        return t

    def render_text(self, snap: frame.TelemetryFrame) -> Text:
        """Mode, shape, the tunables, force and penetration, the passivity observer and
        controller (:func:`passivity_text`) and the handle."""
        g = snap.gains or frame.Gains()
        t = Text()
        t.append(f"mode {snap.mode}  shape {snap.shape}\n", "bold")
        t.append(f"k_s {_f(g.k_s, '.4g')} m/(m/s)  stiffness {_f(g.stiffness, '.4g')} N/m  "
                 f"damping {_f(g.damping, '.4g')} N s/m\n")
        force = snap.force_n
        fnorm = None if force is None or None in force else math.hypot(*force)
        pen = snap.penetration_m
        t.append(f"force {_f(fnorm, '.2f')} N  penetration "
                 f"{_f(None if pen is None else pen * 1e3, '.1f')} mm  "
                 f"gain {_f(snap.gain, '.2f')}\n")
        t.append_text(passivity_text(snap))
        t.append(f"handle {_v(snap.handle_m)} m")
        if self.hello.get("steer"):
            hand = "off" if self.hand_target is None else _v(self.hand_target.tolist())
            t.append(f"\nhand target {hand}")
        return t

    def health_text(self, snap: frame.TelemetryFrame, tele: frame.ConsoleTelemetry) -> Text:
        """Loop, device, link (with the vehicle flown) and scan health, each in its
        colour."""
        t = Text()
        loop = snap.loop or frame.LoopHealth()
        t.append(f"loop {_f(loop.rate_hz, '.0f')} Hz  period error p99 "
                 f"{_f(loop.period_error_us_p99, '.0f')} us  overruns {loop.overruns}\n",
                 WARN if snap.degraded else OK)
        if loop.scheduling is not None:
            t.append_text(scheduling_text(loop.scheduling))
        d = snap.device or frame.DeviceHealth()
        t.append(f"device {'ok' if d.ok else 'FAULT'}  frames {d.frames_ok} ok "
                 f"{d.frames_bad} bad {d.lost} lost  faults {d.faults}  "
                 f"watchdog {d.watchdog_trips}\n", OK if d.ok else BAD)
        link = snap.link
        if link is not None:
            t.append_text(flown_text(snap))
            t.append_text(self._link_text(link, snap.vehicle or frame.Vehicle(),
                                          snap.vehicle_name is not None))
        age = snap.scan_age_s
        stale = snap.state == LoopState.STALE_SCAN.value
        t.append(f"scan age {_f(None if age is None else age * 1e3, '.0f')} ms",
                 BAD if stale or age is None else OK)
        if link is not None:
            ms = [None if x is None else x / 1e3 for x in (link.latency_us_p50,
                                                            link.latency_us_p99)]
            t.append(f" (on arrival p50 {_f(ms[0], '.0f')} / p99 {_f(ms[1], '.0f')})  "
                     f"scans {link.scans}  lost {link.lost}  reordered {link.reordered}",
                     BAD if stale or age is None else OK)
        dropped = 0 if tele.console is None else tele.console.dropped
        if dropped:
            t.append(f"\nconsole dropped {dropped} updates", WARN)
        return t

    @staticmethod
    def _link_text(link: frame.LinkHealth, v: frame.Vehicle, flown: bool = True) -> Text:
        """The link's line and, when the vehicle names one, the autopilot's. With no
        vehicle ``flown`` the link is down by choice: yellow, not red."""
        t = Text()
        fine = link.up and link.vehicle_alive and link.control == "granted"
        style = OK if fine else BAD if flown else WARN
        t.append(f"link {'up' if link.up else 'DOWN'}  vehicle "
                 f"{'alive' if link.vehicle_alive else 'GONE'}  control {link.control}  "
                 f"round trip p50 {_f(link.rtt_ms_p50, '.0f')} / "
                 f"p99 {_f(link.rtt_ms_p99, '.0f')} ms\n",
                 WARN if fine and link.rtt_high else style)
        if v.autopilot:
            armed = {True: "armed", False: "disarmed"}.get(v.armed, "armed ?")
            flying = v.offboard and v.autopilot_alive
            t.append(f"autopilot {v.autopilot} {v.autopilot_mode or '—'}  {armed}  "
                     f"{'flies our set points' if flying else 'NOT flying our set points'}"
                     "\n", OK if flying else WARN)
        response = response_line(v)
        if response is not None:
            t.append(response + "\n", OK if v.response_identified else WARN)
        return t

    def _drain_messages(self) -> None:
        """New replies and master log lines into the log panel (the newest that fit)."""
        new = self.client.take_messages()
        if not new:
            return
        self.messages = (self.messages + new)[-LOG_KEPT:]
        log = self.panels["log"]
        log.update(log_text(self.messages, log.content_size.width))

    # -- the keys ---------------------------------------------------------------------------

    def action_mode(self) -> None:
        self.client.send({"cmd": "mode"})

    def action_tune(self, name: str, direction: int) -> None:
        self.client.send({"cmd": "tune", "name": name,
                          "factor": TUNE_STEP if direction > 0 else 1.0 / TUNE_STEP})

    def action_estop(self, engaged: bool) -> None:
        self.client.send({"cmd": "estop"} if engaged else {"cmd": "release"})

    def action_record(self) -> None:
        self.client.send({"cmd": "record"})

    def action_tare(self) -> None:
        self.client.send({"cmd": "tare"})

    def action_steer(self, axis: int, direction: int) -> None:
        if not self.hello.get("steer"):
            self.client.note(False, "no simulated hand here (haptic sim has one)")
            return
        ws = float(self.hello["workspace_radius_m"])
        target = np.zeros(3) if self.hand_target is None else self.hand_target.copy()
        target[axis] = float(np.clip(target[axis] + direction * ws / STEER_STEPS, -ws, ws))
        if self.hello["dims"] == 2:
            target[2] = 0.0
        self.hand_target = target
        self.client.send({"cmd": "steer", "target": target.tolist()})

    def action_centre_hand(self) -> None:
        if not self.hello.get("steer"):
            self.client.note(False, "no simulated hand here (haptic sim has one)")
            return
        self.hand_target = np.zeros(3)
        self.client.send({"cmd": "steer", "target": [0.0, 0.0, 0.0]})

    def action_select_step(self, step: int) -> None:
        self.client.send({"cmd": "select", "step": step})

    def action_select_index(self, index: int) -> None:
        self.client.send({"cmd": "select", "index": index})

    def action_select_none(self) -> None:
        self.client.send({"cmd": "select", "vehicle": None})

    def action_help(self) -> None:
        self.push_screen(HelpScreen())

    def action_quit_console(self) -> None:
        self.client.send({"cmd": "quit"})
        self.exit(None)


def run_console(argv: list[str], exit_with_master: bool = False) -> dict | None:
    """Start the master (``argv``, serving the console) as a child, run the console until the
    pilot quits (or, with ``exit_with_master``, the master's run ends); the master's run
    summary, or None."""
    client = ConsoleClient.spawn(argv)
    lower_priority()  # after starting the master, which keeps its own
    try:
        ConsoleApp(client, exit_with_master=exit_with_master).run()
    finally:
        client.close()
    if client.proc is not None and client.proc.returncode not in (0, None):
        tail = [line for line in client.log if line.strip()][-3:]
        from haptic.errors import UserError

        raise UserError("the master ended: " + (" / ".join(tail) or
                                                f"exit status {client.proc.returncode}"))
    return client.summary


def attach(rx_fd: int, tx_fd: int, seconds: float | None = None,
           headless: bool = False) -> None:
    """Run the console on a master that serves it on the given pipe descriptors (the
    ``loop`` benchmark's console), for ``seconds`` or until the pilot quits."""
    client = ConsoleClient(os.fdopen(rx_fd, "rb"), os.fdopen(tx_fd, "wb"))
    lower_priority()
    try:
        ConsoleApp(client, quit_after_s=seconds).run(headless=headless)
    finally:
        client.close()


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(prog="python -m haptic.console.app",
                                description="the console on a master's pipe descriptors")
    p.add_argument("rx_fd", type=int, help="descriptor the master's messages arrive on")
    p.add_argument("tx_fd", type=int, help="descriptor the commands go to")
    p.add_argument("--seconds", type=float, help="quit after this long")
    p.add_argument("--headless", action="store_true", help="render without a terminal")
    a = p.parse_args()
    attach(a.rx_fd, a.tx_fd, a.seconds, a.headless)
