"""Offline closed-loop simulation of vehicle + scanner + EBSM (``haptic simulate``).

Deterministic and clock-free: the scanner samples the world at its rate, the boundary is rebuilt
from each scan, Algorithm 1 modulates the scripted command every step, and the vehicle tracks
the set point. The true clearance comes from the world's geometry, never from the scan.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from ebsm.boundary import Boundary, build_boundary
from ebsm.geometry import ScanGrid
from ebsm.modulation import Modulation, modulate
from ebsm.params import EbsmParams
from sim_device.params import ScannerParams, VehicleParams
from sim_device.scanner import Scanner
from sim_device.summary import RunTracker
from sim_device.vehicle import Vehicle, yaw_matrix
from sim_device.world import World

COLUMNS = (
    "t",
    "x",
    "y",
    "z",
    "vx",
    "vy",
    "vz",
    "vref_x",
    "vref_y",
    "vref_z",
    "vstar_x",
    "vstar_y",
    "vstar_z",
    "min_range",
    "E_p",
    "E_k_hat",
    "E_d",
    "clearance",
)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Everything a closed-loop run needs; vectors are 3-D (z = 0 in 2-D scenes)."""

    name: str
    duration_s: float
    dt_s: float
    dims: int
    ebsm: EbsmParams
    scanner: ScannerParams
    vehicle: VehicleParams
    world: World
    v_ref_rows: tuple[tuple[float, ...], ...]


@dataclasses.dataclass(frozen=True)
class RunResult:
    """The trace of a run (one row per step, :data:`COLUMNS`; no rows when it was not kept)
    and its summary (SPEC §6)."""

    trace: np.ndarray
    summary: dict


TRACE_CHUNK_ROWS = 4096
"""Rows of trace filled before they are handed on: a run's memory is one chunk plus what is
kept, never ``duration / dt`` rows allocated up front."""

RowSink = Callable[[np.ndarray], None]


class Trace:
    """A run's trace of ``steps`` rows, filled a chunk of ``TRACE_CHUNK_ROWS`` at a time:
    each full chunk goes to ``on_rows`` and, with ``keep``, into what :meth:`kept` returns."""

    def __init__(self, steps: int, on_rows: RowSink | None, keep: bool) -> None:
        self.steps = steps
        self.on_rows = on_rows
        self.keep = keep
        self._chunk = np.zeros((min(steps, TRACE_CHUNK_ROWS), len(COLUMNS)))
        self._kept: list[np.ndarray] = []

    def row(self, k: int) -> np.ndarray:
        """The row of step ``k``, to fill."""
        return self._chunk[k % TRACE_CHUNK_ROWS]

    def filled(self, k: int) -> None:
        """Step ``k``'s row is complete: hand the chunk on when it is full or the run ends."""
        if (k + 1) % TRACE_CHUNK_ROWS and k + 1 != self.steps:
            return
        rows = self._chunk[: k % TRACE_CHUNK_ROWS + 1]
        if self.on_rows is not None:
            self.on_rows(rows)
        if self.keep:
            self._kept.append(rows.copy())

    def kept(self) -> np.ndarray:
        """Every row kept (none without ``keep``)."""
        return np.concatenate(self._kept) if self._kept else np.zeros((0, len(COLUMNS)))


class Schedule:
    """Piecewise-constant rows ``[t, values...]`` as 3-vectors, zero before the first row."""

    def __init__(self, rows: tuple[tuple[float, ...], ...] | list, dims: int) -> None:
        arr = np.asarray(rows, dtype=float).reshape(len(rows), -1) if rows else np.zeros((0, 4))
        self.times = arr[:, 0]
        self.values = np.zeros((arr.shape[0], 3))
        self.values[:, :dims] = arr[:, 1 : dims + 1]

    def at(self, t_s: float) -> np.ndarray:
        """The value holding at time ``t_s``."""
        k = int(np.searchsorted(self.times, t_s, side="right")) - 1
        return self.values[k] if k >= 0 else np.zeros(3)


def scan_grid(params: ScannerParams) -> ScanGrid:
    """The beam grid of a scanner config."""
    return ScanGrid.from_fov(params.fov_deg, params.beams, params.rows, params.fov_el_deg)


def scenario_scanner(scenario: Scenario) -> Scanner:
    """The simulated range sensor of a scenario's ``[scanner]``."""
    s = scenario.scanner
    return Scanner(scan_grid(s), s.range_min, s.range_max, s.noise_std, s.seed)


def scenario_vehicle(scenario: Scenario) -> Vehicle:
    """The simulated vehicle of a scenario's ``[vehicle]``, where it starts (world
    frame, the scenario's ``dims`` components, the rest zero)."""
    sc = scenario
    pos, vel = np.zeros(3), np.zeros(3)
    pos[: sc.dims] = sc.vehicle.position[: sc.dims]
    vel[: sc.dims] = sc.vehicle.velocity[: sc.dims]
    return Vehicle(pos, vel, sc.vehicle.tracking, sc.vehicle.tau, sc.vehicle.dead_time)


Modulator = Callable[[np.ndarray, Boundary], Modulation]


def run(scenario: Scenario, modulator: Modulator = modulate, on_rows: RowSink | None = None,
        keep_trace: bool = True) -> RunResult:
    """Simulate a scenario; returns its trace and summary.

    ``modulator`` maps (body-frame ``v_ref``, boundary) to a :class:`Modulation`; the default
    is Algorithm 1 (benchmarks pass baselines such as a linear CBF). The trace is written as
    it goes: every filled chunk of rows goes to ``on_rows`` (a CSV writer, say) and is kept in
    the result only with ``keep_trace``.
    """
    sc = scenario
    steps = round(sc.duration_s / sc.dt_s)
    scanner = scenario_scanner(sc)
    vehicle = scenario_vehicle(sc)
    rot = yaw_matrix(math.radians(sc.vehicle.yaw_deg))
    schedule = Schedule(sc.v_ref_rows, sc.dims)
    scan_every = (
        1 if sc.scanner.rate_hz <= 0 else max(1, round(1.0 / (sc.scanner.rate_hz * sc.dt_s)))
    )
    radius = sc.ebsm.vehicle_radius

    trace = Trace(steps, on_rows, keep_trace)
    boundary: Boundary = Boundary.free(sc.ebsm)
    min_range = math.inf
    memo_key: tuple | None = None
    mod: Modulation | None = None
    tracker = RunTracker(sc.world, vehicle.position_m, radius)
    yaw = math.radians(sc.vehicle.yaw_deg)
    for k in range(steps):
        t = k * sc.dt_s
        row = trace.row(k)
        if k % scan_every == 0:
            scan = scanner.scan(sc.world, t, vehicle.position_m, yaw)
            boundary = build_boundary(scan, sc.ebsm)
            finite = scan.ranges_m[~np.isnan(scan.ranges_m)]
            min_range = float(finite.min()) if finite.size else math.inf
            memo_key = None
        v_ref_body = schedule.at(t)
        key = (id(boundary), v_ref_body.tobytes())
        if key != memo_key or mod is None:
            mod = modulator(v_ref_body, boundary)
            memo_key = key
        v_star_world = rot @ mod.v_star
        before = vehicle.position_m
        row[0] = t
        row[1:4] = before
        vehicle.step(v_star_world, sc.dt_s)
        row[4:7] = vehicle.velocity_mps
        row[7:10] = rot @ v_ref_body
        row[10:13] = v_star_world
        row[13] = min_range
        row[14:17] = (mod.e_p, mod.e_k_hat, mod.e_d)
        row[17] = tracker.step(before, vehicle.position_m, vehicle.velocity_mps, t + sc.dt_s)
        trace.filled(k)
    summary = tracker.summary(sc.name, sc.ebsm.shape, vehicle.position_m, vehicle.velocity_mps)
    return RunResult(trace.kept(), summary)
