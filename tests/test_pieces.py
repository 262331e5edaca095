"""The fit in pieces (`pieces=m`): free knots between the keys, one chart per piece."""

import os
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import quatjax as qj
from quatjax import splines as qs
from quatjax.splines import _pieces as pc

from .test_riemannian_cubic import _start, clamped_ends, riemannian_cubic
from .test_splines import walk


def _optimum(times, keys, curve, ends=None):
    """The least `J` of the Riemannian cubics through `keys` (unflipped) that shooting,
    from the keys alone and in 8 pieces, finds from `curve`'s rates."""
    found = []
    for pieces in (1, 8):
        _, left, j = riemannian_cubic(times, keys, _start(curve, times, pieces), ends)
        if left < 1e-12:
            found.append(j)
    assert found, "shooting found no cubic"
    return min(found)


# (step in degrees, clamped ends, the long interval's turn). The long-interval walk
# (seed 3: 1.57 s beside 0.40-0.78 s). With every interval the shorter way (turn 0), one
# chart per interval stops 2.9e-5 above that winding's optimum at 135 degrees (clamped
# 1.5e-5) and 30-93% above the optimum from 150 degrees (`test_riemannian_cubic.py`),
# where the fit in pieces, started from it, moves on to a curve that turns once around
# S^3 on the long interval (the other way: `4 pi - |d|` against the key step `d`). At
# 120 and 135 degrees the fit in pieces stays with the shorter way (J 183.99 and
# 225.88), but that winding is not the least: turned by -2 there (`turns`), the fit in
# pieces reaches the curve that turns around S^3 (J 109.91 and 111.90, 0.60x and 0.50x).
# With 4 pieces `J` was within 1.3e-10 of the optimum of its winding in every case,
# natural and clamped, below it by up to that much: the oracle's own error (its `J`
# moves 1.2e-10 at half the Runge-Kutta step, in 8 pieces).
SPINS = [(135, False, 0), (150, False, 0), (175, True, 0), (120, False, -2), (135, False, -2)]


@pytest.mark.parametrize(("step", "clamped", "turn"), SPINS)
def test_pieces_reach_the_optimum_of_their_winding(step, clamped, turn):
    times, keys = walk(6, step, seed=3)
    kwargs, ends = clamped_ends(keys, 3) if clamped else ({}, None)
    plain = qs.fit_minimal_acceleration(times, keys, **kwargs)
    turns = np.array([0, 0, turn, 0, 0])
    curve = qs.fit_minimal_acceleration(times, keys, pieces=4, turns=turns, **kwargs)
    j_true = _optimum(times, plain.keys, curve, ends)
    j = float(qs.energy(curve, order=32))
    excess = (j - j_true) / j_true
    assert abs(excess) < 1e-9, excess  # the 1e-6 goal, and the oracle's accuracy
    if turn:  # the turn around S^3: far below the shorter way's optimum
        shorter = qs.fit_minimal_acceleration(times, keys, pieces=4, **kwargs)
        assert j < 0.65 * float(qs.energy(shorter, order=32))
        assert int(curve.stats["num_steps"]) <= 6  # measured 4
    # the keys' rows are the keys, the curve C2 at keys and knots alike
    t, k = curve.times[::4], curve.keys[::4]
    np.testing.assert_array_equal(t, times)
    np.testing.assert_allclose(qj.distance(k, keys), 0.0, atol=1e-12)
    np.testing.assert_allclose(qj.distance(curve(times), keys), 0.0, atol=1e-12)
    knots = np.asarray(curve.times[1:-1])
    amax = np.abs(np.asarray(curve.angular_acceleration(np.linspace(0, times[-1], 2001)))).max()
    for f in (curve.angular_velocity, curve.angular_acceleration):
        jump = np.abs(np.asarray(f(knots + 1e-9)) - np.asarray(f(knots - 1e-9))).max()
        assert jump < 1e-6 * amax, (f.__name__, jump, amax)
    if clamped:
        np.testing.assert_allclose(
            curve.angular_velocity(times[[0, -1]]), np.stack(list(kwargs.values())), atol=1e-10
        )
    else:
        np.testing.assert_allclose(
            curve.angular_acceleration(times[[0, -1]]), 0.0, atol=1e-8 * amax
        )


def test_a_fit_that_spins_around_warns_and_pieces_follow_it():
    """The long-interval walk: up to 135 degrees one chart per interval stays within 2
    rad of its charts and near the optimum; from 150 degrees the curve turns past pi on
    the long interval (its chart angle ~4 rad), J far above the fit in pieces, and an
    eager fit warns, naming that interval; inside `jit` and `vmap` it does not (the
    values are not known there), and `chart_angles` says it there too."""
    for step in (135, 150):
        times, keys = walk(6, step, seed=3)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            plain = qs.fit_minimal_acceleration(times, keys)
        angles = np.asarray(plain.chart_angles())
        assert angles.shape == (5,)
        # against the curve itself: the angle of c(t) from each interval's chart
        for i in range(5):
            t = np.linspace(times[i], times[i + 1], 2001)
            seen = np.asarray(qj.distance(plain(t), plain.bases[i])).max()
            # (`distance` folds angles past pi back: its largest is pi there)
            assert abs(seen - min(angles[i], np.pi)) < 2e-3, (step, i, seen, angles[i])
        curve = qs.fit_minimal_acceleration(times, keys, pieces=4)
        j, j_plain = float(qs.energy(curve, order=32)), float(qs.energy(plain, order=32))
        if step == 135:
            assert angles.max() < 2.1 and not caught, caught
            assert abs(j_plain - j) < 1e-4 * j
            continue
        assert angles.argmax() == 2 and angles[2] > 3.9, angles  # the long interval
        assert j_plain > 1.3 * j, (j_plain, j)
        assert [w.category for w in caught] == [RuntimeWarning], caught
        message = str(caught[0].message)
        assert "turns 4 rad" in message and "on interval 2 (t = " in message, message
        assert "`pieces=4`" in message and caught[0].filename == __file__
        assert np.asarray(curve.chart_angles()).max() < 2.0  # its pieces' charts
    batch = lambda k: qs.fit_minimal_acceleration(times, k)  # noqa: E731
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        inside = eqx.filter_jit(batch)(keys)
        both = jax.vmap(batch)(jnp.stack([keys, keys]))
    np.testing.assert_allclose(inside.chart_angles(), angles, rtol=1e-12)
    np.testing.assert_allclose(both.chart_angles(), np.stack([angles, angles]), rtol=1e-12)


def test_one_piece_is_the_plain_fit():
    times, keys = walk(6, 90, seed=0)
    plain = qs.fit_minimal_acceleration(times, keys)
    one = qs.fit_minimal_acceleration(times, keys, pieces=1)
    for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(one), strict=True):
        np.testing.assert_array_equal(a, b)


def test_pieces_agree_with_one_chart_where_it_is_accurate():
    """On an ordinary walk both are within ~1e-10 of the optimum: the same curve."""
    times, keys = walk(6, 60, seed=0)
    plain = qs.fit_minimal_acceleration(times, keys)
    curve = qs.fit_minimal_acceleration(times, keys, pieces=4)
    assert curve.result == optx.RESULTS.successful
    assert int(curve.stats["num_steps"]) > 0 and int(curve.stats["num_start_steps"]) > 0
    j_plain, j = float(qs.energy(plain, order=32)), float(qs.energy(curve, order=32))
    assert abs(j - j_plain) < 1e-9 * j_plain, (j, j_plain)
    t = np.linspace(times[0], times[-1], 501)
    np.testing.assert_allclose(qj.distance(curve(t), plain(t)), 0.0, atol=1e-6)


def test_pieces_in_float32():
    """In float32 the fit in pieces reaches the float64 fit's `J` to its tolerance."""
    times, keys = walk(6, 150, seed=3)
    c64 = qs.fit_minimal_acceleration(times, keys, pieces=4)
    t32, k32 = times.astype(np.float32), keys.astype(np.float32)
    c32 = qs.fit_minimal_acceleration(t32, k32, pieces=4)
    assert c32.coefficients.dtype == jnp.float32
    j64, j32 = float(qs.energy(c64)), float(qs.energy(c32))
    assert abs(j32 - j64) < 1e-4 * j64, (j32, j64)
    np.testing.assert_allclose(qj.distance(c32(t32), k32), 0.0, atol=1e-5)


# The tests below share the shape of the tests above (6 keys, 4 pieces, float64), so
# that the eager fit compiles once for the file: a fit in pieces compiles in ~35-50 s
# (the checks' tests had taken a shape of their own, 3 keys in 2 pieces: 112-118 s for
# the test with its program and the `max_steps=0` one), a gradient through it ~1 min.
TIMES, KEYS = walk(6, 120, seed=1)
N, PIECES = len(TIMES), 4


@pytest.mark.parametrize("pieces", [0, -1, True, 2.0, "4", None])
def test_bad_pieces(pieces):
    with pytest.raises(ValueError, match="`pieces` must be a positive integer"):
        qs.fit_minimal_acceleration(TIMES, KEYS, pieces=pieces)


def test_pieces_check_their_inputs_and_report_their_solve():
    bad = KEYS.copy()
    bad[2, 1] = np.nan
    with pytest.raises(Exception, match="must be finite"):
        qs.fit_minimal_acceleration(TIMES, bad, pieces=PIECES)
    with pytest.raises(Exception, match="strictly increasing"):
        qs.fit_minimal_acceleration(TIMES[::-1], KEYS, pieces=PIECES)
    with pytest.raises(ValueError, match="same length"):
        qs.fit_minimal_acceleration(TIMES[:2], KEYS, pieces=PIECES)
    with pytest.raises(Exception, match="`end_velocity` must be finite"):
        inf = np.array([np.inf, 0, 0])
        qs.fit_minimal_acceleration(TIMES, KEYS, pieces=PIECES, end_velocity=inf)
    # a solve that did not converge: reported, and raised where `throw=True`
    curve = qs.fit_minimal_acceleration(TIMES, KEYS, pieces=PIECES, max_steps=0, throw=False)
    assert curve.result != optx.RESULTS.successful
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"maximum number of steps \(`max_steps=0`"):
        qs.fit_minimal_acceleration(TIMES, KEYS, pieces=PIECES, max_steps=0)
    # The eager program raises its checks after it returns, so it has no host callbacks,
    # which JAX's persistent compilation cache would not keep (the suite's cache,
    # `tests/conftest.py`, or the caller's): it is kept, for new processes to load.
    folder = jax.config.jax_compilation_cache_dir
    if folder and os.path.isdir(folder):
        kept = os.listdir(folder)
        assert any(f.startswith("jit__deferred_pieces-") for f in kept), kept


def _sampled(r, times, velocity=None):
    """A scalar of the fit in pieces through `KEYS Exp(r)` at `times` (a clamped start
    where `velocity` is given): its `J` and a weighted sum of samples."""
    keys = qj.multiply(jnp.asarray(KEYS), qj.from_rotvec(r))
    curve = qs.fit_minimal_acceleration(times, keys, pieces=PIECES, start_velocity=velocity)
    t = jnp.linspace(TIMES[0], TIMES[-1], 7)[1:-1]
    weights = jnp.asarray(np.random.default_rng(0).normal(size=(5, 4)))  # the 5 samples'
    return qs.energy(curve) + jnp.sum(curve(t) * weights)


def test_pieces_under_vmap_equal_the_eager_fits():
    """(Under `jit`: `test_pieces_gradients_agree_with_central_differences`.)"""
    rng = np.random.default_rng(5)
    r = 0.3 * rng.normal(size=(2, N, 3))
    keys = np.asarray(qj.multiply(KEYS, qj.from_rotvec(r)))
    eager = [qs.fit_minimal_acceleration(TIMES, k, pieces=PIECES) for k in keys]
    fit = lambda k: qs.fit_minimal_acceleration(TIMES, k, pieces=PIECES)  # noqa: E731
    batched = eqx.filter_vmap(fit)(keys)
    # The joint Newton solve converges quadratically: measured, coefficients 3e-14 apart
    # (XLA's defaults), 3.9e-11 with the test run's compiler options (`tests/conftest.py`),
    # on 3 keys in 2 pieces, which the test took before it took the file's shape.
    close = dict(rtol=0.0, atol=1e-9)
    for i, c in enumerate(eager):
        np.testing.assert_allclose(batched.coefficients[i], c.coefficients, **close)
        np.testing.assert_allclose(batched.keys[i], c.keys, **close)
        np.testing.assert_array_equal(batched.keys[i][::PIECES], c.keys[::PIECES])  # the keys
    # a bad member: its check raised after the program, naming the member (the same
    # compiled program: bad keys are data)
    keys = keys.copy()
    keys[1, 3] = 0.0
    with pytest.raises(eqx.EquinoxRuntimeError, match="in member 1 of the vmapped batch"):
        eqx.filter_vmap(fit)(keys)


def test_pieces_gradients_agree_with_central_differences():
    """Keys, times and a clamped start's velocity: reverse mode, forward mode and central
    differences (the implicit derivative of the knots' optimum, `_implicit_knots`)."""
    rng = np.random.default_rng(2)
    tangent = (
        jnp.asarray(rng.normal(size=(N, 3))),
        jnp.asarray(0.1 * rng.normal(size=N)),
        jnp.asarray(rng.normal(size=3)),
    )
    point = (jnp.zeros((N, 3)), jnp.asarray(TIMES), jnp.asarray([0.5, -1.0, 2.0]))

    @jax.jit
    def both(*p):  # the value, forward and reverse mode from one linearisation: one compile
        value, linear = jax.linearize(_sampled, *p)
        transposed = jax.linear_transpose(linear, *p)(jnp.ones((), p[0].dtype))
        return value, linear(*tangent), transposed

    value, forward, grad = both(*point)
    reverse = float(sum(jnp.sum(g * d) for g, d in zip(grad, tangent, strict=True)))
    # under `jit` (without the fit's compiler options) as eager: measured 8.5e-15 apart
    eager = float(_sampled(*point))
    assert abs(float(value) - eager) < 1e-12 * abs(eager), (value, eager)
    eps = 1e-4  # (eager, as the other tests' fits of this shape: their compiled program)
    plus, minus = ([p + s * eps * d for p, d in zip(point, tangent, strict=True)] for s in (1, -1))
    central = float(_sampled(*plus) - _sampled(*minus)) / (2 * eps)
    scale = abs(central)
    # Reverse and forward mode differ by rounding; central differences by their
    # truncation, O(eps^2): measured 9.9e-7, 8.9e-8, 9.9e-9 and 7.8e-10 of the
    # derivative at steps 1e-3, 3e-4, 1e-4 and 3e-5 (when the knots were solved by BFGS
    # to 1e-8, its tolerance had kept them at 0.3-9.6e-6 whatever the step). Measured on
    # 3 keys in 2 pieces, which the test took before it took the file's shape.
    assert abs(reverse - float(forward)) < 1e-10 * scale, (reverse, forward)
    assert abs(reverse - central) < 1e-7 * scale, (reverse, central)


def test_joint_derivatives_equal_automatic_differentiation():
    """The joint problem's per-segment gradient and Hessian in closed form (with the
    chain through the knots' turns) against `jax.grad` of the segment's energy and its
    `jax.jacfwd`, at random unknowns, turns and intervals (the entries in `h` alone are
    left out: the joint problem does not use them)."""
    rng = np.random.default_rng(4)
    count = 3
    u = jnp.asarray(0.4 * rng.normal(size=(count + 1, pc.NODE)))
    nodes = qj.normalize(jnp.asarray(rng.normal(size=(count + 1, 4))))
    h = jnp.asarray(rng.uniform(0.4, 1.6, count))
    value, grad, hess = jax.jit(pc._segment_derivatives)(u, nodes, h)
    energy = pc._segment_energy_at
    args = (pc._segment_inputs_at(u, h), nodes[:-1], nodes[1:])

    def references(a, left, right):  # the energy, `jax.grad` and its `jax.jacfwd`
        def grad(a):
            g = jax.grad(energy)(a, left, right)
            return g, g

        hess, g = jax.jacfwd(grad, has_aux=True)(a)
        return energy(a, left, right), g, hess

    # the references as one jitted program (eager, op by op, the test took 53 s alone
    # against 46; three programs, one each, 24-26 s against 17-19 s for the references)
    ref_value, ref_grad, ref_hess = jax.jit(jax.vmap(references))(*args)
    np.testing.assert_allclose(value, ref_value, rtol=1e-13)
    # (measured: 6e-16 and 4e-16 of the largest entry)
    tol = 1e-12 * float(jnp.abs(ref_grad).max())
    np.testing.assert_allclose(grad[:, :-1], ref_grad[:, :-1], rtol=0.0, atol=tol)
    close = dict(rtol=0.0, atol=1e-12 * float(jnp.abs(ref_hess).max()))
    np.testing.assert_allclose(hess[:, :-1], ref_hess[:, :-1], **close)
    np.testing.assert_allclose(hess[:, :, :-1], ref_hess[:, :, :-1], **close)
