"""Closed-form kinematics of `q = Exp(r)` (rotation vector `r`): the right Jacobian
solved, and the body rates.

With `K = [r]x`, `theta = |r|`, `s = theta^2` and the coefficients `a(s)`, `b(s)`,
`c(s)` of `quatjax._jacobians` (`J_r(r) = I - a K + b K^2`, `J_r(r)^-1 = I + K/2 +
c K^2`), the body angular velocity of `t -> Exp(r(t))` is `omega = J_r(r) r'` and,
with `x = r x r'`, its derivative is

    omega' = J_r(r) r'' + 2 (r . r') (-a'(s) x + b'(s) r x x) + b(s) r' x x

(differentiate each term of `J_r r'`; `d/dt a(s) = 2 a'(s) (r . r')`, so no
`theta` appears and nothing is singular at `r = 0`). This replaced a nested
`jax.jvp` through the quaternion exponential (3 to 5x more operations in the
compiled residual, and most of the fit's compile time).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from .._jacobians import coefficients, inverse_coefficient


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
