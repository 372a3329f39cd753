"""The delta's compiled hot path (``kinematics._kernel``) and its Python twin
(:meth:`DeltaLinkage.forward_jacobian` on the class) give identical results, bit for bit, on
every mount and both presets, within the joint limits and far outside them, and refuse the same
angles with the same errors."""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import subprocess
import sys
import weakref

import pytest
from hypothesis import given
from hypothesis import strategies as st

from kinematics.delta import AXES, PRESETS, DeltaLinkage
from kinematics.linkage import OutOfReach

pytest.importorskip("kinematics._kernel", reason="the kinematics kernel was not built here")

LINKAGES = {(name, axis): DeltaLinkage(dataclasses.replace(g, axis=axis))
            for name, g in PRESETS.items() for axis in AXES}
python_twin = DeltaLinkage.forward_jacobian


def _bits(result: tuple) -> tuple:
    """The result's floats as their exact bit patterns (so -0.0 and 0.0 differ)."""
    x, J = result
    return tuple(float.hex(v) for v in (*x, *J[0], *J[1], *J[2]))


def _outcome(fn, lk: DeltaLinkage, q: tuple) -> tuple:
    try:
        return ("ok", _bits(fn(q)))
    except (OutOfReach, ValueError) as e:
        return (type(e).__name__, str(e))


def test_instances_use_the_kernel() -> None:
    lk = LINKAGES["falcon-like", "-x"]
    assert type(lk.forward_jacobian).__name__ == "builtin_function_or_method"


@given(st.sampled_from(sorted(LINKAGES)), st.data())
def test_within_the_limits_the_kernel_is_the_twin_bit_for_bit(key: tuple, data: st.DataObject
                                                               ) -> None:
    lk = LINKAGES[key]
    q = tuple(data.draw(st.floats(lo, hi)) for lo, hi in lk.joint_limits_rad)
    assert _outcome(lk.forward_jacobian, lk, q) == _outcome(
        lambda v: python_twin(lk, v), lk, q)


@given(st.sampled_from(sorted(LINKAGES)),
       st.tuples(*[st.floats(allow_nan=True, allow_infinity=True)] * 3))
def test_anywhere_the_kernel_is_the_twin_or_refuses_as_it_does(key: tuple, q: tuple) -> None:
    """Any angles: the same figures, or the same refusal (unassemblable, not finite)."""
    lk = LINKAGES[key]
    assert _outcome(lk.forward_jacobian, lk, q) == _outcome(
        lambda v: python_twin(lk, v), lk, q)


def test_the_same_refusals_by_name() -> None:
    lk = LINKAGES["falcon-like", "-x"]
    for fn in (lk.forward_jacobian, lambda v: python_twin(lk, v)):
        with pytest.raises(ValueError, match="joint angles must be finite"):
            fn((math.nan, 0.0, 0.0))
        with pytest.raises(OutOfReach, match="cannot be assembled"):
            fn((-3.0, 0.0, 0.0))
        with pytest.raises(TypeError):
            fn(("a", 0.0, 0.0))
    assert _bits(lk.forward_jacobian([0.1, 0.2, 0.3])) == _bits(python_twin(lk, (0.1, 0.2, 0.3)))


def test_a_linkage_and_its_kernel_are_collected() -> None:
    """The kernel holds the linkage's refusals, a cycle the collector must see through."""
    lk = DeltaLinkage(PRESETS["omega-like"])
    ref = weakref.ref(lk)
    del lk
    gc.collect()
    assert ref() is None


def test_ebsm_kernel_python_forces_the_twin() -> None:
    code = ("from kinematics.delta import KERNEL, preset; "
            "print(KERNEL is None, type(preset('falcon-like').forward_jacobian).__name__)")
    env = os.environ | {"EBSM_KERNEL": "python"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.split() == ["True", "method"]
