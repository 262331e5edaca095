"""Gradients three ways (jacfwd, jacrev, central differences) at random and singular points.

Each singular point has its own named regression test: a finite but wrong gradient
is a bug (kornia#4246), as is a NaN one (jaxlie#9, kornia#4404, pytorch3d#189).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quatjax as qj

from .helpers import check_grads_3ways, random_quats, random_vectors

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
NEG_IDENTITY = -IDENTITY
HALF_TURN = np.array([0.0, 0.6, 0.0, 0.8])  # exactly 180 degrees


def near_id(eps=1e-7):
    v = np.array([0.3, -0.5, 0.8])
    v = eps * v / np.linalg.norm(v)
    return np.concatenate([[np.sqrt(1 - eps**2)], v])


# ---------------------------------------------------------------- random points


@pytest.mark.parametrize("seed", range(3))
def test_grads_at_random_points(seed):
    rng = np.random.default_rng(seed)
    p, q = random_quats(rng), random_quats(rng)
    r, v = random_vectors(rng), random_vectors(rng)
    check_grads_3ways(lambda x: qj.multiply(x, q), p)
    check_grads_3ways(qj.exp, 0.7 * rng.normal(size=4))
    check_grads_3ways(qj.log, p)
    check_grads_3ways(lambda x: qj.power(x, 0.3), p)
    check_grads_3ways(qj.to_rotvec, p)
    check_grads_3ways(qj.from_rotvec, r)
    check_grads_3ways(qj.to_matrix, p)
    check_grads_3ways(lambda m: qj.from_matrix(m), np.asarray(qj.to_matrix(p)))
    check_grads_3ways(lambda x: qj.rotate(x, v), p)
    check_grads_3ways(lambda x: qj.slerp(x, q, 0.3), p)
    check_grads_3ways(lambda x: qj.slerp(p, q, x), np.array(0.3))
    check_grads_3ways(lambda x: qj.distance(x, q), p)
    check_grads_3ways(qj.angle, p)
    check_grads_3ways(lambda x: qj.to_axis_angle(x)[0], p)
    for seq in ["xyz", "ZXY", "zxz", "YXY"]:
        check_grads_3ways(lambda x, s=seq: qj.to_euler(x, s), p)
        check_grads_3ways(lambda a, s=seq: qj.from_euler(a, s), rng.uniform(-1, 1, 3))


# ---------------------------------------------------------------- identity


def test_exp_log_grads_at_identity():
    jac = check_grads_3ways(qj.exp, np.zeros(4))
    np.testing.assert_allclose(jac, np.eye(4), atol=1e-12)  # d exp at 0 is the identity
    jac = check_grads_3ways(qj.log, IDENTITY)
    np.testing.assert_allclose(jac, np.eye(4), atol=1e-12)


def test_rotvec_grads_at_identity():
    jac = check_grads_3ways(qj.from_rotvec, np.zeros(3))
    np.testing.assert_allclose(jac, 0.5 * np.eye(4)[:, 1:], atol=1e-12)
    jac = check_grads_3ways(qj.to_rotvec, IDENTITY)
    np.testing.assert_allclose(jac[:, 1:], 2.0 * np.eye(3), atol=1e-12)


def test_to_rotvec_grad_unnormalised_and_negative_scalar():
    """kornia#4246: the derivative at the identity is 2/w, not a hard-coded 2."""
    for w in [2.0, 0.5, -3.0]:
        jac = check_grads_3ways(qj.to_rotvec, np.array([w, 0.0, 0.0, 0.0]))
        np.testing.assert_allclose(jac[:, 1:], 2.0 / w * np.eye(3), atol=1e-10)


def test_grads_within_1e7_of_identity():
    q = near_id(1e-7)
    check_grads_3ways(qj.to_rotvec, q)
    check_grads_3ways(qj.log, q)
    check_grads_3ways(lambda x: qj.power(x, 0.37), q)
    check_grads_3ways(qj.from_rotvec, 1e-7 * np.array([0.2, 0.3, -0.9]))
    v = np.array([0.0, 1e-7, -2e-7, 0.5e-7])
    jac = check_grads_3ways(qj.exp, v)
    # d exp = I + first-order terms: dw/dv = -v, dv/dw = v
    expected = np.eye(4)
    expected[0, 1:], expected[1:, 0] = -v[1:], v[1:]
    np.testing.assert_allclose(jac, expected, atol=1e-13)


def test_power_grad_wrt_t_at_identity():
    jac = check_grads_3ways(lambda t: qj.power(IDENTITY, t), np.array(0.5))
    np.testing.assert_allclose(jac, 0.0, atol=1e-14)


def test_angle_squared_grad_at_identity_is_zero():
    jac = check_grads_3ways(lambda x: qj.angle(x) ** 2, IDENTITY)
    np.testing.assert_allclose(jac, 0.0, atol=0)
    jac = check_grads_3ways(lambda x: qj.distance(x, IDENTITY) ** 2, IDENTITY)
    np.testing.assert_allclose(jac, 0.0, atol=0)


def test_angle_grad_subgradient_at_identity_is_zero():
    g = jax.grad(qj.angle)(jnp.asarray(IDENTITY))
    np.testing.assert_allclose(g, 0.0, atol=0)


def test_matrix_grads_at_identity():
    check_grads_3ways(qj.to_matrix, IDENTITY)
    check_grads_3ways(qj.from_matrix, np.eye(3))


def test_euler_grads_at_identity():
    for seq in ["xyz", "XYZ"]:
        check_grads_3ways(lambda x, s=seq: qj.to_euler(x, s), near_id(1e-3))


# ---------------------------------------------------------------- -identity


def test_rotvec_grads_at_negative_identity():
    jac = check_grads_3ways(qj.to_rotvec, NEG_IDENTITY)
    np.testing.assert_allclose(jac[:, 1:], -2.0 * np.eye(3), atol=1e-12)
    check_grads_3ways(qj.to_matrix, NEG_IDENTITY)
    check_grads_3ways(lambda x: qj.angle(x) ** 2, NEG_IDENTITY)


# ---------------------------------------------------------------- 180 degrees


def test_grads_at_exactly_180_degrees():
    # to_rotvec is discontinuous at w = 0 (the sign flips); its derivative is that of
    # the branch canonicalize picks, checked against differences along that branch.
    def branch(x):
        return 2.0 * jnp.arctan2(jnp.linalg.norm(x[1:]), x[0]) * x[1:] / jnp.linalg.norm(x[1:])

    jac = np.asarray(jax.jacfwd(qj.to_rotvec)(jnp.asarray(HALF_TURN)))
    np.testing.assert_allclose(jac, jax.jacfwd(branch)(jnp.asarray(HALF_TURN)), atol=1e-12)
    np.testing.assert_allclose(jac, jax.jacrev(qj.to_rotvec)(jnp.asarray(HALF_TURN)), atol=1e-12)
    check_grads_3ways(qj.to_matrix, HALF_TURN)
    check_grads_3ways(qj.from_rotvec, np.pi * HALF_TURN[1:])
    check_grads_3ways(lambda x: qj.rotate(x, np.array([1.0, 2.0, 3.0])), HALF_TURN)
    check_grads_3ways(qj.from_matrix, np.asarray(qj.to_matrix(HALF_TURN)))
    check_grads_3ways(qj.log, HALF_TURN)
    check_grads_3ways(lambda x: qj.power(x, 0.5), HALF_TURN)


def test_from_matrix_grads_at_180_about_axes():
    for axis in np.eye(3):
        q = np.concatenate([[0.0], axis])
        check_grads_3ways(qj.from_matrix, np.asarray(qj.to_matrix(q)))


# ---------------------------------------------------------------- slerp(p, p), slerp(p, -p)


def test_slerp_equal_keys_values_and_grads():
    rng = np.random.default_rng(3)
    p = random_quats(rng)
    for t in [0.0, 0.3, 1.0]:
        np.testing.assert_allclose(qj.slerp(p, p, t), p, atol=1e-15)
        np.testing.assert_allclose(qj.slerp(p, -p, t), p, atol=1e-15)
    # d slerp / d q at q = p is t * (I - p p^T)-ish: compare to differences
    for t in [0.3, 1.0]:
        jac = check_grads_3ways(lambda x, t=t: qj.slerp(p, x, t), p)
        assert np.abs(jac).max() > 0.1  # not a dead gradient (paz#383)
        check_grads_3ways(lambda x, t=t: qj.slerp(x, p, t), p)
        check_grads_3ways(lambda x, t=t: qj.slerp(p, x, t), -p)
    check_grads_3ways(lambda t: qj.slerp(p, p, t), np.array(0.4))


def test_slerp_near_equal_keys_hits_endpoints():
    """fastquat's near-parallel fallback misses q at t = 1; ours does not."""
    rng = np.random.default_rng(4)
    p = random_quats(rng)
    q = np.asarray(qj.multiply(p, qj.from_rotvec(np.array([1e-9, 0, 0]))))
    np.testing.assert_allclose(qj.slerp(p, q, 1.0), q, atol=1e-15)
    np.testing.assert_allclose(qj.slerp(p, q, 0.0), p, atol=1e-15)
    check_grads_3ways(lambda x: qj.slerp(p, x, 0.5), q)


# ---------------------------------------------------------------- gimbal lock


@pytest.mark.parametrize("seq", ["xyz", "XYZ", "zyx", "ZXY", "zxz", "XYX"])
def test_to_euler_grads_finite_at_gimbal_lock(seq):
    lock = 0.0 if seq[0].lower() == seq[2].lower() else np.pi / 2
    q = jnp.asarray(qj.from_euler(np.array([0.4, lock, 0.0]), seq))
    jf = np.asarray(jax.jacfwd(lambda x: qj.to_euler(x, seq))(q))
    jr = np.asarray(jax.jacrev(lambda x: qj.to_euler(x, seq))(q))
    assert np.all(np.isfinite(jf)) and np.all(np.isfinite(jr))
    np.testing.assert_allclose(jf, jr, atol=1e-12)

    # The first angle is smooth there (the sum of the outer angles): match differences
    # along directions that keep the lock.
    def first(a):
        return qj.to_euler(qj.from_euler(jnp.stack([a, lock, 0.0]), seq), seq)[0]

    np.testing.assert_allclose(jax.grad(first)(0.4), 1.0, atol=1e-12)


def test_mean_and_align_grads_finite():
    rng = np.random.default_rng(5)
    q = random_quats(rng, (5,))
    check_grads_3ways(lambda x: qj.mean(x), q, fd_atol=1e-5)
    # exact data: repeated lower eigenvalues (eigh's own JVP would be NaN)
    same = np.tile(random_quats(rng), (4, 1))
    check_grads_3ways(lambda x: qj.mean(x), same, fd_atol=1e-5)
    b = random_vectors(rng, (6,))
    a = np.asarray(qj.rotate(random_quats(rng), b))
    check_grads_3ways(lambda x: qj.align_vectors(x, b)[0], a, fd_atol=1e-5)
