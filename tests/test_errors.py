"""Bad static input raises ValueError at trace time, naming the argument and shape."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quatjax as qj


@pytest.mark.parametrize(
    "call, match",
    [
        (
            lambda: qj.multiply(np.ones(3), np.ones(4)),
            r"`p` must have shape \(\.\.\., 4\), got shape \(3,\)",
        ),
        (
            lambda: qj.multiply(np.ones(4), np.ones((2, 5))),
            r"`q` must have shape \(\.\.\., 4\), got shape \(2, 5\)",
        ),
        (lambda: qj.conjugate(np.ones(())), r"`q` must have shape \(\.\.\., 4\), got shape \(\)"),
        (lambda: qj.rotate(np.ones(4), np.ones(4)), r"`v` must have shape \(\.\.\., 3\)"),
        (lambda: qj.from_rotvec(np.ones(4)), r"`r` must have shape \(\.\.\., 3\)"),
        (
            lambda: qj.from_matrix(np.ones((3, 4))),
            r"`m` must have shape \(\.\.\., 3, 3\), got shape \(3, 4\)",
        ),
        (lambda: qj.from_euler(np.ones(2), "xyz"), r"`angles` must have shape \(\.\.\., 3\)"),
        (
            lambda: qj.multiply(np.ones((2, 4)), np.ones((3, 4))),
            r"do not broadcast: `p` batch shape \(2,\), `q` batch shape \(3,\)",
        ),
        (
            lambda: qj.rotate(np.ones((2, 4)), np.ones((3, 3))),
            r"`q` batch shape \(2,\), `v` batch shape \(3,\)",
        ),
        (lambda: qj.slerp(np.ones((2, 4)), np.ones((2, 4)), np.ones(3)), r"`t` batch shape \(3,\)"),
        (
            lambda: qj.power(np.ones((6, 4)), np.ones(3)),
            r"do not broadcast: `q` batch shape \(6,\), `t` batch shape \(3,\)",
        ),
        (lambda: qj.power(np.ones(4), 1 + 2j), r"`t` must be real, got dtype complex"),
        (
            lambda: qj.from_axis_angle(np.ones((3, 3)), np.ones(2)),
            r"do not broadcast: `axis` batch shape \(3,\), `angle` batch shape \(2,\)",
        ),
        (lambda: qj.identity(dtype=jnp.int32), r"`dtype` must be a floating dtype .*got int32"),
        (
            lambda: qj.random(jax.random.key(0), (2,), dtype=bool),
            r"`dtype` must be a floating dtype .*got bool",
        ),
        (lambda: qj.random(jax.random.key(0), dtype="nope"), r"floating dtype, got 'nope'"),
        (lambda: qj.to_euler(np.ones(4), "xyw"), r"`seq` must be three axes"),
        (lambda: qj.to_euler(np.ones(4), "xYz"), r"not mixed, got 'xYz'"),
        (
            lambda: qj.from_euler(np.ones(3), "xxy"),
            r"must not repeat an axis consecutively, got 'xxy'",
        ),
        (lambda: qj.from_euler(np.ones(3), "xy"), r"`seq` must be three axes"),
        (lambda: qj.mean(np.ones((3, 4)), axis=1), r"`axis` 1 is out of range"),
        (
            lambda: qj.mean(np.ones((3, 4)), weights=np.ones(2)),
            r"`weights` of shape \(2,\) does not broadcast",
        ),
        (
            lambda: qj.align_vectors(np.ones((3, 3)), np.ones((2, 3))),
            r"same N >= 1, got shapes \(3, 3\) and \(2, 3\)",
        ),
        # an empty set, and negative weights that can be read, as in SciPy
        (lambda: qj.mean(np.ones((0, 4))), r"empty set of rotations is undefined"),
        (lambda: qj.mean(np.ones((3, 0, 4)), axis=(0, 1)), r"length 0 along axis 1"),
        (
            lambda: qj.mean(np.ones((3, 4)), weights=[1.0, -2.0, 1.0]),
            r"`weights` must be non-negative, got a smallest entry of -2.0",
        ),
        (
            lambda: qj.align_vectors(np.ones((0, 3)), np.ones((0, 3))),
            r"same N >= 1, got shapes \(0, 3\) and \(0, 3\)",
        ),
        (
            lambda: qj.align_vectors(np.eye(3), np.eye(3), weights=jnp.array([1.0, -1.0, 0.0])),
            r"`weights` must be non-negative",
        ),
        (
            lambda: qj.multiply(jnp.ones(4, jnp.float32), jnp.ones(4, jnp.float64)),
            r"`p` has dtype float32 but `q` has dtype float64",
        ),
        (lambda: qj.multiply("abc", np.ones(4)), r"`p` must"),
    ],
)
def test_static_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_errors_raise_at_trace_time_under_jit():
    with pytest.raises(ValueError, match=r"`q` must have shape \(\.\.\., 4\), got shape \(5, 3\)"):
        jax.jit(qj.normalize)(jnp.ones((5, 3)))
    with pytest.raises(ValueError, match="`seq`"):
        jax.jit(lambda q: qj.to_euler(q, "abc"))(jnp.ones(4))


def test_weights_that_determine_no_rotation_give_nan_where_traced():
    """Traced weights cannot be checked: negative ones, or all zero (no rotation is
    determined; SciPy returns an arbitrary one), give NaN, in that member only, and the
    derivatives of the others stay finite."""
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.normal(size=(5, 4)))
    weights = jnp.asarray([[1.0, 2.0, 0.5, 1.0, 1.0], [1.0, -1.0, 1.0, 1.0, 1.0], [0.0] * 5])
    out = jax.vmap(qj.mean, (None, 0))(q, weights)
    np.testing.assert_allclose(out[0], qj.mean(q, weights=weights[0]), rtol=1e-12, atol=1e-12)
    assert np.all(np.isfinite(out[0])) and np.all(np.isnan(out[1:]))
    np.testing.assert_array_equal(jnp.isnan(jax.jit(qj.mean)(q, weights[2])), True)
    grad = jax.grad(lambda q: jnp.nansum(jax.vmap(qj.mean, (None, 0))(q, weights)))(q)
    assert np.all(np.isfinite(grad))
    a, b = jnp.asarray(rng.normal(size=(4, 3))), jnp.asarray(rng.normal(size=(4, 3)))
    for w in (jnp.asarray([1.0, -1.0, 1.0, 1.0]), jnp.zeros(4)):
        rot, rssd = jax.jit(qj.align_vectors)(a, b, w)
        assert np.all(np.isnan(rot)) and np.isnan(rssd)
    rot, rssd = jax.jit(qj.align_vectors)(a[:1], b[:1], jnp.zeros(1))  # one pair
    assert np.all(np.isnan(rot)) and np.isnan(rssd)
    good, _ = jax.jit(qj.align_vectors)(a, b, jnp.ones(4))
    assert np.all(np.isfinite(good))


def test_vectors_that_determine_no_rotation_give_nan():
    """A zero vector has no direction: `from_two_vectors` gives NaN in that entry only
    (either argument; a zero `v` had given a half turn), `from_axis_angle` for a zero
    axis, and `align_vectors` where no pair determines anything (`B = 0`); the
    derivatives of the other entries stay finite and equal those computed without the
    bad entries."""
    rng = np.random.default_rng(1)
    u, v = jnp.asarray(rng.normal(size=(2, 4, 3)))
    u, v = u.at[1].set(0.0), v.at[2].set(0.0)
    keep = jnp.asarray([0, 3])
    q = qj.from_two_vectors(u, v)
    assert np.all(np.isnan(q[1:3])) and np.all(np.isfinite(q[keep]))
    np.testing.assert_allclose(q[keep], qj.from_two_vectors(u[keep], v[keep]), rtol=0)

    def total(u):
        return jnp.nansum(qj.from_two_vectors(u, v) * jnp.asarray([0.3, -0.2, 0.5, 0.1]))

    grad = jax.grad(total)(u)
    np.testing.assert_allclose(
        grad[keep],
        jax.grad(lambda x: total(u.at[keep].set(x)))(u[keep]),
        rtol=1e-12,
    )
    zero_axis = qj.from_axis_angle(jnp.asarray([[0.0, 0.0, 2.0], [0.0, 0.0, 0.0]]), 1.0)
    assert np.all(np.isnan(zero_axis[1])), zero_axis  # (w had been cos(1/2))
    np.testing.assert_allclose(zero_axis[0], [np.cos(0.5), 0.0, 0.0, np.sin(0.5)], rtol=1e-15)
    for n in (1, 3):  # one pair (the minimal rotation), and several
        a, b = jnp.asarray(rng.normal(size=(2, n, 3)))
        for zero_a, zero_b in ((a * 0, b), (a, b * 0)):
            rot, rssd = qj.align_vectors(zero_a, zero_b)
            assert np.all(np.isnan(rot)) and np.isnan(rssd), (n, rot)
    a, b = jnp.asarray(rng.normal(size=(2, 3, 3)))
    rot, _ = qj.align_vectors(a.at[0].set(0.0), b)  # one zero pair: the others determine it
    np.testing.assert_allclose(rot, qj.align_vectors(a[1:], b[1:])[0], rtol=1e-12, atol=1e-12)
