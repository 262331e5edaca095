"""Quaternion algebra: the Hamilton product, conjugate, inverse, norms.

Streaming kernels (`multiply`, `conjugate`, `normalize`) work on the trailing
axis with component arithmetic that XLA fuses into one loop (no `vmap` of a
scalar function). How the components are addressed matters more than the
flop count on XLA's CPU backend, where the minor dimension is only 4 wide
(measured at 10^6 elements against a jitted `a + b`, 2-core CPU, f32/f64):

- `stack` of four component expressions: 1.5-2.5x the floor.
- `q[..., idx] * sign` (a constant signed permutation per basis element):
  0.7-1.0x, but its transpose is a scatter: reverse mode 25-70x.
- explicit `q[..., i:i+1]` slices and `concatenate`: 1.7x (no gain).
- a `(4, 16)` matrix of signed permutations (one `dot`): 7-10x.

So `_mul` computes its value with the signed permutations and its JVP with
the stacked form (whose transpose is cheap): 0.7-1.0x forward, 2.5-4x for a
gradient (it was 2.6-5.5x). `jnp.sum(q * q, -1)` is a reduction over the
4-wide minor axis (1.6-2.4x for `normalize`); adding the four squared slices
is 0.8-1.0x.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from ._base import (
    Quaternion,
    Scalar,
    broadcast_batch,
    check_last,
    compiled,
    float_dtype,
    safe_sqrt,
    same_dtype,
)


def _split(q: Array):
    return q[..., 0], q[..., 1], q[..., 2], q[..., 3]


# p q = p_w q + p_x (i q) + p_y (j q) + p_z (k q), and left multiplication by a
# basis element is a signed permutation of q's components: (i q) = sign * q[idx].
_LEFT_IDX = ((1, 0, 3, 2), (2, 3, 0, 1), (3, 2, 1, 0))
_LEFT_SIGN = ((-1.0, 1.0, -1.0, 1.0), (-1.0, 1.0, 1.0, -1.0), (-1.0, -1.0, 1.0, 1.0))


@jax.custom_jvp
def _mul(p: Array, q: Array) -> Array:
    """Hamilton product on `(..., 4)` arrays (see the module docstring for the form)."""
    out = p[..., 0:1] * q
    for k in range(3):
        sign = jnp.asarray(_LEFT_SIGN[k], dtype=q.dtype)
        out = out + p[..., k + 1 : k + 2] * (q[..., _LEFT_IDX[k]] * sign)
    return out


@_mul.defjvp
def _mul_jvp(primals, tangents):
    p, q = primals
    dp, dq = tangents
    return _mul(p, q), _mul_stacked(dp, q) + _mul_stacked(p, dq)


def _mul_stacked(p: Array, q: Array) -> Array:
    pw, px, py, pz = _split(p)
    qw, qx, qy, qz = _split(q)
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def _conj(q: Array) -> Array:
    return q * jnp.asarray([1, -1, -1, -1], dtype=q.dtype)


def _pair(p: ArrayLike, q: ArrayLike, names=("p", "q")) -> tuple[Array, Array]:
    p = check_last(p, 4, names[0])
    q = check_last(q, 4, names[1])
    same_dtype(names[0], p, names[1], q)
    broadcast_batch(**{names[0]: p.shape[:-1], names[1]: q.shape[:-1]})
    return p, q


@compiled()
def multiply(p: ArrayLike, q: ArrayLike) -> Quaternion:
    """Hamilton product `p q`.

    With `p = (a, u)` and `q = (b, v)`: `p q = (ab - u.v, a v + b u + u x v)`.
    For unit quaternions this is composition, `to_matrix(p q) ==
    to_matrix(p) @ to_matrix(q)`: `q` is applied first, then `p`.

    **Arguments:** `p`, `q`: quaternions `(..., 4)`, scalar first; batch shapes broadcast.

    **Returns:** `(..., 4)`.
    """
    p, q = _pair(p, q)
    return _mul(p, q)


@compiled()
def conjugate(q: ArrayLike) -> Quaternion:
    """Conjugate `q* = (w, -x, -y, -z)`; the inverse rotation for unit `q`."""
    return _conj(check_last(q, 4, "q"))


def _norm2(q: Array) -> Array:
    """`|q|^2` over the trailing axis (any width), as a sum of squared slices."""
    out = q[..., 0] * q[..., 0]
    for i in range(1, q.shape[-1]):
        out = out + q[..., i] * q[..., i]
    return out


@compiled()
def norm(q: ArrayLike) -> Scalar:
    """Euclidean norm `|q| = sqrt(w^2 + x^2 + y^2 + z^2)`, `(...,)`.

    The gradient at `q = 0` is the zero subgradient (not NaN).
    """
    return safe_sqrt(_norm2(check_last(q, 4, "q")))


@compiled()
def normalize(q: ArrayLike) -> Quaternion:
    """`q / |q|`. A zero quaternion has no direction and gives NaN."""
    q = check_last(q, 4, "q")
    return q * jax.lax.rsqrt(_norm2(q))[..., None]


@compiled()
def inverse(q: ArrayLike) -> Quaternion:
    """Multiplicative inverse `q^-1 = q* / |q|^2`, for any non-zero quaternion."""
    q = check_last(q, 4, "q")
    return _conj(q) / _norm2(q)[..., None]


@compiled()
def dot(p: ArrayLike, q: ArrayLike) -> Scalar:
    """Four-dimensional dot product `p . q`; `cos(theta/2)` of the relative rotation."""
    p, q = _pair(p, q)
    return jnp.sum(p * q, axis=-1)


def identity(shape: tuple[int, ...] = (), dtype=jnp.float32) -> Quaternion:
    """The identity rotation `[1, 0, 0, 0]`, broadcast to `shape + (4,)`."""
    if isinstance(shape, int):
        shape = (shape,)
    one = jnp.asarray([1, 0, 0, 0], dtype=float_dtype(dtype))
    return jnp.broadcast_to(one, tuple(shape) + (4,))
