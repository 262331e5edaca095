"""The curve interface shared by every rotation curve, and the checks of its inputs."""

from __future__ import annotations

import abc
import functools
import inspect

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .. import _base
from .._algebra import _conj, _mul, _norm2
from .._base import as_float
from ._compile import _batched_values, _eager_trace, compiled


class AbstractCurve(eqx.Module):
    """A rotation curve `q(t)` on `[times[0], times[-1]]`, a PyTree.

    Every curve is evaluated in O(1) per sample: the segment is found by a bucket
    search (`_find_segment`, checked, with binary search as the fallback), then a
    closed form is evaluated. Outside the time range
    the curve is **clamped**: it holds the end orientation, with zero angular
    velocity and acceleration (the same for every curve).

    Angular velocity and acceleration are exact: `jax.jvp` through the closed
    form, never finite differences. With `q' = dq/dt`:

    - world frame: `omega = 2 q' q*`, `alpha = d(omega)/dt = 2 (q'' q* + q' q'*)`;
    - body frame: `omega_b = 2 q* q'`, `alpha_b = 2 (q'* q' + q* q'')`.

    **Fields:** `times` `(n,)`; `keys` `(n, 4)`: the key (or control) rotations,
    normalised and made sign-continuous (`keys[i] . keys[i+1] >= 0`).

    **A batch of curves**, as `jax.vmap` of a constructor returns it (every array field
    with the batch's leading axes: `times` `(*batch, n)`), is evaluated member by member
    at the same `t`: `c(t)` -> `batch + t.shape + (4,)`, the velocity and acceleration
    `batch + t.shape + (3,)`, `energy(c)` -> `batch`. (Inside your own `jax.vmap` over
    the curves each member is one curve, with its own `t` if you map that too.)
    """

    times: eqx.AbstractVar[Float[Array, " n"]]
    keys: eqx.AbstractVar[Float[Array, "n 4"]]

    @abc.abstractmethod
    def _segment(self, i: Int[Array, "..."], u: Float[Array, "..."]) -> Float[Array, "... 4"]:
        """Orientation on segment `i` at local parameter `u` in `[0, 1]`."""

    def _locate(self, t: Array) -> tuple[Array, Array]:
        times = self.times
        t0, t1 = times[0], times[-1]
        # `where`, not `clip`: at exactly an end the derivative must come from inside
        # (jnp.clip's derivative is 1/2 at its bounds).
        tc = jnp.where(t < t0, t0, jnp.where(t > t1, t1, t))
        i = _find_segment(times, tc)
        u = (tc - times[i]) / (times[i + 1] - times[i])
        return i, u

    # `__call__` and `angular_velocity` are compiled (`_orientation`, `_velocity`; `t`
    # made an array first, so that a Python float is not a static argument): eagerly,
    # each of their few hundred ops is dispatched on its own. First calls on 2001
    # samples of 8 keys in a fresh process (2-core CPU): orientation 3.4-3.8 s eager
    # against 0.5-1.1 s compiled (minimal, squad, Catmull-Rom), velocity 4.6-5.8 s
    # against 0.7-3.0 s (slerp, squad, Catmull-Rom); later calls 100-300 ms against
    # 1-4 ms. The acceleration's second-order jvp stays eager: compiled, Catmull-Rom's
    # took 8.6 s against 6.1 s (`energy`, on the segments with `compiler_options()`,
    # is compiled: `_energy_on_segments`). The price: eager
    # calls share their compiled ops across curve types, so a fresh session sampling
    # all five types (orientation, velocity, acceleration) took 27.6 s against 20.8 s
    # eager; XLA's faster-compiling options (`compiler_options`) gained ~10% here.
    def __call__(self, t: ArrayLike) -> Float[Array, "... 4"]:
        """Orientation at times `t` (any shape) -> `t.shape + (4,)`."""
        return _orientation(self, jnp.asarray(t, dtype=self.times.dtype))

    def _energy(self, order: int) -> Array:
        """`energy` with `order` nodes per segment (`_energy_on_segments`)."""
        return _energy_on_segments(self, order)

    def _evaluate(self, t: Array) -> Array:
        i, u = self._locate(t)
        return self._segment(i, u)

    def _acceleration(self, t: Array, frame: str) -> Array:
        q, dq, ddq = self._derivatives(t)
        if frame == "world":
            a = _mul(ddq, _conj(q)) + _mul(dq, _conj(dq))
        else:
            a = _mul(_conj(dq), dq) + _mul(_conj(q), ddq)
        return 2.0 * a[..., 1:]

    def _derivatives(self, t: ArrayLike):
        t = jnp.asarray(t, dtype=self.times.dtype)
        ones = jnp.ones_like(t)

        def first(s):
            return jax.jvp(self._evaluate, (s,), (ones,))

        (q, dq), (_, ddq) = jax.jvp(first, (t,), (ones,))
        return q, dq, ddq

    def angular_velocity(self, t: ArrayLike, frame: str = "world") -> Float[Array, "... 3"]:
        """Angular velocity (rad/s) at `t` -> `t.shape + (3,)`, world or body frame."""
        _check_frame(frame)
        return _velocity(self, jnp.asarray(t, dtype=self.times.dtype), frame)

    def angular_acceleration(self, t: ArrayLike, frame: str = "world") -> Float[Array, "... 3"]:
        """Angular acceleration (rad/s^2) at `t` -> `t.shape + (3,)`, world or body frame."""
        _check_frame(frame)
        t = jnp.asarray(t, dtype=self.times.dtype)
        return each_member(self, lambda c: c._acceleration(t, frame))


def each_member(curve: AbstractCurve, fn):
    """`fn(curve)`; for a batch of curves (`times` `(*batch, n)`: `jax.vmap` of a
    constructor), `fn` of each member, stacked along the batch's leading axes (every
    array field mapped along its leading axis, one `equinox.filter_vmap` per batch axis).

    Without it a batch's `times` reached the segment search whole, which failed deep
    inside with "mul got incompatible shapes for broadcasting: (6,), (8,)".
    """
    for _ in range(jnp.ndim(curve.times) - 1):
        fn = eqx.filter_vmap(fn)
    return fn(curve)


@eqx.filter_jit
def _orientation(curve: AbstractCurve, t: Array) -> Array:
    return each_member(curve, lambda c: c._evaluate(t))


@eqx.filter_jit
def _velocity(curve: AbstractCurve, t: Array, frame: str) -> Array:
    def one(c):
        q, dq = jax.jvp(c._evaluate, (t,), (jnp.ones_like(t),))
        w = _mul(dq, _conj(q)) if frame == "world" else _mul(_conj(q), dq)
        return 2.0 * w[..., 1:]

    return each_member(curve, one)


_CELLS_PER_SEGMENT = 4
_STEPS = 3


def _find_segment(times: Array, t: Array) -> Array:
    """Index `i` with `times[i] <= t < times[i+1]` (the last segment for `t = times[-1]`),
    for `t` already clamped to `[times[0], times[-1]]`.

    A bucket search: `[times[0], times[-1]]` is cut into `4 (n - 1)` equal cells and a
    table (built here, `searchsorted` of the cell edges, O(n)) holds for each cell the
    segment one before the one holding its left edge; a sample then starts there and
    steps right at most three times. The result is checked (`times[i] <= t <
    times[i+1]`) and, if any sample fails (more than two knots in its cell), all
    are located by binary search instead, so the answer is always the
    binary search's. For 10^5 samples on 100 keys, float64, 2-core CPU: 0.3-0.4 ms
    against 0.75-0.9 ms for `searchsorted(method="scan_unrolled")` (the fastest of
    its methods: "scan" 2.2 ms, "compare_all" 12, "sort" 23). Under `vmap` over
    curves the `cond` becomes a `select` and both searches run.
    """
    last = times.shape[0] - 2
    cells = _CELLS_PER_SEGMENT * (last + 1)
    t0, span = times[0], times[-1] - times[0]
    edges = t0 + span * (jnp.arange(cells, dtype=times.dtype) / cells)
    start = jnp.searchsorted(times, edges, side="right", method="scan_unrolled") - 2
    start = jnp.clip(start, 0, last).astype(jnp.int32)
    cell = jnp.clip(jnp.floor((t - t0) * (cells / span)), 0, cells - 1).astype(jnp.int32)
    i = start[cell]
    for _ in range(_STEPS):
        i = jnp.minimum(i + (t >= times[i + 1]).astype(jnp.int32), last)
    found = (times[i] <= t) & ((t < times[i + 1]) | (i == last))

    def binary(_):
        j = jnp.searchsorted(times, t, side="right", method="scan_unrolled")
        return jnp.clip(j - 1, 0, last).astype(jnp.int32)

    return jax.lax.cond(jnp.all(found), lambda _: i, binary, None)


def _check_frame(frame: str) -> None:
    if frame not in ("world", "body"):
        raise ValueError(f"`frame` must be 'world' or 'body', got {frame!r}.")


def input_checks(names: tuple[str, str] = ("times", "keys")) -> tuple[str, str, str]:
    """The messages of `check_times_keys`' run-time checks, in the order it makes them."""
    tn, kn = names
    return (
        f"`{tn}` must be finite and strictly increasing.",
        f"`{kn}` must be finite (no NaN).",
        f"`{kn}` must be non-zero quaternions.",
    )


def check_times_keys(times: ArrayLike, keys: ArrayLike, names=("times", "keys"), check=None):
    """Validate `(times, keys)`: shapes at trace time; at run time, finite and strictly
    increasing times and finite, non-zero keys (the messages of `input_checks`).

    `check(x, pred, message)` makes the run-time checks (default `equinox.error_if`).
    """
    tn, kn = names
    keys = as_float(keys, kn)
    if keys.ndim != 2 or keys.shape[-1] != 4:
        raise ValueError(f"`{kn}` must have shape (n, 4), got shape {tuple(keys.shape)}.")
    times = as_float(times, tn)
    if times.dtype != keys.dtype:
        times = times.astype(keys.dtype)
    if times.ndim != 1:
        raise ValueError(f"`{tn}` must have shape (n,), got shape {tuple(times.shape)}.")
    if times.shape[0] != keys.shape[0]:
        raise ValueError(
            f"`{tn}` and `{kn}` must have the same length, "
            f"got {times.shape[0]} and {keys.shape[0]}."
        )
    if keys.shape[0] < 2:
        raise ValueError(f"A curve needs at least 2 keys, got {keys.shape[0]}.")
    check = check or eqx.error_if
    messages = input_checks(names)
    bad_times = jnp.any(jnp.diff(times) <= 0) | jnp.any(~jnp.isfinite(times))
    times = check(times, bad_times, messages[0])
    keys = check(keys, ~jnp.all(jnp.isfinite(keys)), messages[1])
    keys = check(keys, jnp.any(_norm2(keys) == 0), messages[2])
    return times, keys


def _entry(x) -> str:
    """A value for a message: the shortest repr of its dtype (NumPy's `str`)."""
    x = np.asarray(x)
    return str(x[()]) if x.ndim == 0 else "[" + ", ".join(_entry(v) for v in x) + "]"


def _bad_entries(check: int, times, keys, names=("times", "keys")):
    """`(bad, times, keys)`: which entries of concrete inputs fail `check_times_keys`'
    check `check`, on the values as the check saw them (times in the keys' dtype, and
    the keys' squared norm, which may underflow)."""
    k = np.asarray(as_float(keys, names[1]))
    t = np.asarray(as_float(times, names[0])).astype(k.dtype)
    if check == 0:
        bad = ~np.isfinite(t)
        bad[1:] |= ~(t[1:] > t[:-1])
    else:
        bad = ~np.all(np.isfinite(k), axis=-1) if check == 1 else np.sum(k * k, axis=-1) == 0
    return bad, t, k


def in_member(message: str, member: int | None) -> str:
    """`message` ("...: detail.") with the vmapped batch's `member` named."""
    if member is None:
        return message
    return message.replace(": ", f": in member {member} of the vmapped batch, ", 1)


def where_inputs_fail(check: int, times, keys, names=("times", "keys"), member=None) -> str:
    """`input_checks(names)[check]` for concrete inputs that fail it, with the first
    entry that does: e.g. "`times` must be finite and strictly increasing: times[2] =
    1.0 does not exceed times[1] = 1.5." (host-side, after an eager call's check), and
    the batch's `member` where given; the plain message where no entry fails."""
    tn, kn = names
    message = input_checks(names)[check]
    bad, t, k = _bad_entries(check, times, keys, names)
    if not bad.any():  # not these values (e.g. changed since the call)
        return message
    i = int(np.argmax(bad))
    if check == 1:
        detail = f"{kn}[{i}] = {_entry(k[i])}."
    elif check == 2:
        detail = f"{kn}[{i}] = {_entry(k[i])} has zero norm."
    elif not np.isfinite(t[i]):
        detail = f"{tn}[{i}] is {_entry(t[i])}."
    else:
        detail = f"{tn}[{i}] = {_entry(t[i])} does not exceed {tn}[{i - 1}] = {_entry(t[i - 1])}."
    return in_member(f"{message[:-1]}: {detail}", member)


def _failing_member(check: int, times, keys, names):
    """Under one eager `jax.vmap`: `(member, times, keys)` of the first member whose
    inputs fail `check` (the check the batch reports: equinox raises the largest check
    index of its members); `None` where the values cannot be read."""
    trace = _eager_trace(cpu_only=False)
    values = None if trace is None else _batched_values(trace, (times, keys))
    if values is None:
        return None
    t, k = (np.asarray(v) for v in values)
    for member in range(t.shape[0]):
        if _bad_entries(check, t[member], k[member], names)[0].any():
            return member, t[member], k[member]
    return None


def curve_constructor(fn):
    """A curve constructor `fn(times, keys)` (its first two parameters, checked by
    `check_times_keys`) as one compiled program (`compiled(checks=True)`), whose failed
    run-time check, in an eager call, also names the first entry that fails it
    (`where_inputs_fail`), and under one eager `jax.vmap` the member. Inside a caller's
    `jit` the check's message is the plain one of `input_checks`: the program cannot
    format its values into the message."""
    program = _base.compiled(checks=True)(fn)
    names = tuple(inspect.signature(fn).parameters)[:2]
    messages = input_checks(names)

    @functools.wraps(fn)
    def constructor(*args, **kwargs):
        try:
            return program(*args, **kwargs)
        except eqx.EquinoxRuntimeError as err:
            text = str(err)
            check = next((i for i, m in enumerate(messages) if m in text), None)
            values = (*args, *(kwargs[k] for k in names[len(args) :] if k in kwargs))
            if check is None or len(values) < 2:
                raise
            member, (times, keys) = None, values[:2]
            if isinstance(times, jax.core.Tracer) or isinstance(keys, jax.core.Tracer):
                found = _failing_member(check, times, keys, names)
                if found is None:
                    raise  # inside other transformations: the plain message
                member, times, keys = found
            detail = where_inputs_fail(check, times, keys, names, member)
            raise type(err)(text.replace(messages[check], detail)) from None

    return constructor


def unflip(keys: Array) -> Array:
    """Normalise keys and flip signs so that neighbours lie in one hemisphere.

    `q` and `-q` are one rotation; choosing `keys[i] . keys[i+1] >= 0` makes each
    segment take the shorter arc (steps below 180 degrees stay continuous).
    """
    keys = keys * jax.lax.rsqrt(_norm2(keys))[..., None]
    d = jnp.sum(keys[1:] * keys[:-1], axis=-1)
    flips = jnp.where(d < 0, -1.0, 1.0).astype(keys.dtype)
    signs = jnp.concatenate([jnp.ones((1,), keys.dtype), jnp.cumprod(flips)])
    return keys * signs[:, None]


def gauss_legendre(order: int, dtype) -> tuple[Array, Array]:
    """Gauss-Legendre nodes and weights on `[0, 1]`."""
    x, w = np.polynomial.legendre.leggauss(order)
    return jnp.asarray(0.5 * (x + 1.0), dtype), jnp.asarray(0.5 * w, dtype)


def energy(curve: AbstractCurve, order: int = 16) -> Float[Array, ""]:
    """`J = integral |angular acceleration|^2 dt` over `[times[0], times[-1]]`.

    Gauss-Legendre quadrature with `order` nodes per segment (exact for
    polynomial integrands of degree `2 order - 1`). Body and world
    accelerations have equal norms. Impulses at the keys (piecewise slerp's
    velocity jumps) are not counted: within each segment slerp has `J = 0`.
    Barr et al.'s S^3 "tangential acceleration" energy is `J / 4`. For a batch of
    curves (`AbstractCurve`), `J` of each member: shape `batch`.
    """
    order = _base.check_count(order, "order", 1)
    return each_member(curve, lambda c: c._energy(order))


@compiled
def _energy_on_segments(curve: AbstractCurve, order: int) -> Array:
    """`energy`: each segment's `_segment(i, u)` at its own nodes, differentiated twice in
    `u` (`d/dt = h^-1 d/du`), body frame: `alpha_b = 2 (q'* q' + q* q'')`.

    The same quadrature as sampling `angular_acceleration` at `t_i + h_i u_g` (equal to
    rounding), without the segment search, as one compiled program (with
    `compiler_options()` when called eagerly). Measured in new processes (20 keys,
    2-core CPU), first call / later calls: Catmull-Rom 3.1-4.4 s / 1.3-1.9 ms against
    7.0 s / 429 ms for the eager second-order jvp of the samples, squad 1.2-1.5 s /
    0.7-0.9 ms against 6.5 s / 337 ms, B-spline 1.3 s / 0.7 ms against 5.9 s / 296 ms,
    piecewise slerp 0.3-0.4 s / 0.7 ms against 5.5 s / 200 ms; compiled at XLA's
    defaults, Catmull-Rom took 7.6 s / 28 ms. Where the eager acceleration has run
    first (sharing its compiled primitives with the eager energy), a new session
    sampling the four curves' accelerations and then their energies took 18.6-20.3 s
    against 18.2 s, and the energies again 4-7 ms against 1.2 s. (Compiling
    `angular_acceleration` the same way, with the options: 2001 samples, first / later
    calls, Catmull-Rom 6.5 s / 4.2 ms against 6.0 s / 282 ms, squad 2.0 s / 3.1 ms
    against 6.0 s / 214 ms, B-spline 1.3 s / 0.9 ms against 5.7 s / 378 ms; but a new
    session sampling all five curves' orientation, velocity and acceleration took
    31-34 s against 26 s, each type compiling its own program: left eager.)
    """
    times = curve.times
    x, w = gauss_legendre(order, times.dtype)
    n = times.shape[0]
    h = jnp.diff(times)[:, None]
    i = jnp.broadcast_to(jnp.arange(n - 1)[:, None], (n - 1, order))
    u = jnp.broadcast_to(x[None, :], (n - 1, order))
    ones = jnp.ones_like(u)

    def first(v):
        return jax.jvp(lambda s: curve._segment(i, s), (v,), (ones,))

    (q, dq), (_, ddq) = jax.jvp(first, (u,), (ones,))
    a = 2.0 * (_mul(_conj(dq), dq) + _mul(_conj(q), ddq))[..., 1:] / (h * h)[..., None]
    return jnp.sum(h * w * jnp.sum(a * a, axis=-1))
