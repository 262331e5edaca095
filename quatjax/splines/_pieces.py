"""The minimal-acceleration fit with each key interval cut into pieces at free knots.

`fit_minimal_acceleration(..., pieces=m)`: each interval `[t_i, t_i+1]` is cut at
`m - 1` evenly spaced inner knots whose rotations are unknowns too, and the fit is the
curve of least `J` through the keys *and* the knots, over both:

    min over x, e of J(x; keys, k(e)),    k_ij = b_ij Exp(e_ij),

`x` the fit's unknowns at every key and knot (`_minimal`: body rates, accelerations and
bubbles), `b_ij` the one-chart fit's rotations at the knots' times and `e` the knots'
turns (rotation vectors). At the minimum the gradient of `J` in a knot's turn is zero,
so the curve has no kink in its Euler-Lagrange constant `omega'' + omega x omega'`
there (a knot carries no constraint) and is C2 there, as at a key: the fit of the keys
with `m` charts per key interval instead of one.

Why: on a long key interval beside short ones, where the curve arrives and leaves
fast, the least-`J` curve may spin on, once around S^3, rather than stop and turn back
(`docs/fitting.md`): on segment `i` it then passes near the antipode of the chart's
centre, where `Exp` folds the sphere `|r| = 2 pi` onto one point, and one polynomial
per segment does not follow it (the plain fit stops 30-93% above the optimum there). In
`m` pieces each chart covers `1/m` of the turn.

The solve: damped Newton (`BlockNewton`) on `x` and `e` together. Each segment's energy
depends on its two nodes' unknowns alone, so the joint Hessian is block tridiagonal in
the nodes (blocks of `NODE = 18`), assembled from each segment's Hessian in its `A = 28`
inputs (in closed form: `_segment_derivatives`), and each step is one block Thomas
solve: O(n) time and memory. It starts from the fit through the keys and knots at the
one-chart fit's rotations there (`e = 0`). Measured against the first design, BFGS
(`optimistix.BFGS`) on the reduced energy `J*(e) = min_x J` with its gradient from the
fit's implicit derivative (variable projection, Golub & Pereyra 1973), with 4 pieces:
2-3 Newton steps where one chart is accurate and 13-15 where the optimum spins around,
against 11-100 BFGS steps (6 keys: 10-38 ms against 36-340 ms), `J` equal to 1e-14; BFGS
also kept a dense inverse Hessian of the knots' `3 (m-1)(n-1)` turns (~650 MB at 1000
keys).

Derivatives with respect to the keys, times and end velocities: the implicit function
theorem in the keys' and knots' unknowns together (`_implicit_knots`), with the same
joint Hessian.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from .._algebra import _conj, _mul
from .._expmap import _exp_pure
from ._banded import block_thomas
from ._classic import _rel_log
from ._minimal import (
    BLOCK,
    QUAD_ORDER,
    _curve_of,
    _fixed_unknowns,
    _one_segment,
    _pinned_blocks,
    _Problem,
    _segment_gradient,
    _segment_hessian,
    _solve_members,
    _solved,
    _turned,
    _unknown_scale,
    _warm_start,
)
from ._newton import BlockNewton


def _knot_times(times: Array, pieces: int) -> Array:
    """Every key's and knot's time `(m (n-1) + 1,)`: each interval cut evenly in `m`."""
    frac = jnp.arange(pieces, dtype=times.dtype) / pieces
    inner = times[:-1, None] + frac[None, :] * jnp.diff(times)[:, None]
    return jnp.concatenate([inner.reshape(-1), times[-1:]])


def _node_rotations(keys: Array, inner: Array) -> Array:
    """Keys and knots in time order, `(m (n-1) + 1, 4)`."""
    rows = jnp.concatenate([keys[:-1, None], inner], axis=1).reshape(-1, 4)
    return jnp.concatenate([rows, keys[-1:]])


# Each node (key or knot) has `NODE` unknowns in the joint problem: the fit's `BLOCK`
# unknowns `x`, then the rotation vector `e` of a turn of its rotation, `n Exp(e)`. A
# segment's energy is a function of `A` inputs: its left node's `x`, its right node's
# `omega` and `alpha`, the two nodes' `e`, and its length `h`.
NODE = BLOCK + 3
A = BLOCK + 6 + 6 + 1
_LEFT = np.r_[0:BLOCK, BLOCK + 6 : BLOCK + 9]  # the left node's, in its order
_RIGHT = np.r_[BLOCK : BLOCK + 6, BLOCK + 9 : BLOCK + 12]  # the right node's
_AT_RIGHT = np.r_[0:6, BLOCK:NODE]  # where those go in the right node's unknowns


def _step_between(turns: Array, left: Array, right: Array) -> Array:
    """`delta = 2 Log(l* r)` `(3,)` between the nodes `left`, `right` turned by `turns =
    (e_left, e_right)` `(6,)`, `l = left Exp(e_left)`, `r = right Exp(e_right)`.

    The quaternions as they are, not the shorter step: smooth in the turns, so that a
    piece's step may grow past 180 degrees along a solve (the curve is then built on the
    same nodes, not unflipped).
    """
    turned = _mul(left, _exp_pure(0.5 * turns[:3])), _mul(right, _exp_pure(0.5 * turns[3:]))
    return 2.0 * _rel_log(*turned)


def _segment_inputs_at(u: Array, h: Array) -> Array:
    """The segments' inputs `(N-1, A)` from the nodes' joint unknowns `u` `(N, NODE)` (or
    their tangents) and the pieces' lengths `h` `(N-1,)`: the left node's `x`, the right
    node's `omega` and `alpha`, the two turns, `h`."""
    return jnp.concatenate(
        [u[:-1, :BLOCK], u[1:, :6], u[:-1, BLOCK:], u[1:, BLOCK:], h[:, None]], axis=1
    )


def _segment_energy_at(a: Array, left: Array, right: Array) -> Array:
    """One segment's `E = |res|^2 / 2` at its inputs `a` `(A,)`, its nodes' rotations
    `left`, `right` turned (`_step_between`): the definition that `_segment_derivatives`
    differentiates in closed form (and the tests by automatic differentiation)."""
    delta = _step_between(a[BLOCK + 6 : BLOCK + 12], left, right)
    z = jnp.concatenate([a[: BLOCK + 6], delta, a[-1:]])
    return 0.5 * jnp.sum(_one_segment(z) ** 2)


def _segment_derivatives(u: Array, nodes: Array, h: Array):
    """Each segment's `E = |res|^2 / 2` `(N-1,)`, its gradient `(N-1, A)` and Hessian
    `(N-1, A, A)` in its inputs, at the nodes' joint unknowns `u` `(N, NODE)`, in closed
    form but for the turns' own small chain (below). The entries in `h` alone (its
    gradient and `d2E / dh2`) are zero: the joint problem has no `h` among its unknowns,
    and its implicit derivative reads only the Hessian's columns in `h`.

    By the chain rule through the step `delta(e_left, e_right)` between the turned
    nodes (`_step_between`, `D = d delta / d e` and its second derivatives by
    automatic differentiation of that quaternion function of 6 inputs): the gradient
    and Hessian in the fit's unknowns (`_segment_gradient`, `_segment_hessian`), their
    mixed derivatives `E_u theta` with `theta = (delta, h)` and `dE / d delta` with its
    derivatives `E_delta theta` (`_input_tangent`, `_step_gradient`, along theta's 4
    directions); then `H_ee = D^T E_dd D + sum_k (dE / d delta_k) d2 delta_k / d e2`,
    `H_ue = E_ud D`. Measured against `jax.hessian` of `_segment_energy_at` in all `A`
    inputs (the first version; the same blocks to rounding, 2e-15): ~0.6-0.8 ms per
    segment there.
    """
    a = _segment_inputs_at(u, h)
    turns = a[:, BLOCK + 6 : BLOCK + 12]  # (S, 6)
    left, right = nodes[:-1], nodes[1:]
    delta = jax.vmap(_step_between)(turns, left, right)
    dstep = jax.vmap(jax.jacfwd(_step_between))(turns, left, right)  # (S, 3, 6)
    d2step = jax.vmap(jax.hessian(_step_between))(turns, left, right)  # (S, 3, 6, 6)
    z = jnp.concatenate([a[:, : BLOCK + 6], delta, a[:, -1:]], axis=1)  # as `_segment_energy_at`
    res, g_u = _segment_gradient(z)
    count = h.shape[0]
    # the closed forms along theta's 4 directions; what does not depend on the
    # direction (the Hessian, `dE / d delta`) unbatched
    dirs = jnp.broadcast_to(jnp.eye(4, dtype=z.dtype), (count, 4, 4))
    hessian = functools.partial(_segment_hessian, z, QUAD_ORDER, steps=True)
    h_uu, h_ut, g_d, h_dt = jax.vmap(hessian, in_axes=2, out_axes=(None, 2, None, 2))(dirs)
    g_e = jnp.einsum("sk,ski->si", g_d, dstep)
    grad = jnp.concatenate([g_u, g_e, jnp.zeros_like(h[:, None])], axis=1)
    h_ue = h_ut[:, :, :3] @ dstep  # (S, SEGMENT, 6)
    h_ee = jnp.swapaxes(dstep, 1, 2) @ h_dt[:, :, :3] @ dstep
    h_ee = h_ee + jnp.einsum("sk,skij->sij", g_d, d2step)
    h_eh = jnp.einsum("ski,sk->si", dstep, h_dt[:, :, 3])
    top = jnp.concatenate([h_uu, h_ue, h_ut[:, :, 3:]], axis=2)
    mid = jnp.concatenate([jnp.swapaxes(h_ue, 1, 2), h_ee, h_eh[:, :, None]], axis=2)
    zero = jnp.zeros((count, 1, 1), z.dtype)
    last = jnp.concatenate([h_ut[:, None, :, 3], h_eh[:, None], zero], axis=2)
    hess = jnp.concatenate([top, mid, last], axis=1)
    return 0.5 * jnp.sum(res * res, axis=1), grad, hess


def _node_sums(per_segment: Array, count: int) -> Array:
    """Per-segment vectors in their inputs `(N-1, A)` summed per node `(N, NODE)`."""
    out = jnp.zeros((count, NODE), per_segment.dtype).at[:-1].add(per_segment[:, _LEFT])
    return out.at[1:, _AT_RIGHT].add(per_segment[:, _RIGHT])


def _node_blocks(hess: Array, weight: Array, pinned: Array):
    """Per-segment Hessians `(N-1, A, A)` as the joint block-tridiagonal `(diag, lower,
    upper)` `(N, NODE, NODE)`: `W H W`, `W = diag(weight)` (zero at the `pinned`
    unknowns, which are decoupled with unit curvature: `_pinned_blocks`)."""
    place = jnp.zeros((A, NODE), hess.dtype).at[_RIGHT, _AT_RIGHT].set(1.0)
    hll = hess[:, _LEFT][:, :, _LEFT]
    hlr = hess[:, _LEFT] @ place
    hrr = place.T @ hess @ place
    return _pinned_blocks(hll, hlr, hrr, weight, pinned)


def _pinned_turns(mask: Array, pieces: int) -> Array:
    """`(N, NODE)` the joint problem's pinned unknowns: the fit's (`mask`, the clamped
    ends and the last node's bubbles) and the keys' turns."""
    is_key = (np.arange(mask.shape[0]) % pieces) == 0
    return jnp.concatenate([mask, jnp.broadcast_to(is_key[:, None], (mask.shape[0], 3))], 1)


class _Joint(eqx.Module):
    """The joint problem in the solver's units `y = u / scale` (`u` the nodes' `x` and
    `e`), with `T^3 J / 2` (`T` the mean piece) as objective, as the fit's own."""

    nodes: Float[Array, "N 4"]  # the keys and the knots' start rotations (`e = 0`)
    h: Float[Array, " N-1"]  # the pieces' lengths
    pinned: Bool[Array, "N 18"]  # `_pinned_turns`
    fixed: Float[Array, "N 18"]  # the pinned unknowns' values
    scale: Float[Array, "N 18"]  # `_joint_scale`

    def unknowns(self, y: Array) -> Array:
        return jnp.where(self.pinned, self.fixed, y * self.scale)


def _joint_scale(t_all: Array) -> Array:
    """`(N, NODE)` units of the joint unknowns: the fit's (`_unknown_scale`), and for a
    knot's turn `(h / T)^1.5 / sqrt(12.5)`, `h` its pieces' length and `T` the mean.

    The Hessian of `J` in one knot's turn is ~`25 / h^3` (measured: the reduced
    energy's diagonal times `h^3` was 18-32 on walks at 90 and 150 degrees), so in the
    objective `T^3 J / 2` this unit makes its diagonal ~1, as the fit's units do the
    others' (`BlockNewton`'s damping is `lambda I`). (As the unit of BFGS's unknowns,
    `h^1.5 / 5`, it had cut BFGS's steps from 513 to 102 on the long-interval walk.)
    """
    h = jnp.diff(t_all)
    rel = jnp.concatenate([h, h[-1:]]) / jnp.mean(h)
    turn = jnp.broadcast_to((rel**1.5 / float(np.sqrt(12.5)))[:, None], (h.shape[0] + 1, 3))
    return jnp.concatenate([_unknown_scale(t_all), turn], axis=1)


def _joint_energy(y: Array, joint: _Joint):
    """`BlockNewton`'s objective `T^3 J / 2` with its gradient and block Hessian in `y`
    (`T^3` times the segments' `E = J_s / 2`, as `_Problem.scaled_objective`)."""
    weight = jnp.mean(joint.h) ** 3
    value, grad, hess = _segment_derivatives(joint.unknowns(y), joint.nodes, joint.h)
    free = joint.scale * (~joint.pinned).astype(y.dtype)
    g = weight * free * _node_sums(grad, y.shape[0])
    return weight * jnp.sum(value), (g, _node_blocks(weight * hess, free, joint.pinned))


def _joint_solver(dtype) -> BlockNewton:
    """`BlockNewton` on the joint problem, every step on its exact Hessian. At 1e-8
    (float64; 1e-4 float32), as the fit's default solver: `J` converges quadratically."""
    tol = 1e-8 if dtype == jnp.float64 else 1e-4
    return BlockNewton(rtol=tol, atol=tol)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _implicit_knots(pieces, inner, x, times, keys, v0, v1, mask):
    """The identity on the knots `inner` `(n-1, m-1, 4)` of the fit in pieces, carrying
    their derivative w.r.t. `times`, `keys` (unit, unflipped) and the end velocities.

    At the optimum in the keys' and knots' unknowns `x` (the fit's, `(N, BLOCK)` for
    `N = m (n-1) + 1` nodes) and the knots' rotations, the gradient of `J` in both is
    zero; so `d(x, e) = -H^-1 (dg/dtheta) dtheta`, `H` the joint Hessian of `J` in
    `(x, e)` (`_node_blocks` of the segments' `hess`, `_segment_derivatives` at `x` and
    the knots as they are) with the keys' `e` and the fit's pinned `x` pinned: the
    one the solve steps on. Its Schur complement on the knots is the Hessian of the
    reduced energy `J*(e) = min_x J`, so this is the derivative optimistix's
    `ImplicitAdjoint` gave on the first design's BFGS solve of `J*` (to 1e-14), without
    differentiating the fit's implicit derivative once more (a `jax.grad` through a fit
    of 2 keys in 2 pieces compiled in 61 s against 146 s there; `lineax.GMRES` for its
    solve, matrix-free, 260 s).

    The segments' Hessians are computed here, in the rule, which a program without
    derivatives never traces. (As an input computed by the caller they were dead code
    there, dropped by XLA but traced and lowered: the eager program of 6 keys in 4
    pieces lowered in 11.0-14.4 s of process time against 7.4-8.5 s now.)
    """
    return inner


@_implicit_knots.defjvp
def _implicit_knots_jvp(pieces, primals, tangents):
    inner, x, times, keys, v0, v1, mask = primals
    _, _, dtimes, dkeys, dv0, dv1, _ = tangents
    dtype = x.dtype
    count = x.shape[0]
    pinned = _pinned_turns(mask, pieces)
    free = (~pinned).astype(dtype)
    # the segments' Hessians at the joint solution (its nodes: the turns there are zero),
    # on stopped values, as the solve's
    u = jnp.concatenate([x, jnp.zeros((count, 3), dtype)], axis=1)
    nodes, h = _node_rotations(keys, inner), jnp.diff(_knot_times(times, pieces))
    hess = _segment_derivatives(*jax.lax.stop_gradient((u, nodes, h)))[2]

    dh = jnp.diff(_knot_times(dtimes, pieces))

    # the pinned unknowns' tangents: the clamped ends' `x`, the keys' turns
    def fixed(k, w0, w1):
        return _fixed_unknowns(k, mask, w0, w1)

    dfixed = jax.jvp(fixed, (keys, v0, v1), (dkeys, dv0, dv1))[1]
    dturn = 2.0 * _mul(_conj(keys), dkeys)[:, 1:]  # `dk = k (0, de / 2)`
    de = jnp.zeros((count, 3), dtype).at[::pieces].set(dturn)
    du_in = jnp.where(pinned, jnp.concatenate([dfixed, de], axis=1), 0.0)

    da = _segment_inputs_at(du_in, dh)
    dg = free * _node_sums(jnp.einsum("sij,sj->si", hess, da), count) - du_in
    du = -block_thomas(*_node_blocks(hess, free, pinned), dg)

    # the knots' turns `eps`, as tangents of their rotations: `dn = n (0, eps / 2)`
    eps = du[:-1, BLOCK:].reshape(inner.shape[0], pieces, 3)[:, 1:]
    half = jnp.concatenate([jnp.zeros(eps.shape[:-1] + (1,), dtype), 0.5 * eps], axis=-1)
    return inner, _mul(inner, half)


def fit_in_pieces(times, keys, masks, v0, v1, turns, solver, max_steps, pieces: int):
    """The fit of checked, unflipped inputs with `pieces` pieces per key interval; its
    result reported, never raised. `turns`: the one-chart fit's (`_minimal._turned`),
    which the start follows. `masks`: the pinned unknowns (`_minimal._end_mask`)
    of the fit through the keys and of the one through keys and knots. `solver` solves
    the two fits the joint solve starts from; `max_steps` limits each solve. `stats`:
    the joint solve's, with `num_start_steps`, the steps of the fit through keys and
    knots it starts from."""
    n = keys.shape[0]
    t_all = _knot_times(times, pieces)
    mask = masks[1]

    # On stopped values (the fit's derivative not traced: a gradient's program would
    # compile it); derivatives come from `_implicit_knots` and the fit's `_implicit`.
    # The nodes are the one-chart fit's rotations at the knots' times, as that curve
    # runs (not unflipped: where it turns past 180 degrees within a piece, the start
    # keeps its path).
    # `keys` with the signs of the turned path (`_turned`: odd turns end on `-q_i+1`),
    # as the one-chart fit's knots follow it
    keys = _turned(keys, jax.lax.stop_gradient(turns))[0]
    t, at, k, w0, w1, k_i = jax.lax.stop_gradient((times, t_all, keys, v0, v1, turns))
    plain = _solved(t, k, masks[0], w0, w1, k_i, solver, max_steps)
    nodes = _node_rotations(k, plain(at[:-1].reshape(n - 1, pieces)[:, 1:]))
    start = _Problem(at, nodes, mask, _fixed_unknowns(nodes, mask, w0, w1))
    x0 = start.effective(_warm_start(start))
    x0, _, start_stats = _solve_members(start, x0, solver, max_steps)

    zeros = jnp.zeros((nodes.shape[0], 3), x0.dtype)
    fixed = jnp.concatenate([start.fixed, zeros], axis=1)
    joint = _Joint(nodes, jnp.diff(at), _pinned_turns(mask, pieces), fixed, _joint_scale(at))
    y0 = jnp.concatenate([x0, zeros], axis=1) / joint.scale
    solver = _joint_solver(x0.dtype)
    sol = optx.minimise(
        _joint_energy, solver, y0, joint, has_aux=True, max_steps=max_steps, throw=False
    )
    u = joint.unknowns(sol.value)
    knots = _mul(nodes, _exp_pure(0.5 * u[:, BLOCK:]))
    x = u[:, :BLOCK]

    # the curve of the joint solution, carrying the derivatives through the knots
    # (`_implicit_knots`) and through the fit (`_implicit`)
    inner = knots[:-1].reshape(n - 1, pieces, 4)[:, 1:]
    inner = _implicit_knots(pieces, inner, x, times, keys, v0, v1, mask)
    nodes = _node_rotations(keys, inner)
    problem = _Problem(t_all, nodes, mask, _fixed_unknowns(nodes, mask, v0, v1))
    stats = dict(sol.stats, num_start_steps=start_stats["num_steps"])
    return _curve_of(problem, x, sol.result, stats)
