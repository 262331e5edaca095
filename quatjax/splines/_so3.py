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

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

_TERMS = 8  # Taylor terms of each coefficient below the threshold
_COUNT = 8  # a, b and their first three derivatives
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
_C = [float(-((-1) ** n) * _BERNOULLI[n - 1] / factorial(2 * n)) for n in range(1, _TERMS + 1)]


def _series_matrix() -> np.ndarray:
    """`(_TERMS, _COUNT)`: column `2 j` (`2 j + 1`) holds the Taylor coefficients in `s`
    of the `j`-th derivative of `a` (`b`), exact rationals rounded once."""
    a = [Fraction((-1) ** k, factorial(2 * k + 2)) for k in range(_TERMS + 3)]
    b = [Fraction((-1) ** k, factorial(2 * k + 3)) for k in range(_TERMS + 3)]
    out = np.zeros((_TERMS, _COUNT))
    for j in range(_COUNT // 2):
        for k in range(_TERMS):
            rising = factorial(k + j) // factorial(k)  # (k + 1) ... (k + j)
            out[k, 2 * j] = float(rising * a[k + j])
            out[k, 2 * j + 1] = float(rising * b[k + j])
    return out


_SERIES = _series_matrix()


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


def coefficient_table(s: Array, count: int = 4) -> tuple[Array, ...]:
    """The first `count` (4, 6 or 8) of `(a, b, a', b', a'', b'', a''', b''')` at `s`.

    Below the threshold the Taylor series: the powers `1, s, ..., s^7` weighted by
    a constant table of each function's coefficients. Above it the closed forms,
    the derivatives by the recurrences that differentiating `s a = 1 - cos theta`,
    `s b = 1 - g` and `2 s g' = cos theta - g` (`g = sin theta / theta`,
    `d cos theta / ds = -g / 2`) gives:

        a^(j) = (g^(j-1) / 2 - j a^(j-1)) / s,    b^(j) = -(g^(j) + j b^(j-1)) / s,
        g^(j) = -(g^(j-2) / 2 + (2 j - 1) g^(j-1)) / (2 s)   (j >= 2).

    Each step loses about a digit to cancellation near the threshold, as the
    derivatives of the closed forms did (float64 at `s = 1`: `a''` 3e-14, `b''`
    2e-13, `a'''` 2e-12, `b'''` 2e-11 relative; the third derivatives serve only
    the Newton Hessian). This replaced Horner's rule per coefficient and nested
    `jax.jvp` for the derivatives: half the operations of the lowered solver, and
    fits compiled 1.2-1.7 s quicker (8.3-9.3 s -> 7.0-7.5 s, with the closed-form
    right-end terms of `_minimal`).
    """
    small, ss, th = _split(s)
    powers = [jnp.ones_like(ss), ss]
    for _ in range(_TERMS - 2):
        powers.append(powers[-1] * ss)
    series = [
        sum(float(m) * p for m, p in zip(col, powers, strict=True)) for col in _SERIES[:, :count].T
    ]
    t2 = th * th
    cs, g = jnp.cos(th), jnp.sin(th) / th
    a, b = (1.0 - cs) / t2, (1.0 - g) / t2
    g1 = (cs - g) / (2.0 * t2)
    closed = [a, b, (0.5 * g - a) / t2, -(g1 + b) / t2]
    gs = [g, g1]
    for j in range(2, count // 2):
        gs.append(-(0.5 * gs[-2] + (2 * j - 1) * gs[-1]) / (2.0 * t2))
        closed += [(0.5 * gs[-2] - j * closed[-2]) / t2, -(gs[-1] + j * closed[-1]) / t2]
    return tuple(jnp.where(small, p, q) for p, q in zip(series, closed[:count], strict=True))


def coefficients(s: Array) -> tuple[Array, Array, Array, Array]:
    """`a(s), b(s), a'(s), b'(s)` of the right Jacobian (module docstring)."""
    return coefficient_table(s, 4)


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
