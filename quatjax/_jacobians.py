"""Jacobians of the exponential map of SO(3), on rotation vectors.

With `K = [r]x` (so that `K v = r x v`), `theta = |r|` and `s = theta^2`
(Chirikjian, *Stochastic Models, Information Theory, and Lie Groups* vol. 2, 2011,
eq. 10.86; Sola, Deray & Atchuthan, "A micro Lie theory for state estimation in
robotics", 2018, eqs. 143-146):

    J_r(r)    = I - a(s) K + b(s) K^2,   a = (1 - cos theta)/s,  b = (theta - sin theta)/(theta s)
    J_l(r)    = I + a(s) K + b(s) K^2  = J_r(-r) = J_r(r)^T
    J_r(r)^-1 = I + K/2 + c(s) K^2,      c = 1/s - cot(theta/2)/(2 theta)
    J_l(r)^-1 = I - K/2 + c(s) K^2

so that, for a small `d`, `Exp(r + d) ~ Exp(r) Exp(J_r(r) d) ~ Exp(J_l(r) d) Exp(r)`
(`Exp` is `from_rotvec`), and `Log(Exp(r) Exp(d)) ~ r + J_r(r)^-1 d` for `|r| < pi`.
The body angular velocity of `t -> Exp(r(t))` is `J_r(r) r'`, the world one `J_l(r) r'`.

Written as functions of `s`, `a` and `b` are entire and `c` is analytic for
`theta < 2 pi`, so nothing is singular at `r = 0`: below `s = 1` (float64) or `s = 4`
(float32) each is a Taylor series in `s` (`a`, `b` and their derivatives eight terms,
truncation below 1e-17 relative; `c` twelve, within 1.7e-16 of the exact value below
`s = 1`, where eight had left 1e-13 at `s = 1`), above it the closed form, whose
cancellation there costs at most ~2e-14 relative (measured against exact rational
series: `a`, `b` 5e-16, `c` 2.8e-15). The series are polynomials, so derivatives of
every order are exact at the identity too. `J_r` and `J_l` are invertible except where
`theta` is a non-zero multiple of `2 pi`, near which the inverses (`c`) are unbounded;
rotation vectors from `to_rotvec` have `theta <= pi`.
"""

from __future__ import annotations

from fractions import Fraction
from math import comb, factorial

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

from ._algebra import _norm2
from ._base import Matrix, check_last, compiled

_TERMS = 8  # Taylor terms of a, b and their derivatives below the threshold
_COUNT = 8  # a, b and their first three derivatives
# `series_table`: the Taylor series alone, to rounding for every `s` below the bound
# (theta = 4); 15 terms, the first one left out below 5e-17 relative there (14 terms
# left 1.9e-15 in `a`, against exact rationals on a grid of `s`)
SERIES_BOUND = 16.0
_WIDE_TERMS = 15
_INVERSE_TERMS = 12  # Taylor terms of c below the threshold
# `inverse_series`: the series of c alone, to rounding below its bound (theta = 2);
# 16 terms (14 left 7.1e-15, relative, against exact rationals at 200 values of `s`)
INVERSE_BOUND = 4.0
_WIDE_INVERSE_TERMS = 16


def _bernoulli(count: int) -> list[Fraction]:
    """The Bernoulli numbers `B_0 ... B_count` (`B_1 = -1/2`), exact."""
    numbers = [Fraction(1)]
    for m in range(1, count + 1):
        numbers.append(-sum(comb(m + 1, k) * numbers[k] for k in range(m)) / (m + 1))
    return numbers


# c(s) = sum_{n >= 1} -(-1)^n B_2n s^(n-1) / (2n)!, from the series of the cotangent,
# (x/2) cot(x/2) = sum_{n >= 0} (-1)^n B_2n x^2n / (2n)!
_B = _bernoulli(2 * _WIDE_INVERSE_TERMS)
_C_WIDE = [
    float(-((-1) ** n) * _B[2 * n] / factorial(2 * n)) for n in range(1, _WIDE_INVERSE_TERMS + 1)
]
_C = _C_WIDE[:_INVERSE_TERMS]


def _series_matrix(terms: int = _TERMS) -> np.ndarray:
    """`(terms, _COUNT)`: column `2 j` (`2 j + 1`) holds the Taylor coefficients in `s`
    of the `j`-th derivative of `a` (`b`), exact rationals rounded once."""
    a = [Fraction((-1) ** k, factorial(2 * k + 2)) for k in range(terms + 3)]
    b = [Fraction((-1) ** k, factorial(2 * k + 3)) for k in range(terms + 3)]
    out = np.zeros((terms, _COUNT))
    for j in range(_COUNT // 2):
        for k in range(terms):
            rising = factorial(k + j) // factorial(k)  # (k + 1) ... (k + j)
            out[k, 2 * j] = float(rising * a[k + j])
            out[k, 2 * j + 1] = float(rising * b[k + j])
    return out


_SERIES = _series_matrix()
_WIDE_SERIES = _series_matrix(_WIDE_TERMS)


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
    the minimal-acceleration fit's Newton Hessian). This replaced Horner's rule per
    coefficient and nested `jax.jvp` for the derivatives: half the operations of the
    fit's lowered solver, and fits compiled 1.2-1.7 s quicker (8.3-9.3 s -> 7.0-7.5 s).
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


def series_table(s: Array, count: int = 4) -> tuple[Array, ...]:
    """`coefficient_table(s, count)` by the Taylor series alone, for `0 <= s <
    SERIES_BOUND` (`theta < 4`): `_WIDE_TERMS` terms per function by Horner's rule.

    Against exact rationals at 320 values of `s` in `[0, 16)`, float64: within 8.8e-16
    (relative) for `a`, 4.4e-16 for the others, where the two-branch table's closed
    forms and their recurrences leave up to 3.1e-14, 3.6e-13, 1.6e-12 and 2.6e-11 in
    `a''`, `b''`, `a'''` and `b'''`; float32: 4.0e-7 for `a` (cancellation of its
    terms near the bound), 2.3e-7 for the others, against the table's 1.8e-6, 5.9e-6,
    1.6e-5 and 1.3e-4 in those four. No cosine, sine, square root or division, so it is
    cheap; but it is of no use above the bound (its terms grow like `s^k / (2k)!`),
    which its caller checks (`splines._minimal._node_table`).
    """
    return tuple(_horner([float(c) for c in _WIDE_SERIES[:, j]], s) for j in range(count))


def inverse_series(s: Array) -> Array:
    """`inverse_coefficient(s)` by its Taylor series alone, for `0 <= s < INVERSE_BOUND`
    (`theta < 2`): `_WIDE_INVERSE_TERMS` terms by Horner's rule, within 1.7e-16 (relative,
    float64; the closed form 1.8e-15) and 7.3e-8 (float32, as the closed form) of exact
    rationals at 200 values of `s` in `[0, 4)`. Its radius of convergence is `s = 4
    pi^2`, where `c` has its pole; its caller checks the bound (`splines._minimal._end_table`).
    """
    return _horner(_C_WIDE, s)


def coefficients(s: Array) -> tuple[Array, Array, Array, Array]:
    """`a(s), b(s), a'(s), b'(s)` of the right Jacobian (module docstring)."""
    return coefficient_table(s, 4)


def inverse_coefficient(s: Array) -> Array:
    """`c(s) = 1/s - cot(theta/2) / (2 theta)` of `J_r^-1` (finite for `theta < 2 pi`)."""
    small, ss, th = _split(s)
    half = 0.5 * th
    closed = 1.0 / (th * th) - jnp.cos(half) / (2.0 * th * jnp.sin(half))
    return jnp.where(small, _horner(_C, ss), closed)


def _with_skew(r: Array, s: Array, first, second: Array) -> Array:
    """`I + first K + second K^2` `(..., 3, 3)` for `K = [r]x`, `s = |r|^2`; `first`,
    `second` `(...)` or scalars.

    `K^2 = r r^T - s I`, entry by entry (no batched matrix products)."""
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    diag = 1.0 - second * s
    rows = [
        [diag + second * x * x, second * x * y - first * z, second * x * z + first * y],
        [second * y * x + first * z, diag + second * y * y, second * y * z - first * x],
        [second * z * x - first * y, second * z * y + first * x, diag + second * z * z],
    ]
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


@compiled()
def right_jacobian(rotvec: ArrayLike) -> Matrix:
    """Right Jacobian of the exponential map at the rotation vector `r = rotvec`,
    `(..., 3) -> (..., 3, 3)`:

    `J_r(r) = I - (1 - cos t)/t^2 [r]x + (t - sin t)/t^3 [r]x^2`, `t = |r|` (Chirikjian
    2011, eq. 10.86; Sola et al. 2018, eqs. 143-146): for a small `d`,
    `from_rotvec(r + d) ~ multiply(from_rotvec(r), from_rotvec(J_r(r) @ d))`, and the
    body angular velocity of `from_rotvec(r(t))` is `J_r(r) r'`. Smooth everywhere,
    with exact derivatives of every order at `r = 0` (module docstring).
    """
    r = check_last(rotvec, 3, "rotvec")
    s = _norm2(r)
    a, b, _, _ = coefficients(s)
    return _with_skew(r, s, -a, b)


@compiled()
def left_jacobian(rotvec: ArrayLike) -> Matrix:
    """Left Jacobian of the exponential map at `r = rotvec`, `(..., 3) -> (..., 3, 3)`:

    `J_l(r) = I + (1 - cos t)/t^2 [r]x + (t - sin t)/t^3 [r]x^2 = J_r(-r) = J_r(r)^T`,
    `t = |r|`: for a small `d`,
    `from_rotvec(r + d) ~ multiply(from_rotvec(J_l(r) @ d), from_rotvec(r))`, and the
    world-frame angular velocity of `from_rotvec(r(t))` is `J_l(r) r'`. Also
    `J_l(r) = to_matrix(from_rotvec(r)) @ J_r(r)`.
    """
    r = check_last(rotvec, 3, "rotvec")
    s = _norm2(r)
    a, b, _, _ = coefficients(s)
    return _with_skew(r, s, a, b)


@compiled()
def right_jacobian_inverse(rotvec: ArrayLike) -> Matrix:
    """Inverse of `right_jacobian(rotvec)`, `(..., 3) -> (..., 3, 3)`, in closed form:

    `J_r(r)^-1 = I + [r]x / 2 + (1/t^2 - cot(t/2)/(2 t)) [r]x^2`, `t = |r|` (Sola et al.
    2018, eqs. 143-146): for a small `d` and `t < pi`,
    `to_rotvec(multiply(from_rotvec(r), from_rotvec(d))) ~ r + J_r(r)^-1 @ d`. Smooth
    for `t < 2 pi`; unbounded near the non-zero multiples of `2 pi`, where `J_r` is
    singular.
    """
    r = check_last(rotvec, 3, "rotvec")
    s = _norm2(r)
    return _with_skew(r, s, 0.5, inverse_coefficient(s))


@compiled()
def left_jacobian_inverse(rotvec: ArrayLike) -> Matrix:
    """Inverse of `left_jacobian(rotvec)`, `(..., 3) -> (..., 3, 3)`, in closed form:

    `J_l(r)^-1 = I - [r]x / 2 + (1/t^2 - cot(t/2)/(2 t)) [r]x^2`, `t = |r|`: for a small
    `d` and `t < pi`, `to_rotvec(multiply(from_rotvec(d), from_rotvec(r))) ~ r +
    J_l(r)^-1 @ d`. Smooth for `t < 2 pi`; unbounded near the non-zero multiples of
    `2 pi`.
    """
    r = check_last(rotvec, 3, "rotvec")
    s = _norm2(r)
    return _with_skew(r, s, -0.5, inverse_coefficient(s))
