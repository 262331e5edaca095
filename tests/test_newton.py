"""The default solver: `BlockNewton` and the exact segment Hessians it is given."""

import functools
import os
import subprocess
import sys
import types
from fractions import Fraction
from math import factorial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.spatial.transform import Rotation

import quatjax as qj
from quatjax import splines as qs
from quatjax._jacobians import (
    INVERSE_BOUND,
    SERIES_BOUND,
    coefficient_table,
    coefficients,
    inverse_coefficient,
    inverse_series,
    series_table,
)
from quatjax.splines import _minimal as m
from quatjax.splines._banded import (
    CondensedFactors,
    _schur_inverse,
    block_factor,
    block_solve,
    block_thomas,
)
from quatjax.splines._classic import _key_tangents
from quatjax.splines._newton import (
    _relaxed,
    _step_model_change,
    block_matvec,
    minimise_members,
)

from .helpers import jit_with_options as jit
from .test_splines import walk


def _segment_energy_in_unknowns(u, z, order=m.QUAD_ORDER):
    r = m._one_segment(jnp.concatenate([u, z[m.SEGMENT :]]), order)
    return 0.5 * jnp.sum(r * r)


# jitted once per module, so that the parametrised tests share their compilations, with
# the fit's compiler options (the same results, compiled in ~0.6x the time)
_alpha_hessian = jit(jax.vmap(jax.hessian(lambda y, lam: lam @ m._node_alpha(y))))
_closed_alpha_hessian = jit(m._node_alpha_hessian)
_node_energy = lambda y, w: 0.5 * w * jnp.sum(m._node_alpha(y) ** 2)  # noqa: E731
_energy_hessian_at_nodes = jit(jax.vmap(jax.hessian(_node_energy)))


@jit
def _closed_node_curvature(y, weight):
    """`_node_entries` stacked: `(nodes, 9)` and `(nodes, 9, 9)`."""
    grad, hess = m._node_entries(y, weight)
    return jnp.stack(grad, axis=-1), jnp.stack([jnp.stack(row, axis=-1) for row in hess], -2)


_alpha_gradient = jit(jax.vmap(jax.grad(_node_energy)))
_closed_alpha_gradient = jit(m._node_alpha_gradient)
_segment_gradient = jit(m._segment_gradient)
_segment_hessian = jit(m._segment_hessian, static_argnums=1)
# the form that vmapped fits take (node curvatures entry by entry)
_segment_hessian_entries = jit(
    functools.partial(m._segment_hessian, entries=True), static_argnums=1
)
_energy_grad = jit(jax.vmap(jax.grad(_segment_energy_in_unknowns)))
_energy_hessian = jit(
    jax.vmap(jax.hessian(_segment_energy_in_unknowns), (0, 0, None)), static_argnums=2
)
# the derivative of the closed-form gradient (checked against autodiff) along `dz`
_gradient_jvp = jit(lambda z, dz: jax.jvp(lambda z: m._segment_gradient(z)[1], (z,), (dz,))[1])
_residuals = jit(jax.vmap(m._one_segment))
_jacobian = jit(m._segment_jacobian)
N_KEYS = 12  # one key count for every fit here: one compilation
# The default solver without its careful Hessians: for the damping's tests, whose counts
# were measured on it
PLAIN = qs.BlockNewton(rtol=1e-8, atol=1e-8)


def _random_rotations(seed: int, spread: float, n: int = N_KEYS):
    """`(times, keys)`: `n` random rotations (steps up to 180 degrees) at intervals
    `exp(U(0, ln spread))`, so up to `spread` apart."""
    rng = np.random.default_rng(seed)
    keys = Rotation.random(n, random_state=seed).as_quat(scalar_first=True)
    times = np.concatenate([[0.0], np.cumsum(np.exp(rng.uniform(0, np.log(spread), n - 1)))])
    return times, keys


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("scale", [1e-4, 0.3, 0.99, 1.01, 2.5])
def test_node_curvature_equals_autodiff(dtype, scale):
    """The closed forms of the curvature of `lam . alpha` (`_node_alpha_hessian`) and of
    each node's energy `w |alpha|^2 / 2`, its Hessian entry by entry (`_node_entries`)
    and its gradient (`_node_alpha_gradient`, with `alpha` itself), against
    `jax.hessian` and `jax.grad`, on both sides of the series threshold."""
    rng = np.random.default_rng(0)
    y = rng.normal(size=(200, 9))
    r = y[:, 0:3] / np.linalg.norm(y[:, 0:3], axis=-1, keepdims=True)
    y[:, 0:3] = r * scale * rng.uniform(0.9, 1.1, size=(200, 1))  # |r| near `scale`
    y, lam = jnp.asarray(y, dtype), jnp.asarray(rng.normal(size=(200, 3)), dtype)
    weight = jnp.asarray(rng.uniform(0.1, 1.0, size=200), dtype)
    tol = 2e-13 if dtype == jnp.float64 else 2e-5
    # the curvature of `lam . alpha` alone (`_node_alpha_hessian`, the products form's)
    got, ref = _closed_alpha_hessian(y, lam), _alpha_hessian(y, lam)
    assert float(jnp.max(jnp.abs(got - ref)) / jnp.max(jnp.abs(ref))) < tol
    ref_grad, ref_hess = _alpha_gradient(y, weight), _energy_hessian_at_nodes(y, weight)
    grad, hess = _closed_node_curvature(y, weight)
    assert float(jnp.max(jnp.abs(hess - ref_hess)) / jnp.max(jnp.abs(ref_hess))) < tol
    assert float(jnp.max(jnp.abs(grad - ref_grad)) / jnp.max(jnp.abs(ref_grad))) < tol
    alpha, grad = _closed_alpha_gradient(y, weight)
    np.testing.assert_allclose(alpha, m._node_alpha(y), rtol=tol, atol=tol)
    assert float(jnp.max(jnp.abs(grad - ref_grad)) / jnp.max(jnp.abs(ref_grad))) < tol


def test_coefficient_table_against_exact_series():
    """`a, b` and three derivatives each against their Taylor series in exact rationals
    (60 terms), on both sides of the series threshold (float64: `s = 1`)."""
    s_values = [1e-6, 0.3, 0.999, 1.0, 1.5, 3.0, 4.0, 10.0, 20.0, 39.0]
    got = np.stack(coefficient_table(jnp.asarray(s_values), 8), axis=-1)

    def exact(s, j, offset):  # j-th derivative of sum_k (-1)^k s^k / (2k + offset)!
        s = Fraction(s)
        terms = (
            Fraction(
                (-1) ** (k + j) * factorial(k + j), factorial(k) * factorial(2 * (k + j) + offset)
            )
            * s**k
            for k in range(60)
        )
        return float(sum(terms))

    ref = np.asarray([[exact(s, c // 2, 2 + c % 2) for c in range(8)] for s in s_values])
    err = np.max(np.abs(got - ref) / np.abs(ref), axis=0)
    # cancellation near the threshold grows with the derivative (the recurrences)
    np.testing.assert_array_less(err, [1e-13] * 4 + [1e-12] * 2 + [1e-10] * 2)

    # the series alone (`series_table`), to rounding below its bound, in both dtypes
    grid = np.float32([0.0, 1e-6, 0.5, 1.0, 2.4674, 4.0, 7.5, 9.87, 12.0, 15.0, 15.999])
    grid = [float(s) for s in grid]  # float32 values, so that both dtypes take the same
    ref = np.asarray([[exact(s, c // 2, 2 + c % 2) for c in range(8)] for s in grid])
    for dtype, rtol in ((jnp.float64, 2e-15), (jnp.float32, 5e-7)):
        got = np.stack(series_table(jnp.asarray(grid, dtype), 8), axis=-1).astype(np.float64)
        np.testing.assert_array_less(np.abs(got - ref) / np.abs(ref), rtol)


def test_inverse_series_against_exact_series():
    """`c(s)` of `J_r^-1` by its series alone (`inverse_series`), to rounding below its
    bound, against the closed form's exact series (Bernoulli numbers, 60 terms), in both
    dtypes; the closed form there as well."""
    from quatjax._jacobians import _bernoulli

    bern = _bernoulli(120)
    coef = [-((-1) ** n) * bern[2 * n] / factorial(2 * n) for n in range(1, 61)]
    grid = [float(s) for s in np.float32([0.0, 1e-6, 0.5, 1.0, 2.4674, 3.0, 3.999])]
    ref = np.asarray([float(sum(c * Fraction(s) ** k for k, c in enumerate(coef))) for s in grid])
    for dtype, rtol in ((jnp.float64, 5e-16), (jnp.float32, 2e-7)):
        s = jnp.asarray(grid, dtype)
        for got in (inverse_series(s), inverse_coefficient(s)):
            got = np.asarray(got, np.float64)
            np.testing.assert_array_less(np.abs(got - ref) / ref, 10 * rtol)
        err = np.abs(np.asarray(inverse_series(s), np.float64) - ref) / ref
        np.testing.assert_array_less(err, rtol)
    assert INVERSE_BOUND <= SERIES_BOUND  # the ends' a, b come from `series_table` too


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_end_rates_equal_the_vjp_of_the_end_data(dtype):
    """`_minimal._end_rates` (the gradient's end data, per component, its transpose by
    hand) against `jax.vjp` of `_end_data`, with every end below the series' bound and
    with some above it (the closed forms), alone and under `jax.vmap` with one member
    of each."""
    rng = np.random.default_rng(3)
    count = 40
    tol = 1e-13 if dtype == jnp.float64 else 2e-5
    zs = []
    for size in (1.0, 5.0):  # |delta| up to ~1.7, then up to ~8.5: |rho|^2 above 4
        z = rng.normal(size=(count, m._Z_SIZE)) * 0.5
        z[:, m._Z_DELTA] = rng.normal(size=(count, 3)) * size / np.sqrt(3)
        z[:, -1] = rng.uniform(0.5, 2.0, count)
        zs.append(jnp.asarray(z, dtype))
    cot = tuple(jnp.asarray(rng.normal(size=(2, count, 3)), dtype) for _ in range(2))
    below, above = (float(jnp.max(jnp.sum((0.5 * z[:, m._Z_DELTA]) ** 2, -1))) for z in zs)
    assert below < INVERSE_BOUND < above

    def both(z):
        rates, transpose = m._end_rates(z)
        return rates, transpose(*cot)

    def reference(z):
        rho, w, a = m._ends(z)
        rates, vjp = jax.vjp(lambda w, a: m._end_data(rho, w, a), w, a)
        return rates, vjp(cot)

    def close(got, ref):
        for g, r in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
            np.testing.assert_allclose(g, r, rtol=tol, atol=tol * float(jnp.max(jnp.abs(r))))

    for z in zs:
        close(both(z), reference(z))
    batched = jax.vmap(both)(jnp.stack(zs))
    for i, z in enumerate(zs):
        close(jax.tree.map(lambda a, i=i: a[i], batched), both(z))


def test_node_table_takes_the_series_below_its_bound_for_the_whole_batch():
    """`_minimal._node_table`: the series while every value of the call is below the
    bound, the two-branch table otherwise, and under `jax.vmap` one choice for every
    member (a `lax.cond` on an unbatched predicate, not a select of both), each member's
    values its own to rounding whichever branch it takes."""
    below = jnp.asarray([0.0, 0.3, 2.0, 15.9])
    above = jnp.asarray([0.1, 3.0, 16.0, 30.0])
    assert float(jnp.max(below)) < SERIES_BOUND <= float(jnp.max(above))
    f = functools.partial(m._node_table, count=8)
    for s, ref in ((below, series_table(below, 8)), (above, coefficient_table(above, 8))):
        for got in (f(s), jax.jit(f)(s)):
            for g, r in zip(got, ref, strict=True):
                np.testing.assert_array_equal(g, r)
    both = jnp.stack([below, above])
    got = jax.vmap(f)(both)
    ref = coefficient_table(both, 8)  # the member above takes the table for both
    for g, r, t in zip(got, ref, series_table(below, 8), strict=True):
        np.testing.assert_array_equal(g, r)
        np.testing.assert_allclose(g[0], t, rtol=1e-12)  # the member below: to rounding
    conds = [e for e in jax.make_jaxpr(jax.vmap(f))(both).eqns if e.primitive.name == "cond"]
    assert [e.invars[0].aval.shape for e in conds] == [()]  # one branch for the batch


def test_coefficient_derivatives_are_continuous_and_right():
    s = jnp.asarray([1e-6, 0.5, 1.0 - 1e-9, 1.0 + 1e-9, 3.0, 20.0])
    a2, b2, a3, b3 = coefficient_table(s, 8)[4:]  # the second and third derivatives

    def d(k, i):  # k-th derivative of coefficient i by nested jax.grad
        f = lambda x: coefficients(x)[i]  # noqa: E731
        for _ in range(k):
            f = jax.grad(f)
        return jax.vmap(f)(s)

    for got, ref in ((a2, d(2, 0)), (b2, d(2, 1)), (a3, d(3, 0)), (b3, d(3, 1))):
        np.testing.assert_allclose(got, ref, rtol=1e-9)
    # series and closed form meet at s = 1
    np.testing.assert_allclose(a3[2], a3[3], rtol=1e-7)
    np.testing.assert_allclose(b3[2], b3[3], rtol=1e-7)


@pytest.mark.parametrize("step", [30, 120, 175])
def test_segment_gradient_and_hessian_equal_autodiff(step):
    times, keys = walk(N_KEYS, step, seed=3)
    keys = qs._curve.unflip(jnp.asarray(keys))
    rng = np.random.default_rng(1)
    x = rng.normal(size=(N_KEYS, m.BLOCK))  # anywhere: curvature matters away from the optimum
    x[:, 0:3] += np.asarray(2.0 * _key_tangents(jnp.asarray(times), keys))
    deltas = 2.0 * m._rel_log(keys[:-1], keys[1:])
    z = m._segment_inputs(jnp.asarray(x), deltas, jnp.diff(jnp.asarray(times)))
    dtheta = jnp.asarray(rng.normal(size=(N_KEYS - 1, 4)))  # along (delta, h)
    (res, grad), (hess, tangent) = _segment_gradient(z), _segment_hessian(z, m.QUAD_ORDER, dtheta)
    np.testing.assert_allclose(res, _residuals(z), rtol=1e-12, atol=1e-12)
    u = z[:, : m.SEGMENT]
    ref_g, ref_h = _energy_grad(u, z), _energy_hessian(u, z, m.QUAD_ORDER)
    assert float(jnp.max(jnp.abs(grad - ref_g)) / jnp.max(jnp.abs(ref_g))) < 1e-12
    assert float(jnp.max(jnp.abs(hess - ref_h)) / jnp.max(jnp.abs(ref_h))) < 1e-12
    # the implicit derivative's term along the other inputs (`_input_tangent`)
    ref_t = _gradient_jvp(z, jnp.concatenate([jnp.zeros_like(u), dtheta], axis=-1))
    assert float(jnp.max(jnp.abs(tangent - ref_t)) / jnp.max(jnp.abs(ref_t))) < 1e-12
    # the same with the node curvatures entry by entry (`_node_entries`, vmapped fits)
    hess_e, tangent_e = _segment_hessian_entries(z, m.QUAD_ORDER, dtheta)
    assert float(jnp.max(jnp.abs(hess_e - ref_h)) / jnp.max(jnp.abs(ref_h))) < 1e-12
    assert float(jnp.max(jnp.abs(tangent_e - ref_t)) / jnp.max(jnp.abs(ref_t))) < 1e-12
    # the solver's Hessian, at fewer nodes (the same code as the one just checked): close
    hess8 = _segment_hessian(z, m.HESSIAN_ORDER)
    coarse = float(jnp.max(jnp.abs(hess8 - ref_h)) / jnp.max(jnp.abs(ref_h)))
    assert 1e-6 < coarse < 5e-3, coarse  # measured 4e-5 (30 deg) to 9e-4 (175 deg)
    # the Gauss-Newton part alone is measurably different (what Newton adds)
    jac = _jacobian(z)[..., : m.SEGMENT]
    gn = jnp.einsum("srp,srq->spq", jac, jac)
    assert float(jnp.max(jnp.abs(gn - ref_h)) / jnp.max(jnp.abs(ref_h))) > 1e-3


def _dense_blocks(blocks) -> np.ndarray:
    """The dense matrix of block-tridiagonal `(diag, lower, upper)`, `(n, b, b)` each."""
    diag, lower, upper = (np.asarray(b) for b in blocks)
    n, b = diag.shape[:2]
    dense = np.zeros((n * b, n * b))
    for i in range(n):
        dense[i * b : i * b + b, i * b : i * b + b] = diag[i]
        if i < n - 1:
            dense[i * b : i * b + b, (i + 1) * b : (i + 2) * b] = upper[i]
            dense[(i + 1) * b : (i + 2) * b, i * b : i * b + b] = lower[i + 1]
    return dense


def test_block_matvec_is_the_dense_product():
    rng = np.random.default_rng(2)
    n, b = 5, 3
    diag, lower, upper = (jnp.asarray(rng.normal(size=(n, b, b))) for _ in range(3))
    lower, upper = lower.at[0].set(0.0), upper.at[-1].set(0.0)
    dense = _dense_blocks((diag, lower, upper))
    v = rng.normal(size=(n, b))
    np.testing.assert_allclose(
        block_matvec((diag, lower, upper), jnp.asarray(v)).reshape(-1), dense @ v.reshape(-1)
    )
    # the model change that `BlockNewton` takes from a solved step, without H: on an
    # indefinite symmetric H, damped and undamped
    sym = dense + dense.T
    hess = tuple(
        jnp.asarray(np.stack([sym[i * b : i * b + b, (i + k) * b : (i + k + 1) * b] for i in rows]))
        for k, rows in ((0, range(n)), (-1, range(1, n)), (1, range(n - 1)))
    )
    zero = jnp.zeros((1, b, b))
    hess = (hess[0], jnp.concatenate([zero, hess[1]]), jnp.concatenate([hess[2], zero]))
    g = jnp.asarray(rng.normal(size=(n, b)))
    for damping in (0.0, 0.5):
        d = hess[0] + damping * jnp.eye(b)
        step = -block_thomas(d, hess[1], hess[2], g)
        model = jnp.sum(g * step) + 0.5 * jnp.sum(step * block_matvec(hess, step))
        np.testing.assert_allclose(_step_model_change(g, step, damping), model, rtol=1e-12)


@pytest.mark.parametrize("b", [3, 4])  # 3: pivots inverted by the adjugate
def test_block_thomas_equals_the_dense_solve(b):
    rng = np.random.default_rng(b)
    n = 6
    blocks = [rng.normal(size=(n, b, b)) for _ in range(3)]
    blocks[0] += 4.0 * b * np.eye(b)  # diagonally dominant, as the warm start's system
    blocks[1][0], blocks[2][-1] = 0.0, 0.0
    dense = _dense_blocks(blocks)
    rhs = rng.normal(size=(n, b))
    got = block_thomas(*(jnp.asarray(m) for m in blocks), jnp.asarray(rhs))
    np.testing.assert_allclose(got.reshape(-1), np.linalg.solve(dense, rhs.reshape(-1)), rtol=1e-12)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_schur_inverse_is_the_inverse(dtype):
    """The condensed sweep's 6 x 6 pivots are inverted by their 3 x 3 blocks
    (`_banded._schur_inverse`): a batch of positive definite pivots and of symmetric
    indefinite ones (whose leading block is not singular), as LAPACK inverts them."""
    rng = np.random.default_rng(4)
    a = rng.normal(size=(2, 5, 6, 6))
    spd = a @ np.swapaxes(a, -1, -2) + 0.5 * np.eye(6)
    indefinite = a + np.swapaxes(a, -1, -2)
    for mats in (spd, indefinite):
        got = np.asarray(_schur_inverse(jnp.asarray(mats, dtype)))
        assert got.dtype == dtype and got.shape == mats.shape
        want = np.linalg.inv(mats)
        cond = np.linalg.cond(mats).max()
        atol = 50 * np.finfo(dtype).eps * cond * np.abs(want).max()
        np.testing.assert_allclose(got, want, rtol=0, atol=atol)


def test_block_tridiagonal_transpose_is_the_dense_transpose():
    """`BlockTridiagonal.transpose` (lineax's transposed solves) moves each off-diagonal
    block to the other side, transposed."""
    rng = np.random.default_rng(3)
    blocks = [rng.normal(size=(5, 3, 3)) for _ in range(3)]
    blocks[1][0], blocks[2][-1] = 0.0, 0.0
    state, _ = qs.BlockTridiagonal().transpose(tuple(jnp.asarray(x) for x in blocks), {})
    np.testing.assert_array_equal(_dense_blocks(state), _dense_blocks(blocks).T)


@pytest.mark.parametrize("local", [m.BUBBLES, 2])
def test_condensed_block_thomas_equals_the_dense_solve(local):
    """`local` trailing unknowns per block coupled only to their own block and to the
    next block's leading ones (the fit's bubbles) are condensed out before the sweep
    (`_condensed_factor`): the same solution as the dense solve, for several right-hand
    sides of one factorisation, on a nonsymmetric system and on the fit's own Hessian."""
    rng = np.random.default_rng(local)
    n, b = 7, m.BLOCK
    p = b - local
    blocks = [rng.normal(size=(n, b, b)) for _ in range(3)]
    blocks[0] += 4.0 * b * np.eye(b)
    blocks[1][0], blocks[2][-1] = 0.0, 0.0
    blocks[2][:, :, p:] = 0.0  # no coupling to the next block's local unknowns
    blocks[1][:, p:, :] = 0.0  # nor of the local unknowns to the block before
    dense = _dense_blocks(blocks)
    jblocks = [jnp.asarray(x) for x in blocks]
    factors = block_factor(*jblocks, local=local)
    assert isinstance(factors, CondensedFactors) and factors.reduced.c.shape == (n, p, p)
    for seed in (0, 1):
        rhs = np.random.default_rng(seed).normal(size=(n, b))
        want = np.linalg.solve(dense, rhs.reshape(-1))
        got = block_solve(factors, jblocks[1], jnp.asarray(rhs))
        np.testing.assert_allclose(got.reshape(-1), want, rtol=0, atol=1e-12 * np.abs(want).max())
    # the key Hessian of a fit (bubbles pinned at the last key), as the implicit
    # derivative solves it: condensed and plain equal
    times, keys = walk(N_KEYS, 120, seed=2)
    c = qs.fit_minimal_acceleration(times, keys)
    problem = m._Problem(
        jnp.asarray(times), c.keys, jnp.asarray(m._end_mask(N_KEYS)), jnp.zeros((N_KEYS, b))
    )
    y = jnp.asarray(rng.normal(size=(N_KEYS, b)))
    hess = m._newton_hessian(y, problem)
    rhs = jnp.asarray(rng.normal(size=(N_KEYS, b)))
    plain = block_thomas(*hess, rhs)
    condensed = block_thomas(*hess, rhs, local=m.BUBBLES)
    np.testing.assert_allclose(condensed, plain, rtol=0, atol=1e-10 * float(jnp.abs(plain).max()))


def test_solver_units_condition_the_hessian_whatever_the_intervals():
    """`_unknown_scale`: at even intervals `h` the units are `1/h`, `1/h^2` and 1; with
    intervals from ~1 ms to ~10 s the Hessian the solver sees stays well conditioned
    (measured: 2.4e4 here, against 3.9e15 in the units scaled by the mean interval beside
    each key, which are the same at even intervals)."""
    h = 0.4
    units = np.asarray(m._unknown_scale(jnp.arange(5.0) * h))
    np.testing.assert_allclose(units[:, 0:3], 1.0 / h, rtol=1e-14)
    np.testing.assert_allclose(units[:, 3:6], 1.0 / h**2, rtol=1e-14)
    np.testing.assert_allclose(units[:, 6:], 1.0, rtol=1e-14)

    rng = np.random.default_rng(5)
    n = 12
    dt = 10.0 ** rng.uniform(-3, 1, n - 1)
    assert dt.max() / dt.min() > 1e3
    times = jnp.asarray(np.concatenate([[0.0], np.cumsum(dt)]))
    keys = qs._curve.unflip(jnp.asarray(walk(n, 5, seed=3)[1]))
    mask = m._end_mask(n)
    problem = m._Problem(times, keys, jnp.asarray(mask), jnp.zeros((n, m.BLOCK)))
    y = m._warm_start(problem) / problem.scale
    free = ~mask.reshape(-1)
    hess = _dense_blocks(m._newton_hessian(y, problem))[np.ix_(free, free)]
    assert np.linalg.cond(hess) < 1e6, np.linalg.cond(hess)
    # in the units of the mean interval beside each key, the same problem's Hessian
    # is nearly singular to float64
    old = np.asarray(problem.scale).copy()
    hbar = 0.5 * (np.concatenate([dt[:1], dt]) + np.concatenate([dt, dt[-1:]]))[:, None]
    old[:, 0:3], old[:, 3:6], old[:, 6:] = 1.0 / hbar, 1.0 / hbar**2, 1.0
    ratio = (old / np.asarray(problem.scale)).reshape(-1)[free]
    assert np.linalg.cond(hess * ratio[:, None] * ratio[None, :]) > 1e12


@pytest.mark.parametrize("step", [60, 175])
def test_newton_reaches_the_levenberg_marquardt_optimum_in_few_steps(step):
    times, keys = walk(N_KEYS, step, seed=12)
    c = qs.fit_minimal_acceleration(times, keys)
    assert isinstance(qs.default_solver(jnp.float64), qs.BlockNewton)
    steps, hessians = int(c.stats["num_steps"]), int(c.stats["num_hessians"])
    # measured: 4-6 steps with one Hessian at 10-60 degrees, 12-23 steps with 7-12
    # Hessians at 175 (Newton throughout: 4 and 7-21; Gauss-Newton: 7-11 and 116-256)
    assert steps <= (8 if step == 60 else 25), steps
    assert hessians <= (1 if step == 60 else steps), hessians
    lm = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12, linear_solver=qs.BlockTridiagonalNormal())
    # The reference's values are compared, not its flag: at the optimum it may never meet
    # its stopping test (at 60 degrees under the test run's -O0 code generation it ran
    # all 2000 steps of a trial for any tolerance from 1e-12 to 1e-9, with J equal to
    # 2e-16 and the velocities to 7e-11; 19-26 steps at -O1, 91-95 at 175 degrees).
    ref = qs.fit_minimal_acceleration(times, keys, solver=lm, max_steps=400, throw=False)
    np.testing.assert_allclose(float(qs.energy(c)), float(qs.energy(ref)), rtol=1e-11)
    # At 175 degrees Gauss-Newton converges linearly along a nearly flat direction and
    # stops short of the optimum in the velocities: measured 0.5e-6 to 1.3e-6 from a
    # BlockNewton solve to 1e-13 (J equal to 1e-14), depending on the code's rounding
    # (XLA's defaults or the test run's options), where the default fit is within 2e-14
    # of that solve; at 60 degrees 3e-11.
    np.testing.assert_allclose(c.velocities, ref.velocities, atol=1e-6 if step == 60 else 5e-6)


def test_newton_stops_where_the_energy_reaches_its_rounding():
    """Large steps beside much longer intervals: the solve reaches `f`'s rounding while
    a nearly flat direction keeps its step above the tolerance. It stops there (two
    Newton steps in a row predicting less than `eps |f|`) instead of running out of
    steps (it ran all 256 before; with 1000 it still did not meet the step test)."""
    n = 8
    dt = 10.0 ** np.random.default_rng(1).uniform(-1.5, 0, n - 1)
    times = np.concatenate([[0.0], np.cumsum(dt)])
    keys = walk(n, 150, seed=1)[1]
    c = qs.fit_minimal_acceleration(times, keys)
    assert int(c.stats["num_steps"]) < 256
    ref = qs.fit_minimal_acceleration(times, keys, max_steps=1000, throw=False)
    np.testing.assert_allclose(float(qs.energy(c)), float(qs.energy(ref)), rtol=1e-10)
    assert float(jnp.max(qj.distance(c(jnp.asarray(times)), jnp.asarray(keys)))) < 1e-12


def _assert_at_newtons_limit(c, times, keys, careful=False, j_rtol=1e-11, v_atol=1e-8):
    """`c` is where Newton at every step (the fit's Hessian) reaches at 1e-12: J to
    `j_rtol`, the velocities to `v_atol` of their largest."""
    newton = qs.BlockNewton(rtol=1e-12, atol=1e-12, reuse=0.0, careful=careful)
    ref = qs.fit_minimal_acceleration(times, keys, solver=newton, max_steps=1000)
    np.testing.assert_allclose(float(qs.energy(c)), float(qs.energy(ref)), rtol=j_rtol)
    np.testing.assert_allclose(
        c.velocities, ref.velocities, rtol=0, atol=v_atol * float(jnp.max(jnp.abs(ref.velocities)))
    )


def test_damping_after_a_rejection_follows_nielsen():
    """120-degree steps beside intervals up to 100x longer: a well-predicted step
    divided the damping by 100 and the nearly undamped step after it was rejected,
    over and over, until the solve ran out of its 256 steps. With Nielsen's update
    after a rejection it converges (89 steps; the default, with its careful Hessians and
    relaxed chord steps, 28; 43 and 30 with two bubbles per segment), to the point that
    Newton at every step reaches at a tighter tolerance."""
    n = N_KEYS
    keys = walk(n, 120, seed=1)[1]
    dt = 10.0 ** np.random.default_rng(101).uniform(-2, 0, n - 1)
    times = np.concatenate([[0.0], np.cumsum(dt)])
    c = qs.fit_minimal_acceleration(times, keys, solver=PLAIN)  # raises if out of steps
    assert int(c.stats["num_steps"]) < 256
    # J to 1e-9: the set is ill-conditioned, and where the two solves stop along its
    # nearly flat direction moves with rounding. With two bubbles per segment they
    # stopped 2.5e-11 apart in J at XLA's default options (velocities 2.5e-9 of their
    # largest), equal at the test run's; a change of ~1e-13 in the inverse Jacobian's
    # series (12 terms instead of 8) had been enough to move them. With three, 1.2e-10
    # apart at the test run's options and 3.1e-10 at XLA's defaults
    # (`QUATJAX_TEST_XLA_DEFAULTS=1`; 89 steps against 74 of Newton at every step). The
    # velocities, to 1e-8 of their largest until the compiler options kept the small
    # products and reductions on one thread: then 1.18e-8 apart (one of 36 entries over),
    # their other order of summation moving the stop along that direction.
    _assert_at_newtons_limit(c, times, keys, j_rtol=1e-9, v_atol=3e-8)


def test_a_poorly_predicted_step_makes_the_damping_cautious():
    """Random rotations (steps up to 180 degrees) at intervals up to 30x apart: after a
    rejection the damping fell back below its initial value, and accepted steps along a
    nearly flat valley, each predicted ~30x too well (rho ~ 0.03), kept it there: 104
    steps. Counting such steps as cautious (Nielsen's update) takes 37 (the default, with
    its careful Hessians, 22; 55 and 21 with two bubbles per segment), to the point that
    Newton at every step reaches at a tighter tolerance."""
    times, keys = _random_rotations(7, 30)
    c = qs.fit_minimal_acceleration(times, keys, solver=PLAIN)
    assert int(c.stats["num_steps"]) < 60
    _assert_at_newtons_limit(c, times, keys)


def test_careful_hessians_take_the_energys_nodes():
    """Random rotations at intervals up to 100x apart: with the 8-node Hessian
    throughout this set runs out of its 256 steps (the model fails along segments that
    wind far). The default solver (`careful=True`) takes its first Hessian at 7 nodes and
    the energy's 12 for the Hessians after it (or after the first rejected or poorly
    predicted step), in two groups of 7 (equal to the 12-node Hessian to rounding), and
    the solve converges (42 steps; 55 with two bubbles per segment), to the point that
    Newton at every step reaches at a tighter tolerance. (Where the 8-node solve stops,
    J is 3e-6 lower, relative; it was higher from the warm start before `_warm_start`'s:
    not at a stationary point, and the energy is not convex here, so J is not compared.)"""
    n = N_KEYS
    times, keys = _random_rotations(1, 100)
    stuck = qs.fit_minimal_acceleration(times, keys, solver=PLAIN, throw=False)
    assert stuck.result != optx.RESULTS.successful
    assert qs.default_solver(jnp.float64).careful
    c = qs.fit_minimal_acceleration(times, keys)  # raises if not solved
    assert int(c.stats["num_steps"]) < 60
    _assert_at_newtons_limit(c, times, keys, careful=True)
    # the grouped Hessians are the 12- and the 7-node one; careful=False's the 8-node one
    problem = m._Problem(
        jnp.asarray(times), c.keys, jnp.asarray(m._end_mask(n)), jnp.zeros((n, m.BLOCK))
    )
    y = jnp.asarray(np.random.default_rng(2).normal(size=(n, m.BLOCK)))
    z = problem.segment_inputs(y * problem.scale)

    @jit
    def hessians(y, problem):
        weight, scale = m._free_weight(problem), problem.residual_scale**2
        orders = (m.QUAD_ORDER, m.GROUP_ORDER, m.HESSIAN_ORDER)
        direct = [
            m._key_hessian(scale * m._segment_hessian(z, order), weight, problem.mask)
            for order in orders
        ]
        grouped = [m._newton_hessian(y, problem, jnp.array(c)) for c in (True, False)]
        return [*grouped, m._newton_hessian(y, problem)], direct

    got, want = hessians(y, problem)
    assert (m.GROUP_ORDER, m.HESSIAN_ORDER) == (7, 8)
    for blocks, ref_blocks in zip(got, want, strict=True):
        for a, ref in zip(blocks, ref_blocks, strict=True):
            np.testing.assert_allclose(a, ref, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(ref))))
    # the 7-node Hessian is not the 12-node one (what the careful ones add)
    far = float(jnp.max(jnp.abs(got[1][0] - want[0][0])) / jnp.max(jnp.abs(want[0][0])))
    assert far > 1e-6, far
    # under vmap (its rule: the members' segments as one list), each member's own; a
    # batched flag is one decision for all, as `BlockNewton` makes it
    zb, flags = jnp.stack([z, z[::-1]]), jnp.array([False, True])
    batched = jit(jax.vmap(m._grouped_hessians))(zb, flags)
    unbatched_z = jit(jax.vmap(m._grouped_hessians, in_axes=(None, 0)))(z, flags)
    for j in range(2):
        ref = m._grouped_hessians(zb[j], jnp.array(True))
        atol = 1e-13 * float(jnp.max(jnp.abs(ref)))
        np.testing.assert_allclose(batched[j], ref, rtol=0, atol=atol)
        ref = m._grouped_hessians(z, jnp.array(True))
        np.testing.assert_allclose(unbatched_z[j], ref, rtol=0, atol=atol)


def test_hessians_of_many_segments_take_the_entries_and_agree():
    """From `ENTRY_ROWS` segments on, the grouped Hessians take the node curvatures entry
    by entry (`_node_entries`), smaller ones the batched products: the same blocks, for
    both of the careful solver's rules, and a vmapped batch whose members' Hessians run
    as one list of that many segments fits as each member alone does."""
    n = 300
    times, keys = walk(n, 90, seed=4)
    keys = qs._curve.unflip(jnp.asarray(keys))
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=(n, m.BLOCK)))
    z = m._segment_inputs(x, 2.0 * m._rel_log(keys[:-1], keys[1:]), jnp.diff(jnp.asarray(times)))
    assert z.shape[0] >= m.ENTRY_ROWS
    grouped = jit(m._grouped_hessians)
    for careful, order in ((False, m.GROUP_ORDER), (True, m.QUAD_ORDER)):
        got, ref = grouped(z, jnp.array(careful)), _segment_hessian(z, order)
        atol = 1e-13 * float(jnp.max(jnp.abs(ref)))
        np.testing.assert_allclose(got, ref, rtol=0, atol=atol)
    # 32 fits of 10 keys: 288 segments at once under vmap, 9 alone
    members, count = 32, 10
    assert members * (count - 1) >= m.ENTRY_ROWS > count - 1
    data = [walk(count, 60, seed=100 + i) for i in range(members)]
    tb = jnp.asarray(np.stack([d[0] for d in data]))
    kb = jnp.asarray(np.stack([d[1] for d in data]))
    batched = jit(jax.vmap(lambda t, k: qs.fit_minimal_acceleration(t, k).coefficients))(tb, kb)
    for i in (0, 17, 31):
        alone = qs.fit_minimal_acceleration(tb[i], kb[i]).coefficients
        np.testing.assert_allclose(batched[i], alone, rtol=0, atol=1e-10)


def test_careful_hessians_under_vmap():
    """A vmapped batch whose first member is the careful test's hard set (out of steps
    with the 8-node Hessian) and the others ordinary walks: the members take the careful
    Hessians together once one needs them (`_grouped_hessians`' rule), and each ends
    where its own fit does (measured: the hard one in 32 steps, as alone)."""
    n = N_KEYS
    times, keys = _random_rotations(1, 100)
    batch = [(times, keys)] + [walk(n, step, seed=20 + i) for i, step in enumerate((30, 60))]
    t = jnp.stack([jnp.asarray(b[0]) for b in batch])
    k = jnp.stack([jnp.asarray(b[1]) for b in batch])
    fitted = jax.vmap(qs.fit_minimal_acceleration)(t, k)  # raises if a member is unsolved
    assert int(fitted.stats["num_steps"][0]) < 60
    energies = jax.vmap(qs.energy)(fitted)
    for i in range(len(batch)):
        one = qs.fit_minimal_acceleration(t[i], k[i])
        np.testing.assert_allclose(float(energies[i]), float(qs.energy(one)), rtol=1e-10)
        scale = float(jnp.max(jnp.abs(one.velocities)))
        np.testing.assert_allclose(fitted.velocities[i], one.velocities, atol=1e-7 * scale)


def test_newton_recovers_from_a_bad_start():
    """A start far from the optimum (indefinite Hessian): the trust region still descends."""
    n = N_KEYS
    times, keys = walk(n, 150, seed=4)
    keys = jnp.asarray(qs._curve.unflip(jnp.asarray(keys)))
    mask = m._end_mask(n)
    problem = m._Problem(jnp.asarray(times), keys, jnp.asarray(mask), jnp.zeros((n, m.BLOCK)))
    x0 = jnp.asarray(np.random.default_rng(5).normal(size=(n, m.BLOCK)) * 5.0)
    x0 = problem.effective(x0)
    x, result, _ = m._solve(problem, x0, None, 256, False)
    assert result == optx.RESULTS.successful
    ref = qs.fit_minimal_acceleration(times, keys)
    np.testing.assert_allclose(2.0 * float(problem.objective(x)), float(qs.energy(ref)), rtol=1e-9)


def test_newton_throughout_and_under_vmap():
    """`reuse=0` evaluates the Hessian at every step; the default's chord steps stop
    within the tolerance (1e-8, in the solver's units) of Newton's limit, which
    converges quadratically; vmapped solves share the decision."""
    for step in (10, 60, 150):
        times, keys = walk(N_KEYS, step, seed=12)
        lazy = qs.fit_minimal_acceleration(times, keys)
        newton = qs.fit_minimal_acceleration(
            times, keys, solver=qs.BlockNewton(rtol=1e-8, atol=1e-8, reuse=0.0)
        )
        steps = int(newton.stats["num_steps"])
        assert int(newton.stats["num_hessians"]) == steps <= (5 if step <= 60 else 12)
        assert int(lazy.stats["num_hessians"]) < int(lazy.stats["num_steps"])
        h = float(np.mean(np.diff(times)))  # `_Problem.scale`: omega h, alpha h^2
        np.testing.assert_allclose(newton.velocities * h, lazy.velocities * h, atol=1e-8)
        np.testing.assert_allclose(
            newton.accelerations * h**2, lazy.accelerations * h**2, atol=1e-8
        )

    batch = [walk(N_KEYS, step, seed=20 + i) for i, step in enumerate((30, 60, 120))]
    t = jnp.stack([jnp.asarray(b[0]) for b in batch])
    k = jnp.stack([jnp.asarray(b[1]) for b in batch])
    fitted = jax.vmap(qs.fit_minimal_acceleration)(t, k)
    hessians = np.asarray(fitted.stats["num_hessians"])
    assert np.all(hessians < np.asarray(fitted.stats["num_steps"])), hessians
    for i in range(len(batch)):
        one = qs.fit_minimal_acceleration(t[i], k[i])
        np.testing.assert_allclose(fitted.velocities[i], one.velocities, atol=1e-7)
        np.testing.assert_allclose(fitted.accelerations[i], one.accelerations, atol=1e-6)


def test_vmapped_fits_in_chunks_equal_single_fits(monkeypatch):
    """Under `jax.vmap` (on CPU) the members' solves run in strided chunks of about
    `CHUNK` segments (`_solve_members`): with `CHUNK = 23`, five fits of 12 keys run in
    three chunks of two (members 0 and 3, 1 and 4, 2 and a repeat of 4), and come back
    in order, equal to single fits; with times shared (unbatched) and a batched clamped
    start; and gradients pass through."""
    calls = []
    original = m._map_in_chunks

    def spy(fn, xs, most, strided=False):
        calls.append((jax.tree_util.tree_leaves(xs)[0].shape[0], most, strided))
        return original(fn, xs, most, strided)

    monkeypatch.setattr(m, "CHUNK", 23)  # 11 segments per fit: 2 members per chunk
    monkeypatch.setattr(m, "_map_in_chunks", spy)
    monkeypatch.setenv("QUATJAX_FIT_THREADS", "1")  # one program (no parts on threads)
    batch = [walk(N_KEYS, step, seed=40 + i) for i, step in enumerate((20, 60, 100, 140, 170))]
    times = jnp.asarray(batch[0][0])
    keys = jnp.stack([jnp.asarray(b[1]) for b in batch])
    rates = jnp.asarray(np.random.default_rng(8).normal(size=(5, 3)))

    def fit(k, v):
        return qs.fit_minimal_acceleration(times, k, start_velocity=v)

    fitted = jax.vmap(fit)(keys, rates)
    assert (5, 2, True) in calls, calls
    for i in range(5):
        one = fit(keys[i], rates[i])
        np.testing.assert_allclose(fitted.velocities[i], one.velocities, atol=1e-8)
        np.testing.assert_allclose(fitted.accelerations[i], one.accelerations, atol=1e-7)
        np.testing.assert_allclose(fitted.coefficients[i], one.coefficients, atol=1e-8)

    # derivatives (from `_implicit`, outside the batching rule) through the chunked
    # vmap: the derivative of the summed energies along a direction in keys and rates
    # against central differences of the same vmapped fits (one compiled program)
    def total(k, v):
        return jnp.sum(jax.vmap(lambda c: qs.energy(c))(jax.vmap(fit)(k, v)))

    rng = np.random.default_rng(9)
    dk, dv = (jnp.asarray(rng.normal(size=a.shape)) for a in (keys, rates))
    # jitted with the fit's compiler options: 21 s to compile against 35 s eagerly
    jvp = jit(lambda k, v: jax.jvp(total, (k, v), (dk, dv))[1])
    slope = jvp(keys, rates)
    eps = 1e-6
    diff = total(keys + eps * dk, rates + eps * dv) - total(keys - eps * dk, rates - eps * dv)
    np.testing.assert_allclose(slope, diff / (2 * eps), rtol=1e-6)


_TWICE_ON_THREADS = """
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from quatjax import splines as qs
q = np.random.default_rng(0).normal(size=(1000, 20, 4))
keys = q / np.linalg.norm(q, axis=-1, keepdims=True)
times = np.broadcast_to(np.arange(20.0), (1000, 20))
for _ in range(2):
    jax.block_until_ready(jax.vmap(qs.fit_minimal_acceleration)(times, keys).coefficients)
print("done")
"""


def test_eager_vmapped_fits_on_threads_run_again():
    """The eager 1000 x 20 batch on two threads, twice, in a new process: the second
    call runs the two parts' one program concurrently (the first compiles it alone).
    With the condensed bubble blocks inverted by LAPACK's batched `inv` it hung there,
    every XLA worker idle (`_banded._gauss_jordan_inverse`); a hang fails here by the
    timeout instead of stalling the suite."""
    env = {**os.environ, "QUATJAX_FIT_THREADS": "2"}
    out = subprocess.run(
        [sys.executable, "-c", _TWICE_ON_THREADS],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert out.returncode == 0 and out.stdout.strip() == "done", out.stderr[-2000:]


def test_eager_vmapped_fits_split_over_cores(monkeypatch):
    """Under one eager `jax.vmap` on CPU with at least `2 CHUNK` segments, the batch runs
    in equal parts, one thread per core (`_on_cores`): with `CHUNK = 23` and two cores,
    five fits of 12 keys (55 segments) in two parts of three (the last member repeated);
    members equal to single fits and in order, with the times shared; a bad member still
    raises; nested vmaps and fits inside a `jit` stay one program."""
    parts = []
    original = m._in_threads

    def spy(batched, arrays, fixed, workers):
        parts.append((arrays[0].shape[0], workers))
        return original(batched, arrays, fixed, workers)

    monkeypatch.setattr(m, "CHUNK", 23)
    monkeypatch.setattr(m, "_cores", lambda: 2)
    monkeypatch.delenv("QUATJAX_FIT_THREADS", raising=False)
    monkeypatch.setattr(m, "_in_threads", spy)
    batch = [walk(N_KEYS, step, seed=50 + i) for i, step in enumerate((20, 60, 100, 140, 170))]
    times = jnp.asarray(batch[0][0])
    keys = jnp.stack([jnp.asarray(b[1]) for b in batch])
    fitted = jax.vmap(qs.fit_minimal_acceleration, in_axes=(None, 0))(times, keys)
    assert parts == [(5, 2)], parts
    assert fitted.coefficients.shape == (5, N_KEYS - 1, m.DEGREE + 1, 3)
    assert fitted.stats["num_steps"].shape == (5,) and np.all(fitted.stats["max_steps"] == 256)
    for i in range(5):
        one = qs.fit_minimal_acceleration(times, keys[i])
        np.testing.assert_allclose(fitted.coefficients[i], one.coefficients, atol=1e-8)
        np.testing.assert_allclose(fitted.velocities[i], one.velocities, atol=1e-8)
    # the checks of every part, raised after they return
    bad = jnp.stack([jnp.asarray(batch[0][0])] * 5).at[3, 4].set(batch[0][0][3])
    with pytest.raises(eqx.EquinoxRuntimeError, match="`times` must be finite and strictly"):
        jax.vmap(qs.fit_minimal_acceleration)(bad, keys)
    assert len(parts) == 2, parts
    # nested vmaps, and a jitted vmap: one program, no threads
    nested = jax.vmap(jax.vmap(qs.fit_minimal_acceleration, in_axes=(None, 0)), in_axes=(None, 0))
    twice = nested(times, jnp.stack([keys, keys]))
    np.testing.assert_allclose(twice.coefficients[1], fitted.coefficients, atol=1e-8)
    jitted = jit(jax.vmap(qs.fit_minimal_acceleration, in_axes=(None, 0)))(times, keys)
    np.testing.assert_allclose(jitted.coefficients, fitted.coefficients, atol=1e-8)
    assert len(parts) == 2, parts
    # `QUATJAX_FIT_THREADS` caps the threads: 1, none; and a bad value is named
    monkeypatch.setenv("QUATJAX_FIT_THREADS", "1")
    capped = jax.vmap(qs.fit_minimal_acceleration, in_axes=(None, 0))(times, keys)
    np.testing.assert_allclose(capped.coefficients, fitted.coefficients, atol=1e-8)
    assert len(parts) == 2, parts
    for value in ("0", "two"):
        monkeypatch.setenv("QUATJAX_FIT_THREADS", value)
        with pytest.raises(ValueError, match="`QUATJAX_FIT_THREADS` must be a positive"):
            jax.vmap(qs.fit_minimal_acceleration, in_axes=(None, 0))(times, keys)


def test_fits_off_cpu_take_the_one_program_paths(monkeypatch):
    """Off CPU (a GPU, as `jax.default_backend()` names it; emulated here, since CI has
    none) the fit takes none of its CPU paths: an eager `jax.vmap` is one program with
    every member in one chunk (no parts on threads, no chunks of `CHUNK` segments), one
    long eager fit is one program (no windows), and neither gets the CPU's compiler
    options; the results equal the CPU paths' and a bad member still raises."""
    chunks, threads, windows, options = [], [], [], []
    spies = {
        # the members' chunks (strided); the per-segment work's chunks are not strided
        "_map_in_chunks": lambda f, xs, most, strided=False: strided and chunks.append(most),
        "_in_threads": lambda *args: threads.append(args[-1]),
        "_in_parts": lambda *args: windows.append(args[-1]),
        "compiler_options": lambda backend=None: options.append(backend),
    }
    for name, record in spies.items():
        original = getattr(m, name)

        def spy(*args, _original=original, _record=record, **kw):
            _record(*args, **kw)
            return _original(*args, **kw)

        monkeypatch.setattr(m, name, spy)
    monkeypatch.setattr(m, "CHUNK", 23)  # 11 segments per fit: 2 members per chunk
    monkeypatch.setattr(m, "PART_SEGMENTS", 40)
    monkeypatch.setattr(m, "_cores", lambda: 2)
    monkeypatch.delenv("QUATJAX_FIT_THREADS", raising=False)
    # 7 members (a batch size no other test traces) and 130 keys: on CPU, two parts of 4
    # members in chunks of 2, and two windows
    batch = [walk(N_KEYS, 20 + 25 * i, seed=70 + i) for i in range(7)]
    times = jnp.asarray(batch[0][0])
    keys = jnp.stack([jnp.asarray(b[1]) for b in batch])
    long_times, long_keys = (jnp.asarray(a) for a in walk(130, 90, seed=77))
    vmapped = jax.vmap(qs.fit_minimal_acceleration, in_axes=(None, 0))
    on_cpu = vmapped(times, keys), qs.fit_minimal_acceleration(long_times, long_keys)
    assert threads == [2] and windows == [2] and set(chunks) == {2}, (threads, windows, chunks)

    chunks.clear(), threads.clear(), windows.clear()
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    off_cpu = vmapped(times, keys), qs.fit_minimal_acceleration(long_times, long_keys)
    assert chunks == [7] and threads == [] and windows == [], (chunks, threads, windows)
    assert "gpu" in options and "cpu" not in options[options.index("gpu") :], options
    for a, b in zip(off_cpu, on_cpu, strict=True):
        assert bool(jnp.all(a.result == optx.RESULTS.successful))
        for name in ("coefficients", "velocities", "accelerations"):
            x, y = getattr(a, name), getattr(b, name)
            np.testing.assert_allclose(x, y, atol=1e-9 * float(jnp.abs(y).max()), err_msg=name)
    bad = jnp.stack([times] * 7).at[5, 4].set(times[3])
    with pytest.raises(eqx.EquinoxRuntimeError, match="in member 5 of the vmapped batch"):
        jax.vmap(qs.fit_minimal_acceleration)(bad, keys)


@pytest.mark.parametrize("n", [3 * 256 + 2, 1000, 10_000, 10_001])
@pytest.mark.parametrize("parts", [2, 3, 7])
def test_parts_of_one_long_fit_overlap_by_enough(n, parts):
    """`_part_layout`: equal windows from key 0 to key `n - 1`, each glue key at least
    `PART_OVERLAP` keys inside both windows it joins."""
    size, starts, glues = m._part_layout(n, parts)
    assert len(starts) == parts and len(glues) == parts - 1
    assert starts[0] == 0 and starts[-1] + size == n
    assert starts == sorted(starts) and glues == sorted(glues)
    for j, g in enumerate(glues):
        assert g - starts[j + 1] >= m.PART_OVERLAP
        assert starts[j] + size - 1 - g >= m.PART_OVERLAP
    assert size - 1 <= -(-(n - 1) // parts) + 2 * m.PART_OVERLAP + 1  # the overlap, no more


def _spy_on_glue(monkeypatch) -> list:
    """The glue checks' verdicts (`_glued`'s `agree`), in order, from now on."""
    agreed = []
    glue = m._glued

    def spy(*args):
        curve, agree = glue(*args)
        agreed.append(agree)
        return curve, agree

    monkeypatch.setattr(m, "_glued", spy)
    return agreed


def test_one_long_fit_in_parts_equals_one_program(monkeypatch):
    """An eager fit with at least `2 PART_SEGMENTS` segments runs in overlapping windows,
    one thread each, glued (`_in_parts`): with `PART_SEGMENTS = 40` and three cores, 150
    keys (random signs, both ends clamped) in three windows equal the fit in one program;
    C2 at the glue keys; the first failed input check of any window is raised; shape errors
    name the caller's shapes; an unsolved window is reported; and where the windows
    disagree at a glue key (`PART_OVERLAP = 2`), the fit runs again in one program."""
    calls = []
    original = m._in_parts

    def spy(program, data, fixed, parts):
        calls.append(parts)
        return original(program, data, fixed, parts)

    monkeypatch.setattr(m, "PART_SEGMENTS", 40)
    monkeypatch.setattr(m, "_cores", lambda: 3)
    monkeypatch.delenv("QUATJAX_FIT_THREADS", raising=False)
    monkeypatch.setattr(m, "_in_parts", spy)
    n = 150
    times, keys = walk(n, 120, seed=61)
    signs = np.where(np.random.default_rng(2).random(n) < 0.5, -1.0, 1.0)
    times, keys = jnp.asarray(times), jnp.asarray(keys * signs[:, None])
    ends = {"start_velocity": jnp.array([0.3, -0.2, 0.5]), "end_velocity": jnp.array([0, 1.0, 0])}

    def fit(threads, **kw):
        monkeypatch.setenv("QUATJAX_FIT_THREADS", threads)
        return qs.fit_minimal_acceleration(times, keys, **{**ends, **kw})

    glued, one = fit("3"), fit("1")
    assert calls == [3], calls
    size, starts, glues = m._part_layout(n, 3)
    assert glued.result == optx.RESULTS.successful
    np.testing.assert_array_equal(glued.keys, one.keys)  # sign-continuous across windows
    np.testing.assert_array_equal(glued.times, one.times)
    for name in ("coefficients", "velocities", "accelerations"):
        a, b = getattr(glued, name), getattr(one, name)
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, atol=1e-9 * float(jnp.abs(b).max()), err_msg=name)
    assert int(glued.stats["num_steps"]) > 0 and glued.stats["max_steps"] == 256
    np.testing.assert_allclose(qs.energy(glued), qs.energy(one), rtol=1e-12)
    np.testing.assert_allclose(qj.distance(glued(times), keys), 0.0, atol=1e-12)
    knots = times[np.asarray(glues)]
    for f in (glued.angular_velocity, glued.angular_acceleration):
        jump = np.abs(np.asarray(f(knots + 1e-9)) - np.asarray(f(knots - 1e-9))).max()
        assert jump < 1e-6 * float(jnp.abs(one.accelerations).max())
    # the world-frame end velocities, met by the first and last windows
    np.testing.assert_allclose(glued.angular_velocity(times[0]), ends["start_velocity"], atol=1e-10)
    np.testing.assert_allclose(glued.angular_velocity(times[-1]), ends["end_velocity"], atol=1e-10)
    # turns are sliced with the windows (one at a glue key, one in an overlap): the same
    # curve as one program, its keys' signs turned alike
    turns = np.zeros(n - 1)
    turns[[5, glues[0], glues[1] + 10, n - 3]] = [-1, -1, -2, -1]
    glued_turned, one_turned = fit("3", turns=turns), fit("1", turns=turns)
    assert calls[-1] == 3 and glued_turned.result == optx.RESULTS.successful
    np.testing.assert_array_equal(glued_turned.keys, one_turned.keys)
    scale = float(jnp.abs(one_turned.coefficients).max())
    np.testing.assert_allclose(
        glued_turned.coefficients, one_turned.coefficients, atol=1e-9 * scale
    )

    # checks: a NaN key in the last window and repeated times in the first; the times'
    # check comes first in `_INPUT_CHECKS`, as one program reports it
    monkeypatch.setenv("QUATJAX_FIT_THREADS", "3")
    bad_keys = keys.at[n - 5, 1].set(jnp.nan)
    with pytest.raises(eqx.EquinoxRuntimeError, match=rf"`keys` must be finite.*keys\[{n - 5}\]"):
        qs.fit_minimal_acceleration(times, bad_keys)
    with pytest.raises(eqx.EquinoxRuntimeError, match="`times` must be finite and strictly"):
        qs.fit_minimal_acceleration(times.at[3].set(times[2]), bad_keys)
    # mismatched shapes: the one program's errors, with the caller's shapes (windows had
    # named theirs, and fitted 145 keys to the first 145 of 150 times without a word)
    for t, k, message in (
        (times[:140], keys, "got 140 and 150"),
        (times, keys[:145], "got 150 and 145"),
        (times, keys[:, :3], r"got shape \(150, 3\)"),
    ):
        with pytest.raises(ValueError, match=message):
            qs.fit_minimal_acceleration(t, k)
    # an unsolved window: the glued curve reports it (`throw=True` raises on that result)
    short = qs.fit_minimal_acceleration(times, keys, max_steps=2, throw=False)
    assert short.result != optx.RESULTS.successful
    assert short.coefficients.shape == (n - 1, m.DEGREE + 1, 3)
    # windows that overlap too little disagree at the glue keys: one program instead
    agreed = _spy_on_glue(monkeypatch)
    monkeypatch.setattr(m, "PART_OVERLAP", 2)
    again = fit("3")
    assert agreed == [False] and calls[-1] == 3, (agreed, calls)
    np.testing.assert_array_equal(again.coefficients, one.coefficients)


def test_one_long_fit_in_parts_in_float32(monkeypatch):
    """The windows of one eager float32 fit agree at their glue keys to the float32
    solver's tolerance, and the glued curve equals the fit in one program to it."""
    agreed = _spy_on_glue(monkeypatch)
    monkeypatch.setattr(m, "PART_SEGMENTS", 40)
    monkeypatch.setattr(m, "_cores", lambda: 2)
    times, keys = walk(120, 90, seed=62)
    times, keys = jnp.asarray(times, jnp.float32), jnp.asarray(keys, jnp.float32)
    monkeypatch.setenv("QUATJAX_FIT_THREADS", "2")
    glued = qs.fit_minimal_acceleration(times, keys)
    monkeypatch.setenv("QUATJAX_FIT_THREADS", "1")
    one = qs.fit_minimal_acceleration(times, keys)
    assert agreed == [True] and glued.coefficients.dtype == jnp.float32
    for name in ("coefficients", "velocities", "accelerations"):
        a, b = getattr(glued, name), getattr(one, name)
        np.testing.assert_allclose(a, b, atol=1e-4 * float(jnp.abs(b).max()), err_msg=name)
    np.testing.assert_allclose(qj.distance(glued(times), keys), 0.0, atol=1e-5)


def test_per_segment_work_in_chunks_equals_one_piece(monkeypatch):
    """`_by_chunks` (used above 1024 segments): equal chunks, padding dropped."""
    times, keys = walk(N_KEYS, 90, seed=6)
    keys = qs._curve.unflip(jnp.asarray(keys))
    x = np.random.default_rng(3).normal(size=(N_KEYS, m.BLOCK))
    deltas = 2.0 * m._rel_log(keys[:-1], keys[1:])
    z = m._segment_inputs(jnp.asarray(x), deltas, jnp.diff(jnp.asarray(times)))  # 11 segments
    whole = (_segment_gradient(z), _segment_hessian(z, m.HESSIAN_ORDER))
    monkeypatch.setattr(m, "CHUNK", 4)  # three chunks of 4, one row of padding
    hess8 = functools.partial(m._segment_hessian, order=m.HESSIAN_ORDER)
    chunked = jit(lambda z: (m._by_chunks(m._segment_gradient, z), m._by_chunks(hess8, z)))(z)
    leaves = jax.tree_util.tree_leaves
    for got, ref in zip(leaves(chunked), leaves(whole), strict=True):
        assert got.shape == ref.shape
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize(
    ("rows", "most", "devices", "expected"),
    [
        (1000, 53, 1, (19, 53)),  # one device: as many chunks as `most` needs, padded
        (9999, 1024, 1, (10, 1000)),
        (1000, 53, 2, (20, 50)),  # several: a size that divides the rows and splits evenly
        (1000, 53, 4, (25, 40)),
        (998, 53, 2, (19, 54)),  # 998 = 2 x 499: padded, to a size that splits evenly
        (8, 2, 4, (2, 4)),  # the sharding test's: two chunks of four members
        (3, 2, 4, (1, 4)),  # one chunk: no `lax.map`
    ],
)
def test_chunks_split_evenly_over_devices(rows, most, devices, expected):
    k, size = m._chunks(rows, most, devices)
    assert (k, size) == expected
    assert k * size >= rows and (k == 1 or (k - 1) * size < rows)  # no chunk of padding only
    if devices > 1 and k > 1:
        assert size % devices == 0


_TOY_SHAPE = (4, 2)  # (n, b) of `_toy_energy`


def _toy_energy(y, c=None):
    """A small convex energy of `y` `_TOY_SHAPE` whose Hessian is block tridiagonal,
    least near `c` (by default a fixed random one)."""
    if c is None:
        c = jnp.asarray(np.random.default_rng(7).normal(size=_TOY_SHAPE))
    d = y[1:] - y[:-1]
    return jnp.sum((y - c) ** 2) + 0.5 * jnp.sum(d**4) + 0.1 * jnp.sum(y**4)


def _toy_blocks(y, c=None):
    """`_toy_energy`'s Hessian as `(diag, lower, upper)`."""
    return _hessian_blocks(_toy_energy, y, c)


def _hessian_blocks(energy, y, *args):
    """`jax.hessian(energy)(y, *args)` of a block-tridiagonal energy of `y` `(n, b)` as
    `(diag, lower, upper)`."""
    n, b = y.shape
    h = jax.hessian(energy)(y, *args).reshape(n, b, n, b)
    i = jnp.arange(n)
    zero = jnp.zeros((1, b, b))
    lower = jnp.concatenate([zero, h[i[1:], :, i[:-1], :]])
    upper = jnp.concatenate([h[i[:-1], :, i[1:], :], zero])
    return h[i, :, i, :], lower, upper


def test_careful_flag_from_the_second_hessian_on():
    """`BlockNewton(careful=True)` calls its `hessian` with `careful` false for a solve's
    first Hessian and true from its second on; with `careful=False` without the keyword."""
    f, flags = _toy_energy, []

    def blocks(y, args, **kw):
        if "careful" in kw:
            jax.debug.callback(lambda v: flags.append(bool(v)), kw["careful"], ordered=True)
        else:
            flags.append(None)  # traced once: called without the keyword
        return _toy_blocks(y, args)

    def solve(careful):
        flags.clear()
        newton = qs.BlockNewton(rtol=1e-12, atol=1e-12, hessian=blocks, reuse=0.0, careful=careful)
        y0 = jnp.full(_TOY_SHAPE, 2.0)  # far enough for several Hessians
        sol = optx.minimise(lambda y, a: (f(y), jax.grad(f)(y)), newton, y0, has_aux=True)
        jax.effects_barrier()
        return sol, list(flags)

    sol, seen = solve(True)
    assert int(sol.stats["num_hessians"]) >= 3
    assert seen == [False] + [True] * (int(sol.stats["num_hessians"]) - 1), seen
    np.testing.assert_allclose(jax.grad(f)(sol.value), 0.0, atol=1e-9)
    plain, seen = solve(False)
    assert None in seen and False not in seen and True not in seen
    np.testing.assert_allclose(plain.value, sol.value, atol=1e-9)


def test_block_newton_with_the_hessian_from_fn():
    """Both protocols on a small convex problem: `fn` gives the Hessian (Newton at every
    step), or `hessian=` gives it apart (chord steps); the same minimum."""
    f, blocks = _toy_energy, _toy_blocks
    y0 = jnp.zeros(_TOY_SHAPE)
    plain = optx.minimise(
        lambda y, a: (f(y), (jax.grad(f)(y), blocks(y, a))),
        qs.BlockNewton(rtol=1e-10, atol=1e-10),
        y0,
        has_aux=True,
    )
    assert "num_hessians" not in plain.stats
    np.testing.assert_allclose(jax.grad(f)(plain.value), 0.0, atol=1e-9)
    chord = optx.minimise(
        lambda y, a: (f(y), jax.grad(f)(y)),
        qs.BlockNewton(rtol=1e-10, atol=1e-10, hessian=blocks),
        y0,
        has_aux=True,
    )
    assert int(chord.stats["num_hessians"]) < int(chord.stats["num_steps"])
    np.testing.assert_allclose(chord.value, plain.value, atol=1e-8)


@pytest.mark.parametrize("protocol", ["hessian field", "hessian from fn"])
def test_minimise_members_equals_vmapped_optimistix(protocol):
    """`minimise_members` (one loop over a batch's members, as the fit's batching rule
    runs it) gives what `jax.vmap` of `optimistix.minimise` gives, to the bit: values,
    results and stats, with members that converge in different numbers of steps, one
    that runs out of steps and one whose start is not finite."""
    rng = np.random.default_rng(11)
    c = jnp.asarray(rng.normal(size=(4, *_TOY_SHAPE)))
    y0 = jnp.stack([jnp.full(_TOY_SHAPE, s) for s in (0.0, 40.0, 1e3, 0.0)])
    y0 = y0.at[3, 1, 0].set(jnp.nan)
    if protocol == "hessian field":
        newton = qs.BlockNewton(rtol=1e-10, atol=1e-10, hessian=_toy_blocks)

        def fn(y, c):
            return _toy_energy(y, c), jax.grad(_toy_energy)(y, c)
    else:
        newton = qs.BlockNewton(rtol=1e-10, atol=1e-10)

        def fn(y, c):
            return _toy_energy(y, c), (jax.grad(_toy_energy)(y, c), _toy_blocks(y, c))

    max_steps = 20

    def one(y0, c):
        sol = optx.minimise(fn, newton, y0, c, has_aux=True, max_steps=max_steps, throw=False)
        return sol.value, sol.result, sol.stats

    want_y, want_result, want_stats = jax.jit(jax.vmap(one))(y0, c)
    got_y, got_result, got_stats = jax.jit(
        lambda y0, c: minimise_members(fn, newton, y0, c, max_steps)
    )(y0, c)
    steps = np.asarray(want_stats["num_steps"])
    assert steps[0] < steps[1] < steps[2] == max_steps and steps[3] == 0, steps
    results = [optx.RESULTS.successful, optx.RESULTS.successful]
    results += [optx.RESULTS.nonlinear_max_steps_reached, optx.RESULTS.nonfinite]
    want = np.asarray([r._value for r in results])
    np.testing.assert_array_equal(want_result._value, want)
    np.testing.assert_array_equal(got_result._value, want)
    np.testing.assert_array_equal(got_y, want_y)
    assert set(got_stats) == set(want_stats), (got_stats, want_stats)
    for name, value in want_stats.items():
        np.testing.assert_array_equal(got_stats[name], value, err_msg=name)


def test_relaxed_chord_step_solves_its_right_hand_side():
    """`_relaxed` (Anderson's depth 1 on chord steps): the step it returns solves the kept
    factorisation for the right-hand side it returns, `(H + lambda I) step = -rhs`, and
    `_step_model_change` with that right-hand side is the quadratic model's change
    `grad . step + step . H step / 2`; without a chord (a new factorisation), the plain
    solve."""
    rng = np.random.default_rng(5)
    h = _toy_blocks(jnp.asarray(rng.normal(size=_TOY_SHAPE)))
    damping = 0.3
    shifted = (h[0] + damping * jnp.eye(_TOY_SHAPE[1]), h[1], h[2])
    factors = block_factor(*shifted)

    def solve(r):  # -(H + lambda I)^-1 r
        return -block_solve(factors, h[1], r)

    g_prev, g, r_prev = (jnp.asarray(rng.normal(size=_TOY_SHAPE)) for _ in range(3))
    # a stand-in with the fields of the solver's state that `_relaxed` reads
    state = types.SimpleNamespace(raw=solve(g_prev), rhs=r_prev, grad=g_prev)
    state.first_step = jnp.array(False)
    raw, diff = solve(g), solve(r_prev)
    step, rhs = _relaxed(raw, g, diff, state, jnp.array(True))
    assert float(jnp.max(jnp.abs(step - raw))) > 1e-3  # relaxed
    np.testing.assert_allclose(block_matvec(shifted, step), -rhs, atol=1e-12)
    model = jnp.sum(g * step) + 0.5 * jnp.sum(step * block_matvec(h, step))
    np.testing.assert_allclose(_step_model_change(g, step, damping, rhs), model, rtol=1e-12)
    np.testing.assert_allclose(
        _step_model_change(g, raw, damping), _step_model_change(g, raw, damping, g), rtol=1e-12
    )
    plain = _relaxed(raw, g, diff, state, jnp.array(False))
    np.testing.assert_array_equal(plain[0], raw)
    np.testing.assert_array_equal(plain[1], g)


def test_relaxed_chord_steps_reach_the_same_curve():
    """The default solver relaxes its chord steps (`relax=True`): on a walk of 150-degree
    steps it takes fewer steps than without (measured, with the default's `reuse=0.5`: 12
    against 21; with `reuse=0.1` 10 against 19, and over 40 walks of 90-175 degree steps
    309 against 330) and ends where Newton at every step does; on the small convex
    problem both reach its minimum."""
    default = qs.default_solver(jnp.float64)
    assert default.relax
    times, keys = walk(N_KEYS, 150, seed=15)
    relaxed = qs.fit_minimal_acceleration(times, keys)
    plain = qs.fit_minimal_acceleration(
        times, keys, solver=qs.BlockNewton(rtol=1e-8, atol=1e-8, careful=True, reuse=default.reuse)
    )
    assert int(relaxed.stats["num_steps"]) < int(plain.stats["num_steps"])
    _assert_at_newtons_limit(relaxed, times, keys, careful=True)
    f = _toy_energy
    for relax in (False, True):
        newton = qs.BlockNewton(rtol=1e-12, atol=1e-12, hessian=_toy_blocks, relax=relax)
        y0 = jnp.full(_TOY_SHAPE, 2.0)
        sol = optx.minimise(lambda y, a: (f(y), jax.grad(f)(y)), newton, y0, has_aux=True)
        np.testing.assert_allclose(jax.grad(f)(sol.value), 0.0, atol=1e-9)


def _well_energy(y, args=None):
    """A block-tridiagonal energy of `y` `(6, 3)` whose last unknown per block is local (the
    structure `BlockNewton(local=1)` condenses): a double well `(y_j2^2 - 1)^2 / 4` coupled
    to its own block's first unknown only."""
    del args
    c = jnp.asarray(np.random.default_rng(5).normal(size=(6, 2)))
    n = y[:, :2]
    d = n[1:] - n[:-1]
    well = 0.25 * (y[:, 2] ** 2 - 1.0) ** 2 + 0.1 * y[:, 2] * y[:, 0]
    return jnp.sum((n - c) ** 2) + 0.5 * jnp.sum(d**4) + jnp.sum(well)


def _well_blocks(y, args=None):
    return _hessian_blocks(_well_energy, y)


def test_condensed_newton_recovers_from_a_singular_local_block():
    """The condensed factorisation inverts the local blocks without pivoting
    (`_banded._gauss_jordan_inverse`). Started where every local block of the first damped
    Hessian, `3 y^2 - 1 + lambda`, is zero to rounding (the whole system is not singular),
    its first step is far out (measured: 93.5 from pivots of ~1e-17, the plain
    factorisation's 93.6, with the minimum ~1 away); the trust region rejects it and damps,
    and the solve reaches the same minimum, in the same steps (18, 5 rejected), as the
    plain factorisation (LAPACK's pivoted inverse)."""
    damping = qs.BlockNewton(rtol=1e-10, atol=1e-10).initial_damping
    y0 = jnp.zeros((6, 3)).at[:, 2].set(np.sqrt((1.0 - damping) / 3.0))
    diag = _well_blocks(y0)[0]
    assert float(jnp.max(jnp.abs(diag[:, 2, 2] + damping))) < 1e-15  # singular, damped

    def solve(local):
        newton = qs.BlockNewton(rtol=1e-10, atol=1e-10, hessian=_well_blocks, local=local)
        fn = lambda y, a: (_well_energy(y), jax.grad(_well_energy)(y))  # noqa: E731
        return optx.minimise(fn, newton, y0, has_aux=True, max_steps=200)

    condensed, plain = solve(1), solve(0)
    np.testing.assert_allclose(jax.grad(_well_energy)(condensed.value), 0.0, atol=1e-8)
    h = _dense_blocks([np.asarray(x) for x in _well_blocks(condensed.value)])
    assert np.linalg.eigvalsh(h).min() > 0  # a minimum
    assert np.all(np.abs(np.abs(condensed.value[:, 2]) - 1.0) < 0.2)  # in the wells
    np.testing.assert_allclose(condensed.value, plain.value, atol=1e-8)
    assert int(condensed.stats["num_steps"]) == int(plain.stats["num_steps"])
    assert int(condensed.stats["num_accepted_steps"]) < int(condensed.stats["num_steps"])
