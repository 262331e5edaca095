"""Algebraic properties, sampled where it hurts (hypothesis)."""

import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import quatjax as qj

from .helpers import assert_rot_close

settings.register_profile("quatjax", max_examples=60, deadline=None)
settings.load_profile("quatjax")


@st.composite
def unit_quats(draw):
    """Uniform, near identity (1e-7), near 180 degrees, and unnormalised-then-normalised."""
    kind = draw(st.sampled_from(["uniform", "near_identity", "near_pi", "axis"]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    g = rng.normal(size=4)
    g /= np.linalg.norm(g)
    if kind == "near_identity":
        eps = 10.0 ** draw(st.integers(-9, -3))
        g = np.concatenate([[1.0], eps * g[1:]])
    elif kind == "near_pi":
        eps = 10.0 ** draw(st.integers(-9, -3))
        g = np.concatenate([[eps * g[0]], g[1:]])
    elif kind == "axis":
        g = np.zeros(4)
        g[draw(st.integers(0, 3))] = draw(st.sampled_from([-1.0, 1.0]))
    return g / np.linalg.norm(g)


@given(unit_quats(), unit_quats(), unit_quats())
def test_associativity(p, q, r):
    lhs = qj.multiply(qj.multiply(p, q), r)
    rhs = qj.multiply(p, qj.multiply(q, r))
    np.testing.assert_allclose(lhs, rhs, atol=1e-14)


@given(unit_quats(), st.floats(0.1, 10.0))
def test_inverse(q, scale):
    q = scale * q
    np.testing.assert_allclose(qj.multiply(q, qj.inverse(q)), [1, 0, 0, 0], atol=1e-14)
    np.testing.assert_allclose(qj.multiply(qj.inverse(q), q), [1, 0, 0, 0], atol=1e-14)
    np.testing.assert_allclose(qj.conjugate(q / scale), qj.inverse(q / scale), atol=1e-15)


@given(unit_quats(), unit_quats(), st.floats(0.1, 3.0), st.floats(0.1, 3.0))
def test_norm_is_multiplicative(p, q, a, b):
    np.testing.assert_allclose(
        qj.norm(qj.multiply(a * p, b * q)), qj.norm(a * p) * qj.norm(b * q), rtol=1e-14
    )


@given(unit_quats(), st.floats(0.2, 5.0))
def test_exp_log_roundtrip(q, scale):
    np.testing.assert_allclose(qj.exp(qj.log(scale * q)), scale * q, atol=1e-14 * scale)


@given(unit_quats(), st.floats(-1.0, 1.0))
def test_log_exp_principal_branch(q, d):
    v = q[1:] * (np.pi * 0.999)  # vector part of norm below pi
    x = np.concatenate([[d], v * 0.9])
    np.testing.assert_allclose(qj.log(qj.exp(x)), x, atol=1e-12)


@given(unit_quats())
def test_rotvec_roundtrip(q):
    assert_rot_close(qj.from_rotvec(qj.to_rotvec(q)), q, 1e-14)
    assert np.linalg.norm(qj.to_rotvec(q)) <= np.pi + 1e-15


@given(unit_quats(), unit_quats(), st.floats(-0.5, 1.5))
def test_slerp_is_power_form(p, q, t):
    # slerp(p, q, t) == (q p^-1)^t p, with q on p's hemisphere (the shorter arc)
    q = q if np.dot(p, q) >= 0 else -q
    lhs = qj.slerp(p, q, t)
    rhs = qj.multiply(qj.power(qj.multiply(q, qj.inverse(p)), t), p)
    np.testing.assert_allclose(lhs, rhs, atol=1e-13)
    np.testing.assert_allclose(qj.slerp(p, q, 0.0), p, atol=1e-14)
    np.testing.assert_allclose(qj.slerp(p, q, 1.0), q, atol=1e-14)


@given(unit_quats(), unit_quats(), st.floats(0.0, 1.0))
def test_slerp_constant_speed(p, q, t):
    d = qj.distance(p, q)
    np.testing.assert_allclose(qj.distance(p, qj.slerp(p, q, t)), t * d, atol=1e-7)


@given(unit_quats(), unit_quats(), unit_quats())
def test_distance_metric(p, q, r):
    dpq, dqp = qj.distance(p, q), qj.distance(q, p)
    np.testing.assert_allclose(dpq, dqp, atol=1e-15)
    np.testing.assert_allclose(qj.distance(p, -q), dpq, atol=1e-15)
    assert 0.0 <= dpq <= np.pi
    assert qj.distance(p, r) <= dpq + qj.distance(q, r) + 1e-12
    np.testing.assert_allclose(qj.distance(p, p), 0.0, atol=1e-15)


@given(unit_quats())
def test_to_matrix_is_a_rotation(q):
    m = np.asarray(qj.to_matrix(q))
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-14)
    assert_rot_close(qj.from_matrix(m), q, 1e-13)


@given(unit_quats())
def test_canonicalize(q):
    c = np.asarray(qj.canonicalize(q))
    assert_rot_close(c, q, 0)
    first = c[np.nonzero(c)[0][0]]
    assert first > 0
    np.testing.assert_array_equal(qj.canonicalize(-q), c)


@given(unit_quats(), st.sampled_from(["xyz", "ZYX", "zxz", "YXY", "xzy"]))
def test_euler_roundtrip(q, seq):
    assert_rot_close(qj.from_euler(qj.to_euler(q, seq), seq), q, 1e-7)


def test_float32_paths():
    rng = np.random.default_rng(0)
    g = rng.normal(size=(100, 4))
    q64 = g / np.linalg.norm(g, axis=-1, keepdims=True)
    q32 = jnp.asarray(q64, jnp.float32)
    v32 = jnp.asarray(rng.normal(size=(100, 3)), jnp.float32)
    cases = {
        "multiply": (qj.multiply(q32, q32[::-1]), qj.multiply(q64, q64[::-1])),
        "rotate": (qj.rotate(q32, v32), qj.rotate(q64, np.asarray(v32, np.float64))),
        "to_matrix": (qj.to_matrix(q32), qj.to_matrix(q64)),
        "from_matrix": (
            qj.from_matrix(qj.to_matrix(q32)),
            qj.from_matrix(qj.to_matrix(q64)),
        ),
        "to_rotvec": (qj.to_rotvec(q32), qj.to_rotvec(q64)),
        "log": (qj.log(q32), qj.log(q64)),
        "exp": (qj.exp(q32), qj.exp(q64)),
        "slerp": (qj.slerp(q32, q32[::-1], 0.3), qj.slerp(q64, q64[::-1], 0.3)),
        "to_euler": (qj.to_euler(q32, "xyz"), qj.to_euler(q64, "xyz")),
        "angle": (qj.angle(q32), qj.angle(q64)),
    }
    for name, (a, b) in cases.items():
        assert a.dtype == jnp.float32, name
        assert b.dtype == jnp.float64, name
        if name in ("from_matrix",):
            assert_rot_close(a, b, 1e-5)
        elif name == "to_euler":
            d = np.angle(np.exp(1j * (np.asarray(a, np.float64) - np.asarray(b))))
            assert np.abs(d).max() < 2e-5, name
        else:
            np.testing.assert_allclose(a, b, atol=1e-5, err_msg=name)
