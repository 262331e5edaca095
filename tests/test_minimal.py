"""The minimal-acceleration fit: exact answers, optimality, C2, robustness, gradients."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation as R
from scipy.spatial.transform import RotationSpline

import quatjax as qj
from quatjax import splines as qs
from quatjax.splines import _minimal as m
from quatjax.splines._curve import AbstractCurve, gauss_legendre

from .helpers import jit_with_options as jit
from .test_splines import walk

Z_ANGLES = np.array([0.0, 1.0, 0.5, 2.0])
Z_TIMES = np.arange(4.0)


def z_keys(angles):
    return np.asarray(qj.from_rotvec(np.stack([0 * angles, 0 * angles, angles], -1)))


def test_coaxial_natural_is_the_scalar_cubic_spline():
    c = qs.fit_minimal_acceleration(Z_TIMES, z_keys(Z_ANGLES))
    np.testing.assert_allclose(qs.energy(c), 62 / 5, rtol=1e-10)


@pytest.mark.parametrize("clamped", [False, True])
def test_coaxial_warm_start_is_the_optimum(clamped):
    """Keys about one axis: the flat cubic-spline start is already the Riemannian
    cubic, so the solver stops after evaluating it (the Newton step from there is 0)."""
    ends = dict(start_velocity=np.array([0.0, 0, 1.0]), end_velocity=np.array([0.0, 0, 1.5]))
    c = qs.fit_minimal_acceleration(Z_TIMES, z_keys(Z_ANGLES), **(ends if clamped else {}))
    assert int(c.stats["num_steps"]) == 1
    np.testing.assert_allclose(qs.energy(c), 223 / 15 if clamped else 62 / 5, rtol=1e-12)
    # the start itself: slopes of the scalar spline through the angles at the keys
    keys = qs._curve.unflip(jnp.asarray(z_keys(Z_ANGLES)))
    n = len(Z_TIMES)
    mask = m._end_mask(n, (clamped, clamped))
    fixed = np.zeros((n, m.BLOCK))
    if clamped:
        fixed[0, 0:3], fixed[-1, 0:3] = ends["start_velocity"], ends["end_velocity"]
    problem = m._Problem(jnp.asarray(Z_TIMES), keys, jnp.asarray(mask), jnp.asarray(fixed))
    y0 = m._warm_start(problem)
    spline = CubicSpline(Z_TIMES, Z_ANGLES, bc_type=((1, 1.0), (1, 1.5)) if clamped else "natural")
    np.testing.assert_allclose(y0[:, 2], spline(Z_TIMES, 1), atol=1e-13)
    np.testing.assert_allclose(y0[:, 5], spline(Z_TIMES, 2), atol=1e-12)
    np.testing.assert_allclose(y0[:, [0, 1, 3, 4]], 0.0, atol=1e-14)


def test_coaxial_clamped():
    c = qs.fit_minimal_acceleration(
        Z_TIMES,
        z_keys(Z_ANGLES),
        start_velocity=np.array([0.0, 0, 1.0]),
        end_velocity=np.array([0.0, 0, 1.5]),
    )
    np.testing.assert_allclose(qs.energy(c), 223 / 15, rtol=1e-10)
    np.testing.assert_allclose(c.angular_velocity(0.0), [0, 0, 1.0], atol=1e-10)
    np.testing.assert_allclose(c.angular_velocity(3.0), [0, 0, 1.5], atol=1e-10)


def test_rest_to_rest_quarter_turn():
    keys = np.asarray(qj.from_rotvec(np.array([[0.0, 0, 0], [np.pi / 2, 0, 0]])))
    c = qs.fit_minimal_acceleration(
        np.array([0.0, 1.0]), keys, start_velocity=np.zeros(3), end_velocity=np.zeros(3)
    )
    np.testing.assert_allclose(qs.energy(c), 3 * np.pi**2, rtol=1e-10)


@pytest.mark.parametrize("step", [30, 90, 150, 175])
def test_interpolates_is_c2_and_beats_scipy(step):
    times, keys = walk(12, step, seed=step)
    flips = np.where(np.arange(12) % 3 == 0, -1.0, 1.0)[:, None]
    c = qs.fit_minimal_acceleration(times, keys * flips)
    np.testing.assert_allclose(qj.distance(c(times), keys), 0.0, atol=1e-12)
    knots = times[1:-1]
    t = np.linspace(times[0], times[-1], 4001)
    amax = np.abs(np.asarray(c.angular_acceleration(t))).max()
    for f in (c.angular_velocity, c.angular_acceleration):
        jump = np.abs(np.asarray(f(knots + 1e-9)) - np.asarray(f(knots - 1e-9))).max()
        assert jump < 1e-6 * amax, (f.__name__, jump, amax)
    # natural ends
    np.testing.assert_allclose(c.angular_acceleration(times[[0, -1]]), 0.0, atol=1e-8 * amax)
    # continuous on S^3, no flips
    q = np.asarray(c(t))
    assert np.linalg.norm(np.diff(q, axis=0), axis=-1).max() < 0.05
    # lower energy than SciPy's RotationSpline on the same keys
    sp = RotationSpline(times, R.from_quat(keys, scalar_first=True))
    tt = np.linspace(times[0], times[-1], 50001)
    a = sp(tt, 2)
    j_scipy = np.trapezoid(np.sum(a * a, -1), tt)
    assert float(qs.energy(c)) < j_scipy


def test_energy_is_stationary_under_perturbations():
    """Optimality: perturbing the fitted unknowns (keeping interpolation and C2) raises J."""
    from quatjax.splines import _minimal as m

    times, keys = walk(8, 90, seed=3)
    c = qs.fit_minimal_acceleration(times, keys)
    j0 = float(qs.energy(c))
    rng = np.random.default_rng(0)
    keys_u = np.asarray(c.keys)
    n = len(times)
    mask = m._end_mask(n)
    problem = m._Problem(
        jnp.asarray(times), jnp.asarray(keys_u), jnp.asarray(mask), jnp.zeros((n, m.BLOCK))
    )
    x = np.zeros((n, m.BLOCK))
    x[:, 0:3], x[:, 3:6] = c.velocities, c.accelerations
    # re-solve from the fitted rates to recover the bubbles; the objective there is J/2
    x = np.asarray(m._solve(problem, jnp.asarray(x), None, 256, True)[0])
    obj0 = float(problem.objective(x))
    np.testing.assert_allclose(2 * obj0, j0, rtol=1e-6)
    for _ in range(5):
        d = rng.normal(size=x.shape) * ~mask
        for eps in [1e-3, 1e-2]:
            assert float(problem.objective(x + eps * d)) > obj0


def test_euler_lagrange_residual_is_small():
    times, keys = walk(12, 60, seed=4, uniform=True)
    c = qs.fit_minimal_acceleration(times, keys)
    t = np.linspace(times[0], times[-1], 500)
    res = np.abs(np.asarray(c.euler_lagrange_residual(t))).max()
    amax = np.abs(np.asarray(c.angular_acceleration(t))).max()
    # the polynomial representation is not the exact Riemannian cubic, but close
    assert res < 0.5 * amax, (res, amax)
    # on coaxial keys it is exact: the scalar cubic has zero third derivative jumps
    cz = qs.fit_minimal_acceleration(Z_TIMES, z_keys(Z_ANGLES))
    tz = np.linspace(0.05, 2.95, 50)
    # (to the solver tolerance: a third derivative amplifies the 1e-9 stopping error)
    np.testing.assert_allclose(cz.euler_lagrange_residual(tz), 0.0, atol=1e-4)


def test_two_keys():
    keys = np.asarray(qj.from_rotvec(np.array([[0.0, 0, 0], [0, 1.0, 0]])))
    c = qs.fit_minimal_acceleration(np.array([0.0, 2.0]), keys)
    # natural ends with two keys: the constant-velocity slerp, J = 0
    assert float(qs.energy(c)) < 1e-20
    np.testing.assert_allclose(c(1.0), qj.slerp(keys[0], keys[1], 0.5), atol=1e-12)


def test_the_unit_of_time_does_not_matter():
    """Times in s/30 or in 30 s: the same solve (steps) and the same curve, rescaled.

    With optimistix's unscaled damping the step count depended on the unit (on these
    keys: 13 steps in seconds, 41 in s/30, 21 in 30 s; now 10 in each).
    """
    times, keys = walk(20, 60, seed=11)
    base = qs.fit_minimal_acceleration(times, keys)
    for s in (1 / 30, 30.0):
        c = qs.fit_minimal_acceleration(times * s, keys)
        assert int(c.stats["num_steps"]) == int(base.stats["num_steps"])
        np.testing.assert_allclose(c.velocities * s, base.velocities, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(c.accelerations * s**2, base.accelerations, rtol=1e-7, atol=1e-9)
        u = np.linspace(times[0], times[-1], 50)
        np.testing.assert_allclose(qj.distance(c(u * s), base(u)), 0.0, atol=1e-9)
        np.testing.assert_allclose(qs.energy(c) * s**3, qs.energy(base), rtol=1e-9)


def _sampled_energy(curve, order=16):
    """`energy` from `angular_acceleration` sampled at each segment's nodes (with the
    segment search): what `energy` computes on the segments directly."""
    x, w = gauss_legendre(order, curve.times.dtype)
    h = jnp.diff(curve.times)
    t = curve.times[:-1, None] + h[:, None] * x[None, :]
    a = curve.angular_acceleration(t, frame="body")
    return jnp.sum(h[:, None] * w[None, :] * jnp.sum(a * a, axis=-1))


@pytest.mark.parametrize("name", ["squad", "catmull_rom", "bspline"])
def test_energy_of_the_classic_curves_is_the_sampled_quadrature(name):
    """Their `energy` differentiates each segment's closed form in `u` (piecewise slerp's
    is zero: `test_splines`)."""
    times, keys = walk(7, 120, seed=6)
    c = getattr(qs, name)(times, keys)
    np.testing.assert_allclose(qs.energy(c), _sampled_energy(c), rtol=1e-12)


@pytest.mark.parametrize("step", [3, 150])
def test_energy_on_segments_is_the_sampled_quadrature(step):
    """`energy` of the fit evaluates each segment's `r(u)` at its own nodes: the value of
    the sampled quadrature, and the same derivatives in coefficients and times, reverse
    and forward mode, both against central differences (steps in both branches of
    `_so3`)."""
    times, keys = walk(7, step, seed=5)
    c = qs.fit_minimal_acceleration(times, keys)

    def at(coefficients, tm, how):
        curve = eqx.tree_at(lambda c: (c.coefficients, c.times), c, (coefficients, tm))
        return qs.energy(curve) if how == "segments" else _sampled_energy(curve)

    args = (c.coefficients, jnp.asarray(times))
    j = at(*args, "segments")
    np.testing.assert_allclose(j, at(*args, "samples"), rtol=1e-13)
    rng = np.random.default_rng(1)
    d = tuple(jnp.asarray(rng.normal(size=a.shape)) for a in args)

    def along(s):
        return at(*(a + s * e for a, e in zip(args, d, strict=True)), "segments")

    h = 1e-4  # five points: truncation ~h^4 (4.5e-7 relative at 1e-3 for 3-degree steps)
    central = (-along(2 * h) + 8 * along(h) - 8 * along(-h) + along(-2 * h)) / (12 * h)
    for how in ("segments", "samples"):
        grads = jax.grad(at, argnums=(0, 1))(*args, how)
        reverse = sum(jnp.sum(g * e) for g, e in zip(grads, d, strict=True))
        forward = jax.jvp(lambda a, b, how=how: at(a, b, how), args, d)[1]
        np.testing.assert_allclose(reverse, forward, rtol=1e-12)
        np.testing.assert_allclose(forward, central, rtol=1e-8)
    for order in (0, True, 2.0, "8"):  # not a positive integer (a bool is not a count)
        with pytest.raises(ValueError, match=f"`order` must be a positive integer, got {order!r}"):
            qs.energy(c, order)


def test_bad_input():
    with pytest.raises(ValueError, match="at least 2 keys"):
        qs.fit_minimal_acceleration(np.zeros(1), np.ones((1, 4)))
    with pytest.raises(ValueError, match="same length"):
        qs.fit_minimal_acceleration(np.arange(3.0), np.ones((4, 4)))
    with pytest.raises(ValueError, match=r"`start_velocity` must have shape \(3,\)"):
        qs.fit_minimal_acceleration(np.arange(3.0), np.ones((3, 4)), start_velocity=np.ones(2))
    with pytest.raises(Exception, match="strictly increasing"):
        qs.fit_minimal_acceleration(np.array([0.0, 0.0, 1.0]), np.ones((3, 4)))
    with pytest.raises(Exception, match="must be finite"):
        qs.fit_minimal_acceleration(
            np.arange(3.0), np.array([[1.0, 0, 0, 0]] * 2 + [[np.nan, 0, 0, 0]])
        )
    with pytest.raises(Exception, match="`end_velocity` must be finite"):
        qs.fit_minimal_acceleration(
            np.arange(3.0), np.ones((3, 4)), end_velocity=np.array([np.inf, 0, 0])
        )
    with pytest.raises(ValueError, match="`solver` must be"):
        qs.fit_minimal_acceleration(np.arange(3.0), np.ones((3, 4)), solver="newton")
    for steps in (-1, 2.5, True, "8"):
        with pytest.raises(ValueError, match=r"`max_steps` must be a non-negative integer or"):
            qs.fit_minimal_acceleration(np.arange(3.0), np.ones((3, 4)), max_steps=steps)
    # a non-converged solve is reported, and raises with throw=True
    times, keys = walk(6, 120, seed=8)
    c = qs.fit_minimal_acceleration(times, keys, max_steps=1, throw=False)
    assert c.result != optx.RESULTS.successful
    # eagerly, with the fit's own account and what to try (inside a `jit`: optimistix's)
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"maximum number of steps \(`max_steps=1`\)"):
        qs.fit_minimal_acceleration(times, keys, max_steps=1)
    # the default already takes the careful Hessians; a solver without them is told of them
    message = m._unsolved_message(c, 1)
    assert "a larger `max_steps` may converge" in message and "careful=True" not in message
    plain = qs.BlockNewton(rtol=1e-8, atol=1e-8)
    for solver, dtype in [(plain, jnp.float64), (optx.BFGS(rtol=1e-8, atol=1e-8), jnp.float32)]:
        curve = eqx.tree_at(lambda curve: curve.keys, c, c.keys.astype(dtype))
        tol = "1e-08" if dtype == jnp.float64 else "0.0001"
        want = f"BlockNewton(rtol={tol}, atol={tol}, careful=True, relax=True, reuse=0.5)` (more"
        assert want in m._unsolved_message(curve, 1, solver)
    # another result: optimistix's message, then the steps taken
    other = eqx.tree_at(lambda curve: curve.result, c, optx.RESULTS.nonlinear_divergence)
    message = m._unsolved_message(other, 256)
    assert message.startswith(optx.RESULTS[optx.RESULTS.nonlinear_divergence])
    assert f"stopped after {int(c.stats['num_steps'])} steps; `throw=False` returns" in message


def test_ten_thousand_keys():
    """10^4 keys: O(n) per step, exact interpolation and C2 at every key."""
    times, keys = walk(10_000, 40, seed=9)
    c = qs.fit_minimal_acceleration(times, keys)
    assert c.result == optx.RESULTS.successful
    np.testing.assert_allclose(qj.distance(c(times), keys), 0.0, atol=1e-12)
    knots = times[1:-1:97]
    amax = np.abs(np.asarray(c.accelerations)).max()  # body-frame key accelerations
    for f in (c.angular_velocity, c.angular_acceleration):
        jump = np.abs(np.asarray(f(knots + 1e-9)) - np.asarray(f(knots - 1e-9))).max()
        assert jump < 1e-6 * amax


# Compiled (with the fit's compiler options) once per dtype for the parametrised tests
# below: eagerly, each op of the forward-mode Jacobian was dispatched on its own (~19 s
# per dtype, against ~4 s compiled).
_forward_jacobian = jit(jax.vmap(jax.jacfwd(m._one_segment)))
_segment_jacobian = jit(m._segment_jacobian)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("scale", [1e-3, 0.5, 2.5])
def test_segment_jacobian_by_chain_rule_equals_forward_mode(dtype, scale):
    # The solver's per-segment Jacobian is assembled by hand (`_segment_jacobian`);
    # it must equal plain forward mode through the residuals, small and large
    # rotations (near the series / closed-form switch of the SO(3) coefficients).
    rng = np.random.default_rng(3)
    z = rng.normal(size=(20, m._Z_SIZE)) * scale
    z[:, -1] = rng.uniform(0.2, 3.0, 20)
    delta = z[:, m._Z_DELTA]
    norm = np.linalg.norm(delta, axis=-1, keepdims=True)
    z[:, m._Z_DELTA] = np.where(norm > 3.0, delta / norm * 3.0, delta)  # |delta| < pi
    z = jnp.asarray(z, dtype)
    expected = _forward_jacobian(z)
    got = _segment_jacobian(z)
    assert got.shape == expected.shape == (20, 3 * m.QUAD_ORDER, m._Z_SIZE)
    tol = 1e-12 if dtype == jnp.float64 else 2e-5
    np.testing.assert_allclose(got, expected, atol=tol * float(jnp.abs(expected).max()), rtol=0)


@pytest.mark.parametrize("frame", ["world", "body"])
def test_closed_form_rates_equal_the_jvp_of_the_curve(frame):
    # MinimalAcceleration overrides the base class's jvp-through-q(t) rates with
    # closed forms; both must agree inside, at the ends and (zero) outside the range.
    times, keys = walk(12, 120)
    c = qs.fit_minimal_acceleration(times, keys)
    t = np.concatenate([np.linspace(times[0] - 0.5, times[-1] + 0.5, 101), times])
    w = np.asarray(c.angular_velocity(t, frame))
    a = np.asarray(c.angular_acceleration(t, frame))
    np.testing.assert_allclose(w, AbstractCurve.angular_velocity(c, t, frame), atol=1e-12)
    np.testing.assert_allclose(a, AbstractCurve.angular_acceleration(c, t, frame), atol=1e-10)
    outside = (t < times[0]) | (t > times[-1])
    assert np.all(w[outside] == 0) and np.all(a[outside] == 0)
    assert np.max(np.abs(a)) > 1.0  # a curved fit, so the comparison can fail
    # a Python float is an array argument, not a static one (no recompilation)
    np.testing.assert_allclose(c.angular_velocity(float(times[2]), frame), w[101 + 2], atol=0)


def test_euler_lagrange_residual_equals_the_jvp_tower():
    # the Euler-Lagrange residual against the four-level jvp tower of q(t)
    times, keys = walk(12, 120)
    c = qs.fit_minimal_acceleration(times, keys)
    s = jnp.asarray(np.linspace(times[0] + 0.01, times[-1] - 0.01, 37))
    ones = jnp.ones_like(s)

    def body_w(u):
        return AbstractCurve.angular_velocity(c, u, "body")

    def d(f):
        return lambda u: jax.jvp(f, (u,), (ones,))[1]

    # compiled: eagerly, the tower's ops are dispatched one by one (~30 s)
    expected = jit(lambda s: d(d(d(body_w)))(s) + jnp.cross(body_w(s), d(d(body_w))(s)))(s)
    got = c.euler_lagrange_residual(s)
    np.testing.assert_allclose(got, expected, atol=1e-8 * float(jnp.abs(expected).max()))
