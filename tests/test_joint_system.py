"""``haptic sim`` with the ODrive double (issue 28): the scenario flown in impedance through
three simulated ODrive axes on a direct linkage, served by ``haptic device emulate --transport
slcan`` in its own process, comes to rest within 5 mm of where today's joystick double brings
it."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="pseudo-terminals as on Linux")

ROOT = Path(__file__).resolve().parents[1]
ODRIVE = ROOT / "examples" / "devices" / "odrive-direct.toml"
SCENARIO = """
name = "static approach"
duration = 7.0
dims = 2

[ebsm]
v_max = 0.5
d_sf = 0.8

[scanner]
rate_hz = 100.0

[vehicle]
position = [1.5, 0.0]
yaw_deg = 180.0

[[world.obstacles]]
kind = "point"
position = [0.0, 0.0]

[operator]
v_ref = [[0.0, 0.5, 0.0]]
"""


def _sim(*configs: Path, scenario: Path) -> dict:
    args = [sys.executable, "-m", "haptic.cli", "sim", "--headless", "--json"]
    for c in configs:
        args += ["--config", str(c)]
    proc = subprocess.run([*args, "--scenario", str(scenario)], capture_output=True, text=True,
                          timeout=180, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_haptic_sim_with_the_odrive_double_rests_within_5_mm_of_the_joystick_double(
        tmp_path: Path) -> None:
    scenario = tmp_path / "static.toml"
    scenario.write_text(SCENARIO)
    impedance = tmp_path / "impedance.toml"
    impedance.write_text('[haptic]\nmode = "impedance"\n')
    joystick = _sim(impedance, scenario=scenario)
    odrive = _sim(ODRIVE, scenario=scenario)
    for s in (joystick, odrive):
        assert not s["collision"]
        assert math.hypot(*s["final_position"][:2]) == pytest.approx(0.8, abs=0.03)
    assert odrive["haptic"]["max_force_n"] > 0.0  # the wall was rendered through the joints
    assert odrive["device"]["frames_ok"] > 1000 and odrive["device"]["frames_bad"] == 0
    gap = math.dist(odrive["final_position"][:2], joystick["final_position"][:2])
    assert gap < 0.005
