"""Conversions between quaternions and matrices, Euler angles and scalar-last arrays."""

from __future__ import annotations

import math
import re

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from ._algebra import _mul, _norm2, _split
from ._base import Matrix, Quaternion, Vector, check_last, check_matrix, compiled, safe_sqrt
from ._elementary import atan2_nonneg, sincos


@compiled()
def to_matrix(q: ArrayLike) -> Matrix:
    """Rotation matrix `R` with `R @ v == rotate(q, v)`, shape `(..., 3, 3)`.

    `q` need not be unit: the matrix of `q / |q|` is returned (`s = 2/|q|^2`):
    `R = I + s w [v]x + s [v]x^2`.
    """
    q = check_last(q, 4, "q")
    w, x, y, z = _split(q)
    s = 2.0 / _norm2(q)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    rows = [
        [1.0 - yy - zz, xy - wz, xz + wy],
        [xy + wz, 1.0 - xx - zz, yz - wx],
        [xz - wy, yz + wx, 1.0 - xx - yy],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _markley(m: Array) -> Array:
    """Quaternion of an orthogonal matrix by Markley's best-conditioned branch.

    Of the four algebraically equivalent formulas, the one whose leading entry
    (`1 + tr`, or `1 - tr + 2 m_ii`) is largest divides by the largest number, so
    it is accurate for every rotation, 180-degree turns included
    (F. L. Markley, "Unit quaternion from rotation matrix", JGCD 31(2), 2008).
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack(
        [
            jnp.stack([m21 - m12, 1.0 - tr + 2.0 * m00, m10 + m01, m20 + m02], axis=-1),
            jnp.stack([m02 - m20, m10 + m01, 1.0 - tr + 2.0 * m11, m21 + m12], axis=-1),
            jnp.stack([m10 - m01, m20 + m02, m21 + m12, 1.0 - tr + 2.0 * m22], axis=-1),
            jnp.stack([1.0 + tr, m21 - m12, m02 - m20, m10 - m01], axis=-1),
        ],
        axis=-2,
    )
    choice = jnp.argmax(jnp.stack([m00, m11, m22, tr], axis=-1), axis=-1)
    q = jnp.take_along_axis(cands, choice[..., None, None], axis=-2)[..., 0, :]
    return q * jax.lax.rsqrt(_norm2(q))[..., None]


def davenport(b: Array) -> Array:
    """Davenport's symmetric 4x4 `K` with `q^T K q = tr(R(q)^T B)` (scalar first).

    `K = [[tr B, z^T], [z, B + B^T - tr(B) I]]`, `z = (B21 - B12, B02 - B20, B10 - B01)`.
    """
    tr = b[..., 0, 0] + b[..., 1, 1] + b[..., 2, 2]
    z = jnp.stack(
        [b[..., 2, 1] - b[..., 1, 2], b[..., 0, 2] - b[..., 2, 0], b[..., 1, 0] - b[..., 0, 1]],
        axis=-1,
    )
    s = b + jnp.swapaxes(b, -1, -2) - tr[..., None, None] * jnp.eye(3, dtype=b.dtype)
    top = jnp.concatenate([tr[..., None], z], axis=-1)[..., None, :]
    bottom = jnp.concatenate([z[..., :, None], s], axis=-1)
    return jnp.concatenate([top, bottom], axis=-2)


def eigvec_tangent(k: Array, v: Array, dk: Array) -> Array:
    """Tangent of the unit top eigenvector `v` of the symmetric `k` along `dk`.

    `dv = (lam I - K + v v^T)^-1 (I - v v^T) dK v` with `lam = v^T K v`: first-order
    perturbation theory, well defined whenever the top eigenvalue is simple (the
    `v v^T` term makes the matrix invertible without a pseudo-inverse).
    """
    lam = jnp.einsum("...i,...ij,...j->...", v, k, v)
    vvt = v[..., :, None] * v[..., None, :]
    eye = jnp.eye(k.shape[-1], dtype=k.dtype)
    lhs = lam[..., None, None] * eye - k + vvt
    rhs = jnp.einsum("...ij,...jk,...k->...i", eye - vvt, dk, v)
    return jnp.linalg.solve(lhs, rhs[..., None])[..., 0]


_MAX_POWER_STEPS = 200


def _nearest(m: Array, q0: Array) -> Array:
    """Refine `q0` to the quaternion of the rotation nearest `m` (Frobenius norm).

    The nearest rotation maximises `tr(R^T M) = q^T K q`, so it is the top
    eigenvector of Davenport's `K` (Bar-Itzhack 2000): the same rotation as
    SciPy's SVD projection `U V^T`. Power iteration on `K + s I`, with
    `s = |M|_F / sqrt(3)` (which keeps the top eigenvalue dominant for any `M`),
    started from Markley's estimate: for an orthogonal `M` the spectrum of
    `K + I` is `(4, 0, 0, 0)` and one step is exact; for noise of size `e` each
    step divides the error by about `e / 4`. Iterates to a fixed point (at most
    200 steps, reached only for matrices whose top eigenvalues nearly tie, where
    the nearest rotation itself is ill-determined).
    """
    k = davenport(m)
    s = jnp.sqrt(jnp.sum(m * m, axis=(-2, -1)) / 3.0)
    k = k + s[..., None, None] * jnp.eye(4, dtype=m.dtype)
    tol = 4 * float(jnp.finfo(m.dtype).eps)

    def step(q):
        q = jnp.einsum("...ij,...j->...i", k, q)
        return q * jax.lax.rsqrt(_norm2(q))[..., None]

    def cond(state):
        i, _, change = state
        return (i < _MAX_POWER_STEPS) & (change > tol)

    def body(state):
        i, q, _ = state
        q_new = step(q)
        # `initial=0` keeps an empty batch `(0, 3, 3)` valid (a max over no entries).
        return i + 1, q_new, jnp.max(jnp.abs(q_new - q), initial=0.0)

    init = (jnp.asarray(0), step(q0), jnp.asarray(jnp.inf, m.dtype))
    return jax.lax.while_loop(cond, body, init)[1]


@jax.custom_jvp
def _from_matrix(m: Array) -> Array:
    q0 = _markley(m)
    gram = jnp.einsum("...ij,...kj->...ik", m, m) - jnp.eye(3, dtype=m.dtype)
    tol = 1e-12 if m.dtype == jnp.float64 else 1e-6
    orthogonal = jnp.all(jnp.abs(gram) <= tol)
    return jax.lax.cond(orthogonal, lambda: q0, lambda: _nearest(m, q0))


@_from_matrix.defjvp
def _from_matrix_jvp(primals, tangents):
    # The derivative is that of the projection onto the nearest rotation, also at
    # orthogonal input: Markley's formula alone has the right value there but the
    # wrong derivative in directions that leave the rotation group.
    (m,), (dm,) = primals, tangents
    q = _from_matrix(m)
    return q, eigvec_tangent(davenport(m), q, davenport(dm))


@compiled()
def from_matrix(m: ArrayLike) -> Quaternion:
    """Unit quaternion of a rotation matrix `(..., 3, 3)`.

    Exact for every rotation (Markley's branch choice, see `_markley`). A
    non-orthogonal matrix maps to the quaternion of the nearest rotation in the
    Frobenius norm, as SciPy's `Rotation.from_matrix` (which projects with an
    SVD); a matrix with `det <= 0`, which SciPy rejects, also maps to its
    nearest rotation. The refinement runs only when some matrix in the batch is
    not orthogonal to within `1e-12` (float64) / `1e-6` (float32). Gradients are
    those of the projection (`eigvec_tangent`), finite for every rotation.
    """
    return _from_matrix(check_matrix(m, "m"))


# --- Euler angles ---------------------------------------------------------------

_AXIS = {"x": 0, "y": 1, "z": 2}


def _parse_seq(seq) -> tuple[tuple[int, int, int], bool]:
    if not isinstance(seq, str) or not (
        re.fullmatch(r"[xyz]{3}", seq) or re.fullmatch(r"[XYZ]{3}", seq)
    ):
        raise ValueError(
            "`seq` must be three axes from 'xyz' (extrinsic) or 'XYZ' (intrinsic), "
            f"not mixed, got {seq!r}."
        )
    if seq[0] == seq[1] or seq[1] == seq[2]:
        raise ValueError(f"`seq` must not repeat an axis consecutively, got {seq!r}.")
    axes = tuple(_AXIS[c] for c in seq.lower())
    return axes, seq.islower()


def _elementary(axis: int, a: Array) -> Array:
    half = 0.5 * a
    s, c = sincos(half)
    zero = jnp.zeros_like(a)
    comps = [c, zero, zero, zero]
    comps[axis + 1] = s
    return jnp.stack(comps, axis=-1)


@compiled("seq", "degrees")
def from_euler(angles: ArrayLike, seq: str, degrees: bool = False) -> Quaternion:
    """Quaternion from three Euler angles `(..., 3)` about the axes in `seq`.

    Lower-case `seq` (e.g. `"xyz"`) is extrinsic: rotations about the fixed
    axes, the first applied first, `q = q3 q2 q1`. Upper-case (`"XYZ"`) is
    intrinsic: rotations about the moving axes, `q = q1 q2 q3`. Matches SciPy's
    `Rotation.from_euler`. Radians unless `degrees=True`.
    """
    axes, extrinsic = _parse_seq(seq)
    angles = check_last(angles, 3, "angles")
    if degrees:
        angles = angles * (math.pi / 180.0)
    q1, q2, q3 = (_elementary(ax, angles[..., i]) for i, ax in enumerate(axes))
    if extrinsic:
        return _mul(q3, _mul(q2, q1))
    return _mul(q1, _mul(q2, q3))


@compiled("seq", "degrees")
def to_euler(q: ArrayLike, seq: str, degrees: bool = False) -> Vector:
    """Euler angles `(..., 3)` of `q` for any of the 24 sequences, matching SciPy.

    The direct method of Bernardes & Viollet (2022, "Quaternion to Euler angles
    conversion: a direct, general and computationally efficient method", PLoS
    ONE 17(11)): permute the quaternion into `(a, b, c, d)` for the sequence,
    then the middle angle is `2 atan2(hypot(c, d), hypot(a, b))` and the outer
    ones are `atan2(b, a) +- atan2(d, c)`; only `atan2`/`hypot`, never `asin`.

    The outer angles lie in `[-pi, pi)`; for proper Euler sequences the middle angle is in
    `[0, pi]`, for Tait-Bryan ones in `[-pi/2, pi/2]`. At gimbal lock (middle angle
    within `1e-7` of its singular value) the third angle is set to zero, as
    SciPy does, and gradients stay finite (the unused `atan2` gets a dummy input).
    """
    axes, extrinsic = _parse_seq(seq)
    q = check_last(q, 4, "q")
    i, j, k = axes if extrinsic else axes[::-1]
    symmetric = i == k
    if symmetric:
        k = 3 - i - j
    sign = float((i - j) * (j - k) * (k - i) // 2)
    w, v = q[..., 0], [q[..., 1], q[..., 2], q[..., 3]]
    if symmetric:
        a, b, c, d = w, v[i], v[j], v[k] * sign
    else:
        a, b, c, d = w - v[j], v[i] + v[k] * sign, v[j] + w, v[k] * sign - v[i]

    eps = 1e-7 if q.dtype == jnp.float64 else 1e-6
    middle = 2.0 * atan2_nonneg(safe_sqrt(c * c + d * d), safe_sqrt(a * a + b * b))
    case1 = jnp.abs(middle) <= eps
    case2 = jnp.abs(middle - math.pi) <= eps
    regular = ~(case1 | case2)
    # Double where: the atan2 whose result is not used gets (1, 0).
    half_sum = jnp.arctan2(jnp.where(case2, 0.0, b), jnp.where(case2, 1.0, a))
    half_diff = jnp.arctan2(jnp.where(case1, 0.0, d), jnp.where(case1, 1.0, c))

    first_idx, third_idx = (0, 2) if extrinsic else (2, 0)
    lock_first = jnp.where(case1, 2.0 * half_sum, 2.0 * half_diff * (-1.0 if extrinsic else 1.0))
    out = [None, middle, None]
    out[0] = lock_first
    out[2] = jnp.zeros_like(middle)
    out[first_idx] = jnp.where(regular, half_sum - half_diff, out[first_idx])
    third = jnp.where(regular, half_sum + half_diff, out[third_idx])
    if not symmetric:
        third = third * sign
        out[1] = middle - math.pi / 2
    out[third_idx] = third
    # Outer angles wrap to [-pi, pi); the middle one is already in range, and is not
    # wrapped so that a proper Euler sequence keeps it in [0, pi] (SciPy's wrap turns
    # an exact pi into -pi).
    for idx in (0, 2):
        out[idx] = jnp.mod(out[idx] + math.pi, 2.0 * math.pi) - math.pi
    angles = jnp.stack(out, axis=-1)
    if degrees:
        angles = angles * (180.0 / math.pi)
    return angles


@compiled()
def from_xyzw(q: ArrayLike) -> Quaternion:
    """Reorder a scalar-last `[x, y, z, w]` quaternion (SciPy's default) to `[w, x, y, z]`."""
    q = check_last(q, 4, "q")
    return jnp.concatenate([q[..., 3:], q[..., :3]], axis=-1)


@compiled()
def to_xyzw(q: ArrayLike) -> Array:
    """Reorder `[w, x, y, z]` to scalar-last `[x, y, z, w]` (SciPy's `from_quat` default)."""
    q = check_last(q, 4, "q")
    return jnp.concatenate([q[..., 1:], q[..., :1]], axis=-1)
