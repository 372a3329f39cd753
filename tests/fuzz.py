"""The fuzz campaign's settings and mutators (issue 13), shared by ``tests/test_fuzz.py``.

Every decoder and file reader is fuzzed from valid inputs mutated byte by byte, with special
floats spliced in, cut short or grown. CI runs a small number of examples per test; set
``HAPTIC_FUZZ_EXAMPLES`` to run the campaign at size (``HAPTIC_FUZZ_EXAMPLES=10000 pytest -m
fuzz``). Examples are derandomized, so a size always tries the same inputs.
"""

from __future__ import annotations

import math
import os
import struct

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

FUZZ_EXAMPLES_ENV = "HAPTIC_FUZZ_EXAMPLES"
FLOAT32_MAX = 3.4028234663852886e38

SPECIAL_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 1e-300, 3.4e38,
                  1e-45, 2 * math.pi, math.pi / 2 + 1e-3, -1.0)


def fuzz(ci_examples: int) -> settings:
    """Hypothesis settings of one fuzz test: ``ci_examples`` unless the environment asks for
    more (or fewer) with ``HAPTIC_FUZZ_EXAMPLES``."""
    examples = int(os.environ.get(FUZZ_EXAMPLES_ENV) or ci_examples)
    return settings(max_examples=examples, derandomize=True, deadline=None, database=None,
                    suppress_health_check=list(HealthCheck))


def _splice_float(buf: bytearray, at: int, value: float, fmt: str) -> None:
    size = struct.calcsize(fmt)
    if size == 4 and math.isfinite(value) and abs(value) > FLOAT32_MAX:
        value = math.copysign(FLOAT32_MAX, value)
    if len(buf) >= size:
        at %= len(buf) - size + 1
        buf[at : at + size] = struct.pack(fmt, value)


@st.composite
def mutated(draw: st.DrawFn, valid: st.SearchStrategy[bytes]) -> bytes:
    """One of ``valid``'s inputs with 0-4 mutations: a byte set, a float32 or float64 (special
    values first) written at any offset, the tail cut or grown."""
    buf = bytearray(draw(valid))
    floats = st.sampled_from(SPECIAL_FLOATS) | st.floats(width=32)
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(("byte", "f32", "f64", "cut", "grow")))
        at = draw(st.integers(0, max(0, len(buf) - 1)))
        if op == "byte" and buf:
            buf[at] = draw(st.integers(0, 255))
        elif op in ("f32", "f64"):
            _splice_float(buf, at, draw(floats), "<f" if op == "f32" else "<d")
        elif op == "cut":
            del buf[at:]
        else:
            buf += draw(st.binary(max_size=24))
    return bytes(buf)


def one_line(reason: str) -> bool:
    """A rejection's reason as the user sees it: one non-empty line."""
    return bool(reason) and "\n" not in reason
