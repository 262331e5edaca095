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
per segment cannot follow it (the plain fit stops far above the optimum there). In
`m` pieces each chart covers `1/m` of the turn.

Derivatives with respect to the keys, times and end velocities: `optimistix`'s
implicit adjoint on the optimality of `e` (`grad_e J* = 0`), which differentiates
the fit's implicit derivative once more, so a gradient through a fit in pieces
compiles much more slowly than one through the plain fit.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array

from .._algebra import _mul
from .._expmap import _exp_pure
from ._minimal import QUAD_ORDER, _segment_energy, _solved


def _knot_times(times: Array, pieces: int) -> Array:
    """Every key's and knot's time `(m (n-1) + 1,)`: each interval cut evenly in `m`."""
    frac = jnp.arange(pieces, dtype=times.dtype) / pieces
    inner = times[:-1, None] + frac[None, :] * jnp.diff(times)[:, None]
    return jnp.concatenate([inner.reshape(-1), times[-1:]])


def _knots(keys: Array, bases: Array, e: Array) -> Array:
    """The keys with the knots `b_ij Exp(e_ij)` between them, `(m (n-1) + 1, 4)`;
    `bases`, `e`: `(n-1, m-1, 4)` and `(n-1, m-1, 3)`."""
    inner = _mul(bases, _exp_pure(0.5 * e))
    rows = jnp.concatenate([keys[:-1, None], inner], axis=1).reshape(-1, 4)
    return jnp.concatenate([rows, keys[-1:]])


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

    args = (times, keys, v0, v1, bases)
    y0 = jnp.zeros(bases.shape[:-1] + (3,), keys.dtype)
    knot_solver = _knot_solver(keys.dtype)
    sol = optx.minimise(objective, knot_solver, y0, args, max_steps=KNOT_STEPS, throw=False)
    curve = curve_at(sol.value, args)
    failed = sol.result != optx.RESULTS.successful
    result = optx.RESULTS.where(failed, sol.result, curve.result)
    stats = dict(curve.stats, num_knot_steps=sol.stats["num_steps"], knots_solved=~failed)
    return eqx.tree_at(lambda c: (c.result, c.stats), curve, (result, stats))
