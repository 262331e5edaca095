"""Exponential and logarithm: full-quaternion exp/log, power, rotation vectors, angles.

Gradient safety. Each closed form with a removable singularity (`sin(m)/m`,
`atan2(m, w)/m`) is evaluated with the "double where" trick: the unused branch
is fed a harmless dummy value so that neither its value nor its derivative can
be NaN, and a Taylor series (in the squared angle, to the `x^6` term) takes over
below a dtype-aware threshold (`_base.series_threshold`). The series are exact
polynomials, so their first *and higher* derivatives are right too, which the
curve code relies on (angular acceleration is a second derivative).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from ._algebra import _conj, _mul, _norm2, _pair, _split
from ._base import (
    Quaternion,
    Scalar,
    Vector,
    as_float,
    broadcast_batch,
    check_last,
    compiled,
    safe_sqrt,
    series_threshold,
)
from ._elementary import atan2_nonneg, sincos


def _sinc_cos(m2: Array) -> tuple[Array, Array]:
    """`(sin(m)/m, cos(m))` for `m = sqrt(m2)`, smooth at `m2 = 0`."""
    small = m2 < series_threshold(m2.dtype)
    safe = jnp.where(small, 1.0, m2)
    m = jnp.sqrt(safe)
    # sin(m)/m = 1 - m^2/6 + m^4/120 - m^6/5040; cos m = 1 - m^2/2 + m^4/24 - m^6/720
    sinc_s = 1.0 - m2 / 6.0 * (1.0 - m2 / 20.0 * (1.0 - m2 / 42.0))
    cos_s = 1.0 - m2 / 2.0 * (1.0 - m2 / 12.0 * (1.0 - m2 / 30.0))
    sin_m, cos_m = sincos(m)
    sinc = jnp.where(small, sinc_s, sin_m / m)
    cos = jnp.where(small, cos_s, cos_m)
    return sinc, cos


def _exp_pure(v: Array) -> Array:
    """`exp((0, v)) = (cos|v|, v sin|v| / |v|)`, a unit quaternion."""
    # `jnp.sum`, not `_norm2`'s sum of slices: inside the minimal-acceleration fit's
    # forward-mode Jacobians the slices made a 1000-key fit 1.9 s instead of 0.9 s.
    sinc, cos = _sinc_cos(jnp.sum(v * v, axis=-1))
    return jnp.concatenate([cos[..., None], v * sinc[..., None]], axis=-1)


def _atan_ratio(m2: Array, w: Array) -> Array:
    """`atan2(m, w) / m` with `m = sqrt(m2) >= 0`, smooth wherever it is finite.

    Near the positive real axis (`m << w`) it is the series of `atan(r)/(r w)`,
    `r = m/w`: `(1 - r^2/3 + r^4/5 - r^6/7) / w`, valid for either sign of the
    scalar's size but used only for `w > 0` (the `2/w` of the rotation-vector
    derivative is what kornia#4246 hard-coded as 2). On the negative real axis
    (`m = 0`, `w < 0`) the value is infinite: callers handle that point.
    """
    w2 = w * w
    small = (m2 < series_threshold(m2.dtype) * w2) & (w > 0)
    r2 = jnp.where(small, m2 / jnp.where(small, w2, 1.0), 0.0)
    w_safe = jnp.where(small, w, 1.0)
    series = (1.0 - r2 * (1.0 / 3.0 - r2 * (1.0 / 5.0 - r2 / 7.0))) / w_safe
    m_safe = jnp.sqrt(jnp.where(small | (m2 == 0), 1.0, m2))
    closed = atan2_nonneg(m_safe, jnp.where(small, 1.0, w)) / m_safe
    return jnp.where(small, series, closed)


def _log_unit_vec(q: Array) -> Array:
    """Vector part of `log(q / |q|)`: `u atan2(|v|, w)`, `(..., 3)`.

    At `q = -|q|` (the negative real axis) the axis is undefined; we return
    `pi` along `x`, numpy-quaternion's choice.
    """
    w = q[..., 0]
    v = q[..., 1:]
    m2 = jnp.sum(v * v, axis=-1)
    coef = _atan_ratio(m2, w)
    neg_real = (m2 == 0) & (w < 0)
    out = v * jnp.where(neg_real, 0.0, coef)[..., None]
    pi_x = jnp.asarray([math.pi, 0.0, 0.0], dtype=q.dtype)
    return jnp.where(neg_real[..., None], pi_x, out)


def _safe_log_norm(n2: Array) -> Array:
    return 0.5 * jnp.log(n2)


@compiled()
def exp(q: ArrayLike) -> Quaternion:
    """Quaternion exponential of a full quaternion `q = (d, m u)`, `|u| = 1`:

    `exp(q) = e^d (cos m, u sin m)`.

    Smooth everywhere, including `m = 0` (values and all derivatives, via series).
    A pure quaternion `(0, theta/2 n)` exponentiates to the rotation by `theta`
    about `n`.
    """
    q = check_last(q, 4, "q")
    return jnp.exp(q[..., :1]) * _exp_pure(q[..., 1:])


@compiled()
def log(q: ArrayLike) -> Quaternion:
    """Quaternion logarithm, the principal branch:

    `log(q) = (ln|q|, u atan2(|v|, w))` for `q = (w, v)`, `v = |v| u`.

    Inverse of `exp` for vector parts of norm below `pi`. Smooth at the
    identity (values and derivatives). On the negative real axis the axis is
    undefined and `x` is returned (`log(-1) = (0, pi, 0, 0)`); no gradient is
    meaningful there.
    """
    q = check_last(q, 4, "q")
    return jnp.concatenate([_safe_log_norm(_norm2(q))[..., None], _log_unit_vec(q)], axis=-1)


@compiled()
def power(q: ArrayLike, t: ArrayLike) -> Quaternion:
    """`q^t = exp(t log q)`; `t` broadcasts against the batch shape of `q`.

    For a unit quaternion, the rotation about the same axis by `t` times the
    angle (principal branch: the angle of `q` taken in `[0, 2 pi)` on S^3).
    """
    q = check_last(q, 4, "q")
    t = as_float(t, "t").astype(q.dtype)  # (the exponent follows the quaternion's dtype)
    broadcast_batch(q=q.shape[:-1], t=t.shape)
    return exp(t[..., None] * log(q))


def _canon_sign(q: Array) -> Array:
    """+-1 so that `sign * q` has `w > 0`, ties broken by the first non-zero of x, y, z."""
    w, x, y, z = _split(q)
    s = jnp.where(z != 0, jnp.sign(z), 1.0)
    s = jnp.where(y != 0, jnp.sign(y), s)
    s = jnp.where(x != 0, jnp.sign(x), s)
    return jnp.where(w != 0, jnp.sign(w), s)


@compiled()
def from_rotvec(r: ArrayLike) -> Quaternion:
    """Unit quaternion of the rotation vector `r = theta n` (radians):

    `q = (cos(theta/2), n sin(theta/2)) = exp((0, r/2))`. Smooth at `r = 0`.
    """
    r = check_last(r, 3, "r")
    return _exp_pure(0.5 * r)


@compiled()
def to_rotvec(q: ArrayLike) -> Vector:
    """Rotation vector `theta n` with `theta` in `[0, pi]` (as SciPy's `as_rotvec`).

    `q` need not be normalised. `q` and `-q` give the same vector; at exactly
    180 degrees (`w = 0`) the sign is the one `canonicalize` picks. The derivative
    at the identity is `2/w` times the identity matrix, right for unnormalised
    and negative-scalar input alike.
    """
    q = check_last(q, 4, "q")
    q = q * _canon_sign(q)[..., None]
    return 2.0 * _log_unit_vec(q)


@compiled()
def angle(q: ArrayLike) -> Scalar:
    """Rotation angle in `[0, pi]`: `2 atan2(|v|, |w|)`.

    `angle` is not differentiable at 0 (a cone, like `|x|`) nor at `pi` (a fold);
    there the gradient is the zero subgradient. `angle(q)**2` is smooth at the
    identity and its gradient there is exactly zero.
    """
    q = check_last(q, 4, "q")
    return 2.0 * atan2_nonneg(safe_sqrt(_norm2(q[..., 1:])), jnp.abs(q[..., 0]))


@compiled()
def distance(p: ArrayLike, q: ArrayLike) -> Scalar:
    """Geodesic distance between two rotations, `angle(p^-1 q)` in `[0, pi]`.

    Symmetric, sign-invariant (`distance(p, -q) == distance(p, q)`), and
    computed as `2 atan2(|vec(p* q)|, |p . q|)` for accuracy at small angles.
    """
    p, q = _pair(p, q)
    r = _mul(_conj(p), q)
    return 2.0 * atan2_nonneg(safe_sqrt(_norm2(r[..., 1:])), jnp.abs(r[..., 0]))


@compiled()
def from_axis_angle(axis: ArrayLike, angle: ArrayLike) -> Quaternion:
    """Rotation by `angle` (radians) about `axis` (normalised here; must be non-zero).

    `q = (cos(angle/2), sin(angle/2) axis/|axis|)`; `angle` broadcasts against
    the batch shape of `axis`. A zero `axis` has no direction: NaN there (all four
    entries; `w` had been `cos(angle/2)` beside NaNs).
    """
    axis = check_last(axis, 3, "axis")
    angle = as_float(angle, "angle").astype(axis.dtype)  # (follows the axis' dtype)
    batch = broadcast_batch(axis=axis.shape[:-1], angle=angle.shape)
    n2 = _norm2(axis)
    n = axis / jnp.sqrt(jnp.where(n2 == 0, 1.0, n2))[..., None]  # (a zero axis: NaN below)
    sin, cos = sincos(0.5 * angle)
    # (to the common batch: a batch of axes with one angle had failed to concatenate)
    cos, sin = (jnp.broadcast_to(x, batch) for x in (cos, sin))
    q = jnp.concatenate([cos[..., None], sin[..., None] * n], axis=-1)
    return jnp.where((n2 == 0)[..., None], jnp.nan, q)


@compiled()
def to_axis_angle(q: ArrayLike) -> tuple[Vector, Scalar]:
    """`(axis, angle)` with a unit `axis` and `angle` in `[0, pi]`.

    At the identity the axis is undefined and `[1, 0, 0]` is returned.
    """
    q = check_last(q, 4, "q")
    q = q * _canon_sign(q)[..., None]
    v = q[..., 1:]
    m = safe_sqrt(_norm2(v))
    zero = m == 0
    axis = v / jnp.where(zero, 1.0, m)[..., None]
    ex = jnp.asarray([1.0, 0.0, 0.0], dtype=q.dtype)
    axis = jnp.where(zero[..., None], ex, axis)
    return axis, 2.0 * atan2_nonneg(m, q[..., 0])
