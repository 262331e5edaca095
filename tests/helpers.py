"""Shared samplers and comparison helpers for the tests."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from quatjax import splines as qs

BATCH_SHAPES = [(), (1,), (3, 1, 2, 1)]

# `jax.jit` for the tests' heavy compiled oracles, with the fit's compiler options (the
# same results, compiled in ~0.6x the time); none under the test run's own flags
# (`conftest.py`), which set the same two options.
jit_with_options = functools.partial(jax.jit, compiler_options=qs.compiler_options())


def xla_flags_as_shipped(env) -> str:
    """`env["XLA_FLAGS"]` without the test run's own flags (`conftest.py`), for a
    subprocess that compiles at XLA's defaults and the fit's own options, as for a user."""
    flags = env.get("XLA_FLAGS", "")
    if env.get("QUATJAX_TEST_XLA_FLAGS"):
        flags = flags.replace(env["QUATJAX_TEST_XLA_FLAGS"], "")
    return " ".join(flags.split())


def random_quats(rng: np.random.Generator, shape=(), dtype=np.float64) -> np.ndarray:
    g = rng.normal(size=tuple(shape) + (4,))
    return (g / np.linalg.norm(g, axis=-1, keepdims=True)).astype(dtype)


def random_vectors(rng, shape=(), scale=1.0, dtype=np.float64) -> np.ndarray:
    return (scale * rng.normal(size=tuple(shape) + (3,))).astype(dtype)


def near_identity(rng, shape=(), eps=1e-7) -> np.ndarray:
    r = rng.normal(size=tuple(shape) + (3,))
    r = eps * r / np.linalg.norm(r, axis=-1, keepdims=True)
    th = np.linalg.norm(r, axis=-1, keepdims=True)
    return np.concatenate([np.cos(th / 2), np.sin(th / 2) * r / th], axis=-1)


def assert_rot_close(p, q, atol):
    """Equal as rotations: q or -q."""
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    d = np.minimum(np.abs(p - q).max(axis=-1), np.abs(p + q).max(axis=-1))
    assert np.all(d <= atol), f"max rotation mismatch {d.max():.3e} > {atol:.1e}"


def central_jacobian(f, x, h=1e-6):
    """Central-difference Jacobian of f at x (float64), shape f(x).shape + x.shape."""
    x = np.asarray(x, np.float64)
    fx = np.asarray(f(jnp.asarray(x)))
    jac = np.zeros(fx.shape + x.shape)
    for idx in np.ndindex(*x.shape):
        e = np.zeros_like(x)
        e[idx] = h
        fp = np.asarray(f(jnp.asarray(x + e)))
        fm = np.asarray(f(jnp.asarray(x - e)))
        jac[(...,) + idx] = (fp - fm) / (2 * h)
    return jac


def check_grads_3ways(f, x, atol=1e-7, fd_atol=1e-6, h=1e-6):
    """jacfwd == jacrev (tight) and both == central differences; all finite."""
    x = jnp.asarray(x, jnp.float64)
    jf = np.asarray(jax.jacfwd(f)(x))
    jr = np.asarray(jax.jacrev(f)(x))
    assert np.all(np.isfinite(jf)), "jacfwd not finite"
    assert np.all(np.isfinite(jr)), "jacrev not finite"
    np.testing.assert_allclose(jf, jr, atol=atol, rtol=0)
    fd = central_jacobian(f, x, h)
    np.testing.assert_allclose(jf, fd, atol=fd_atol, rtol=0)
    return jf


def assert_batch_is_its_members(curves, t, samples):
    """A batch of curves (`jax.vmap` of a constructor) evaluated whole equals its members
    (`samples`: each member's orientations at `t`, evaluated on its own), and its
    velocity, acceleration, `energy` (and the Euler-Lagrange residual where the curve
    has one) equal its members mapped by `jax.vmap`, to rounding; the samples also under
    `jit` and with the batch's axes reshaped to two."""
    close = functools.partial(np.testing.assert_allclose, rtol=1e-12, atol=1e-12)
    close(curves(t), samples)
    close(jax.jit(lambda c: c(t))(curves), samples)
    two = jax.tree_util.tree_map(
        lambda a: a.reshape(1, *a.shape) if isinstance(a, jax.Array | np.ndarray) else a, curves
    )
    close(two(t)[0], samples)
    methods = [
        qs.energy,
        lambda c: c.angular_velocity(t),
        lambda c: c.angular_acceleration(t, "body"),
    ]
    if hasattr(curves, "euler_lagrange_residual"):
        methods.append(lambda c: c.euler_lagrange_residual(t))
    for m in methods:
        got = m(curves)
        assert got.shape[:1] == samples.shape[:1]
        close(got, jax.vmap(m)(curves))
