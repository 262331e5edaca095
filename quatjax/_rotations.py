"""Rotations: acting on vectors, canonical signs, sampling, means and alignment."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

from ._algebra import _norm2
from ._base import (
    Quaternion,
    Scalar,
    Vector,
    as_float,
    broadcast_batch,
    check_last,
    compiled,
    cross,
    float_dtype,
    same_dtype,
)
from ._conversions import davenport, eigvec_tangent, to_matrix
from ._expmap import _canon_sign


@compiled()
def rotate(q: ArrayLike, v: ArrayLike) -> Vector:
    """Rotate vectors `v` `(..., 3)` by `q`: the vector part of `q (0, v) q^-1`.

    For unit `q` this is `q (0, v) q*`; `to_matrix(q) @ v == rotate(q, v)`.
    Computed as `v + w t + u x t` with `t = 2 (u x v) / |q|^2` (`q = (w, u)`), 15
    multiply-adds fewer than two Hamilton products and exact for unnormalised `q`.
    Written on component slices, joined once: 1.2-1.9x a jitted `a + b` at 10^6
    elements (gradient 2.0-2.8x), against 2.9-4.2x (gradient 27-42x) with
    `jnp.cross` and 3.1-3.6x with `_base.cross` twice (measured, float32/float64).
    """
    q = check_last(q, 4, "q")
    v = check_last(v, 3, "v")
    same_dtype("q", q, "v", v)
    broadcast_batch(q=q.shape[:-1], v=v.shape[:-1])
    qw, qx, qy, qz = (q[..., i : i + 1] for i in range(4))
    vx, vy, vz = (v[..., i : i + 1] for i in range(3))
    s = 2.0 / (qw * qw + qx * qx + qy * qy + qz * qz)
    tx, ty, tz = (qy * vz - qz * vy) * s, (qz * vx - qx * vz) * s, (qx * vy - qy * vx) * s
    return jnp.concatenate(
        [
            vx + qw * tx + qy * tz - qz * ty,
            vy + qw * ty + qz * tx - qx * tz,
            vz + qw * tz + qx * ty - qy * tx,
        ],
        axis=-1,
    )


@compiled()
def canonicalize(q: ArrayLike) -> Quaternion:
    """The representative of `{q, -q}` with `w > 0`; for `w == 0`, the first
    non-zero of `x, y, z` is made positive (so the choice is deterministic)."""
    q = check_last(q, 4, "q")
    return q * _canon_sign(q)[..., None]


def random(key, shape: tuple[int, ...] = (), dtype=jnp.float32) -> Quaternion:
    """Rotations uniformly distributed on SO(3) (Haar measure), `shape + (4,)`.

    A standard normal 4-vector is isotropic, so its direction is uniform on
    S^3, which double-covers SO(3) uniformly (Shoemake, Graphics Gems III, 1992).
    """
    if isinstance(shape, int):
        shape = (shape,)
    g = jax.random.normal(key, tuple(shape) + (4,), dtype=float_dtype(dtype))
    return g * jax.lax.rsqrt(_norm2(g))[..., None]


@compiled()
def from_two_vectors(u: ArrayLike, v: ArrayLike) -> Quaternion:
    """The minimal rotation (about `u x v`) taking the direction of `u` to that of `v`.

    `q = normalize(|u||v| + u.v, u x v)` (the half-way quaternion). For
    opposite vectors the axis is any perpendicular one: we use `u x e`, with `e`
    the coordinate axis least aligned with `u`. A zero `u` or `v` has no direction:
    NaN there (SciPy's `align_vectors` of one pair raises on it), in that entry only.
    """
    u = check_last(u, 3, "u")
    v = check_last(v, 3, "v")
    same_dtype("u", u, "v", v)
    batch = broadcast_batch(u=u.shape[:-1], v=v.shape[:-1])
    u = jnp.broadcast_to(u, batch + (3,))
    v = jnp.broadcast_to(v, batch + (3,))
    nu = jnp.sqrt(jnp.sum(u * u, axis=-1))
    nv = jnp.sqrt(jnp.sum(v * v, axis=-1))
    w = nu * nv + jnp.sum(u * v, axis=-1)
    axis = cross(u, v)
    q = jnp.concatenate([w[..., None], axis], axis=-1)
    # Opposite (or nearly: relative size below eps) vectors: a 180-degree turn.
    eps = jnp.finfo(u.dtype).eps
    opposite = w <= 10 * eps * nu * nv
    e = jnp.eye(3, dtype=u.dtype)[jnp.argmin(jnp.abs(u), axis=-1)]
    perp = cross(u, e)
    q_opp = jnp.concatenate([jnp.zeros_like(w)[..., None], perp], axis=-1)
    q = jnp.where(opposite[..., None], q_opp, q)
    q = q * jax.lax.rsqrt(_norm2(q))[..., None]
    # (a zero `v` had given a half turn about `u x e`, a zero `u` NaN by 0 / 0)
    return jnp.where(((nu == 0) | (nv == 0))[..., None], jnp.nan, q)


@jax.custom_jvp
def _top_eigvec(k: Array) -> Array:
    """Unit eigenvector of the largest eigenvalue of the symmetric 4x4 `k`, `w >= 0`.

    Custom JVP: `dv = (lam I - K + v v^T)^-1 (I - v v^T) dK v`, which needs only the
    top eigenvalue to be simple. `eigh`'s own JVP divides by every eigenvalue
    gap, so the repeated lower eigenvalues of exact data (the mean of equal
    rotations has spectrum `(N, 0, 0, 0)`) made its gradient NaN.
    """
    _, vecs = jnp.linalg.eigh(k)
    q = vecs[..., :, -1]
    return q * _canon_sign(q)[..., None]


@_top_eigvec.defjvp
def _top_eigvec_jvp(primals, tangents):
    (k,), (dk,) = primals, tangents
    v = _top_eigvec(k)
    return v, eigvec_tangent(k, v, dk)


def _non_negative(weights) -> None:
    """Raise `ValueError` where concrete `weights` have a negative entry (as SciPy does);
    traced ones (inside a `jit`, `vmap` or `grad`) cannot be read, and the functions
    that take them return NaN there instead (`_undetermined`)."""
    if weights is None:
        return
    try:
        w = np.asarray(weights)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return
    if w.dtype.kind in "biuf" and np.any(w < 0):
        raise ValueError(f"`weights` must be non-negative, got a smallest entry of {w.min()}.")


def _undetermined(w: Array, axis) -> Array:
    """Where the weights `w` determine no rotation along `axis`: a negative one, or none
    positive (NaN weights too)."""
    return jnp.any(w < 0, axis=axis) | ~(jnp.sum(w, axis=axis) > 0)


def _weighted_top_eigvec(k: Array, bad: Array) -> Array:
    """`_top_eigvec(k)`, NaN where `bad` (weights negative, or all zero: no rotation is
    determined). There the eigenvector is taken of a matrix with a simple top eigenvalue
    instead, so that no NaN reaches the derivatives of the others."""
    safe = jnp.zeros(k.shape[-2:], k.dtype).at[0, 0].set(1.0)
    v = _top_eigvec(jnp.where(bad[..., None, None], safe, k))
    return jnp.where(bad[..., None], jnp.nan, v)


@compiled("axis", before=lambda q, weights=None, axis=0: _non_negative(weights))
def mean(q: ArrayLike, weights: ArrayLike | None = None, axis: int = 0) -> Quaternion:
    """Chordal L2 mean along `axis`, as SciPy's `Rotation.mean`.

    The rotation minimising `sum_i w_i |R - R_i|_F^2`: the top eigenvector of
    `sum_i w_i q_i q_i^T` (Markley, Cheng, Crassidis & Oshman 2007, "Averaging
    quaternions"), independent of the signs of the `q_i`. Returned canonical
    (`w >= 0`). Its gradient is finite whenever the top eigenvalue is simple.

    **Arguments:** `q` `(..., 4)`; `weights` broadcastable to `q.shape[:-1]`,
    non-negative; `axis`: the batch axis to reduce (an int or a tuple).

    An empty set (length 0 along `axis`) and, where they can be read (not traced),
    negative `weights` raise `ValueError`, as in SciPy. Traced weights that are
    negative, or all zero (where SciPy returns an arbitrary rotation), give NaN.
    """
    q = check_last(q, 4, "q")
    batch_nd = q.ndim - 1
    axes = (axis,) if isinstance(axis, int) else tuple(axis)
    for a in axes:
        if not -batch_nd <= a < batch_nd:
            raise ValueError(
                f"`axis` {a} is out of range for `q` of batch shape {tuple(q.shape[:-1])}."
            )
    axes = tuple(a % batch_nd for a in axes)
    for a in axes:
        if q.shape[a] == 0:
            raise ValueError(
                "The mean of an empty set of rotations is undefined: `q` of batch shape "
                f"{tuple(q.shape[:-1])} has length 0 along axis {a}."
            )
    if weights is None:
        w = jnp.ones(q.shape[:-1], dtype=q.dtype)
    else:
        w = as_float(weights, "weights")
        same_dtype("q", q, "weights", w)
        try:
            w = jnp.broadcast_to(w, q.shape[:-1])
        except ValueError:
            raise ValueError(
                f"`weights` of shape {tuple(w.shape)} does not broadcast to the batch "
                f"shape {tuple(q.shape[:-1])} of `q`."
            ) from None
    m = jnp.sum((w[..., None, None] * q[..., :, None]) * q[..., None, :], axis=axes)
    return _weighted_top_eigvec(m, _undetermined(w, axes))


@compiled(before=lambda a, b, weights=None: _non_negative(weights))
def align_vectors(
    a: ArrayLike, b: ArrayLike, weights: ArrayLike | None = None
) -> tuple[Quaternion, Scalar]:
    """The rotation that best maps the vectors `b` onto `a` (Wahba's problem).

    Minimises `sum_i w_i |a_i - R b_i|^2` over rotations, as SciPy's
    `Rotation.align_vectors`, and returns `(q, rssd)` with `rssd` the root of
    that weighted sum (at the optimum). Solved by Davenport's q-method: `q` is
    the top eigenvector of `K(B)`, `B = sum_i w_i a_i b_i^T`. For a single pair of
    vectors the problem is degenerate and the minimal rotation
    (`from_two_vectors(b, a)`) is returned, as SciPy does.

    **Arguments:** `a`, `b`: `(..., N, 3)`, `N >= 1`; `weights`: `(..., N)`
    non-negative.

    Negative `weights` raise `ValueError` where they can be read (not traced), as in
    SciPy. Traced weights that are negative, or all zero (where SciPy returns an
    arbitrary rotation), give NaN; so do vectors that determine no rotation at all
    (`B = 0`: every pair has a zero vector or a zero weight).
    """
    a = check_last(a, 3, "a")
    b = check_last(b, 3, "b")
    same_dtype("a", a, "b", b)
    if a.ndim < 2 or b.ndim < 2 or a.shape[-2] != b.shape[-2] or a.shape[-2] == 0:
        raise ValueError(
            "`a` and `b` must have shape (..., N, 3) with the same N >= 1, got shapes "
            f"{tuple(a.shape)} and {tuple(b.shape)}."
        )
    batch = broadcast_batch(a=a.shape[:-2], b=b.shape[:-2])
    n = a.shape[-2]
    if weights is None:
        w = jnp.ones(batch + (n,), dtype=a.dtype)
    else:
        w = as_float(weights, "weights")
        same_dtype("a", a, "weights", w)
        if w.ndim == 0 or w.shape[-1] != n:
            raise ValueError(f"`weights` must have shape (..., {n}), got shape {tuple(w.shape)}.")
    bad = _undetermined(w, -1)
    if n == 1:
        q = from_two_vectors(b[..., 0, :], a[..., 0, :])
        q = jnp.where(bad[..., None], jnp.nan, q)
    else:
        bmat = jnp.einsum("...n,...ni,...nj->...ij", w, a, b)
        # (`B = 0` had given the top eigenvector of `K = 0`: an arbitrary rotation)
        bad = bad | jnp.all(bmat == 0, axis=(-2, -1))
        q = _weighted_top_eigvec(davenport(bmat), jnp.broadcast_to(bad, bmat.shape[:-2]))
    rb = jnp.einsum("...ij,...nj->...ni", to_matrix(q), b)
    resid = jnp.sum(w * jnp.sum((a - rb) ** 2, axis=-1), axis=-1)
    zero = resid <= 0
    return q, jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, resid)))
