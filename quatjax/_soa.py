"""Quaternion algebra on component arrays, for evaluating long chains at many points.

A curve sample chains several products, exponentials and logarithms (De
Casteljau's Catmull-Rom: six slerps). On `(..., 4)` arrays every step splits
and re-joins the 4-wide minor axis, and XLA's CPU fusion recomputes fused
producers once per component it reads. Here a quaternion is a tuple of four
same-shaped arrays `(w, x, y, z)` (a vector: three), joined once at the end.
Measured on 10^5 samples of a 100-key Catmull-Rom curve (float64, 2-core CPU):
39 ms on `(..., 4)` arrays with the stacked Hamilton product, 96-120 ms with the
signed-permutation one of `_algebra._mul`, 17-26 ms here; `slerp` at 10^6
elements: 21-31x a jitted `a + b` against 31-46x.

XLA still duplicates a fused product into each of its four consumers, so a
chain of three or more dependent products can grow about 4x per product
(`splines._bspline` keeps each product of its chain in memory, `materialize`).
For a single op the final `stack` costs more than it saves: `to_matrix`,
`log`, `to_rotvec` and `from_rotvec` measured 1.3-1.7x slower this way.

The removable singularities use the same gradient-safe helpers as
`quatjax._expmap` (`_sinc_cos`, `_atan_ratio`), so values and derivatives of
every order agree with the array functions.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._expmap import _atan_ratio, _sinc_cos

Q = tuple[Array, Array, Array, Array]
V = tuple[Array, Array, Array]


def split(q: Array) -> Q:
    """`(..., 4)` -> four `(...)` arrays."""
    return q[..., 0], q[..., 1], q[..., 2], q[..., 3]


def split3(v: Array) -> V:
    return v[..., 0], v[..., 1], v[..., 2]


def join(q: Q) -> Array:
    return jnp.stack(q, axis=-1)


def take(table: Array, i: Array, offset: int = 0) -> tuple[Array, ...]:
    """Rows `i + offset` of a small `(m, c)` table, as `c` arrays shaped like `i`.

    One gather per column (`table[:, k][i]`), not a gather of rows then a split:
    XLA fuses a 1-D gather into its consumers but kept each `(N, c)` row gather in
    memory (10^5 samples of a 100-key B-spline: 6.4 -> 4.85 ms, temporaries
    20 -> 15.6 MB, alternating runs).
    """
    return tuple(table[:, k][i + offset] for k in range(table.shape[-1]))


def dot(a: tuple[Array, ...], b: tuple[Array, ...]) -> Array:
    """Sum of componentwise products (quaternions or vectors)."""
    out = a[0] * b[0]
    for x, y in zip(a[1:], b[1:], strict=True):
        out = out + x * y
    return out


def conj(q: Q) -> Q:
    return q[0], -q[1], -q[2], -q[3]


def mul(p: Q, q: Q) -> Q:
    """Hamilton product `p q`."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def scale(v: V, s: Array) -> V:
    return v[0] * s, v[1] * s, v[2] * s


@jax.custom_jvp
def materialize(x: Array) -> Array:
    """`x`, unchanged, but computed once: XLA's CPU fusion keeps a division's result
    in memory rather than recomputing it inside each consumer.

    Dividing by `1 + 0 x` (exactly 1 for finite `x`; XLA does not fold `0 x`) marks
    the value as expensive, so fusion stops there. `jax.lax.optimization_barrier`,
    a two-element reduction and a one-trip `while_loop` did not. Used on the
    running product of the B-spline (10^5 samples: 62 ms without it, 6.4-7 with).
    It had also kept `exp_pure`'s cosine, when that was XLA's `cos`, from being
    recomputed in each of the four components it feeds (Catmull-Rom 25 -> 19.5 ms);
    with `_elementary.sincos` (plain arithmetic) recomputing is cheaper than the
    pass through memory (10^5 samples, 100 keys: squad 6.7 -> 5.8 ms, Catmull-Rom
    12.1 -> 11.0, B-spline 8.2 -> 7.4, back to back).
    """
    return x / (1.0 + 0.0 * x)


@materialize.defjvp
def _materialize_jvp(primals, tangents):
    return materialize(primals[0]), tangents[0]


def exp_pure(v: V) -> Q:
    """`exp((0, v)) = (cos|v|, v sin|v| / |v|)`."""
    # Rejected: `sin(x)/x` and `cos x` as Taylor polynomials in `x^2` (exact to 7e-16
    # on |x| <= pi, the curves' range, with no square root or division for XLA's
    # fusion to keep apart): squad, B-spline and Catmull-Rom measured the same
    # (10^5 samples, alternating runs), and the domain limit was not worth it. In
    # `geodesic`'s final exponential the polynomial was 1.8x slower (squad 5.3 ->
    # 9.4 ms): XLA copied it into each consumer.
    x, y, z = v
    sinc, cos = _sinc_cos(dot(v, v))
    return cos, x * sinc, y * sinc, z * sinc


def log_unit(q: Q) -> V:
    """Vector part of `log(q / |q|)`; `pi` along `x` on the negative real axis."""
    w, x, y, z = q
    m2 = dot(q[1:], q[1:])
    neg_real = (m2 == 0) & (w < 0)
    coef = jnp.where(neg_real, 0.0, _atan_ratio(m2, w))
    return jnp.where(neg_real, math.pi, x * coef), y * coef, z * coef


def advance(p: Q, step: V, u: Array) -> Q:
    """`p exp(u step)` for a quaternion `p` and a step (half-angle units)."""
    return mul(p, exp_pure(scale(step, u)))


def geodesic(a: Q, b: Q, u: Array) -> Q:
    """`a (a* b)^u`, following the signs as given (no shorter-arc flip).

    Written as `cos(u W) a + sin(u W) / sin(W) (b - c a)` with `c = a . b = cos W`
    and `|b - c a| = sin W` (Shoemake's slerp with the Gram-Schmidt direction), the
    same curve without the two Hamilton products of the exp/log form. The ratio is
    `u sinc(u W) k` with `k = W / sin W = atan2(sin W, c) / sin W`, all smooth at
    `W = 0` (series). At `b = -a` exactly the direction is undefined and the curve
    stays at `a`.
    """
    c = dot(a, b)
    d = tuple(y - c * x for x, y in zip(a, b, strict=True))
    s2 = dot(d, d)
    k = _atan_ratio(s2, c)
    sinc, cos = _sinc_cos(u * u * (s2 * k * k))
    w = u * sinc * k
    return tuple(cos * x + w * y for x, y in zip(a, d, strict=True))
