"""The hand-over's re-engage rule (issue 27, deliverable 1; docs/method.md, "Hand-over").

After a hand-over the forces are off and the set point zero until the stick is back at centre
and the new vehicle's boundary is in, whatever the pilot held; then the forces engage as at
start. First the rule at the loop, then the sweep: in the lockstep fleet of two
(``handover_rig``), every row hands over, and the new vehicle flies after its hand-over as it
does when it is the first one flown: its path over the same seconds of the pilot's script,
from the moment the forces are back, within 20 % of the path it flies when flown first (the
let-go is what the rule costs, and is bounded on its own).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterator
from pathlib import Path

import handover_rig as rig
import pytest

from ebsm.boundary import Boundary
from ebsm.params import EbsmParams
from firmware_iface.can_protocol import Mode
from haptic.config import defaults
from haptic.loop import BoundaryMailbox, HapticLoop, LoopState, handover_note
from haptic.params import HapticParams
from sim_device.emulator import lockstep_rig
from sim_device.hand import ScriptedPilot, TargetHand

SCENES = Path(__file__).resolve().parents[1] / "examples" / "scenarios"
FLYING_SCENES = ("blind_sector", "box_overhead_3d", "crossing_sphere", "first_order_lag",
                 "inside_corner", "paper_moving_0.2", "paper_moving_0.5", "paper_static",
                 "radial_grazing", "sphere_field", "wall_slide")
"""Every scene of ``examples/scenarios`` whose pilot flies the vehicle under plain ``haptic
sim``; ``narrow_corridor`` is not one: its corridor is narrower than ``2 d_sf``, so the vehicle
holds until the pilot backs out (docs/method.md)."""
WINDOW_S = 2.0
"""The seconds of the pilot's script compared, from the moment the forces are back."""
LET_GO_MAX_S = 1.0
"""The most the let-go may take: the pilot centres the stick, the forces engage."""
TOLERANCE = 0.2
MIN_PATH_M = 0.2
"""A row whose first-flown vehicle flies less than this in the window compares nothing."""
POINT_AHEAD = """name = "a point obstacle 5 m ahead"
duration = 20.0
dims = 2

[vehicle]
position = [0.0, 0.0]

[[world.obstacles]]
kind = "point"
position = [5.0, 0.0]
"""
FRACTIONS = (0.3, 0.5, 0.67, 0.8, 0.95)
"""The pilot's full push ``k_s v_max`` as fractions of the joystick's workspace radius."""
V_MAX = (0.3, 0.6, 1.0, 2.0)


@dataclasses.dataclass(frozen=True)
class Row:
    """One hand-over of the sweep."""

    scene: str
    mode: str
    handover_s: float
    ebsm: tuple[tuple[str, float], ...] = ()
    k_s: float | None = None

    @property
    def id(self) -> str:
        extra = "-".join(f"{k}{v:g}" for k, v in self.ebsm)
        k_s = "" if self.k_s is None else f"-k_s{self.k_s:.4f}"
        return f"{self.scene}-{self.mode}-at{self.handover_s:g}s{k_s}-{extra}".rstrip("-")


def _rows() -> Iterator[Row]:
    for i, scene in enumerate(FLYING_SCENES):  # each scene in one mode, the modes in turn
        yield Row(scene, ("admittance", "impedance")[i % 2], 4.0)
    workspace = defaults().device_params.spec.workspace_radius_m
    for i, (fraction, v_max) in enumerate(itertools.product(FRACTIONS, V_MAX)):
        mode = ("admittance", "impedance")[i % 2]
        d_sf = (0.5, 1.2)[(i // 2) % 2]
        handover_s = (4.0, 8.0)[(i // 4) % 2]
        yield Row("point_ahead", mode, handover_s,
                  (("v_max", v_max), ("d_sf", d_sf), ("unknown_range", d_sf),
                   ("max_retreat_speed", v_max)),
                  rig.deflection_k_s(fraction, v_max, workspace))


ROWS = list(_rows())


@pytest.fixture(scope="module")
def point_ahead(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("handover") / "point_ahead.toml"
    path.write_text(POINT_AHEAD, encoding="utf-8")
    return path


def _config(row: Row, point_ahead: Path) -> rig.Config:
    scene = point_ahead if row.scene == "point_ahead" else SCENES / f"{row.scene}.toml"
    haptic: dict[str, object] = {"mode": row.mode}
    overrides: dict[str, dict] = {"haptic": haptic, "ebsm": dict(row.ebsm)}
    if row.k_s is not None:  # the pilot's full push, straight at the point
        haptic["k_s"] = row.k_s
        overrides["operator"] = {"v_ref": [[0.0, dict(row.ebsm)["v_max"], 0.0]]}
    return rig.rig_config(scene, overrides)


def test_the_sweep_covers_what_the_issue_names() -> None:
    workspace = defaults().device_params.spec.workspace_radius_m
    swept = [r for r in ROWS if r.k_s is not None]
    values = {k: {dict(r.ebsm)[k] for r in swept} for k in ("v_max", "d_sf")}
    assert values == {"v_max": set(V_MAX), "d_sf": {0.5, 1.2}}
    fractions = {round(r.k_s * dict(r.ebsm)["v_max"] / workspace, 2) for r in swept}
    assert fractions == set(FRACTIONS) and min(fractions) == 0.3 and max(fractions) == 0.95
    assert {r.handover_s for r in swept} == {4.0, 8.0}
    assert {(r.mode, r.handover_s, dict(r.ebsm)["d_sf"]) for r in swept} == set(
        itertools.product(("admittance", "impedance"), (4.0, 8.0), (0.5, 1.2)))
    scenes = [r for r in ROWS if r.k_s is None]
    assert {r.scene for r in scenes} == set(FLYING_SCENES)
    assert {r.mode for r in scenes} == {"admittance", "impedance"}
    on_disk = {p.stem for p in SCENES.glob("*.toml")}
    assert on_disk - set(FLYING_SCENES) == {"narrow_corridor"}


@pytest.mark.parametrize("row", ROWS, ids=[r.id for r in ROWS])
def test_every_row_hands_over_and_flies_as_when_flown_first(row: Row, point_ahead: Path
                                                             ) -> None:
    cfg = _config(row, point_ahead)
    handed = rig.run(cfg, row.handover_s + LET_GO_MAX_S + WINDOW_S, row.handover_s,
                     after_s=WINDOW_S)
    assert handed.engaged_s is not None and handed.reengaged_s is not None, row
    let_go_s = handed.reengaged_s - row.handover_s
    assert 0.0 < let_go_s <= LET_GO_MAX_S, (row, let_go_s)
    start = handed.reengaged_s
    script = [list(r) for r in cfg.operator.v_ref]
    first = rig.run(cfg, start + WINDOW_S, None,
                    rig.shifted_rows(script, start - handed.engaged_s))
    after = handed.vehicles[1].path_between(start, start + WINDOW_S, handed.step_s)
    alone = first.vehicles[1].path_between(start, start + WINDOW_S, first.step_s)
    assert alone >= MIN_PATH_M, (row, alone)
    assert after == pytest.approx(alone, rel=TOLERANCE), (row, after, alone)
    before = handed.vehicles[1].path_between(0.0, row.handover_s, handed.step_s)
    assert before < 0.01, (row, before)  # not flown before its hand-over: it hovered


# --- the rule at the loop ------------------------------------------------------------------


class LoopRig:
    """The loop in lockstep with the joystick double, a pilot holding ``hold_m`` (the
    scripted pilot's, which centres the stick while the motors are off)."""

    def __init__(self, mode: str, hold_m: float) -> None:
        self.t = 0.0
        cfg = defaults()
        self.ebsm = EbsmParams()
        self.haptic = dataclasses.replace(HapticParams(), mode=mode)
        self.pilot = ScriptedPilot(TargetHand([[0.0, hold_m, 0.0, 0.0]]))
        self.joystick, self.device = lockstep_rig(f"handover-loop-{mode}-{hold_m}",
                                                  cfg.device_params, lambda: self.t,
                                                  hand=self.pilot)
        self.mailbox = BoundaryMailbox()
        self.loop = HapticLoop(self.haptic, self.ebsm, self.device, self.mailbox, dims=2,
                               clock=lambda: self.t)
        self.free = Boundary.free(self.ebsm)

    def run(self, seconds: float, scans: bool = True) -> list:
        out = []
        for _ in range(round(seconds * 1000)):
            self.t += 0.001
            if scans:
                self.mailbox.publish(self.free, self.t)
            self.joystick.tick(0.001)
            out.append((self.loop.tick(self.t), self.joystick.firmware.position_m.copy(),
                        self.device.state))
        return out

    def close(self) -> None:
        self.joystick.close()
        self.device.close()


@pytest.mark.parametrize("mode", ["admittance", "impedance"])
@pytest.mark.parametrize("fraction", [0.3, 0.67, 0.8, 0.95])
def test_after_a_hand_over_nothing_flies_until_the_stick_is_centred(mode: str,
                                                                    fraction: float) -> None:
    r = LoopRig(mode, 0.075 * fraction)
    try:
        r.run(1.5)  # flying the first vehicle, the stick held
        assert r.loop.setpoint.v_star[0] > 0.0
        r.loop.handover()
        r.mailbox.clear()
        ticks = r.run(0.03, scans=False)  # the new vehicle's first scan not in yet
        assert all(sp.state is LoopState.HANDOVER and sp.v_star == (0.0, 0.0, 0.0)
                   for sp, _, _ in ticks)
        ticks = r.run(1.0)
        centred = [k for k, (sp, x, _) in enumerate(ticks)
                   if abs(x[0]) <= 0.1 * r.haptic.k_s * r.ebsm.v_max]
        flying = [k for k, (sp, _, _) in enumerate(ticks) if any(sp.v_star)]
        assert centred and flying, (centred[:3], flying[:3])
        assert flying[0] > centred[0]  # the new vehicle gets nothing before the centre
        for sp, _, _ in ticks[: flying[0]]:
            assert sp.v_star == (0.0, 0.0, 0.0)
        assert all(sp.state is LoopState.HANDOVER for sp, _, _ in ticks[: centred[0]])
        assert r.pilot.let_go == 1  # the pilot let go once, and took the stick again
        assert r.loop.setpoint.v_star[0] > 0.0 and not r.loop.handover_pending
    finally:
        r.close()


def test_a_pilot_who_never_lets_go_never_flies_the_new_vehicle() -> None:
    r = LoopRig("impedance", 0.06)
    r.pilot.motors = lambda on, t_s: None  # type: ignore[method-assign]  # a stubborn hand
    r.pilot.grabbed_s = 0.0
    try:
        r.run(0.5)
        r.loop.handover()
        ticks = r.run(2.0)
        assert all(sp.state is LoopState.HANDOVER and not any(sp.v_star)
                   for sp, _, _ in ticks)
        fw = r.joystick.firmware
        assert fw.mode == Mode.IDLE and not fw.motors_on  # forces off throughout
    finally:
        r.close()


def test_the_banner_names_the_vehicle_and_what_it_waits_for() -> None:
    assert handover_note("uav2", have_boundary=True) == (
        "HAND-OVER to uav2: forces off, zero set point: bring the stick to centre to fly it")
    assert "waiting for uav2's first scan" in handover_note("uav2", have_boundary=False)
