"""Closed-form curves through keys: piecewise slerp, squad and spherical Catmull-Rom."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .. import _soa
from .._algebra import _conj, _mul
from .._expmap import _exp_pure, _log_unit_vec
from ._curve import AbstractCurve, check_times_keys, curve_constructor, unflip


def _rel_log(a: Array, b: Array) -> Array:
    """Vector part of `log(a* b)` (half-angle units): the body-frame step from a to b."""
    return _log_unit_vec(_mul(_conj(a), b))


def _key_steps(keys: Array) -> tuple[Array, Array]:
    """`L+_i = log(q_i* q_i+1)` in frame `i` and `-log(q_i+1* q_i)` in frame `i+1`, `(n-1, 3)`.

    For unit keys the two are equal (a rotation leaves its axis fixed); both are
    kept because they are computed from different products and round differently.
    """
    return _rel_log(keys[:-1], keys[1:]), -_rel_log(keys[1:], keys[:-1])


def _key_tangents(times: Array, keys: Array, steps=None) -> Array:
    """Catmull-Rom body-frame tangents `V_i` at the keys (half-angle units per second).

    Interior: the three-point derivative for unequal intervals,
    `V = [h0 L+/h1 + h1 (-L-)/h0] / (h0 + h1)` with `L+ = log(q_i* q_i+1)`,
    `L- = log(q_i* q_i-1)`, `h0`, `h1` the intervals before and after key `i`;
    it reduces to Shoemake's `(L+ - L-)/2h` for equal intervals. Ends: the chord
    rate of the end segment. `steps`: `_key_steps(keys)`, if already computed.
    """
    h = jnp.diff(times)
    fwd, bwd = _key_steps(keys) if steps is None else steps
    if keys.shape[0] == 2:
        return jnp.stack([fwd[0] / h[0], bwd[0] / h[0]])
    h0, h1 = h[:-1, None], h[1:, None]
    interior = (h0 * fwd[1:] / h1 + h1 * bwd[:-1] / h0) / (h0 + h1)
    return jnp.concatenate([fwd[:1] / h[0], interior, bwd[-1:] / h[-1]], axis=0)


class PiecewiseSlerp(AbstractCurve):
    """Slerp between consecutive keys: C0, constant angular velocity per segment."""

    times: Float[Array, " n"]
    keys: Float[Array, "n 4"]
    steps: Float[Array, "n-1 3"]  # log(q_i* q_i+1), half-angle units

    def _segment(self, i, u):
        # row gathers here (2.3 ms per 10^5 samples) rather than `_soa.take` (4.1 ms):
        # with a single exponential XLA fuses the rows into one loop
        p, step = _soa.split(self.keys[i]), _soa.split3(self.steps[i])
        return _soa.join(_soa.advance(p, step, u))


@curve_constructor
def piecewise_slerp(times: ArrayLike, keys: ArrayLike) -> PiecewiseSlerp:
    """Piecewise slerp through `keys` `(n, 4)` at `times` `(n,)`: C0.

    On `[t_i, t_i+1]`, `q(t) = q_i (q_i* q_i+1)^u` with `u = (t - t_i)/(t_i+1 - t_i)`.
    """
    times, keys = check_times_keys(times, keys)
    keys = unflip(keys)
    return PiecewiseSlerp(times, keys, _rel_log(keys[:-1], keys[1:]))


class Squad(AbstractCurve):
    """Shoemake's spherical quadrangle interpolation: C1."""

    times: Float[Array, " n"]
    keys: Float[Array, "n 4"]
    outgoing: Float[Array, "n 4"]  # a_i, used on segment i
    incoming: Float[Array, "n 4"]  # b_i, used on segment i-1
    # log(q_i* q_i+1) and log(a_i* b_i+1) per segment, so that sampling evaluates two
    # exponentials and only the last slerp's logarithm (1e5 samples: 25 -> 19 ms, measured)
    outer_steps: Float[Array, "n-1 3"]
    inner_steps: Float[Array, "n-1 3"]

    def _segment(self, i, u):
        take = _soa.take
        outer = _soa.advance(take(self.keys, i), take(self.outer_steps, i), u)
        inner = _soa.advance(take(self.outgoing, i), take(self.inner_steps, i), u)
        return _soa.join(_soa.geodesic(outer, inner, 2.0 * u * (1.0 - u)))


@curve_constructor
def squad(times: ArrayLike, keys: ArrayLike) -> Squad:
    """Shoemake's squad (SIGGRAPH 85 course notes 1987) through `keys` at `times`:

    `squad(u) = slerp(slerp(q_i, q_i+1; u), slerp(a_i, b_i+1; u); 2u(1 - u))`.

    With equal intervals `a_i = b_i = q_i exp(-(L+ + L-)/4)` (Shoemake). For
    unequal intervals the inner points are split, `a_i = q_i exp((V h1 - L+)/2)`
    and `b_i = q_i exp((-L- - V h0)/2)`, with `V` the Catmull-Rom tangent
    (`_key_tangents`), which makes the velocity at key `i` equal to `V` from both
    sides: C1 for any key times. Ends: `a_0 = q_0`, `b_n-1 = q_n-1`.

    Every slerp follows the curve's own signs, never the "shorter arc": the
    outer slerp of numpy-quaternion's squad takes the shorter arc between the
    two inner curves and jumps by about 180 degrees mid-segment once neighbouring
    keys are 100-170 degrees apart; this one stays continuous.
    """
    times, keys = check_times_keys(times, keys)
    keys = unflip(keys)
    h = jnp.diff(times)[:, None]
    fwd, bwd = _key_steps(keys)
    v = _key_tangents(times, keys, (fwd, bwd))
    # outgoing at keys 0..n-2 uses the next interval; incoming at 1..n-1 the previous.
    xa = 0.5 * (v[:-1] * h - fwd)
    xb = 0.5 * (bwd - v[1:] * h)
    zero = jnp.zeros((1, 3), keys.dtype)
    xa = jnp.concatenate([zero, xa[1:], zero], axis=0)  # a_0 = q_0 (and a_n-1 unused)
    xb = jnp.concatenate([zero, xb[:-1], zero], axis=0)  # b_n-1 = q_n-1 (b_0 unused)
    a, b = _mul(keys, _exp_pure(xa)), _mul(keys, _exp_pure(xb))
    return Squad(times, keys, a, b, fwd, _rel_log(a[:-1], b[1:]))


class CatmullRom(AbstractCurve):
    """Spherical cubic Bezier segments with Catmull-Rom tangents (De Casteljau): C1."""

    times: Float[Array, " n"]
    keys: Float[Array, "n 4"]
    control: Float[Array, "n-1 2 4"]  # the two inner Bezier points of each segment
    # log(p0* p1), log(p1* p2), log(p2* p3) per segment: the first De Casteljau
    # level needs only exponentials.
    steps: Float[Array, "n-1 3 3"]

    def _segment(self, i, u):
        take = _soa.take
        points = (take(self.keys, i), take(self.control[:, 0], i), take(self.control[:, 1], i))
        level = [_soa.advance(p, take(self.steps[:, k], i), u) for k, p in enumerate(points)]
        while len(level) > 1:
            level = [_soa.geodesic(a, b, u) for a, b in zip(level[:-1], level[1:], strict=True)]
        return _soa.join(level[0])


@curve_constructor
def catmull_rom(times: ArrayLike, keys: ArrayLike) -> CatmullRom:
    """Catmull-Rom on the sphere (Shoemake's Bezier construction, SIGGRAPH 85).

    Each segment is a spherical cubic Bezier curve evaluated by De Casteljau's
    algorithm with slerp (three nested levels), with inner points
    `p1 = q_i exp(V_i h/3)` and `p2 = q_i+1 exp(-V_i+1 h/3)`: a cubic Bezier leaves
    its first point with velocity `3 log(p0* p1)`, so the body angular velocity at
    every key is `2 V_i` from both sides, C1 for any key times. `V` is the
    three-point tangent of `_key_tangents` (Shoemake's Double/Bisect points give
    the same tangent direction for equal intervals).
    """
    times, keys = check_times_keys(times, keys)
    keys = unflip(keys)
    h = jnp.diff(times)[:, None]
    v = _key_tangents(times, keys)
    p1 = _mul(keys[:-1], _exp_pure(v[:-1] * h / 3.0))
    p2 = _mul(keys[1:], _exp_pure(-v[1:] * h / 3.0))
    steps = jnp.stack([_rel_log(keys[:-1], p1), _rel_log(p1, p2), _rel_log(p2, keys[1:])], axis=1)
    return CatmullRom(times, keys, jnp.stack([p1, p2], axis=1), steps)
