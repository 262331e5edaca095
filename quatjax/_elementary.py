"""Sine, cosine and arctangent as fused polynomials, with exact derivative rules.

XLA's CPU code runs `jnp.sin`, `jnp.cos` and `jnp.arctan2` well below the speed of
the arithmetic around them (10^5 float64 elements, 2-core CPU: a product 0.25 ms,
`sin` 0.73, `cos` 0.71, both 1.1, `arctan2` 1.5), and every exponential and
logarithm in quatjax needs them: for a Catmull-Rom sample (six exponentials, three
logarithms) they cost ~11 ms per 10^5 samples when timed alone, and replacing them
took the whole evaluation from 15 to 12 ms (back to back). The functions here are
the Cephes library's (S. L. Moshier, *Methods and Programs for Mathematical
Functions*, 1989; `sin.c`, `sinf.c`, `atan.c`): a Cody-Waite reduction by
multiples of pi/2 with pi/2 split in three parts, then the minimax polynomials on
`[-pi/4, pi/4]`; for the arctangent the ratio of the smaller to the larger
argument, reduced by `t -> (t - 1)/(t + 1)` above 0.66, and a rational approximation.
Both are elementwise arithmetic that XLA fuses into its callers: `sincos` 0.19-0.23 ms
for the same 10^5 elements, within 1 ulp of `jnp.sin` / `jnp.cos` (measured maximum
2.2e-16 absolute on `[-300, 300]`).

Domain: the reduction is exact (error below 1 ulp) for `|x| < 2^30` in float64 and
`|x| < 8192` in float32 (Cephes's limits); beyond, the result is still in `[-1, 1]`
but loses accuracy. Rotation angles here are half-angles of at most a few pi.

The derivative rules are the exact ones (`sin' = cos`, `cos' = -sin`,
`d atan2(y, x) = (x dy - y dx) / (x^2 + y^2)`), not derivatives of the
polynomials, so every order of `jax.jvp` / `jax.grad` is what `jnp.sin` would give.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array

# Cephes sin.c (double): sin r = r + r^3 P(r^2), cos r = 1 - r^2/2 + r^4 Q(r^2), |r| <= pi/4.
_SIN64 = (
    1.58962301576546568060e-10,
    -2.50507477628578072866e-8,
    2.75573136213857245213e-6,
    -1.98412698295895385996e-4,
    8.33333333332211858878e-3,
    -1.66666666666666307295e-1,
)
_COS64 = (
    -1.13585365213876817300e-11,
    2.08757008419747316778e-9,
    -2.75573141792967388112e-7,
    2.48015872888517045348e-5,
    -1.38888888888730564116e-3,
    4.16666666666665929218e-2,
)
# pi/4 = DP1 + DP2 + DP3, each with trailing zero bits so that k * DPi is exact.
_DP64 = (7.85398125648498535156e-1, 3.77489470793079817668e-8, 2.69515142907905952645e-15)
# Cephes sinf.c (single precision).
_SIN32 = (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1)
_COS32 = (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)
_DP32 = (0.78515625, 2.4187564849853515625e-4, 3.77489497744594108e-8)


def _poly(coef: tuple[float, ...], z: Array) -> Array:
    out = jnp.full_like(z, coef[0])
    for c in coef[1:]:
        out = out * z + c
    return out


@jax.custom_jvp
def sincos(x: Array) -> tuple[Array, Array]:
    """`(sin x, cos x)` elementwise, from one shared reduction (module docstring)."""
    wide = x.dtype == jnp.float64
    sin_c, cos_c, dp = (_SIN64, _COS64, _DP64) if wide else (_SIN32, _COS32, _DP32)
    k = jnp.round(x * (2.0 / math.pi))  # x = k pi/2 + r
    r = ((x - k * (2.0 * dp[0])) - k * (2.0 * dp[1])) - k * (2.0 * dp[2])
    z = r * r
    s = r + r * z * _poly(sin_c, z)
    c = 1.0 - 0.5 * z + z * z * _poly(cos_c, z)
    # quadrant k mod 4: (sin, cos) = (s, c), (c, -s), (-s, -c), (-c, s). The float
    # modulus keeps this exact for every k a float holds (an int32 cast would wrap).
    quadrant = k - 4.0 * jnp.floor(k * 0.25)
    odd = (quadrant == 1.0) | (quadrant == 3.0)
    sin_x = jnp.where(odd, c, s)
    cos_x = jnp.where(odd, s, c)
    sin_x = jnp.where(quadrant >= 2.0, -sin_x, sin_x)
    cos_x = jnp.where((quadrant == 1.0) | (quadrant == 2.0), -cos_x, cos_x)
    return sin_x, cos_x


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


# Cephes atan.c: atan x = x + x^3 P(x^2)/Q(x^2) on [0, 0.66], after the reduction
# x -> (x - 1)/(x + 1) (adding pi/4) on (0.66, 1].
_ATAN_P = (
    -8.750608600031904122785e-1,
    -1.615753718733365076637e1,
    -7.500855792314704667340e1,
    -1.228866684490136173410e2,
    -6.485021904942025371773e1,
)
_ATAN_Q = (
    1.0,
    2.485846490142306297962e1,
    1.650270098316988542046e2,
    4.328810604912902668951e2,
    4.853903996359136964868e2,
    1.945506571482613964425e2,
)
_MOREBITS = 6.123233995736765886130e-17  # pi/2 - fl(pi/2)


@jax.custom_jvp
def atan2_nonneg(y: Array, x: Array) -> Array:
    """`atan2(y, x)` in `[0, pi]` for `y >= 0`, elementwise; `atan2(0, 0) = 0`.

    The ratio of the smaller to the larger of `y`, `|x|` lies in `[0, 1]`; its
    arctangent `a` gives `a` (`y <= |x|`) or `pi/2 - a`, mirrored to `pi - .` for
    `x < 0`. 0.3 ms per 10^5 float64 elements against 1.1-1.5 for `jnp.arctan2`.
    """
    ax = jnp.abs(x)
    lo, hi = jnp.minimum(y, ax), jnp.maximum(y, ax)
    t = lo / jnp.where(hi == 0, 1.0, hi)
    upper = t > 0.66
    t = jnp.where(upper, (t - 1.0) / (t + 1.0), t)
    z = t * t
    a = t + t * z * (_poly(_ATAN_P, z) / _poly(_ATAN_Q, z))
    # pi/4 + a, pi/2 - a, pi - a with the bits of pi that a float64 pi lacks added to
    # the small term first (Cephes's order; in float32 they round away)
    a = jnp.where(upper, (a + 0.5 * _MOREBITS) + 0.25 * math.pi, a)
    a = jnp.where(y > ax, (_MOREBITS - a) + 0.5 * math.pi, a)
    return jnp.where(x < 0, (2.0 * _MOREBITS - a) + math.pi, a)


@atan2_nonneg.defjvp
def _atan2_jvp(primals, tangents):
    (y, x), (dy, dx) = primals, tangents
    return atan2_nonneg(y, x), (x * dy - y * dx) / (x * x + y * y)
