"""Batch shapes, broadcasting, dtype preservation, jit and vmap equal eager."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quatjax as qj
from quatjax import splines as qs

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
    # one angle for a batch of axes (which had failed to concatenate), and the reverse
    axes = jnp.asarray(random_vectors(rng, (4,)), dtype)
    for axis, angle in ((axes, 0.7), (axes[0], t[:, None] + jnp.zeros(4, dtype))):
        out = qj.from_axis_angle(axis, angle)
        assert out.shape == (*np.broadcast_shapes(axis.shape[:-1], np.shape(angle)), 4)
        assert out.dtype == dtype
        unit = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
        expected = qj.from_rotvec(unit * jnp.asarray(angle, dtype)[..., None])
        np.testing.assert_allclose(out, expected, atol=1e-6)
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
    # `dtype=None`: JAX's default float (float64 in the tests), not the list's integers
    assert qj.identity(dtype=None).dtype == qj.random(jax.random.key(0), dtype=None).dtype
    assert qj.identity(dtype=None).dtype == jnp.float64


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


def _public_op_calls(rng, dtype, n=5):
    """One call of every public op that `_base.compiled` decorates: name -> (op, args).

    The arguments have batch shape `(n,)`.
    """
    p, q = (random_quats(rng, (n,), dtype) for _ in range(2))
    u, v = (random_vectors(rng, (n,), dtype=dtype) for _ in range(2))
    t = rng.uniform(size=n).astype(dtype)
    m = np.asarray(qj.to_matrix(p))
    return {
        "multiply": (qj.multiply, (p, q)),
        "conjugate": (qj.conjugate, (p,)),
        "norm": (qj.norm, (p,)),
        "normalize": (qj.normalize, (2 * p,)),
        "inverse": (qj.inverse, (p,)),
        "dot": (qj.dot, (p, q)),
        "to_matrix": (qj.to_matrix, (p,)),
        "from_matrix": (qj.from_matrix, (m,)),
        "from_euler": (qj.from_euler, (u, "ZXY", True)),
        "to_euler": (qj.to_euler, (p, "xyz")),
        "from_xyzw": (qj.from_xyzw, (p,)),
        "to_xyzw": (qj.to_xyzw, (p,)),
        "exp": (qj.exp, (p,)),
        "log": (qj.log, (p,)),
        "power": (qj.power, (p, t)),
        "from_rotvec": (qj.from_rotvec, (u,)),
        "to_rotvec": (qj.to_rotvec, (p,)),
        "angle": (qj.angle, (p,)),
        "distance": (qj.distance, (p, q)),
        "from_axis_angle": (qj.from_axis_angle, (u, t)),
        "to_axis_angle": (qj.to_axis_angle, (p,)),
        "lerp": (qj.lerp, (p, q, t)),
        "nlerp": (qj.nlerp, (p, q, t, False)),
        "slerp": (qj.slerp, (p, q, 0.3)),
        "rotate": (qj.rotate, (p, v)),
        "canonicalize": (qj.canonicalize, (-p,)),
        "from_two_vectors": (qj.from_two_vectors, (u, v)),
        "mean": (qj.mean, (p, t, 0)),
        "align_vectors": (qj.align_vectors, (u, v)),
        "right_jacobian": (qj.right_jacobian, (u,)),
        "left_jacobian": (qj.left_jacobian, (u,)),
        "right_jacobian_inverse": (qj.right_jacobian_inverse, (u,)),
        "left_jacobian_inverse": (qj.left_jacobian_inverse, (u,)),
    }


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_empty_batches(dtype):
    """Every public op maps an empty batch `(0,)` to an empty result of the same
    batch shape and dtype, eagerly and under `jit` (as NumPy and SciPy do), but
    `mean` and `align_vectors`, which reduce over that axis: for them an empty set
    is a `ValueError` (`test_errors`), and an empty batch beside the reduced axis
    is mapped like any other."""
    calls = _public_op_calls(np.random.default_rng(4), dtype, n=0)
    full = _public_op_calls(np.random.default_rng(4), dtype)
    for name, (op, args) in calls.items():
        if name in ("mean", "align_vectors"):
            continue
        expected = [(0,) + a.shape[1:] for a in jax.tree_util.tree_leaves(op(*full[name][1]))]
        static = tuple(i for i, a in enumerate(args) if isinstance(a, (str, bool)))
        for f in (op, jax.jit(op, static_argnums=static)):
            leaves = jax.tree_util.tree_leaves(f(*args))
            assert [a.shape for a in leaves] == expected, name
            assert all(a.dtype == dtype for a in leaves), name
    rng = np.random.default_rng(5)
    assert qj.mean(random_quats(rng, (3, 0), dtype)).shape == (0, 4)
    a, b = (random_vectors(rng, (0, 6), dtype=dtype) for _ in range(2))
    q, rssd = qj.align_vectors(a, b)
    assert (q.shape, rssd.shape) == ((0, 4), (0,))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_eager_calls_run_one_compiled_program(dtype):
    """An eager call of a public op runs it as one compiled program (`compiled`):
    equal to its op-by-op evaluation (the undecorated `__wrapped__`), no trace or
    compilation when called again with equal shapes, and inlined under `jit`."""
    calls = _public_op_calls(np.random.default_rng(3), dtype)
    decorated = {n for n in dir(qj) if hasattr(getattr(qj, n), "__wrapped__")}
    assert decorated == set(calls), decorated ^ set(calls)
    tol = 1e-5 if dtype == np.float32 else 1e-13
    for op, args in calls.values():
        jax.tree_util.tree_map(
            lambda a, b: np.testing.assert_allclose(a, b, atol=tol, rtol=0),
            op(*args),
            op.__wrapped__(*args),
        )
    events = []

    def listen(event, duration, **kwargs):
        events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        for op, args in calls.values():
            jax.block_until_ready(op(*args))
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    compiling = [e for e in events if e.startswith("/jax/core/compile/")]
    assert not compiling, compiling
    p, q = calls["multiply"][1]
    jaxpr = jax.make_jaxpr(lambda a, b: qj.slerp(qj.multiply(a, b), b, 0.3))(p, q)
    nested = {e.params.get("name") for e in jaxpr.eqns if e.primitive.name in ("pjit", "jit")}
    assert not nested & {"slerp", "multiply"}, nested


def test_eager_calls_with_lists_and_bad_arguments():
    # lists and tuples as data become arrays (named where they are not numbers), then
    # the compiled program runs; other non-arrays run undecorated, named in the
    # function's own error
    p, q = jnp.asarray([1.0, 0, 0, 0]), jnp.asarray([0.0, 1, 0, 0])
    expected = qj.multiply(p, q)
    np.testing.assert_array_equal(qj.multiply([1.0, 0.0, 0.0, 0.0], (0.0, 1.0, 0.0, 0.0)), expected)
    np.testing.assert_array_equal(qj.multiply([1, 0, 0, 0], q), expected)  # ints -> float
    keys = qj.normalize(jnp.asarray(random_quats(np.random.default_rng(5), (4,))))
    curve = qs.squad(jnp.arange(4.0), keys)
    np.testing.assert_array_equal(qs.squad([0.0, 1.0, 2.0, 3.0], keys.tolist())(1.5), curve(1.5))
    with pytest.raises(ValueError, match="`p` must be an array of numbers, got list"):
        qj.multiply(["w", "x", "y", "z"], q)
    with pytest.raises(ValueError, match="`control` must be an array of numbers, got list"):
        qs.bspline([0.0, 1.0, 2.0, 3.0], [["w", "x", "y", "z"]] * 4)
    with pytest.raises(eqx.EquinoxRuntimeError, match="`times` must be finite and strictly"):
        qs.squad([0.0, 1.0, 1.0, 3.0], keys.tolist())  # a constructor's run-time check
    with pytest.raises(ValueError, match="`q` must be an array of numbers"):
        qj.conjugate("wxyz")
    with pytest.raises(ValueError, match="`seq` must be three axes"):
        qj.to_euler(jnp.asarray([1.0, 0, 0, 0]), ["x", "y", "z"])
    with pytest.raises(ValueError, match="`q` must have shape"):
        qj.log(jnp.ones(3))  # a shape error at trace time, as before
