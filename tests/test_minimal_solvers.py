"""The minimal-acceleration fit with other solvers, dtypes and transformations.

Apart from `test_minimal.py` so that the two halves run on different test workers. Fits
here have 6 keys where the test allows, so that they share one compiled program.
"""

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxopt
import numpy as np
import optimistix as optx
import pytest

import quatjax as qj
from quatjax import splines as qs
from quatjax.splines._minimal import DEGREE

from .helpers import assert_batch_is_its_members, jit_with_options
from .test_splines import walk


def test_float32():
    times, keys = walk(6, 60, seed=5)
    c = qs.fit_minimal_acceleration(jnp.asarray(times, jnp.float32), jnp.asarray(keys, jnp.float32))
    assert c.coefficients.dtype == jnp.float32
    np.testing.assert_allclose(
        qj.distance(c(jnp.asarray(times, jnp.float32)), jnp.asarray(keys, jnp.float32)),
        0.0,
        atol=1e-5,
    )
    c64 = qs.fit_minimal_acceleration(times, keys)
    np.testing.assert_allclose(float(qs.energy(c)), float(qs.energy(c64)), rtol=1e-3)


def test_jaxopt_and_other_optimistix_solvers_reach_the_same_curve(monkeypatch):
    from quatjax.splines import _minimal

    traces = []
    solve_jaxopt = _minimal._solve_jaxopt

    class Traced(Exception):
        pass

    def spy(*args):
        traces.append(type(args[2]).__name__)
        if len(traces) > 1:  # a second trace: enough to show it is not reused, and
            raise Traced  # its compilation (~15 s) would show nothing more
        return solve_jaxopt(*args)

    monkeypatch.setattr(_minimal, "_solve_jaxopt", spy)
    times, keys = walk(6, 60, seed=6)
    ref = qs.fit_minimal_acceleration(times, keys)
    t = np.linspace(times[0], times[-1], 50)
    # jaxopt.LevenbergMarquardt(residual_fun=None) is accepted too and reaches ref to 7e-13
    # in 11 steps (checked by hand); it is left out here because it takes ~30 s to compile.
    gn = qs.fit_minimal_acceleration(
        times,
        keys,
        solver=optx.GaussNewton(rtol=1e-10, atol=1e-10, linear_solver=qs.BlockTridiagonalNormal()),
        max_steps=200,
    )
    np.testing.assert_allclose(gn(t), ref(t), atol=1e-8)
    lbfgs = qs.fit_minimal_acceleration(
        times, keys, solver=jaxopt.LBFGS(fun=None, tol=1e-10), max_steps=1000
    )
    np.testing.assert_allclose(lbfgs(t), ref(t), atol=1e-8)
    # a new but equal jaxopt solver (jaxopt's dataclasses compare by identity) reuses
    # the compiled fit; a different one compiles its own
    again = qs.fit_minimal_acceleration(
        times, keys, solver=jaxopt.LBFGS(fun=None, tol=1e-10), max_steps=1000
    )
    np.testing.assert_array_equal(again.coefficients, lbfgs.coefficients)
    assert traces == ["LBFGS"], traces
    with pytest.raises(Traced):
        qs.fit_minimal_acceleration(times, keys, solver=jaxopt.LBFGS(fun=None, tol=1e-3))
    assert traces == ["LBFGS", "LBFGS"], traces
    # no step limit (`max_steps=None`) serves optimistix's solvers, not jaxopt's
    with pytest.raises(ValueError, match=r"`max_steps=None` \(no limit\) serves optimistix"):
        qs.fit_minimal_acceleration(times, keys, solver=jaxopt.LBFGS(fun=None), max_steps=None)


def test_vmap_and_filter_jit():
    batch = [walk(6, 80, seed=s) for s in range(4)]
    times = np.stack([b[0] for b in batch])
    keys = np.stack([b[1] for b in batch])
    t = np.linspace(1.0, 3.0, 9)
    out = jax.vmap(lambda tt, kk: qs.fit_minimal_acceleration(tt, kk)(t))(times, keys)
    for i in range(4):
        np.testing.assert_allclose(
            out[i], qs.fit_minimal_acceleration(times[i], keys[i])(t), atol=1e-10
        )
    c = eqx.filter_jit(qs.fit_minimal_acceleration)(times[0], keys[0])
    np.testing.assert_allclose(c(t), out[0], atol=1e-10)
    # the batch of curves itself (the same compiled fit), evaluated member by member
    assert_batch_is_its_members(jax.vmap(qs.fit_minimal_acceleration)(times, keys), t, out)
    # the eager vmap's checks are raised after its program: if any member's input is bad
    bad = times.copy()
    bad[2, 3] = bad[2, 2]
    match = r"`times` must be finite and strictly increasing: in member 2 of the vmapped batch"
    with pytest.raises(eqx.EquinoxRuntimeError, match=rf"{match}, times\[3\] = "):
        jax.vmap(lambda tt, kk: qs.fit_minimal_acceleration(tt, kk)(t))(bad, keys)


def test_vmap_over_no_key_sets():
    """`jax.vmap` over an empty batch gives an empty batch of curves, eagerly, under
    `jit` and nested, which prints (equinox's check of the solve's result reduces over
    the members, which on none needs care); a batch of unsolved members still raises
    under `jit`."""
    fit = qs.fit_minimal_acceleration
    times, keys = np.zeros((0, 6)), np.zeros((0, 6, 4))
    for f in (jax.vmap(fit), jax.jit(jax.vmap(fit))):
        c = f(times, keys)
        assert c.keys.shape == (0, 6, 4) and c.coefficients.shape == (0, 5, DEGREE + 1, 3)
        solved = c.result == optx.RESULTS.successful
        assert solved.shape == (0,) and c.stats["num_steps"].shape == (0,)
        samples = jax.vmap(lambda c: c(jnp.linspace(0.0, 5.0, 3)))(c)
        assert samples.shape == (0, 3, 4)
        # printed (equinox's repr of a batch of `RESULTS` raises on none)
        assert "result=optimistix._solution.RESULTS<none: shape (0,)>" in repr(c), repr(c)
    nested = jax.vmap(jax.vmap(fit))(np.zeros((3, 0, 6)), np.zeros((3, 0, 6, 4)))
    assert nested.keys.shape == (3, 0, 6, 4)
    times, keys = (np.stack(a) for a in zip(walk(6, 80, seed=1), walk(6, 80, seed=2), strict=True))
    short = jax.jit(jax.vmap(lambda t, k: fit(t, k, max_steps=1, throw=False).result))
    assert np.all(short(times, keys) != optx.RESULTS.successful)  # unsolved in one step
    with pytest.raises(eqx.EquinoxRuntimeError, match="maximum number of steps"):
        eqx.filter_jit(jax.vmap(lambda t, k: fit(t, k, max_steps=1).keys))(times, keys)


def test_gradients_by_implicit_differentiation_match_differences():
    """Directional derivatives along random directions in keys, times and start velocity,
    with every interval the shorter way and with one turned (`turns`: data, so the same
    compiled gradient serves every winding)."""
    times, keys = walk(5, 70, seed=7)
    w = jnp.asarray([0.3, -0.2, 0.5, 0.1])
    # a tight solve, so that the differences measure the derivative, not the tolerance:
    # Newton converges quadratically to rounding (a 1e-13 Levenberg-Marquardt solve
    # ended ~1e-11 from the optimum, differently for each perturbed input)
    solver = qs.BlockNewton(rtol=1e-13, atol=1e-13)

    def fitted(k, tm, v0, turns):
        c = qs.fit_minimal_acceleration(tm, k, start_velocity=v0, solver=solver, turns=turns)
        return jnp.sum(c(jnp.asarray([0.7, 2.2])) * w) + 1e-3 * qs.energy(c)

    # jitted as the docstring advises, with the options that compile the fit faster
    # (`jit_with_options`; under the test run's flags there are none)
    sample = jit_with_options(fitted)
    grad = jit_with_options(jax.grad(fitted, argnums=(0, 1, 2)))
    v0 = jnp.asarray([0.1, 0.2, -0.3])
    args = (jnp.asarray(keys), jnp.asarray(times), v0)
    for turns in ([0.0, 0, 0, 0], [0.0, -1, 0, 0], [0.0, 0, -2, 0]):
        turns = jnp.asarray(turns)
        grads = grad(*args, turns)
        rng = np.random.default_rng(0)
        # Five-point differences at h = 1e-3 (truncation ~h^4) agree to 2e-12 to 8e-12
        # relative for all three argument groups (measured, the shorter way); with the
        # Levenberg-Marquardt solve above they had carried 3e-9 to 1.3e-6 of solver noise.
        h = 1e-3
        for i in range(3):
            d = rng.normal(size=args[i].shape)

            def at(s, i=i, d=d, turns=turns):
                return sample(*[a + s * d if j == i else a for j, a in enumerate(args)], turns)

            fd = (-at(2 * h) + 8 * at(h) - 8 * at(-h) + at(-2 * h)) / (12 * h)
            # Around S^3 (-2, the chart's rotation vector up to 5.7 rad) the tight solve
            # ends ~1e-10 from where it ends for the perturbed inputs (in the sampled
            # value): the differences scattered by 1e-8 to 5e-8 (relative) in the keys'
            # direction and 3e-7 to 3.6e-6 in the times' from h = 4e-3 to 2.5e-4, of
            # either sign and growing as h shrank (noise, not truncation), while forward
            # and reverse mode agreed to 3e-15 and 2e-13 (measured).
            rtol = 1e-5 if turns[2] == -2 else 1e-9
            err = f"turns {turns}, argument {i}"
            np.testing.assert_allclose(np.sum(grads[i] * d), fd, rtol=rtol, atol=1e-12, err_msg=err)


def test_compiler_options_serve_eager_and_jitted_fits(monkeypatch):
    from quatjax.splines import _compile, _minimal

    shipped = _compile._COMPILER_OPTIONS["cpu"]  # the suite runs on CPU
    assert set(shipped) == {
        "xla_cpu_use_fusion_emitters",
        "xla_backend_optimization_level",
        "xla_cpu_multi_thread_eigen",
        "xla_cpu_experimental_ynn_fusion_type",
    }
    threads = {"xla_cpu_multi_thread_eigen": False, "xla_cpu_experimental_ynn_fusion_type": ""}
    # what `XLA_FLAGS` sets is the user's (here the test run's flags: `conftest.py`)
    for flags, left in [
        ("", shipped),
        ("--xla_backend_optimization_level=3", {"xla_cpu_use_fusion_emitters": False, **threads}),
        (
            "--xla_dump_to=x --xla_cpu_use_fusion_emitters",
            {"xla_backend_optimization_level": 1, **threads},
        ),
        ("--xla_cpu_use_fusion_emitters=true --xla_backend_optimization_level=0", threads),
        ("--xla_backend_optimization_level_x=0", shipped),  # another option's name
    ]:
        monkeypatch.setenv("XLA_FLAGS", flags)
        _compile._accepted_options.cache_clear()
        assert qs.compiler_options() == left, flags
    # an option this XLA does not take is left out, and the others kept
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setitem(_compile._COMPILER_OPTIONS, "cpu", {**shipped, "xla_no_such_option": 1})
    _compile._accepted_options.cache_clear()
    assert qs.compiler_options() == shipped
    monkeypatch.undo()
    _compile._accepted_options.cache_clear()
    options = qs.compiler_options()
    run_flags = os.environ.get("XLA_FLAGS", "")
    assert options == {k: v for k, v in shipped.items() if f"--{k}" not in run_flags}
    assert qs.compiler_options("gpu") == {}  # none known to help there
    assert _minimal._top_level_fit("cpu").compiler_options == options  # what eager calls take
    times, keys = walk(6, 80, seed=3)
    eager = qs.fit_minimal_acceleration(times, keys)
    fit = jax.jit(
        lambda t, k: qs.fit_minimal_acceleration(t, k).coefficients, compiler_options=options
    )
    np.testing.assert_allclose(fit(times, keys), eager.coefficients, atol=1e-12)
    # compiled on its own (with the options): eagerly and under eager vmaps only
    seen = []

    def probe(x):
        seen.append(_compile._compiled_on_its_own())
        return x

    x = jnp.ones((2, 2))
    probe(x)
    jax.vmap(jax.vmap(probe))(x)
    jax.jit(probe)(x)
    jax.jit(lambda: probe(np.ones(2)))()  # concrete arguments inside a jit
    jax.grad(lambda y: jnp.sum(probe(y)))(x)
    jax.jit(jax.vmap(probe))(x)
    jax.vmap(jax.grad(lambda y: jnp.sum(probe(y))))(x)
    assert seen == [True, True, False, False, False, False, False]
    # an option this XLA does not take: probed once, then none are used
    monkeypatch.setitem(_compile._COMPILER_OPTIONS, "cpu", {"xla_no_such_option": True})
    _compile._accepted_options.cache_clear()
    _minimal._top_level_fit.cache_clear()
    try:
        assert qs.compiler_options() == {}
        assert _minimal._top_level_fit("cpu").compiler_options == {}
    finally:
        _compile._accepted_options.cache_clear()
        _minimal._top_level_fit.cache_clear()


def test_eager_fit_program_is_found_again_by_the_persistent_cache(caplog):
    """An eager fit's program has no host callbacks (its checks are raised after it
    returns), so JAX's persistent compilation cache finds it again; a callback's
    address in a program makes every new trace of it a cache miss."""
    from quatjax.splines import _minimal

    times, keys = walk(6, 80, seed=3)  # the shapes of the options test above
    args = (jnp.asarray(times), jnp.asarray(keys), np.zeros((6, _minimal.BLOCK), bool))
    args += (jnp.zeros(3), jnp.zeros(3), jnp.zeros(5), None, 256)
    eager = _minimal._top_level_fit(jax.default_backend()).program.lower(*args).as_text()
    assert "callback" not in eager
    assert "callback" in _minimal._fit.lower(*args, True).as_text()  # error_if inside a jit
    if not jax.config.jax_compilation_cache_dir:
        pytest.skip("no persistent compilation cache (the suite's conftest sets one)")
    first = qs.fit_minimal_acceleration(times, keys)  # compiled here, or loaded
    # a new trace, lowering and compilation of everything, as in a new process
    jax.clear_caches()
    _minimal._top_level_fit.cache_clear()
    with caplog.at_level("DEBUG", logger="jax._src.compiler"):
        again = qs.fit_minimal_acceleration(times, keys)
    hits = [r.getMessage() for r in caplog.records if "cache hit" in r.getMessage()]
    assert any("_deferred_fit" in m for m in hits), hits  # loaded, not compiled
    np.testing.assert_array_equal(again.coefficients, first.coefficients)
    # `throw` is applied after the program: `throw=False` runs the same one, untraced
    caplog.clear()
    with jax.log_compiles(), caplog.at_level("WARNING", logger="jax._src.dispatch"):
        unthrown = qs.fit_minimal_acceleration(times, keys, throw=False)
    traced = [r.getMessage() for r in caplog.records if "_deferred_fit" in r.getMessage()]
    assert not traced, traced
    np.testing.assert_array_equal(unthrown.coefficients, first.coefficients)
    # bad input still raises after the program, with the check's message
    with pytest.raises(eqx.EquinoxRuntimeError, match="`keys` must be non-zero"):
        qs.fit_minimal_acceleration(times, np.zeros((6, 4)))
