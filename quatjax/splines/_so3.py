"""Closed-form kinematics of `q = Exp(r)` (rotation vector `r`): right Jacobian and rates.

With `K = [r]x`, `theta = |r|`, `s = theta^2` (Chirikjian, *Stochastic Models,
Information Theory, and Lie Groups* vol. 2, eq. 10.86; Sola, Deray &
Atchuthan 2018, eqs. 143-146):

    J_r(r)    = I - a(s) K + b(s) K^2,   a = (1 - cos theta)/s,  b = (theta - sin theta)/(theta s)
    J_r(r)^-1 = I + K/2 + c(s) K^2,      c = 1/s - cot(theta/2)/(2 theta)

The body angular velocity of `t -> Exp(r(t))` is `omega = J_r(r) r'` and, with
`x = r x r'`, its derivative is

    omega' = J_r(r) r'' + 2 (r . r') (-a'(s) x + b'(s) r x x) + b(s) r' x x

(differentiate each term of `J_r r'`; `d/dt a(s) = 2 a'(s) (r . r')`, so no
`theta` appears and nothing is singular at `r = 0`).

Writing the coefficients as functions of `s` makes them entire (or, for `c`,
analytic for `theta < 2 pi`); below `s = 1` (float64) or `s = 4` (float32) they
are Taylor series of eight terms (truncation below 1e-17 relative), above it the
closed forms, whose cancellation there costs at most ~2e-14 relative. This
replaced a nested `jax.jvp` through the quaternion exponential (3 to 5x more
operations in the compiled residual, and most of the fit's compile time).
"""

from __future__ import annotations

from fractions import Fraction
from math import factorial

import jax
import jax.numpy as jnp
from jaxtyping import Array

_TERMS = 8
_BERNOULLI = [
    Fraction(1, 6),
    Fraction(-1, 30),
    Fraction(1, 42),
    Fraction(-1, 30),
    Fraction(5, 66),
    Fraction(-691, 2730),
    Fraction(7, 6),
    Fraction(-3617, 510),
    Fraction(43867, 798),
]
# Taylor coefficients in s (exact rationals, then floats)
_A = [float(Fraction((-1) ** k, factorial(2 * k + 2))) for k in range(_TERMS + 1)]
_B = [float(Fraction((-1) ** k, factorial(2 * k + 3))) for k in range(_TERMS + 1)]
_AS = [(k + 1) * _A[k + 1] for k in range(_TERMS)]
_BS = [(k + 1) * _B[k + 1] for k in range(_TERMS)]
_C = [float(-((-1) ** n) * _BERNOULLI[n - 1] / factorial(2 * n)) for n in range(1, _TERMS + 1)]


def _horner(coef: list[float], s: Array) -> Array:
    out = jnp.full_like(s, coef[-1])
    for c in coef[-2::-1]:
        out = out * s + c
    return out


def _split(s: Array) -> tuple[Array, Array, Array]:
    """`(small, s for the series, theta for the closed form)`, gradient-safe either side."""
    threshold = 1.0 if s.dtype == jnp.float64 else 4.0
    small = s < threshold
    s_series = jnp.where(small, s, 0.0)
    theta = jnp.sqrt(jnp.where(small, threshold, s))
    return small, s_series, theta


def coefficients(s: Array) -> tuple[Array, Array, Array, Array]:
    """`a(s), b(s), a'(s), b'(s)` of the right Jacobian (module docstring)."""
    small, ss, th = _split(s)
    sn, cs = jnp.sin(th), jnp.cos(th)
    t2 = th * th
    a = jnp.where(small, _horner(_A[:_TERMS], ss), (1.0 - cs) / t2)
    b = jnp.where(small, _horner(_B[:_TERMS], ss), (th - sn) / (th * t2))
    # a'(s) = (theta sin - 2 (1 - cos)) / (2 theta^4)
    # b'(s) = ((1 - cos) theta - 3 (theta - sin)) / (2 theta^5)
    da = jnp.where(small, _horner(_AS, ss), (th * sn - 2.0 * (1.0 - cs)) / (2.0 * t2 * t2))
    db = jnp.where(
        small, _horner(_BS, ss), ((1.0 - cs) * th - 3.0 * (th - sn)) / (2.0 * t2 * t2 * th)
    )
    return a, b, da, db


def coefficient_derivatives(s: Array) -> tuple[Array, Array, Array, Array]:
    """Second and third derivatives of `a(s)` and `b(s)`: `(a2, b2, a3, b3)`.

    Forward mode through `coefficients` (series and closed form alike).
    """

    def first(x):
        return coefficients(x)[2:]

    def second(x):
        return jax.jvp(first, (x,), (jnp.ones_like(x),))[1]

    a2, b2 = second(s)
    a3, b3 = jax.jvp(second, (s,), (jnp.ones_like(s),))[1]
    return a2, b2, a3, b3


def inverse_coefficient(s: Array) -> Array:
    """`c(s) = 1/s - cot(theta/2) / (2 theta)` of `J_r^-1` (finite for `theta < 2 pi`)."""
    small, ss, th = _split(s)
    half = 0.5 * th
    closed = 1.0 / (th * th) - jnp.cos(half) / (2.0 * th * jnp.sin(half))
    return jnp.where(small, _horner(_C, ss), closed)


def right_jacobian_apply(r: Array, v: Array) -> Array:
    """`J_r(r) v` for `(..., 3)` arrays."""
    a, b, _, _ = coefficients(jnp.sum(r * r, axis=-1))
    rv = jnp.cross(r, v)
    return v - a[..., None] * rv + b[..., None] * jnp.cross(r, rv)


def right_jacobian_solve(r: Array, w: Array) -> Array:
    """`J_r(r)^-1 w` for `(..., 3)` arrays, `|r| < 2 pi`."""
    c = inverse_coefficient(jnp.sum(r * r, axis=-1))
    rw = jnp.cross(r, w)
    return w + 0.5 * rw + c[..., None] * jnp.cross(r, rw)


def body_rates(r: Array, dr: Array, ddr: Array) -> tuple[Array, Array]:
    """Body angular velocity and acceleration of `Exp(r(t))` given `r, r', r''`."""
    a, b, da, db = coefficients(jnp.sum(r * r, axis=-1))
    a, b, da, db = (z[..., None] for z in (a, b, da, db))
    x = jnp.cross(r, dr)
    rx = jnp.cross(r, x)
    omega = dr - a * x + b * rx
    ddx = jnp.cross(r, ddr)
    jr_ddr = ddr - a * ddx + b * jnp.cross(r, ddx)
    rdot = 2.0 * jnp.sum(r * dr, axis=-1, keepdims=True)
    alpha = jr_ddr + rdot * (-da * x + db * rx) + b * jnp.cross(dr, x)
    return omega, alpha
