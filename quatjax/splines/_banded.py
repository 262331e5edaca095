"""A lineax solver for block-tridiagonal operators, found by colored probing.

The Hessian of the spline energy couples only neighbouring keys, so it is
block tridiagonal. Three matrix-vector products per block column (probe vectors
that are 1 on every third block, "coloring") recover every block exactly, after
which a block Thomas elimination solves in O(n b^3). A dense solve of the same
system is O(n^3 b^3): at 10^4 keys with 15 unknowns per key, 3.4e15 flops.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import lineax as lx
from jaxtyping import Array


def _probe_blocks(mv, n: int, b: int, dtype):
    """Diagonal, lower and upper blocks `(n, b, b)` of the block-tridiagonal map `mv`."""
    idx = jnp.arange(n)
    probes = []
    for color in range(3):
        on = (idx % 3 == color).astype(dtype)
        for k in range(b):
            probes.append(on[:, None] * jax.nn.one_hot(k, b, dtype=dtype)[None, :])
    probes = jnp.stack(probes)  # (3b, n, b)
    cols = jax.vmap(mv)(probes).reshape(3, b, n, b)  # [color, k, row block, row]
    color_of = idx % 3
    # H[j, j] e_k lives in probe (j % 3, k); H[j, j-1] e_k in ((j-1) % 3, k).
    diag = cols[color_of, :, idx, :]  # (n, b[k], b[row])
    lower = cols[(color_of - 1) % 3, :, idx, :]
    upper = cols[(color_of + 1) % 3, :, idx, :]
    swap = lambda m: jnp.swapaxes(m, -1, -2)  # noqa: E731  (k = column, row) -> (row, col)
    lower = swap(lower).at[0].set(0.0)
    upper = swap(upper).at[-1].set(0.0)
    return swap(diag), lower, upper


def _adjugate_inverse(m: Array) -> Array:
    """`m^-1` of `(..., 3, 3)` by the adjugate: with rows `m_0, m_1, m_2`, the columns
    `m_1 x m_2`, `m_2 x m_0`, `m_0 x m_1` over `det = m_0 . (m_1 x m_2)`."""
    rows = [m[..., 0, :], m[..., 1, :], m[..., 2, :]]
    cols = [jnp.cross(rows[1], rows[2]), jnp.cross(rows[2], rows[0]), jnp.cross(rows[0], rows[1])]
    det = jnp.sum(rows[0] * cols[0], axis=-1)
    return jnp.stack(cols, axis=-1) / det[..., None, None]


def _schur_inverse(m: Array) -> Array:
    """`m^-1` of `(..., 6, 6)` by its 3 x 3 blocks: with `m = [[A, B], [C, D]]` and the
    Schur complement `S = D - C A^-1 B`,

        m^-1 = [[A^-1 + A^-1 B S^-1 C A^-1, -A^-1 B S^-1], [-S^-1 C A^-1, S^-1]],

    `A^-1` and `S^-1` by the adjugate (`_adjugate_inverse`): a few fused products where
    LAPACK's `inv` is a factorisation and two triangular solves, each with transposes of
    the layout per matrix of a vmapped batch. For the pivots of `_condensed_factor`'s
    reduced sweep (the spline fit's, whose `A` is the angular velocities' block of a
    pivot of the reduced Hessian). No pivoting: where the pivot is positive definite, so
    are `A` and `S`; elsewhere a poor step is the solver's to reject.

    Measured against LAPACK's pivoted `inv` there (whole fits, alternating runs in one
    process, medians of 7): 10^4 keys at 60 degrees 0.92x the time, 1000 keys at 150
    degrees 0.93x, the vmapped 1000 x 20 batch of 60-degree walks 0.94x and of random
    rotations 0.92x. Over the solver's regimes (`BlockNewton.reuse`; two draws of the
    uneven and hard sets): the 12 walks the same 123 steps, the 30 uneven walks 665 and
    747 against 665 and 733 (all converged, J within 5e-13), the 32 hard sets 3062 and
    2481 against 3019 and 2430, 2 and 0 out of steps against 1 and 0 (they are chaotic
    in the rounding: 4-5 of each draw end at other stationary points in either).
    """
    a, b, c, d = m[..., :3, :3], m[..., :3, 3:], m[..., 3:, :3], m[..., 3:, 3:]
    a_inv = _adjugate_inverse(a)
    a_inv_b, c_a_inv = a_inv @ b, c @ a_inv
    s_inv = _adjugate_inverse(d - c @ a_inv_b)
    upper = -a_inv_b @ s_inv
    top = jnp.concatenate([a_inv - upper @ c_a_inv, upper], axis=-1)
    return jnp.concatenate([top, jnp.concatenate([-s_inv @ c_a_inv, s_inv], axis=-1)], axis=-2)


def _inverse(m: Array) -> Array:
    """`m^-1` of one `(b, b)` pivot: by the adjugate for `b = 3` (`_adjugate_inverse`), a
    few fused products where the LAPACK call is a factorisation and two triangular solves
    (the 3 x 3 warm start of the spline fit, `_minimal._warm_start`: ~20 -> 8-13 ms at
    10^4 keys); else LAPACK's pivoted `inv`. No pivoting for `b = 3`: meant for the
    well-conditioned pivots of diagonally dominant systems.
    """
    if m.shape[-1] == 3:
        return _adjugate_inverse(m)
    return jnp.linalg.inv(m)


class ThomasFactors(NamedTuple):
    """`block_factor` of a block-tridiagonal system: `c` `(n, b, b)` the `C_j = M_j^-1 U_j`,
    `m_inv` `(n, b, b)` the inverted pivots `M_j^-1`, `M_j = D_j - L_j C_j-1`."""

    c: Array
    m_inv: Array


class CondensedFactors(NamedTuple):
    """`block_factor` with the last `local` unknowns of each block condensed out
    (`_condensed_factor`): the reduced system's factors and lower blocks, and `E_j`,
    `P_j`, `Q_j` and `D_nb` of the condensation."""

    reduced: ThomasFactors
    l_red: Array
    e: Array
    pm: Array
    qm: Array
    d_nb: Array


def block_factor(
    diag: Array, lower: Array, upper: Array, local: int = 0
) -> ThomasFactors | CondensedFactors:
    """Block Thomas elimination of `L_j x_j-1 + D_j x_j + U_j x_j+1 = r_j`, for `block_solve`.

    Returns `ThomasFactors`: `C_j = M_j^-1 U_j` and `M_j^-1`, with the pivots `M_j = D_j -
    L_j C_j-1`. With `local > 0`, the last `local` unknowns of each block are condensed out
    first (`_condensed_factor`, `CondensedFactors`); the caller promises their structure.
    Factoring once and solving many right-hand sides costs ~6 ms and ~0.45 ms per
    solve for 1000 blocks of 12 x 12 (float64, CPU), where `BlockNewton` re-solves
    with a kept Hessian; equal to LU solves of each pivot to ~1e-15 (relative).
    Measured and rejected at 10^4 blocks of 12 x 12 (63-87 ms here): one to six levels
    of odd-even reduction before the sweep (batched inverses; 71-86 ms: LAPACK's
    inverse costs ~2.3 us per pivot batched or not), pivots inverted by unrolled
    Gauss-Jordan in the sweep (126-410 ms, a dozen kernels per step), and `unroll` of
    the scan (65-114 ms). The sweep's two products alone take 24-33 ms. Rejected too:
    the sweeps' products (here and in `block_solve`, and in `_schur_inverse`) written as
    products and sums, which fuse with their neighbours: a solve of 10^4 blocks of 6 x
    6 alone 1.40 against 2.64 ms, the condensed sweep 23 against 28 ms, but whole fits
    only 0.92-1.00x the time (100, 1000 and 10^4 keys) and the vmapped 1000 x 20 batch
    of walks 1.07x and 1.14x (random rotations 1.01x and 1.02x; medians of 9 and 11
    alternating runs in one process).
    """

    if local:
        return _condensed_factor(diag, lower, upper, local)
    return _thomas_factor(diag, lower, upper, _inverse)


def _thomas_factor(diag: Array, lower: Array, upper: Array, inverse) -> ThomasFactors:
    """`block_factor` without condensation, the pivots inverted by `inverse`."""

    def forward(c_prev, blocks):
        dj, lj, uj = blocks
        m_inv = inverse(dj - lj @ c_prev)
        c = m_inv @ uj
        return c, (c, m_inv)

    b = diag.shape[-1]
    _, factors = jax.lax.scan(forward, jnp.zeros((b, b), diag.dtype), (diag, lower, upper))
    return ThomasFactors(*factors)


def _previous(a: Array) -> Array:
    """`a_j-1` along the leading axis, zero at `j = 0`."""
    return jnp.concatenate([jnp.zeros_like(a[:1]), a[:-1]])


def _next(a: Array) -> Array:
    """`a_j+1` along the leading axis, zero at the last `j`."""
    return jnp.concatenate([a[1:], jnp.zeros_like(a[:1])])


def _gauss_jordan_inverse(m: Array) -> Array:
    """`m^-1` of a batch `(..., b, b)` by Gauss-Jordan elimination without pivoting: `b`
    rank-one updates of the whole batch at once. Meant for the condensed blocks of
    `_condensed_factor`, diagonal blocks of a Hessian that is positive definite near the
    optimum (where a step is poor, `BlockNewton` rejects it and damps the next).

    Not LAPACK's batched `inv`: with it over all the blocks at once, two threads running
    the fit's program (the eager fits on every core, `_minimal._on_cores`) hung in their
    second call, every XLA worker idle. `jax.lax.map` of it over 64 blocks at a time ran
    one eager fit of 10^4 keys, but hung in the eager 1000 x 20 batch (~500 members a
    thread, so ~10^4 blocks a call). Cause not found.
    """
    b = m.shape[-1]
    a = jnp.concatenate([m, jnp.broadcast_to(jnp.eye(b, dtype=m.dtype), m.shape)], axis=-1)
    for k in range(b):
        row = a[..., k : k + 1, :] / a[..., k : k + 1, k : k + 1]
        a = a - a[..., :, k : k + 1] * row
        a = a.at[..., k : k + 1, :].set(row)
    return a[..., b:]


def _condensed_factor(diag: Array, lower: Array, upper: Array, local: int) -> CondensedFactors:
    """`block_factor` with the last `local` unknowns `b_j` of each block condensed out.

    Each block's unknowns are `x_j = (n_j, b_j)`, where `b_j` is coupled only to its own
    block and to the next block's leading `n_j+1`: `U_j` is zero in the columns of
    `b_j+1` and `L_j` in the rows of `b_j` (the bubbles of the spline fit, local to the
    segment after their key). The rows of `b_j` read `B_j b_j = r_b_j - D_bn n_j - U_bn
    n_j+1`, so with `E_j = B_j^-1`, `P_j = E_j D_bn` and `Q_j = E_j U_bn`, the unknowns
    `n` solve a block-tridiagonal system of their own (static condensation):

        D'_j = D_nn - D_nb P_j - L_nb Q_j-1,   L'_j = L_nn - L_nb P_j-1,
        U'_j = U_nn - D_nb Q_j,                r'_j = r_n - D_nb E_j r_b_j - L_nb E_j-1 r_b_j-1,

    and then `b_j = E_j r_b_j - P_j n_j - Q_j n_j+1`. The `B_j` are inverted all at
    once, outside the sweep, and the sweep runs on the smaller blocks of `n`, whose
    pivots are inverted without pivoting where they are 6 x 6 (`_schur_inverse`: the
    structure promised is the spline fit's, positive definite near its optimum).
    Returns the reduced system's factors and `L'`, and `E`, `P`, `Q` and `D_nb`.
    """
    p = diag.shape[-1] - local
    e = _gauss_jordan_inverse(diag[:, p:, p:])
    d_nb, l_nb = diag[:, :p, p:], lower[:, :p, p:]
    pm, qm = e @ diag[:, p:, :p], e @ upper[:, p:, :p]
    d_red = diag[:, :p, :p] - d_nb @ pm - l_nb @ _previous(qm)
    l_red = lower[:, :p, :p] - l_nb @ _previous(pm)
    u_red = upper[:, :p, :p] - d_nb @ qm
    inverse = _schur_inverse if p == 6 else _inverse  # (the spline fit's p = 6)
    return CondensedFactors(_thomas_factor(d_red, l_red, u_red, inverse), l_red, e, pm, qm, d_nb)


def block_solve(factors: ThomasFactors | CondensedFactors, lower: Array, rhs: Array) -> Array:
    """Solve with the `block_factor` of `(diag, lower, upper)` for `rhs` `(n, b)`."""
    if isinstance(factors, CondensedFactors):
        reduced, l_red, e, pm, qm, d_nb = factors
        p = l_red.shape[-1]
        eb = jnp.einsum("nij,nj->ni", e, rhs[:, p:])
        l_nb = lower[:, :p, p:]
        r_red = (
            rhs[:, :p]
            - jnp.einsum("nij,nj->ni", d_nb, eb)
            - jnp.einsum("nij,nj->ni", l_nb, _previous(eb))
        )
        nodes = block_solve(reduced, l_red, r_red)
        local = (
            eb - jnp.einsum("nij,nj->ni", pm, nodes) - jnp.einsum("nij,nj->ni", qm, _next(nodes))
        )
        return jnp.concatenate([nodes, local], axis=-1)
    cs, m_inv = factors

    def forward(d_prev, blocks):
        mj, lj, rj = blocks
        d = mj @ (rj - lj @ d_prev)
        return d, d

    b = rhs.shape[-1]
    _, ds = jax.lax.scan(forward, jnp.zeros((b,), rhs.dtype), (m_inv, lower, rhs))

    def backward(x_next, blocks):
        c, d = blocks
        x = d - c @ x_next
        return x, x

    _, xs = jax.lax.scan(backward, jnp.zeros((b,), rhs.dtype), (cs, ds), reverse=True)
    return xs


def block_thomas(diag: Array, lower: Array, upper: Array, rhs: Array, local: int = 0) -> Array:
    """Solve the block-tridiagonal system `L_j x_j-1 + D_j x_j + U_j x_j+1 = r_j`
    (`local`: `block_factor`'s)."""
    return block_solve(block_factor(diag, lower, upper, local), lower, rhs)


class BlockTridiagonal(lx.AbstractLinearSolver):
    """Direct solver for operators on `(n, b)` arrays that are block tridiagonal.

    The caller promises the structure; it is not checked. Well posed (square,
    non-singular) operators only.
    """

    def init(self, operator, options: dict[str, Any]):
        struct = operator.in_structure()
        n, b = struct.shape
        return _probe_blocks(operator.mv, n, b, struct.dtype)

    def compute(self, state, vector, options: dict[str, Any]):
        diag, lower, upper = state
        x = block_thomas(diag, lower, upper, vector)
        ok = jnp.all(jnp.isfinite(x))
        result = lx.RESULTS.where(ok, lx.RESULTS.successful, lx.RESULTS.singular)
        return x, result, {}

    def transpose(self, state, options: dict[str, Any]):
        diag, lower, upper = state
        t = lambda m: jnp.swapaxes(m, -1, -2)  # noqa: E731
        # (A^T)[j, j-1] = A[j-1, j]^T = U_{j-1}^T and (A^T)[j, j+1] = L_{j+1}^T.
        return (t(diag), _previous(t(upper)), _next(t(lower))), options

    def conj(self, state, options: dict[str, Any]):
        return state, options

    def assume_full_rank(self) -> bool:
        return True

    def allow_dependent_columns(self, operator) -> bool:
        return False

    def allow_dependent_rows(self, operator) -> bool:
        return False


class BlockTridiagonalNormal(BlockTridiagonal):
    """Least-squares solver for operators `A` whose normal matrix `A^T A` is block tridiagonal.

    Solves `min |A x - b|` through the normal equations `A^T A x = A^T b`, probing
    `A^T A` with `3 b` products `A^T (A v)`: what Levenberg-Marquardt needs when
    each residual touches two neighbouring keys. Squaring the condition number
    costs accuracy only for ill-conditioned `A`; the spline residuals are not.
    """

    def init(self, operator, options: dict[str, Any]):
        struct = operator.in_structure()
        n, b = struct.shape
        transpose = operator.transpose()

        def normal(v):
            return transpose.mv(operator.mv(v))

        return _probe_blocks(normal, n, b, struct.dtype), operator

    def compute(self, state, vector, options: dict[str, Any]):
        blocks, operator = state
        rhs = operator.transpose().mv(vector)
        return super().compute(blocks, rhs, options)

    def transpose(self, state, options: dict[str, Any]):
        raise ValueError("BlockTridiagonalNormal solves forward least-squares problems only.")

    def assume_full_rank(self) -> bool:
        return True
