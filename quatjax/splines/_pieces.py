"""The minimal-acceleration fit with each key interval cut into pieces at free knots.

`fit_minimal_acceleration(..., pieces=m)`: each interval `[t_i, t_i+1]` is cut at
`m - 1` evenly spaced inner knots whose rotations `k_ij` are unknowns too, and the fit
is the curve of least `J` through the keys *and* the knots, over the knots:

    J*(e) = min_x J(x; keys, k(e)),    k_ij = b_ij Exp(e_ij),

`x` the unknowns of the fit through every key and knot (`_minimal`, solved by its
own solver), `b_ij` the plain fit's rotations at the knots' times, and `e` the
knots' rotation vectors, found by BFGS (`optimistix.BFGS`) on `J*(e)`. Its gradient
is the partial derivative of `J` in the knots at the inner optimum `x*(e)` (the
envelope theorem), which the fit's implicit derivative gives; at a minimum of `J*`
the curve is a Riemannian cubic across each knot as well as C2 there (a knot carries
no constraint, so the Euler-Lagrange constant `omega'' + omega x omega'` does not jump
there), so that the curve with `m` pieces is the fit of the keys, with `m` charts per
key interval instead of one ("variable projection": Golub & Pereyra 1973).

Why: on a long key interval beside short ones, where the curve arrives and leaves
fast, the least-`J` curve may spin on, once around S^3, rather than stop and turn back
(`docs/fitting.md`): on segment `i` it then passes near the antipode of the chart's
centre, where `Exp` folds the sphere `|r| = 2 pi` onto one point, and one polynomial
per segment does not follow it (the plain fit stops 30-93% above the optimum there). In
`m` pieces each chart covers `1/m` of the turn.

Derivatives with respect to the keys, times and end velocities: the implicit function
theorem in the keys' and knots' unknowns together (`_implicit_knots`), whose Hessian is
block tridiagonal in the nodes like the fit's; a gradient through a fit in pieces
compiles in ~1 minute (the BFGS solve of fits, with their gradients, is in its primal).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array

from .._algebra import _conj, _mul
from .._expmap import _exp_pure
from ._banded import block_thomas
from ._classic import _rel_log
from ._curve import unflip
from ._minimal import (
    BLOCK,
    QUAD_ORDER,
    _curve_of,
    _fixed_unknowns,
    _one_segment,
    _pinned_blocks,
    _problem_of,
    _segment_energy,
    _solution,
    _solved,
)


def _knot_times(times: Array, pieces: int) -> Array:
    """Every key's and knot's time `(m (n-1) + 1,)`: each interval cut evenly in `m`."""
    frac = jnp.arange(pieces, dtype=times.dtype) / pieces
    inner = times[:-1, None] + frac[None, :] * jnp.diff(times)[:, None]
    return jnp.concatenate([inner.reshape(-1), times[-1:]])


def _node_rotations(keys: Array, inner: Array) -> Array:
    """Keys and knots in time order, `(m (n-1) + 1, 4)`."""
    rows = jnp.concatenate([keys[:-1, None], inner], axis=1).reshape(-1, 4)
    return jnp.concatenate([rows, keys[-1:]])


def _knots(keys: Array, bases: Array, e: Array) -> Array:
    """The keys with the knots `b_ij Exp(e_ij)` between them, `(m (n-1) + 1, 4)`;
    `bases`, `e`: `(n-1, m-1, 4)` and `(n-1, m-1, 3)`."""
    return _node_rotations(keys, _mul(bases, _exp_pure(0.5 * e)))


# The most steps of the BFGS solve over the knots. Measured with 4 pieces (float64):
# 11-23 on walks of 6 and 12 keys at 60 degrees, 32-97 at 150-175 degrees, 58-100 on
# long-interval walks at 135-175 degrees (`benchmarks/splines.py --only pieces` and the
# oracle's walks).
KNOT_STEPS = 1024


def _knot_solver(dtype) -> optx.BFGS:
    """BFGS on the knots' rotation vectors: `J*` converges quadratically in them, so
    1e-8 (float64) or 1e-4 (float32) leaves it at rounding. (Measured: at 1e-11 the
    samples of three fits moved by less than 1e-7 rad, the rounding of that
    comparison, and `J` by 5e-15, in up to 5.7x the steps.)"""
    tol = 1e-8 if dtype == jnp.float64 else 1e-4
    return optx.BFGS(rtol=tol, atol=tol)


# The knots' derivative. Each node (key or knot) has `NODE` unknowns in its joint
# system: the fit's `BLOCK` unknowns `x`, then the rotation vector `e` of a change of its
# rotation, `n Exp(e)`. A segment's energy is a function of `A` inputs: its left node's
# `x`, its right node's `omega` and `alpha`, the two nodes' `e`, and its length `h`.
NODE = BLOCK + 3
A = BLOCK + 6 + 6 + 1
_LEFT = np.r_[0:BLOCK, BLOCK + 6 : BLOCK + 9]  # the left node's, in its order
_RIGHT = np.r_[BLOCK : BLOCK + 6, BLOCK + 9 : BLOCK + 12]  # the right node's
_AT_RIGHT = np.r_[0:6, BLOCK:NODE]  # where those go in the right node's unknowns


def _segment_energy_at(a: Array, left: Array, right: Array) -> Array:
    """One segment's energy at its inputs `a` `(A,)`, its nodes' rotations `left`,
    `right` turned by `Exp(e)`: `_one_segment`'s squares summed."""
    e_left, e_right = a[BLOCK + 6 : BLOCK + 9], a[BLOCK + 9 : BLOCK + 12]
    turned = _mul(left, _exp_pure(0.5 * e_left)), _mul(right, _exp_pure(0.5 * e_right))
    delta = 2.0 * _rel_log(*turned)
    z = jnp.concatenate([a[: BLOCK + 6], delta, a[-1:]])
    return jnp.sum(_one_segment(z) ** 2)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _implicit_knots(pieces, inner, x, times, keys, v0, v1, mask):
    """The identity on the knots `inner` `(n-1, m-1, 4)` of the fit in pieces, carrying
    their derivative w.r.t. `times`, `keys` (unit, unflipped) and the end velocities.

    At the optimum in the keys' and knots' unknowns `x` (the fit's, `(N, BLOCK)` for
    `N = m (n-1) + 1` nodes) and the knots' rotations, the gradient of `J` in both is
    zero; so `d(x, e) = -H^-1 (dg/dtheta) dtheta`, `H` the Hessian of `J` in `(x, e)`
    (block tridiagonal in the nodes, blocks of `NODE`), assembled from each segment's
    `jax.hessian` in its `A` inputs, with the keys' `e` and the fit's pinned `x` pinned.
    Its Schur complement on the knots is the Hessian of the reduced energy `J*(e)`, so
    this is the derivative optimistix's `ImplicitAdjoint` gives on the knots' BFGS
    solve, without differentiating the fit's implicit derivative once more.
    """
    return inner


@_implicit_knots.defjvp
def _implicit_knots_jvp(pieces, primals, tangents):
    inner, x, times, keys, v0, v1, mask = primals
    _, _, dtimes, dkeys, dv0, dv1, _ = tangents
    dtype = x.dtype
    nodes = unflip(_node_rotations(keys, inner))  # as the fit through them takes them
    count = nodes.shape[0]
    is_key = (np.arange(count) % pieces) == 0
    pinned = jnp.concatenate([mask, jnp.broadcast_to(is_key[:, None], (count, 3))], axis=1)
    free = (~pinned).astype(dtype)

    h = jnp.diff(_knot_times(times, pieces))
    dh = jnp.diff(_knot_times(dtimes, pieces))
    turns = jnp.zeros((count - 1, 6), dtype)
    a = jnp.concatenate([x[:-1], x[1:, :6], turns, h[:, None]], axis=1)
    hess = jax.vmap(jax.hessian(_segment_energy_at))(a, nodes[:-1], nodes[1:])  # (S, A, A)

    # the pinned unknowns' tangents: the clamped ends' `x`, the keys' turns
    def fixed(k, w0, w1):
        return _fixed_unknowns(k, mask, w0, w1)

    dfixed = jax.jvp(fixed, (keys, v0, v1), (dkeys, dv0, dv1))[1]
    dturn = 2.0 * _mul(_conj(keys), dkeys)[:, 1:]  # `dk = k (0, de / 2)`
    de = jnp.zeros((count, 3), dtype).at[::pieces].set(dturn)
    du_in = jnp.where(pinned, jnp.concatenate([dfixed, de], axis=1), 0.0)

    parts = [du_in[:-1, :BLOCK], du_in[1:, :6], du_in[:-1, BLOCK:], du_in[1:, BLOCK:]]
    da = jnp.concatenate([*parts, dh[:, None]], axis=1)
    dga = jnp.einsum("sij,sj->si", hess, da)
    dg = jnp.zeros((count, NODE), dtype).at[:-1].add(dga[:, _LEFT])
    dg = dg.at[1:, _AT_RIGHT].add(dga[:, _RIGHT])
    dg = free * dg - du_in

    # the joint Hessian's blocks, the pinned unknowns decoupled with unit curvature
    place = jnp.zeros((A, NODE), dtype).at[_RIGHT, _AT_RIGHT].set(1.0)
    hll = hess[:, _LEFT][:, :, _LEFT]
    hlr = hess[:, _LEFT] @ place  # (S, NODE, NODE)
    hrr = place.T @ hess @ place
    du = -block_thomas(*_pinned_blocks(hll, hlr, hrr, free, pinned), dg)

    # the knots' turns `eps`, as tangents of their rotations: `dn = n (0, eps / 2)`
    eps = du[:-1, BLOCK:].reshape(inner.shape[0], pieces, 3)[:, 1:]
    half = jnp.concatenate([jnp.zeros(eps.shape[:-1] + (1,), dtype), 0.5 * eps], axis=-1)
    return inner, _mul(inner, half)


def fit_in_pieces(times, keys, masks, v0, v1, solver, max_steps, pieces: int):
    """The fit of checked, unflipped inputs with `pieces` pieces per key interval; its
    result reported, never raised (the knots' solve's where it failed, else the
    fit's). `masks`: the pinned unknowns (`_minimal._end_mask`) of the fit through the
    keys and of the one through keys and knots. `stats["num_knot_steps"]`: the knots'
    BFGS steps, `stats["knots_solved"]` whether that solve converged."""
    n = keys.shape[0]
    plain = _solved(times, keys, masks[0], v0, v1, solver, max_steps)
    t_all = _knot_times(times, pieces)
    inner = t_all[:-1].reshape(n - 1, pieces)[:, 1:]
    bases = jax.lax.stop_gradient(plain(inner))  # (n-1, m-1, 4)
    mask = masks[1]

    # The knots' unknowns scaled to their pieces' lengths `h`: the Hessian of `J*` in
    # one knot's `e` is ~25 / h^3 (measured: its diagonal times `h^3` was 18-32 on walks
    # at 90 and 150 degrees), so `e = h^1.5 y / 5` makes it ~ the identity, BFGS's
    # first guess (its condition number at the optimum 4.3 and 139 against 42 and 2300
    # in `e`; BFGS took 12 and 102 steps against 118 and 513).
    h = jax.lax.stop_gradient(jnp.diff(times) / pieces)
    scale = (h**1.5 / 5.0)[:, None, None]

    def curve_at(y, args):
        times, keys, v0, v1, bases = args
        knots = _knots(keys, bases, scale * y)
        return _solved(_knot_times(times, pieces), knots, mask, v0, v1, solver, max_steps)

    def objective(y, args):
        return _segment_energy(curve_at(y, args), QUAD_ORDER)

    # Solved on values only; derivatives come from `_implicit_knots` (the implicit
    # function theorem in keys' and knots' unknowns together). optimistix's
    # `ImplicitAdjoint` on this solve, the first design, gave the same derivatives (to
    # 1e-14) but differentiated the fit's own implicit derivative once more: a
    # `jax.grad` through the fit of 2 keys in 2 pieces compiled in 146 s against 61 s
    # (the value alone 26-28 s; `lineax.GMRES` for its solve, matrix-free, 260 s).
    args = jax.lax.stop_gradient((times, keys, v0, v1, bases))
    y0 = jnp.zeros(bases.shape[:-1] + (3,), keys.dtype)
    knot_solver = _knot_solver(keys.dtype)
    sol = optx.minimise(objective, knot_solver, y0, args, max_steps=KNOT_STEPS, throw=False)
    inner = _mul(bases, _exp_pure(0.5 * scale * jax.lax.stop_gradient(sol.value)))
    at, k, w0, w1 = jax.lax.stop_gradient((t_all, keys, v0, v1))
    solved, x = _solution(at, _node_rotations(k, inner), mask, w0, w1, solver, max_steps)
    # that solve's curve again, from its unknowns, now carrying the derivatives through
    # the knots (`_implicit_knots`) and through the fit (`_implicit`)
    inner = _implicit_knots(pieces, inner, jax.lax.stop_gradient(x), times, keys, v0, v1, mask)
    problem = _problem_of(t_all, _node_rotations(keys, inner), mask, v0, v1)
    curve = _curve_of(problem, x, solved.result, solved.stats)[0]
    failed = sol.result != optx.RESULTS.successful
    result = optx.RESULTS.where(failed, sol.result, curve.result)
    stats = dict(curve.stats, num_knot_steps=sol.stats["num_steps"], knots_solved=~failed)
    return eqx.tree_at(lambda c: (c.result, c.stats), curve, (result, stats))
