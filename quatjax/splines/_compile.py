"""XLA options for programs that quatjax compiles on its own, and when it does; and the
values under one eager `jax.vmap` (`_eager_trace`, `_batched_values`), for the fit's
threads and for messages that name a batch's member.

An eager fit (or energy) is compiled as one program at the top level, where compiler
options apply; inside a caller's `jit`, `grad` or other transformation it is part of
the caller's program, whose options are the caller's (JAX refuses options on a nested
`jit`).
"""

from __future__ import annotations

import functools
import os
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


def _compiled_on_its_own() -> bool:
    """Whether quatjax's program (the fit's, `energy`'s) is compiled on its own: called
    eagerly, or under eager `jax.vmap`s only (whose batched program then runs at the
    top level); not inside a `jit`, `grad` or other transformation (even with concrete
    arguments, as from a closure), where it is part of the caller's program."""
    try:
        from jax._src import core
        from jax._src.interpreters import batching

        trace = core.trace_ctx.trace
        while isinstance(trace, batching.BatchTrace):
            trace = trace.parent_trace
        return isinstance(trace, core.EvalTrace)
    except Exception:  # JAX's internals moved: the fit is then compiled as the caller's
        return False


# XLA options for the fit's (and `energy`'s) program where it is compiled on its own
# (an eager call, or one under eager `vmap`s; inside the caller's `jit` or `grad` it is
# part of the caller's program, whose options are the caller's: JAX refuses them on a
# nested `jit`). On XLA's CPU backend, its newer "fusion emitters" and LLVM's -O2 spend
# most of the fit's compile time on ~400 small kernels. Measured on a 2-core machine
# (trace and lowering ~1.5 s apart): 10 keys compiled in 8.7-8.9 s with the defaults,
# 5.1-5.7 s without the fusion emitters and 4.3 s also at -O1; 1000 keys 5.6-6.4 /
# 3.5-3.8 / 3.2-3.6 s; 10^4 keys 6.5-7.4 / 4.8-6.8 / 3.9-5.5 s; the compiled fits
# ran equally fast (median ratios 0.98-1.01 in alternating runs at 1000 and 10^4
# keys, 1.006 for 1000 vmapped fits of 20 keys) and agreed to 1.5e-13. -O0
# compiled in 2.2 s but ran 1.8x slower. A first eager call on 10 keys (trace,
# compile, solve) took 9.0-9.7 s before, 5.0-5.4 s after; an eager vmap over 6 of
# them 16.4 s before, 10.3 s after.
#
# And the fit's small products and reductions on the calling thread: Eigen's threaded
# matrix products and XLA's YNNPACK fusions (of dots and reductions) pay more for
# handing work to other threads than the work costs. A scan of 1000 products of batches
# of 100 6 x 6 matrices took ~50 us a step, 7 us with Eigen on one thread; their sums of
# products ~80 us, 6 us without the YNNPACK fusions. Whole fits (medians of 7-11
# alternating runs in one process, against the two options above alone): the vmapped
# 1000 x 20 batch of 60-degree walks 0.87-0.95x the time (four sets), of random
# rotations 0.81-0.89x (three), 100, 1000 and 10^4 keys 0.90x, 0.86x and 0.91x (and
# 0.82-1.01x in three sets with the sweep in parts then tried: docs/performance.md);
# Eigen on one thread alone gave 0.92-0.97x on the batch; compile times within their
# noise (10 keys 6.1-7.2 s, the batch 8.6-11.1 s, either way, fresh processes).
# Rejected: XLA's preset for fast compiles (`xla_cpu_opt_preset=
# CPU_OPT_PRESET_FAST_COMPILE`) on top of these: compile times within their noise (10 /
# 100 / 1000 / 10^4 keys 4.2 / 5.9 / 6.8 / 7.8 s against 4.5 / 5.2 / 6.3 / 8.0 s), the
# fits 1.17-1.32x slower and the 1000 x 20 batches 1.05x (walks) and 1.17x (random
# rotations), medians of 7 alternating runs in one process. (At the test run's -O0 it
# cuts compile times by a third: `tests/conftest.py`.)
_COMPILER_OPTIONS = {
    "cpu": {
        "xla_cpu_use_fusion_emitters": False,
        "xla_backend_optimization_level": 1,
        "xla_cpu_multi_thread_eigen": False,
        "xla_cpu_experimental_ynn_fusion_type": "",
    },
}


def _set_in_xla_flags(name: str) -> bool:
    """Whether the user's `XLA_FLAGS` set the option `name` (`--name=value`, `--name`)."""
    return any(
        flag == f"--{name}" or flag.startswith(f"--{name}=")
        for flag in os.environ.get("XLA_FLAGS", "").split()
    )


@functools.cache
def _accepted_options(backend: str) -> tuple[tuple[str, Any], ...]:
    # An option given in `XLA_FLAGS` is the user's choice and stays theirs: compiler
    # options passed to `jax.jit` would override it for the fit's program.
    options = {
        name: value
        for name, value in _COMPILER_OPTIONS.get(backend, {}).items()
        if not _set_in_xla_flags(name)
    }
    if not options:  # nothing to probe (no device touched)
        return ()
    try:
        x = jax.device_put(np.float32(0), jax.devices(backend)[0])
    except Exception:  # no such backend
        return ()
    accepted = []
    for name, value in options.items():
        try:  # each probed once on a trivial program, on that backend
            jax.jit(lambda x: x + 1, compiler_options={name: value}).lower(x).compile()
        except Exception:  # an older jax (no `compiler_options`) or XLA (no such option)
            continue
        accepted.append((name, value))
    return tuple(accepted)


def compiler_options(backend: str | None = None) -> dict[str, Any]:
    """XLA compiler options that compile the fit faster on `backend` (default: JAX's).

    An eager `fit_minimal_acceleration` call uses them; inside your own `jax.jit`
    the fit is part of your program, compiled with your options, so pass these:
    `jax.jit(f, compiler_options=quatjax.splines.compiler_options())`. On CPU they
    turn off XLA's fusion emitters and compile at LLVM -O1 (the fit compiles in
    ~40% less time and runs as fast), and run Eigen's matrix products on one thread
    and XLA's reductions without YNNPACK (the fit's are small: 0.81-0.95x the time of a
    vmapped batch). Options that `XLA_FLAGS` sets (read at the first call) are left
    to it. Empty where no option is known to help; an option this JAX or XLA does not
    take is left out.
    """
    return dict(_accepted_options(backend or jax.default_backend()))


def jit_with_options(fn, options: dict[str, Any]):
    """`fn` as one program (`equinox.filter_jit`) compiled with XLA `options`
    (`compiler_options()`; none where empty): the eager fits' programs."""
    return eqx.filter_jit(fn, compiler_options=options) if options else eqx.filter_jit(fn)


def compiled(fn):
    """`fn` as one compiled program (`equinox.filter_jit`): with `compiler_options()`
    where it is compiled on its own (eagerly, or under eager `jax.vmap`s), inlined
    into the caller's program otherwise (`jit`, `grad`, ...)."""
    plain = eqx.filter_jit(fn)

    @functools.cache
    def alone(backend: str):
        options = compiler_options(backend)
        return jit_with_options(fn, options) if options else plain

    @functools.wraps(fn)
    def call(*args, **kwargs):
        program = alone(jax.default_backend()) if _compiled_on_its_own() else plain
        return program(*args, **kwargs)

    return call


def _eager_trace(cpu_only: bool = True):
    """The trace of one eager `jax.vmap` around the fit (a batch trace whose parent is
    the eager one), on CPU unless `cpu_only=False`; `None` elsewhere, and where JAX's
    internals have moved."""
    if cpu_only and jax.default_backend() != "cpu":
        return None
    try:
        from jax._src import core
        from jax._src.interpreters import batching

        trace = core.trace_ctx.trace
        if not isinstance(trace, batching.BatchTrace):
            return None
        if not isinstance(trace.parent_trace, core.EvalTrace):
            return None
        return trace if trace.axis_data.spmd_name is None else None
    except Exception:
        return None


def _batched_values(trace, data: tuple):
    """`data`'s values under the eager `vmap` of `trace`, with the batch along axis 0
    (unbatched ones broadcast); `None` for values on several devices (where threads
    would replicate the outputs that the sharded program keeps sharded), for tracers of
    other transformations, and where JAX's internals have moved."""
    try:
        from jax._src import core
        from jax._src.interpreters import batching

        values = []
        for x in data:
            axis = None
            if isinstance(x, batching.BatchTracer) and x._trace is trace:
                x, axis = x.val, x.batch_dim
                axis = axis if isinstance(axis, int) else None  # an unbatched tracer
            if isinstance(x, jax.core.Tracer):
                return None
            if isinstance(x, jax.Array) and len(x.sharding.device_set) > 1:
                return None  # a batch sharded over devices: the devices run it in parallel
            values.append((x, axis))
        size = trace.axis_data.size
        with core.set_current_trace(trace.parent_trace):  # concrete values, computed now
            return [
                jnp.broadcast_to(x, (size, *np.shape(x)))
                if axis is None
                else jnp.moveaxis(x, axis, 0)
                for x, axis in values
            ]
    except Exception:
        return None
