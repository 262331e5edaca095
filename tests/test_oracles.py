"""quatjax against independent implementations: SciPy and numpy-quaternion."""

import itertools

import jax.numpy as jnp
import numpy as np
import pytest
import quaternion as npq
from scipy.spatial.transform import Rotation as R

import quatjax as qj

from .helpers import assert_rot_close, random_quats, random_vectors

SEQS = ["".join(s) for s in itertools.product("xyz", repeat=3) if s[0] != s[1] and s[1] != s[2]]
ALL_SEQS = SEQS + [s.upper() for s in SEQS]
assert len(ALL_SEQS) == 24


def assert_angles_close(a, b, atol):
    """Equal modulo 2 pi (SciPy reports an exact pi as -pi; quatjax as pi)."""
    d = np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b))))
    assert np.abs(d).max() <= atol, f"angle mismatch {np.abs(d).max():.3e}"


def sp(q):  # quatjax [w,x,y,z] -> SciPy Rotation
    return R.from_quat(np.asarray(q), scalar_first=True)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def test_multiply_is_scipy_composition(rng):
    p, q = random_quats(rng, (100,)), random_quats(rng, (100,))
    expected = (sp(p) * sp(q)).as_quat(scalar_first=True)
    assert_rot_close(qj.multiply(p, q), expected, 1e-12)
    # and to_matrix(p q) == to_matrix(p) @ to_matrix(q)
    np.testing.assert_allclose(
        qj.to_matrix(qj.multiply(p, q)), qj.to_matrix(p) @ qj.to_matrix(q), atol=1e-12
    )


def test_rotate_matches_scipy_apply_and_matrix(rng):
    q, v = random_quats(rng, (100,)), random_vectors(rng, (100,))
    np.testing.assert_allclose(qj.rotate(q, v), sp(q).apply(v), atol=1e-12)
    np.testing.assert_allclose(
        qj.rotate(q, v), np.einsum("nij,nj->ni", qj.to_matrix(q), v), atol=1e-12
    )
    # literally q (0, v) q*
    pure = np.concatenate([np.zeros((100, 1)), v], axis=-1)
    lit = qj.multiply(qj.multiply(q, pure), qj.conjugate(q))
    np.testing.assert_allclose(qj.rotate(q, v), lit[:, 1:], atol=1e-12)
    np.testing.assert_allclose(lit[:, 0], 0.0, atol=1e-12)


def test_to_matrix_matches_scipy(rng):
    q = random_quats(rng, (100,))
    np.testing.assert_allclose(qj.to_matrix(q), sp(q).as_matrix(), atol=1e-12)
    # unnormalised input gives the matrix of the normalised quaternion
    np.testing.assert_allclose(qj.to_matrix(3.0 * q), sp(q).as_matrix(), atol=1e-12)


def test_from_matrix_random(rng):
    q = random_quats(rng, (200,))
    out = qj.from_matrix(sp(q).as_matrix())
    assert_rot_close(out, q, 1e-12)
    np.testing.assert_allclose(qj.norm(out), 1.0, atol=1e-14)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]])
def test_from_matrix_180_degrees(axis):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    m = R.from_rotvec(np.pi * axis).as_matrix()
    out = qj.from_matrix(m)
    assert_rot_close(out, np.concatenate([[0.0], axis]), 1e-12)


def test_from_matrix_near_180_degrees(rng):
    axes = random_vectors(rng, (50,))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    for delta in [1e-4, 1e-8, 1e-12]:
        r = R.from_rotvec((np.pi - delta) * axes)
        assert_rot_close(qj.from_matrix(r.as_matrix()), r.as_quat(scalar_first=True), 1e-12)


@pytest.mark.parametrize("noise", [1e-6, 1e-3, 0.1])
def test_from_matrix_noisy_matches_scipy_projection(rng, noise):
    q = random_quats(rng, (100,))
    m = sp(q).as_matrix() + noise * rng.normal(size=(100, 3, 3))
    expected = R.from_matrix(m).as_quat(scalar_first=True)
    assert_rot_close(qj.from_matrix(m), expected, 1e-12 if noise < 0.05 else 1e-10)


def test_from_matrix_single_noisy_in_orthogonal_batch(rng):
    """One non-orthogonal matrix in a batch must not spoil (or skip) the others."""
    q = random_quats(rng, (10,))
    m = sp(q).as_matrix()
    m[3] += 0.01 * rng.normal(size=(3, 3))
    expected = R.from_matrix(m).as_quat(scalar_first=True)
    assert_rot_close(qj.from_matrix(m), expected, 1e-12)


@pytest.mark.parametrize("seq", ALL_SEQS)
def test_euler_roundtrip_matches_scipy(rng, seq):
    q = random_quats(rng, (100,))
    expected = sp(q).as_euler(seq)
    assert_angles_close(qj.to_euler(q, seq), expected, 1e-12)
    angles = rng.uniform(-np.pi, np.pi, size=(100, 3))
    assert_rot_close(
        qj.from_euler(angles, seq), R.from_euler(seq, angles).as_quat(scalar_first=True), 1e-12
    )
    deg = np.degrees(angles)
    assert_rot_close(
        qj.from_euler(deg, seq, degrees=True),
        R.from_euler(seq, deg, degrees=True).as_quat(scalar_first=True),
        1e-12,
    )
    assert_angles_close(
        np.radians(qj.to_euler(q, seq, degrees=True)),
        np.radians(sp(q).as_euler(seq, degrees=True)),
        1e-12,
    )


@pytest.mark.parametrize("seq", ALL_SEQS)
def test_euler_gimbal_lock_matches_scipy(seq):
    rng = np.random.default_rng(1)
    lock = 0.0 if seq[0].lower() == seq[2].lower() else np.pi / 2
    angles = np.stack([rng.uniform(-3, 3, 20), np.full(20, lock), rng.uniform(-3, 3, 20)], axis=-1)
    angles[10:, 1] = -lock if lock else np.pi  # the other singularity
    q = R.from_euler(seq, angles).as_quat(scalar_first=True)
    with pytest.warns(UserWarning, match="Gimbal"):
        expected = sp(q).as_euler(seq)
    out = np.asarray(qj.to_euler(q, seq))
    assert_angles_close(out, expected, 1e-9)
    np.testing.assert_allclose(out[:, 2], 0.0, atol=0)  # the third angle is zeroed
    # a valid decomposition: it reproduces the rotation
    assert_rot_close(qj.from_euler(out, seq), q, 1e-9)


def test_rotvec_matches_scipy(rng):
    q = random_quats(rng, (200,))
    np.testing.assert_allclose(qj.to_rotvec(q), sp(q).as_rotvec(), atol=1e-12)
    r = random_vectors(rng, (200,), scale=2.0)
    assert_rot_close(qj.from_rotvec(r), R.from_rotvec(r).as_quat(scalar_first=True), 1e-12)
    axis, ang = qj.to_axis_angle(q)
    np.testing.assert_allclose(
        np.asarray(axis) * np.asarray(ang)[:, None], sp(q).as_rotvec(), atol=1e-12
    )
    assert_rot_close(qj.from_axis_angle(axis, ang), q, 1e-12)


def test_angle_and_distance_match_scipy(rng):
    p, q = random_quats(rng, (200,)), random_quats(rng, (200,))
    np.testing.assert_allclose(qj.angle(q), sp(q).magnitude(), atol=1e-12)
    np.testing.assert_allclose(qj.distance(p, q), (sp(p).inv() * sp(q)).magnitude(), atol=1e-12)


def test_exp_log_match_numpy_quaternion(rng):
    q = rng.normal(size=(200, 4))  # full, non-unit quaternions
    expected_exp = npq.as_float_array(np.exp(npq.as_quat_array(q)))
    np.testing.assert_allclose(qj.exp(q), expected_exp, rtol=1e-12, atol=1e-12)
    expected_log = npq.as_float_array(np.log(npq.as_quat_array(q)))
    np.testing.assert_allclose(qj.log(q), expected_log, atol=1e-12)
    t = rng.uniform(-2, 2, size=200)
    unit = random_quats(rng, (200,))
    expected_pow = npq.as_float_array(npq.as_quat_array(unit) ** t)
    np.testing.assert_allclose(qj.power(unit, t), expected_pow, atol=1e-12)


def test_log_of_real_quaternions():
    np.testing.assert_allclose(qj.log(np.array([2.0, 0, 0, 0])), [np.log(2.0), 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(qj.log(np.array([-1.0, 0, 0, 0])), [0, np.pi, 0, 0], atol=1e-15)


@pytest.mark.parametrize("n", [1, 2, 5, 100])
def test_mean_matches_scipy(rng, n):
    q = random_quats(rng, (n,))
    w = rng.uniform(0.1, 2.0, size=n)
    assert_rot_close(qj.mean(q), sp(q).mean().as_quat(scalar_first=True), 1e-12)
    assert_rot_close(qj.mean(q, w), sp(q).mean(w).as_quat(scalar_first=True), 1e-12)
    # signs of the inputs do not matter
    flips = np.where(rng.uniform(size=(n, 1)) < 0.5, -1.0, 1.0)
    assert_rot_close(qj.mean(q * flips), qj.mean(q), 1e-12)


def test_mean_along_other_axis(rng):
    q = random_quats(rng, (3, 7))
    out = qj.mean(q, axis=1)
    assert out.shape == (3, 4)
    for i in range(3):
        assert_rot_close(out[i], sp(q[i]).mean().as_quat(scalar_first=True), 1e-12)


def test_align_vectors_matches_scipy(rng):
    true = random_quats(rng, ())
    b = random_vectors(rng, (10,))
    a = sp(true).apply(b) + 0.01 * rng.normal(size=(10, 3))
    w = rng.uniform(0.5, 2.0, size=10)
    rot, rssd = R.align_vectors(a, b, w)
    q, r = qj.align_vectors(a, b, w)
    assert_rot_close(q, rot.as_quat(scalar_first=True), 1e-12)
    np.testing.assert_allclose(r, rssd, atol=1e-12)
    rot1, rssd1 = R.align_vectors(a[:1], b[:1])
    q1, r1 = qj.align_vectors(a[:1], b[:1])
    assert_rot_close(q1, rot1.as_quat(scalar_first=True), 1e-12)
    np.testing.assert_allclose(r1, rssd1, atol=1e-12)


def test_from_two_vectors(rng):
    u, v = random_vectors(rng, (100,)), random_vectors(rng, (100,))
    q = qj.from_two_vectors(u, v)
    out = qj.rotate(q, u)
    np.testing.assert_allclose(
        out / np.linalg.norm(out, axis=-1, keepdims=True),
        v / np.linalg.norm(v, axis=-1, keepdims=True),
        atol=1e-12,
    )
    # minimal: the rotation angle is the angle between the vectors
    cos = np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
    np.testing.assert_allclose(qj.angle(q), np.arccos(np.clip(cos, -1, 1)), atol=1e-10)
    # opposite vectors: a half turn that maps u to v
    q_opp = qj.from_two_vectors(u, -2.0 * u)
    np.testing.assert_allclose(qj.angle(q_opp), np.pi, atol=1e-12)
    np.testing.assert_allclose(qj.rotate(q_opp, u), -u, atol=1e-12)


def test_xyzw_roundtrip(rng):
    q = random_quats(rng, (10,))
    xyzw = qj.to_xyzw(q)
    np.testing.assert_allclose(xyzw, sp(q).as_quat(), atol=0)
    np.testing.assert_allclose(qj.from_xyzw(xyzw), q, atol=0)


def test_random_is_uniform_on_so3():
    import jax

    q = np.asarray(qj.random(jax.random.key(0), (1000000,), dtype=jnp.float64))
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-14)
    # Haar measure: the rotation angle has density (1 - cos t) / pi on [0, pi],
    # so E[angle] = pi/2 + 2/pi and the rotated x-axis is uniform on S^2.
    ang = np.asarray(qj.angle(q))
    np.testing.assert_allclose(
        ang.mean(), np.pi / 2 + 2 / np.pi, atol=3e-3
    )  # 5 sigma at 1e6 samples
    x = np.asarray(qj.rotate(q, np.array([1.0, 0, 0])))
    np.testing.assert_allclose(x.mean(axis=0), 0.0, atol=3e-3)  # 5 sigma at 1e6 samples
    np.testing.assert_allclose((x**2).mean(axis=0), 1 / 3, atol=3e-3)  # 5 sigma at 1e6 samples
    assert qj.random(jax.random.key(1), (3,)).dtype == jnp.float32
