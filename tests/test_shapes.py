"""Batch shapes, broadcasting, dtype preservation, jit and vmap equal eager."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quatjax as qj

from .helpers import BATCH_SHAPES, random_quats, random_vectors

UNARY_Q = {
    "conjugate": (qj.conjugate, 4),
    "inverse": (qj.inverse, 4),
    "normalize": (qj.normalize, 4),
    "norm": (qj.norm, None),
    "exp": (qj.exp, 4),
    "log": (qj.log, 4),
    "to_rotvec": (qj.to_rotvec, 3),
    "to_matrix": (qj.to_matrix, (3, 3)),
    "angle": (qj.angle, None),
    "canonicalize": (qj.canonicalize, 4),
    "to_euler": (lambda q: qj.to_euler(q, "ZXY"), 3),
    "to_xyzw": (qj.to_xyzw, 4),
    "from_xyzw": (qj.from_xyzw, 4),
    "to_axis_angle": (lambda q: qj.to_axis_angle(q)[0], 3),
}


def tail(kind):
    if kind is None:
        return ()
    return (kind,) if isinstance(kind, int) else kind


@pytest.mark.parametrize("shape", BATCH_SHAPES)
@pytest.mark.parametrize("name", sorted(UNARY_Q))
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_unary_shapes_dtype_jit(shape, name, dtype):
    f, out_tail = UNARY_Q[name]
    q = jnp.asarray(random_quats(np.random.default_rng(0), shape), dtype)
    out = f(q)
    assert out.shape == shape + tail(out_tail)
    assert out.dtype == dtype
    np.testing.assert_allclose(jax.jit(f)(q), out, atol=1e-6 if dtype == jnp.float32 else 1e-14)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_binary_broadcasting(dtype):
    rng = np.random.default_rng(1)
    p = jnp.asarray(random_quats(rng, (3, 1, 2, 1)), dtype)
    q = jnp.asarray(random_quats(rng, (5,)), dtype)
    v = jnp.asarray(random_vectors(rng, (2, 5)), dtype)
    t = jnp.linspace(0, 1, 5, dtype=dtype)
    assert qj.multiply(p, q).shape == (3, 1, 2, 5, 4)
    assert qj.dot(p, q).shape == (3, 1, 2, 5)
    assert qj.rotate(p, v).shape == (3, 1, 2, 5, 3)
    assert qj.slerp(p, q, t).shape == (3, 1, 2, 5, 4)
    assert qj.distance(p, q).shape == (3, 1, 2, 5)
    assert qj.power(q, t).shape == (5, 4)
    for out in [qj.multiply(p, q), qj.rotate(p, v), qj.slerp(p, q, t), qj.nlerp(p, q, t)]:
        assert out.dtype == dtype
    # broadcast result equals the explicit loop
    full = np.asarray(qj.multiply(p, q))
    for i, k in [(0, 0), (2, 1)]:
        np.testing.assert_allclose(full[i, 0, k, 3], qj.multiply(p[i, 0, k, 0], q[3]), atol=1e-6)


def test_vmap_equals_eager():
    rng = np.random.default_rng(2)
    p, q = random_quats(rng, (7,)), random_quats(rng, (7,))
    v = random_vectors(rng, (7,))
    t = rng.uniform(size=7)
    pairs = [
        (qj.multiply, (p, q)),
        (qj.rotate, (p, v)),
        (qj.slerp, (p, q, t)),
        (qj.distance, (p, q)),
        (lambda a: qj.to_euler(a, "xyz"), (p,)),
        (lambda a: qj.from_euler(a, "XYZ"), (v,)),
        (qj.from_matrix, (np.asarray(qj.to_matrix(p)),)),
        (qj.from_rotvec, (v,)),
    ]
    for f, args in pairs:
        np.testing.assert_allclose(jax.vmap(f)(*args), f(*args), atol=1e-14)
        np.testing.assert_allclose(jax.jit(jax.vmap(f))(*args), f(*args), atol=1e-14)


def test_identity_and_random_shapes():
    assert qj.identity().shape == (4,)
    assert qj.identity().dtype == jnp.float32
    assert qj.identity((2, 3), jnp.float64).shape == (2, 3, 4)
    np.testing.assert_array_equal(qj.identity((2,)), [[1, 0, 0, 0]] * 2)
    assert qj.random(jax.random.key(0), (3, 2), jnp.float64).shape == (3, 2, 4)


def test_integer_input_is_promoted_to_float():
    out = qj.to_matrix(np.array([1, 0, 0, 0]))
    assert jnp.issubdtype(out.dtype, jnp.floating)
    np.testing.assert_allclose(out, np.eye(3))


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_matrix_euler_batch(shape):
    rng = np.random.default_rng(3)
    q = random_quats(rng, shape)
    m = qj.to_matrix(q)
    assert qj.from_matrix(m).shape == shape + (4,)
    assert qj.from_euler(qj.to_euler(q, "xyz"), "xyz").shape == shape + (4,)
    assert qj.mean(random_quats(rng, (4,) + shape)).shape == shape + (4,)
