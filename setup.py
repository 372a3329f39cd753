"""Build of the optional compiled kernels; everything else is in pyproject.toml.

``ebsm._kernel`` is the C twin of ``ebsm/polytope.py`` and ``ebsm/beams.py``, and
``kinematics._kernel`` of the delta's forward kinematics and Jacobian (identical results, bit for
bit). They are optional: where no C compiler is found the install goes on and the Python twins
are used.
``-ffp-contract=off`` keeps the compiler from fusing multiplies and adds, which would round
differently from the Python twin.
"""

from setuptools import Extension, setup

FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math", "-std=c99"]

setup(
    ext_modules=[
        Extension(
            "ebsm._kernel",
            ["ebsm/_kernel.c"],
            optional=True,
            extra_compile_args=FLAGS,
        ),
        Extension(
            "kinematics._kernel",
            ["kinematics/_kernel.c"],
            optional=True,
            extra_compile_args=FLAGS,
        ),
    ]
)
