"""Orientation from angular velocity: `q' = 1/2 (0, omega) q` (world frame) or
`q' = 1/2 q (0, omega)` (body frame), integrated on the unit sphere.

Each step of length `h` is one rotation, the fourth-order Magnus step at the two
Gauss-Legendre nodes `t + (1/2 -+ sqrt(3)/6) h` (Iserles & Norsett, "On the solution of
linear differential equations in Lie groups", 1999; Blanes, Casas, Oteo & Ros, "The
Magnus expansion and some of its applications", 2009):

    phi = h/2 (omega_1 + omega_2) + s sqrt(3)/12 h^2 omega_1 x omega_2,
    q(t + h) = Exp(phi) q(t)  (world, s = -1)   or   q(t) Exp(phi)  (body, s = +1),

with `Exp` the rotation-vector exponential (`from_rotvec`). The cross product is the
commutator of the angular velocities at the two nodes (strapdown navigation's "coning"
term); without it the step is second order. Every step is a unit quaternion times a
unit quaternion, so the result stays on the sphere without projection (each step is
renormalised only against rounding), and the global error is `O(h^4)`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._algebra import _mul, _norm2
from ._base import as_float, broadcast_batch, check_count, check_last, cross, same_dtype
from ._expmap import _exp_pure

_GAUSS = (0.5 - math.sqrt(3.0) / 6.0, 0.5 + math.sqrt(3.0) / 6.0)
_COMMUTATOR = math.sqrt(3.0) / 12.0


def integrate_angular_velocity(
    omega: Callable[[Array], ArrayLike],
    times: ArrayLike,
    q0: ArrayLike,
    *,
    frame: str = "world",
    substeps: int = 1,
) -> Float[Array, "m *batch 4"]:
    """Orientations at `times` `(m,)` of the rotation with angular velocity `omega(t)`.

    `omega` maps a scalar time to angular velocities `(..., 3)` in rad/s, in the world
    frame (`q' = 1/2 (0, omega) q`, the default) or the body frame (`frame="body"`,
    `q' = 1/2 q (0, omega)`), for example a curve's `c.angular_velocity` or an
    interpolant of gyroscope samples; it must be traceable by JAX. `q0` `(..., 4)` is the
    orientation at `times[0]` (normalised here; `times` take its dtype, as the curves'
    take their keys'). Returns `(m, *batch, 4)` with
    `result[0] = q0`, the batch that of `q0` and `omega(t)` broadcast together. Each
    interval of `times` takes `substeps` fourth-order Magnus steps (module docstring),
    two evaluations of `omega` each; the times may decrease (integration backwards).
    Differentiable in `q0`, `times` and whatever `omega` closes over, and works under
    `jax.jit` and `jax.vmap`.
    """
    if frame not in ("world", "body"):
        raise ValueError(f"`frame` must be 'world' or 'body', got {frame!r}.")
    substeps = check_count(substeps, "substeps", 1)
    if not callable(omega):
        raise ValueError(f"`omega` must be a function of time, got {type(omega).__name__}.")
    q0 = check_last(q0, 4, "q0")
    times = as_float(times, "times").astype(q0.dtype)
    if times.ndim != 1 or times.shape[0] < 1:
        raise ValueError(f"`times` must have shape (m,) with m >= 1, got shape {times.shape}.")
    sample = jax.eval_shape(omega, times[0])
    if len(sample.shape) == 0 or sample.shape[-1] != 3:
        raise ValueError(f"`omega(t)` must return shape (..., 3), got shape {tuple(sample.shape)}.")
    same_dtype("omega(t)", sample, "q0", q0)
    batch = broadcast_batch(**{"q0": q0.shape[:-1], "omega(t)": sample.shape[:-1]})
    times = eqx.error_if(times, ~jnp.all(jnp.isfinite(times)), "`times` must be finite.")
    norm2 = _norm2(q0)
    bad = ~jnp.all(jnp.isfinite(q0)) | jnp.any(norm2 == 0)
    q0 = eqx.error_if(q0, bad, "`q0` must be finite and non-zero (a rotation).")
    start = jnp.broadcast_to(q0 * jax.lax.rsqrt(norm2)[..., None], (*batch, 4))
    return _integrate(omega, times, start, frame == "world", substeps)


# One compiled program per `omega` (a plain function by identity, an equinox module such
# as a curve's bound `angular_velocity` by its arrays' shapes), shapes and options: eager
# calls of 50 intervals (4 steps each) had taken 0.19-0.28 s each, retracing the loop,
# and now take 0.9-2.4 ms after the first with the same function (3-5 ms for the bound
# `angular_velocity` of new Catmull-Rom curves of equal shapes).
@eqx.filter_jit
def _integrate(omega, times: Array, start: Array, world: bool, substeps: int) -> Array:
    sign = -1.0 if world else 1.0

    def step(q, t, h):
        w1 = jnp.asarray(omega(t + _GAUSS[0] * h))
        w2 = jnp.asarray(omega(t + _GAUSS[1] * h))
        phi = 0.5 * h * (w1 + w2) + (sign * _COMMUTATOR) * (h * h) * cross(w1, w2)
        turn = _exp_pure(0.5 * phi)
        q = _mul(turn, q) if world else _mul(q, turn)
        return q * jax.lax.rsqrt(_norm2(q))[..., None]

    def interval(q, span):
        t0, t1 = span
        h = (t1 - t0) / substeps
        q = jax.lax.fori_loop(0, substeps, lambda i, q: step(q, t0 + i * h, h), q)
        return q, q

    _, rest = jax.lax.scan(interval, start, (times[:-1], times[1:]))
    return jnp.concatenate([start[None], rest], axis=0)
