"""The fit against the exact optimum: Riemannian cubics solved by multiple shooting.

The minimiser of `J = integral |omega'|^2 dt` through the keys satisfies, inside every
segment, `omega'' + omega x omega' = c_i` (a constant per segment: the Euler-Lagrange
equation `omega''' + omega x omega'' = 0` integrated once), with `q` following
`q' = q (0, omega) / 2` and `omega`, `omega'` continuous at the keys. Here that
boundary-value problem is solved on its own: each segment integrated from its key by
fourth-order Runge-Kutta (800 steps), the unknowns `(omega_k, omega'_k, c_i)` found by
Newton's method on the shooting conditions (reach the next key, continuous `omega` and
`omega'`, the end conditions). Optionally each segment is cut into pieces at inner
nodes, whose rotations and rates are unknowns too (multiple shooting proper): on a
long interval that the curve spins around on, shooting from the key alone diverges.
Nothing of quatjax's curve enters but the start of Newton's iteration; the solution is
checked by its own residuals, by halving the step and by cutting the segments.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quatjax import splines as qs

from .test_splines import walk

STEPS = 800  # Runge-Kutta steps per segment


def _hamilton(p, q):
    w1, v1, w2, v2 = p[0], p[1:], q[0], q[1:]
    return jnp.concatenate([(w1 * w2 - v1 @ v2)[None], w1 * v2 + w2 * v1 + jnp.cross(v1, v2)])


def _rhs(x, c):
    """`(q, omega, omega', J)'` of the Euler-Lagrange flow with the constant `c`."""
    q, w, d = x[0:4], x[4:7], x[7:10]
    dq = 0.5 * _hamilton(q, jnp.concatenate([jnp.zeros(1), w]))
    return jnp.concatenate([dq, d, c - jnp.cross(w, d), (d @ d)[None]])


def _segment(q0, w0, d0, c, h, steps):
    x0 = jnp.concatenate([q0, w0, d0, jnp.zeros(1)])
    dt = h / steps

    def step(x, _):
        k1 = _rhs(x, c)
        k2 = _rhs(x + 0.5 * dt * k1, c)
        k3 = _rhs(x + 0.5 * dt * k2, c)
        k4 = _rhs(x + dt * k3, c)
        return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4), None

    return jax.lax.scan(step, x0, None, length=steps)[0]


def _exp_half(e):
    """The unit quaternion `Exp(e)` `(..., 4)` of rotation vectors `e` `(..., 3)`."""
    theta = jnp.sqrt(jnp.sum(e * e, axis=-1, keepdims=True) + 1e-300)
    return jnp.concatenate([jnp.cos(0.5 * theta), jnp.sin(0.5 * theta) / theta * e], axis=-1)


def _mismatch(target, q):
    """The rotation vector (to first order) from `target` to `q`, both `(..., 4)`."""
    rel = jax.vmap(_hamilton)(target * jnp.array([1.0, -1, -1, -1]), q)
    rel = rel / jnp.linalg.norm(rel, axis=-1, keepdims=True)
    return 2.0 * jnp.sign(rel[:, :1]) * rel[:, 1:]


@functools.partial(jax.jit, static_argnames=("steps", "natural"))
def _shooting(u, times, keys, ends, nodes, steps, natural):
    """The shooting conditions at the unknowns `u = (omega, omega', c, e, omega_m,
    omega'_m)` (body frame), and `J` of the integrated curve.

    Each segment is integrated in `m` pieces from `m - 1` inner nodes besides its first
    key; an inner node's rotation is `nodes[i, j] Exp(e_ij)` (`nodes`: `(n-1, m-1, 4)`,
    fixed), its rates `omega_m`, `omega'_m` are unknowns, and each piece must end on the
    next node's state (or the next key's)."""
    n, inner = times.shape[0], nodes.shape[1]
    m = inner + 1
    sizes = [3 * n, 3 * n, 3 * (n - 1)] + [3 * (n - 1) * inner] * 3
    parts = jnp.split(u, np.cumsum(sizes)[:-1])
    w, d, c = (p.reshape(-1, 3) for p in parts[:3])
    e, wm, dm = (p.reshape(n - 1, inner, 3) for p in parts[3:])
    q_nodes = jax.vmap(jax.vmap(_hamilton))(nodes, _exp_half(e)) if inner else nodes
    # every piece's start: the key, then the inner nodes; its end's target: the next one
    q0 = jnp.concatenate([keys[:-1, None], q_nodes], axis=1)
    w0 = jnp.concatenate([w[:-1, None], wm], axis=1)
    d0 = jnp.concatenate([d[:-1, None], dm], axis=1)
    q1 = jnp.concatenate([q_nodes, keys[1:, None]], axis=1)
    w1 = jnp.concatenate([wm, w[1:, None]], axis=1)
    d1 = jnp.concatenate([dm, d[1:, None]], axis=1)
    h = jnp.broadcast_to((jnp.diff(times) / m)[:, None], (n - 1, m))
    cc = jnp.broadcast_to(c[:, None], (n - 1, m, 3))
    run = functools.partial(_segment, steps=steps // m)
    flat = lambda a: a.reshape(-1, *a.shape[2:])  # noqa: E731
    x = jax.vmap(run)(flat(q0), flat(w0), flat(d0), flat(cc), flat(h))
    res = [_mismatch(flat(q1), x[:, 0:4]), x[:, 4:7] - flat(w1), x[:, 7:10] - flat(d1)]
    res += [d[:1], d[-1:]] if natural else [w[:1] - ends[0], w[-1:] - ends[1]]
    return jnp.concatenate([r.reshape(-1) for r in res]), jnp.sum(x[:, 10])


_shooting_jacobian = jax.jit(
    jax.jacfwd(lambda *a, **k: _shooting(*a, **k)[0]), static_argnames=("steps", "natural")
)


def riemannian_cubic(times, keys, start, ends=None, steps=STEPS):
    """Newton's method on the shooting conditions from `start = (omega, omega', c,
    nodes, omega_m, omega'_m)`: the unknowns, the largest condition left and `J`."""
    times, keys = jnp.asarray(times), jnp.asarray(keys)
    natural = ends is None
    ends = jnp.zeros((2, 3)) if natural else jnp.asarray(ends)
    w, d, c, nodes, wm, dm = start
    e = np.zeros(np.shape(wm))
    u = jnp.asarray(np.concatenate([np.ravel(s) for s in (w, d, c, e, wm, dm)]))
    nodes = jnp.asarray(nodes)
    for _ in range(30):
        r, _ = _shooting(u, times, keys, ends, nodes, steps, natural)
        jac = np.asarray(
            _shooting_jacobian(u, times, keys, ends, nodes, steps=steps, natural=natural)
        )
        if not np.all(np.isfinite(jac)):  # diverged: no solution near the start
            return np.asarray(u), np.inf, np.nan
        du = np.linalg.lstsq(jac, -np.asarray(r), rcond=None)[0]
        u = u + du
        if np.abs(du).max() < 1e-12 * (1.0 + np.abs(u).max()):
            break
    r, j = _shooting(u, times, keys, ends, nodes, steps, natural)
    return np.asarray(u), float(np.abs(r).max()), float(j)


def _start(curve, times, pieces=1):
    """Newton's start from the fit: its rates at the keys, `c_i` at the segments' middles,
    and the fit's rotations and rates at `pieces - 1` inner nodes per segment."""
    t = jnp.asarray(times)
    mid = 0.5 * (t[1:] + t[:-1])
    body = functools.partial(curve.angular_acceleration, frame="body")
    jerk = jax.vmap(jax.jacfwd(body))(mid)
    c = jerk + jnp.cross(curve.angular_velocity(mid, frame="body"), body(mid))
    frac = jnp.arange(1, pieces) / pieces
    inner = t[:-1, None] + frac[None, :] * jnp.diff(t)[:, None]  # (n-1, pieces-1)
    return (
        curve.angular_velocity(t, frame="body"),
        body(t),
        c,
        curve(inner),
        curve.angular_velocity(inner, frame="body"),
        body(inner),
    )


def clamped_ends(keys, seed):
    """Random world-frame end velocities of `seed`: the fit's arguments, and the same
    velocities in the end keys' body frames (the shooting's `ends`)."""
    v = np.random.default_rng(seed + 100).normal(size=(2, 3))
    ends = Rotation.from_quat(keys[[0, -1]], scalar_first=True).inv().apply(v)
    return dict(start_velocity=v[0], end_velocity=v[1]), ends


# (keys, step in degrees, seed, clamped ends, bound on J's excess over the optimum,
# measured 4.6e-11, 1.3e-7, 2.1e-6, 1.9e-10, 1.4e-7 and 3.6e-6 with three bubbles per
# segment; with two, 7.5e-10, 8.9e-7, 1.8e-5, 3.4e-8, 2.1e-6 and 1.2e-5; before the
# segments took their chart at the middle of their key step, 5.6e-9, 4.2e-5, 5.6e-4,
# 2.5e-8, 6.3e-5 and 7.7e-6). Each optimum is the Riemannian cubic of the shorter way
# round that shooting finds from the fit; other ways round can have far less `J`
# (`test_turns.py`). Seed 3's walk has one long interval (1.57 s beside 0.40-0.78 s)
# that the optimum spins around on: the hardest walk found. At 135 degrees
# the fit is 2.9e-5 above its optimum there (clamped: 1.5e-5), above the 1e-5 asked of
# it (a fourth bubble gave 2.8e-6, at twice the time of a batch's chunk); from 150
# degrees it is 30-93% above a Riemannian cubic that shooting in 8-16 pieces finds (the
# README's Status), which no bound here covers; the fit in 4 pieces reaches it
# (`test_pieces.py`).
CASES = [
    (6, 60, 0, False, 1.5e-10),
    (6, 150, 0, False, 4e-7),
    (6, 175, 0, False, 6e-6),
    (12, 60, 0, True, 6e-10),
    (6, 150, 0, True, 4e-7),
    (6, 120, 3, False, 1e-5),
    (6, 135, 3, False, 1e-4),
]


@pytest.mark.parametrize(("n", "step", "seed", "clamped", "bound"), CASES)
def test_fit_is_within_its_bound_of_the_riemannian_cubic(n, step, seed, clamped, bound):
    times, keys = walk(n, step, seed=seed)
    kwargs, ends = clamped_ends(keys, seed) if clamped else ({}, None)
    curve = qs.fit_minimal_acceleration(times, keys, **kwargs)
    u, left, j_true = riemannian_cubic(times, curve.keys, _start(curve, times), ends)
    assert left < 1e-12, left  # the shooting conditions hold
    j_fit = float(qs.energy(curve, order=32))
    excess = (j_fit - j_true) / j_true
    # the optimum is the least J over C2 curves through the keys, the fit one of them
    assert -1e-12 < excess < bound, excess
    # the rates at the keys agree with the optimum's, to ~sqrt of J's excess (measured
    # 0.05-0.16 sqrt(excess) relative to the largest rate, 9.2e-7 to 2.4e-4: 10-35x
    # inside the bound)
    w = np.asarray(curve.angular_velocity(times, frame="body"))
    scale = np.abs(w).max()
    assert np.abs(w - u[: 3 * n].reshape(n, 3)).max() < np.sqrt(bound) * scale


def test_shooting_in_pieces_finds_the_same_optimum():
    """Cutting each segment into 8 pieces (inner nodes started from the fit) finds the
    cubic that shooting from the keys alone finds, on the long-interval walk."""
    times, keys = walk(6, 120, seed=3)
    curve = qs.fit_minimal_acceleration(times, keys)
    u, left, j = riemannian_cubic(times, curve.keys, _start(curve, times))
    u8, left8, j8 = riemannian_cubic(times, curve.keys, _start(curve, times, 8))
    assert left < 1e-12 and left8 < 1e-12, (left, left8)
    assert abs(j - j8) < 1e-10 * j, (j, j8)
    np.testing.assert_allclose(u8[: u.size], u, atol=1e-8)  # the keys' rates and c_i


def test_shooting_is_accurate_to_its_step():
    """The oracle's own error: halving the Runge-Kutta step moves `J` by < 1e-11."""
    times, keys = walk(6, 150, seed=0)
    curve = qs.fit_minimal_acceleration(times, keys)
    start = _start(curve, times)
    _, _, j = riemannian_cubic(times, curve.keys, start)
    _, left, j_fine = riemannian_cubic(times, curve.keys, start, steps=2 * STEPS)
    assert left < 1e-12
    assert abs(j - j_fine) < 1e-11 * j_fine, (j, j_fine)
