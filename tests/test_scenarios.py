"""The shipped scenarios (haptic/scenarios, also examples/scenarios) and what they document.

The paper's three runs (Sect. 5.1, Figs. 2-4) run as shipped (20 s at dt = 1 ms). The others
run with a coarser step and, where the documented behaviour allows, a shorter duration, via
``dataclasses.replace`` on the ``Scenario``; each run is computed once per session.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
from pathlib import Path

import numpy as np
import pytest

from haptic.cli import main
from haptic.config import OPERATOR_SCRIPTS, Config, load
from haptic.scenario import offline_scenario
from sim_device.closed_loop import COLUMNS, RunResult, Scenario, run

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "haptic" / "scenarios"
EXAMPLES_DIR = Path(__file__).resolve().parents[1] / "examples" / "scenarios"
SHIPPED = sorted(p.name for p in SCENARIO_DIR.glob("*.toml"))
PAPER = ("paper_static.toml", "paper_moving_0.2.toml", "paper_moving_0.5.toml")

# Reduced runs of the other scenarios: (dt, duration) in seconds; None keeps the file's value.
REDUCED: dict[str, tuple[float, float | None]] = {
    "blind_sector.toml": (0.01, None),
    "box_overhead_3d.toml": (0.01, 8.0),
    "crossing_sphere.toml": (0.01, None),
    "first_order_lag.toml": (0.01, 12.0),
    "inside_corner.toml": (0.01, 12.0),
    "narrow_corridor.toml": (0.01, 6.0),
    "radial_grazing.toml": (0.005, 12.0),
    # 40 s instead of 30: the shipped 30 s end while the vehicle still squeezes past the last
    # obstacle (x = 8.76 m at t = 30 s); by 40 s it is through the field.
    "sphere_field.toml": (0.01, 40.0),
    "wall_slide.toml": (0.005, 10.0),
}

C = COLUMNS.index


def _cfg(name: str) -> Config:
    return load(SCENARIO_DIR / name)


@functools.cache
def _scenario(name: str) -> Scenario:
    sc = offline_scenario(_cfg(name))
    if name in REDUCED:
        dt, duration = REDUCED[name]
        sc = dataclasses.replace(sc, dt_s=dt, duration_s=duration or sc.duration_s)
    return sc


@functools.cache
def _run(name: str) -> RunResult:
    return run(_scenario(name))


def _col(result: RunResult, name: str) -> np.ndarray:
    return result.trace[:, C(name)]


# --- parsing --------------------------------------------------------------------------------


def test_every_scenario_is_run_here() -> None:
    assert set(SHIPPED) == set(PAPER) | set(REDUCED)


def test_examples_are_the_shipped_scenarios() -> None:
    assert sorted(p.name for p in EXAMPLES_DIR.glob("*.toml")) == SHIPPED


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_parses(name: str) -> None:
    cfg = _cfg(name)
    assert cfg.has_scenario
    assert cfg.scenario.name != "unnamed"
    assert len(cfg.world.obstacles) >= 1
    scripts = [k for k in OPERATOR_SCRIPTS if getattr(cfg.operator, k) is not None]
    assert scripts == ["v_ref"]
    assert len(cfg.vehicle.position) == cfg.scenario.dims
    text = (SCENARIO_DIR / name).read_text()
    assert text.startswith("# "), "each scenario documents its behaviour in a header comment"


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_never_collides(name: str) -> None:
    s = _run(name).summary
    assert s["collision"] is False
    assert s["min_distance"] is not None and s["min_distance"] > 0.0
    assert s["max_speed"] <= _cfg(name).ebsm.v_max + 1e-9


def _static_and_perfect(name: str) -> bool:
    cfg = _cfg(name)
    moving = any(any(v != 0.0 for v in o.velocity) for o in cfg.world.obstacles)
    return not moving and cfg.vehicle.tracking == "perfect" and cfg.ebsm.shape == "halfspace"


@pytest.mark.parametrize("name", [n for n in SHIPPED if _static_and_perfect(n)])
def test_lemma1_clearance_in_static_halfspace_scenes(name: str) -> None:
    """SPEC §2: clearance >= d_sf - v_max dt (or the start clearance, if closer)."""
    sc = _scenario(name)
    clearance = _col(_run(name), "clearance")
    start = sc.world.clearance(sc.vehicle.position, 0.0)
    floor = min(sc.ebsm.d_sf, start) - sc.ebsm.v_max * sc.dt_s - 1e-9
    assert clearance.min() >= floor


# --- the paper (Sect. 5.1) ------------------------------------------------------------------


def test_paper_static_stops_at_d_sf() -> None:
    cfg = _cfg("paper_static.toml")
    result = _run("paper_static.toml")
    s = result.summary
    d_sf = cfg.ebsm.d_sf
    assert s["steps"] == 20000
    assert abs(s["min_distance"] - d_sf) <= 1e-3
    assert s["final_speed"] < 5e-3
    assert s["collision"] is False
    assert s["final_position"] == pytest.approx([d_sf, 0.0, 0.0], abs=1e-3)
    assert _col(result, "clearance")[-1] == pytest.approx(d_sf, abs=1e-3)
    # the fastest is at the start, 3 m out: b = v_max sqrt(1 - r), r = (2 d_sf / (3 + d_sf))^2
    r = (2.0 * d_sf / (3.0 + d_sf)) ** 2
    assert s["max_speed"] == pytest.approx(cfg.ebsm.v_max * math.sqrt(1.0 - r), abs=1e-6)
    # and the speed only falls on the way in
    speed = np.linalg.norm(result.trace[:, C("vx") : C("vz") + 1], axis=1)
    approach = _col(result, "clearance") > d_sf + 1e-3
    assert np.all(np.diff(speed[approach]) <= 1e-12)


def _lambda_eq(d_sf: float, u: float, v_max: float) -> float:
    return 2.0 * d_sf / math.sqrt(1.0 + u**2 / v_max**2) - d_sf


@pytest.mark.parametrize(
    ("name", "expected"), [("paper_moving_0.2.toml", 0.6856), ("paper_moving_0.5.toml", 0.3314)]
)
def test_paper_moving_obstacle_settles_at_lambda_eq(name: str, expected: float) -> None:
    cfg = _cfg(name)
    (obstacle,) = cfg.world.obstacles
    u = float(np.linalg.norm(obstacle.velocity))
    lam = _lambda_eq(cfg.ebsm.d_sf, u, cfg.ebsm.v_max)
    assert lam == pytest.approx(expected, abs=1e-4)
    result = _run(name)
    s = result.summary
    t = _col(result, "t")
    clearance = _col(result, "clearance")
    assert s["collision"] is False
    assert clearance.min() > 0.0
    assert clearance[-1] == pytest.approx(lam, abs=2e-3)
    # settled: the last 2 s stay at the equilibrium, and the vehicle retreats at u
    assert np.all(np.abs(clearance[t >= 18.0] - lam) <= 2e-3)
    assert s["final_speed"] == pytest.approx(u, abs=2e-3)
    # before the obstacle moves, the vehicle has stopped at d_sf (as in the static run)
    assert clearance[t <= obstacle.move_after][-1] == pytest.approx(cfg.ebsm.d_sf, abs=2e-3)
    # Lemma 2: never closer than (sqrt(2) - 1) d_sf
    assert s["min_distance"] >= (math.sqrt(2.0) - 1.0) * cfg.ebsm.d_sf - 1e-3


# --- the other scenarios, as their header comments describe them -----------------------------


def test_wall_slide_keeps_d_sf_and_slides() -> None:
    d_sf = _cfg("wall_slide.toml").ebsm.d_sf
    result = _run("wall_slide.toml")
    s = result.summary
    assert s["min_distance"] >= d_sf - 1e-3
    assert s["final_speed"] > 0.3
    assert s["final_position"][1] == pytest.approx(2.0 - d_sf, abs=1e-3)
    assert _col(result, "vx")[-1] > 0.3  # sliding along the wall (+x), not stopped


def test_radial_grazing_stops_at_d_sf_sin_30() -> None:
    cfg = _cfg("radial_grazing.toml")
    assert cfg.ebsm.shape == "radial"
    result = _run("radial_grazing.toml")
    s = result.summary
    stop = cfg.ebsm.d_sf * math.sin(math.radians(30.0))
    assert _col(result, "clearance")[-1] == pytest.approx(stop, abs=5e-3)
    assert s["min_distance"] == pytest.approx(stop, abs=5e-3)
    assert s["final_speed"] < 0.01
    assert s["collision"] is False


def test_blind_sector_never_moves_backward() -> None:
    result = _run("blind_sector.toml")
    t, x, y = _col(result, "t"), _col(result, "x"), _col(result, "y")
    vx = _col(result, "vx")
    assert vx.min() >= -1e-9  # backward (-x, into the blind sector) refused throughout
    assert x.min() >= -1e-9
    # 0-5 s: the back command is refused, the vehicle holds
    assert np.abs(x[t < 5.0]).max() < 1e-6 and np.abs(y[t < 5.0]).max() < 1e-6
    # 5-10 s: strafing left is free; 10-15 s: forward flight is free
    assert y[t < 10.0][-1] == pytest.approx(2.5, abs=0.02)
    s = result.summary
    assert s["final_position"][:2] == pytest.approx([2.5, 2.5], abs=0.02)
    assert s["final_speed"] == pytest.approx(0.5)


def test_box_overhead_3d_levels_off_d_sf_below_the_box() -> None:
    cfg = _cfg("box_overhead_3d.toml")
    assert cfg.scenario.dims == 3
    (box,) = cfg.world.obstacles
    d_sf = cfg.ebsm.d_sf
    result = _run("box_overhead_3d.toml")
    z, vz, vx = _col(result, "z"), _col(result, "vz"), _col(result, "vx")
    assert z[-1] == pytest.approx(1.5 - d_sf, abs=5e-3)
    assert z.max() <= 1.5 - d_sf + 5e-3
    assert abs(vz[-1]) < 0.01
    assert vx[-1] == pytest.approx(0.3, abs=1e-3)  # keeps flying forward
    assert (
        result.summary["min_distance"]
        >= d_sf - cfg.ebsm.v_max * _scenario("box_overhead_3d.toml").dt_s - 1e-9
    )
    assert box is not None


def test_narrow_corridor_approaches_neither_wall_and_holds() -> None:
    result = _run("narrow_corridor.toml")
    s = result.summary
    x, y = _col(result, "x"), _col(result, "y")
    assert y[0] == pytest.approx(0.1)
    # every way on approaches a wall already inside d_sf: the vehicle holds where it starts
    assert np.abs(y - 0.1).max() < 1e-9
    assert np.abs(x).max() < 1e-9
    assert s["final_speed"] < 1e-9
    assert s["min_distance"] == pytest.approx(0.5, abs=1e-9)  # never closer than at the start


def test_first_order_lag_overshoots_and_is_driven_back() -> None:
    cfg = _cfg("first_order_lag.toml")
    assert cfg.vehicle.tracking == "first_order"
    d_sf = cfg.ebsm.d_sf
    result = _run("first_order_lag.toml")
    s = result.summary
    assert 0.7 < s["min_distance"] < d_sf - 0.01  # overshoots below d_sf, not below 0.7
    assert _col(result, "clearance")[-1] == pytest.approx(d_sf, abs=5e-3)
    assert s["final_speed"] < 0.01


def test_inside_corner_stops_d_sf_from_both_walls() -> None:
    d_sf = _cfg("inside_corner.toml").ebsm.d_sf
    s = _run("inside_corner.toml").summary
    assert s["final_position"][:2] == pytest.approx([3.0 - d_sf, 2.0 - d_sf], abs=5e-3)
    assert s["final_speed"] < 0.01


def test_crossing_sphere_gives_way_and_passes() -> None:
    cfg = _cfg("crossing_sphere.toml")
    s = _run("crossing_sphere.toml").summary
    assert s["min_distance"] > (math.sqrt(2.0) - 1.0) * cfg.ebsm.d_sf
    assert s["final_position"][0] > 7.0
    assert s["final_speed"] == pytest.approx(0.4, abs=1e-3)


def test_sphere_field_threads_through_keeping_d_sf() -> None:
    sc = _scenario("sphere_field.toml")
    s = _run("sphere_field.toml").summary
    assert s["min_distance"] >= sc.ebsm.d_sf - sc.ebsm.v_max * sc.dt_s - 1e-9
    far = max(float(np.max(o.anchors()[1][0]) + o.anchors()[2]) for o in sc.world.obstacles)
    assert s["final_position"][0] > far + 0.5
    assert s["final_speed"] == pytest.approx(0.5, abs=1e-3)


# --- haptic reproduce -----------------------------------------------------------------------


def test_reproduce_writes_the_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "figs"
    assert main(["reproduce", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3
    for stem, line in zip(("fig2", "fig3", "fig4"), lines, strict=True):
        png = out / f"{stem}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert png.stat().st_size > 10_000
        assert line.startswith(f"{png}:")
        assert "collision no" in line
        with (out / f"{stem}.csv").open(newline="") as fh:
            rows = list(csv.reader(fh))
        assert tuple(rows[0]) == COLUMNS
        assert len(rows) == 1 + 20000
