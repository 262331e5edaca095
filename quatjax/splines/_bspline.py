"""Cumulative cubic B-splines on S^3 (Kim, Kim & Shin 1995): C2, approximating."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .. import _soa
from .._algebra import _conj, _mul
from ._classic import _rel_log
from ._curve import AbstractCurve, check_times_keys, curve_constructor, unflip


def _basis(knots: Array, s: Array, t: Array) -> list[Array]:
    """The four non-zero cubic B-spline basis functions at `t` in span `s`.

    Cox-de Boor recursion in the triangular form of Piegl & Tiller
    (The NURBS Book, algorithm A2.2), unrolled for degree 3; elementwise, so
    `jax.jvp` in `t` gives exact derivatives.
    """
    left = [None] + [t - knots[s + 1 - j] for j in (1, 2, 3)]
    right = [None] + [knots[s + j] - t for j in (1, 2, 3)]
    n = [jnp.ones_like(t)]
    for j in (1, 2, 3):
        saved = jnp.zeros_like(t)
        new = []
        for r in range(j):
            temp = n[r] / (right[r + 1] + left[j - r])
            new.append(saved + right[r + 1] * temp)
            saved = left[j - r] * temp
        new.append(saved)
        n = new
    return n


class BSpline(AbstractCurve):
    """Cumulative cubic B-spline: `q(t) = P_i prod_j exp(W_i+j Bc_j(t))`."""

    times: Float[Array, " n"]
    keys: Float[Array, "n 4"]
    padded: Float[Array, "n+2 4"]  # control points with one phantom at each end
    steps: Float[Array, "n+1 3"]  # W_k = log(P_k-1* P_k), half-angle units
    knot_vector: Float[Array, " n+6"]
    # Bc_1, Bc_2, Bc_3 on each span as cubics in the local parameter u (power
    # basis, constant term first), so that a sample evaluates three cubics
    # instead of the Cox-de Boor recursion (six knot gathers, six divisions).
    basis: Float[Array, "n-1 3 4"]

    def _segment(self, i, u):
        q = _soa.take(self.padded, i)
        for k in range(3):
            c0, c1, c2, c3 = _soa.take(self.basis[:, k], i)
            bc = ((c3 * u + c2) * u + c1) * u + c0
            q = _soa.mul(q, _soa.exp_pure(_soa.scale(_soa.take(self.steps, i, k), bc)))
            # Keep the running product in memory: fused, XLA duplicates each factor's
            # four components into the four consumers of the next (10^5 samples: 62 ms
            # without this, 6.4 with it; earlier, with XLA's `cos`, 4, 6 and 28 ms for
            # one, two and three factors; a `fori_loop` over the factors 10.7 ms
            # against 9.8 for this). Leaving the last product fused measured slower.
            q = tuple(map(_soa.materialize, q))
        return _soa.join(q)


# Power-basis coefficients of the cubic through the values at u = 0, 1/3, 2/3, 1:
# the inverse of that Vandermonde matrix (condition number ~100, so ~1e-14 error).
_NODES = np.array([0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0])
_FROM_VALUES = np.linalg.inv(np.vander(_NODES, 4, increasing=True))


def _cumulative_basis(knot_vector: Array, times: Array) -> Array:
    """Power-basis coefficients `(n-1, 3, 4)` of `Bc_1..3` in `u` on every span.

    Within a span the basis functions are cubic polynomials, so the cubic through
    their values at four points is exact. (Taylor coefficients by nested `jax.jvp`
    give the same numbers but cost 2-4 s on a first, eager call.)
    """
    span = jnp.arange(times.shape[0] - 1)[:, None]
    h = jnp.diff(times)[:, None]
    u = jnp.asarray(_NODES, times.dtype)
    n = _basis(knot_vector, span + 3, times[:-1, None] + u * h)  # 4 x (n-1, 4)
    c3 = n[3]
    c2 = n[2] + c3
    values = jnp.stack([n[1] + c2, c2, c3], axis=1)  # (n-1, 3, 4 nodes)
    return values @ jnp.asarray(_FROM_VALUES.T, times.dtype)


@curve_constructor
def bspline(knots: ArrayLike, control: ArrayLike) -> BSpline:
    """Cumulative cubic B-spline on S^3 (Kim, Kim & Shin, SIGGRAPH 95), C2, approximating.

    `knots` `(n,)` strictly increasing, `control` `(n, 4)`: control point `P_i` belongs
    to knot `t_i`, and on `[t_i, t_i+1]` the curve is

    `q(t) = P_i-1 exp(W_i Bc_1(t)) exp(W_i+1 Bc_2(t)) exp(W_i+2 Bc_3(t))`,

    with `W_k = log(P_k-1^-1 P_k)` and `Bc_j = sum_{k >= j} N_k` the cumulative cubic
    B-spline basis: the curve replaces the sum `sum_k P_k N_k` of the flat spline
    by a product of exponentials, and keeps its smoothness (C2). The ends are
    padded with one geodesic reflection each, `P_-1 = P_0 (P_1^-1 P_0)` and
    `P_n = P_n-1 (P_n-2^-1 P_n-1)`, and the knot vector with the end spacings, so
    that equal knot spacing gives the uniform B-spline. The curve passes near,
    not through, the control points: for equal spacing,
    `q(t_i) = P_i-1 exp(5/6 W_i) exp(1/6 W_i+1)`.
    """
    knots, control = check_times_keys(knots, control, names=("knots", "control"))
    control = unflip(control)
    first = _mul(control[0], _mul(_conj(control[1]), control[0]))
    last = _mul(control[-1], _mul(_conj(control[-2]), control[-1]))
    padded = jnp.concatenate([first[None], control, last[None]], axis=0)
    h0, h1 = knots[1] - knots[0], knots[-1] - knots[-2]
    k = jnp.arange(1, 4, dtype=knots.dtype)
    knot_vector = jnp.concatenate([knots[0] - h0 * k[::-1], knots, knots[-1] + h1 * k])
    steps = _rel_log(padded[:-1], padded[1:])
    basis = _cumulative_basis(knot_vector, knots)
    return BSpline(knots, control, padded, steps, knot_vector, basis)
