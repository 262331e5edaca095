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
(`splines._bspline` breaks its chain with a `fori_loop` for that reason).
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


def conj_mul(p: Q, q: Q) -> Q:
    """`p* q`."""
    return mul(conj(p), q)


def scale(v: V, s: Array) -> V:
    return v[0] * s, v[1] * s, v[2] * s


@jax.custom_jvp
def materialize(x: Array) -> Array:
    """`x`, unchanged, but computed once: XLA's CPU fusion keeps a division's result
    in memory rather than recomputing it inside each consumer.

    `exp_pure`'s cosine feeds all four components of the product that follows,
    and XLA recomputed it in each (21 cosines for the 6 exponentials of a
    Catmull-Rom sample, counted in the optimised HLO). Dividing by `1 + 0 x`
    (exactly 1 for finite `x`; XLA does not fold `0 x`) leaves 6: 10^5 samples of
    a 100-key curve, float64, 2-core CPU: Catmull-Rom 25 -> 19.5 ms, squad
    13 -> 11 ms, B-spline 16 -> 13 ms. `jax.lax.optimization_barrier`, a
    two-element reduction and a one-trip `while_loop` left the count at 21;
    anchoring the level outputs as well measured no further gain.
    """
    return x / (1.0 + 0.0 * x)


@materialize.defjvp
def _materialize_jvp(primals, tangents):
    return materialize(primals[0]), tangents[0]


def exp_pure(v: V) -> Q:
    """`exp((0, v)) = (cos|v|, v sin|v| / |v|)`."""
    x, y, z = v
    sinc, cos = _sinc_cos(dot(v, v))
    return materialize(cos), x * sinc, y * sinc, z * sinc


def log_unit(q: Q) -> V:
    """Vector part of `log(q / |q|)`; `pi` along `x` on the negative real axis."""
    w, x, y, z = q
    m2 = dot(q[1:], q[1:])
    neg_real = (m2 == 0) & (w < 0)
    coef = jnp.where(neg_real, 0.0, _atan_ratio(m2, w))
    return jnp.where(neg_real, math.pi, x * coef), y * coef, z * coef


def advance(p: Array, step: Array, u: Array) -> Q:
    """`p exp(u step)` for a `(..., 4)` quaternion and a `(..., 3)` step (half-angle units)."""
    return mul(split(p), exp_pure(scale(split3(step), u)))


def geodesic(a: Q, b: Q, u: Array) -> Q:
    """`a (a* b)^u`, following the signs as given (no shorter-arc flip)."""
    return mul(a, exp_pure(scale(log_unit(conj_mul(a, b)), u)))
