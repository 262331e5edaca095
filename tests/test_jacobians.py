"""The Jacobians of the exponential map: `right_jacobian`, `left_jacobian` and inverses.

Oracles: SciPy's composition and logarithm of rotations by central differences (the
definitions), quatjax's exponential by forward mode (the angular velocities), exact
rational Taylor series (the precision), and the identities between the four.
"""

from fractions import Fraction
from math import comb, factorial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation as R

import quatjax as qj

from .helpers import BATCH_SHAPES, check_grads_3ways, random_vectors

JACOBIANS = {
    "right_jacobian": qj.right_jacobian,
    "left_jacobian": qj.left_jacobian,
    "right_jacobian_inverse": qj.right_jacobian_inverse,
    "left_jacobian_inverse": qj.left_jacobian_inverse,
}


def _along(angle, seed=0):
    axis = np.random.default_rng(seed).normal(size=3)
    return angle * axis / np.linalg.norm(axis)


# angles either side of the float64 series threshold (|r| = 1), near 0 and near pi
ANGLES = [0.0, 1e-9, 1e-4, 0.5, 1.0 - 1e-9, 1.0 + 1e-9, 2.0, 3.0, np.pi - 1e-3]


def _log_difference(f, h=1e-5):
    """Central-difference Jacobian `(3, 3)` of the rotation vector `f(d)` at `d = 0`."""
    cols = [(f(h * e) - f(-h * e)) / (2 * h) for e in np.eye(3)]
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("angle", ANGLES)
def test_definitions_against_scipy_differences(angle):
    """`Exp(r + d) = Exp(r) Exp(J_r d) = Exp(J_l d) Exp(r)` and `Log(Exp(r) Exp(d)) =
    r + J_r^-1 d`, `Log(Exp(d) Exp(r)) = r + J_l^-1 d`, to first order in `d`."""
    r = _along(angle, seed=int(1e3 * angle) % 7)
    rot = R.from_rotvec(r)
    expected = {
        "right_jacobian": _log_difference(lambda d: (rot.inv() * R.from_rotvec(r + d)).as_rotvec()),
        "left_jacobian": _log_difference(lambda d: (R.from_rotvec(r + d) * rot.inv()).as_rotvec()),
        "right_jacobian_inverse": _log_difference(
            lambda d: (rot * R.from_rotvec(d)).as_rotvec() - r
        ),
        "left_jacobian_inverse": _log_difference(
            lambda d: (R.from_rotvec(d) * rot).as_rotvec() - r
        ),
    }
    for name, f in JACOBIANS.items():
        np.testing.assert_allclose(f(jnp.asarray(r)), expected[name], atol=2e-9, err_msg=name)


def test_angular_velocities_of_a_rotation_vector_path():
    """The body angular velocity of `t -> from_rotvec(r(t))`, `2 vec(q* q')`, is
    `J_r(r) r'`, the world one, `2 vec(q' q*)`, is `J_l(r) r'`."""
    rng = np.random.default_rng(4)
    for angle in [0.0, 1e-6, 0.8, 1.0, 2.5, 3.1]:
        r, dr = jnp.asarray(_along(angle, seed=3)), jnp.asarray(rng.normal(size=3))
        q, dq = jax.jvp(qj.from_rotvec, (r,), (dr,))
        body = 2.0 * qj.multiply(qj.conjugate(q), dq)
        world = 2.0 * qj.multiply(dq, qj.conjugate(q))
        np.testing.assert_allclose(body[0], 0.0, atol=1e-15)
        np.testing.assert_allclose(qj.right_jacobian(r) @ dr, body[1:], atol=1e-14)
        np.testing.assert_allclose(qj.left_jacobian(r) @ dr, world[1:], atol=1e-14)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).filter(
        lambda v: 1e-6 < np.linalg.norm(v) <= 1.0
    ),
    st.floats(0.0, 6.0),
)
def test_identities(direction, angle):
    """`J_l(r) = J_r(-r) = J_r(r)^T = R(r) J_r(r)`, each inverse is the inverse
    (`|r| < 2 pi`), and `det J_r = 2 (1 - cos t) / t^2`."""
    v = np.asarray(direction)
    r = jnp.asarray(angle * v / np.linalg.norm(v))
    jr, jl = qj.right_jacobian(r), qj.left_jacobian(r)
    np.testing.assert_allclose(jl, qj.right_jacobian(-r), atol=1e-15)
    np.testing.assert_allclose(jl, jr.T, atol=1e-15)
    np.testing.assert_allclose(jl, qj.to_matrix(qj.from_rotvec(r)) @ jr, atol=1e-14)
    # the inverses grow like 1 / (2 pi - t) towards 2 pi: the tolerance with them
    size = float(jnp.abs(qj.right_jacobian_inverse(r)).max())
    np.testing.assert_allclose(qj.right_jacobian_inverse(r) @ jr, np.eye(3), atol=1e-14 * size)
    np.testing.assert_allclose(qj.left_jacobian_inverse(r) @ jl, np.eye(3), atol=1e-14 * size)
    np.testing.assert_allclose(qj.right_jacobian_inverse(-r), qj.left_jacobian_inverse(r), atol=0)
    det = np.sinc(angle / (2 * np.pi)) ** 2  # 2 (1 - cos t) / t^2, without cancellation
    np.testing.assert_allclose(np.linalg.det(np.asarray(jr)), det, atol=1e-14)


def _bernoulli(count: int) -> list[Fraction]:
    numbers = [Fraction(1)]
    for m in range(1, count + 1):
        numbers.append(-sum(comb(m + 1, k) * numbers[k] for k in range(m)) / (m + 1))
    return numbers


# the exact Taylor coefficients in `s` of `a`, `b` and `c` (60 terms; `c`'s series
# converges for `s < 4 pi^2`), computed once
_BERNOULLI = _bernoulli(120)
_A = [Fraction((-1) ** k, factorial(2 * k + 2)) for k in range(60)]
_B = [Fraction((-1) ** k, factorial(2 * k + 3)) for k in range(60)]
_C = [-((-1) ** n) * _BERNOULLI[2 * n] / factorial(2 * n) for n in range(1, 61)]


def _exact_coefficients(s: float) -> tuple[float, float, float]:
    """`a(s), b(s), c(s)` from their Taylor series in exact rationals."""
    s = Fraction(s)
    return tuple(float(sum(c * s**k for k, c in enumerate(coef))) for coef in (_A, _B, _C))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_precision_against_exact_series(dtype):
    """Every entry within a few units of rounding of the matrices built from the exact
    coefficients, over angles from 0 to 3.5 (both sides of each dtype's threshold)."""
    eps = np.finfo(dtype).eps
    for i, angle in enumerate(np.concatenate([np.linspace(0.0, 3.5, 36), [1.0, 2.0]])):
        r = _along(angle, seed=i).astype(dtype)
        a, b, c = _exact_coefficients(float(np.sum(r.astype(np.float64) ** 2)))
        x, y, z = r.astype(np.float64)
        k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])  # [r]x: k @ v = r x v
        k2 = k @ k
        exact = {
            "right_jacobian": np.eye(3) - a * k + b * k2,
            "left_jacobian": np.eye(3) + a * k + b * k2,
            "right_jacobian_inverse": np.eye(3) + 0.5 * k + c * k2,
            "left_jacobian_inverse": np.eye(3) - 0.5 * k + c * k2,
        }
        for name, f in JACOBIANS.items():
            out = f(jnp.asarray(r))
            assert out.dtype == dtype
            scale = np.abs(exact[name]).max()
            np.testing.assert_allclose(out, exact[name], atol=8 * eps * scale, err_msg=name)


@pytest.mark.parametrize("dtype, threshold", [(np.float64, 1.0), (np.float32, 2.0)])
def test_continuous_across_the_series_threshold(dtype, threshold):
    """The series and the closed forms meet: values and first derivatives either side
    of the threshold angle agree."""
    eps = np.finfo(dtype).eps
    axis = _along(1.0, seed=5)
    below = jnp.asarray((threshold * (1 - 4 * eps)) * axis, dtype)
    above = jnp.asarray((threshold * (1 + 4 * eps)) * axis, dtype)
    for name, f in JACOBIANS.items():
        np.testing.assert_allclose(f(below), f(above), atol=64 * eps, err_msg=name)
        jb, ja = jax.jacfwd(f)(below), jax.jacfwd(f)(above)
        np.testing.assert_allclose(jb, ja, atol=256 * eps, err_msg=name)


@pytest.mark.parametrize("angle", [0.0, 1e-7, 1.0, 2.0, np.pi])
def test_gradients_three_ways(angle):
    """jacfwd, jacrev and central differences agree at the identity, next to it, at the
    float64 threshold, and at pi (where `to_rotvec` turns round)."""
    r = _along(angle, seed=6)
    for name, f in JACOBIANS.items():
        check_grads_3ways(lambda x, f=f: f(x).reshape(9), r, atol=1e-14, fd_atol=1e-8, h=1e-5)
        assert name


def test_second_derivatives_at_the_identity():
    """To second order `J_r(r) = I - [r]x/2 + [r]x^2/6` and `J_r^-1(r) = I + [r]x/2 +
    [r]x^2/12`: the Hessians at `r = 0` are those of the quadratic terms, exactly."""
    zero = jnp.zeros(3)

    def quadratic(coef):
        return lambda r: (coef * (jnp.outer(r, r) - jnp.dot(r, r) * jnp.eye(3))).reshape(9)

    for f, coef in [
        (qj.right_jacobian, 1.0 / 6.0),
        (qj.left_jacobian, 1.0 / 6.0),
        (qj.right_jacobian_inverse, 1.0 / 12.0),
        (qj.left_jacobian_inverse, 1.0 / 12.0),
    ]:
        # jitted: the same derivatives, compiled once instead of dispatched op by op
        hess = jax.jit(jax.hessian(lambda r, f=f: f(r).reshape(9)))(zero)
        np.testing.assert_allclose(hess, jax.hessian(quadratic(coef))(zero), atol=1e-15)


def test_inverses_are_unbounded_near_two_pi():
    r = _along(2 * np.pi, seed=7)
    assert abs(float(jnp.linalg.det(qj.right_jacobian(r)))) < 1e-15
    assert float(jnp.abs(qj.right_jacobian_inverse(r)).max()) > 1e12
    near = _along(2 * np.pi - 1e-3, seed=7)
    np.testing.assert_allclose(
        qj.right_jacobian_inverse(near) @ qj.right_jacobian(near), np.eye(3), atol=1e-9
    )


@pytest.mark.parametrize("shape", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_shapes_dtypes_jit_and_vmap(shape, dtype):
    r = jnp.asarray(random_vectors(np.random.default_rng(8), shape, scale=1.5), dtype)
    tol = 1e-6 if dtype == jnp.float32 else 1e-15
    for name, f in JACOBIANS.items():
        out = f(r)
        assert out.shape == shape + (3, 3) and out.dtype == dtype, name
        np.testing.assert_allclose(jax.jit(f)(r), out, atol=tol, err_msg=name)
        flat = r.reshape(-1, 3)
        np.testing.assert_allclose(jax.vmap(f)(flat), out.reshape(-1, 3, 3), atol=tol, err_msg=name)
        if dtype == jnp.float32:  # against float64
            np.testing.assert_allclose(out, f(r.astype(jnp.float64)), atol=2e-6, err_msg=name)
    # integers become the default float type
    assert jnp.issubdtype(qj.right_jacobian(np.array([0, 0, 1])).dtype, jnp.floating)


@pytest.mark.parametrize("name", sorted(JACOBIANS))
def test_bad_input(name):
    f = JACOBIANS[name]
    with pytest.raises(
        ValueError, match=r"`rotvec` must have shape \(\.\.\., 3\), got shape \(4,\)"
    ):
        f(np.ones(4))
    with pytest.raises(ValueError, match=r"`rotvec` must have shape \(\.\.\., 3\), got shape \(\)"):
        f(np.float64(1.0))
    with pytest.raises(ValueError, match=r"`rotvec` must be real, got dtype complex"):
        f(np.ones(3, np.complex64))
    with pytest.raises(ValueError, match=r"`rotvec` must be an array of numbers, got str"):
        f("xyz")
