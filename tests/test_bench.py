"""Tests of the benchmark harness (``haptic bench``): structure and correctness, never timing."""

from __future__ import annotations

import functools
import json
import math
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from bench import fleet_bench, harness
from bench.baselines import default_alpha_per_s, linear_cbf, modulate_linear_cbf
from bench.harness import run_benchmarks
from bench.safety import METHODS
from bench.scenes import goal_scene
from ebsm.boundary import build_boundary
from ebsm.geometry import ScanGrid
from ebsm.modulation import Modulation
from ebsm.params import EbsmParams
from haptic.cli import main
from haptic.session import selection_script
from sim_device.scanner import Scanner
from sim_device.world import Point, World


def strict_json(report: dict) -> dict:
    """The report after a strict JSON round trip (no NaN or infinity allowed)."""
    return json.loads(json.dumps(report, allow_nan=False))


def test_unknown_benchmark_raises_and_lists_the_known_ones() -> None:
    with pytest.raises(ValueError, match=r"known: .*boundary_us.*projection_us.*safety"):
        run_benchmarks(quick=True, only=["boundary_us", "nope"], tiny=True)


def test_boundary_us_structure() -> None:
    r = strict_json(run_benchmarks(quick=True, only=["boundary_us"], tiny=True))
    assert set(r) == {"boundary_us", "calibration_us", "per_calibration", "meta"}
    b = r["boundary_us"]
    assert r["calibration_us"] > 0 and b["calibration_us"] > 0
    assert r["per_calibration"]["boundary_us"]["1081"]["p50"] == pytest.approx(
        b["1081"]["p50"] / b["calibration_us"])
    for n in ("72", "1081", "16384", "65536"):
        assert {"p50", "p99", "ns_per_bearing", "constraints"} <= set(b[n])
        assert 0 < b[n]["p50"] <= b[n]["p99"]
    assert b["target_us"] == 100
    assert isinstance(b["meets_target"], bool)
    assert b["ratio_65536_to_1081"] > 0
    assert b["65536"]["constraints"] > b["1081"]["constraints"] > b["72"]["constraints"]


def test_projection_us_matches_the_reference() -> None:
    r = strict_json(run_benchmarks(quick=True, only=["projection_us"], tiny=True))
    p = r["projection_us"]
    assert p["problems"] == "random feasible scenes, ball inactive at the reference"
    assert p["count"] > 0
    assert p["max_abs_diff"] <= 1e-9
    assert {"p50", "p99"} <= set(p["ours_us"]) and {"p50", "p99"} <= set(p["reference_us"])
    assert p["speedup"] > 0
    assert p["target_speedup"] == 5
    assert isinstance(p["meets_target"], bool)


def test_safety_halfspace_never_collides_on_the_fixed_scenes() -> None:
    r = strict_json(run_benchmarks(quick=True, only=["safety"], tiny=True))
    s = r["safety"]
    for m in METHODS:
        assert {"min_clearance_m", "collisions", "violations", "mean_progress"} <= set(s[m])
        assert 0.0 <= s[m]["mean_progress"] <= 1.0
    assert s["ebsm_halfspace"]["collisions"] == 0
    assert s["ebsm_halfspace"]["violations"] == 0
    assert s["ebsm_halfspace"]["min_clearance_m"] >= s["violation_threshold_m"]
    assert s["linear_cbf_alpha_per_s"] == pytest.approx(s["v_max_mps"] / s["d_sf_m"])


def test_can_reports_throughput_and_the_link_budgets() -> None:
    r = strict_json(run_benchmarks(quick=True, only=["can"], tiny=True))["can"]
    assert r["virtual_bus"]["frames"] == r["serial_pty"]["frames"] > 0
    assert r["virtual_bus"]["frames_bad"] == r["serial_pty"]["frames_bad"] == 0
    assert r["bus_load_1khz_at_1mbit"] == pytest.approx(0.405)
    assert r["serial_bits_per_s_needed_1khz"] == 420_000
    assert not r["serial_115200_fits_1khz"] and r["serial_fits_1khz"]


def test_meta_and_one_log_line_per_benchmark() -> None:
    lines: list[str] = []
    r = run_benchmarks(quick=True, only=["projection_us", "boundary_us"], log=lines.append,
                       tiny=True)
    assert list(r) == ["boundary_us", "projection_us", "calibration_us", "per_calibration",
                       "meta"]
    assert [line.split(":")[0] for line in lines] == ["boundary_us", "projection_us"]
    meta = r["meta"]
    assert {"python", "numpy", "machine", "quick", "wall_s"} <= set(meta)
    assert meta["quick"] is True
    assert meta["wall_s"] > 0


def test_registered_benchmark_runs_and_logs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(harness.BENCHMARKS, "dummy", lambda quick: {"quick": quick, "x": math.inf})
    lines: list[str] = []
    r = strict_json(run_benchmarks(quick=False, only=["dummy"], log=lines.append))
    assert r["dummy"] == {"quick": False, "x": None, "calibration_us": r["dummy"]["calibration_us"]}
    assert r["dummy"]["calibration_us"] > 0
    assert lines and lines[0].startswith("dummy: ")
    with pytest.raises(ValueError, match="reserved"):
        harness.register("meta", lambda quick: {})


def test_cli_bench_prints_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--quick", "--json", "--only", "boundary_us"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert {"boundary_us", "calibration_us", "per_calibration", "meta"} == set(report)


def test_cli_unknown_benchmark_is_a_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--only", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "known: boundary_us" in err


def test_cli_bench_without_quadprog_names_the_extra_before_running(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "quadprog", None)  # import quadprog raises ImportError

    def never(*args: object, **kwargs: object) -> object:
        raise AssertionError("a benchmark or calibration ran before the check")

    monkeypatch.setattr(harness, "calibration_us", never)
    monkeypatch.setitem(harness.BENCHMARKS, "projection_us", never)
    assert main(["bench", "--quick", "--only", "projection_us"]) == 2
    err = capsys.readouterr().err
    assert err == ("haptic: haptic bench needs quadprog for projection_us: "
                   "pip install -e '.[bench]'\n")


def test_benchmarks_without_quadprog_still_run(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "quadprog", None)
    monkeypatch.setitem(harness.BENCHMARKS, "dummy", lambda quick: {"quick": quick})
    assert run_benchmarks(quick=True, only=["dummy"], tiny=True)["dummy"]["quick"] is True
    with pytest.raises(harness.MissingModuleError, match=r"\[bench\]"):
        run_benchmarks(quick=True, only=["dummy", "projection_us"], tiny=True)


def test_haptic_bench_imports_without_quadprog() -> None:
    """A fresh process where quadprog is not importable gets the one line, not a traceback
    from importing the benchmarks."""
    code = ("import sys; sys.modules['quadprog'] = None; from haptic.cli import main; "
            "sys.exit(main(['bench', '--quick', '--only', 'projection_us']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, check=False)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.splitlines() == [
        "haptic: haptic bench needs quadprog for projection_us: pip install -e '.[bench]'"]
    assert proc.stdout == ""


def ahead_boundary(distance_m: float) -> tuple:
    """The boundary of a ring scan with one point ``distance_m`` straight ahead, and params."""
    params = EbsmParams()
    world = World((Point((distance_m, 0.0)),), dims=2)
    scan = Scanner(ScanGrid.from_fov(360.0, 360)).scan(world, 0.0, (0.0, 0.0), 0.0)
    return build_boundary(scan, params), params


@pytest.mark.parametrize("distance_m", [0.4, 1.0, 1.3, 5.0])
def test_linear_cbf_bound_straight_ahead(distance_m: float) -> None:
    boundary, params = ahead_boundary(distance_m)
    alpha = default_alpha_per_s(params.v_max, params.d_sf)
    m = modulate_linear_cbf(np.array([params.v_max, 0.0, 0.0]), boundary, alpha)
    assert isinstance(m, Modulation)
    expected = min(params.v_max, alpha * (distance_m - params.d_sf))
    assert m.v_star[0] == pytest.approx(expected, abs=1e-12)
    assert np.linalg.norm(m.v_star) <= params.v_max + 1e-12


def test_linear_cbf_leaves_free_commands_alone() -> None:
    boundary, params = ahead_boundary(5.0)
    v = np.array([-0.3, 0.2, 0.1])
    m = linear_cbf(default_alpha_per_s(params.v_max, params.d_sf))(v, boundary)
    assert np.array_equal(m.v_star, v)
    assert not m.modulated


def test_goal_scenes_are_fixed_and_start_clear() -> None:
    a, b = goal_scene(3, 0.8), goal_scene(3, 0.8)
    assert a.goal_m == b.goal_m and a.world.obstacles == b.world.obstacles
    for seed in range(20):
        scene = goal_scene(seed, 0.8)
        assert 6.0 <= math.hypot(*scene.goal_m) <= 10.0
        assert scene.world.clearance((0.0, 0.0), 0.0) >= 1.3
        assert scene.world.clearance(scene.goal_m, 0.0) >= 1.0


def test_link_reports_zenoh_beside_udp_and_cleans_up() -> None:
    r = strict_json(run_benchmarks(quick=True, only=["link"], tiny=True))["link"]
    for name in ("zenoh_setpoint", "zenoh_scan", "udp_setpoint", "udp_scan"):
        s = r[name]
        assert {"p50", "p99", "max", "count"} <= set(s)
        assert 0 < s["count"] <= 50
        assert 0 < s["p50"] <= s["p99"] <= s["max"]
    assert r["ratio_p50_setpoint"] > 0
    assert r["target_p99_us"] == 1000
    assert r["meets_target"] == (r["zenoh_setpoint"]["p99"] <= 1000)
    assert 40 <= r["setpoint_bytes"] <= 80 and 4000 <= r["scan_bytes"] <= 5000
    for call in ("encode_setpoint", "decode_setpoint"):
        assert r["codec_us"][call]["p50"] > 0
    assert not any(t.name == "link-bench-udp" for t in threading.enumerate())


def test_guard_structure_through_the_whole_system() -> None:
    r = strict_json(run_benchmarks(quick=True, only=["guard"], tiny=True))
    g = r["guard"]
    assert g["modes"] == ["normal", "stopped"] and g["tolerance_m"] == 0.1
    (scene,) = g["scenes"]
    assert set(scene["runs"]) == {"normal", "stopped"}
    for run in scene["runs"].values():
        assert not run["collision"]
        assert run["min_m"] == pytest.approx(scene["offline_m"] + run["diff_m"])
        assert isinstance(run["within_tolerance"], bool) and isinstance(run["above_bound"], bool)
        assert run["setpoints"] > 0  # the master flew the vehicle (not none)
    assert 0.0 < scene["lemma2_bound_m"] < scene["offline_m"]
    assert isinstance(g["all_within_tolerance"], bool)


@functools.cache
def tiny_zwidth() -> dict:
    """The tiny Z-width run, shared by the tests that read it (it takes seconds)."""
    return strict_json(run_benchmarks(quick=True, only=["zwidth"], tiny=True))["zwidth"]


def test_zwidth_finds_colgates_bound_off_and_more_with_the_controller() -> None:
    r = tiny_zwidth()
    per = r["1000_hz"]
    assert per["colgate_npm"] == pytest.approx(1000.0)
    off, control = per["off"][0], per["control"][0]
    assert off["max_stable_x"] == pytest.approx(math.sqrt(0.5))  # stable below the bound
    assert off["unstable_from_x"] == pytest.approx(math.sqrt(2.0))  # and not above it
    assert control["max_stable_x"] == pytest.approx(math.sqrt(2.0))
    assert control["unstable_from_x"] is None and control["transparency"] >= 0.9
    assert control["pc_acted_ticks"] > 0 and off["pc_acted_ticks"] == 0
    assert per["admittance"]["generates"] is False
    assert r["sign"].startswith("energy absorbed by the device counts as positive")


def test_tick_us_times_the_passivity_controller_beside_the_tick() -> None:
    r = strict_json(run_benchmarks(quick=True, only=["tick_us"], tiny=True))["tick_us"]
    po = r["passivity"]  # structure only: the figures are the machine's
    assert po["acted"] > 0 and po["p50"] >= 0.0 and po["target_us"] == 2.0
    assert set(po["at_reference_us"]) == {"p50", "p99"}
    side = po["tick_side_by_side"]
    assert side["control"]["p50"] > 0.0 and side["off"]["p50"] > 0.0
    assert side["p50_difference_us"] == side["control"]["p50"] - side["off"]["p50"]
    delta, kin = r["delta"], r["kinematics"]
    assert delta["linkage"] == kin["linkage"] == "omega-like"
    assert delta["p50"] > 0.0 and kin["p50"] > 0.0
    assert r["at_reference_us"]["delta"] == delta["at_reference_us"]
    for mode in ("admittance", "impedance", "delta"):
        row = r[mode]  # a tick's own cost is the least of its twins': never above every tick
        assert r["own_at_reference_us"][mode] == row["own"]["at_reference_us"]
        assert 0.0 < row["own"]["p50"] <= row["p50"] and row["own"]["p99"] <= row["p99"]
        assert row["twins_agree_p50"] >= 1.0
    assert r["meets_target"] is (
        all(v["p99"] <= 100.0 for v in r["own_at_reference_us"].values())
        and po["meets_target"])
    side = delta["side_by_side"]
    assert side["p50_difference_us"] == side["delta"]["p50"] - side["plain"]["p50"]


def test_zwidth_through_the_delta_double_finds_its_colgate_bound() -> None:
    """Through the delta double (J^T to the joints, the encoders' forward kinematics back),
    Colgate's bound for the handle's damping along the wall holds: stable below it, not above,
    and the controller stable above it; the bound is ``2 b_x / T`` with ``b_x`` the joint
    friction seen along x."""
    r = tiny_zwidth()["delta"]
    assert r["linkage"] == "falcon-like"
    per = r["1000_hz"]
    assert per["colgate_npm"] == pytest.approx(2000.0 * r["handle_damping_nspm"])
    assert r["handle_damping_nspm"] == pytest.approx(2.0, rel=0.01)
    assert r["observer_damping_nspm"] < r["handle_damping_nspm"]
    off, control = per["off"], per["control"]
    assert off["max_stable_x"] == pytest.approx(math.sqrt(0.5))
    assert off["unstable_from_x"] == pytest.approx(math.sqrt(2.0))
    assert control["max_stable_x"] == pytest.approx(math.sqrt(2.0))
    assert control["unstable_from_x"] is None and control["transparency"] >= 0.9
    assert control["pc_acted_ticks"] > 0 and off["pc_acted_ticks"] == 0
    assert 0.05 < r["handle_mass_kg"] < 0.2


def test_fleet_selection_script_cycles_and_a_lone_vehicle_is_let_go_and_taken_again() -> None:
    assert fleet_bench.selection_script(3, 4, 1.5) == "1.5:uav2,3:uav3,4.5:uav1,6:uav2"
    assert fleet_bench.selection_script(1, 2, 1.5) == "1:-,1.5:uav1,2.5:-,3:uav1"
    assert [s.vehicle for s in selection_script(fleet_bench.selection_script(1, 2, 1.0))] == [
        None, "uav1", None, "uav1"]


def test_fleet_handovers_not_made_count_as_infinitely_long() -> None:
    selections = [{"t_s": 0.0, "vehicle": "uav1", "flying_after_s": 0.05},
                  {"t_s": 1.5, "vehicle": "uav2", "flying_after_s": 0.1},
                  {"t_s": 3.0, "vehicle": "uav3", "flying_after_s": None,
                   "why_not_flying": "no scan from uav3"}]  # never flying; a third refused
    h = fleet_bench.handover_figures(selections, 3)
    assert h["first_flying_after_s"] == 0.05
    assert h["scheduled"] == 3 and h["completed"] == 1
    assert h["times_s"] == [0.1, math.inf, math.inf]
    assert h["p50_s"] == math.inf and h["p99_s"] == math.inf and h["min_s"] == 0.1
    done = fleet_bench.handover_figures(selections[:2], 1)
    assert done["p50_s"] == done["p99_s"] == done["max_s"] == 0.1


def test_fleet_structure_through_a_router_and_nothing_left_running() -> None:
    lines: list[str] = []
    r = strict_json(run_benchmarks(quick=True, only=["fleet"], log=lines.append, tiny=True))
    f = r["fleet"]  # structure only: the figures are this machine's, and it is noisy
    assert f["counts"] == [1, 2] and f["handovers"] == 2
    single = f["single"]
    assert len(single["runs"]) == fleet_bench.BASELINES
    for base in single["runs"]:
        assert base["error"] is None
        assert base["loop"]["period_error_us"]["p99"] > 0
    assert single["p99_us"] > 0 and single["spread"] >= 0
    for run, count in zip(f["runs"], f["counts"], strict=True):
        assert run["vehicles"] == count and run["error"] is None
        assert run["appeared"] == count and 0 <= run["discovery_s"] < run["duration_s"]
        assert run["ready_after_s"] > 0 and run["wall_s"] > run["duration_s"]
        h = run["handover"]
        assert h["first_flying_after_s"] > 0
        assert h["scheduled"] == len(h["times_s"]) == 2
        assert h["completed"] == sum(t is not None for t in h["times_s"])
        assert run["loop"]["period_error_us"]["p99"] > 0 and run["loop_p99_over_single"] > 0
        assert run["router"]["loopback_bytes_per_s_per_vehicle"] > 0
        assert run["router"]["socket_bytes_per_s_per_vehicle"] > 0
        before = run["router"]["with_scans"]  # every scan subscribed, as masters did
        assert before["error"] is None and before["listener"]["samples"] > 0
        assert before["listener"]["bytes"] > 0 and before["socket_bytes_per_s_per_vehicle"] > 0
        assert run["vehicle_guard_hz"]["min"] > 0
        m = run["machine"]
        assert 0 <= m["machine_busy_share"] <= 1 and m["run_cores"] > 0
        assert set(run["meets"]) == {"discovery", "handover", "loop"}
        assert all(isinstance(v, bool) for v in run["meets"].values())
    assert "kind" in f["runs"][0]["handover"]  # a lone vehicle is let go and taken again
    assert set(f["bends_at"]) == set(f["meets"]) == {"discovery", "handover", "loop"}
    assert isinstance(f["meets_target"], bool) and f["discovery_at"] == 2
    assert f["calibration_us"] > 0
    assert lines and lines[0].startswith("fleet: single p99")
    left = [pid for pid in fleet_bench.descendants(os.getpid())
            if "haptic.cli" in fleet_bench._cmdline(pid)]
    assert not left


def test_the_loop_benchs_bare_loop_runs_each_policy_it_can_have(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from bench.loop_bench import POLICIES, _unavailable, bare_loop
    from firmware_iface.realtime import realtime_permitted

    monkeypatch.setenv("DBUS_SYSTEM_BUS_ADDRESS", f"unix:path={tmp_path / 'no-bus'}")
    assert "no system D-Bus" in (_unavailable("rtkit") or "")
    assert (_unavailable("fifo") is None) == realtime_permitted(POLICIES["fifo"][0])
    for policy in ("no_rights_sleep", "no_rights_hybrid"):
        r = strict_json(bare_loop(policy, 0.2))
        assert r["scheduling"]["how"] == "none" and r["scheduling"]["policy"] == "SCHED_OTHER"
        assert r["wait"]["mode"] == POLICIES[policy][1]
        assert r["rate_hz"] > 0 and 0.0 <= r["cpu_share"] <= 1.5
        assert set(r["period_error_us"]) == {"p50", "p99", "p999", "max"}
    if _unavailable("fifo") is None:
        assert bare_loop("fifo", 0.2)["scheduling"]["how"] == "direct"


def test_the_loop_benchs_master_flies_the_vehicle_over_its_link(tmp_path: Path) -> None:
    # the headline loop is measured with its link carrying scans and set points, as a flight
    from bench.loop_bench import _with_link
    from haptic.processes import joystick_process

    with joystick_process([], str(tmp_path / "joystick")) as (path, _):
        r = strict_json(_with_link(path, 3.0, console=False))
    assert r["link"]["scans"] > 0 and r["link"]["setpoints"] > 0, r["link"]


def test_wait_compares_every_wait_at_each_scheduling_and_ends_its_burner() -> None:
    from firmware_iface.realtime import realtime_permitted

    before = set(os.listdir("/proc"))
    r = strict_json(run_benchmarks(quick=True, only=["wait"], tiny=True))["wait"]
    settings = ["normal", "normal_with_burner"] + (["fifo"] if realtime_permitted(50) else [])
    for setting in settings:
        row = r[setting]
        waits = {k for k, v in row.items() if isinstance(v, dict) and "overruns" in v}
        assert waits == {"sleep", "hybrid_self_tuned", "hybrid_50us", "hybrid_150us",
                         "hybrid_300us"}
        assert row["hybrid_150us"]["margin_us"] == pytest.approx(150.0)
        assert row["sleep"]["margin_us"] == 0.0
    assert r["fifo"] is None or r["fifo"]["scheduling"]["policy"] == "SCHED_FIFO"
    assert not [p for p in set(os.listdir("/proc")) - before if "while True" in _cmdline(p)]


def _cmdline(pid: str) -> str:
    """A process's command line ("" when it is gone or not a process)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_text(errors="replace")
    except OSError:
        return ""


def test_network_grid_structure_and_the_rig_is_deterministic() -> None:
    r = strict_json(run_benchmarks(quick=True, only=["network"], tiny=True))["network"]
    cells = r["cells"]
    assert [c["predict"] for c in cells] == ["off", "age", "commands"]
    for c in cells:
        assert c["holds"] and c["collisions"] == 0 and c["min_clearance_m"] >= c["bound_m"]
        assert c["rtt_measured_ms"]["p50"] >= 150.0  # the link was in the path
        assert abs(c["clock_offset_error_ms"]) < 30.0  # the vehicle's clock, found
        assert c["setpoints_lost"] > 0 and c["updates"] > 0
    assert cells[0]["lead_ms"]["p50"] is None and cells[2]["lead_ms"]["p50"] > 150.0
    assert r["targets"]["safety_holds_everywhere"] and r["validation"] == []
    again = strict_json(run_benchmarks(quick=True, only=["network"], tiny=True))["network"]
    keep = ("min_clearance_m", "felt_error_mm", "setpoints_lost", "wall_energy_mj_per_s")
    assert [{k: c[k] for k in keep} for c in again["cells"]] == [
        {k: c[k] for k in keep} for c in cells]
def test_the_sitl_benchmark_runs_only_when_named() -> None:
    """``haptic bench --only sitl`` (108 flights of real firmware): never in the default
    selection, and a tiny run (tests) flies nothing."""
    assert "sitl" in harness.BENCHMARKS and "sitl" in harness.ON_DEMAND
    assert "sitl" not in harness._selection(None)
    assert harness._selection(["sitl"]) == ["sitl"]
    r = strict_json(run_benchmarks(quick=True, only=["sitl"], tiny=True))["sitl"]
    assert r["skipped"].startswith("not run in tests")
