"""Build of the optional compiled kernel; everything else is in pyproject.toml.

``ebsm._kernel`` is the C twin of ``ebsm/polytope.py`` (identical results, bit for bit). It is
optional: where no C compiler is found the install goes on and the Python twin is used.
``-ffp-contract=off`` keeps the compiler from fusing multiplies and adds, which would round
differently from the Python twin.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "ebsm._kernel",
            ["ebsm/_kernel.c"],
            optional=True,
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math", "-std=c99"],
        )
    ]
)
