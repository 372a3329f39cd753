"""``haptic sim`` with joystick doubles built from parts (issue 28): ``paper_static`` flown
through the shipped example devices, each served by ``haptic device emulate`` in its own
process (the ODrive axes over slcan, the moteus controllers over CAN-FD between processes, the
Net F/T box on 127.0.0.1) over the falcon-like delta's physics double, comes to rest within
5 mm of where today's joystick double brings it in the same mode.

The scenario is cut to 11 s (the vehicle is at rest at d_sf from about 7 s; a loaded machine
starts the processes late and engages later, so the margin). In admittance the
joystick double's force sensor noise is off ([joystick] force_noise = 0): with it, the vehicle
approaching the point obstacle head-on slides around it one way or the other (the boundary's
tangent is free), so there is no figure to compare with; the Net F/T double has no noise.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="pseudo-terminals as on Linux")

ROOT = Path(__file__).resolve().parents[1]
DEVICES = ROOT / "examples" / "devices"
SCENARIO = ROOT / "examples" / "scenarios" / "paper_static.toml"
DURATION_S = 13.0
JOYSTICK = {"impedance": '[haptic]\nmode = "impedance"\n',
            "admittance": '[haptic]\nmode = "admittance"\n[joystick]\nforce_noise = 0.0\n'}


def _start(*configs: Path) -> subprocess.Popen:
    args = [sys.executable, "-m", "haptic.cli", "sim", "--headless", "--json", "--duration",
            str(DURATION_S)]
    for c in configs:
        args += ["--config", str(c)]
    return subprocess.Popen([*args, "--scenario", str(SCENARIO)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)


def _summary(proc: subprocess.Popen) -> dict:
    try:
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def joystick(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    """Today's joystick double's run in each mode (the two side by side, to keep the suite's
    time: the rest position is the boundary's, whatever the machine's load)."""
    procs = {}
    for mode, text in JOYSTICK.items():
        config = tmp_path_factory.mktemp("joystick") / f"{mode}.toml"
        config.write_text(text)
        procs[mode] = _start(config)
    return {mode: _summary(proc) for mode, proc in procs.items()}


@pytest.mark.parametrize(("example", "mode"), [
    ("odrive-delta.toml", "impedance"),
    ("moteus-delta.toml", "impedance"),
    ("odrive-delta-netft.toml", "admittance"),
])
def test_haptic_sim_through_a_device_of_parts_rests_within_5_mm_of_the_joystick_double(
        joystick: dict[str, dict], example: str, mode: str) -> None:
    if example.startswith("moteus"):
        pytest.importorskip("moteus")
    parts = _summary(_start(DEVICES / example))
    base = joystick[mode]
    for s in (base, parts):
        assert not s["collision"]
        assert math.hypot(*s["final_position"][:2]) == pytest.approx(0.8, abs=0.03)
    assert parts["device"]["frames_ok"] > 1000 * DURATION_S and parts["device"]["frames_bad"] == 0
    if mode == "impedance":
        assert parts["haptic"]["max_force_n"] > 0.0  # the wall was rendered through the joints
    gap = math.dist(parts["final_position"][:2], base["final_position"][:2])
    assert gap < 0.005
