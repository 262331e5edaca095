"""Minimal-acceleration interpolation of orientations (Barr et al. 1992; Ramamoorthi & Barr 1997).

The curve through keys `q_i` at times `t_i` minimising

    J = integral |omega'(t)|^2 dt,     q' = 1/2 q (0, omega)  (body angular velocity)

(Barr, Currin, Gabriel & Hughes 1992: their S^3 "tangential acceleration" energy
is J/4). The optimum is a Riemannian cubic of the bi-invariant metric:
`omega''' = -omega x omega''` on each segment, with `q`, `omega`, `omega'`
continuous at the keys (C2), `omega' = 0` at free ("natural") ends.

Representation (ours, in the spirit of Ramamoorthi & Barr's "simple cubic basis
functions and unconstrained minimisation"): on segment `i`, in the chart at the
middle of its key step `delta_i = Log(q_i^-1 q_i+1)`,

    q(t) = m_i Exp(r(u)),   m_i = q_i Exp(delta_i / 2),   u = (t - t_i) / h_i,

with `r` a polynomial in `u` of degree 8 with values in R^3 (rotation vectors):
the quintic Hermite interpolant of `r(0) = -delta_i / 2`, `r(1) = delta_i / 2` and of
first and second derivatives derived from the *key unknowns* `(omega_i, alpha_i)`
(body angular velocity and acceleration at each key), plus three "bubble" terms
`u^3 (1-u)^3 (b0 + b1 P_1(2u - 1) + b2 P_2(2u - 1))` (Legendre `P_k`) that vanish to
second order at both ends. Whatever the unknowns, the curve interpolates every key and is
C2 by construction; the solver only lowers J. The end data use the right Jacobian of
Exp: `omega = J_r(r) r'` and `alpha = J_r(r) r'' + (dJ_r[r'] r')`, inverted exactly, at
both ends.

Why this family: keys about one axis give the scalar cubic spline exactly (degree 3 is
in it); for curved paths the bubbles absorb what the Hermite quintic cannot. Why the
middle: there `|r| <= |delta_i| / 2 < pi / 2`, where `Exp` bends little. Against the
exact optimum (Riemannian cubics solved by multiple shooting,
`tests/test_riemannian_cubic.py`; walks of 6 and 12 keys, 3 seeds each), J's excess
(relative, worst of the 6 walks, natural ends) is

    steps (degrees)               60      90      120     150     165     175
    first chart, two bubbles      1.8e-8  1.8e-7  2.9e-6  4.2e-5  1.9e-4  5.6e-4
    middle chart, two bubbles     2.0e-8  9.1e-8  2.7e-7  9.1e-7  4.4e-6  1.8e-5
    middle chart, three bubbles   4.6e-11 1.3e-9  1.5e-8  1.3e-7  5.0e-7  2.1e-6

(the first chart at each segment's first key, `r(0) = 0`, as first built; with clamped
ends, three bubbles: 2.8e-10, 3.8e-9, 2.7e-8, 1.4e-7, 4.5e-7 and 2.0e-6). On a walk
whose one long interval (1.57 s beside 0.40-0.78 s) the optimum spins around on, three
bubbles give 1.8e-7 at 90 degrees, 3.6e-6 at 120 (two: 1.6e-6 and 1.2e-5) and 2.9e-5 at
135; from 150 degrees, shooting in pieces finds a Riemannian cubic there whose `J` the
fit's exceeds by 30-93%, and which the solver does not reach: the curve turns once around
S^3 there, which one chart does not follow; `pieces=4` (free knots, four charts per
interval: `_pieces`) reaches it, within 1.3e-10 (docs/fitting.md). These are against the
optimum of the shorter way round on every interval, which the fit starts from; `J` is
not convex in the way round, and other windings (`turns`: `_turned`, `_wound_deltas`)
can have far less `J` (at 120 degrees on that walk 0.39x, the long interval turned the
other way round). The middle chart
cost 1.02x the time of a vmapped chunk of 53 fits of 20 keys, 0.98x at 1000 keys and
1.09x at 10^4 keys; the third bubble (blocks of 15 unknowns per key instead of 12, the
bubbles condensed out of each factorisation: `BlockNewton.local`) 1.31x, 1.10x and
1.08x (alternating runs in one process; 1.36-1.62x, 1.17x and 1.20x without the
condensation). In the first chart three and four bubbles had reached only 1.6e-4 and
3.3e-5 at 175 degrees (6 keys).

Energy: the residuals `sqrt(h w_g) alpha(u_g)` at Gauss-Legendre nodes, whose
squares sum to J. Each touches the unknowns of two neighbouring keys only, so the
Hessian of J is block tridiagonal. Solver: `BlockNewton` (an optimistix
minimiser), damped Newton steps on the Hessian (`_segment_hessian`: the
Gauss-Newton part plus the curvature of the acceleration in closed form,
`_node_alpha_hessian`; a solve's first Hessian at 7 nodes, later ones, and any after
a rejected or poorly predicted step, at the energy's 12: `careful=True`), each an O(n)
block Thomas solve,
in a trust region, and chord steps that keep the last Hessian and its factorisation
while the gradient (`_segment_gradient`) contracts fast; started from the C2 curve of
cubic rotation vectors without the curvature term (`_warm_start`, exact for keys about
one axis) and working on
unknowns scaled to the key intervals (`_Problem.scale`). Any optimistix least-squares
solver, minimiser or root finder (or a jaxopt solver) can be passed instead.
Gradients with respect to keys, times and end velocities come from the implicit
function theorem (`_implicit`: the Hessian assembled from per-segment Hessians,
solved by block Thomas), never by unrolling the solver.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import os
import threading
import warnings
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from .._algebra import _mul
from .._base import as_float, check_count
from .._conversions import to_matrix
from .._expmap import _exp_pure
from .._jacobians import (
    INVERSE_BOUND,
    SERIES_BOUND,
    _with_skew,
    coefficient_table,
    coefficients,
    inverse_coefficient,
    inverse_series,
    series_table,
)
from .._rotations import rotate
from ._banded import BlockTridiagonal, block_thomas
from ._classic import _rel_log
from ._compile import (
    _batched_values,
    _compiled_on_its_own,
    _eager_trace,
    compiled,
    compiler_options,
    jit_with_options,
)
from ._curve import (
    AbstractCurve,
    _check_frame,
    _entry,
    check_times_keys,
    each_member,
    gauss_legendre,
    in_member,
    input_checks,
    unflip,
    where_inputs_fail,
)
from ._newton import BlockNewton, _any_member, minimise_members
from ._so3 import body_rates, right_jacobian_solve

N_BUBBLES = 3
DEGREE = 5 + N_BUBBLES  # polynomial degree of r(u)
BUBBLES = 3 * N_BUBBLES  # the bubbles' unknowns per key, local to the segment after it
BLOCK = 6 + BUBBLES  # unknowns per key: omega, alpha, bubbles of the next segment
SEGMENT = BLOCK + 6  # unknowns per segment: its first key's, its last key's omega and alpha
DATA = 6 + N_BUBBLES  # Hermite data per segment (`_hermite_data`)
QUAD_ORDER = 12  # Gauss-Legendre nodes per segment of the energy
HESSIAN_ORDER = 8  # nodes per segment of a `BlockNewton(careful=False)`'s Hessians
# nodes per group of the careful Hessians (`_hessian_rules`): a solve's first Hessian is
# one group, later ones (and any after a failed step) the energy's `QUAD_ORDER` in two.
# The fewest that integrate the flat energy `|r''|^2` (degree `2 DEGREE - 4`) exactly:
# with 6 nodes for degree 8, the fits of 6 and 12 keys at 60 degrees took 12-14 steps
# instead of 5 (the Hessian then misses the last bubble's curvature).
GROUP_ORDER = DEGREE - 1


def _hermite_matrix() -> np.ndarray:
    """Power-basis coefficients `(DEGREE + 1, 6 + N_BUBBLES)` of the segment basis.

    Columns: the quintic Hermite basis for `p0, v0, a0, p1, v1, a1` (values and
    u-derivatives at u = 0 and 1), then the bubbles `u^3 (1-u)^3 P_k(2u - 1)`, `P_k`
    the Legendre polynomials (`1`, `2u - 1`, `(3 (2u - 1)^2 - 1) / 2`).
    """
    cols = []
    # Solve for each quintic Hermite basis function from its end conditions.
    rows = []
    for u in (0.0, 1.0):
        rows.append([u**k for k in range(6)])
        rows.append([k * u ** (k - 1) if k >= 1 else 0.0 for k in range(6)])
        rows.append([k * (k - 1) * u ** (k - 2) if k >= 2 else 0.0 for k in range(6)])
    v = np.linalg.inv(np.asarray(rows))  # columns: p0, v0, a0, p1, v1, a1
    for j in range(6):
        cols.append(np.concatenate([v[:, j], np.zeros(DEGREE - 5)]))
    bubble = np.polynomial.Polynomial([0, 0, 0, 1]) * np.polynomial.Polynomial([1, -1]) ** 3
    for k in range(N_BUBBLES):
        legendre = np.polynomial.Legendre.basis(k).convert(kind=np.polynomial.Polynomial)
        p = bubble * legendre(np.polynomial.Polynomial([-1, 2]))
        c = np.zeros(DEGREE + 1)
        c[: len(p.coef)] = p.coef
        cols.append(c)
    return np.stack(cols, axis=1)


_HERMITE = _hermite_matrix()


def _poly(c: Array, u: Array) -> tuple[Array, Array, Array]:
    """Value and first two u-derivatives of `sum_k c_k u^k`; `c` is `(..., DEGREE + 1, 3)`."""
    deg = c.shape[-2] - 1
    p = c[..., deg, :]
    dp = jnp.zeros_like(p)
    ddp = jnp.zeros_like(p)
    u = u[..., None]
    for k in range(deg - 1, -1, -1):
        ddp = ddp * u + 2.0 * dp
        dp = dp * u + p
        p = p * u + c[..., k, :]
    return p, dp, ddp


def _exp_rv(r: Array) -> Array:
    return _exp_pure(0.5 * r)


def _end_data(rho: Array, w: Array, a: Array) -> tuple[Array, Array]:
    """`dr/dt` and `d2r/dt2` at a segment's end `r = rho` from its key's `omega`, `alpha`.

    `omega = J_r(r) r'` and `alpha = J_r(r) r'' + (dJ_r[r'] r')`, inverted exactly.
    """
    rdot = right_jacobian_solve(rho, w)
    _, curv = body_rates(rho, rdot, jnp.zeros_like(rho))
    return rdot, right_jacobian_solve(rho, a - curv)


# Layout of one segment's inputs `z`: the first key's unknowns, the last key's
# omega and alpha, the relative rotation vector and the interval.
_Z_LEFT = slice(0, BLOCK)
_Z_RIGHT = slice(BLOCK, BLOCK + 6)
_Z_DELTA = slice(BLOCK + 6, BLOCK + 9)
_Z_SIZE = BLOCK + 10


def _ends(z: Array) -> tuple[Array, Array, Array]:
    """`(rho, omega, alpha)`, each `(2, S, 3)`, of the segments' two ends: `rho = -+delta
    / 2` and the left and right keys' unknowns. Both ends as one array, so that each of
    their computations (and its derivatives) is traced once: a jitted gradient of a sample
    and `energy` through the fit of 8 keys compiled in 15.5-16.5 s against 21.1-21.6 s
    with the ends apart (14.3-15.7 s in the chart at each segment's first key, whose left
    end's data are linear; new processes, alternating)."""
    half = 0.5 * z[:, _Z_DELTA]
    rho = jnp.stack([-half, half])
    w = jnp.stack([z[:, 0:3], z[:, BLOCK : BLOCK + 3]])
    return rho, w, jnp.stack([z[:, 3:6], z[:, BLOCK + 3 : SEGMENT]])


def _series_below(bound: float, series, closed, s: Array):
    """`series(s)` while every value of `s` in the call (of every member, under
    `jax.vmap`: `_newton._any_member`) is below `bound`, else `closed(s)`: a `lax.cond`
    whose predicate is one for a vmapped batch, so that it stays a branch (a predicate
    per member would make it a select that runs both). The two compute the same
    functions to rounding, so each member's values are its own whichever the batch
    takes (`_node_table`, `_end_table`)."""
    return jax.lax.cond(_any_member(jnp.any(s >= bound)), closed, series, s)


def _end_table(s: Array) -> tuple[Array, Array, Array, Array]:
    """`(b, a', b', c)` at the values `s = |rho|^2` of a call's segment ends: their
    Taylor series alone (`series_table`, `inverse_series`) while every one is below
    `INVERSE_BOUND`, as in every chart that is not turned (`|rho| = |delta| / 2 <= pi /
    2`), else the two-branch forms (`_series_below`)."""

    def closed(s):
        return (*coefficient_table(s, 4)[1:], inverse_coefficient(s))

    def series(s):
        return (*series_table(s, 4)[1:], inverse_series(s))

    return _series_below(INVERSE_BOUND, series, closed, s)


def _end_rates(z: Array):
    """`(rdot, rddot)` `(2, S, 3)` of `_end_data` at both ends of the segments `z`, and
    `transpose(m_rdot, m_rddot) -> (m_omega, m_alpha)`, the transpose of their derivative
    in the keys' `(omega, alpha)` (`jax.vjp` of `_end_data` in those), for the gradient.

    Per component on the segments as rows (the component axis first), with `D =
    J_r(rho)^-1` (`D v = v + rho x v / 2 + c rho x (rho x v)`, `D^T` with `-1/2`):
    `rdot = D omega`, `rddot = D (alpha - C(rdot))`, `C(v) = 2 p q + b v x x` with
    `x = rho x v`, `p = rho . v`, `q = -a' x + b' rho x x` (`_so3.body_rates` at `r'' =
    0`), so `m_alpha = D^T m_rddot` and `m_omega = D^T (m_rdot - A^T m_alpha)`, with
    `A^T u = 2 (u . q) rho - 2 p a' u x rho + 2 p b' rho x (rho x u) + b x x u + b (u x
    v) x rho` (`A = dC / dv`). Equal to `jax.vjp` of `_end_data` to rounding
    (`tests/test_newton.py`).
    """
    zt = z.T
    half = [0.5 * zt[BLOCK + 6 + k] for k in range(3)]
    r = [jnp.stack([-c, c]) for c in half]  # (2, S) per component
    w = [jnp.stack([zt[k], zt[BLOCK + k]]) for k in range(3)]
    acc = [jnp.stack([zt[3 + k], zt[BLOCK + 3 + k]]) for k in range(3)]
    b, a1, b1, c = _end_table(_dot3(r, r))

    def solve(v, sign):  # D v (sign 1), D^T v (sign -1)
        rv = _cross3(r, v)
        rrv = _cross3(r, rv)
        return [v[k] + sign * 0.5 * rv[k] + c * rrv[k] for k in range(3)]

    rdot = solve(w, 1.0)
    x = _cross3(r, rdot)
    p = _dot3(r, rdot)
    q = [-a1 * x[k] + b1 * rx for k, rx in enumerate(_cross3(r, x))]
    vx = _cross3(rdot, x)
    rddot = solve([acc[k] - 2.0 * p * q[k] - b * vx[k] for k in range(3)], 1.0)

    def transpose(m_rdot: Array, m_rddot: Array) -> tuple[Array, Array]:
        m1 = [m_rdot[..., k] for k in range(3)]
        u = solve([m_rddot[..., k] for k in range(3)], -1.0)  # m_alpha
        uq, uxr, xu = _dot3(u, q), _cross3(u, r), _cross3(x, u)
        rru, uvr = _cross3(r, _cross3(r, u)), _cross3(_cross3(u, rdot), r)
        at = [
            2.0 * uq * r[k] - 2.0 * p * a1 * uxr[k] + 2.0 * p * b1 * rru[k] + b * (xu[k] + uvr[k])
            for k in range(3)
        ]
        m_w = solve([m1[k] - at[k] for k in range(3)], -1.0)
        return jnp.stack(m_w, axis=-1), jnp.stack(u, axis=-1)

    return (jnp.stack(rdot, axis=-1), jnp.stack(rddot, axis=-1)), transpose


def _end(x: Array) -> Array:
    """`(rdot, rddot)` `(6,)` from `(rho, omega, alpha)` `(9,)` (`_end_data`)."""
    return jnp.concatenate(_end_data(x[0:3], x[3:6], x[6:9]))


def _hermite_data(z: Array, rdot: Array, rddot: Array) -> Array:
    """The `DATA` data `(S, DATA, 3)` of each segment's basis (`_hermite_matrix`), u-derivatives,
    from `rdot`, `rddot` `(2, S, 3)` at its two ends (`_end_data` of `_ends`)."""
    hh = z[:, -1:]
    half = 0.5 * z[:, _Z_DELTA]
    ends = [hh * rdot[0], hh * hh * rddot[0], half, hh * rdot[1], hh * hh * rddot[1]]
    bubbles = [z[:, 6 + 3 * k : 9 + 3 * k] for k in range(N_BUBBLES)]
    return jnp.stack([-half, *ends, *bubbles], axis=1)


def _segment_coefficients(z: Array) -> Array:
    """Power-basis coefficients `(S, DEGREE + 1, 3)` of `r(u)` on each segment of the inputs
    `z` `(S, _Z_SIZE)`, in the chart at its midpoint (`r(0) = -delta / 2`, `r(1) = delta /
    2`): the basis `_HERMITE` applied to the segment's `_hermite_data`."""
    data = _hermite_data(z, *_end_data(*_ends(z)))
    return jnp.einsum("kj,sjc->skc", jnp.asarray(_HERMITE, z.dtype), data)


def _segment_alpha(coeffs: Array, h: Array, u: Array) -> Array:
    """Body angular acceleration at local parameters `u` of segments with `coeffs`."""
    r, dr, ddr = _poly(coeffs, u)
    hh = h[..., None]
    return body_rates(r, dr / hh, ddr / (hh * hh))[1]


def _one_segment(z: Array, order: int = QUAD_ORDER) -> Array:
    """Weighted residuals `sqrt(h w_g) alpha(u_g)` `(order * 3,)` of one segment."""
    nodes, weights = gauss_legendre(order, z.dtype)
    h = z[-1]
    c = _segment_coefficients(z[None])[0]
    alpha = _segment_alpha(c, h, nodes)
    return (jnp.sqrt(h * weights)[:, None] * alpha).reshape(-1)


@functools.cache
def _basis_at_nodes(order: int = QUAD_ORDER) -> np.ndarray:
    """The segment basis and its first two u-derivatives at `order` Gauss-Legendre nodes,
    `(3, order, 6 + N_BUBBLES)`, for the chain rule of the derivatives."""
    return _basis_at(0.5 * (np.polynomial.legendre.leggauss(order)[0] + 1.0))


def _basis_at(u: np.ndarray) -> np.ndarray:
    """`_basis_at_nodes` at the nodes `u` `(g,)` of `[0, 1]`."""
    k = np.arange(DEGREE + 1)
    powers = [
        u[:, None] ** k,
        k * u[:, None] ** np.maximum(k - 1, 0),
        k * (k - 1) * u[:, None] ** np.maximum(k - 2, 0),
    ]
    return np.stack(powers) @ _HERMITE


def _node_alpha(y: Array) -> Array:
    """Body angular acceleration from `y = (r, r', r'')` `(..., 9)` (time derivatives)."""
    return body_rates(y[..., 0:3], y[..., 3:6], y[..., 6:9])[1]


def _per_order(h: Array) -> Array:
    """`h^-d` `(S, 3)` for the u-derivatives `d = 0, 1, 2`: time derivatives of a segment."""
    return jnp.stack([jnp.ones_like(h), 1.0 / h, 1.0 / (h * h)], axis=-1)


def _skew(w: Array) -> Array:
    """`[w]x` `(..., 3, 3)`: `[w]x v = w x v`."""
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    zero = jnp.zeros_like(x)
    rows = [[zero, -z, y], [z, zero, -x], [-y, x, zero]]
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def _node_table(s: Array, count: int) -> tuple[Array, ...]:
    """`coefficient_table(s, count)` for the values `s = |r|^2` of a call's nodes: the
    Taylor series alone (`series_table`) while every one (of every member, under
    `jax.vmap`: `_newton._any_member`) is below `SERIES_BOUND`, as in every chart that is
    not turned (`|r| <= |delta| / 2 <= pi / 2` at the keys), else the two-branch table
    (`_series_below`; the series is the closer of the two, `series_table`).

    The table computes its series and its closed forms (a cosine, a sine, a square root
    and divisions per node) and selects; the series alone made the gradient of 1007
    segments 4.98 against 6.37 ms, jitted fits of 1000 and 10^4 keys 0.90x and 0.91x
    the time, and the jitted vmaps of 1000 fits of 20 keys 0.88x and 0.93x (random
    rotations, two runs) and 0.87x (60-degree walks), in the same steps (medians of the
    ratios of 7-9 alternating rounds in one process; docs/performance.md).
    """
    return _series_below(
        SERIES_BOUND,
        functools.partial(series_table, count=count),
        functools.partial(coefficient_table, count=count),
        s,
    )


def _velocity_jacobian(r, v, k, kk, x, p, b, da, db) -> Array:
    """`d alpha / d r'` `(..., 3, 3)`: `2 q r^T + 2 p (-a' K + b' K^2) + b ([r']x K - [x]x)`
    with `K = [r]x`, `kk = K^2`, `x = r x r'`, `p = r . r'`, `q = -a' x + b' r x x`
    (`_node_alpha_jacobian`); `p`, `b`, `da`, `db` shaped `(..., 1, 1)`."""
    q = -da[..., 0] * x + db[..., 0] * jnp.cross(r, x)
    d_v = 2.0 * q[..., :, None] * r[..., None, :] + 2.0 * p * (-da * k + db * kk)
    return d_v + b * (_skew(v) @ k - _skew(x))


def _node_alpha_jacobian(y: Array) -> Array:
    """`d alpha / d (r, r', r'')` `(..., 3, 3, 3)` of `_node_alpha` at `y` `(..., 9)`.

    With `K = [r]x`, `x = r x r'`, `p = r . r'`, `q = -a'(s) x + b'(s) r x x`, the
    acceleration `alpha = J_r(r) r'' + 2 p q + b(s) r' x x` (`_so3.body_rates`) is
    linear in `r''`, `d alpha / d r'' = J_r(r) = I - a K + b K^2`, and
    `d alpha / d r' = 2 q r^T + 2 p (-a' K + b' K^2) + b ([r']x K - [x]x)`;
    `d alpha / d r` (where `a, b, a', b'` vary, so `a''`, `b''` enter) from the
    invariant form of `_node_alpha_hessian`. Forward mode over all 9 inputs: 16.8 ms
    at 999 segments x 12 nodes, with `d alpha / d r` by forward mode (3 tangents)
    7.6 ms; the closed form made whole fits ~0.4 s quicker to compile and 1000-key
    fits 177-181 ms against 204-234 (alternating runs).
    """
    r, v, acc = y[..., 0:3], y[..., 3:6], y[..., 6:9]
    s = jnp.sum(r * r, axis=-1)[..., None]
    table = _node_table(s[..., 0], 6)  # a, b, a', b', a'', b'' (one trace)
    a, b, da, db = (c[..., None, None] for c in table[:4])
    k = _skew(r)
    kk = k @ k
    x = jnp.cross(r, v)
    p = jnp.sum(r * v, axis=-1)[..., None, None]
    eye = jnp.eye(3, dtype=y.dtype)
    d_a = eye - a * k + b * kk
    d_v = _velocity_jacobian(r, v, k, kk, x, p, b, da, db)

    # d alpha / d r from the invariant form of `_node_alpha_hessian` with lam = e_k:
    # row k is 2 F_s r + F_L e_k + F_P r' + F_Q r'' - a (r'' x e_k) - 2 a' p (r' x e_k).
    a2, b2 = (c[..., None] for c in table[4:])
    b0, a1, b1 = b[..., 0], da[..., 0], db[..., 0]
    p1, qq = p[..., 0], jnp.sum(r * acc, axis=-1, keepdims=True)
    vv = jnp.sum(v * v, axis=-1, keepdims=True)
    # the features with lam = e_k, per k: L = r, T_A = r x r'', T_v = x, lam_A = r'', lam_v = r'
    f_s, f_l, f_p = _invariant_slopes(
        s, b0, a1, b1, a2, b2, r, p1, qq, vv, jnp.cross(r, acc), x, acc, v
    )
    d_r = 2.0 * f_s[..., :, None] * r[..., None, :] + f_l[..., None] * eye
    d_r = d_r + f_p[..., :, None] * v[..., None, :] + (b0 * r)[..., :, None] * acc[..., None, :]
    d_r = d_r + a * _skew(acc) + 2.0 * a1[..., None] * p * _skew(v)
    return jnp.stack([d_r, d_v, d_a], axis=-2)


def _invariant_slopes(s, b, a1, b1, a2, b2, ll, pp, qq, vv, ta, tv, la, lv):
    """`(dF/ds, dF/dL, dF/dP)` of the invariant form of `_node_alpha_hessian` from its
    features and coefficients (the other first derivatives are single coefficients)."""
    f_s = -(b1 * s + b) * la - a1 * ta + b1 * ll * qq - 2.0 * a2 * pp * tv
    f_s = f_s + 2.0 * b2 * ll * pp * pp - (2.0 * b2 * s + 3.0 * b1) * pp * lv + b1 * ll * vv
    f_l = b * qq + 2.0 * b1 * pp * pp + b * vv
    f_p = -2.0 * a1 * tv + 4.0 * b1 * ll * pp - (2.0 * b1 * s + b) * lv
    return f_s, f_l, f_p


def _dot3(p: list, q: list) -> Array:
    return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]


def _cross3(p: list, q: list) -> list:
    return [p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0]]


def _alpha_of_parts(r, v, acc, x, rx, rxa, pp, coef) -> list:
    """The body angular acceleration of `_so3.body_rates` per component (lists of 3),
    `alpha = J_r(r) r'' + 2 p (-a' x + b' r x x) + b r' x x`, from `r, r', r''`, the
    parts `x = r x r'`, `r x x`, `r x r''` and `p = r . r'`, and `(a, b, a', b')` at
    `s = r . r`: the node gradient's and `_node_entries`' one formula."""
    a, b, a1, b1 = coef
    vx, rrxa = _cross3(v, x), _cross3(r, rxa)
    return [
        acc[k] - a * rxa[k] + b * rrxa[k] + 2.0 * pp * (b1 * rx[k] - a1 * x[k]) + b * vx[k]
        for k in range(3)
    ]


def _stored(weight: Array):
    """`keep(tree)`: each array of `tree` divided by a one that XLA cannot fold,
    `(1 + w) / (1 + w)` of the node weights `w >= 0` (exactly 1, no derivative), so that
    XLA's CPU fusion stores it rather than copying it into every consumer: it copies a
    cheap producer (products, sums) into each fusion that reads it, but no division.

    Measured on 1007 segments x 7 nodes (one core, alternating runs): the Hessian's node
    curvatures entry by entry (`_node_entries`) without it 24.7k fused instructions
    against 8.4k, compiled in 3.3 against 2.0 s and ran 10.4 against 8.5 ms (with only
    the coefficients and the rows of `A` stored, 2.4 s and 9.0 ms); in the node gradient
    (`_node_alpha_gradient`: the coefficients, `lam` and the slopes), the segments'
    gradient 2.44 against 2.74 ms at 12 nodes. (`jax.lax.optimization_barrier` changed
    nothing, and none was left in the compiled program; a product with the identity as
    the barrier: 5.3 s and 16.8 ms.)
    """
    one = jax.lax.stop_gradient((1.0 + weight) / (1.0 + weight))
    return lambda tree: jax.tree_util.tree_map(lambda x: x / one, tree)


def _node_alpha_gradient(y: Array, weight: Array) -> tuple[Array, Array]:
    """`alpha` `(..., 3)` at `y = (r, r', r'')` `(..., 9)` and `d (w |alpha|^2 / 2) / dy`.

    The gradient is `A^T lam` with `lam = w alpha`, `A` the Jacobian of
    `_node_alpha`: the first derivatives of the invariant form of
    `_node_alpha_hessian`, `sum_i (dF/du_i) du_i/dy`, without forming `A`
    (`_node_alpha_jacobian`). Per component, so that every operation has the
    shape of the nodes (XLA's CPU fusion recomputes a fused producer for each
    component of a `(..., 3)` array its consumers read): at 999 (9999) segments
    the energy's gradient took 2.7 (29) ms against 3.6 (39) with the Jacobian, and
    ~4.1 (54) with this product written on `(..., 3)` arrays (alternating runs).
    """
    keep = _stored(weight)  # the factors shared by the gradient's components
    r = [y[..., k] for k in range(0, 3)]
    v = [y[..., k] for k in range(3, 6)]
    acc = [y[..., k] for k in range(6, 9)]
    s = _dot3(r, r)
    a, b, a1, b1, a2, b2 = keep(_node_table(s, 6))
    x = _cross3(r, v)
    rx = _cross3(r, x)
    pp = _dot3(r, v)
    alpha = _alpha_of_parts(r, v, acc, x, rx, _cross3(r, acc), pp, (a, b, a1, b1))
    lam = keep([weight * c for c in alpha])
    lxr = _cross3(lam, r)
    ll, qq, vv = _dot3(lam, r), _dot3(r, acc), _dot3(v, v)
    ta, tv, lv, la = _dot3(acc, lxr), _dot3(v, lxr), _dot3(lam, v), _dot3(lam, acc)
    c3 = 2.0 * b1 * s + b
    f_s, f_l, f_p = _invariant_slopes(s, b, a1, b1, a2, b2, ll, pp, qq, vv, ta, tv, la, lv)
    f_tv, f_q, f_a = -2.0 * a1 * pp, b * ll, 1.0 - b * s
    f_s, f_l, f_p, f_tv, f_q, f_a, lxr = keep((f_s, f_l, f_p, f_tv, f_q, f_a, lxr))
    axl, vxl = _cross3(acc, lam), _cross3(v, lam)
    grad = [
        2.0 * f_s * r[k] + f_l * lam[k] + f_p * v[k] + f_q * acc[k] - a * axl[k] + f_tv * vxl[k]
        for k in range(3)
    ]
    grad += [f_p * r[k] + f_tv * lxr[k] - c3 * pp * lam[k] + 2.0 * f_q * v[k] for k in range(3)]
    grad += [f_q * r[k] - a * lxr[k] + f_a * lam[k] for k in range(3)]
    return jnp.stack(alpha, axis=-1), jnp.stack(grad, axis=-1)


def _segment_jacobian(z: Array) -> Array:
    """`jax.jacfwd(_one_segment)` over `(n-1, _Z_SIZE)` inputs, by the chain rule:
    `(n-1, 3 QUAD_ORDER, _Z_SIZE)`.

    The residuals depend on `z` through the `DATA` Hermite data of the segment
    (`_segment_coefficients`), linear in the bubbles, and through `h`. So the
    nonlinear part is differentiated per node in the 9 inputs `(r, r', r'')` of
    `body_rates` (`_node_alpha_jacobian`) and per segment in the 9 inputs
    `(rho, omega, alpha)` of each end's data (`_end_data`, `rho = -+delta / 2`);
    the rest is the basis at the nodes (constants) and small products. Forward
    mode over all 22 inputs at every node cost 66 ms for 999 segments, this 24 ms
    with a forward-mode node Jacobian and ~19 ms with `_node_alpha_jacobian`
    (float64, 2-core CPU, two bubbles; equal to 1e-13).
    """
    _, weights = gauss_legendre(QUAD_ORDER, z.dtype)
    phi = jnp.asarray(_basis_at_nodes(), z.dtype)  # (order d, node g, basis m)
    h = z[:, -1]
    hh = h[:, None]
    rho, w, a = _ends(z)
    rdot, rddot = _end_data(rho, w, a)
    # d (rdot, rddot) / d (rho, omega, alpha) at each end: (S, 6, 9)
    dend = jax.vmap(jax.jacfwd(_end))(jnp.concatenate([rho, w, a], axis=-1).reshape(-1, 9))
    dleft, dright = dend.reshape(2, -1, 6, 9)
    # (r, r', r'') in time at every node: basis values, then 1/h per u-derivative
    scale, y = _node_values(z, _basis_at_nodes(), _hermite_data(z, rdot, rddot))
    ys = y.reshape(*y.shape[:2], 9)
    alpha = _node_alpha(ys)  # (S, g, 3)
    jac_y = _node_alpha_jacobian(ys)  # (S, g, k, d, l): d alpha_k / d (r, r', r'')_d,l
    # d alpha / d data_m (3 x 3 per node and basis function m)
    g = jnp.einsum("sgkdl,dgm,sd->msgkl", jac_y, phi, scale)
    h4 = h[:, None, None, None]

    def mat(a, b):  # (S, g, 3, 3) @ (S, 3, q)
        return jnp.einsum("sgkl,slq->sgkq", a, b)

    def vec(a, b):  # (S, g, 3, 3) @ (S, 3)
        return jnp.einsum("sgkl,sl->sgk", a, b)

    def end(d, v, acc, cols):  # the residuals along one end's (rho, omega, alpha) columns
        return h4 * mat(g[v], d[:, 0:3, cols]) + h4 * h4 * mat(g[acc], d[:, 3:6, cols])

    # rho = -+delta / 2 (`rdot` does not depend on `alpha`)
    d_delta = 0.5 * (g[3] - g[0] + end(dright, 4, 5, slice(0, 3)) - end(dleft, 1, 2, slice(0, 3)))
    d_w0, d_a0 = end(dleft, 1, 2, slice(3, 6)), end(dleft, 1, 2, slice(6, 9))
    d_w1, d_a1 = end(dright, 4, 5, slice(3, 6)), end(dright, 4, 5, slice(6, 9))
    # h: through the data (h rdot, h^2 rddot at both ends) and the 1/h, 1/h^2 of
    # the time derivatives at fixed data
    at_fixed_data = (
        -(
            jnp.einsum("sgkl,sgl->sgk", jac_y[..., 1, :], y[:, :, 1])
            + 2.0 * jnp.einsum("sgkl,sgl->sgk", jac_y[..., 2, :], y[:, :, 2])
        )
        / hh[..., None]
    )
    d_h = (
        vec(g[1], rdot[0])
        + vec(g[2], 2.0 * hh * rddot[0])
        + vec(g[4], rdot[1])
        + vec(g[5], 2.0 * hh * rddot[1])
        + at_fixed_data
    )
    blocks = [d_w0, d_a0, *g[6:DATA], d_w1, d_a1, d_delta, d_h[..., None]]
    dalpha = jnp.concatenate(blocks, axis=-1)  # (S, g, 3, _Z_SIZE), in the order of z
    sw = jnp.sqrt(hh * weights[None, :])[..., None]  # residual = sqrt(h w_g) alpha
    jac = sw[..., None] * dalpha
    jac = jac.at[..., -1].add(0.5 / hh[..., None] * sw * alpha)
    return jac.reshape(z.shape[0], -1, z.shape[-1])


def _feature_curvature(coef: tuple, features: tuple, zero) -> tuple[Any, Any, list]:
    """`(dF/ds, dF/dP, d2F/du2)` of the invariant form `F = lam . alpha` of
    `_node_alpha_hessian`, from the coefficients `(a, b, a', b', a'', b'', a''', b''')`
    at `s` and the features `(s, L, P, Q, V, T_A, T_v, lam_A, lam_v)`; `d2F/du2` as
    rows of 9 (the features in `_node_alpha_hessian`'s order), `zero` at its
    structural zeros (an array, or `None` for `_node_entries`' sums)."""
    a, b, a1, b1, a2, b2, a3, b3 = coef
    s, ll, pp, qq, vv, ta, tv, la, lv = features
    c1s, c1ss = -(b1 * s + b), -(b2 * s + 2.0 * b1)  # c1 = 1 - b s
    c3, c3s, c3ss = 2.0 * b1 * s + b, 2.0 * b2 * s + 3.0 * b1, 2.0 * b3 * s + 5.0 * b2
    f_s, _, f_p = _invariant_slopes(s, b, a1, b1, a2, b2, ll, pp, qq, vv, ta, tv, la, lv)
    f_ss = c1ss * la - a2 * ta + b2 * ll * qq - 2.0 * a3 * pp * tv + 2.0 * b3 * ll * pp * pp
    f_ss = f_ss - c3ss * pp * lv + b2 * ll * vv
    f_sl = b1 * qq + 2.0 * b2 * pp * pp + b1 * vv
    f_sp = -2.0 * a2 * tv + 4.0 * b2 * ll * pp - c3s * lv
    z = zero
    rows = [
        [f_ss, f_sl, f_sp, b1 * ll, -a1, -2.0 * a2 * pp, c1s, -c3s * pp, b1 * ll],
        [f_sl, z, 4.0 * b1 * pp, b, z, z, z, z, b],
        [f_sp, 4.0 * b1 * pp, 4.0 * b1 * ll, z, z, -2.0 * a1, z, -c3, z],
        [b1 * ll, b, z, z, z, z, z, z, z],
        [-a1, z, z, z, z, z, z, z, z],
        [-2.0 * a2 * pp, z, -2.0 * a1, z, z, z, z, z, z],
        [c1s, z, z, z, z, z, z, z, z],
        [-c3s * pp, z, -c3, z, z, z, z, z, z],
        [b1 * ll, b, z, z, z, z, z, z, z],
    ]
    return f_s, f_p, rows


def _node_alpha_hessian(y: Array, lam: Array) -> Array:
    """`d2 (lam . alpha) / d (r, r', r'')^2` `(..., 9, 9)` of `_node_alpha` at `y`, closed form.

    With the features `u = (s, L, P, Q, T_A, T_v, lam_A, lam_v, V)`: `s = r.r`,
    `L = lam.r`, `P = r.r'`, `Q = r.r''`, `T_A = lam.(r x r'')`, `T_v = lam.(r x r')`,
    `lam_A = lam.r''`, `lam_v = lam.r'`, `V = r'.r'` (each linear or bilinear in
    `y`), the acceleration of `_so3.body_rates` is

        lam . alpha = (1 - b s) lam_A - a T_A + b L Q - 2 a' P T_v + 2 b' L P^2
                      - (2 b' s + b) P lam_v + b L V,

    a polynomial in `u` whose coefficients `a, b, a', b'` depend on `s` only; so
    the Hessian is `G^T (d2F/du2) G + sum_i (dF/du_i) d2u_i` with `G = du/dy` and
    constant feature Hessians. Equal to `jax.hessian` to 3e-14 (relative); 27 ms
    for 12k nodes against 58 ms, and no autodiff of the series to compile. (Written
    per component, skipping the zeros of `G` and `d2F/du2`, it ran 2.5-2.8x faster
    alone, but fits compiled 1-3 s slower, one fusion of it all, and ran no faster at
    1000 keys: rejected. Written as `sum_i g_i h_i^T` with `h_i = sum_j (d2F/du_i
    du_j) g_j` on `(..., 3)` parts, zeros skipped: 4-6 against 8-12 ms alone at 8192
    nodes, equal to 2e-16, but in `_segment_hessian` 17-23 against 13-17 ms per 1024
    segments, with or without optimization barriers: XLA fused it into the transposing
    copy for the basis product and recomputed the per-node scalars for every entry.
    Rejected too.)
    """
    r, v, acc = y[..., 0:3], y[..., 3:6], y[..., 6:9]
    s = jnp.sum(r * r, axis=-1)
    a, b, a1, b1, a2, b2, a3, b3 = _node_table(s, 8)

    def dot(p, q):
        return jnp.sum(p * q, axis=-1)

    lxr = jnp.cross(lam, r)
    ll, pp, qq, vv = dot(lam, r), dot(r, v), dot(r, acc), dot(v, v)
    ta, tv, la, lv = dot(acc, lxr), dot(v, lxr), dot(lam, acc), dot(lam, v)
    coef = (a, b, a1, b1, a2, b2, a3, b3)
    features = (s, ll, pp, qq, vv, ta, tv, la, lv)
    f_s, f_p, rows = _feature_curvature(coef, features, jnp.zeros_like(s))
    f2 = jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)
    o = jnp.zeros_like(r)
    grads = [  # du / d(r, r', r'')
        (2.0 * r, o, o),
        (lam, o, o),
        (v, r, o),
        (acc, o, r),
        (jnp.cross(acc, lam), o, lxr),
        (jnp.cross(v, lam), lxr, o),
        (o, o, lam),
        (o, lam, o),
        (o, 2.0 * v, o),
    ]
    g = jnp.stack([jnp.concatenate(d, axis=-1) for d in grads], axis=-2)
    w = jnp.einsum("...ip,...iq->...pq", g, jnp.einsum("...ij,...jq->...iq", f2, g))
    eye = jnp.eye(3, dtype=y.dtype)
    kt = jnp.swapaxes(_skew(lam), -1, -2)  # d2 (lam . (r x w)) / dr dw

    def e(c):
        return c[..., None, None] * eye

    rv = e(f_p) + (-2.0 * a1 * pp)[..., None, None] * kt
    ra = e(b * ll) - a[..., None, None] * kt
    w = w.at[..., 0:3, 0:3].add(e(2.0 * f_s)).at[..., 3:6, 3:6].add(e(2.0 * b * ll))
    w = w.at[..., 0:3, 3:6].add(rv).at[..., 3:6, 0:3].add(jnp.swapaxes(rv, -1, -2))
    return w.at[..., 0:3, 6:9].add(ra).at[..., 6:9, 0:3].add(jnp.swapaxes(ra, -1, -2))


def _terms(*terms):
    """The sum of the terms that are not `None` (structural zeros), or `None`."""
    terms = [t for t in terms if t is not None]
    return functools.reduce(lambda p, q: p + q, terms) if terms else None


def _times(c, v):
    """`c v`, `None` (a structural zero) where either is."""
    return None if c is None or v is None else c * v


def _skew_rows(w: list) -> list:
    """`[w]x` as rows of components, `None` on its zero diagonal."""
    return [[None, -w[2], w[1]], [w[2], None, -w[0]], [-w[1], w[0], None]]


def _node_entries(y: Array, weight: Array) -> tuple[list, list]:
    """`dE / dy` and `d2E / dy2` of each node's energy `E = weight |alpha(y)|^2 / 2`,
    `alpha` the body angular acceleration of `_node_alpha` at `y = (r, r', r'')`
    `(..., 9)`, `weight` `(...)` (`s_g^2 = h w_g`), entry by entry: a list of 9 and a
    nested list of 9 x 9 arrays (symmetric: one array at `(p, q)` and `(q, p)`), each
    of the nodes flattened, `(prod(...),)`.

    The Hessian is `weight A^T A + W` with `A = d alpha / dy` (the closed form of
    `_node_alpha_jacobian`) and `W = d2 (lam . alpha) / dy2`, `lam = weight alpha`.
    With `F = lam . alpha` written in its nine features `u` (`_node_alpha_hessian`),
    `W = G^T (d2F/du2) G + sum_i (dF/du_i) d2u_i`, `G = du/dy`: the same terms, here
    summed entry by entry (equal to `jax.hessian` to 3e-14, relative; `tests/test_newton.py`).

    Written per component on the nodes as one flat axis, the structural zeros of `A`,
    `G` and `d2F/du2` skipped, and the symmetric half computed once: on 1007 segments
    x 7 nodes (one core, medians of alternating runs) 5.3 against 10.5 ms for the
    same on `(..., 3)` and `(..., 9, 9)` arrays of shape `(segments, nodes, ...)`
    (`A` stacked, `A^T A` and `G^T (d2F/du2) G` as batched products), equal to 7e-16;
    per component but on the `(segments, nodes)` shape, 14.6 ms: XLA vectorises
    along the last axis, here 7 long. (Earlier, per component on that shape: 2.5-2.8x
    faster alone than the batched products, but fits compiled 1-3 s slower and ran
    no faster at 1000 keys; and as `sum_i g_i h_i^T` on `(..., 3)` parts, 17-23
    against 13-17 ms per 1024 segments in `_segment_hessian`, where XLA fused it into
    the basis product's transposing copy.)
    """
    y, weight = y.reshape(-1, 9), weight.reshape(-1)
    # the factors shared by many entries stored once (`_stored`): the inputs, the
    # coefficients, the features, the rows of `A`, `lam`, the products `(d2F/du2) G`
    keep = _stored(weight)
    r = keep([y[:, k] for k in range(0, 3)])
    v = keep([y[:, k] for k in range(3, 6)])
    acc = keep([y[:, k] for k in range(6, 9)])
    s = _dot3(r, r)
    a, b, a1, b1, a2, b2, a3, b3 = keep(_node_table(s, 8))
    x, rxa = _cross3(r, v), _cross3(r, acc)
    rx = _cross3(r, x)
    pp, qq, vv = keep((_dot3(r, v), _dot3(r, acc), _dot3(v, v)))
    x, rxa, rx = keep((x, rxa, rx))
    alpha = _alpha_of_parts(r, v, acc, x, rx, rxa, pp, (a, b, a1, b1))
    # A = d alpha / d (r, r', r'') by rows (`_node_alpha_jacobian`): with K = [r]x,
    # K^2 = r r^T - s I, d alpha / d r'' = I - a K + b K^2, d alpha / d r' = 2 q r^T
    # + 2 p (-a' K + b' K^2) + b ([r']x K - [x]x) (q = -a' x + b' r x x), and row k
    # of d alpha / d r = 2 F_s r + F_L e_k + F_P r' + b r_k r'' + a [r'']x + 2 a' p [r']x
    # (the invariant form's slopes with lam = e_k)
    eye = [[1.0 if i == j else None for j in range(3)] for i in range(3)]
    kr, kv, kx, ka = _skew_rows(r), _skew_rows(v), _skew_rows(x), _skew_rows(acc)
    kk = [[r[i] * r[j] - (s if i == j else 0.0) for j in range(3)] for i in range(3)]
    q = [-a1 * x[k] + b1 * rx[k] for k in range(3)]
    slopes = [
        _invariant_slopes(s, b, a1, b1, a2, b2, r[k], pp, qq, vv, rxa[k], x[k], acc[k], v[k])
        for k in range(3)
    ]
    rows = []
    for i in range(3):
        f_s, f_l, f_p = slopes[i]
        d_r = [
            _terms(
                2.0 * f_s * r[j],
                f_l if i == j else None,
                f_p * v[j],
                b * r[i] * acc[j],
                _times(a, ka[i][j]),
                _times(2.0 * a1 * pp, kv[i][j]),
            )
            for j in range(3)
        ]
        vk = [_terms(*[_times(kv[i][m], kr[m][j]) for m in range(3)]) for j in range(3)]
        d_v = [
            _terms(
                2.0 * q[i] * r[j],
                2.0 * pp * _terms(_times(-a1, kr[i][j]), b1 * kk[i][j]),
                _times(b, _terms(vk[j], _times(-1.0, kx[i][j]))),
            )
            for j in range(3)
        ]
        d_a = [_terms(eye[i][j], _times(-a, kr[i][j]), b * kk[i][j]) for j in range(3)]
        rows.append(d_r + d_v + d_a)
    rows = keep(rows)
    lam = keep([weight * c for c in alpha])
    grad = [_terms(*[_times(rows[k][j], lam[k]) for k in range(3)]) for j in range(9)]

    # W = G^T (d2F/du2) G + the features' own curvature
    lxr = _cross3(lam, r)
    ll = _dot3(lam, r)
    ta, tv, la, lv = _dot3(acc, lxr), _dot3(v, lxr), _dot3(lam, acc), _dot3(lam, v)
    lxr, ll, ta, tv, la, lv = keep((lxr, ll, ta, tv, la, lv))
    coef = (a, b, a1, b1, a2, b2, a3, b3)
    f_s, f_p, f2 = _feature_curvature(coef, (s, ll, pp, qq, vv, ta, tv, la, lv), None)
    o = [None] * 3
    g = [  # du / d (r, r', r'')
        [2.0 * c for c in r] + o + o,
        lam + o + o,
        v + r + o,
        acc + o + r,
        _cross3(acc, lam) + o + lxr,
        _cross3(v, lam) + lxr + o,
        o + o + lam,
        o + lam + o,
        o + [2.0 * c for c in v] + o,
    ]
    f2g = [
        [_terms(*[_times(f2[i][j], g[j][c]) for j in range(9)]) for c in range(9)] for i in range(9)
    ]
    f2g = keep(f2g)
    # d2 (lam . (r x w)) / dr dw = [lam]x^T, entry (i, j) = [lam]x[j][i]
    kl = _skew_rows(lam)
    own = {}
    for i in range(3):
        own[i, i] = 2.0 * f_s
        own[3 + i, 3 + i] = 2.0 * b * ll
        for j in range(3):
            own[i, 3 + j] = _terms(f_p if i == j else None, _times(-2.0 * a1 * pp, kl[j][i]))
            own[i, 6 + j] = _terms(b * ll if i == j else None, _times(-a, kl[j][i]))
    zero = jnp.zeros_like(s)
    hess = [[zero] * 9 for _ in range(9)]
    for p in range(9):
        for c in range(p, 9):
            gn = _terms(*[_times(rows[k][p], rows[k][c]) for k in range(3)])
            w = _terms(*[_times(g[i][p], f2g[i][c]) for i in range(9)])
            entry = _terms(_times(weight, gn), w, own.get((p, c)))
            hess[p][c] = hess[c][p] = zero if entry is None else entry
    return [zero if e is None else e for e in grad], hess


def _velocity_terms(r: Array, v: Array) -> tuple[Array, tuple[Array, ...]]:
    """`d alpha / d r'` `(S, 3, 3)` at `(r, r', 0)`, and `(c3, a, b, a', b')` at `s = r.r`
    (`c3 = 2 b' s + b`) for `_velocity_curvature`.

    At `r'' = 0` the acceleration of `Exp(r)` (`_so3.body_rates`) is quadratic in
    `r'`: `C(r') = 2 p q + b r' x x` with `x = r x r'`, `p = r . r'`,
    `q = -a' x + b' r x x`, so `dC / d r' = 2 q r^T + 2 p (-a' K + b' K^2) + b ([r']x K - [x]x)`,
    the `r'` block of `_node_alpha_jacobian` without its `r` block (which needs
    `a''`, `b''`).
    """
    s = jnp.sum(r * r, axis=-1)
    a, b, da, db = coefficients(s)
    k = _skew(r)
    p = jnp.sum(r * v, axis=-1)[..., None, None]
    c = [t[..., None, None] for t in (b, da, db)]
    d_v = _velocity_jacobian(r, v, k, k @ k, jnp.cross(r, v), p, *c)
    return d_v, (2.0 * db * s + b, a, b, da, db)


def _velocity_curvature(r: Array, lam: Array, coef: tuple[Array, ...]) -> Array:
    """`d2 (lam . C) / d r'^2` `(S, 3, 3)` of the quadratic `C(r')` of `_velocity_terms`.

    From the invariant form of `_node_alpha_hessian` with `r'' = 0`:
    `lam . C = -2 a' P T_v + 2 b' L P^2 - c3 P lam_v + b L V`, so the second
    derivative is `-2 a' (r w^T + w r^T) + 4 b' L r r^T - c3 (r lam^T + lam r^T) + 2 b L I`
    with `w = lam x r`, whatever `r'` (the `r'` block of `_node_alpha_hessian`, which
    forms all nine features and their products: with it and the node Jacobian in
    `_velocity_terms`, the segment Hessian took 2.6 s to compile, 1.85 s with these).
    """
    c3, _, b, da, db = coef
    ll = jnp.sum(lam * r, axis=-1)[..., None, None]
    w = jnp.cross(lam, r)

    def sym(p, q):
        return p[..., :, None] * q[..., None, :] + q[..., :, None] * p[..., None, :]

    def e(c):
        return c[..., None, None]

    out = -2.0 * e(da) * sym(r, w) - e(c3) * sym(r, lam)
    out = out + 2.0 * e(db) * ll * sym(r, r)  # 4 b' L r r^T
    return out + 2.0 * (e(b) * ll) * jnp.eye(3, dtype=r.dtype)


def _inverse_right_jacobian(delta: Array) -> Array:
    """`J_r(delta)^-1 = I + K / 2 + c(s) K^2` `(..., 3, 3)`, `K = [delta]x`, `s = |delta|^2`
    (`_so3.right_jacobian_solve` as a matrix)."""
    s = jnp.sum(delta * delta, axis=-1)
    return _with_skew(delta, s, 0.5, inverse_coefficient(s))


def _end_jacobian(rho: Array, rdot: Array) -> tuple[Array, Array, tuple[Array, ...]]:
    """`D = J_r(rho)^-1` and `d (rdot, rddot) / d (omega, alpha)` `(..., 6, 6)` at
    segments' ends `r = rho` `(..., 3)`.

    `rdot = D omega` and `rddot = D (alpha - C(rdot))` with `C` the acceleration of
    `Exp(r)` at `(r, r', r'') = (rho, rdot, 0)` (`_end_data`), so the blocks are
    `[[D, 0], [-D A_v D, D]]`, `A_v = dC / d r'` (`_velocity_terms`, whose
    coefficients are returned for `_velocity_curvature`). (Forward mode over
    `(rho, omega, alpha)` took 0.9 s of the fit's compilation; the `rho` columns serve
    only `_segment_jacobian`.)
    """
    d = _inverse_right_jacobian(rho)
    a_v, coef = _velocity_terms(rho, rdot)
    zero = jnp.zeros_like(d)
    top = jnp.concatenate([d, zero], axis=-1)
    bottom = jnp.concatenate([-d @ a_v @ d, d], axis=-1)
    return d, jnp.concatenate([top, bottom], axis=-2), coef


def _node_values(z: Array, basis, data: Array) -> tuple[Array, Array]:
    """`h^-d` `(S, 3)` per u-derivative `d` (`_per_order`) and `y = (r, r', r'')`
    `(S, g, 3, 3)` at the nodes of `basis` `(d, g, m)`, from the Hermite data `(S, DATA, 3)`."""
    scale = _per_order(z[:, -1])
    return scale, _to_nodes(basis, scale, data)


def _to_nodes(basis, factor: Array, data: Array) -> Array:
    """`sum_m basis[d, g, m] factor[s, d] data[s, m, l]` `(S, g, d, l)`: the segment
    polynomials (or their tangents) at the nodes, `factor` the `h^-d` of each order.

    One product with the constant basis, the factor applied after it. With the factor
    folded into a per-segment basis `(S, d, g, m)` first (as before), XLA's CPU code
    wrote that basis out and ran a batched product of tiny matrices, one per segment:
    in alternating runs, the energy's gradient took 2.58 against 3.82 ms for 53 vmapped
    fits of 20 keys (1007 segments) and 2.66 against 3.65 ms at 1000 keys, the 8-node
    Hessian 0.93-0.95x, and whole fits 0.88x (the 53 fits), 0.93x (1000 keys) and 0.81x
    (10^4 keys), equal to 1e-13.
    """
    y = jnp.einsum("dgm,sml->sgdl", jnp.asarray(basis, data.dtype), data)
    return y * factor[:, None, :, None]


def _from_nodes(basis, factor: Array, grad_y: Array) -> Array:
    """The transpose of `_to_nodes`: `sum_{d,g} basis[d, g, m] factor[s, d] grad_y[s, g, d, l]`
    `(S, m, l)`, node gradients back to the Hermite data."""
    scaled = grad_y * factor[:, None, :, None]
    return jnp.einsum("dgm,sgdl->sml", jnp.asarray(basis, grad_y.dtype), scaled)


def _segment_gradient(z: Array) -> tuple[Array, Array]:
    """Residuals `(S, 3 QUAD_ORDER)` and the gradient `(S, SEGMENT)` of each segment's
    energy `E = |res|^2 / 2` in its `SEGMENT` unknowns (`z[:, :SEGMENT]`).

    `dE / d y_g = A_g^T l_g` at every node (`_node_alpha_gradient`), back to the `DATA`
    data of the basis (`dE / d data_m = sum_g phi_m(u_g) dE / d y_g`, with the `1/h`
    per u-derivative), then to the unknowns: the bubbles directly, each key's `omega`
    and `alpha` through the transposed derivative of its end's `_end_data` (by hand,
    `_end_rates`: fits 0.90-0.98x the time of `jax.vjp` of `_end_data`, docs/performance.md). At
    999 segments (alternating runs): 3.9 ms against 5.6 with the right end's
    Jacobian `(6, 9)` by forward mode and the per-node `dy / d unknowns` of the
    Hessian; reverse mode through `_node_alpha` instead of the node Jacobian: 4.4
    ms; then 2.7 against 3.6 ms with `_node_alpha_gradient` in place of the node
    Jacobian `_node_alpha_jacobian` and its product with `l_g`; then ~0.7x that with the
    constant basis applied before the `1/h` (`_to_nodes`, `_from_nodes`).
    """
    _, weights = gauss_legendre(QUAD_ORDER, z.dtype)
    h = z[:, -1]
    hh = h[:, None]
    (rdot, rddot), end_vjp = _end_rates(z)
    basis = _basis_at_nodes()
    scale, y = _node_values(z, basis, _hermite_data(z, rdot, rddot))
    ys = y.reshape(*y.shape[:2], 9)
    sw2 = hh * weights[None, :]  # s_g^2
    alpha, grad_y = _node_alpha_gradient(ys, sw2)
    gd = _from_nodes(basis, scale, grad_y.reshape(y.shape))  # dE / d data
    h3 = h[:, None, None]
    g_w, g_a = end_vjp(
        (h3 * gd[:, (1, 4)]).swapaxes(0, 1), (h3 * h3 * gd[:, (2, 5)]).swapaxes(0, 1)
    )
    res = (jnp.sqrt(sw2)[..., None] * alpha).reshape(z.shape[0], -1)
    grad = [g_w[0], g_a[0], *gd[:, 6:DATA].swapaxes(0, 1), g_w[1], g_a[1]]
    return res, jnp.concatenate(grad, axis=-1)


# The Hermite data that the unknowns enter (`_hermite_data`), in the order of the unknowns:
# h rdot0 and h^2 rddot0 (the left key's), the bubbles, then h rdot1 and h^2 rddot1.
_UNKNOWN_DATA = (1, 2, *range(6, DATA), 4, 5)


@functools.cache
def _basis_products(order: int) -> np.ndarray:
    """`phi_m^(d)(u_g) phi_n^(e)(u_g)` `(order, 3, 3, 6, 6)` (`g, d, e, m, n`), over
    `_UNKNOWN_DATA`."""
    return _products_of(_basis_at_nodes(order))


def _products_of(basis: np.ndarray) -> np.ndarray:
    """`_basis_products` of a basis `(3, g, 6 + N_BUBBLES)` at any nodes."""
    b = basis[:, :, _UNKNOWN_DATA]  # (d, g, m)
    return np.einsum("dgm,egn->gdemn", b, b)


@functools.cache
def _hessian_rules() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The quadratures of the careful solver's Hessians as groups of `GROUP_ORDER` nodes,
    `(weights, basis, products)` stacked over 3 groups: group 0 the `GROUP_ORDER`-node
    Gauss-Legendre rule; groups 1 and 2 the `QUAD_ORDER`-node rule of the energy, its
    first `GROUP_ORDER` nodes and the rest (filled with nodes of weight zero where
    `QUAD_ORDER < 2 GROUP_ORDER`). One compiled Hessian of `GROUP_ORDER` nodes then
    serves both (`_group_loop`)."""
    g, q = GROUP_ORDER, QUAD_ORDER
    xg, wg = np.polynomial.legendre.leggauss(g)
    x12, w12 = np.polynomial.legendre.leggauss(q)
    u12, w12 = 0.5 * (x12 + 1.0), 0.5 * w12
    pad = 2 * g - q
    groups = [
        (0.5 * (xg + 1.0), 0.5 * wg),
        (u12[:g], w12[:g]),
        (np.concatenate([u12[g:], np.full(pad, 0.5)]), np.concatenate([w12[g:], np.zeros(pad)])),
    ]
    basis = [_basis_at(u) for u, _ in groups]
    return (
        np.stack([w for _, w in groups]),
        np.stack(basis),
        np.stack([_products_of(b) for b in basis]),
    )


def _segment_hessian(
    z: Array,
    order: int = QUAD_ORDER,
    dtheta: Array | None = None,
    rule=None,
    steps: bool = False,
    entries: bool = False,
    ends: _HessianEnds | None = None,
    data_only: bool = False,
) -> Array | tuple[Array, ...]:
    """The Hessian `(S, SEGMENT, SEGMENT)` of each segment's energy `E = |res|^2 / 2` in
    its `SEGMENT` unknowns (`z[:, :SEGMENT]`), with the energy's quadrature at `order` nodes; with
    `dtheta` `(S, 4)`, also the derivative of the gradient along the segment's other
    inputs, `(delta, h)` (`_input_tangent`); with `steps` as well, also `dE / d delta`
    `(S, 3)` and its derivative along `dtheta` (`_step_gradient`: the fit in pieces,
    whose knots turn the steps).

    With `y_g = (r, r', r'')` at node `g`, linear in the `DATA - 2` Hermite data `D` of the
    unknowns (`y_g = P_g D`, `P_g = phi^(d)(u_g) h^-d x I_3`), and `D` linear in the
    bubbles, the keys' `omega` and `alpha` entering through each end's data
    `rho = _end(-+delta / 2, omega, alpha)`:
    `d2E/dD2 = sum_g P_g^T (s_g^2 A_g^T A_g + W_g) P_g`, where `A_g = d alpha / d y`
    at `y_g`, `s_g^2 = h w_g`, `W_g` the Hessian of `l_g . alpha(y)` with
    `l_g = s_g^2 alpha_g` (`_node_alpha_hessian`); then `T^T (d2E/dD2) T` with
    `T = dD / d unknowns` (`h`, `h^2` times `_end_jacobian` at either key, 1 on the
    bubbles), plus `sum_i mu_i d2 rho_i`, `mu = dE / d rho`. Since `P_g` is a
    Kronecker product with constant basis values, the sum over nodes is one matrix
    product of the scaled node curvatures `(S x 9, order x 9)` with the constant
    `_basis_products` `(order x 9, (DATA - 2)^2)`: 999 segments at 8 nodes (two bubbles),
    alternating runs, ~12 ms against
    ~23 for the per-node products with the unknowns' `M_g` (Kronecker on the left
    key's, dense on the right's), which themselves had been 44-47 against 60 ms
    with a dense `M_g`.

    `ends` are `_hessian_ends(z)` where the caller has them; with `data_only`, the
    Hessian in the data and `mu` `(2, S, 6)` are returned before the congruence to the
    unknowns (`_hessian_to_unknowns`), for sums over node groups (`_group_loop`).

    With `entries`, the node curvatures are summed entry by entry on the nodes as one
    flat axis (`_node_entries`) and stacked straight into the basis product's operand:
    faster from a few hundred segments on, slower to compile (`ENTRY_ROWS`, which
    `_group_loop` applies); the same Hessian to rounding.

    A `BlockNewton(careful=False)` takes it at `HESSIAN_ORDER` = 8 nodes (the default
    solver at 6 and 12, `_newton_hessian`), the energy and
    its gradient at `QUAD_ORDER` = 12: the 8-node Hessian differs from the 12-node one by
    4e-5 (30-degree steps) to 9e-4 (175 degrees, relative), which changes the
    result not at all (the gradient defines the optimum) and the step counts little
    (12 walks of 10-1000 keys: 91 Newton steps against 82, the same 4 at 10-60
    degrees).
    """
    if rule is None:
        weights, basis = gauss_legendre(order, z.dtype)[1], _basis_at_nodes(order)
        products = jnp.asarray(_basis_products(order), z.dtype)
    else:  # `(weights, basis, products)` of `order` nodes as arrays (`_hessian_rules`)
        weights, basis, products = rule
    s_count = z.shape[0]
    h = z[:, -1]
    hh = h[:, None]
    if ends is None:
        ends = _hessian_ends(z)
    data = ends.data
    scale, y = _node_values(z, basis, data)
    sw2 = hh * weights[None, :]  # s_g^2
    if entries:  # dE / d y_g and d2E / d y_g^2 per node, entry by entry
        grad_y, curv = _node_entries(y.reshape(s_count, order, 9), sw2)
        grad_y = jnp.stack(grad_y, axis=-1).reshape(y.shape)
    else:
        ys = y.reshape(s_count, order, 9)
        alpha = _node_alpha(ys)  # (S, g, 3)
        jac_y = _node_alpha_jacobian(ys).reshape(s_count, order, 3, 9)
        lam = sw2[..., None] * alpha  # dE / d alpha_g
        grad_y = jnp.einsum("sgkj,sgk->sgj", jac_y, lam).reshape(y.shape)  # dE / d y_g
        curv = sw2[..., None, None] * jnp.einsum("sgki,sgkj->sgij", jac_y, jac_y)
        curv = curv + _node_alpha_hessian(ys, lam)  # (S, g, 9, 9): d2E / d y_g^2
    gd = _from_nodes(basis, scale, grad_y)  # dE / d data
    # dE / d rho at either end, (2, S, 6)
    h3 = h[:, None, None]
    mu = jnp.concatenate([h3 * gd[:, (1, 4)], h3 * h3 * gd[:, (2, 5)]], axis=-1).swapaxes(0, 1)
    if dtheta is not None:
        matrix = curv
        if entries:
            matrix = jnp.stack([jnp.stack(row, axis=-1) for row in curv], axis=-2)
            matrix = matrix.reshape(s_count, order, 9, 9)
        tangent = _input_tangent(z, dtheta, basis, scale, data, matrix, grad_y, gd, mu, steps)
    if entries:
        # The basis product as one matrix product: the entries `C[(d,l),(e,k)] h^-(d+e)`
        # stacked with the 63 `(g, d, e)` of each segment and pair of components `(l, k)`
        # contiguous, `(S x 9, 63)`, times the constant `_basis_products` `(63, (DATA -
        # 2)^2)`, then reordered to `(S, (m, l), (n, k))`. (Stacked as `(S, g, 9, 9)`
        # and left to `einsum`, as below, XLA transposed them into `(63, S x 9)` first:
        # 1007 segments at 7 nodes 12.0 against 10.3 ms, one core, alternating runs.)
        inv = jnp.repeat(1.0 / h, order)  # h^-1 per node
        powers = [jnp.ones_like(inv), inv, inv * inv, inv * inv * inv, (inv * inv) * (inv * inv)]
        pairs = [(d, e) for d in range(3) for e in range(3)]
        lanes = [
            jnp.stack([powers[d + e] * curv[3 * d + l][3 * e + k] for d, e in pairs], axis=-1)
            for l in range(3)
            for k in range(3)
        ]
        lanes = jnp.stack([c.reshape(s_count, -1) for c in lanes], axis=1)
        lanes = lanes.reshape(s_count * 9, -1)
        hd = lanes @ products.reshape(lanes.shape[-1], -1)
        hd = hd.reshape(s_count, 3, 3, DATA - 2, DATA - 2).transpose(0, 3, 1, 4, 2)
    else:
        sc = jnp.repeat(_per_order(h), 3, axis=-1)  # (S, 9): h^-d per entry of y
        curv = curv * sc[:, None, :, None] * sc[:, None, None, :]
        curv = curv.reshape(s_count, order, 3, 3, 3, 3)
        # (The unknown data padded to 8 with a zero column for this product, so that the
        # transposes of its result run on even sizes: a chunk of 53 fits of 20 keys took
        # 1.32x the time of two bubbles' against 1.36x, within the noise; not kept.)
        hd = jnp.einsum("sgdlek,gdemn->smlnk", curv, products)
    hd = hd.reshape(s_count, SEGMENT, SEGMENT)
    if data_only:
        return hd, mu
    hess = _hessian_to_unknowns(z, ends, hd, mu)
    if dtheta is None:
        return hess
    return (hess, *tangent) if steps else (hess, tangent)


class _HessianEnds(NamedTuple):
    """What `_segment_hessian` needs of the segments' ends, whatever its nodes: `rho`
    and `_end_jacobian`'s `(dmat, dend, coef_c)`, `(2, S, ...)` for both ends, and the
    segments' Hermite data."""

    rho: Array
    dmat: Array
    dend: Array
    coef_c: Array
    data: Array


def _hessian_ends(z: Array) -> _HessianEnds:
    rho, w, a = _ends(z)
    rdot, rddot = _end_data(rho, w, a)
    return _HessianEnds(rho, *_end_jacobian(rho, rdot), _hermite_data(z, rdot, rddot))


def _hessian_to_unknowns(z: Array, ends: _HessianEnds, hd: Array, mu: Array) -> Array:
    """The Hessian in the unknowns from the one in the data `hd` and `mu = dE / d rho`
    (linear in both, so sums over node groups may come here once)."""
    h = z[:, -1]
    rho, dmat, dend, coef_c = ends.rho, ends.dmat, ends.dend, ends.coef_c
    # to the unknowns: T = diag(T_0, I, T_1), T_k = diag(h, h^2) d rho / d (omega, alpha)
    per = jnp.repeat(jnp.stack([h, h * h], -1), 3, -1)[:, :, None]
    t0, t1 = per * dend  # (S, 6, 6) each
    cols = [hd[:, :, 0:6] @ t0, hd[:, :, 6:BLOCK], hd[:, :, BLOCK:SEGMENT] @ t1]
    hd = jnp.concatenate(cols, axis=-1)
    rows = [
        jnp.swapaxes(t0, -1, -2) @ hd[:, 0:6],
        hd[:, 6:BLOCK],
        jnp.swapaxes(t1, -1, -2) @ hd[:, BLOCK:SEGMENT],
    ]
    hess = jnp.concatenate(rows, axis=-2)
    # mu . rho: rdot = D omega with D = J_r(rho)^-1 is linear, and rddot =
    # D (alpha - C(rdot, rdot)) with C quadratic in rdot (`_end_data`), so only
    # each end's omega block has curvature: -D^T d2(lam' . C)/dv2 D with lam' = D^T mu_2,
    # `_velocity_curvature` at (rho, rdot, 0). (`jax.hessian` of `_end` here
    # took 7 s to compile.)
    lam_c = jnp.einsum("eslk,esl->esk", dmat, mu[..., 3:6])
    w_c = _velocity_curvature(rho, lam_c, coef_c)
    h_rho = -jnp.einsum("eslp,eslm,esmq->espq", dmat, w_c, dmat)
    right = slice(BLOCK, BLOCK + 3)
    return hess.at[:, 0:3, 0:3].add(h_rho[0]).at[:, right, right].add(h_rho[1])


def _step_gradient(rho, w, a, gd, mu) -> Array:
    """`dE / d delta` `(S, 3)`: through each end's `rho = -+delta / 2`, directly (the data
    `D_0 = rho_0`, `D_3 = rho_1`) and through its rates' data `_end_data(rho, omega,
    alpha)` (`mu = dE / d (rdot, rddot)`, per end)."""
    through = jax.vjp(lambda r: _end_data(r, w, a), rho)[1]((mu[..., 0:3], mu[..., 3:6]))[0]
    return 0.5 * (gd[:, 3] + through[1] - gd[:, 0] - through[0])


def _input_tangent(z, dtheta, basis, scale, data, curv, grad_y, gd, mu, steps=False):
    """`d (dE / d unknowns)` `(S, SEGMENT)` along `dtheta = (d delta, d h)` `(S, 4)`, the
    unknowns fixed, from the pieces of `_segment_hessian` (`_segment_gradient`'s steps
    differentiated: the node values `y_g = P_g D` move with the data `D` and with the
    `h^-d` of `P_g`, the node gradients by the node curvatures `d2E / d y_g^2`, the
    weights `s_g^2 = h w_g` by `dh / h`; each end's data `_end_data(-+delta / 2, omega,
    alpha)` and the transposed Jacobian of them by forward mode in `delta`; `gd = dE / d
    D` and `mu = dE / d rho` (per end) as the Hessian has them). With `steps`, `(that,
    g, dg)`: `g = dE / d delta` (`_step_gradient`) and its derivative `dg` along `dtheta`.
    """
    s_count, order = grad_y.shape[:2]
    h = z[:, -1]
    hh = h[:, None]
    dhalf, dh = 0.5 * dtheta[:, 0:3], dtheta[:, 3]
    dhh = dh[:, None]
    rho, w, a = _ends(z)
    drho = jnp.stack([-dhalf, dhalf])
    (rdot, rddot), (drdot, drddot) = jax.jvp(lambda r: _end_data(r, w, a), (rho,), (drho,))
    ddata = [
        (drho[e], dhh * rdot[e] + hh * drdot[e], 2.0 * hh * dhh * rddot[e] + hh * hh * drddot[e])
        for e in (0, 1)
    ]
    zero = jnp.zeros_like(dhalf)
    ddata = jnp.stack([*ddata[0], *ddata[1], *[zero] * N_BUBBLES], axis=1)  # (S, DATA, 3)
    # the factors h^-d: d h^-d = -d (dh / h) h^-d
    rel = dh / h
    dscale = scale * (-jnp.arange(3, dtype=z.dtype)[None, :] * rel[:, None])
    dy = _to_nodes(basis, dscale, data) + _to_nodes(basis, scale, ddata)
    dgy = jnp.einsum("sgij,sgj->sgi", curv, dy.reshape(s_count, order, 9))
    dgy = dgy.reshape(grad_y.shape) + rel[:, None, None, None] * grad_y
    dgd = _from_nodes(basis, dscale, grad_y) + _from_nodes(basis, scale, dgy)
    k1, k2 = (1, 4), (2, 5)
    h3, dh3 = h[:, None, None], dh[:, None, None]
    dmu = (
        dh3 * gd[:, k1] + h3 * dgd[:, k1],
        2.0 * h3 * dh3 * gd[:, k2] + h3 * h3 * dgd[:, k2],
    )
    dmu = tuple(d.swapaxes(0, 1) for d in dmu)  # (2, S, 3) each

    def end_vjp(r, m):  # (dE / d omega, dE / d alpha) = J_rho(r)^T m at both ends
        return jax.vjp(lambda w, a: _end_data(r, w, a), w, a)[1](m)

    tangent = jax.jvp(end_vjp, (rho, (mu[..., 0:3], mu[..., 3:6])), (drho, dmu))[1]
    tangent = [(tangent[0][e], tangent[1][e]) for e in (0, 1)]
    out = [*tangent[0], *dgd[:, 6:DATA].swapaxes(0, 1), *tangent[1]]
    out = jnp.concatenate(out, axis=-1)
    if not steps:
        return out
    g, dg = jax.jvp(
        lambda r, g, m: _step_gradient(r, w, a, g, m),
        (rho, gd, mu),
        (drho, dgd, jnp.concatenate(dmu, axis=-1)),
    )
    return out, g, dg


@jax.custom_jvp
def _segments(z: Array) -> Array:
    """`_one_segment` over `(n-1, _Z_SIZE)` inputs, with a block-sparse derivative.

    The custom JVP computes each segment's small `(3 QUAD_ORDER, _Z_SIZE)` Jacobian once
    (`_segment_jacobian`) and applies it to the tangents. Under `jax.linearize`, as
    optimistix's least-squares solvers use it, the Jacobians are computed once per
    step and every Jacobian-vector product (the banded solver probes `3 BLOCK` of them,
    plus their transposes) is a small batched matmul. Differentiating the
    residuals as one function instead re-ran the nonlinear segment code in every
    product: 0.65 s per step at 1000 keys against ~0.05 s.
    """
    return jax.vmap(_one_segment)(z)


@_segments.defjvp
def _segments_jvp(primals, tangents):
    (z,), (dz,) = primals, tangents
    out = jax.vmap(_one_segment)(z)
    jac = _segment_jacobian(z)
    return out, jnp.einsum("nrk,nk->nr", jac, dz)


class _Problem(eqx.Module):
    times: Array
    keys: Array
    mask: Array  # (n, BLOCK) bool: which unknowns are fixed
    fixed: Array  # (n, BLOCK) their values
    # `Log(q_i^-1 q_i+1)` `(n-1, 3)`, once: as a property, recomputed by every evaluation
    # of the energy and its derivatives (four traces of it in a fit, each in the program)
    deltas: Array
    # `(n, BLOCK)` units of the unknowns: the solver works on `x / scale`
    # (`_unknown_scale`); once, for the same reason
    scale: Array
    # `(n-1,)` 1 where a segment's step goes once more around S^3 (`_wound_deltas`)
    around: Array

    def __init__(self, times, keys, mask, fixed, around=None):
        self.times, self.keys, self.mask, self.fixed = times, keys, mask, fixed
        if around is None:
            around = jnp.zeros(keys.shape[:-2] + (keys.shape[-2] - 1,), keys.dtype)
        self.around = around
        self.deltas = _wound_deltas(keys, around)
        self.scale = _unknown_scale(times)

    @property
    def residual_scale(self) -> Array:
        return jnp.mean(jnp.diff(self.times)) ** 1.5

    def effective(self, x: Array) -> Array:
        return jnp.where(self.mask, self.fixed, x)

    def coefficients(self, x: Array) -> Array:
        return _segment_coefficients(self.segment_inputs(x))

    def segment_inputs(self, x: Array) -> Array:
        """The per-segment inputs `z` `(n-1, _Z_SIZE)` of the unknowns `x` (fixed ones applied)."""
        return _segment_inputs(self.effective(x), self.deltas, jnp.diff(self.times))

    def residuals(self, x: Array) -> Array:
        """`sqrt(h w_g) alpha(u_g)` per segment and node, and `x - fixed` where fixed."""
        pin = jnp.where(self.mask, x - self.fixed, 0.0)
        return jnp.concatenate([_segments(self.segment_inputs(x)).reshape(-1), pin.reshape(-1)])

    def objective(self, x: Array) -> Array:
        res = self.residuals(x)
        return 0.5 * jnp.sum(res * res)

    def scaled_residuals(self, y: Array) -> Array:
        """The residuals the solvers see, in the scaled unknowns `y = x / scale`."""
        scale = self.scale
        res = self.residual_scale * _segments(self.segment_inputs(y * scale))
        pin = jnp.where(self.mask, y - self.fixed / scale, 0.0)
        return jnp.concatenate([res.reshape(-1), pin.reshape(-1)])

    def scaled_objective(self, y: Array) -> Array:
        res = self.scaled_residuals(y)
        return 0.5 * jnp.sum(res * res)


def _unknown_scale(times: Array) -> Array:
    """`(n, BLOCK)` units of the unknowns at keys `times`: the solvers work on `x / scale`.

    Chosen so that the Hessian of the energy in `x / scale`, with the residuals
    scaled by `T^1.5` (`T` the mean interval), has a diagonal of order one at every
    key, whatever the intervals beside it. The flat (small-step) energy of a segment
    of length `h` is `h^-3 int_0^1 |r_uu|^2 du`, a quadratic form in its data `h
    omega`, `h^2 alpha`, `delta` and the bubbles, so its curvature is `~ 1/h` in
    either key's `omega`, `~ h` in `alpha` and `~ h^-3` in the bubbles: `omega` is
    in units of `(T^3 mean(1/h))^-1/2` and `alpha` of `(T^3 mean(h))^-1/2`, the means
    over the one or two intervals beside the key, and each segment's bubbles in
    `(h / T)^1.5`. With even intervals that is `1/h`, `1/h^2` and 1. The solver's
    problem then does not depend on the unit of time, and the damping `lambda I`
    of `BlockNewton` (or of a Levenberg-Marquardt solver) is compared with a
    Hessian of order one.

    Measured against the previous units (`omega hbar`, `alpha hbar^2`, `hbar` the mean
    interval beside a key, bubbles as they are; the same at even intervals): 12 keys
    with intervals from 1.5 ms to 10 s and 5-degree steps, Hessian condition 1.3e4
    against 2e15 at the warm start (then the flat cubic spline); over 30 key sets (6 and
    20 keys, 5-175 degree steps) per spread of the intervals, `10^U(-0.5, 0)`: 203 steps
    against 216, `10^U(-1, 0)`: 291 against 312 (one to two fewer at 5-30 degrees),
    `10^U(-1.5, 0)` and `10^U(-2, 0)`: 1032 and 2909 against 1048 and 2860, with the
    same 2 and 9 sets not converged in 256 steps (the 2 converge since `BlockNewton`
    stops at the energy's rounding; large steps beside much longer intervals, where
    segments wind past `|r| = 2 pi` and the 8-node Hessian's curvature misses the
    gradient's by up to a third: Newton then converges linearly; a 12-node Hessian
    converged all but one, in 462 and 1327 steps, but made fits of 100 and 1000 keys and
    the 1000 x 20 batch 14-37% slower); 12 walks of 10-1000 keys at 10-175 degrees 113
    steps either way, 43 Hessians against 39; 1000 vmapped fits of 20 keys at 60 degrees
    6.07 evaluations and 1.00 Hessians each on average against 6.41 and 1.05. J equal to
    1e-15. (Before any units: optimistix's Levenberg-Marquardt took 20-88 steps for the
    same keys at times in s/120, s/30, s and 30 s, the fewest at seconds.)
    """
    h = jnp.diff(times)
    mean = jnp.mean(h)
    rel = h / mean

    def beside(v):  # mean over the one or two intervals beside each key
        return 0.5 * (jnp.concatenate([v[:1], v]) + jnp.concatenate([v, v[-1:]]))[:, None]

    w = jax.lax.rsqrt(beside(1.0 / rel)) / mean
    a = jax.lax.rsqrt(beside(rel)) / (mean * mean)
    b = jnp.concatenate([rel, rel[-1:]]) ** 1.5  # the last key's: pinned, unused
    n = h.shape[0] + 1
    return jnp.concatenate(
        [
            jnp.broadcast_to(w, (n, 3)),
            jnp.broadcast_to(a, (n, 3)),
            jnp.broadcast_to(b[:, None], (n, BUBBLES)),
        ],
        axis=1,
    )


def _key_deltas(keys: Array) -> Array:
    """`Log(q_i^-1 q_i+1)` (rotation vectors, rad) of consecutive keys, `(n-1, 3)`."""
    return 2.0 * _rel_log(keys[:-1], keys[1:])


# The turns a segment's chart holds (`fit_minimal_acceleration`'s `turns`). A full turn
# further along the step (`2 pi + |d|`, |r| up to `pi + |d| / 2`) was tried and dropped:
# on the long-interval walk at 120 degrees its fit slid past the chart's antipode into
# the other way round's basin (an S^3 arc of 2.29 against the 4.19 asked, `J` 77.72
# against 72.19 for `turns = -1`): in one chart the way round is the start's, not a
# constraint (S^3 without a point is contractible).
TURNS = (-2, -1, 0)
TURN_STEP = 0.1  # the least key step (rad) a turn may wind (`_turns_valid`)


def _wound_deltas(keys: Array, around: Array) -> Array:
    """The segments' steps `(n-1, 3)`: `d = Log(q_i^-1 q_i+1)` (`_key_deltas`, the
    quaternions as they are), and where `around` is 1, `d - 4 pi d / |d|`: the same
    quaternion step, once more around S^3 the other way (`Exp` of either is `q_i^-1
    q_i+1`)."""
    d = _key_deltas(keys)
    s = jnp.sum(d * d, axis=-1, keepdims=True)
    wound = around[..., None] > 0
    # the length only where wound: `1 / |d|` and its derivative are not finite at d = 0
    theta = jnp.sqrt(jnp.where(wound, s, 1.0))
    return jnp.where(wound, d - (4.0 * jnp.pi) * d / theta, d)


def _turned(keys: Array, turns: Array) -> tuple[Array, Array]:
    """Sign-continuous `keys` `(n, 4)` turned by `turns` `(n-1,)` (integers in `TURNS`):
    the keys with the signs of the path that turns through `d_i + 2 pi k_i d_i / |d_i|`
    on segment `i` (`k = -1` ends it on `-q_i+1`, the same rotation, whose step from
    `q_i` is the other way round), and `around`, the segments whose step
    `_wound_deltas` takes once more around S^3 (`k = -2`)."""
    flips = jnp.where(turns == -1, -1.0, 1.0).astype(keys.dtype)
    signs = jnp.concatenate([jnp.ones((1,), keys.dtype), jnp.cumprod(flips)])
    return keys * signs[:, None], (turns == -2).astype(keys.dtype)


CHUNK = 1024  # most segments per chunk of the solver's per-segment work (`_by_chunks`)
# Hessians of at least this many segments at once (fits of ~257 keys and more, and the
# vmapped members' chunks of ~CHUNK segments) take the node curvatures entry by entry
# (`_node_entries`), smaller ones as batched products. The entries run faster: whole
# fits of 1000 keys 22.9 against 27.3 ms and of 10^4 keys 270 against 326 ms (100 keys,
# below the bound, 4.55 against 5.15 ms), the vmapped 1000 x 20 batch 0.63-0.68 against
# 0.82-0.85 s on one core (alternating runs in one process); but they compile ~0.8-1.1 s
# slower (the Hessian alone 2.0 against 1.2 s; in new processes the first eager fit of
# 10 keys 6.1 against 5.3 s, of 10^4 keys 7.8-8.0 against 6.7-6.8 s), which a small fit
# would not win back.
ENTRY_ROWS = 256


def _map_in_chunks(fn, xs, most: int, strided: bool = False):
    """`fn(xs)` for a batched `fn` of the pytree `xs` (leaves batched along axis 0), in
    equal chunks of at most `most` through `lax.map`, the last row repeated to fill them
    (one compiled body, where `lax.map(..., batch_size=)` compiles a second one for the
    remainder). `strided`: chunk `j` takes rows `j, j + k, j + 2k, ...` of the `k`
    chunks, so that each chunk spans a batch axis sharded in blocks over devices
    (`_chunks`)."""
    s = jax.tree_util.tree_leaves(xs)[0].shape[0]
    k, size = _chunks(s, most, jax.device_count() if strided else 1)
    if k == 1:
        return fn(xs)

    def fill(a):
        a = _repeat_last(a, k * size)
        if strided:
            return jnp.swapaxes(a.reshape(size, k, *a.shape[1:]), 0, 1)
        return a.reshape(k, size, *a.shape[1:])

    def unfill(o):
        o = jnp.swapaxes(o, 0, 1) if strided else o
        return o.reshape(k * size, *o.shape[2:])[:s]

    out = jax.lax.map(fn, jax.tree_util.tree_map(fill, xs))
    return jax.tree_util.tree_map(unfill, out)


def _repeat_last(a: Array, rows: int) -> Array:
    """`a` `(r, ...)` filled to `rows` rows by repeats of its last row."""
    if rows == a.shape[0]:
        return a
    return jnp.concatenate([a, jnp.broadcast_to(a[-1:], (rows - a.shape[0], *a.shape[1:]))])


def _chunks(rows: int, most: int, devices: int = 1) -> tuple[int, int]:
    """`(k, size)`: `k` chunks of `size` rows covering `rows`, `size <= most` on one device.

    Where `devices > 1` (strided chunks of a batch that may be sharded in blocks over
    that many devices), the fewest chunks, from `ceil(rows / most)` up to twice that,
    that split `rows` exactly into chunks whose size is a multiple of `devices`, so
    that no row is padded and each chunk splits evenly over the devices; failing that,
    the size rounded up to a multiple of `devices` (which may exceed `most` where
    `most < devices`). Padding to a size that did not split made XLA's SPMD
    partitioner gather the whole batch on every device and solve all of it on each:
    1000 fits of 20 keys on two CPU devices (jit, batch axis sharded) took 2.1-2.4 s
    against 1.7-1.8 s on one device, and 1.10 s in 20 chunks of 50 (1.29-1.44 s
    padded to 19 chunks of 54).
    """
    k = -(-rows // most)
    if devices > 1 and k > 1:
        for chunks in range(k, 2 * k):
            if rows % chunks == 0 and (rows // chunks) % devices == 0:
                return chunks, rows // chunks
        size = -(-rows // (k * devices)) * devices
        return -(-rows // size), size
    return k, -(-rows // k)


def _by_chunks(fn, z: Array):
    """`fn(z)` for a per-segment `fn` of `(S, _Z_SIZE)` inputs, in chunks of <= `CHUNK`.

    At 10^4 keys the Hessian took 310-390 ms in one piece and 172-179 ms in chunks of
    1000 (the gradient 59-77 against 37-42 ms): its per-node intermediates (~50 MB for
    `curv`) no longer leave the cache. At 1000 keys chunks of 128-500 were no faster.
    """
    return _map_in_chunks(fn, z, CHUNK)


def _newton_gradient(y: Array, problem: _Problem):
    """`(f, grad)` of the scaled objective in the scaled unknowns `y`, for `BlockNewton`."""
    mask, scale = problem.mask, problem.scale
    rs2 = problem.residual_scale**2
    res, gz = _by_chunks(_segment_gradient, problem.segment_inputs(y * scale))
    pin = jnp.where(mask, y - problem.fixed / scale, 0.0)
    f = 0.5 * (rs2 * jnp.sum(res * res) + jnp.sum(pin * pin))
    return f, _free_weight(problem) * _key_gradient(rs2 * gz, y.shape) + pin


def _newton_hessian(y: Array, problem: _Problem, careful=False) -> tuple[Array, Array, Array]:
    """The Hessian blocks `(diag, lower, upper)` of the scaled objective (`BlockNewton.hessian`).

    Per segment (`_segment_hessian`): for a `BlockNewton(careful=False)` at
    `HESSIAN_ORDER` = 8 nodes throughout; for a careful one (`careful` traced) at
    `GROUP_ORDER` = 7 nodes, or with `careful` true at the energy's `QUAD_ORDER` = 12 in
    two groups of 7 (`_hessian_rules`), so that one compiled Hessian serves both.
    """
    z = problem.segment_inputs(y * problem.scale)
    if careful is False:  # (a `BlockNewton(careful=False)`): no loop, constant nodes
        hess = _by_chunks(functools.partial(_segment_hessian, order=HESSIAN_ORDER), z)
    else:
        hess = _grouped_hessians(z, careful)
    hess = problem.residual_scale**2 * hess
    return _key_hessian(hess, _free_weight(problem), problem.mask)


def _group_loop(z: Array, careful: Array) -> Array:
    """`_segment_hessian` `(S, SEGMENT, SEGMENT)` of the segment inputs `z` at the
    `GROUP_ORDER`-node rule, or with `careful` at the energy's `QUAD_ORDER`-node one in
    two groups of `GROUP_ORDER` (`_hessian_rules`): a loop
    over groups 0, or 1 and 2, in one piece; from `ENTRY_ROWS` segments on with the node
    curvatures entry by entry (`_segment_hessian(entries=True)`). The loop sums each
    group's Hessian in the data and its `dE / d rho`; the ends' data, before it, and the
    congruence to the unknowns with the ends' curvature, after it, are computed once
    (linear in the sums): the careful Hessian of 1007 segments in 35.1 against 38.8 ms
    with whole Hessians summed (0.89x, median of 25 alternating rounds; the first one's
    group alone the same 20.5 ms; equal to 1e-15, relative). Whole fits of the random
    rotations' 1000 x 20 batch read 0.98x, within that run's noise (+-20%)."""
    tables = tuple(jnp.asarray(t, z.dtype) for t in _hessian_rules())
    entries = z.shape[0] >= ENTRY_ROWS

    ends = _hessian_ends(z)

    def group(i, acc):
        rule = tuple(jax.lax.dynamic_index_in_dim(t, i, keepdims=False) for t in tables)
        hd, mu = _segment_hessian(
            z, GROUP_ORDER, rule=rule, entries=entries, ends=ends, data_only=True
        )
        return acc[0] + hd, acc[1] + mu

    zero = (
        jnp.zeros((z.shape[0], SEGMENT, SEGMENT), z.dtype),
        jnp.zeros((2, z.shape[0], 6), z.dtype),
    )
    hd, mu = jax.lax.fori_loop(jnp.where(careful, 1, 0), jnp.where(careful, 3, 1), group, zero)
    return _hessian_to_unknowns(z, ends, hd, mu)


@jax.custom_batching.custom_vmap
def _grouped_hessians(z: Array, careful: Array) -> Array:
    """`_group_loop` in pieces of at most `CHUNK` segments, or of at most `CHUNK / 2`
    where there are at most `CHUNK`; under `jax.vmap`, on the members' segments as one
    list, in pieces of at most `CHUNK`.

    Measured against the loop-free 8-node Hessian (`careful=False`) in whole fits, which
    never take the careful one (medians of alternating runs in one process): in one
    piece of 513-1024 segments the loop made them slower, 1000 keys 58.6-68.3 against
    48.6-58.8 ms (on one core as on two; cause not found), in two pieces 1.03-1.07x
    (median ratios of 25 rounds; 100 keys 1.00x, 10^4 keys 0.98x). Under `jax.vmap`
    the 1000 x 20 batch (chunks of ~1007 segments, `_solve_members`) took 1.05x the
    time with the loop batched over the members, 1.00x on their segments as one list
    of ~1007, and 1.15x in pieces of at most 512 (median ratios of 15 rounds); sharded
    over two CPU devices, 0.94x.
    """
    rows = z.shape[0]
    return _map_in_chunks(
        lambda zc: _group_loop(zc, careful), z, CHUNK if rows > CHUNK else CHUNK // 2
    )


@_grouped_hessians.def_vmap
def _grouped_hessians_rule(axis_size, in_batched, z, careful):
    # Pieces of whole segment ranges across the members (the Hessians are per segment):
    # a batch sharded over devices along its members stays so, unpadded. One decision
    # for all members, as `BlockNewton` makes it (`_any_member`).
    z_batched, careful_batched = in_batched
    if careful_batched:
        careful = jnp.any(careful)
    if not z_batched:
        z = jnp.broadcast_to(z, (axis_size, *z.shape))
    members = z.shape[0]

    def piece(zc):  # (segments of the piece, members, _Z_SIZE)
        # rows member by member: a members' axis sharded in blocks stays so (with the
        # segments outermost, XLA gathered it)
        zm = jnp.swapaxes(zc, 0, 1)
        out = _group_loop(zm.reshape(members * zm.shape[1], -1), careful)
        return jnp.swapaxes(out.reshape(*zm.shape[:2], SEGMENT, SEGMENT), 0, 1)

    out = _map_in_chunks(piece, jnp.swapaxes(z, 0, 1), max(1, CHUNK // members))
    return jnp.swapaxes(out, 0, 1), True


def _free_weight(problem: _Problem) -> Array:
    # in y = x / scale: rows and columns weighted by the scale of the free unknowns
    return (~problem.mask).astype(problem.scale.dtype) * problem.scale


def _key_gradient(gz: Array, shape: tuple[int, int]) -> Array:
    """Per-segment gradients in their unknowns `(n-1, SEGMENT)` summed per key `(n, BLOCK)`."""
    out = jnp.zeros(shape, gz.dtype).at[:-1].add(gz[:, _Z_LEFT])
    return out.at[1:, :6].add(gz[:, _Z_RIGHT])


def _key_hessian(hess: Array, weight: Array, mask: Array) -> tuple[Array, Array, Array]:
    """Per-segment Hessians `(n-1, SEGMENT, SEGMENT)` as key blocks `(diag, lower, upper)`,
    `(n, b, b)`.

    `W H W + diag(mask)` with `W = diag(weight)`: `weight` is zero at the pinned
    (masked) unknowns, which are decoupled with unit curvature.
    """
    b = weight.shape[1]
    hll = hess[:, _Z_LEFT, _Z_LEFT]
    hlr = jnp.pad(hess[:, _Z_LEFT, _Z_RIGHT], ((0, 0), (0, 0), (0, b - 6)))
    hrr = jnp.pad(hess[:, _Z_RIGHT, _Z_RIGHT], ((0, 0), (0, b - 6), (0, b - 6)))
    return _pinned_blocks(hll, hlr, hrr, weight, mask)


def _pinned_blocks(hll, hlr, hrr, weight, mask) -> tuple[Array, Array, Array]:
    """Per-segment blocks `(n-1, b, b)` in its left and right node's unknowns (`hll`,
    `hlr`, `hrr`) summed into the block-tridiagonal `(diag, lower, upper)` `(n, b, b)`, as
    `W H W + diag(mask)`, `W = diag(weight)` (`(n, b)`, zero at the pinned unknowns:
    decoupled, unit curvature)."""
    # per-segment blocks to key blocks: a zero block after the last segment (the left
    # nodes') or before the first (the right nodes')
    after, before = ((0, 1), (0, 0), (0, 0)), ((1, 0), (0, 0), (0, 0))
    diag = jnp.pad(hll, after) + jnp.pad(hrr, before)
    upper = jnp.pad(hlr, after)
    lower = jnp.pad(jnp.swapaxes(hlr, -1, -2), before)
    w = weight[:, :, None]
    eye = jnp.eye(weight.shape[1], dtype=diag.dtype)
    diag = diag * w * weight[:, None, :] + mask.astype(diag.dtype)[:, :, None] * eye
    upper = upper * w * jnp.roll(weight, -1, axis=0)[:, None, :]
    lower = lower * w * jnp.roll(weight, 1, axis=0)[:, None, :]
    return diag, lower, upper


def _objective(y, problem: _Problem):
    return problem.scaled_objective(y)


def _gradient(y, problem: _Problem):
    return jax.grad(problem.scaled_objective)(y)


def _residuals(y, problem: _Problem):
    return problem.scaled_residuals(y)


def _segment_inputs(x: Array, deltas: Array, h: Array) -> Array:
    return jnp.concatenate([x[:-1], x[1:, :6], deltas, h[:, None]], axis=-1)


@jax.custom_jvp
def _implicit(x: Array, times: Array, keys: Array, mask: Array, fixed: Array, around) -> Array:
    """The identity on the solution `x`, carrying its derivative w.r.t. `times, keys, fixed`
    (`around`: the segments wound once more around S^3, `_wound_deltas`).

    At the optimum `g(x, theta) = grad_x J = 0`, so `dx = -H^-1 (dg/dtheta) dtheta`.
    `H` (block tridiagonal) is assembled from the closed-form `(SEGMENT, SEGMENT)` Hessians of
    the per-segment energies in their unknowns (`_segment_hessian`) and solved by
    block Thomas; `(dg/dtheta) dtheta`, in the segment inputs `z = (x_i, x_i+1[:6],
    delta_i, h_i)`, is the Hessian on the pinned unknowns' part and, along `(delta_i,
    h_i)`, the derivative of `_segment_gradient`'s steps (`_input_tangent`), which
    shares the node curvatures of the Hessian. Both came from `jax.hessian` of the
    segment energies `(22, 22)` before; measured in alternating processes (2-core
    CPU), a jitted gradient through the fit of 8 keys (with `compiler_options()`)
    compiled in 15.5-17.0 s against 18.8-19.5 s and ran in 2.2 against 4.7-6.3 ms (500
    keys: 96 against 205 ms), an eager `jax.grad` took 25.6-26.9 s against 28.1-33.3 s
    on its first call; the gradients agree to 14 digits. Then a jvp of
    `_segment_gradient` along `dz` took the tangent: a gradient through the fit of a
    sample and `energy` traced and compiled in 11.5-12.7 s with `_input_tangent`
    against 12.6-14.9 s (three alternating pairs of processes each at 8 and 500 keys;
    StableHLO 15.9k against 17.0k lines) and ran as fast (500 keys: 41-59 against
    44-55 ms); the gradients agree to 7e-17 (relative to their largest). Rejected:
    `optimistix.ImplicitAdjoint` on
    the whole residual function (probing Hessian-vector products of the complete
    problem), which gives the same numbers but took ~40 s to compile a gradient
    through the fit (measured: 8 keys, 2 CPU cores) against ~10 s here, and reverse
    mode through it materialised the probing for every output.
    """
    return x


@_implicit.defjvp
def _implicit_jvp(primals, tangents):
    x, times, keys, mask, fixed, around = primals
    _, dtimes, dkeys, _, dfixed, _ = tangents
    free = (~mask).astype(x.dtype)
    xe = jnp.where(mask, fixed, x)

    deltas, ddeltas = jax.jvp(lambda k: _wound_deltas(k, around), (keys,), (dkeys,))
    h, dh = jnp.diff(times), jnp.diff(dtimes)
    z = _segment_inputs(xe, deltas, h)
    dxe = jnp.where(mask, dfixed, 0.0)
    dz = _segment_inputs(dxe, ddeltas, dh)
    # H (n-1, SEGMENT, SEGMENT) in the unknowns, and d(grad_u E_s) along the other inputs
    hess, dgz = _segment_hessian(z, QUAD_ORDER, dz[:, SEGMENT:])
    # ... and along the pinned unknowns (clamped ends), by the Hessian
    dgz = dgz + jnp.einsum("sij,sj->si", hess, dz[:, :SEGMENT])
    dg = free * _key_gradient(dgz, x.shape) - dxe
    # H = F H_eff F + diag(mask), F = diag(free): masked unknowns are pinned.
    dx = -block_thomas(*_key_hessian(hess, free, mask), dg, local=BUBBLES)
    return x, dx


class _NoResults:
    """How `MinimalAcceleration.__repr__` shows the result of a batch of no fits."""

    def __init__(self, result, shape: tuple[int, ...]):
        kind = getattr(result, "_enumeration", type(result))
        self.text = f"{kind.__module__}.{kind.__qualname__}<none: shape {shape}>"

    def __repr__(self) -> str:
        return self.text


class MinimalAcceleration(AbstractCurve):
    """The interpolating curve of least angular acceleration; see `fit_minimal_acceleration`.

    **Fields:** `times`, `keys` (signs continuous along the curve: after an interval
    turned the other way round, `turns = -1`, the keys' signs flip); `bases` `(n-1, 4)`:
    each segment's chart, the midpoint `q_i Exp(delta_i / 2)` of its key step `delta_i =
    Log(q_i^-1 q_i+1)` (turned where `turns` asks); `coefficients`
    `(n-1, 9, 3)`: `r(u)` per segment in that chart, `q = bases_i Exp(r(u))` (rotation
    vector, power basis, `r(0) = -delta_i / 2`, `r(1) = delta_i / 2`); `velocities`,
    `accelerations` `(n, 3)`: body angular velocity and acceleration at the keys;
    `result`: an `optimistix.RESULTS`; `stats`: the solver's statistics (e.g.
    `num_steps`). A fit with `pieces=m > 1` holds its knots as keys: `times`, `keys` and
    the rest have a row per key and knot (every `m`-th a key); its `result` and `stats`
    are the joint solve's over keys and knots, and `stats` adds `num_start_steps`, the
    steps of the fit it starts from.
    """

    times: Float[Array, " n"]
    keys: Float[Array, "n 4"]
    bases: Float[Array, "n-1 4"]
    coefficients: Float[Array, "n-1 deg 3"]
    velocities: Float[Array, "n 3"]
    accelerations: Float[Array, "n 3"]
    result: optx.RESULTS
    stats: dict[str, Any]

    def _segment(self, i, u):
        r, _, _ = _poly(self.coefficients[i], u)
        return _mul(self.bases[i], _exp_rv(r))

    def __repr__(self) -> str:
        # equinox prints a batch of `RESULTS` by mapping each entry to its message with
        # `np.vectorize`, which raises on a batch of none (`jax.vmap` over no key
        # sets): such a batch's result is shown by its shape instead.
        value = getattr(self.result, "_value", None)
        if isinstance(value, np.ndarray | jax.Array) and 0 in np.shape(value):
            shown = eqx.tree_at(lambda c: c.result, self, _NoResults(self.result, np.shape(value)))
            return eqx.tree_pformat(shown)
        return super().__repr__()

    def _body_rates(self, t: Array) -> tuple[Array, Array, Array]:
        """`q`, body `omega` and `omega'` at `t` in closed form (`_so3.body_rates`).

        `q = bases_i Exp(r(u))` has the body rates of `Exp(r)`: `omega = J_r(r) r'`.
        Outside the time range the curve holds its end orientation: zero rates.
        """
        i, u = self._locate(t)
        h = (self.times[i + 1] - self.times[i])[..., None]
        r, dr, ddr = _poly(self.coefficients[i], u)
        omega, alpha = body_rates(r, dr / h, ddr / (h * h))
        inside = ((t >= self.times[0]) & (t <= self.times[-1]))[..., None]
        zero = jnp.zeros_like(omega)
        q = _mul(self.bases[i], _exp_rv(r))
        return q, jnp.where(inside, omega, zero), jnp.where(inside, alpha, zero)

    # Closed forms rather than the base class's `jax.jvp` through `q(t)` (equal to
    # rounding): one evaluation instead of a second-order jvp, and the
    # Euler-Lagrange residual needs two nested jvps instead of four. Compiled (the
    # module-level functions below; `t` is made an array first, so that Python
    # floats do not become static arguments): on 2001 samples of 8 keys, eager
    # 2.1 s (velocity) and 1.7 s (energy), compiled 0.7 s each, in a fresh process.
    # (For the closed-form curves compiling their second-order jvp is the slower
    # choice: Catmull-Rom's energy 18 s against 0.4 s eager.)
    def angular_velocity(self, t: ArrayLike, frame: str = "world") -> Float[Array, "... 3"]:
        _check_frame(frame)
        t = jnp.asarray(t, self.times.dtype)
        return each_member(self, lambda c: _rate(c, t, frame, 1))

    def angular_acceleration(self, t: ArrayLike, frame: str = "world") -> Float[Array, "... 3"]:
        _check_frame(frame)
        t = jnp.asarray(t, self.times.dtype)
        return each_member(self, lambda c: _rate(c, t, frame, 2))

    def _energy(self, order: int) -> Array:
        return _segment_energy(self, order)

    def chart_angles(self) -> Float[Array, "... n-1"]:
        """Per interval, the largest angle `max_u |r(u)|` (rad) by which the curve turns
        away from the middle of its key step (`bases`, the interval's chart), sampled
        at 33 evenly spaced points of each interval.

        A check that one chart per interval can follow the curve: past `pi` the
        curve spins around between its keys, and its one polynomial `r(u)` runs into
        the part of the chart that `Exp` folds back (`|r| = 2 pi`), where the fit's
        quadrature and its Hessians lose accuracy and the fit can stop far above the
        optimum; `fit_minimal_acceleration(..., pieces=4)` follows such curves. An
        eager fit warns where an interval passes `pi`. Measured (`J` against the fit
        in 4 pieces): walks of 12 keys at unit intervals and 60-175 degree steps,
        0.52-1.53 rad, the same `J`; 8 random rotations at unit intervals but one
        interval `1/s` long, 1.47 and 2.1 rad at `s = 3, 10` (the same `J` to 1e-5),
        4.72 rad at `s = 30` (`J` 2.1x) and 109 rad at `s = 300` (20x); the README's
        long-interval walk, 2.0 rad at 135 degrees (3e-5 above) and 4.0-4.3 rad at
        150-175 degrees (30-93% above). For a batch of curves, `batch + (n-1,)`.
        """
        return each_member(self, lambda c: _chart_angles(c.coefficients))

    def euler_lagrange_residual(self, t: ArrayLike) -> Float[Array, "... 3"]:
        """`omega''' + omega x omega''` (body frame) at `t`: zero on the exact optimum.

        The optimum satisfies `d/dt (omega'' + omega x omega') = 0` inside every
        segment (Noakes' Lie quadratic); the size of this residual, relative to
        `max |omega'| / h^2`, measures how far the polynomial representation is
        from the true Riemannian cubic.
        """
        t = jnp.asarray(t, self.times.dtype)
        return each_member(self, lambda c: _euler_lagrange(c, t))


# The chart angle past which an eager fit warns (`MinimalAcceleration.chart_angles`),
# and how its warning starts.
_SPIN_ANGLE = math.pi
_SPINS = "The fitted curve turns"
_CHART_SAMPLES = 33  # u = 0, 1/32, ..., 1


# A plain `jax.jit` of the coefficients alone, `r(u)` as one product with the powers of
# the samples: 0.06 / 0.5 / 4 ms a call at 10 / 1000 / 10^4 keys, where the eager fits
# of the README's table took 2.8 / 36.6 / 441 ms (60-degree walks; whole eager fits of
# random rotations with and without the check, alternating, at 17 samples: 1.002x at
# 10 keys, 1.003x at 1000, within the noise). Horner's rule (`_poly`) took 0.04 / 3.7 /
# 15 ms, and `equinox.filter_jit` of the whole curve (its leaves and statics sorted
# each call) 0.32 ms at 10 keys.
@jax.jit
def _chart_angles(coefficients: Array) -> Array:
    u = jnp.linspace(0.0, 1.0, _CHART_SAMPLES, dtype=coefficients.dtype)
    powers = u[:, None] ** jnp.arange(coefficients.shape[-2], dtype=u.dtype)
    r = jnp.einsum("sk,nkd->nsd", powers, coefficients)  # (n-1, samples, 3)
    return jnp.sqrt(jnp.max(jnp.sum(r * r, axis=-1), axis=-1))


def _warn_if_spinning(curve: MinimalAcceleration) -> None:
    """An eager fit of one key set in one chart per interval: a warning where the curve
    turns past `_SPIN_ANGLE` from an interval's chart (`chart_angles`). Not inside
    transformations (the values are not known there) nor for batches."""
    c = curve.coefficients
    if isinstance(c, jax.core.Tracer) or c.ndim != 3 or c.shape[0] == 0:
        return
    angles = np.asarray(_chart_angles(c))
    i = int(np.argmax(angles))
    if not angles[i] > _SPIN_ANGLE:  # (NaN: an unsolved fit's own report stands)
        return
    t0, t1 = np.asarray(curve.times)[i : i + 2]
    warnings.warn(
        f"{_SPINS} {angles[i]:.3g} rad from the middle of its key step on "
        f"interval {i} (t = {t0:.6g} to {t1:.6g}), past pi: it spins around between those "
        "keys (a large key step beside a much shorter or longer interval), which one "
        "chart per interval cannot follow, and its J may be far above the optimum. "
        "`pieces=4` follows such curves; `curve.chart_angles()` gives every interval's "
        "angle.",
        RuntimeWarning,
        stacklevel=3,
    )


@eqx.filter_jit
def _rate(curve: MinimalAcceleration, t: Array, frame: str, order: int) -> Array:
    # world: d/dt (R omega_b) = R (omega_b x omega_b + omega_b') = R omega_b'
    q, omega, alpha = curve._body_rates(t)
    w = omega if order == 1 else alpha
    return rotate(q, w) if frame == "world" else w


@compiled
def _segment_energy(curve: MinimalAcceleration, order: int) -> Array:
    """`energy`: the acceleration of each segment's `r(u)` at its own nodes.

    The same quadrature as sampling `angular_acceleration` at `t_i + h_i u_g`, equal
    to rounding, without the segment search and the gathers of each sample's
    coefficients (whose derivatives are scatters). Measured (2-core CPU, float64): a
    jitted gradient through the fit of a sample and `energy` (8 keys, with
    `compiler_options()`, the implicit derivative's mixed term then a jvp) took
    13.3-13.9 s to trace and compile against 14.6-15.8 s (three alternating pairs of
    processes); an eager `energy` of 20 / 1000 keys 0.20 /
    2.4 ms against 2.0 / 7.9 ms, its first call 0.43 / 0.51 s against 0.97 / 1.55 s.
    """
    x, w = gauss_legendre(order, curve.times.dtype)
    h = jnp.diff(curve.times)[:, None]
    r, dr, ddr = _poly(curve.coefficients[:, None], x[None, :])  # (n-1, order, 3)
    alpha = body_rates(r, dr / h[..., None], ddr / (h * h)[..., None])[1]
    return jnp.sum(h * w * jnp.sum(alpha * alpha, axis=-1))


# Compiled: its derivative tower dispatched op by op took 5.9 s on 501 samples of
# 8 keys (eager, 2-core CPU), compiled 2.6 s and then ~1 ms.
@eqx.filter_jit
def _euler_lagrange(curve: MinimalAcceleration, t: Array) -> Array:
    ones = jnp.ones_like(t)

    def dw(s):
        return curve._body_rates(s)[2]

    def ddw(s):
        return jax.jvp(dw, (s,), (ones,))[1]

    omega = curve._body_rates(t)[1]
    d2, d3 = jax.jvp(ddw, (t,), (ones,))
    return d3 + jnp.cross(omega, d2)


def _end_velocity(v, name: str, dtype) -> Array:
    """A world-frame end velocity `(3,)` checked for shape; zeros for a free end."""
    if v is None:
        return np.zeros((3,), dtype)  # NumPy: nothing to dispatch in an eager call
    v = as_float(v, name).astype(dtype)
    if v.shape != (3,):
        raise ValueError(f"`{name}` must have shape (3,), got shape {tuple(v.shape)}.")
    return v


def default_solver(dtype) -> BlockNewton:
    """The solver `fit_minimal_acceleration` uses for keys of `dtype`.

    `BlockNewton`: damped Newton steps on the block-tridiagonal Hessian of `J`
    (`_segment_hessian`), each an O(n) block Thomas solve, in a Levenberg-Marquardt
    trust region, and chord steps that keep the last Hessian and its factorisation
    while the gradient contracts by at least half per step (`reuse=0.5`, where
    `BlockNewton`'s own default is ten-fold; its docstring has the measurements: large-step
    fits in 0.65-0.81x the time, the same at 10-90 degrees); `careful=True`: a solve's first
    Hessian takes 7 nodes, and from its second on (or from its first rejected or poorly
    predicted step) the energy's 12, where `careful=False` takes 8 throughout
    (`BlockNewton`'s docstring: more of the solves with large key steps beside much
    shorter or longer intervals converge, and ordinary ones, which take one Hessian,
    run faster); `relax=True`: its chord steps accelerated by Anderson's method of depth
    1 (`BlockNewton`'s docstring: fewer steps for the slower solves, one more of 32 hard
    sets converged). Build your own to change tolerances (`fit_minimal_acceleration`
    supplies its `hessian`), as `BlockNewton(rtol=..., atol=..., careful=True,
    relax=True, reuse=0.5)` to keep the rest of the default.
    """
    # Measured on walks of 10, 100 and 1000 keys with 10, 60, 150 and 175 degree
    # steps (12 key sets, tolerance 1e-8, steps including the first evaluation):
    # - optimistix.LevenbergMarquardt (Gauss-Newton, colored probing of J^T J): 775
    #   steps in all, 12-19 at 10-60 degrees, 183 and 256 (not converged) at 175.
    # - the same with the first damping 1e-3 and rounding-level ties accepted: 468,
    #   7-11 at 10-60 degrees, 116-175 at 175, where Gauss-Newton converges
    #   linearly (rate ~0.7: the curvature term it drops is large).
    # - BlockNewton: 127, 5 at 10-60 degrees, 12-29 at 175; J equal to 13 digits.
    # - BlockNewton from the flat cubic spline (the numbers above started from Catmull-Rom
    #   tangents) and stopping on the Newton step: 82, 4 at 10-60 degrees, 7-17 at
    #   175; J equal to 13 digits.
    # - with the Hessian at 8 nodes: 91 (the same 4 at 10-60 degrees); with chord
    #   steps (`reuse=0.1`, no Hessian after a rejected step): 116 steps with 46
    #   Hessians, 5-7 steps with one Hessian at 10-60 degrees; J equal to 13 digits.
    #   1000 keys at 60 degrees: 69-92 ms against 147-188 (two benchmark runs).
    # A Newton step costs ~1.8x a Gauss-Newton one (the Hessian's second-order part,
    # `_node_alpha_hessian`); fits of 1000 keys at 60 degrees 343 ms (LM, 11 steps)
    # against ~290 ms (5 steps), a vmapped 1000 x 20 keys 7.3 s against 6.4 s.
    # Rejected earlier: undamped Newton, which diverged from the Catmull-Rom start at
    # 150-degree steps (J grew to 3e17).
    # Tolerances on the step and the energy change: J converges quadratically, and
    # at 1e-8 it is at machine precision and the unknowns within ~1e-8 of the limit.
    tol = 1e-8 if dtype == jnp.float64 else 1e-4
    return BlockNewton(
        rtol=tol, atol=tol, hessian=_newton_hessian, careful=True, relax=True, reuse=0.5
    )


def fit_minimal_acceleration(
    times: ArrayLike,
    keys: ArrayLike,
    *,
    start_velocity: ArrayLike | None = None,
    end_velocity: ArrayLike | None = None,
    solver: Any = None,
    max_steps: int | None = 256,
    throw: bool = True,
    pieces: int = 1,
    turns: ArrayLike | None = None,
) -> MinimalAcceleration:
    """Fit the interpolating rotation curve of least angular acceleration.

    Minimises `J = integral |omega'|^2 dt` over C2 curves through every key
    (Barr, Currin, Gabriel & Hughes, SIGGRAPH 92; Ramamoorthi & Barr, SIGGRAPH
    97); see the module docstring for the representation and the solver.

    **Arguments:**

    - `times`: `(n,)` strictly increasing key times, `n >= 2`.
    - `keys`: `(n, 4)` key rotations (scalar first); signs and norms do not matter.
    - `start_velocity`, `end_velocity`: optional world-frame angular velocities
      (rad/s, `(3,)`) to clamp the ends to; a free end is "natural"
      (zero angular acceleration).
    - `solver`: `None` (`default_solver`: `BlockNewton(..., careful=True, relax=True,
      reuse=0.5)`), any optimistix root finder (applied to `grad J`), minimiser (to
      `J`) or least-squares solver (to the residuals whose squares sum to `J`); or a jaxopt
      solver instance built with `fun=None` / `residual_fun=None` (e.g.
      `jaxopt.LBFGS(fun=None)`, `jaxopt.LevenbergMarquardt(residual_fun=None)`),
      which quatjax fills in.
    - `max_steps`: the solver's iteration limit, a non-negative integer (0: the warm
      start, reported unsolved), or `None` for none (optimistix solvers only).
    - `throw`: raise if the solve does not converge (also under `jit`); with
      `False`, inspect `curve.result`.
    - `pieces`: a positive integer, the polynomial pieces (charts) per key interval.
      With `m > 1` each interval is cut evenly at `m - 1` knots whose rotations are
      unknowns too (`_pieces`), and the curve is C2 and of least `J` through keys and
      knots alike: for key sets on which the curve spins once around between keys
      (a long interval beside short ones at large steps), where one chart per
      interval stops far above the optimum (README: Status); an eager fit in one chart
      per interval warns where its curve spins around (`MinimalAcceleration.chart_angles`
      past pi). The curve's `times` and `keys` then hold the knots too (every `m`-th
      row a key). The fit's unknowns and the knots' rotations are solved together by
      damped Newton steps on their block-tridiagonal Hessian (`_pieces`: O(n) per
      step, 2-15 steps from the fit through keys and knots), started by two fits
      (`solver`, `max_steps`, which also limits the joint solve): with 4 pieces 5-10
      times the time of the default on 6 keys, 16 at 100 and 32 at 1000; a first call
      takes ~35 s, and a gradient through it 72 s to compile (no threads or windows,
      as the default has).
    - `turns`: optional `(n-1,)` integers in `{-2, -1, 0}`, one per key interval: the
      way round on interval `i`, as the step `d_i + 2 pi k_i d_i / |d_i|` of its chart
      from the shorter key step `d_i = Log(q_i^-1 q_i+1)` (`|d_i| <= pi`): 0 (the
      default) the shorter way, -1 the other way round (through `2 pi - |d_i|`
      against `d_i`), -2 once around S^3 the other way (`4 pi - |d_i|` against
      `d_i`); a turned interval needs a key step of at least 0.1 rad, whose axis it
      takes. `J` is not convex in the way round, and the fit finds the optimum of the
      winding it starts from (its chart's and its start's; not a constraint): on a
      long interval beside short ones at large steps, another way round can have far
      lower `J` (README: Status). With `pieces=4` the joint solve starts from the
      turned fit and reaches the optimum of its winding; one chart turned by -2 (its
      rotation vector up to `2 pi - |d_i| / 2`) stays some percent above it.

    Under `jax.vmap` (many key sets of one length; a batch of none gives a batch of no
    curves) the members' solves run together;
    on CPU, batches of more than ~1024 segments in all run in chunks of about that
    many, which keeps the solver's work in the cache, and under one eager `jax.vmap`
    batches of at least ~2048 segments run in equal parts, one thread per core
    (XLA's CPU code runs a fit on one core; the environment variable
    `QUATJAX_FIT_THREADS` caps the threads, 1 for none). Likewise one eager fit of
    at least 513 keys with the default solver runs in overlapping windows of the keys,
    one thread per core, glued where the windows agree to rounding (`_in_parts`).

    An eager call (or one under eager `jax.vmap`s) runs one compiled program, cached
    by shapes, dtypes and options, and compiled with `compiler_options()` (on CPU:
    ~40% less compile time); its checks are raised after it returns, so it has no
    host callbacks and JAX's persistent compilation cache, where you enable one,
    keeps it for later processes. Under your own `jax.jit` the fit compiles as part
    of your program: pass `compiler_options=quatjax.splines.compiler_options()`
    there for the same gain.

    **Returns:** a `MinimalAcceleration` curve.
    """
    # Everything after the trace-time checks runs as one compiled program, cached by
    # shapes, dtypes and options (natural and clamped ends share it: the end
    # conditions are data). Called eagerly, the fit compiled inside optimistix and
    # dispatched the rest op by op: a first call on 8 keys took 10.5 s, now 6.5 s,
    # and a clamped call after a natural one 0.97 s, now a cache hit.
    times, keys = as_float(times, "times"), as_float(keys, "keys")
    dtype = keys.dtype  # the curve's dtype (`check_times_keys` casts times to it)
    if max_steps is None and _is_jaxopt(solver):
        raise ValueError(
            "`max_steps=None` (no limit) serves optimistix solvers; jaxopt's need a limit."
        )
    if max_steps is not None:
        max_steps = check_count(max_steps, "max_steps", 0, " or `None` (no limit)")
    clamp = (start_velocity is not None, end_velocity is not None)
    v0 = _end_velocity(start_velocity, "start_velocity", dtype)
    v1 = _end_velocity(end_velocity, "end_velocity", dtype)
    n = keys.shape[0] if keys.ndim == 2 else 0
    mask = _end_mask(max(n, 2), clamp)
    pieces = check_count(pieces, "pieces", 1)
    turns = _turns_argument(turns, max(n, 2), dtype)
    if _is_jaxopt(solver):
        solver = _ByFields(solver)
    alone = _compiled_on_its_own()
    if pieces > 1:
        masks = (mask, _end_mask(max(pieces * (n - 1) + 1, 2), clamp))
        args = (times, keys, masks, v0, v1, turns, solver, max_steps, pieces)
        if alone:
            return _top_level_pieces(jax.default_backend())(*args, throw)
        curve = _fit_in_pieces(*args)
        unsolved = curve.result != optx.RESULTS.successful
        # (the result is the joint solve's, a `BlockNewton` of its own: `_pieces`)
        return _thrown(curve, unsolved, None, max_steps) if throw else curve
    args = (times, keys, mask, v0, v1, turns, solver, max_steps, throw)
    if not alone:
        return _fit(*args)
    curve = _top_level_fit(jax.default_backend())(*args)
    _warn_if_spinning(curve)
    return curve


def _turns_argument(turns, n: int, dtype):
    """`turns` `(n-1,)` in `dtype` (zeros for `None`), checked for shape; its values
    are checked with the other inputs (`_turns_valid`)."""
    if turns is None:
        return np.zeros((n - 1,), dtype)  # NumPy: nothing to dispatch in an eager call
    turns = as_float(turns, "turns").astype(dtype)
    if turns.shape != (n - 1,):
        raise ValueError(
            f"`turns` must have shape ({n - 1},), one entry per key interval, got shape "
            f"{tuple(turns.shape)}."
        )
    return turns


def _end_mask(n: int, clamp: tuple[bool, bool] = (False, False)) -> np.ndarray:
    """Which of the `(n, BLOCK)` unknowns are pinned: the last key's bubbles (it has no
    segment after it), and at each end `alpha = 0` (natural) or `omega` (`clamp`)."""
    mask = np.zeros((n, BLOCK), bool)
    mask[-1, 6:] = True
    for row, clamped in ((0, clamp[0]), (-1, clamp[1])):
        mask[row, slice(0, 3) if clamped else slice(3, 6)] = True
    return mask


@functools.cache
def _top_level_fit(backend: str):
    """The fit as one program compiled with `compiler_options(backend)`, its run-time
    checks raised after it returns (`_deferred_fit`); under one eager `jax.vmap` on CPU,
    large batches split over the cores (`_on_cores`)."""
    options = compiler_options(backend)
    program = jit_with_options(_deferred_fit, options)
    in_axes = (0, 0, None, 0, 0, 0, None, None)
    batched = jit_with_options(eqx.filter_vmap(_deferred_fit, in_axes=in_axes), options)

    def fit(times, keys, mask, v0, v1, turns, solver, max_steps: int, throw: bool):
        data = (times, keys, v0, v1, turns)
        out = _on_cores(program, batched, data, (mask, solver, max_steps))
        return _raised(*out, data, solver, max_steps, throw)

    fit.program, fit.compiler_options = program, options
    return fit


@functools.cache
def _top_level_pieces(backend: str):
    """The fit in pieces as one program compiled with `compiler_options(backend)`, its
    run-time checks raised after it returns (`_deferred_pieces`), as `_top_level_fit`
    does for the plain fit: without host callbacks, JAX's persistent compilation cache
    finds its program again in a new process (a new process's first fit of 6 keys in 4
    pieces took 12.8-15.3 s from the cache against 33.8 s compiling, 2-core machine, the
    test run's compiler flags; most of the rest is the trace and lowering, ~8 s of
    process time, which no cache keeps)."""
    program = jit_with_options(_deferred_pieces, compiler_options(backend))

    def fit(times, keys, masks, v0, v1, turns, solver, max_steps, pieces: int, throw: bool):
        out = program(times, keys, masks, v0, v1, turns, solver, max_steps, pieces)
        # (the result is the joint solve's, a `BlockNewton` of its own: `_pieces`)
        return _raised(*out, (times, keys, v0, v1, turns), None, max_steps, throw)

    fit.program = program
    return fit


def _raised(curve, failed, index, unsolved, data: tuple, solver, max_steps, throw: bool):
    """The outputs of a deferred program (`_deferred_fit`, `_deferred_pieces`) on `data
    = (times, keys, v0, v1, turns)`: `curve`, with the checks the program made raised
    here by `equinox` (so that `EQX_ON_ERROR` applies as inside a program and a vmapped
    batch raises if any member failed), and where `throw`, an unsolved fit.

    Where nothing failed, a plain eager call only reads two flags: the eager
    `error_if`s took ~1 ms per call (a 10-key fit 2.9-3.1 ms with them, 1.9-2.0 ms
    without, and 1.8-1.9 ms with the checks inside the program)."""
    if _maybe(failed):
        messages = _failure_messages(failed, index, *data)
        curve = _branched_error_if(curve, failed, index, messages)
    return _thrown(curve, unsolved, solver, max_steps) if throw else curve


def _cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _fit_threads() -> int:
    """The most threads `_on_cores` uses: `QUATJAX_FIT_THREADS` where set (1: none),
    else one per core."""
    value = os.environ.get("QUATJAX_FIT_THREADS", "").strip()
    if not value:
        return _cores()
    try:
        threads = int(value)
    except ValueError:
        threads = 0
    if threads < 1:
        raise ValueError(
            f"`QUATJAX_FIT_THREADS` must be a positive integer (1: no threads), got {value!r}."
        )
    return threads


@functools.cache
def _pool(workers: int) -> concurrent.futures.ThreadPoolExecutor:
    return concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="quatjax-fit")


_SEEN: set = set()  # the batched programs `_on_cores` has run (compiled) once
_SEEN_LOCK = threading.Lock()


def _on_cores(program, batched, data: tuple, fixed: tuple):
    """`program(times, keys, mask, v0, v1, turns, solver, max_steps)` with `data =
    (times, keys, v0, v1, turns)` and `fixed` the rest; under one eager `jax.vmap` on CPU
    with at least `2 CHUNK` segments in all, the batch in equal parts on up to one thread
    per core (`QUATJAX_FIT_THREADS` caps the threads, 1 for none); one eager fit of at
    least `2 PART_SEGMENTS` segments, in overlapping windows of its keys likewise
    (`_in_parts`).

    XLA's CPU code runs a fit on one core (a 10^4-key fit and 1000 vmapped fits of 20
    keys took the same time under `taskset -c 0`), and two independent loops in one
    program do not run concurrently; two threads running one compiled program do. So
    under one eager `vmap` (whose batched values are concrete) each part runs `batched`
    (the fit under `eqx.filter_vmap`, one compiled program per part shape) in its own
    thread, and the results return to the `vmap` as its batched values. Inside a `jit`,
    nested `vmap`s or other transformations the fit stays one program. Each part
    decides its solver's Hessian evaluations for itself, so members agree with single
    fits to the solver's tolerance either way. 1000 fits of 20 keys on 2 cores:
    1.19-1.22 s against 1.84-1.88 s in one program. (`jax.custom_batching.custom_vmap`
    cannot serve: it traces its function, which nests the program's `jit` and its
    compiler options.)
    """
    times, keys, v0, v1, turns = data
    mask, solver, max_steps = fixed
    trace, arrays, workers = _eager_trace(), None, 0
    if trace is not None and jnp.ndim(keys) == 2:  # keys: one member's, (n, 4)
        size = trace.axis_data.size
        workers = min(_fit_threads(), size * max(1, jnp.shape(keys)[0] - 1) // CHUNK, size)
        if workers >= 2:  # the batch's values only where it is split
            arrays = _batched_values(trace, data)
    if arrays is None:
        parts = _parts_of_one_fit(trace, data, solver)
        if parts >= 2:
            return _in_parts(program, data, fixed, parts)
        return program(times, keys, mask, v0, v1, turns, solver, max_steps)
    from jax._src import core
    from jax._src.interpreters import batching

    with core.set_current_trace(trace.parent_trace):  # the parts run eagerly
        dynamic, static = _in_threads(batched, arrays, fixed, workers)
    dynamic = jax.tree_util.tree_map(lambda v: batching.BatchTracer(trace, v, 0), dynamic)
    return eqx.combine(dynamic, static)


def _in_threads(batched, arrays: list, fixed: tuple, workers: int):
    """`batched` on `workers` equal parts of `arrays` `(B, ...)`, each in its own thread:
    `(dynamic, static)`, the outputs' array leaves concatenated back in order and the
    rest (`stats["max_steps"]`, the result's type)."""
    mask, solver, max_steps = fixed
    total = arrays[0].shape[0]
    size = -(-total // workers)
    arrays = [_repeat_last(a, size * workers) for a in arrays]

    def one(i):
        t, k, v0, v1, turns = (a[i * size : (i + 1) * size] for a in arrays)
        # waited for in its thread: dispatched without waiting, the parts queue on the
        # device one after another (measured: no faster than one part)
        out = batched(t, k, mask, v0, v1, turns, solver, max_steps)
        return jax.block_until_ready(out)

    # The first call of a part shape compiles: alone, so that the threads do not each
    # compile the same program.
    key = (
        tuple(((size, *a.shape[1:]), a.dtype) for a in arrays),  # one part's
        mask.tobytes(),
        solver,
        max_steps,
    )
    outs = _run_in_threads(one, workers, key)
    parts = [eqx.partition(o, eqx.is_array) for o in outs]
    dynamic = jax.tree_util.tree_map(
        lambda *xs: jnp.concatenate(xs)[:total], *(p[0] for p in parts)
    )
    return dynamic, parts[0][1]


def _run_in_threads(one, count: int, key) -> list:
    """`[one(i) for i in range(count)]`, one thread each. The first call of a program
    (named by the hashable `key`) compiles: alone, so that the threads do not each
    compile the same program."""
    try:
        hash(key)
    except TypeError:  # a solver with unhashable fields: its first part always alone
        key = None
    with _SEEN_LOCK:
        outs = [one(0)] if key is None or key not in _SEEN else []
        _SEEN.add(key)
    return outs + list(_pool(count).map(one, range(len(outs), count)))


PART_SEGMENTS = 256  # fewest segments of its own per part of one long fit (`_in_parts`)
PART_OVERLAP = 32  # keys a part extends past each of its glue keys


def _parts_of_one_fit(trace, data: tuple, solver) -> int:
    """How many parts `_in_parts` splits an eager fit into (below 2: none):
    `min(threads, segments // PART_SEGMENTS)` for one fit called eagerly on CPU (no
    `vmap`: `trace` None and no traced input) with the default solver (whose
    tolerance the glue check assumes), its inputs on one device."""
    times, keys = data[:2]
    if trace is not None or solver is not None or jax.default_backend() != "cpu":
        return 0
    n = jnp.shape(keys)[0] if jnp.ndim(keys) == 2 else 0
    most = (n - 1) // PART_SEGMENTS
    if most < 2:
        return 0
    if jnp.shape(keys) != (n, 4) or jnp.shape(times) != (n,):
        # the one program's errors name the shapes (windows would name theirs, or fit
        # keys against the first times of a longer `times`)
        return 0
    for x in data:
        if isinstance(x, jax.core.Tracer):
            return 0  # under a transformation (an eager vmap of other arguments)
        if isinstance(x, jax.Array) and len(x.sharding.device_set) > 1:
            return 0
    return min(_fit_threads(), most)


def _part_layout(n: int, parts: int) -> tuple[int, list[int], list[int]]:
    """`(size, starts, glues)`: `parts` windows of `size` keys, the window `j` keys
    `starts[j]` to `starts[j] + size - 1`, the first at 0 and the last ending at key
    `n - 1`, and `glues[j]` (`parts - 1` of them) the key where window `j + 1` takes
    over from window `j`, at least `PART_OVERLAP` keys inside both windows."""
    segments = n - 1
    own = -(-(segments + (parts - 1) * (2 * PART_OVERLAP + 1)) // parts)  # segments per window
    size = own + 1
    starts = [round(j * (n - size) / (parts - 1)) for j in range(parts)]
    glues = [(starts[j + 1] + starts[j] + own) // 2 for j in range(parts - 1)]
    assert size <= n, (n, parts)  # `parts <= segments // PART_SEGMENTS`
    return size, starts, glues


def _in_parts(program, data: tuple, fixed: tuple, parts: int):
    """`program` (the eager fit) on one long key sequence in `parts` overlapping
    windows, one thread each, glued: `(curve, failed, index, unsolved)` as `program`
    gives them.

    The optimum's dependence on a distant end condition decays geometrically along the
    keys, like a cubic spline's (by ~0.23-0.27 per key, measured on walks of 2000 keys
    at 60-175 degrees and at intervals up to 10x apart: 1e-5 of max|omega'| 8 keys
    from a window's end, 1e-10 at 16, 1e-15 at 24). So each window is fitted with
    natural ends where it is cut (the true end conditions at the true ends), and the
    curve takes each key and segment from the window whose cut is farther, at least
    `PART_OVERLAP` keys away: glued curves equalled the fit in one program to 6e-16
    (relative, 60 degrees) and within the one-program solve's own tolerance at 150-175
    degrees (6e-9 to 6e-8, where the windows, smaller problems, took fewer steps:
    17 and 33 against 27, 78 and 143 against 186). The two windows' body rates at
    each glue key, which should agree, are checked (`_glued`); where they do not to the
    solver's tolerance, the fit runs again in one program.

    Measured on 2 cores against one program (`QUATJAX_FIT_THREADS=1`), alternating
    runs, medians of 7, at a moment when this machine ran fits ~2x slower than usual:
    walks at 60 degrees of 1000 keys 75 against 121 ms, of 10^4 keys 750 against 1095;
    of 2000 keys at 150 degrees with clamped ends 751 against 1297; earlier, without
    the glue, 600 keys 34 against 53 ms and 300 keys no gain (hence `PART_SEGMENTS`).
    Glued and one-program fits agreed to 4e-11 in the coefficients (the 150-degree
    walk; 1e-13 at 60 degrees) and equal keys (signs aligned across windows).
    """
    times, keys, v0, v1, turns = (np.asarray(a) for a in data)
    mask, solver, max_steps = fixed
    n = keys.shape[0]
    size, starts, glues = _part_layout(n, parts)
    rest = np.zeros_like(v0)

    def one(j):
        s, last = starts[j], j == parts - 1
        window = _end_mask(size)  # natural where cut; the true ends as the caller's
        window[0] = mask[0] if j == 0 else window[0]
        window[-1] = mask[-1] if last else window[-1]
        a, b = (v0 if j == 0 else rest), (v1 if last else rest)
        window_data = (times[s : s + size], keys[s : s + size], window, a, b)
        out = program(*window_data, turns[s : s + size - 1], solver, max_steps)
        return jax.block_until_ready(out)

    key = ("parts", size, times.dtype, keys.dtype, v0.dtype, v1.dtype, turns.dtype, max_steps)
    outs = _run_in_threads(one, parts, key)
    failed = [bool(o[1]) for o in outs]
    unsolved = [bool(o[3]) for o in outs]
    curve, agree = _glued([o[0] for o in outs], starts, glues, unsolved)
    if not (agree or any(failed) or any(unsolved)):
        return program(*data[:2], mask, *data[2:], solver, max_steps)
    # the first failed check in `_INPUT_CHECKS`' order, as one program reports it
    index = min((int(o[2]) for o, f in zip(outs, failed, strict=True) if f), default=0)
    return (
        curve,
        jnp.asarray(any(failed)),
        jnp.asarray(index, jnp.int32),
        jnp.asarray(any(unsolved)),
    )


def _glued(curves: list, starts: list[int], glues: list[int], unsolved: list[bool]):
    """The windows' curves (`_in_parts`) as one `MinimalAcceleration`, and whether
    neighbouring windows agree at their glue keys: body velocity and acceleration equal
    to the default solver's tolerance, relative to the curve's largest (`max|omega|`, and
    `max|omega'|` times the mean interval). The curve's result is the first unsolved
    window's, its `stats` the largest counts of any window."""
    n = starts[-1] + curves[-1].keys.shape[0]
    lo, hi = [0, *glues], [*glues, n]
    keys = [np.asarray(c.keys) for c in curves]
    bases = [np.asarray(c.bases) for c in curves]
    for j in range(1, len(curves)):  # each window's keys are sign-continuous on their own
        g = lo[j]
        if np.dot(keys[j - 1][g - starts[j - 1]], keys[j][g - starts[j]]) < 0:
            keys[j], bases[j] = -keys[j], -bases[j]

    def glue(parts, segments=False):
        end = [h - (segments and j == len(curves) - 1) for j, h in enumerate(hi)]
        return np.concatenate(
            [p[a - s : b - s] for p, a, b, s in zip(parts, lo, end, starts, strict=True)]
        )

    field = {
        name: [np.asarray(getattr(c, name)) for c in curves]
        for name in ("times", "velocities", "accelerations", "coefficients")
    }
    times = glue(field["times"])
    w, a = field["velocities"], field["accelerations"]
    velocities, accelerations = glue(w), glue(a)
    h = np.mean(np.diff(times))
    scale = max(np.max(np.abs(velocities)), h * np.max(np.abs(accelerations)))
    tol = default_solver(times.dtype).rtol * scale
    agree = all(
        np.max(np.abs(w[j][g - starts[j]] - w[j + 1][g - starts[j + 1]])) <= tol
        and h * np.max(np.abs(a[j][g - starts[j]] - a[j + 1][g - starts[j + 1]])) <= tol
        for j, g in enumerate(glues)
    )
    first = curves[unsolved.index(True) if any(unsolved) else 0]
    stats = {
        name: jnp.asarray(np.max([c.stats[name] for c in curves])) if eqx.is_array(v) else v
        for name, v in first.stats.items()
    }
    curve = MinimalAcceleration(
        jnp.asarray(times),
        jnp.asarray(glue(keys)),
        jnp.asarray(glue(bases, segments=True)),
        jnp.asarray(glue(field["coefficients"], segments=True)),
        jnp.asarray(velocities),
        jnp.asarray(accelerations),
        first.result,
        stats,
    )
    return curve, agree


_INPUT_CHECKS = (
    *input_checks(),  # `check_times_keys`': times, then keys
    "`start_velocity` must be finite.",
    "`end_velocity` must be finite.",
    "`turns` must hold integers in {-2, -1, 0}, and may turn only key steps of at least 0.1 rad.",
)
_JAXOPT_FAILED = "The jaxopt solver did not converge: the energy gradient is not zero."


def _deferred_fit(times, keys, mask, v0, v1, turns, solver, max_steps: int):
    """`_fit` with the input checks returned instead of raised, and the solve's result
    left to the caller: `(curve, failed, index, unsolved)`, `_INPUT_CHECKS[index]` the
    first failed check where `failed`, `unsolved` where the solve did not converge.
    `throw` is the caller's (`_thrown`), not the program's: eager fits with `throw=True`
    and `throw=False` share one compiled program (as a static argument, it had compiled
    the same program twice, ~5 s each at 10 keys).

    `equinox.error_if` raises through a host callback, whose address is part of the
    compiled program: JAX's persistent compilation cache (`jax_compilation_cache_dir`)
    then never finds the program again in a new process. Without callbacks, a first
    eager fit of 10 keys in a new process took 1.6-2.9 s from a warm cache (trace
    0.8-1 s, lowering 0.35-0.5 s, loading 0.4-0.6 s) against 4.5-6.8 s compiling, at
    several moments of a 2-core machine (`benchmarks/splines.py --only process`).
    """
    failed, index, (times, keys, v0, v1, turns) = _deferred_checks(times, keys, v0, v1, turns)
    curve = _solved(times, keys, mask, v0, v1, turns, solver, max_steps)
    unsolved = curve.result != optx.RESULTS.successful
    return curve, failed, index, unsolved


def _deferred_pieces(times, keys, masks, v0, v1, turns, solver, max_steps, pieces: int):
    """`_fit_in_pieces` with the input checks returned instead of raised, as
    `_deferred_fit`: `(curve, failed, index, unsolved)`."""
    from ._pieces import fit_in_pieces  # it builds on this module

    failed, index, (times, keys, v0, v1, turns) = _deferred_checks(times, keys, v0, v1, turns)
    curve = fit_in_pieces(times, unflip(keys), masks, v0, v1, turns, solver, max_steps, pieces)
    unsolved = curve.result != optx.RESULTS.successful
    return curve, failed, index, unsolved


def _deferred_checks(times, keys, v0, v1, turns):
    """The fit's input checks (`_checked_inputs`), returned instead of raised: `(failed,
    index, inputs)`, `_INPUT_CHECKS[index]` the first failed check where `failed`, and
    the inputs checked, or where any check failed, harmless ones (times `0, 1, ...`,
    identity keys, zero velocities and turns): the solve then runs on them (one step)
    and its result is not returned, where `error_if` would have stopped the program."""
    preds = []

    def check(x, pred, message):
        assert message == _INPUT_CHECKS[len(preds)], message  # the order of `_INPUT_CHECKS`
        preds.append(pred)
        return x

    times, keys, v0, v1, turns = _checked_inputs(times, keys, v0, v1, turns, check)
    preds = jnp.stack(preds)
    failed = jnp.any(preds)
    times = jnp.where(failed, jnp.arange(keys.shape[0], dtype=times.dtype), times)
    keys = jnp.where(failed, jnp.asarray([1.0, 0.0, 0.0, 0.0], keys.dtype), keys)
    v0, v1, turns = (jnp.where(failed, 0.0, v) for v in (v0, v1, turns))
    return failed, jnp.argmax(preds).astype(jnp.int32), (times, keys, v0, v1, turns)


def _failure_messages(failed, index, times, keys, v0, v1, turns) -> tuple[str, ...]:
    """`_INPUT_CHECKS`, the failed check naming the first entry that fails it wherever
    the values can be read: in an eager call, and under one eager `jax.vmap` (then in
    the first member that fails the check the batch reports, the largest `index` of
    its members, as `equinox.branched_error_if` picks it)."""
    values = (failed, index, times, keys, v0, v1, turns)
    if not any(isinstance(x, jax.core.Tracer) for x in values):
        return _where_inputs_fail(int(index), times, keys, v0, v1, turns)
    trace = _eager_trace(cpu_only=False)
    if trace is None or not isinstance(failed, jax.core.Tracer):
        return _INPUT_CHECKS  # inside other transformations: the plain messages
    # every eager vmapped fit comes here: read the flags alone (`_batched_values` of
    # them added 0.4-1.4 ms to a 6.2-6.6 ms eager vmapped fit of 8 x 6 keys)
    if not np.any(np.asarray(getattr(failed, "val", True))):
        return _INPUT_CHECKS
    flags = _batched_values(trace, values[:2])
    batched = _batched_values(trace, values[2:])
    if flags is None or batched is None:
        return _INPUT_CHECKS
    bad, checks = (np.asarray(v) for v in flags)
    check = int(checks[bad].max())
    member = int(np.flatnonzero(bad & (checks == check))[0])
    member_values = (np.asarray(v[member]) for v in batched)
    return _where_inputs_fail(check, *member_values, member=member)


def _where_inputs_fail(check: int, times, keys, v0, v1, turns, member=None) -> tuple[str, ...]:
    """`_INPUT_CHECKS` with the failed one, `check`, naming the first entry that fails
    it (`where_inputs_fail`; the velocity checks give the velocity, the turns' check the
    first bad turn and its key step), and the batch's `member` where given."""
    messages = list(_INPUT_CHECKS)
    keys_checks = len(input_checks())  # `check_times_keys`' come first
    if check < keys_checks:
        messages[check] = where_inputs_fail(check, times, keys, member=member)
    elif check < keys_checks + 2:
        name, v = (("start_velocity", v0), ("end_velocity", v1))[check - keys_checks]
        messages[check] = in_member(f"{messages[check][:-1]}: {name} = {_entry(v)}.", member)
    else:
        turns = np.asarray(turns)
        i = int(np.flatnonzero(~np.asarray(_turns_valid(keys, turns)))[0])
        d = np.asarray(_key_deltas(unflip(jnp.asarray(keys))))[i]
        step = float(np.sqrt(d @ d))
        where = f"turns[{i}] = {_entry(turns[i])} on the step of {step:.3g} rad from key {i}"
        messages[check] = in_member(f"{messages[check][:-1]}: {where}.", member)
    return tuple(messages)


def _maybe(flag: Array) -> bool:
    """Whether `flag` may be set: true, or batched (an eager `vmap`'s tracer)."""
    return isinstance(flag, jax.core.Tracer) or bool(flag)


def _checked_inputs(times, keys, v0, v1, turns, check):
    """The run-time checks of the fit's inputs, by `check(x, pred, message)`."""
    times, keys = check_times_keys(times, keys, check=check)
    v0 = check(v0, ~jnp.all(jnp.isfinite(v0)), _INPUT_CHECKS[3])
    v1 = check(v1, ~jnp.all(jnp.isfinite(v1)), _INPUT_CHECKS[4])
    turns = check(turns, ~jnp.all(_turns_valid(keys, turns)), _INPUT_CHECKS[5])
    return times, keys, v0, v1, turns


def _turns_valid(keys: Array, turns: Array) -> Array:
    """Per segment, whether its entry of `turns` can be fitted: one of `TURNS`, and
    where not 0, on a key step of at least `TURN_STEP` rad (whose axis the turn takes;
    the one chart of a step `d - 4 pi d / |d|` nears `|r| = 2 pi` as `|d|` nears 0)."""
    member = functools.reduce(jnp.logical_or, [turns == k for k in TURNS])
    d = _key_deltas(unflip(keys))
    step = jnp.sqrt(jnp.sum(d * d, axis=-1))
    return member & ((turns == 0) | (step >= TURN_STEP))


@eqx.filter_jit
def _fit(
    times, keys, mask, v0, v1, turns, solver, max_steps: int, throw: bool
) -> MinimalAcceleration:
    """The fit inside a caller's transformations: checks by `equinox.error_if`."""
    times, keys, v0, v1, turns = _checked_inputs(times, keys, v0, v1, turns, eqx.error_if)
    curve = _solved(times, keys, mask, v0, v1, turns, solver, max_steps)
    if throw:
        curve = _raise_unsolved(curve, curve.result != optx.RESULTS.successful, solver)
    return curve


@eqx.filter_jit
def _fit_in_pieces(times, keys, masks, v0, v1, turns, solver, max_steps, pieces: int):
    """`fit_minimal_acceleration(..., pieces=pieces)` inside a caller's transformations:
    checks by `equinox.error_if`, the result reported; `masks`: `_end_mask` of the keys
    and of keys and knots."""
    from ._pieces import fit_in_pieces  # it builds on this module

    times, keys, v0, v1, turns = _checked_inputs(times, keys, v0, v1, turns, eqx.error_if)
    keys = unflip(keys)
    return fit_in_pieces(times, keys, masks, v0, v1, turns, solver, max_steps, pieces)


def _thrown(curve: MinimalAcceleration, unsolved, solver, max_steps) -> MinimalAcceleration:
    """`throw=True`: `curve`, raising where `unsolved`; for a concrete curve with the
    solve's own account (`_unsolved_message`), else optimistix's message."""
    if not _maybe(unsolved):
        return curve
    if isinstance(unsolved, jax.core.Tracer) or _is_jaxopt(solver):
        return _raise_unsolved(curve, unsolved, solver)
    return eqx.error_if(curve, unsolved, _unsolved_message(curve, max_steps, solver))


def _unsolved_message(curve: MinimalAcceleration, max_steps: int, solver=None) -> str:
    """What an eager fit that did not converge raises (`throw=True`): what stopped its
    solve, and what to try (`solver`: the fit's, `None` for the default)."""
    keep = "`throw=False` returns the curve as it is, with `curve.result` and `curve.stats`."
    if bool(curve.result == optx.RESULTS.nonlinear_max_steps_reached):
        if solver is None or (isinstance(solver, BlockNewton) and solver.careful):
            remedy = "a larger `max_steps` may converge"
        else:  # the default's careful Hessians, at its tolerance in the curve's dtype
            tol = default_solver(curve.keys.dtype).rtol
            remedy = (
                f"`solver=quatjax.splines.BlockNewton(rtol={tol:g}, atol={tol:g}, "
                "careful=True, relax=True, reuse=0.5)` (more accurate Hessians for hard "
                "solves and accelerated chord steps, as the default solver takes them) or "
                "a larger `max_steps` may converge"
            )
        return (
            "The minimal-acceleration fit reached the maximum number of steps "
            f"(`max_steps={max_steps}`) without converging. Large key steps beside much "
            "shorter or longer intervals make its energy non-convex and the solve slow: "
            f"{remedy}, and {keep}"
        )
    steps = int(curve.stats.get("num_steps", max_steps))
    stopped = f"The minimal-acceleration fit stopped after {steps} steps"
    return f"{optx.RESULTS[curve.result]} {stopped}; {keep}"


def _raise_unsolved(curve: MinimalAcceleration, unsolved: Array, solver) -> MinimalAcceleration:
    """`throw=True`: optimistix's message for the solve's result, as its own `throw`
    gives it, or the jaxopt check's."""
    if _is_jaxopt(solver):
        return eqx.error_if(curve, unsolved, _JAXOPT_FAILED)
    unsolved, result = _unbatched_if_empty((unsolved, curve.result))
    return result.error_if(curve, unsolved)


def _branched_error_if(x, pred, index, messages):
    """`equinox.branched_error_if`, also under a `jax.vmap` of no members."""
    pred, index = _unbatched_if_empty((pred, index))
    return eqx.branched_error_if(x, pred, index, messages)


@jax.custom_batching.custom_vmap
def _unbatched_if_empty(tree):
    """`tree` (a check's flag and index or result); under a `jax.vmap` of no members,
    unbatched zeros (no error), since equinox's `branched_error_if` reduces a batched
    index over the members (`unvmap_max`), which has no identity on none."""
    return tree


@_unbatched_if_empty.def_vmap
def _(axis_size, in_batched, tree):
    (batched,) = in_batched
    if axis_size == 0:
        zero = lambda a, b: jnp.zeros(a.shape[1:] if b else a.shape, a.dtype)  # noqa: E731
        out = jax.tree_util.tree_map(zero, tree, batched)
        return out, jax.tree_util.tree_map(lambda _: False, tree)
    return tree, batched


# Its own jit, so that the eager fit's program (`_deferred_fit`) and fits inside a
# caller's jit (`_fit`) share its trace (~1 s at 10 keys) where a process has both.
@eqx.filter_jit
def _solved(times, keys, mask, v0, v1, turns, solver, max_steps: int) -> MinimalAcceleration:
    """The fit of checked inputs; its result reported, never raised."""
    problem = _problem_of(times, keys, mask, v0, v1, turns)
    y0 = problem.effective(_warm_start(problem))

    # Solve on values only; derivatives come from `_implicit` (the implicit function
    # theorem with the banded Hessian), whatever the solver.
    frozen = jax.lax.stop_gradient(problem)
    x, result, stats = _solve_members(frozen, jax.lax.stop_gradient(y0), solver, max_steps)
    return _curve_of(problem, x, result, stats)


def _fixed_unknowns(keys: Array, mask: Array, v0: Array, v1: Array) -> Array:
    """The pinned unknowns' values `(n, BLOCK)` (zero where free): world -> body frame at
    the end keys, `omega_body = R^T omega_world`, used only where `mask` pins omega (a
    clamped end)."""
    fixed = jnp.zeros(mask.shape, keys.dtype)
    fixed = fixed.at[0, 0:3].set(to_matrix(keys[0]).T @ v0)
    fixed = fixed.at[-1, 0:3].set(to_matrix(keys[-1]).T @ v1)
    return jnp.where(mask, fixed, 0.0)


def _problem_of(times, keys, mask, v0, v1, turns) -> _Problem:
    """The fit's problem: the keys unflipped and turned by `turns` (`_turned`), the
    clamped ends' unknowns pinned."""
    keys, around = _turned(unflip(keys), turns)
    return _Problem(times, keys, mask, _fixed_unknowns(keys, mask, v0, v1), around)


def _curve_of(problem: _Problem, x: Array, result, stats) -> MinimalAcceleration:
    """The curve of `problem`'s solution `x`, carrying its implicit derivative."""
    times, keys = problem.times, problem.keys
    around = jax.lax.stop_gradient(problem.around)
    x = _implicit(jax.lax.stop_gradient(x), times, keys, problem.mask, problem.fixed, around)
    x = problem.effective(x)
    return MinimalAcceleration(
        times,
        keys,
        _mul(keys[:-1], _exp_rv(0.5 * problem.deltas)),
        problem.coefficients(x),
        x[:, 0:3],
        x[:, 3:6],
        result,
        stats,
    )


def _warm_start(problem: _Problem) -> Array:
    """Warm start: the C2 curve of cubic rotation vectors, without the curvature term.

    With `d_i = Log(q_i^-1 q_i+1)` and `J_i = J_r(d_i)`, segment `i` as `q_i Exp(r(u))`
    with `r` cubic, `r(0) = 0`, `r(1) = d_i` and end rates `m_i`, `J_i^-1 m_i+1` (the
    body rates at its keys, `_end_data`) has the acceleration `r''(0) / h_i^2` at key
    `i` and `J_i r''(1) / h_i^2 + C_i` at key `i+1`, `C_i` the curvature term of
    `_so3.body_rates` (quadratic in the rates). Dropping `C`, the curve is C2 at key
    `i` when

        J_i-1 m_i-1 / h_i-1 + 2 (1/h_i-1 + 1/h_i) m_i + J_i^-1 m_i+1 / h_i
            = 3 (d_i-1 / h_i-1^2 + d_i / h_i^2),

    the scalar spline's slope equations (natural ends drop the missing side; a clamped
    end reads `m = omega`): a block-tridiagonal 3 x 3 solve, O(n). `omega_i = m_i`,
    `alpha_i` the cubic's acceleration at the key; bubbles start at zero. For keys
    about one axis this is the optimum itself. (The cubic is written in the chart at
    each segment's first key; the fit's segments, in the chart at the middle of the key
    step, take only these key rates. The measurements below were made before that
    change of the fit's chart.)
    """
    # Measured against the start before (the same slope equations with the rotations
    # R_i = Exp(d_i) in place of J_i^-1 and R_i^T in place of J_i, which had itself
    # taken 94 steps against 127 from Catmull-Rom tangents over the 12 walks below):
    # - 53 walks of 20 keys at 60 degrees: the unknowns started a median 0.20 instead
    #   of 0.74 from the solution (the solver's units, max norm) and J 0.12% instead of
    #   3.6% above it; the solves took 5 evaluations (one 6) instead of 6-7 (43 of 53
    #   took 6), so a vmapped chunk of them runs one step fewer.
    # - walks of 10, 20 and 100 keys at 10-90 degrees (8 seeds each): 4 instead of 5
    #   evaluations at 30 degrees, 5 instead of 6-7 at 60, 6-8 against 6-9 at 90
    #   (100 keys at 90 degrees: 59 against 53 in all, the one size that took more).
    # - the 12 walks of 10, 100 and 1000 keys at 10, 60, 150 and 175 degrees (even
    #   intervals): the same at 10 degrees, 5 against 5-6 at 60, 7-23 against 7-24 at
    #   150-175 (10 keys at 150 degrees: 9 against 7); 30 walks of 6 and 20 keys at
    #   5-150 degrees, intervals 10^U(-2, 0): 655 steps against 798, all converged; two
    #   at 150 degrees ended at other stationary points (J 15% higher and 2.4% lower).
    # - whole fits (alternating runs in one process): 10 keys 1.08x (the same steps;
    #   the start's coefficients), 100 keys 0.86x, 1000 keys 0.91x, 10^4 keys 0.92x,
    #   a vmapped chunk of 53 fits of 20 keys 0.90x.
    # With the curvature term kept (fixed-point iterations on C, as SciPy's
    # `RotationSpline` solves for its rates) the start was further away: 0.22-0.23
    # and 0.16%.
    times, mask, fixed = problem.times, problem.mask, problem.fixed
    n, dtype = problem.keys.shape[0], problem.keys.dtype
    h = jnp.diff(times)
    d = problem.deltas  # (n-1, 3)
    s = jnp.sum(d * d, axis=-1)
    a_j, b_j, _, _ = coefficients(s)
    eye = jnp.eye(3, dtype=dtype)
    jac = _with_skew(d, s, -a_j, b_j)  # J_r(d_i)
    jac_inv = _inverse_right_jacobian(d)
    zero1 = jnp.zeros((1,), dtype)
    a = jnp.concatenate([zero1, 1.0 / h])  # 1/h_i-1 (none at the first key)
    b = jnp.concatenate([1.0 / h, zero1])  # 1/h_i (none at the last key)
    zero3 = jnp.zeros((1, 3, 3), dtype)
    diag = 2.0 * (a + b)[:, None, None] * eye
    lower = a[:, None, None] * jnp.concatenate([zero3, jac], axis=0)
    upper = b[:, None, None] * jnp.concatenate([jac_inv, zero3], axis=0)
    zero = jnp.zeros((1, 3), dtype)
    rhs = 3.0 * (
        a[:, None] ** 2 * jnp.concatenate([zero, d], axis=0)
        + b[:, None] ** 2 * jnp.concatenate([d, zero], axis=0)
    )
    # a clamped end: the row becomes m = omega
    clamped = mask[:, 0]
    diag = jnp.where(clamped[:, None, None], eye, diag)
    lower = jnp.where(clamped[:, None, None], 0.0, lower)
    upper = jnp.where(clamped[:, None, None], 0.0, upper)
    rhs = jnp.where(clamped[:, None], fixed[:, 0:3], rhs)
    m = block_thomas(diag, lower, upper, rhs)
    rho = jnp.einsum("nij,nj->ni", jac_inv, m[1:])  # the right ends' rates r'(1) / h
    alpha_left = (6.0 * d / h[:, None] - 4.0 * m[:-1] - 2.0 * rho) / h[:, None]
    end = (-6.0 * d[-1] / h[-1] + 2.0 * m[-2] + 4.0 * rho[-1]) / h[-1]  # r''(1) / h^2
    _, alpha_last = body_rates(d[-1], rho[-1], end)  # J_r(d) r''(1) / h^2 + C
    alpha = jnp.concatenate([alpha_left, alpha_last[None]], axis=0)
    y0 = jnp.zeros((n, BLOCK), dtype)
    return y0.at[:, 0:3].set(m).at[:, 3:6].set(alpha)


def _solve_members(problem: _Problem, x0: Array, solver, max_steps: int):
    """`_solve`; under `jax.vmap` on CPU, the members' solves in chunks of about `CHUNK`
    segments in all (`_map_in_chunks`, strided).

    A vmapped solve runs every step on arrays of the whole batch: 1000 fits of 20 keys
    (19000 segments) took 2.1 s in one vmap and 0.95-1.1 s in chunks of 53 members
    (0.91-1.16 s for `lax.map` over vmaps of 50 in the same runs), whose per-node
    intermediates stay in the cache (as `_by_chunks` keeps them for one long curve)
    and whose Hessian evaluations (decided for all members of a vmapped
    `BlockNewton` together) are decided per chunk. Other backends keep one vmap, which
    is what a GPU wants. A `BlockNewton` (the default) runs each chunk's members in one
    loop (`minimise_members`: the same solves to the bit, without selecting each
    member's Hessian and factorisation at every step; 0.90x the time of a chunk of 53
    fits of 20 keys, 0.94x the 1000 x 20 batch, medians of alternating runs), other
    solvers through `jax.vmap`. The solve runs on stopped values (derivatives come
    from `_implicit`), so the rule needs no derivative of its own.
    """
    static = {}  # the solver's non-array stats (`max_steps`), which custom_vmap cannot return

    def one(problem, x0):
        x, result, stats = _solve(problem, x0, solver, max_steps, throw=False)
        static.update({k: v for k, v in stats.items() if not isinstance(v, jax.Array)})
        return x, result, {k: v for k, v in stats.items() if isinstance(v, jax.Array)}

    solve = jax.custom_batching.custom_vmap(one)

    @solve.def_vmap
    def _(axis_size, in_batched, problem, x0):
        def batched(leaf, is_batched):
            return leaf if is_batched else jnp.broadcast_to(leaf, (axis_size, *leaf.shape))

        args = jax.tree_util.tree_map(batched, (problem, x0), tuple(in_batched))
        if axis_size == 0:  # an empty batch: empty results of the members' shapes
            member = jax.tree_util.tree_map(
                lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype), args
            )
            out = jax.tree_util.tree_map(
                lambda s: jnp.zeros((0, *s.shape), s.dtype), jax.eval_shape(one, *member)
            )
            return out, jax.tree_util.tree_map(lambda _: True, out)
        segments = max(1, args[1].shape[1] - 1)  # args[1]: x0, (members, n, BLOCK)
        members = max(1, CHUNK // segments) if jax.default_backend() == "cpu" else axis_size
        newton = _newton_solver(solver, x0.dtype)
        if newton is None:
            chunk = lambda a: jax.vmap(one)(*a)  # noqa: E731
        else:  # one loop over the members (`minimise_members`), the same solves

            def chunk(a):
                problem, x0 = a
                y, result, stats = minimise_members(
                    _newton_gradient, newton, x0 / problem.scale, problem, max_steps
                )
                static.update({k: v for k, v in stats.items() if not isinstance(v, jax.Array)})
                arrays = {k: v for k, v in stats.items() if isinstance(v, jax.Array)}
                return y * problem.scale, result, arrays

        out = _map_in_chunks(chunk, args, members, strided=True)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    x, result, stats = solve(problem, x0)
    return x, result, {**stats, **static}


def _is_jaxopt(solver) -> bool:
    return (type(solver).__module__ or "").startswith("jaxopt")


class _ByFields:
    """A jaxopt solver as a static argument of the compiled fit, equal by type and fields.

    jaxopt's solvers are dataclasses with `eq=False`, hashed by identity: a fit given
    a new `jaxopt.LBFGS(fun=None)` on every call recompiled on every call (17-21 s
    each on 6 keys), where equal optimistix solvers (equinox modules) share one
    program. Unhashable fields (arrays) compare by identity; the solver is kept, so
    their ids stay theirs while a compiled program refers to them.
    """

    def __init__(self, solver):
        self.solver = solver
        items = []
        for f in dataclasses.fields(solver):
            value = getattr(solver, f.name)
            try:
                hash(value)
            except TypeError:
                value = ("id", id(value))
            items.append((f.name, value))
        self._key = (type(solver), tuple(items))

    def __eq__(self, other) -> bool:
        return isinstance(other, _ByFields) and self._key == other._key

    def __hash__(self) -> int:
        return hash(self._key)


def _resolved_solver(solver, dtype):
    """The fit's `solver` argument as a solver: unwrapped (`_ByFields`), the default for
    keys of `dtype` where `None`."""
    if isinstance(solver, _ByFields):
        solver = solver.solver
    return default_solver(dtype) if solver is None else solver


def _newton_solver(solver, dtype) -> BlockNewton | None:
    """The `BlockNewton` that `_solve` runs for `solver` (`_resolved_solver`), with the
    fit's Hessian; `None` for any other solver."""
    solver = _resolved_solver(solver, dtype)
    if not isinstance(solver, BlockNewton):
        return None
    return dataclasses.replace(solver, hessian=_newton_hessian, local=BUBBLES)


def _solve(problem: _Problem, x0: Array, solver, max_steps: int, throw: bool):
    """Solve from the unknowns `x0`; the solver sees `y = x / problem.scale`."""
    solver = _resolved_solver(solver, x0.dtype)
    scale = problem.scale
    if _is_jaxopt(solver):
        y, result, stats = _solve_jaxopt(problem, x0 / scale, solver, max_steps, throw)
        return y * scale, result, stats
    y0 = x0 / scale
    solver = _trust_region_in_dtype(solver)
    # `fit_minimal_acceleration` differentiates through `_implicit` and solves on
    # stopped values; this adjoint serves direct callers of `_solve` only. Its Jacobian
    # (the Hessian of J) is block tridiagonal: the dense default would be O(n^3).
    adjoint = optx.ImplicitAdjoint(linear_solver=BlockTridiagonal())
    if isinstance(solver, BlockNewton):
        solver = _newton_solver(solver, x0.dtype)
        sol = optx.minimise(
            _newton_gradient,
            solver,
            y0,
            problem,
            has_aux=True,
            max_steps=max_steps,
            throw=throw,
            adjoint=adjoint,
        )
    elif isinstance(solver, optx.AbstractRootFinder):
        sol = optx.root_find(
            _gradient, solver, y0, problem, max_steps=max_steps, throw=throw, adjoint=adjoint
        )
    elif isinstance(solver, optx.AbstractLeastSquaresSolver):
        sol = optx.least_squares(
            _residuals, solver, y0, problem, max_steps=max_steps, throw=throw, adjoint=adjoint
        )
    elif isinstance(solver, optx.AbstractMinimiser):
        sol = optx.minimise(
            _objective, solver, y0, problem, max_steps=max_steps, throw=throw, adjoint=adjoint
        )
    else:
        raise ValueError(
            "`solver` must be an optimistix root finder, minimiser or least-squares solver, "
            f"or a jaxopt solver; got {type(solver).__name__}."
        )
    return sol.value * scale, sol.result, dict(sol.stats)


class _TrustRegion(optx.ClassicalTrustRegion):
    """`optimistix.ClassicalTrustRegion` whose step size has the dtype of `y`.

    The original starts from `jnp.array(1.0)`, float64 once x64 is enabled, which
    turns the damped operator of a float32 Levenberg-Marquardt solve into float64
    and lineax then rejects the float32 right-hand side.
    """

    def init(self, y, f_info_struct):
        state = super().init(y, f_info_struct)
        dtype = jax.tree_util.tree_leaves(y)[0].dtype
        return eqx.tree_at(lambda s: s.step_size, state, state.step_size.astype(dtype))


def _trust_region_in_dtype(solver):
    search = getattr(solver, "search", None)
    if type(search) is optx.ClassicalTrustRegion:
        fields = {f.name: getattr(search, f.name) for f in dataclasses.fields(search)}
        solver = eqx.tree_at(lambda s: s.search, solver, _TrustRegion(**fields))
    return solver


def _solve_jaxopt(problem: _Problem, y0: Array, solver, max_steps: int, throw: bool):
    # jaxopt's least-squares solvers want flat parameter vectors.
    shape = y0.shape

    def residuals(flat, problem):
        return problem.scaled_residuals(flat.reshape(shape))

    def objective(flat, problem):
        return problem.scaled_objective(flat.reshape(shape))

    def value_and_grad(flat, problem):
        f, grad = _newton_gradient(flat.reshape(shape), problem)
        return f, grad.reshape(-1)

    fields = {f.name for f in dataclasses.fields(solver)}
    if "residual_fun" in fields:
        solver = dataclasses.replace(solver, residual_fun=residuals, maxiter=max_steps)
    elif "value_and_grad" in fields:
        # The closed-form gradient (`_segment_gradient`) instead of jaxopt's reverse
        # mode through the energy. jaxopt.LBFGS on 6 keys (2-core CPU): compiled in
        # 14.6 s against 27.4 s (its line search holds several copies of the gradient's
        # program), then ran in 45 against 126 ms; the same curve (985 against 974
        # steps: the two gradients differ by rounding).
        solver = dataclasses.replace(
            solver, fun=value_and_grad, value_and_grad=True, maxiter=max_steps
        )
    elif "fun" in fields:
        solver = dataclasses.replace(solver, fun=objective, maxiter=max_steps)
    else:
        raise ValueError(f"Unsupported jaxopt solver {type(solver).__name__}.")
    # jaxopt's own code mixes bools and floats (levenberg_marquardt.py, the gain-ratio
    # update), which a user's strict dtype promotion would reject.
    with jax.numpy_dtype_promotion("standard"):
        x, state = solver.run(y0.reshape(-1), problem)
    x = x.reshape(shape)
    f, grad = _newton_gradient(x, problem)  # f: the scaled objective, its residuals once
    tol = 1e-6 if y0.dtype == jnp.float64 else 1e-3
    ok = jnp.max(jnp.abs(grad)) <= tol * (1.0 + jnp.abs(f))
    result = optx.RESULTS.where(
        ok, optx.RESULTS.successful, optx.RESULTS.nonlinear_max_steps_reached
    )
    if throw:
        x = eqx.error_if(x, ~ok, _JAXOPT_FAILED)
    return x, result, {"num_steps": state.iter_num}
