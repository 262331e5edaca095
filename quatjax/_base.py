"""Shared types, shape checks and dtype-aware thresholds.

Every public function takes quaternions as arrays of shape `(..., 4)`, scalar
first: `[w, x, y, z]` = `w + x i + y j + z k`, Hamilton algebra (`ij = k`).
"""

from __future__ import annotations

import functools
import inspect
import operator
from collections.abc import Callable
from typing import TypeVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

Quaternion = Float[Array, "*batch 4"]  # (w, x, y, z), Hamilton, scalar first
Vector = Float[Array, "*batch 3"]
Matrix = Float[Array, "*batch 3 3"]
Scalar = Float[Array, "*batch"]


_F = TypeVar("_F", bound=Callable)

# Arguments that `jax.jit` takes as they are; lists and tuples of numbers become arrays
# first (`as_float`, which names the argument where they are not numbers); anything
# else (a string, an object) sends the call down the eager path, where the function's
# own checks name it.
_ARRAY_LIKE = (jax.Array, np.ndarray, np.generic, bool, int, float, complex)
_STATIC = (str, bool, int, np.bool_, np.integer)


def compiled(
    *static: str, checks: bool = False, before: Callable | None = None
) -> Callable[[_F], _F]:
    """Run a public op or curve constructor as one compiled program when it is called
    eagerly (`jax.jit`; `equinox.filter_jit` with `checks=True`).

    Eagerly, JAX dispatches a function's few dozen primitives one by one, each
    compiled on its first use. On 100 quaternions (float64, 2-core CPU, fresh
    processes): a first `multiply` 0.45 s and later calls 3.9 ms op by op, 0.08-0.11 s
    and 27 us compiled; `slerp` 1.6-1.7 s / 5.1 ms against 0.25-0.34 s / 0.24-0.29 ms;
    `from_matrix` 1.1 s / 200 ms (its `lax.cond` traced both branches anew on every
    call) against 0.35-0.39 s / 44-60 us; the four closed-form curves through 8 keys
    6.5 s against 2.5 s in a fresh process (B-spline 3.1 -> 0.55 s). Inside the
    caller's `jit`, `vmap` or `grad` an op is inlined into the caller's program
    (`inline=True`), as if undecorated; its trace is cached by shapes there too.

    `static` names the parameters that select code rather than carry data (`seq`,
    `degrees`, `shortest`, `axis`): strings, bools or integers, static arguments of
    the `jit`. Lists and tuples given as data become arrays first (`as_float`, named
    by their parameter). A call with anything else there (a list for `seq`, a string
    for a quaternion) runs undecorated, so that the function's own checks report it.

    `checks=True` for functions with `equinox.error_if` checks at run time (the curve
    constructors' key times): compiled by `equinox.filter_jit`, which raises a failed
    check as `equinox.EquinoxRuntimeError` with its message, where under `jax.jit` it
    surfaces as an XLA callback error. (`filter_jit` takes every non-array argument as
    static, and costs more per call: fine for constructors, not for the ops.)

    `before`, called with the call's arguments ahead of the program, checks values that
    it can read where they are not traced (the non-negative weights of `mean` and
    `align_vectors`): inside the program they are always traced.
    """

    def decorate(fn: _F) -> _F:
        if checks:
            jitted = eqx.filter_jit(fn)
        else:
            jitted = jax.jit(fn, static_argnames=static, inline=True)
        # positions of the static parameters: no `inspect.Signature.bind` per call
        # (~2.9 us of an eager call's ~10.6 us on one quaternion, measured)
        names = list(inspect.signature(fn).parameters)
        static_at = {i for i, name in enumerate(names) if name in static}

        def takes(is_static: bool, value) -> bool:
            if is_static:
                return isinstance(value, _STATIC)
            return value is None or isinstance(value, _ARRAY_LIKE)

        def takes_all(args, kwargs) -> bool:
            return all(takes(i in static_at, v) for i, v in enumerate(args)) and all(
                takes(name in static, v) for name, v in kwargs.items()
            )

        def data(value, name: str, is_static: bool):
            if not is_static and isinstance(value, (list, tuple)):
                return as_float(value, name)
            return value

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            if before is not None:
                before(*args, **kwargs)
            if takes_all(args, kwargs):
                return jitted(*args, **kwargs)
            if len(args) <= len(names):  # else the function's own TypeError
                args = tuple(data(v, names[i], i in static_at) for i, v in enumerate(args))
                kwargs = {k: data(v, k, k in static) for k, v in kwargs.items()}
                if takes_all(args, kwargs):
                    return jitted(*args, **kwargs)
            return fn(*args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return decorate


def as_float(x: ArrayLike, name: str) -> Array:
    """`x` as a floating-point JAX array; integers and bools become the default float.

    The dtype of a floating input is kept: nothing silently upcasts or downcasts.
    """
    try:
        x = jnp.asarray(x)
    except TypeError as err:
        raise ValueError(f"`{name}` must be an array of numbers, got {type(x).__name__}.") from err
    if not jnp.issubdtype(x.dtype, jnp.floating):
        if jnp.issubdtype(x.dtype, jnp.complexfloating):
            raise ValueError(f"`{name}` must be real, got dtype {x.dtype}.")
        x = x.astype(jnp.result_type(float))
    return x


def float_dtype(dtype, name: str = "dtype"):
    """`dtype` as a NumPy dtype, checked to be a real floating one (quaternions are float
    arrays), else a `ValueError` naming it; `None` is JAX's default float."""
    if dtype is None:
        return np.dtype(jnp.result_type(float))
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise ValueError(f"`{name}` must be a floating dtype, got {dtype!r}.") from None
    if not jnp.issubdtype(dt, jnp.floating):
        raise ValueError(f"`{name}` must be a floating dtype (as float32), got {dt}.")
    return dt


def check_last(x: ArrayLike, size: int, name: str) -> Array:
    """Check that `x` has trailing dimension `size` (a trace-time `ValueError`)."""
    x = as_float(x, name)
    if x.ndim == 0 or x.shape[-1] != size:
        raise ValueError(f"`{name}` must have shape (..., {size}), got shape {tuple(x.shape)}.")
    return x


def check_matrix(m: ArrayLike, name: str) -> Array:
    m = as_float(m, name)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"`{name}` must have shape (..., 3, 3), got shape {tuple(m.shape)}.")
    return m


def broadcast_batch(**named: tuple[int, ...]) -> tuple[int, ...]:
    """Broadcast the batch shapes `named` (name -> shape), naming them on failure."""
    try:
        return tuple(np.broadcast_shapes(*named.values()))
    except ValueError:
        got = ", ".join(f"`{k}` batch shape {tuple(v)}" for k, v in named.items())
        raise ValueError(f"Shapes do not broadcast: {got}.") from None


def check_count(value, name: str, least: int, alternative: str = "") -> int:
    """`value` as a Python integer of at least `least` (0: "non-negative", 1: "positive"):
    ints, NumPy integers and anything with `__index__` (a 0-d integer array), not bools;
    else a `ValueError` naming it, and `alternative`, what else it may be (as
    `" or `None` (no limit)"`)."""
    count = None
    if not isinstance(value, bool):
        try:
            count = operator.index(value)
        except TypeError:
            pass
    if count is None or count < least:
        kind = "positive" if least == 1 else "non-negative" if least == 0 else f">= {least}"
        raise ValueError(f"`{name}` must be a {kind} integer{alternative}, got {value!r}.")
    return count


def same_dtype(name_a: str, a: Array, name_b: str, b: Array) -> None:
    if a.dtype != b.dtype:
        raise ValueError(
            f"`{name_a}` has dtype {a.dtype} but `{name_b}` has dtype {b.dtype}; "
            "quatjax never casts silently, convert one of them explicitly."
        )


def safe_sqrt(n2: Array) -> Array:
    """`sqrt(n2)` for `n2 >= 0` whose derivative at `n2 = 0` is zero, not NaN.

    The "double where": `sqrt` is never evaluated at 0, so its infinite slope
    there cannot reach the gradient (norms, hypotenuses, lengths of vector parts).
    """
    zero = n2 == 0
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, n2)))


def cross(a: Array, b: Array) -> Array:
    """`a x b` over the trailing axis of `(..., 3)` arrays, from component slices.

    `jnp.cross` permutes with gathers, and its reverse mode transposes them into
    scatters: a `rotate` built from two `jnp.cross` measured 2.9-4.2x a jitted
    `a + b` at 10^6 elements and 27-42x for its gradient; from two of these,
    3.1-3.6x and 8.5-12x (which is why `rotate` itself is written out in components).
    """
    ax, ay, az = a[..., 0:1], a[..., 1:2], a[..., 2:3]
    bx, by, bz = b[..., 0:1], b[..., 1:2], b[..., 2:3]
    return jnp.concatenate([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def series_threshold(dtype) -> float:
    """Threshold on a *squared* angle below which Taylor series replace closed forms.

    Closed forms like `sin(x)/x` lose relative accuracy `eps/x^2` in their
    derivative (catastrophic cancellation in `x cos x - sin x`), while a series
    truncated after the `x^6` term errs by about `x^8/9!`. The threshold balances
    the two: 1e-3 (float64: derivative error ~2e-13, series error ~3e-18) and
    5e-2 (float32: ~2e-6 and ~2e-11). Cheaper 2-term series with the thresholds
    jaxlie uses (1e-10/1e-5 on the angle) give derivatives with relative error
    1e-6 within 1e-7 of the identity, which is what we set out to avoid.
    """
    return 1e-3 if jnp.dtype(dtype) == jnp.float64 else 5e-2


def tiny(dtype) -> float:
    return float(jnp.finfo(dtype).tiny) * 1e3
