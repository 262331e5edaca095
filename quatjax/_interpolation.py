"""Interpolation between two rotations: lerp, nlerp and slerp."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from . import _soa
from ._algebra import _norm2, _pair
from ._base import Quaternion, as_float, broadcast_batch, compiled


def _prepare(p, q, t) -> tuple[Array, Array, Array]:
    p, q = _pair(p, q)
    # The interpolation parameter follows the quaternions' dtype.
    t = as_float(t, "t").astype(p.dtype)
    broadcast_batch(p=p.shape[:-1], q=q.shape[:-1], t=t.shape)
    return p, q, t


def _shorter(p: Array, q: Array) -> Array:
    """`q` or `-q`, whichever is nearer `p` on S^3 (the shorter arc)."""
    d = jnp.sum(p * q, axis=-1, keepdims=True)
    return jnp.where(d < 0, -q, q)


@compiled()
def lerp(p: ArrayLike, q: ArrayLike, t: ArrayLike) -> Quaternion:
    """Entrywise linear interpolation `(1 - t) p + t q` (not unit in general)."""
    p, q, t = _prepare(p, q, t)
    t = t[..., None]
    return (1.0 - t) * p + t * q


@compiled("shortest")
def nlerp(p: ArrayLike, q: ArrayLike, t: ArrayLike, shortest: bool = True) -> Quaternion:
    """Normalised lerp: `normalize((1 - t) p + t q)`, on the shorter arc by default.

    Cheap and on the right path, but its angular speed is not constant (fastest
    mid-way); see `slerp`. Undefined (NaN) when `p == -q` with `shortest=False`
    at `t = 1/2`.
    """
    p, q, t = _prepare(p, q, t)
    if shortest:
        q = _shorter(p, q)
    t = t[..., None]
    r = (1.0 - t) * p + t * q
    return r / jnp.sqrt(_norm2(r))[..., None]


@compiled("shortest")
def slerp(p: ArrayLike, q: ArrayLike, t: ArrayLike, shortest: bool = True) -> Quaternion:
    """Spherical linear interpolation (Shoemake 1985), constant angular speed:

    `slerp(p, q, t) = (q p^-1)^t p = exp(t log(q p^-1)) p`,

    equal to `[sin((1-t) W) p + sin(t W) q] / sin W` with `cos W = p . q` for
    unit input. With `shortest=True`, `q` is replaced by `-q` when `p . q < 0`
    (the same rotation, the shorter arc). Computed through the gradient-safe
    log/exp, so `slerp(p, p, t) == p` and `slerp(p, -p, t) == p` exactly, with
    correct gradients; the sine form divides by `sin W = 0` there (and fastquat's
    fallback for nearly equal keys returns `q` at `t = 1` only approximately).
    `t` outside `[0, 1]` extrapolates along the same great circle.
    """
    p, q, t = _prepare(p, q, t)
    # On component arrays (see `_soa`): 21-31x a jitted `a + b` at 10^6 elements
    # against 31-46x on `(..., 4)` arrays (float32/float64, 2-core CPU, measured).
    ps, qs = _soa.split(p), _soa.split(q)
    if shortest:
        sign = jnp.where(_soa.dot(ps, qs) < 0, -1.0, 1.0).astype(p.dtype)
        qs = tuple(sign * c for c in qs)
    # q p^-1 = q p* / |p|^2; the log of its unit part is scale-free.
    r = _soa.mul(qs, _soa.conj(ps))
    scale = (_soa.dot(qs, qs) / _soa.dot(ps, ps)) ** (0.5 * t)
    step = _soa.exp_pure(_soa.scale(_soa.log_unit(r), t))
    return _soa.join(tuple(scale * c for c in _soa.mul(step, ps)))
