"""The operator console's parts on their own: the non-blocking line pipes, the steered hand,
the dual-kind simulated joystick, the console's text pictures and the master's console server
against a real loop on a lockstep joystick (virtual CAN, fake clock, real os.pipe pairs).

Every pipe, bus and device a test opens is closed by it (the ``pipes`` and ``console``
fixtures); nothing sleeps: the lockstep joystick and the loop are stepped by hand.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from fuzz import fuzz
from hypothesis import given
from hypothesis import strategies as st
from rich.text import Text
from textual.binding import Binding

from ebsm.boundary import Boundary, build_boundary
from ebsm.geometry import ScanGrid
from ebsm.scan import Scan
from firmware_iface.can_protocol import Mode, Status
from firmware_iface.device import Device
from firmware_iface.lines import LineReader, LineWriter
from firmware_iface.params import DeviceParams
from firmware_iface.transports import device_from_params
from haptic import frame
from haptic.config import Config, defaults
from haptic.console import pipe as console_pipe
from haptic.console.app import (
    BANNERS,
    HELP_WIDTH,
    PASSIVITY_LEGEND,
    WAITING_TO_ENGAGE,
    WALL_TOO_STIFF,
    ConsoleApp,
    banner,
    help_text,
    passivity_text,
    response_line,
)
from haptic.console.draw import (
    SCAN_MARKS,
    WORKSPACE_MARKS,
    Canvas,
    legend,
    scan_legend,
    scan_panel,
    scan_view,
    workspace_legend,
    workspace_panel,
    workspace_view,
)
from haptic.console.keys import KEY_NAMES, KEYS, bindings, help_lines, key_for, markdown_table
from haptic.console.pipe import (
    PROTOCOL_VERSION,
    SLICES_PER_MESSAGE,
    ConsoleServer,
    decode_line,
)
from haptic.frame import ConsoleTelemetry, from_message
from haptic.loop import BoundaryMailbox, HapticLoop, LoopState, handover_note
from haptic.params import HapticParams
from haptic.passivity import SATURATED_J, SATURATION_SHOW_S
from haptic.session import MasterSession
from haptic.telemetry import snapshot
from sim_device.emulator import LockstepJoystick, lockstep_rig
from sim_device.hand import ForceScript, SteeredHand, TargetHand

DT = 1e-3
_CHANNELS = itertools.count()


def _channel() -> str:
    """A python-can virtual channel no other test in this process uses."""
    return f"console-parts-{os.getpid()}-{next(_CHANNELS)}"


class Pipes:
    """os.pipe pairs made by a test, each descriptor closed exactly once."""

    def __init__(self) -> None:
        self.open_fds: set[int] = set()

    def new(self) -> tuple[int, int]:
        r, w = os.pipe()
        self.open_fds |= {r, w}
        return r, w

    def close(self, fd: int) -> None:
        if fd in self.open_fds:
            self.open_fds.discard(fd)
            os.close(fd)

    def close_all(self) -> None:
        for fd in sorted(self.open_fds):
            self.close(fd)


@pytest.fixture
def pipes() -> Iterator[Pipes]:
    p = Pipes()
    yield p
    p.close_all()


# --- firmware_iface.lines ---------------------------------------------------------------


def test_reader_returns_nothing_before_anything_arrives(pipes: Pipes) -> None:
    r, _w = pipes.new()
    reader = LineReader(r)
    assert reader.lines() == []
    assert not reader.eof and reader.overlong == 0


def test_partial_line_waits_for_its_newline(pipes: Pipes) -> None:
    r, w = pipes.new()
    reader = LineReader(r)
    os.write(w, b"hel")
    assert reader.lines() == []
    os.write(w, b"lo")
    assert reader.lines() == []
    os.write(w, b"\nwor")
    assert reader.lines() == [b"hello"]
    os.write(w, b"ld\n")
    assert reader.lines() == [b"world"]
    assert not reader.eof


def test_several_lines_arrive_in_one_read(pipes: Pipes) -> None:
    r, w = pipes.new()
    reader = LineReader(r)
    os.write(w, b"one\ntwo\nthree\nfour")
    assert reader.lines() == [b"one", b"two", b"three"]
    os.write(w, b"\n")
    assert reader.lines() == [b"four"]


def test_eof_once_the_writer_closed_and_complete_lines_only(pipes: Pipes) -> None:
    r, w = pipes.new()
    reader = LineReader(r)
    os.write(w, b"last\nhalf a line")
    pipes.close(w)
    got: list[bytes] = []
    for _ in range(10):
        if reader.eof:
            break
        got += reader.lines()
    assert reader.eof
    assert got == [b"last"]
    assert reader.lines() == []


def test_overlong_line_in_one_read_is_discarded_and_counted(pipes: Pipes) -> None:
    r, w = pipes.new()
    reader = LineReader(r, max_line_bytes=16)
    os.write(w, b"x" * 40 + b"\nok\n" + b"y" * 16 + b"\n")
    assert reader.lines() == [b"ok", b"y" * 16]
    assert reader.overlong == 1


def test_overlong_partial_line_is_skipped_up_to_its_newline(pipes: Pipes) -> None:
    r, w = pipes.new()
    reader = LineReader(r, max_line_bytes=16)
    os.write(w, b"z" * 40)
    assert reader.lines() == []
    assert reader.overlong == 1
    os.write(w, b"its tail\nnext\nand more\n")
    assert reader.lines() == [b"next", b"and more"]
    assert reader.overlong == 1


def test_overlong_line_arriving_over_several_reads_is_counted_once(pipes: Pipes) -> None:
    # One line too long, arriving in three pieces: it is one overlong line.
    r, w = pipes.new()
    reader = LineReader(r, max_line_bytes=16)
    os.write(w, b"a" * 40)
    assert reader.lines() == []
    os.write(w, b"a" * 40)
    assert reader.lines() == []
    os.write(w, b"a\nok\n")
    assert reader.lines() == [b"ok"]
    assert reader.overlong == 1


def test_writer_writes_at_once_while_the_pipe_takes_it(pipes: Pipes) -> None:
    r, w = pipes.new()
    writer = LineWriter(w)
    reader = LineReader(r)
    assert writer.write(b"first")
    assert writer.write(b"second", droppable=False)
    assert writer.pending_bytes == 0 and writer.dropped == 0
    assert reader.lines() == [b"first", b"second"]


def test_writer_queues_on_a_full_pipe_drops_droppable_lines_and_flush_delivers_in_order(
    pipes: Pipes,
) -> None:
    r, w = pipes.new()
    writer = LineWriter(w, max_pending_bytes=1000)
    sent: list[bytes] = []
    for k in range(64):  # 64 KiB lines until the pipe is full (never blocks: non-blocking fd)
        line = bytes([ord("a") + k % 26]) * (65536 - 1)
        assert writer.write(line)
        sent.append(line)
        if writer.pending_bytes > 0:
            break
    assert writer.pending_bytes > writer.max_pending_bytes

    pending = writer.pending_bytes
    assert writer.write(b"telemetry 1") is False
    assert writer.write(b"telemetry 2", droppable=True) is False
    assert writer.dropped == 2 and writer.pending_bytes == pending
    assert writer.write(b"reply 1", droppable=False) is True
    assert writer.write(b"reply 2", droppable=False) is True
    assert writer.pending_bytes == pending + len(b"reply 1\n") + len(b"reply 2\n")
    assert not writer.broken

    reader = LineReader(r)
    expected = [*sent, b"reply 1", b"reply 2"]
    got: list[bytes] = []
    for _ in range(1000):
        got += reader.lines()
        writer.flush()
        if len(got) >= len(expected):
            break
    assert got == expected
    assert writer.pending_bytes == 0 and writer.dropped == 2

    assert writer.write(b"after the drain")  # droppable, but nothing waits: it goes out
    assert reader.lines() == [b"after the drain"]
    assert writer.dropped == 2


def test_writer_is_broken_once_the_reader_is_gone(pipes: Pipes) -> None:
    r, w = pipes.new()
    writer = LineWriter(w)
    pipes.close(r)
    writer.write(b"into the void", droppable=False)  # EPIPE (SIGPIPE is ignored by Python)
    assert writer.broken
    assert writer.pending_bytes == 0
    assert writer.write(b"again", droppable=False) is False
    assert writer.write(b"and again") is False
    writer.flush()
    assert writer.broken


# --- sim_device.hand.SteeredHand -----------------------------------------------------------


def test_steered_hand_is_off_until_it_gets_a_target() -> None:
    hand = SteeredHand()
    assert hand.target is None
    np.testing.assert_array_equal(hand.force(0.0, np.array([0.01, 0.0, 0.0]),
                                             np.array([0.1, 0.0, 0.0])), np.zeros(3))


def test_steered_hand_pulls_toward_its_target_like_a_spring_damper() -> None:
    hand = SteeredHand(stiffness_npm=200.0, damping_nspm=5.0)
    hand.apply(b"0.01 0 0")
    np.testing.assert_array_equal(hand.target, [0.01, 0.0, 0.0])
    x = np.array([0.002, 0.001, 0.0])
    v = np.array([0.1, 0.0, -0.2])
    # 200 (target - x) - 5 v
    np.testing.assert_allclose(hand.force(1.0, x, v), [1.6 - 0.5, -0.2, 1.0], atol=1e-12)
    np.testing.assert_allclose(hand.force(0.0, np.array([0.01, 0.0, 0.0]), np.zeros(3)),
                               np.zeros(3), atol=1e-12)
    hand.apply("-0.02 0.005 0.001")  # str lines too
    np.testing.assert_allclose(hand.force(0.0, np.zeros(3), np.zeros(3)),
                               [-4.0, 1.0, 0.2], atol=1e-12)
    assert hand.rejected == 0


def test_steered_hand_off_lets_go() -> None:
    hand = SteeredHand()
    hand.apply(b"0.01 0.01 0")
    hand.apply(b"off")
    assert hand.target is None
    np.testing.assert_array_equal(hand.force(0.0, np.array([0.02, 0.0, 0.0]),
                                             np.array([0.3, 0.1, 0.0])), np.zeros(3))
    assert hand.rejected == 0


@pytest.mark.parametrize("line", [
    b"", b"garbage", b"0.01 0", b"0.01 0 0 0", b"nan 0 0", b"0 inf 0", b"0 0 -inf",
    b"0.01,0,0", b"\xff\xfe 0 0", b"off now", b"OFF", "1 2",
])
def test_steered_hand_rejects_bad_lines_and_keeps_its_target(line: bytes | str) -> None:
    hand = SteeredHand()
    hand.apply(b"0.01 0.02 0.0")
    hand.apply(line)
    assert hand.rejected == 1
    np.testing.assert_array_equal(hand.target, [0.01, 0.02, 0.0])


def test_steered_hand_rejects_a_bad_line_while_off_and_stays_off() -> None:
    hand = SteeredHand()
    hand.apply(b"nan nan nan")
    assert hand.rejected == 1 and hand.target is None


def test_steered_hand_scales_a_target_beyond_its_reach_to_it() -> None:
    hand = SteeredHand(reach_m=0.05)
    hand.apply(b"0.3 0.4 0")  # 0.5 m away, along (0.6, 0.8, 0)
    np.testing.assert_allclose(hand.target, [0.03, 0.04, 0.0], atol=1e-15)
    assert np.linalg.norm(hand.target) == pytest.approx(0.05)
    hand.apply(b"0.01 -0.02 0.03")  # within reach: as given
    np.testing.assert_array_equal(hand.target, [0.01, -0.02, 0.03])
    assert hand.rejected == 0


# --- sim_device.joystick: the dual kind ----------------------------------------------------


@dataclasses.dataclass
class DualRig:
    """A dual-kind lockstep joystick and the master's device on one virtual bus, fake clock."""

    joystick: LockstepJoystick
    device: Device
    now: list[float]

    def drive(self, mode: Mode, values: tuple[float, float, float], ticks: int) -> None:
        """Step the joystick, poll the device and command it, ``ticks`` times."""
        for _ in range(ticks):
            self.now[0] += DT
            self.joystick.tick(DT)
            self.device.poll(self.now[0])
            self.device.send(mode, values)


@pytest.fixture
def dual_rig() -> Iterator:
    opened: list[DualRig] = []

    def make(hand) -> DualRig:
        channel = _channel()
        params = DeviceParams(transport="can", interface="virtual", channel=channel, kind="dual")
        now = [0.0]
        joystick = LockstepJoystick(channel, params, hand=hand, wire="virtual")
        joystick.open()
        device = device_from_params(params, clock=lambda: now[0])
        rig = DualRig(joystick, device, now)
        opened.append(rig)
        device.open()
        return rig

    yield make
    for rig in opened:
        rig.device.close()
        rig.joystick.close()


def test_dual_joystick_acts_as_the_commands_ask_and_always_senses_the_hand(dual_rig) -> None:
    k_hand = 200.0
    target = np.array([0.02, 0.01, 0.0])
    rig = dual_rig(TargetHand([[0.0, *target]], stiffness_npm=k_hand, damping_nspm=5.0))
    fw, device = rig.joystick.firmware, rig.device
    assert fw.dual and device.spec.kind == "dual"

    # Position commands: an admittance device (PD tracking the reference, motors on).
    ref = np.array([0.01, 0.0, 0.0])
    rig.drive(Mode.POSITION, tuple(ref), 400)
    state = device.state
    assert state is not None and device.ok
    assert fw.motors_on and fw.admittance and state.engaged
    assert state.status & Status.ADMITTANCE and state.status & Status.MOTORS_ON
    kp = fw.params.position_kp
    x_eq = (kp * ref + k_hand * target) / (kp + k_hand)  # PD against the hand's spring
    np.testing.assert_allclose(fw.position_m, x_eq, atol=2e-5)
    np.testing.assert_allclose(state.position_m, x_eq, atol=5e-5)
    hand_f = k_hand * (target - x_eq)
    assert np.linalg.norm(hand_f) > 1.0
    np.testing.assert_allclose(state.force_n, fw.hand_force_n, atol=0.05)
    np.testing.assert_allclose(state.force_n, hand_f, atol=0.05)

    # Force commands: an impedance device (the commanded force applied, motors on).
    command = np.array([0.5, 0.0, 0.0])
    rig.drive(Mode.FORCE, tuple(command), 400)
    state = device.state
    assert state is not None and device.ok
    assert fw.motors_on and not fw.admittance and state.engaged
    assert not state.status & Status.ADMITTANCE and state.status & Status.MOTORS_ON
    np.testing.assert_array_equal(fw.motor_force_n, command)
    x_eq = target + command / k_hand  # the motors' force against the hand's spring
    np.testing.assert_allclose(fw.position_m, x_eq, atol=2e-4)
    # ... and it still senses the hand (an impedance-kind device reads zero force)
    np.testing.assert_allclose(state.force_n, fw.hand_force_n, atol=0.05)
    np.testing.assert_allclose(state.force_n, -command, atol=0.05)

    # And back to position commands: admittance again.
    rig.drive(Mode.POSITION, (0.0, 0.0, 0.0), 300)
    state = device.state
    assert fw.motors_on and fw.admittance and state.status & Status.ADMITTANCE
    np.testing.assert_allclose(fw.position_m, k_hand * target / (kp + k_hand), atol=2e-5)


def test_dual_joystick_idle_turns_the_motors_off_but_keeps_sensing(dual_rig) -> None:
    rig = dual_rig(ForceScript([[0.0, 1.0, -0.5, 0.0]]))
    fw = rig.joystick.firmware
    rig.drive(Mode.FORCE, (0.2, 0.0, 0.0), 50)
    assert fw.motors_on
    rig.drive(Mode.IDLE, (0.0, 0.0, 0.0), 20)
    assert not fw.motors_on and not rig.device.state.engaged
    np.testing.assert_array_equal(fw.motor_force_n, np.zeros(3))
    np.testing.assert_allclose(rig.device.state.force_n, [1.0, -0.5, 0.0], atol=0.05)


# --- haptic.console.draw -------------------------------------------------------------------

COLS, ROWS = 61, 31
WORKSPACE_M = 0.075
N_BEARINGS = 72
BEARINGS = [5.0 * k for k in range(N_BEARINGS)]


def rows_of(text: Text) -> list[str]:
    lines = text.plain.split("\n")
    assert len(lines) == ROWS and all(len(line) == COLS for line in lines)
    return lines


def style_at(text: Text, row: int, col: int) -> str | None:
    """The style of one cell of a canvas' text (rows of ``COLS`` cells and a newline)."""
    offset = row * (COLS + 1) + col
    styles = [str(s.style) for s in text.spans if s.start <= offset < s.end]
    return styles[-1] if styles else None


def cell(half_m: float, right_m: float, up_m: float) -> tuple[int, int]:
    """The (row, col) a point (screen right, up; m) falls on, as the views' canvas maps it."""
    row, col = Canvas(COLS, ROWS, half_m).cells(np.array([right_m]), np.array([up_m]))
    assert row.size == 1
    return int(row[0]), int(col[0])


def outline(extent_m: list[float | None], radius_m: float = 0.05) -> dict:
    return {"shape": "halfspace", "k_s": 0.1, "n": len(extent_m), "bearing_deg": BEARINGS,
            "extent_m": extent_m, "radius_m": radius_m, "d_sf_m": 0.8, "v_max_mps": 0.5,
            "rows": 10, "rejected": 0, "nearest": {"lambda_m": None, "bearing": None,
                                                   "azimuth_rad": None}}


def telemetry(handle, proxy, v_star, top=None, side=None, scan=None) -> ConsoleTelemetry:
    """A console message as the console reads it (typed from the dict the pipe carries)."""
    return typed({"type": "telemetry",
                  "snapshot": {"t": 0.0,
                               "gains": {"k_s": 0.1, "stiffness": 1000.0, "damping": 2.0},
                               "handle_m": handle, "proxy_m": proxy, "v_star": v_star},
                  "outline": top, "side": side, "scan": scan, "recording": None,
                  "console": {"sent": 0, "dropped": 0, "rejected": 0}})


def typed(message: dict) -> ConsoleTelemetry:
    out = from_message(ConsoleTelemetry, message)
    assert out is not None
    return out


def test_workspace_view_from_above_puts_h_p_s_where_body_x_is_up_and_y_left() -> None:
    tel = telemetry(handle=[0.03, 0.01, 0.0], proxy=[-0.02, -0.025, 0.0], v_star=[0.0, 0.3, 0.0],
                    top=outline([0.04] * N_BEARINGS))
    text = workspace_view(tel, WORKSPACE_M, COLS, ROWS)
    grid = rows_of(text)
    half = WORKSPACE_M * 1.05
    mid_row, mid_col = (ROWS - 1) // 2, (COLS - 1) // 2

    h = cell(half, -0.01, 0.03)  # body (x, y) -> screen (right = -y, up = x)
    p = cell(half, 0.025, -0.02)
    s = cell(half, -0.03, 0.0)  # k_s v* = (0, 0.03): straight to the left
    assert len({h, p, s}) == 3
    assert grid[h[0]][h[1]] == "H" and style_at(text, *h) == "bold cyan"
    assert grid[p[0]][p[1]] == "P" and style_at(text, *p) == "bold magenta"
    assert grid[s[0]][s[1]] == "S" and style_at(text, *s) == "bold yellow"
    assert grid[mid_row][mid_col] == "+"
    # the directions themselves: forward is up, left is left
    assert h[0] < mid_row and h[1] < mid_col
    assert p[0] > mid_row and p[1] > mid_col
    assert s[0] == mid_row and s[1] < mid_col
    assert "".join(grid).count("H") == 1 and "".join(grid).count("S") == 1

    ahead, left = cell(half, 0.0, 0.04), cell(half, -0.04, 0.0)
    for r, c in (ahead, left):
        assert grid[r][c] == "•" and style_at(text, r, c) == "green"
    outline_styles = {style_at(text, r, c) for r in range(ROWS) for c in range(COLS)
                      if grid[r][c] == "•"}
    assert outline_styles == {"green"}
    assert "·" in text.plain  # the workspace edge and the boundary's radius


def test_workspace_view_draws_the_outline_red_when_an_extent_is_negative() -> None:
    extents: list[float | None] = [0.04] * N_BEARINGS
    extents[36] = -0.01  # behind: the origin is outside the E-DKB there
    extents[40] = None
    tel = telemetry(handle=[0.0, 0.0, 0.0], proxy=[0.0, 0.0, 0.0], v_star=[0.0, 0.0, 0.0],
                    top=outline(extents))
    text = workspace_view(tel, WORKSPACE_M, COLS, ROWS)
    grid = rows_of(text)
    r, c = cell(WORKSPACE_M * 1.05, 0.0, 0.04)
    assert grid[r][c] == "•" and style_at(text, r, c) == "bold red"
    styles = {style_at(text, r, c) for r in range(ROWS) for c in range(COLS)
              if grid[r][c] == "•"}
    assert styles == {"bold red"}


def test_workspace_view_without_outline_or_render_results_draws_the_rest() -> None:
    tel = typed({"snapshot": {"t": 0.0, "gains": {"k_s": 0.1}, "handle_m": None,
                              "proxy_m": None, "v_star": None}, "outline": None})
    text = workspace_view(tel, WORKSPACE_M, COLS, ROWS)
    plain = text.plain
    assert "+" in plain and "·" in plain
    assert not {"H", "P", "S", "•"} & set(plain)


def test_side_view_uses_body_x_right_and_z_up() -> None:
    side = {"n": N_BEARINGS, "bearing_deg": BEARINGS, "extent_m": [0.04] * N_BEARINGS,
            "radius_m": 0.05}
    tel = telemetry(handle=[0.02, 0.01, 0.03], proxy=[-0.02, 0.0, 0.01],
                    v_star=[0.2, 0.05, -0.1], top=outline([0.06] * N_BEARINGS), side=side)
    text = workspace_view(tel, WORKSPACE_M, COLS, ROWS, horizontal=False)
    grid = rows_of(text)
    half = WORKSPACE_M * 1.05
    mid_row, mid_col = (ROWS - 1) // 2, (COLS - 1) // 2
    h, p, s = cell(half, 0.02, 0.03), cell(half, -0.02, 0.01), cell(half, 0.02, -0.01)
    assert grid[h[0]][h[1]] == "H" and h[0] < mid_row and h[1] > mid_col
    assert grid[p[0]][p[1]] == "P" and p[0] < mid_row and p[1] < mid_col
    assert grid[s[0]][s[1]] == "S" and s[0] > mid_row and s[1] > mid_col
    # the side outline (not the one from above): bearing 0 is body x (right), 90 body z (up)
    for r, c in (cell(half, 0.04, 0.0), cell(half, 0.0, 0.04), cell(half, -0.04, 0.0)):
        assert grid[r][c] == "•" and style_at(text, r, c) == "green"
    r, c = cell(half, 0.06, 0.0)
    assert grid[r][c] != "•"


def test_scan_view_marks_the_nearest_return_and_draws_the_d_sf_circle() -> None:
    d_sf = 0.8
    # ranges small enough that the scale is the minimum, 2.5 d_sf
    scan = {"azimuth_rad": [0.0, math.pi / 2, math.pi, -math.pi / 2],
            "range_m": [1.5, 1.0, 1.6, 1.7]}
    tel = telemetry(handle=None, proxy=None, v_star=[0.3, 0.0, 0.0], scan=scan)
    text = scan_view(tel, d_sf, COLS, ROWS)
    grid = rows_of(text)
    half = 2.5 * d_sf
    mid_row, mid_col = (ROWS - 1) // 2, (COLS - 1) // 2

    x = cell(half, -1.0, 0.0)  # the nearest, 1.0 m at +90 degrees: to the left
    assert grid[x[0]][x[1]] == "X" and style_at(text, *x) == "bold red"
    assert x[0] == mid_row and x[1] < mid_col
    assert text.plain.count("X") == 1
    for right, up in ((0.0, 1.5), (0.0, -1.6), (1.7, 0.0)):  # the other returns
        r, c = cell(half, right, up)
        assert grid[r][c] == "•"
    for right, up in ((0.0, d_sf), (d_sf, 0.0), (-d_sf, 0.0), (0.0, -d_sf)):
        r, c = cell(half, right, up)
        assert grid[r][c] == "o" and style_at(text, r, c) == "red"
    assert grid[mid_row][mid_col] == "^"
    r, c = cell(half, 0.0, 0.6 * d_sf)  # the set point's direction: ahead
    assert grid[r][c] == "∙"


def test_scan_view_scales_to_far_returns() -> None:
    d_sf = 0.8
    scan = {"azimuth_rad": [0.0, -math.pi / 2], "range_m": [5.0, 4.0]}
    text = scan_view(telemetry(None, None, None, scan=scan), d_sf, COLS, ROWS)
    grid = rows_of(text)
    half = max(2.5 * d_sf, min(float(np.percentile([5.0, 4.0], 90)) * 1.1, 12.0))
    x = cell(half, 4.0, 0.0)  # the nearest, 4 m at -90 degrees: to the right
    assert grid[x[0]][x[1]] == "X" and x[1] > (COLS - 1) // 2
    r, c = cell(half, 0.0, 5.0)
    assert grid[r][c] == "•"


def test_scan_view_without_a_scan_still_draws_the_circle_and_the_vehicle() -> None:
    text = scan_view(typed({"snapshot": None, "scan": None}), 0.8, COLS, ROWS)
    plain = text.plain
    assert "o" in plain and "^" in plain and "X" not in plain


def glyphs(text: Text) -> set[tuple[str, str | None]]:
    """Each (character, style) a text shows, blanks left out."""
    out = set()
    for i, ch in enumerate(text.plain):
        if not ch.isspace():
            styles = [str(s.style) for s in text.spans if s.start <= i < s.end]
            out.add((ch, styles[-1] if styles else None))
    return out


def legend_of(entries: list[Text]) -> Text:
    """A legend on one line."""
    return legend(entries, 1000)


def test_workspace_legend_names_every_glyph_drawn_in_its_colour() -> None:
    side = {"n": N_BEARINGS, "bearing_deg": BEARINGS, "extent_m": [0.04] * N_BEARINGS,
            "radius_m": 0.05}
    tel = telemetry(handle=[0.03, 0.01, 0.02], proxy=[-0.02, -0.025, -0.01],
                    v_star=[0.0, 0.3, 0.1], top=outline([0.04] * N_BEARINGS), side=side)
    for horizontal in (True, False):
        drawn = glyphs(workspace_view(tel, WORKSPACE_M, COLS, ROWS, horizontal))
        assert {"H", "P", "S", "+", "•", "·"} <= {ch for ch, _ in drawn}
        key = legend_of(workspace_legend(tel, horizontal, 0.5))
        assert drawn <= glyphs(key), drawn - glyphs(key)
        for mark in WORKSPACE_MARKS:
            assert f"{mark.char} {mark.meaning}" in key.plain


def test_workspace_legend_shows_the_e_dkb_red_when_it_is_drawn_red() -> None:
    extents: list[float | None] = [0.04] * N_BEARINGS
    extents[36] = -0.01
    tel = telemetry(handle=[0.0, 0.0, 0.0], proxy=[0.0, 0.0, 0.0], v_star=[0.0, 0.0, 0.0],
                    top=outline(extents))
    drawn = glyphs(workspace_view(tel, WORKSPACE_M, COLS, ROWS))
    key = legend_of(workspace_legend(tel))
    assert ("•", "bold red") in drawn and ("•", "green") not in drawn
    assert drawn <= glyphs(key)
    assert ("•", "green") not in glyphs(key) and "inside d_sf" in key.plain


def test_workspace_legend_gives_k_s_and_v_max_with_their_units() -> None:
    tel = telemetry(handle=None, proxy=None, v_star=None)
    assert "k_s = 0.1 m/(m/s)" in legend_of(workspace_legend(tel, v_max_mps=0.5)).plain
    assert "v_max = 0.50 m/s" in legend_of(workspace_legend(tel, v_max_mps=0.5)).plain
    assert "v_max = —" in legend_of(workspace_legend(tel)).plain  # an older master's hello
    bare = typed({"snapshot": None, "outline": None})
    assert "k_s = —" in legend_of(workspace_legend(bare)).plain


def test_scan_legend_names_every_glyph_drawn_and_the_d_sf_radius() -> None:
    scan = {"azimuth_rad": [0.0, math.pi / 2, math.pi], "range_m": [1.5, 1.0, 1.6]}
    tel = telemetry(handle=None, proxy=None, v_star=[0.3, 0.1, 0.0], scan=scan)
    drawn = glyphs(scan_view(tel, 0.8, COLS, ROWS))
    assert {"^", "•", "X", "∙", "o"} <= {ch for ch, _ in drawn}
    key = legend_of(scan_legend(0.8))
    assert drawn <= glyphs(key), drawn - glyphs(key)
    assert "o d_sf = 0.80 m" in key.plain
    for mark in SCAN_MARKS:
        assert f"{mark.char} {mark.meaning}" in key.plain


def test_legend_wraps_between_entries_within_the_columns() -> None:
    entries = [Text("a" * 10), Text("b" * 10), Text("c" * 30), Text("d" * 3)]
    assert legend(entries, 22).plain.split("\n") == ["a" * 10 + "  " + "b" * 10, "c" * 30,
                                                      "d" * 3]
    assert legend(entries, 1000).plain.count("\n") == 0


@pytest.mark.parametrize("cols", [COLS, 30])
def test_panels_are_the_drawing_over_its_legend_in_the_cells_given(cols: int) -> None:
    tel = telemetry(handle=[0.01, 0.0, 0.0], proxy=[0.0, 0.0, 0.0], v_star=[0.2, 0.0, 0.0],
                    top=outline([0.04] * N_BEARINGS),
                    scan={"azimuth_rad": [0.0], "range_m": [1.5]})
    for panel, key in ((workspace_panel(tel, WORKSPACE_M, cols, ROWS, True, 0.5),
                        legend(workspace_legend(tel, True, 0.5), cols)),
                       (scan_panel(tel, 0.8, cols, ROWS), legend(scan_legend(0.8), cols))):
        lines = panel.plain.split("\n")
        drawing = lines[:ROWS - len(key.plain.split("\n"))]
        assert len(lines) == ROWS and all(len(line) <= cols for line in lines)
        assert all(len(line) == cols for line in drawing) and len(drawing) >= ROWS // 2
        assert panel.plain.endswith("\n" + key.plain)


# --- haptic.console.keys ----------------------------------------------------------------

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_key_table() -> str:
    """The README's key table: from its header row to the first line that is not a row."""
    lines = README.read_text(encoding="utf-8").splitlines(keepends=True)
    start = lines.index("| key | does |\n")
    end = next(i for i in range(start, len(lines)) if not lines[i].startswith("|"))
    return "".join(lines[start:end])


def test_readme_key_table_is_current() -> None:
    assert readme_key_table() == markdown_table(), (
        "README.md's key table is out of date with haptic/console/keys.py; regenerate it with "
        "`python3 -m haptic.console.keys` and paste it over the table"
    )


def test_module_prints_the_key_table() -> None:
    out = subprocess.run([sys.executable, "-m", "haptic.console.keys"], capture_output=True,
                         text=True, check=True, timeout=60).stdout
    assert out == markdown_table()


def test_bindings_are_the_key_table_and_every_action_exists() -> None:
    keys = [key for row in KEYS for key in row.keys]
    assert bindings() == ConsoleApp.BINDINGS
    assert [b.key for b in bindings()] == [k.name for k in keys]
    assert len({k.name for k in keys}) == len(keys)
    for key in keys:
        assert callable(getattr(ConsoleApp, "action_" + key.action.split("(")[0]))
    shown = [b.key for b in bindings() if b.show]
    assert shown == ["m", "k", "K", "S", "D", "space", "u", "r", "question_mark", "q"]
    assert [b.key for b in bindings() if b.priority] == ["ctrl+c", "ctrl+q"]


def test_help_text_lists_every_binding_key_and_row() -> None:
    text = help_text()
    plain = text.plain
    inside_runs = {k.name for row in KEYS if row.run for k in row.keys[1:-1]}
    for binding in ConsoleApp.BINDINGS:
        assert isinstance(binding, Binding)
        if binding.key not in inside_runs:  # a run of keys is written first … last: 1 … 9
            assert KEY_NAMES.get(binding.key, binding.key) in plain, binding.key
    for shown in ("?", "space", "↑", "PgUp", "ctrl+c", "k / K", "] / [", "1 … 9"):
        assert shown in plain
    lines = help_lines(HELP_WIDTH).plain.split("\n")
    for row in KEYS:
        assert any(line.startswith(row.shown_as + " ") for line in lines), row.shown_as
    assert all(len(line) <= HELP_WIDTH and line == line.rstrip() for line in lines)
    assert "`" not in plain  # code spans are shown bold, not in backticks
    assert "param_ramp_s" in plain and "bold" in {str(s.style) for s in text.spans}


def test_key_for_names_the_key_of_an_action() -> None:
    assert key_for("tune('stiffness', -1)") == "s"
    assert key_for("quit_console") == "q" and key_for("help") == "?"
    assert "(s, or [haptic] stiffness)" in WALL_TOO_STIFF


def test_markdown_table_has_one_row_per_key_row_with_code_keys() -> None:
    rows = markdown_table().splitlines()
    assert rows[:2] == ["| key | does |", "|---|---|"]
    assert len(rows) == 2 + len(KEYS)
    assert "| `k` / `K` | `k_s` down / up by 10 %" in markdown_table()
    assert "| `q` / `ctrl+c` / `ctrl+q` | quit" in markdown_table()


# --- haptic.console.pipe.ConsoleServer ----------------------------------------------------


@pytest.fixture(scope="module")
def scene() -> Boundary:
    """bench/loop_bench.py's scene: a 1081-beam 270-degree scan, a wall 1.2 m ahead and a post
    to the left, as a boundary under the default EBSM parameters."""
    grid = ScanGrid.from_fov(270.0, 1081)
    c = np.cos(grid.azimuth_rad)
    r = np.where(c > 1e-9, 1.2 / np.where(c > 1e-9, c, 1.0), np.inf)
    r[int(np.argmin(np.abs(grid.azimuth_rad - 1.2)))] = 0.9
    return build_boundary(Scan(grid, r[None, :], 0.05, 30.0), defaults().ebsm)


@dataclasses.dataclass
class Console:
    """A ConsoleServer over a real loop on a lockstep dual joystick, and the console's ends
    of its two pipes (``cmd_w`` written by the test, ``tel`` reading what the master sends)."""

    cfg: Config
    loop: HapticLoop
    joystick: LockstepJoystick
    device: Device
    mailbox: BoundaryMailbox
    boundary: Boundary
    now: list[float]
    server: ConsoleServer
    cmd_w: int
    tel: LineReader
    pipes: Pipes

    def ticks(self, n: int) -> None:
        """Publish the scene, step the joystick, then the loop, ``n`` times."""
        for _ in range(n):
            self.now[0] += DT
            self.mailbox.publish(self.boundary, self.now[0])
            self.joystick.tick(DT)
            self.loop.tick(self.now[0])

    def send(self, cmd: dict | bytes) -> None:
        line = cmd if isinstance(cmd, bytes) else json.dumps(cmd).encode()
        os.write(self.cmd_w, line + b"\n")

    def received(self) -> list[dict]:
        """The messages that have arrived (the pipe drained, the writer flushed)."""
        out = []
        for _ in range(10_000):
            lines = self.tel.lines(1 << 20)
            self.server.writer.flush()
            if not lines and self.server.writer.pending_bytes == 0:
                extra = self.tel.lines(1 << 20)
                if not extra:
                    break
                lines = extra
            out += [decode_line(line) for line in lines]
        return out

    def replies(self) -> list[dict]:
        return [m for m in self.received() if m["type"] == "reply"]

    def command(self, cmd: dict | bytes) -> dict:
        """Send one command, give the server one slice; its one reply."""
        self.send(cmd)
        self.server.service()
        replies = self.replies()
        assert len(replies) == 1, replies
        return replies[0]


@pytest.fixture
def console(pipes: Pipes, scene: Boundary, tmp_path: Path,
            monkeypatch: pytest.MonkeyPatch) -> Iterator[Console]:
    monkeypatch.chdir(tmp_path)  # the record key writes recordings/ in the current directory
    cfg = defaults()
    assert cfg.device_params.spec.kind == "dual"  # the simulated joystick: either mode
    channel = _channel()
    params = DeviceParams(transport="can", interface="virtual", channel=channel, kind="dual")
    now = [0.0]
    hand = ForceScript([[0.0, 0.0, 0.0, 0.0], [0.3, 2.0, 0.0, 0.0]])  # hands off, then push
    joystick = LockstepJoystick(channel, params, hand=hand, wire="virtual")
    joystick.open()
    device = device_from_params(params, clock=lambda: now[0])
    device.open()
    try:
        mailbox = BoundaryMailbox()
        loop = HapticLoop(cfg.haptic, cfg.ebsm, device, mailbox, dims=2, clock=lambda: now[0])
        cmd_r, cmd_w = pipes.new()
        tel_r, tel_w = pipes.new()
        session = MasterSession(cfg, loop, None)
        server = ConsoleServer(loop, cmd_r, tel_w, session.console_actions(), session.hello())
        yield Console(cfg, loop, joystick, device, mailbox, scene, now, server, cmd_w,
                      LineReader(tel_r), pipes)
        session.recording.stop()  # a recording a command started ends with its writer
    finally:
        device.close()
        joystick.close()


def test_hello_comes_first_then_a_telemetry_message_built_in_stages(console: Console) -> None:
    console.ticks(50)
    first = console.received()
    assert len(first) == 1
    hello = first[0]
    assert hello["type"] == "hello" and hello["version"] == PROTOCOL_VERSION
    assert hello["device_kind"] == "dual" and hello["dims"] == 2 and hello["steer"] is False

    calls = 0
    got: list[dict] = []
    while not got and calls < 20:
        console.server.service()
        calls += 1
        got = console.received()
    assert calls > 1  # not built in one slice
    assert [m["type"] for m in got] == ["telemetry"]
    tel = got[0]
    # the message is the console's frame class, every field of it and nothing else
    assert list(tel)[1:] == [f.name for f in dataclasses.fields(ConsoleTelemetry)]
    assert frame.as_message(typed(tel)) == {k: v for k, v in tel.items() if k != "type"}
    snap = tel["snapshot"]
    assert snap["state"] == "ok" and snap["mode"] == "admittance"
    assert snap["gains"]["k_s"] == pytest.approx(0.1)
    assert snap["t"] == pytest.approx(console.now[0])
    assert snap["device"]["connected"] and snap["device"]["ok"]
    assert tel["outline"]["n"] == len(tel["outline"]["extent_m"]) == 72
    assert tel["outline"]["radius_m"] == pytest.approx(0.1 * console.cfg.ebsm.v_max)
    assert tel["outline"]["nearest"]["lambda_m"] is not None
    assert len(tel["scan"]["azimuth_rad"]) == len(tel["scan"]["range_m"]) > 0
    assert min(tel["scan"]["range_m"]) < 1.0  # the post, 0.9 m away
    assert tel["side"] is None  # 2-D
    assert tel["recording"] is None
    assert tel["console"] == {"sent": 0, "dropped": 0, "rejected": 0, "failed": 0}
    assert console.server.sent == 1

    for _ in range(20):  # not due again until a period has passed on the loop's clock
        console.server.service()
    assert console.received() == []
    console.now[0] += console.server.period_s
    for _ in range(SLICES_PER_MESSAGE):
        console.server.service()
    again = console.received()
    assert [m["type"] for m in again] == ["telemetry"]
    assert again[0]["console"]["sent"] == 1


def test_tune_raises_the_target_by_the_factor(console: Console) -> None:
    console.ticks(10)
    console.received()
    before = console.loop.tunables.target("k_s")
    reply = console.command({"cmd": "tune", "name": "k_s", "factor": 1.1})
    assert reply["ok"] is True and "k_s" in reply["text"]
    assert console.loop.tunables.target("k_s") == pytest.approx(before * 1.1)
    reply = console.command({"cmd": "tune", "name": "damping", "value": 3.0})
    assert reply["ok"] is True
    assert console.loop.tunables.target("damping") == pytest.approx(3.0)
    assert console.server.rejected == 0


def test_tune_beyond_the_device_limits_is_refused_and_changes_nothing(console: Console) -> None:
    console.received()
    before = console.loop.tunables.target("k_s")
    reply = console.command({"cmd": "tune", "name": "k_s", "value": 10})
    assert reply["ok"] is False
    limit = console.cfg.device_params.spec.workspace_radius_m / console.cfg.ebsm.v_max
    assert "k_s must be <=" in reply["text"] and f"{limit:g}" in reply["text"]
    assert console.loop.tunables.target("k_s") == before
    reply = console.command({"cmd": "tune", "name": "stiffness", "factor": 100.0})
    assert reply["ok"] is False and "stiffness must be <=" in reply["text"]
    assert console.loop.tunables.target("stiffness") == console.cfg.haptic.stiffness
    assert console.server.rejected == 2


def test_estop_zeroes_the_set_point_and_release_recovers(console: Console) -> None:
    console.ticks(700)  # tare and engage hands-off, then the hand pushes ahead
    loop = console.loop
    assert loop.state is LoopState.OK
    assert np.linalg.norm(loop.setpoint.v_star) > 0.05
    console.received()

    reply = console.command({"cmd": "estop", "engaged": True})
    assert reply["ok"] is True and "E-STOP" in reply["text"]
    console.ticks(5)
    assert loop.state is LoopState.ESTOP
    assert loop.setpoint.state is LoopState.ESTOP
    np.testing.assert_array_equal(loop.setpoint.v_star, np.zeros(3))
    assert not console.joystick.firmware.motors_on  # forces off

    # Released while the hand still holds the stick ahead: the set point stays zero (it
    # must not jump to full speed) until the stick is back at centre.
    reply = console.command({"cmd": "release"})
    assert reply["ok"] is True and "centre the stick" in reply["text"]
    console.ticks(200)
    assert loop.state is LoopState.ESTOP and loop.release_pending
    np.testing.assert_array_equal(loop.setpoint.v_star, np.zeros(3))
    console.joystick.firmware.hand = TargetHand([[0.0, 0.0, 0.0, 0.0]])  # back to centre
    for _ in range(300):
        console.ticks(10)
        if loop.state is not LoopState.ESTOP:
            break
    assert loop.state is LoopState.OK and not loop.release_pending
    assert np.linalg.norm(console.device.state.position_m) <= 0.1 * 0.1 * loop.ebsm.v_max
    assert console.command({"cmd": "release"})["text"] == "not in e-stop"


def test_mode_switches_the_loop_between_admittance_and_impedance(console: Console) -> None:
    console.ticks(50)
    console.received()
    fw = console.joystick.firmware
    assert console.loop.mode == "admittance" and fw.admittance
    reply = console.command({"cmd": "mode"})
    assert reply["ok"] is True and "impedance" in reply["text"]
    assert console.loop.mode == "impedance"
    console.ticks(100)
    assert not fw.admittance and fw.mode == Mode.FORCE  # the dual joystick follows
    reply = console.command({"cmd": "mode"})
    assert reply["ok"] is True and console.loop.mode == "admittance"
    console.ticks(100)
    assert fw.admittance and fw.mode == Mode.POSITION
    reply = console.command({"cmd": "mode", "value": "telepathy"})
    assert reply["ok"] is False and console.loop.mode == "admittance"


@pytest.mark.parametrize("line", [
    b"not json",
    b"{\"cmd\": ",
    b"[1, 2]",
    b"\"tune\"",
    b"\xff\xfe",
    b'{"cmd": "fly"}',
    b'{"no": "cmd"}',
    b'{"cmd": "tune"}',
    b'{"cmd": "tune", "name": "gain", "value": 1}',
    b'{"cmd": "tune", "name": "k_s", "factor": "more"}',
    b'{"cmd": "tune", "name": "k_s", "factor": {}}',
], ids=lambda line: line.decode(errors="replace")[:40])
def test_bad_lines_get_an_ok_false_reply_and_the_server_goes_on(console: Console,
                                                                line: bytes) -> None:
    console.received()
    targets = {k: console.loop.tunables.target(k) for k in ("k_s", "stiffness", "damping")}
    reply = console.command(line)
    assert reply["ok"] is False and reply["text"]
    assert console.server.rejected == 1
    assert {k: console.loop.tunables.target(k) for k in targets} == targets
    reply = console.command({"cmd": "ready"})
    assert reply == {"type": "reply", "ok": True, "text": "console ready"}
    assert console.server.rejected == 1


@pytest.mark.parametrize("line", [
    b'{"cmd": "tune", "name": "k_s", "value": 1' + b"0" * 400 + b"}",  # OverflowError
    b"[" * 2000,  # RecursionError
], ids=["huge-int", "deep-nesting"])
def test_any_bad_line_gets_an_ok_false_reply_instead_of_raising(console: Console,
                                                                line: bytes) -> None:
    console.received()
    console.send(line)
    try:
        console.server.service()
    except Exception as exc:
        pytest.fail(f"service() raised {exc!r} on a bad command line")
    replies = console.replies()
    assert len(replies) == 1 and replies[0]["ok"] is False
    assert console.server.rejected == 1


def test_steer_without_a_steered_hand_is_refused(console: Console) -> None:
    console.received()
    reply = console.command({"cmd": "steer", "target": [0.01, 0.0, 0.0]})
    assert reply["ok"] is False and "steer" in reply["text"]
    reply = console.command({"cmd": "steer", "target": None})
    assert reply["ok"] is False
    assert console.server.rejected == 2


def test_every_command_of_a_burst_is_carried_out(console: Console) -> None:
    # Six commands arriving together (one read): some may wait for later slices, none may be
    # lost without a reply.
    console.received()
    os.write(console.cmd_w, b'{"cmd": "ready"}\n' * 6)
    for _ in range(10):
        console.server.service()
    replies = console.replies()
    assert [r["text"] for r in replies] == ["console ready"] * 6


def test_the_console_closing_its_pipe_quits_the_run(console: Console) -> None:
    console.ticks(10)
    console.server.service()
    console.pipes.close(console.cmd_w)  # EOF on the master's command pipe
    console.server.service()
    assert console.server.reader.eof
    t0 = time.monotonic()
    console.loop.run(duration_s=5.0)  # stop was asked for: returns at once
    assert time.monotonic() - t0 < 1.0
    assert console.loop.counters.ticks == 10


def test_quit_command_stops_the_loop(console: Console) -> None:
    console.received()
    reply = console.command({"cmd": "quit"})
    assert reply["ok"] is True
    t0 = time.monotonic()
    console.loop.run(duration_s=5.0)
    assert time.monotonic() - t0 < 1.0


def test_a_console_that_stops_reading_loses_telemetry_but_never_replies(
    console: Console,
) -> None:
    server = console.server
    console.ticks(10)
    for _ in range(2000):  # the console reads nothing: the pipe fills, then the queue
        console.now[0] += server.period_s
        for _ in range(SLICES_PER_MESSAGE):
            server.service()
        if server.writer.dropped >= 3:
            break
    dropped = server.writer.dropped
    assert dropped >= 3
    assert server.writer.pending_bytes > server.writer.max_pending_bytes

    for _ in range(3):  # commands still get replies, queued behind the telemetry
        console.send({"cmd": "ready"})
        server.service()
    console.send({"cmd": "tune", "name": "k_s", "value": 10})
    server.service()
    assert server.writer.dropped == dropped

    messages = console.received()
    assert messages[0]["type"] == "hello"
    replies = [m for m in messages if m["type"] == "reply"]
    assert [r["ok"] for r in replies] == [True, True, True, False]
    assert sum(m["type"] == "telemetry" for m in messages) == server.sent
    assert server.writer.pending_bytes == 0

    console.now[0] += server.period_s  # once read again, telemetry flows and tells the drops
    for _ in range(SLICES_PER_MESSAGE):
        server.service()
    latest = [m for m in console.received() if m["type"] == "telemetry"]
    assert len(latest) == 1
    assert latest[0]["console"]["dropped"] == dropped
    assert latest[0]["console"]["rejected"] == 1


def test_a_mode_switch_keeps_the_force_sensors_zero_and_takes_no_new_tare(
    console: Console,
) -> None:
    """The startup tare (hands off) is kept through impedance and back; the switch takes no
    tare of its own (the pilot may be pushing), and tare is refused in impedance."""
    console.ticks(50)
    loop = console.loop
    zero = loop.tare_n
    console.received()
    assert console.command({"cmd": "mode"})["ok"] and loop.mode == "impedance"
    refused = console.command({"cmd": "tare"})
    assert refused["ok"] is False and "admittance" in refused["text"]
    console.ticks(400)  # the hand pushes 2 N from 0.3 s on
    assert console.command({"cmd": "mode"})["ok"] and loop.mode == "admittance"
    console.ticks(5)
    np.testing.assert_array_equal(loop.tare_n, zero)
    np.testing.assert_array_equal(loop.renderer.tare_n, zero)
    again = console.command({"cmd": "mode", "value": "admittance"})
    assert again["ok"] is True and "already" in again["text"]
    renderer = loop.renderer
    console.ticks(5)
    assert loop.renderer is renderer  # no reset: the same renderer goes on


def test_tunables_are_checked_as_they_will_settle_not_as_they_stand(console: Console) -> None:
    """Two quick tunes inside one ramp are checked together: the second is validated with the
    first one's target, not with the value still ramping."""
    loop = console.loop
    console.ticks(10)
    console.received()
    k_max = 0.075 / loop.ebsm.v_max  # the workspace's limit on k_s
    first = console.command({"cmd": "tune", "name": "k_s", "value": 0.95 * k_max})
    assert first["ok"] is True
    assert loop.tunables.gains().k_s < 0.95 * k_max  # still ramping
    assert loop.tunables.target("k_s") == pytest.approx(0.95 * k_max)
    second = console.command({"cmd": "tune", "name": "k_s", "factor": 1.1})
    assert second["ok"] is False and "k_s must be <=" in second["text"]
    assert loop.tunables.target("k_s") == pytest.approx(0.95 * k_max)


@pytest.mark.parametrize("target", [[0.01], [0.01, 0.0, float("nan")], ["x", 0, 0]])
def test_a_bad_steer_target_is_refused_on_the_master(console: Console, target: list) -> None:
    sent: list = []
    console.server.actions.steer = lambda xyz: sent.append(xyz) or "ok"
    console.ticks(5)
    console.received()
    reply = console.command(json.dumps({"cmd": "steer", "target": target}).encode())
    assert reply["ok"] is False and not sent


def test_a_flood_of_commands_is_refused_beyond_the_backlog(console: Console) -> None:
    from haptic.console.pipe import COMMANDS_PER_SLICE, MAX_BACKLOG

    console.ticks(5)
    console.received()
    n = MAX_BACKLOG + 10
    console.send(b"".join(b'{"cmd": "ready"}\n' for _ in range(n)))
    for _ in range(n // COMMANDS_PER_SLICE + 2):
        console.server.service()
    replies = console.replies()
    assert len(replies) == n
    assert sum(r["ok"] for r in replies) == MAX_BACKLOG
    assert console.server.rejected == n - MAX_BACKLOG


def test_a_message_due_starts_from_parts_offered_while_they_are_fresh(
    console: Console,
) -> None:
    """While recording, the console sends the recorder's snapshot, outline and scan rather
    than building them again; stale offered parts are not used."""
    console.ticks(5)
    console.received()
    now = console.loop.clock()
    offered = {"t": now, "snapshot": {"t": now, "offered": True}, "boundary": None,
               "outline": {"offered": True}, "scan": {"offered": True}}
    console.server.offer(offered)
    for _ in range(3):  # side, then encode and write: nothing else left to build
        console.server.service()
    telemetry = [m for m in console.received() if m["type"] == "telemetry"]
    assert len(telemetry) == 1
    assert telemetry[0]["snapshot"] == {"t": now, "offered": True}
    assert telemetry[0]["outline"] == {"offered": True} and telemetry[0]["side"] is None
    console.server.offer(offered)  # now older than a period when the next one is due
    console.now[0] += 2 * console.server.period_s
    for _ in range(8):
        console.server.service()
    telemetry = [m for m in console.received() if m["type"] == "telemetry"]
    assert len(telemetry) == 1 and "offered" not in telemetry[0]["snapshot"]


def test_an_estop_is_released_only_by_the_release_command(console: Console) -> None:
    console.ticks(50)
    console.received()
    assert console.command({"cmd": "estop"})["ok"] is True
    for bad in ({"cmd": "estop", "engaged": []}, {"cmd": "estop", "engaged": False},
                {"cmd": "estop", "engaged": 0}, {"cmd": "estop", "engaged": "false"}):
        reply = console.command(bad)
        assert reply["ok"] is False, bad
        assert console.loop.estopped
    reply = console.command({"cmd": "release"})
    assert reply["ok"] is True and "centre the stick" in reply["text"]
    assert console.server.rejected == 4


@pytest.mark.parametrize("target", [
    "123", [1e308, 0.0, 0.0], [0.01], [0.0, 0.0, 0.0, 0.0], [True, 0.0], [0.01, "0", 0.0],
    [math.nan, 0.0], [0.0, math.inf], {"x": 0.0}, 0.01, [0.2, 0.0, 0.0],
], ids=["string", "1e308", "one", "four", "bool", "str-item", "nan", "inf", "object", "scalar",
        "outside"])
def test_a_steer_target_is_2_or_3_finite_numbers_within_the_workspace(target: object) -> None:
    with pytest.raises(ValueError, match="steer: target"):
        console_pipe.target_m(target, 0.075)


def test_a_steer_target_of_two_numbers_has_z_zero() -> None:
    assert console_pipe.target_m([0.01, -0.075], 0.075) == [0.01, -0.075, 0.0]
    assert console_pipe.target_m([0, 0, 0.05], 0.075) == [0.0, 0.0, 0.05]


@pytest.mark.parametrize("cmd", [
    {"cmd": "tune", "name": "k_s", "value": "0.1"}, {"cmd": "tune", "name": "k_s", "value": True},
    {"cmd": "tune", "name": "k_s", "factor": [1.1]}, {"cmd": "tune", "name": 3, "factor": 1.1},
    {"cmd": "tune", "name": "k_s", "value": 1e400}, {"cmd": "mode", "value": 1},
], ids=["str-value", "bool-value", "list-factor", "int-name", "inf-value", "int-mode"])
def test_command_fields_are_typed_strictly(console: Console, cmd: dict) -> None:
    console.received()
    targets = {k: console.loop.tunables.target(k) for k in ("k_s", "stiffness", "damping")}
    mode = console.loop.mode
    reply = console.command(cmd)
    assert reply["ok"] is False and reply["text"]
    assert {k: console.loop.tunables.target(k) for k in targets} == targets
    assert console.loop.mode == mode


def test_an_implausible_k_s_from_the_console_is_refused_with_its_reason(console: Console) -> None:
    """The campaign's ``k_s = 1e-300`` (issue 13): the console's tune command goes through the
    one validation path and is refused with the declared bound; the target stays."""
    console.received()
    before = console.loop.tunables.target("k_s")
    reply = console.command({"cmd": "tune", "name": "k_s", "value": 1e-300})
    assert reply["ok"] is False and "[haptic] k_s must be >= 0.0001" in reply["text"]
    assert console.loop.tunables.target("k_s") == before


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=4),
    max_leaves=12)
COMMANDS = st.fixed_dictionaries(
    {"cmd": st.sampled_from(["mode", "tune", "estop", "record", "steer", "tare", "ready", "x"])},
    optional={"engaged": JSON_VALUES, "name": st.sampled_from(["k_s", "stiffness", "nope"])
              | JSON_VALUES, "value": JSON_VALUES, "factor": JSON_VALUES,
              "target": JSON_VALUES})


@pytest.mark.fuzz
@fuzz(300)
@given(cmd=COMMANDS)
def test_no_command_raises_or_releases_the_estop(console: Console, cmd: dict) -> None:
    console.received()
    console.loop.estop(True)
    console.send(json.dumps(cmd).encode())
    console.server.service()
    replies = console.replies()
    assert len(replies) == 1 and isinstance(replies[0]["ok"], bool)
    assert console.loop.estopped


@pytest.mark.parametrize(("state", "gain", "waiting"), [
    ("ok", 0.0, True), ("ok", 0.4, False), ("ok", None, False), ("stale_scan", 0.0, False),
])
def test_the_banner_says_when_forces_wait_for_a_free_handle(state: str, gain: float | None,
                                                            waiting: bool) -> None:
    # while the safe engage waits (a hand pushing at start), the loop is OK but nothing moves:
    # the banner says why and what to do
    text = banner(typed({"snapshot": {"t": 0.0, "state": state, "gain": gain}}))
    assert (WAITING_TO_ENGAGE in text.plain) is waiting
    assert text.plain.startswith(BANNERS[LoopState(state)][0])


def test_the_banner_names_the_vehicle_a_hand_over_waits_to_fly() -> None:
    # forces off after a hand-over: the banner says which vehicle, and what it waits for
    text = banner(typed({"snapshot": {"t": 0.0, "state": "handover", "gain": 0.0,
                                      "vehicle_name": "uav2", "scan_age_s": 0.01}}))
    assert text.plain.startswith(handover_note("uav2", have_boundary=True))
    assert WAITING_TO_ENGAGE not in text.plain
    unseen = banner(typed({"snapshot": {"t": 0.0, "state": "handover", "gain": 0.0,
                                        "vehicle_name": "uav2"}}))
    assert "waiting for uav2's first scan" in unseen.plain


@pytest.mark.parametrize(("autopilot", "flags", "words"), [
    ("ardupilot", {"no_attitude": True},
     "AUTOPILOT SENDS NO ATTITUDE (set points go out as zero): allow message-interval requests "
     "or set its stream rate (SRn_EXTRA1 / MAVn_EXTRA1, n its port)"),
    ("px4", {"no_ranges": True}, "AUTOPILOT SENDS NO RANGES (the vehicle hovers): allow "
     "message-interval requests or stream it on that link (mavlink stream -s DISTANCE_SENSOR "
     "in etc/extras.txt)"),
    ("ardupilot", {"setpoints_held": True},
     "AUTOPILOT FLIES ITSELF (on the ground, taking off or landing): set points held"),
])
def test_the_banner_says_what_the_autopilot_does_not_send_and_the_fix(
        autopilot: str, flags: dict, words: str) -> None:
    # the node's state flags (SPEC §9 Streams): never a silent zero
    vehicle = {"autopilot": autopilot, "guard": "free"} | flags
    text = banner(typed({"snapshot": {"t": 0.0, "state": "ok", "gain": 1.0,
                                      "vehicle": vehicle}}))
    assert words in text.plain
    quiet = banner(typed({"snapshot": {"t": 0.0, "state": "ok", "gain": 1.0,
                                       "vehicle": {"autopilot": autopilot}}}))
    assert "AUTOPILOT" not in quiet.plain


def test_the_health_panel_says_which_response_model_the_node_flies() -> None:
    # the prior until the autopilot's lag is identified (issue 29), then the identified one
    def vehicle(**fields: object) -> frame.Vehicle:
        v = typed({"snapshot": {"t": 0.0, "vehicle": {"autopilot": "px4"} | fields}})
        return v.snapshot.vehicle

    prior = response_line(vehicle(response_dead_s=0.4, response_tau_s=0.7))
    assert prior == "response: dead time 0.40 s, lag 0.70 s (the prior, until identified)"
    known = response_line(vehicle(response_dead_s=0.25, response_tau_s=0.33, response_fit=0.05,
                                  response_identified=True))
    assert known == "response: dead time 0.25 s, lag 0.33 s (identified, fit 0.05)"
    assert response_line(vehicle()) is None


# --- haptic.console.app: the passivity observer and controller -----------------------------

SATURATING = {"mode": "control", "energy_j": -2.5e-4, "min_energy_j": -8.3e-2,
              "damping_nspm": 2.0, "acted_ticks": 1532, "saturated_ticks": 1428, "ticks": 3000,
              "saturated": True}
"""A passivity frame of a wall too stiff for the device (as a Touch at 8000 N/m reports)."""


def impedance(passivity: dict | None, **snap: object) -> ConsoleTelemetry:
    """A console message of an impedance rendering with ``passivity`` (None: off)."""
    return typed({"snapshot": {"t": 0.0, "state": "ok", "gain": 1.0, "mode": "impedance",
                               "passivity": passivity} | snap})


def spans_over(text: Text, needle: str) -> set[str]:
    """The styles of the spans of ``text`` that cover the start of ``needle``."""
    start = text.plain.find(needle)
    assert start >= 0, f"{needle!r} not in {text.plain!r}"
    return {str(s.style) for s in text.spans if s.start <= start < s.end}


@pytest.mark.parametrize("saturated", [True, False, None])
def test_the_banner_says_the_wall_is_too_stiff_exactly_while_the_controller_saturates(
        saturated: bool | None) -> None:
    text = banner(impedance(SATURATING | {"saturated": saturated}))
    assert (WALL_TOO_STIFF in text.plain) is bool(saturated)
    assert text.plain.startswith("OK")
    if saturated:
        assert spans_over(text, "WALL TOO STIFF") == {"bold red"}
    assert WALL_TOO_STIFF not in banner(impedance(None)).plain  # passivity off
    assert WALL_TOO_STIFF not in banner(typed({"snapshot": {"t": 0.0, "state": "ok",
                                                            "mode": "admittance"}})).plain


def test_the_rendering_panel_shows_the_balance_the_damping_how_often_it_acted_and_a_key(
) -> None:
    snap = impedance(SATURATING).snapshot
    assert snap is not None
    text = passivity_text(snap)
    lines = text.plain.split("\n")
    assert lines[:3] == ["passivity control  E -0.250 mJ (min -83.000)",
                         "α 2.00 N s/m  acted 51.1 %  saturated 1428", PASSIVITY_LEGEND]
    assert "E: port energy balance, absorbed +" in PASSIVITY_LEGEND
    assert "α: passivity damping" in PASSIVITY_LEGEND
    assert "bold red" in spans_over(text, "α 2.00")  # red while saturated
    assert spans_over(text, PASSIVITY_LEGEND) == {"dim"}
    calm = impedance(SATURATING | {"saturated": False, "energy_j": 1e-5}).snapshot
    assert calm is not None
    calm_text = passivity_text(calm)
    assert "E +0.010 mJ" in calm_text.plain and not spans_over(calm_text, "α 2.00")
    blank = impedance({"mode": "observe", "ticks": 0}).snapshot
    assert blank is not None
    assert passivity_text(blank).plain.split("\n")[:2] == [
        "passivity observe  E — mJ (min —)", "α — N s/m  acted — %  saturated —"]
    off = impedance(None).snapshot
    assert off is not None and passivity_text(off).plain == "passivity off\n"
    admittance = typed({"snapshot": {"t": 0.0, "mode": "admittance"}}).snapshot
    assert admittance is not None and passivity_text(admittance).plain == ""


def test_the_rendering_panel_holds_the_passivity_lines() -> None:
    class Client:
        hello: ClassVar[dict] = {"dims": 2}

    app = ConsoleApp(Client())  # type: ignore[arg-type]
    snap = impedance(SATURATING, handle_m=[0.01, 0.0, 0.0], force_n=[3.3, 0.0, 0.0]).snapshot
    assert snap is not None
    plain = app.render_text(snap).plain
    assert passivity_text(snap).plain in plain
    assert plain.index("force 3.30 N") < plain.index("passivity control") < plain.index(
        "handle [")


TOUCH_PRESS_N = 2.0
TOUCH_PRESS_S = (0.3, 0.8)
"""The hand presses the Touch's handle into the wall with 2 N from 0.3 s (hands off before,
so forces engage) to 0.8 s, then lets go."""


def console_poll(loop: HapticLoop) -> Any:
    """The console's message of ``loop`` now, typed."""
    return typed({"snapshot": snapshot(loop)})


def touch_wall_polls(scene: Boundary, stiffness: float, passivity: str = "control",
                     ticks: int = 3000, every: int = 50,
                     press_s: tuple[float, float | None] = TOUCH_PRESS_S,
                     poll: Callable[[HapticLoop], Any] = console_poll
                     ) -> tuple[HapticLoop, list]:
    """A real loop on a lockstep Touch (3.3 N, max_damping 2 N s/m, 0.5 N s/m of its own)
    rendering ``scene``'s wall ahead at ``stiffness`` N/m with no wall damping or centering,
    pressed with :data:`TOUCH_PRESS_N` over ``press_s`` (an end of None: never let go); the
    loop and ``poll`` of it every ``every`` ticks (1 ms each)."""
    start, end = press_s
    rows = [[0.0, 0.0, 0.0, 0.0], [start, TOUCH_PRESS_N, 0.0, 0.0]]
    hand = ForceScript(rows if end is None else [*rows, [end, 0.0, 0.0, 0.0]])
    now = [0.0]
    joystick, device = lockstep_rig(_channel(), DeviceParams(preset="touch", kind="impedance"),
                                    lambda: now[0], hand=hand)
    try:
        params = HapticParams(mode="impedance", stiffness=stiffness, damping=0.0, centering=0.0,
                              passivity=passivity, engage_ramp_s=0.05)
        mailbox = BoundaryMailbox()
        loop = HapticLoop(params, defaults().ebsm, device, mailbox, dims=2,
                          clock=lambda: now[0])
        polls = []
        for k in range(1, ticks + 1):
            now[0] += DT
            mailbox.publish(scene, now[0])
            joystick.tick(DT)
            loop.tick(now[0])
            if k % every == 0:
                polls.append(poll(loop))
        return loop, polls
    finally:
        device.close()
        joystick.close()


def test_a_wall_too_stiff_for_the_touch_saturates_the_controller_and_the_banner_says_so(
        scene: Boundary) -> None:
    """8000 N/m on a Touch (Colgate's bound 1000 N/m): the controller runs out of damping
    once the hand presses; the frame says saturated while a saturated tick is less than
    ``SATURATION_SHOW_S`` old, and the banner shows exactly while the frame says so."""
    every = 50
    loop, polls = touch_wall_polls(scene, 8000.0, every=every)
    snaps = [p.snapshot for p in polls]
    rises = [b.t for a, b in itertools.pairwise(snaps)
             if b.passivity.saturated_ticks > a.passivity.saturated_ticks]
    start, end = TOUCH_PRESS_S
    assert rises and start < rises[0] < end  # saturated once pressing, not before
    for p, snap in zip(polls, snaps, strict=True):
        now = snap.passivity.saturated
        assert snap.state == "ok"
        assert (WALL_TOO_STIFF in banner(p).plain) is now
        assert ("bold red" in spans_over(passivity_text(snap), "α ")) is now
        seen = [t for t in rises if t <= snap.t]
        if seen and seen[-1] == snap.t:
            assert now, snap.t  # a saturated tick since the last poll
        if not seen or snap.t - seen[-1] > SATURATION_SHOW_S + every * DT:
            assert not now, snap.t  # none within the last second
    assert not snaps[-1].passivity.saturated  # the hand let go, the handle came to rest
    counts = snaps[-1].passivity
    assert counts.mode == "control" and counts.saturated_ticks > 0
    assert counts.acted_ticks >= counts.saturated_ticks
    assert counts.min_energy_j < -SATURATED_J
    assert counts.ticks == loop.counters.ticks
    view = loop.view().passivity  # a copy of the observer's counts, not the live record
    assert view is not None and view.mode == "control"
    obs = loop.renderer.passivity
    assert view.counts == obs.counts and view.counts is not obs.counts


@pytest.mark.parametrize(("stiffness", "passivity"), [(400.0, "control"), (8000.0, "observe")])
def test_a_stable_wall_or_an_observer_alone_never_shows_the_banner(
        scene: Boundary, stiffness: float, passivity: str) -> None:
    """Under Colgate's bound the controller never acts; observing only, it never damps (so it
    cannot saturate) but still books the energy the too-stiff wall creates."""
    _loop, polls = touch_wall_polls(scene, stiffness, passivity)
    for p in polls:
        assert p.snapshot.passivity.mode == passivity
        assert not p.snapshot.passivity.saturated
        assert WALL_TOO_STIFF not in banner(p).plain
    last = polls[-1].snapshot.passivity
    assert last.acted_ticks == 0 and last.saturated_ticks == 0 and last.damping_nspm == 0.0
    if stiffness > 1000.0:
        assert last.min_energy_j < -SATURATED_J


def test_without_passivity_the_frame_carries_none_and_the_panel_says_off(
        scene: Boundary) -> None:
    _loop, polls = touch_wall_polls(scene, 400.0, "off", ticks=200)
    assert all(p.snapshot.passivity is None for p in polls)
    assert passivity_text(polls[-1].snapshot).plain == "passivity off\n"


def test_admittance_has_no_observer_and_impedance_its_default_controller(
        console: Console) -> None:
    console.ticks(50)
    assert console.loop.view().passivity is None
    assert snapshot(console.loop)["passivity"] is None
    console.received()
    assert console.command({"cmd": "mode"})["ok"] and console.loop.mode == "impedance"
    console.ticks(50)
    passivity = snapshot(console.loop)["passivity"]
    assert passivity["mode"] == console.cfg.haptic.passivity == "control"
    assert passivity["ticks"] > 0 and passivity["saturated"] is False
