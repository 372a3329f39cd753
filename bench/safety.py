"""The ``safety`` benchmark (SPEC §8): EBSM halfspace, EBSM radial and a linear CBF flown
closed loop through the same seeded random scenes.

Each scene starts the vehicle at the origin (yaw 0) with a goal 6-10 m away among random
points, discs, walls and boxes; the pilot holds ``v_max`` toward the goal (body frame), tracking
is perfect, the scanner is a 360-degree ring of 360 beams sampled every step (``rate_hz = 0``),
``dt = 0.02`` s, 30 s. Scenes are numbered from 0 (quick flies the first 10, full the first
100, so quick is a prefix of full). Runs are independent, so they are spread over the cores.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import multiprocessing

import numpy as np

from bench.baselines import default_alpha_per_s, linear_cbf
from bench.scenes import goal_scene
from bench.timing import FULL, QUICK, TINY, available_cpus, size
from ebsm.modulation import modulate
from ebsm.params import EbsmParams
from sim_device.closed_loop import Scenario, run
from sim_device.params import ScannerParams, VehicleParams

METHODS = ("ebsm_halfspace", "ebsm_radial", "linear_cbf")
DT_S = 0.02
SCANNER = ScannerParams(fov_deg=360.0, beams=360, rate_hz=0.0)
REACHED_M = 0.25
SERIAL_MAX_JOBS = 6
SIZES = {TINY: (2, 12.0), QUICK: (10, 30.0), FULL: (100, 30.0)}


@dataclasses.dataclass(frozen=True)
class Job:
    """One closed-loop run: scene ``seed`` flown with ``method`` for ``duration_s`` seconds."""

    seed: int
    method: str
    duration_s: float


def scenario_for(job: Job, params: EbsmParams) -> tuple[Scenario, np.ndarray]:
    """The scenario of a job and its goal (m, world frame, 2-D)."""
    scene = goal_scene(job.seed, params.d_sf)
    goal = np.array(scene.goal_m)
    v_ref = params.v_max * goal / float(np.linalg.norm(goal))
    shape = "radial" if job.method == "ebsm_radial" else "halfspace"
    sc = Scenario(
        name=f"safety-{job.seed}",
        duration_s=job.duration_s,
        dt_s=DT_S,
        dims=2,
        ebsm=dataclasses.replace(params, shape=shape),
        scanner=SCANNER,
        vehicle=VehicleParams(position=[0.0, 0.0], velocity=[0.0, 0.0], yaw_deg=0.0),
        world=scene.world,
        v_ref_rows=((0.0, float(v_ref[0]), float(v_ref[1])),),
    )
    return sc, goal


def run_job(job: Job) -> dict:
    """Fly one job; returns its minimum clearance (m), collision flag and progress.

    Progress is the fraction of the initial distance to the goal covered at the closest
    approach, in [0, 1] (the command is held after the goal, so the end point is not used).
    """
    params = EbsmParams()
    sc, goal = scenario_for(job, params)
    modulator = modulate
    if job.method == "linear_cbf":
        modulator = linear_cbf(default_alpha_per_s(params.v_max, params.d_sf))
    result = run(sc, modulator)
    xy = np.vstack((result.trace[:, 1:3], result.summary["final_position"][:2]))
    closest = float(np.linalg.norm(xy - goal, axis=1).min())
    d0 = float(np.linalg.norm(goal))
    return {
        "seed": job.seed,
        "method": job.method,
        "min_distance": result.summary["min_distance"],
        "collision": result.summary["collision"],
        "progress": float(np.clip((d0 - closest) / d0, 0.0, 1.0)),
        "reached": closest <= REACHED_M,
    }


def run_jobs(jobs: list[Job]) -> list[dict]:
    """Results of ``jobs`` in order, in worker processes when more than one core is available.

    Workers are spawned, not forked (safe beside the threads of a zenoh session); a script that
    calls this needs the ``if __name__ == "__main__":`` guard, and without it the jobs run
    serially here instead.
    """
    workers = max(1, min(available_cpus(), len(jobs)))
    if workers == 1 or len(jobs) <= SERIAL_MAX_JOBS:
        return [run_job(j) for j in jobs]
    ctx = multiprocessing.get_context("spawn")
    try:
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            return list(pool.map(run_job, jobs, chunksize=1))
    except concurrent.futures.process.BrokenProcessPool:
        return [run_job(j) for j in jobs]


def summarize(results: list[dict], params: EbsmParams) -> dict:
    """Per-method aggregates of run results: clearance (m), collisions, Lemma 1 violations,
    mean progress and goals reached."""
    floor = params.d_sf - params.v_max * DT_S
    out = {}
    for method in METHODS:
        rows = [r for r in results if r["method"] == method]
        dist = np.array([math.inf if r["min_distance"] is None else r["min_distance"]
                         for r in rows])
        worst = int(np.argmin(dist))
        out[method] = {
            "min_clearance_m": float(dist.min()),
            "worst_scene": rows[worst]["seed"],
            "mean_min_clearance_m": float(dist.mean()),
            "collisions": sum(bool(r["collision"]) for r in rows),
            "violations": int(np.count_nonzero(dist < floor)),
            "mean_progress": float(np.mean([r["progress"] for r in rows])),
            "reached_goal": sum(bool(r["reached"]) for r in rows),
        }
    return out


def safety(quick: bool) -> dict:
    """Minimum clearance, collisions, violations of ``d_sf - v_max dt`` and mean progress of
    each method over the same fixed random scenes."""
    params = EbsmParams()
    scenes, duration = SIZES[size(quick)]
    jobs = [Job(seed, method, duration) for seed in range(scenes) for method in METHODS]
    results = run_jobs(jobs)
    alpha = default_alpha_per_s(params.v_max, params.d_sf)
    return {
        "scenes": scenes,
        "setup": f"goal 6-10 m away among 4-9 random points/discs/walls/boxes, pilot v_max "
                 f"toward the goal, perfect tracking, 360-degree 360-beam scanner every step, "
                 f"dt {DT_S} s, {duration:g} s",
        "d_sf_m": params.d_sf,
        "v_max_mps": params.v_max,
        "violation_threshold_m": params.d_sf - params.v_max * DT_S,
        "linear_cbf_alpha_per_s": alpha,
        "linear_cbf_alpha_rule": "alpha = v_max / d_sf",
        "progress": "fraction of the initial distance to the goal covered at closest approach",
        **summarize(results, params),
    }
