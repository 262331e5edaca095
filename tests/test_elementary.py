"""The fused elementary functions and the curves' segment search, against NumPy."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quatjax import _soa
from quatjax._elementary import atan2_nonneg, sincos
from quatjax.splines._curve import _find_segment

DTYPES = [np.float64, np.float32]


def ulp(dtype):
    return float(np.finfo(dtype).eps)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("span", [1.0, 10.0, 1e3])
def test_sincos_within_an_ulp_of_numpy(dtype, span):
    x = np.random.default_rng(0).uniform(-span, span, 100_000).astype(dtype)
    x = np.concatenate([x, np.asarray([0.0, -0.0, math.pi / 4, math.pi / 2, math.pi], dtype)])
    s, c = jax.jit(sincos)(jnp.asarray(x))
    assert s.dtype == c.dtype == dtype
    exact = x.astype(np.float64)
    # float32 arguments of 1e3 carry the reduction to 8 ulp of the result (Cephes's
    # sinf stays within a few ulp up to 8192)
    tol = (1.5 if dtype == np.float64 else (1.5 if span <= 10 else 8.0)) * ulp(dtype)
    assert np.max(np.abs(np.asarray(s, np.float64) - np.sin(exact))) <= tol
    assert np.max(np.abs(np.asarray(c, np.float64) - np.cos(exact))) <= tol


def test_sincos_quadrants_and_non_finite():
    k = np.arange(-8, 9, dtype=np.float64)
    s, c = sincos(jnp.asarray(k * math.pi / 2))
    np.testing.assert_allclose(np.asarray(s), np.sin(k * math.pi / 2), atol=1e-15)
    np.testing.assert_allclose(np.asarray(c), np.cos(k * math.pi / 2), atol=1e-15)
    s, c = sincos(jnp.asarray([np.inf, -np.inf, np.nan]))
    assert np.all(np.isnan(np.asarray(s))) and np.all(np.isnan(np.asarray(c)))


@pytest.mark.parametrize("dtype", DTYPES)
def test_sincos_derivatives_are_exact_rules(dtype):
    x = jnp.asarray(np.linspace(-7.0, 7.0, 41), dtype)
    ones = jnp.ones_like(x)
    (s, c), (ds, dc) = jax.jvp(sincos, (x,), (ones,))
    np.testing.assert_array_equal(np.asarray(ds), np.asarray(c))
    np.testing.assert_array_equal(np.asarray(dc), np.asarray(-s))
    # second and third order, and reverse mode, by the same rules
    d2 = jax.vmap(jax.grad(jax.grad(lambda t: sincos(t)[0])))(x)
    d3 = jax.vmap(jax.grad(jax.grad(jax.grad(lambda t: sincos(t)[1]))))(x)
    tol = 4 * ulp(dtype)
    np.testing.assert_allclose(np.asarray(d2), -np.sin(np.asarray(x, np.float64)), atol=tol)
    np.testing.assert_allclose(np.asarray(d3), np.sin(np.asarray(x, np.float64)), atol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_atan2_nonneg_against_numpy(dtype):
    rng = np.random.default_rng(1)
    n = 100_000
    y = np.abs(rng.normal(size=n)) * rng.choice([1e-9, 1e-3, 1.0, 1e3], n)
    x = rng.normal(size=n) * rng.choice([1e-9, 1.0, 1e3], n)
    y, x = y.astype(dtype), x.astype(dtype)
    got = np.asarray(jax.jit(atan2_nonneg)(jnp.asarray(y), jnp.asarray(x)), np.float64)
    want = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    assert np.max(np.abs(got - want) / np.maximum(np.abs(want), 1.0)) <= 2.5 * ulp(dtype)
    # relative accuracy for tiny angles too (the rotation-vector logarithm relies on it)
    tiny = want < 1e-3
    assert np.max(np.abs(got[tiny] - want[tiny]) / want[tiny]) <= 2.5 * ulp(dtype)


def test_atan2_nonneg_special_points_and_derivative():
    y = jnp.asarray([0.0, 0.0, 1.0, 0.0, np.inf, 1.0, 1.0])
    x = jnp.asarray([0.0, -1.0, 0.0, 1.0, 1.0, 1.0, -1.0])
    want = [0.0, math.pi, math.pi / 2, 0.0, math.pi / 2, math.pi / 4, 3 * math.pi / 4]
    np.testing.assert_allclose(np.asarray(atan2_nonneg(y, x)), want, rtol=2e-16, atol=0)
    pts = [(0.3, 2.0), (2.0, 0.3), (0.5, -1.5), (1e-8, 1.0), (1.0, 1.0)]
    for yv, xv in pts:
        g = jax.grad(atan2_nonneg, argnums=(0, 1))(yv, xv)
        ref = jax.grad(jnp.arctan2, argnums=(0, 1))(yv, xv)
        np.testing.assert_allclose(np.asarray(g), np.asarray(ref), rtol=1e-15)
        h = jax.hessian(atan2_nonneg, argnums=(0, 1))(yv, xv)
        href = jax.hessian(jnp.arctan2, argnums=(0, 1))(yv, xv)
        np.testing.assert_allclose(np.asarray(h), np.asarray(href), rtol=1e-14, atol=1e-30)


def test_geodesic_equals_the_exp_log_form_with_derivatives():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(500, 4))
    b = rng.normal(size=(500, 4))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    # include equal, nearly equal and obtuse pairs (the geodesic follows signs as given)
    b[:50] = a[:50]
    b[50:100] = a[50:100] + 1e-9 * rng.normal(size=(50, 4))
    b[50:100] /= np.linalg.norm(b[50:100], axis=1, keepdims=True)
    u = jnp.asarray(rng.uniform(size=500))

    def new(u):
        return _soa.join(_soa.geodesic(_soa.split(jnp.asarray(a)), _soa.split(jnp.asarray(b)), u))

    def old(u):
        ab = _soa.mul(_soa.conj(_soa.split(jnp.asarray(a))), _soa.split(jnp.asarray(b)))
        step = _soa.exp_pure(_soa.scale(_soa.log_unit(ab), u))
        return _soa.join(_soa.mul(_soa.split(jnp.asarray(a)), step))

    ones = jnp.ones_like(u)
    np.testing.assert_allclose(np.asarray(new(u)), np.asarray(old(u)), atol=2e-15)
    d_new = jax.jvp(new, (u,), (ones,))[1]
    d_old = jax.jvp(old, (u,), (ones,))[1]
    np.testing.assert_allclose(np.asarray(d_new), np.asarray(d_old), atol=1e-14)
    dd_new = jax.jvp(lambda v: jax.jvp(new, (v,), (ones,))[1], (u,), (ones,))[1]
    dd_old = jax.jvp(lambda v: jax.jvp(old, (v,), (ones,))[1], (u,), (ones,))[1]
    np.testing.assert_allclose(np.asarray(dd_new), np.asarray(dd_old), atol=1e-13)
    # gradients with respect to the end points are finite at equal points
    g = jax.grad(lambda aa: jnp.sum(_soa.join(_soa.geodesic(_soa.split(aa), _soa.split(aa), 0.3))))
    assert np.all(np.isfinite(np.asarray(g(jnp.asarray(a[:5])))))


def _binary(times, t):
    i = np.searchsorted(times, t, side="right") - 1
    return np.clip(i, 0, len(times) - 2)


@pytest.mark.parametrize(
    "kind", ["uniform", "uneven", "clustered", "two keys", "float32", "many", "at knots"]
)
def test_segment_search_equals_binary_search(kind):
    rng = np.random.default_rng(3)
    dtype = np.float32 if kind == "float32" else np.float64
    n = {"two keys": 2, "many": 5000}.get(kind, 100)
    if kind == "uniform":
        times = np.arange(n, dtype=float)
    elif kind == "clustered":  # 30 knots inside one cell: the bucket search must defer
        times = np.sort(np.concatenate([np.arange(70.0), 35.0 + rng.uniform(0, 0.01, 30)]))
    else:
        times = np.cumsum(rng.uniform(0.2, 1.8, n))
    times = times.astype(dtype)
    t = rng.uniform(times[0], times[-1], 20_000).astype(dtype)
    if kind == "at knots":
        t = np.concatenate([times, np.nextafter(times, np.inf), np.nextafter(times, -np.inf)])
        t = np.clip(t, times[0], times[-1])
    got = np.asarray(jax.jit(_find_segment)(jnp.asarray(times), jnp.asarray(t)))
    np.testing.assert_array_equal(got, _binary(times, t))


def test_segment_search_under_vmap_over_curves():
    rng = np.random.default_rng(4)
    times = np.stack([np.cumsum(rng.uniform(0.2, 1.8, 30)) for _ in range(3)])
    times[1] = np.sort(np.concatenate([np.arange(20.0), 10.0 + rng.uniform(0, 1e-3, 10)]))
    t = np.stack([rng.uniform(tt[0], tt[-1], 1000) for tt in times])
    got = np.asarray(jax.vmap(_find_segment)(jnp.asarray(times), jnp.asarray(t)))
    for k in range(3):
        np.testing.assert_array_equal(got[k], _binary(times[k], t[k]))
