"""The tutorials as tests (nbmake): which XLA flags each notebook's kernel runs under.

The test run's flags (`tests/conftest.py`: LLVM -O0, no fusion emitters) compile faster,
and the kernels inherit them; but code compiled at -O0 also runs slower, which only
notebooks that spend their time running rather than compiling notice. Those run at
XLA's defaults. Measured alone (each notebook in a fresh kernel, 2-core machine, wall
seconds at the defaults against the test flags): 01-04 19-23 against 14-17, 05 109
against 60, 06 65 against 47, 07 70 against 72 (its programs pass their own options),
08 22 against 60 (~4e8 quaternion products in the ray marcher; 81-102 s inside the
full suite).
"""

import os

import pytest

RUN_AT_XLA_DEFAULTS = frozenset({"08_quaternion_julia_sets.ipynb"})


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    flags = os.environ.get("QUATJAX_TEST_XLA_FLAGS")
    if not flags or item.path.name not in RUN_AT_XLA_DEFAULTS:
        return (yield)
    # the kernel starts inside this call and takes the environment as it is then (the
    # same stripping as `tests/helpers.xla_flags_as_shipped`, which this folder cannot
    # import when run on its own)
    saved = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = " ".join(saved.replace(flags, "").split())
    try:
        return (yield)
    finally:
        os.environ["XLA_FLAGS"] = saved
