"""Scans crafted to be expensive (SPEC §8, worst case): what a fuzz campaign sent the master,
what a squeezed or blinded vehicle sees, and the largest scans the wire carries. The benchmarks
build them and tick against them; ``tests/test_budget.py`` checks each is rejected at decode,
refused over its budget, or bounded."""

from __future__ import annotations

import math
import struct

import numpy as np

from firmware_iface import vehicle_messages as vm


def wire_scan(beams: int, rows: int, az0: float, daz: float, el0: float, de: float,
              ranges: np.ndarray) -> bytes:
    """A scan message as it comes off the wire, header fields as given (none checked)."""
    meta = struct.pack("<HHffffff", beams, rows, az0, daz, el0, de, 0.0, 30.0)
    return (struct.pack("<4sBBHQI", vm.MAGIC, vm.VERSION, int(vm.Kind.SCAN), 0, 1, 1) + meta
            + np.asarray(ranges, dtype="<f4").tobytes())


def crafted_scans() -> dict[str, bytes]:
    """Name -> wire bytes of each crafted scan."""
    rng = np.random.default_rng(3)
    lidar = (-2.356, 0.004363)  # 1081 beams over 270 degrees
    return {
        # 6.4 KB: 2 beams x 800 rows, zero angle steps, all -inf (froze a loop for 29 s)
        "zero_steps_2x800": wire_scan(2, 800, 0.0, 0.0, 0.0, 0.0, np.full(1600, -np.inf)),
        # the same with steps just above degenerate
        "tiny_steps_2x800": wire_scan(2, 800, 0.0, 2e-5, -0.008, 2e-5, np.full(1600, -np.inf)),
        # 848 bytes: 200 beams a hair apart, all inside d_sf
        "hair_apart_200": wire_scan(200, 1, 0.0, 2e-5, 0.0, 0.0, np.full(200, 0.5)),
        # surrounded at 0.3 m by a 1081-beam 270-degree scanner
        "surrounded_1081": wire_scan(1081, 1, *lidar, 0.0, 0.0, np.full(1081, 0.3)),
        # every beam closer than the sensor can measure
        "minus_inf_1081": wire_scan(1081, 1, *lidar, 0.0, 0.0, np.full(1081, -np.inf)),
        # every REP 117 value and invalid ones, shuffled
        "mixed_1081": wire_scan(1081, 1, *lidar, 0.0, 0.0, rng.choice(
            [0.3, math.nan, math.inf, -math.inf, 0.0, -1.0, 0.79, 5.0], 1081)),
        # a camera of 72 x 64 over 90 x 172 degrees, random ranges mostly inside d_sf
        "camera_72x64": wire_scan(72, 64, -0.785, 0.0218, -1.5, 0.0469,
                                  rng.uniform(0.0, 3.0, 72 * 64)),
        # a 3-D lidar of 256 x 64 inside a box of 0.4 m
        "box_256x64": wire_scan(256, 64, -math.pi, 2 * math.pi / 256, -0.26, 0.0082,
                                np.full(256 * 64, 0.4)),
        # 65 535 beams over a full turn, random ranges, some inside d_sf
        "random_65535": wire_scan(65535, 1, -math.pi, 2 * math.pi / 65535, 0.0, 0.0,
                                  rng.uniform(0.2, 5.0, 65535)),
        # 256 x 256 all -inf: a depth camera pressed against a wall
        "pressed_256x256": wire_scan(256, 256, -0.5, 0.004, -0.5, 0.004,
                                     np.full(65536, -np.inf)),
    }
