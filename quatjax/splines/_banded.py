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
    h = m.shape[-1] // 2
    a, b, c, d = m[..., :h, :h], m[..., :h, h:], m[..., h:, :h], m[..., h:, h:]
    a_inv = _schur_inverse(a) if h > 3 else _adjugate_inverse(a)
    a_inv_b, c_a_inv = a_inv @ b, c @ a_inv
    sc = d - c @ a_inv_b
    s_inv = _schur_inverse(sc) if h > 3 else _adjugate_inverse(sc)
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


class PartitionedFactors(NamedTuple):
    """`block_factor` of a long system in `P` parts of `m` blocks (`_partitioned_factor`):
    the parts' own factors `(P, m, b, b)`, the spikes `v` and `w` `(P, m, b, b)` and the
    reduced system's factors `(P, 2b, 2b)` and lower blocks."""

    parts: ThomasFactors
    v: Array
    w: Array
    reduced: ThomasFactors
    reduced_lower: Array


class CondensedFactors(NamedTuple):
    """`block_factor` with the last `local` unknowns of each block condensed out
    (`_condensed_factor`): the reduced system's factors and lower blocks, and `E_j`,
    `P_j`, `Q_j` and `D_nb` of the condensation."""

    reduced: ThomasFactors | PartitionedFactors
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
    the scan (65-114 ms). The sweep's two products alone take 24-33 ms.
    """

    if local:
        return _condensed_factor(diag, lower, upper, local)
    return _sweep_factor(diag, lower, upper, _inverse, fused=diag.shape[-1] == 3)


def _sweep_factor(
    diag: Array, lower: Array, upper: Array, inverse, fused: bool
) -> ThomasFactors | PartitionedFactors:
    """`block_factor` without condensation, the pivots inverted by `inverse`: in parts
    (`_partitioned_factor`) where the system is long and `inverse` is `fused` (a few
    fused products, whose cost per pivot falls when they are batched; LAPACK's does
    not), else in one sweep (`_thomas_factor`)."""
    n = diag.shape[0]
    if fused and n >= PARTITION_FROM:
        return _partitioned_factor(diag, lower, upper, inverse, _part_length(n))
    return _thomas_factor(diag, lower, upper, inverse)


def _thomas_factor(diag: Array, lower: Array, upper: Array, inverse) -> ThomasFactors:
    """`block_factor` in one sweep, the pivots inverted by `inverse`."""

    def forward(c_prev, blocks):
        dj, lj, uj = blocks
        m_inv = inverse(dj - lj @ c_prev)
        c = m_inv @ uj
        return c, (c, m_inv)

    # (blocks `(n, ..., b, b)`: the leading axis swept, the others batched)
    _, factors = jax.lax.scan(forward, jnp.zeros(diag.shape[1:], diag.dtype), (diag, lower, upper))
    return ThomasFactors(*factors)


PARTITION_FROM = 256  # blocks from which a fused sweep runs in parts (`_partitioned_factor`)


def _part_length(n: int) -> int:
    """Blocks per part of `_partitioned_factor` for `n` blocks: about `sqrt(n)`, so that
    the parts' sweeps (`m` steps) and the reduced system's (`n / m`) are about equal."""
    return max(2, round(n**0.5))


def _in_parts(a: Array, parts: int, m: int, fill: Array) -> Array:
    """`a` `(n, ...)` as `(m, parts, ...)`: row `k m + i` at `[i, k]`, the rows after the
    last filled with `fill`. Parts along the second axis, so that a sweep over the
    first runs on all parts at once (each step's products batched over them)."""
    pad = parts * m - a.shape[0]
    if pad:
        a = jnp.concatenate([a, jnp.broadcast_to(fill, (pad, *a.shape[1:])).astype(a.dtype)])
    return jnp.swapaxes(a.reshape(parts, m, *a.shape[1:]), 0, 1)


def _partitioned_factor(
    diag: Array, lower: Array, upper: Array, inverse, m: int
) -> PartitionedFactors:
    """`block_factor` of `n` blocks in `P = ceil(n / m)` parts of `m` (the last filled out
    with identity blocks), as the SPIKE algorithm splits a banded system (Polizzi &
    Sameh 2006, "A parallel hybrid banded system solver: the SPIKE algorithm", Parallel
    Computing 32).

    With `A_k` part `k`'s own block-tridiagonal system, `L_k` the lower block of its first
    row (coupling to part `k-1`'s last unknowns) and `U_k` the upper block of its last
    row (to part `k+1`'s first), the solution is `x_k = g_k - V_k top_k+1 - W_k bot_k-1`,
    with `A_k g_k = r_k` and the spikes `A_k V_k = [0; ...; U_k]`, `A_k W_k = [L_k; ...;
    0]`. The first and last rows of that, `z_k = (top_k, bot_k)`, are a block-tridiagonal
    system of `P` blocks of `2b`, with identity diagonal blocks. All parts are factored
    and solved at once (each step's products batched over the parts), so a sweep takes
    `m + P` sequential steps instead of `n`, and a step of a few small kernels costs
    about as much on `P` blocks as on one. No pivoting between blocks, as in one sweep.

    Measured against one sweep (the spline fit's condensed systems, pivots 6 x 6,
    `_schur_inverse`; a factorisation and five solves, medians of 11 alternating runs):
    64 and 128 blocks 1.30 against 1.14 ms and 1.92 against 1.73 (hence from
    `PARTITION_FROM` = 256), 300 blocks 3.6 against 4.0 ms, 1000 12.6 against 14.4 ms,
    10^4 145 against 179 ms (parts of `m` = `sqrt(n) / 2` or `2 sqrt(n)`: within 5%
    of these); whole fits at 60 degrees, 300, 1000 and 10^4 keys, 0.85x, 0.87x and
    0.97x the time, 10^4 keys at 150 degrees 0.93x, the coefficients equal to 1e-12 of
    the largest.
    """
    n, b = diag.shape[0], diag.shape[-1]
    parts = -(-n // m)
    eye = jnp.eye(b, dtype=diag.dtype)
    zero = jnp.zeros((b, b), diag.dtype)
    d, lo, up = (_in_parts(x, parts, m, f) for x, f in ((diag, eye), (lower, zero), (upper, zero)))
    couple_lower, couple_upper = lo[0], up[-1]  # (P, b, b)
    lo, up = lo.at[0].set(0.0), up.at[-1].set(0.0)
    own = _thomas_factor(d, lo, up, inverse)
    rhs = jnp.zeros((m, parts, b, 2 * b), diag.dtype)
    rhs = rhs.at[-1, :, :, :b].set(couple_upper).at[0, :, :, b:].set(couple_lower)
    spikes = _thomas_solve(own, lo, rhs)
    v, w = spikes[..., :b], spikes[..., b:]
    r_lower = jnp.zeros((parts, 2 * b, 2 * b), diag.dtype)
    r_lower = r_lower.at[:, :b, b:].set(w[0]).at[:, b:, b:].set(w[-1])
    r_upper = jnp.zeros((parts, 2 * b, 2 * b), diag.dtype)
    r_upper = r_upper.at[:, :b, :b].set(v[0]).at[:, b:, :b].set(v[-1])
    r_diag = jnp.broadcast_to(jnp.eye(2 * b, dtype=diag.dtype), r_lower.shape)
    # (the reduced pivots, `2b` = 6 or 12, by 3 x 3 blocks too)
    reduced = _thomas_factor(r_diag, r_lower, r_upper, _schur_inverse)
    return PartitionedFactors(own, v, w, reduced, r_lower)


def _partitioned_solve(factors: PartitionedFactors, lower: Array, rhs: Array) -> Array:
    """`block_solve` with the factors of `_partitioned_factor`, for `rhs` `(n, b)`."""
    own, v, w, reduced, r_lower = factors
    m, parts, b = v.shape[:3]
    n = rhs.shape[0]
    lo = _in_parts(lower, parts, m, jnp.zeros((b, b), lower.dtype)).at[0].set(0.0)
    g = _thomas_solve(own, lo, _in_parts(rhs, parts, m, jnp.zeros((b,), rhs.dtype)))
    z = _thomas_solve(reduced, r_lower, jnp.concatenate([g[0], g[-1]], axis=-1))
    top_next, bot_prev = _next(z[:, :b]), _previous(z[:, b:])
    x = g - jnp.einsum("mkij,kj->mki", v, top_next) - jnp.einsum("mkij,kj->mki", w, bot_prev)
    return jnp.swapaxes(x, 0, 1).reshape(parts * m, b)[:n]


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
    reduced = _sweep_factor(d_red, l_red, u_red, inverse, fused=p in (3, 6))
    return CondensedFactors(reduced, l_red, e, pm, qm, d_nb)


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
    if isinstance(factors, PartitionedFactors):
        return _partitioned_solve(factors, lower, rhs)
    return _thomas_solve(factors, lower, rhs)


def _thomas_solve(factors: ThomasFactors, lower: Array, rhs: Array) -> Array:
    """`block_solve` with the factors of one sweep, for `rhs` `(n, ..., b)` or `(n, ..., b,
    k)` (`lower` `(n, ..., b, b)`)."""
    cs, m_inv = factors
    if rhs.ndim == lower.ndim:  # blocks of columns
        apply = jnp.matmul
    else:  # vectors, under blocks that may carry batch axes of their own

        def apply(a, x):
            return (a @ x[..., None])[..., 0]

    def forward(d_prev, blocks):
        mj, lj, rj = blocks
        d = apply(mj, rj - apply(lj, d_prev))
        return d, d

    _, ds = jax.lax.scan(forward, jnp.zeros(rhs.shape[1:], rhs.dtype), (m_inv, lower, rhs))

    def backward(x_next, blocks):
        c, d = blocks
        x = d - apply(c, x_next)
        return x, x

    _, xs = jax.lax.scan(backward, jnp.zeros(rhs.shape[1:], rhs.dtype), (cs, ds), reverse=True)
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
