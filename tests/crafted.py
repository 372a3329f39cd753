"""Crafted inputs of the fuzz campaign (issue 13) that several test modules replay.

Each config row is ``(TOML text, the start of the one-line reason, id)``: what a file with that
text must be refused with by ``haptic config check`` and by every command that runs a config.
"""

from __future__ import annotations

CONFIG_ROWS: list[tuple[str, str, str]] = [
    ("[ebsm]\nd_sf = 1e308\n", "[ebsm] d_sf must be <= 100", "d_sf"),
    ("[ebsm]\nv_max = 1e308\n", "[ebsm] v_max must be <= 50", "v_max"),
    ("duration = 1e9\n", "duration / dt must be at most 1e+08 steps", "duration"),
    ("dt = 1e-300\n", "duration / dt must be at most 1e+08 steps", "dt"),
    ("[scanner]\nbeams = 100000000\n", "[scanner] beams x rows must be at most 65536", "beams"),
    ("[scanner]\nbeams = 65536\nrows = 64\n", "[scanner] beams x rows must be at most 65536",
     "beams-rows"),
    ("[haptic]\nk_s = 1e-300\n", "[haptic] k_s must be >= 0.0001", "k_s"),
    ("[haptic]\nrate_hz = 0.5\n", "[haptic] rate_hz must be >= 1", "slow-rate"),
    ("[haptic]\nrate_hz = 20000.0\n", "[haptic] rate_hz must be <= 10000", "fast-rate"),
    ("[haptic]\nrate_hz = 1" + "0" * 400 + "\n", "invalid value: int too large", "huge-int"),
    ("[operator]\nv_ref = " + "[" * 5000 + "]" * 5000 + "\n", "invalid TOML: nested too deeply",
     "deep-nesting"),
]

DEVICE_LIMIT_ROW = ("[haptic]\nmax_force = 1000.0\n", "[haptic] max_force must be <=",
                    "force-above-device")
"""A file every field of which parses but that the device cannot render: refused by the
device-limit checks, which ``config check`` runs and so must every command."""
