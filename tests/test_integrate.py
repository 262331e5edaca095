"""`integrate_angular_velocity`: orientation from angular velocity, world and body frames.

Oracles: rotations of constant rate (exact), paths `Exp(r(t))` of polynomial rotation
vectors whose rates come from the Jacobians of the exponential (exact orientations at
every time; the order of convergence), and a fitted curve's own orientation.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quatjax as qj
from quatjax import splines as qs

from .helpers import assert_rot_close, check_grads_3ways, random_quats
from .test_splines import walk

A = jnp.array([0.3, -0.2, 0.5])
B = jnp.array([1.0, 0.4, -0.7])
C = jnp.array([-0.6, 0.9, 0.3])


def _path(t):
    return A + B * t + C * t * t


def _rates(frame):
    """The angular velocity of `t -> from_rotvec(_path(t))` in `frame`."""
    jacobian = qj.left_jacobian if frame == "world" else qj.right_jacobian
    return lambda t: jacobian(_path(t)) @ (B + 2.0 * C * t)


@pytest.mark.parametrize("frame", ["world", "body"])
def test_constant_rate_is_exact(frame):
    w = jnp.array([0.4, -1.3, 2.1])
    q0 = jnp.asarray(random_quats(np.random.default_rng(0)))
    times = jnp.linspace(-1.0, 3.0, 9)
    out = qj.integrate_angular_velocity(lambda t: w, times, q0, frame=frame)
    turn = qj.from_rotvec((times - times[0])[:, None] * w)
    exact = qj.multiply(turn, q0) if frame == "world" else qj.multiply(q0, turn)
    assert out.shape == (9, 4)
    np.testing.assert_array_equal(out[0], q0)
    assert_rot_close(out, exact, 1e-13)


@pytest.mark.parametrize("frame", ["world", "body"])
def test_fourth_order_on_a_curved_path(frame):
    """Halving the step divides the error by ~16, and 64 steps per interval reach 1e-10
    (10 intervals over 2 s of a path turning up to ~3 rad/s)."""
    times = jnp.linspace(0.0, 2.0, 11)
    exact = qj.from_rotvec(jax.vmap(_path)(times))
    errors = []
    for substeps in (2, 4, 64):
        out = qj.integrate_angular_velocity(
            _rates(frame), times, exact[0], frame=frame, substeps=substeps
        )
        errors.append(float(jnp.max(qj.distance(out, exact))))
    assert 14.0 < errors[0] / errors[1] < 18.0, errors
    assert errors[2] < 1e-10, errors


def test_a_fitted_curve_integrates_to_itself():
    """The minimal-acceleration curve's angular velocity, integrated from its first key,
    gives back every key (both frames; 90-degree steps, 128 steps per interval: 3e-9,
    fourth order from 32 steps' 8e-7)."""
    times, keys = walk(6, 90, seed=5)
    curve = qs.fit_minimal_acceleration(jnp.asarray(times), jnp.asarray(keys))
    for frame in ("world", "body"):
        out = qj.integrate_angular_velocity(
            lambda t, frame=frame: curve.angular_velocity(t, frame=frame),
            curve.times,
            curve.keys[0],
            frame=frame,
            substeps=128,
        )
        np.testing.assert_allclose(qj.distance(out, keys), 0.0, atol=1e-8, err_msg=frame)


def test_backwards_returns_to_the_start():
    q0 = jnp.asarray(random_quats(np.random.default_rng(1)))
    times = jnp.linspace(0.0, 1.5, 4)
    forward = qj.integrate_angular_velocity(_rates("body"), times, q0, frame="body", substeps=64)
    back = qj.integrate_angular_velocity(
        _rates("body"), times[::-1], forward[-1], frame="body", substeps=64
    )
    assert_rot_close(back[-1], q0, 1e-12)
    assert_rot_close(back[::-1], forward, 1e-12)


@pytest.mark.parametrize("frame", ["world", "body"])
def test_gradients(frame):
    """Three ways with respect to the start, the rate (closed over) and the final time;
    against the exact derivatives for a constant rate."""
    q0 = jnp.asarray(random_quats(np.random.default_rng(2)))
    w = jnp.array([0.7, -0.4, 1.1])

    def final(w, q0, t1):
        times = jnp.stack([jnp.zeros_like(t1), t1])
        return qj.integrate_angular_velocity(lambda t: w, times, q0, frame=frame)[-1]

    check_grads_3ways(lambda x: final(x, q0, jnp.asarray(1.3)), w, atol=1e-13)
    check_grads_3ways(lambda x: final(w, x, jnp.asarray(1.3)), q0, atol=1e-13)
    check_grads_3ways(lambda x: final(w, q0, x), jnp.asarray(1.3), atol=1e-13)
    # d q(t1) / d t1 = 1/2 (0, w) q (world) or 1/2 q (0, w) (body)
    q1 = final(w, q0, jnp.asarray(1.3))
    pure = jnp.concatenate([jnp.zeros(1), w])
    rate = 0.5 * (qj.multiply(pure, q1) if frame == "world" else qj.multiply(q1, pure))
    np.testing.assert_allclose(jax.jacfwd(lambda x: final(w, q0, x))(1.3), rate, atol=1e-14)

    def exact(x):
        turn = qj.from_rotvec(1.3 * x)
        return qj.multiply(turn, q0) if frame == "world" else qj.multiply(q0, turn)

    np.testing.assert_allclose(
        jax.jacfwd(lambda x: final(x, q0, jnp.asarray(1.3)))(w), jax.jacfwd(exact)(w), atol=1e-14
    )


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_batches_dtypes_jit_and_vmap(dtype):
    rng = np.random.default_rng(3)
    q0 = jnp.asarray(random_quats(rng, (5,)), dtype)
    times = jnp.linspace(0.0, 1.0, 4, dtype=dtype)
    scale = jnp.asarray(rng.normal(size=(2, 1, 3)), dtype)

    def rates(t):
        return scale * jnp.stack([jnp.cos(t), jnp.sin(2 * t), t])  # (2, 1, 3)

    out = qj.integrate_angular_velocity(rates, times, q0, substeps=2)
    assert out.shape == (4, 2, 5, 4) and out.dtype == dtype
    tol = 1e-6 if dtype == jnp.float32 else 1e-14
    np.testing.assert_allclose(out[0], jnp.broadcast_to(q0, (2, 5, 4)), atol=tol)
    np.testing.assert_allclose(qj.norm(out), 1.0, atol=tol)
    jitted = jax.jit(lambda q: qj.integrate_angular_velocity(rates, times, q, substeps=2))
    np.testing.assert_allclose(jitted(q0), out, atol=tol)
    one = jax.vmap(
        lambda q: qj.integrate_angular_velocity(lambda t: rates(t)[1, 0], times, q, substeps=2)
    )(q0)
    np.testing.assert_allclose(jnp.swapaxes(one, 0, 1), out[:, 1], atol=tol)
    # an unnormalised start is normalised
    scaled = qj.integrate_angular_velocity(rates, times, 3 * q0, substeps=2)
    np.testing.assert_allclose(scaled, out, atol=tol)
    # integer times become the start's float type
    ints = qj.integrate_angular_velocity(lambda t: rates(t)[0, 0], [0, 1, 2], q0[0])
    floats = qj.integrate_angular_velocity(
        lambda t: rates(t)[0, 0], jnp.arange(3, dtype=dtype), q0[0]
    )
    assert ints.dtype == dtype
    np.testing.assert_allclose(ints, floats, atol=tol)


def test_bad_input():
    q0, times = jnp.array([1.0, 0, 0, 0]), jnp.linspace(0.0, 1.0, 3)
    w = jnp.ones(3)

    def call(omega=lambda t: w, times=times, q0=q0, **kw):
        return qj.integrate_angular_velocity(omega, times, q0, **kw)

    with pytest.raises(ValueError, match="`frame` must be 'world' or 'body', got 'space'"):
        call(frame="space")
    for bad in (0, -2, 1.5, True, "4"):
        with pytest.raises(ValueError, match="`substeps` must be a positive integer"):
            call(substeps=bad)
    assert call(substeps=np.int64(2)).shape == (3, 4)
    with pytest.raises(ValueError, match="`omega` must be a function of time, got ArrayImpl"):
        call(omega=w)
    with pytest.raises(ValueError, match=r"`times` must have shape \(m,\) with m >= 1"):
        call(times=jnp.ones((2, 2)))
    with pytest.raises(ValueError, match=r"`times` must have shape \(m,\) with m >= 1"):
        call(times=jnp.ones(0))
    with pytest.raises(ValueError, match=r"`q0` must have shape \(\.\.\., 4\), got shape \(3,\)"):
        call(q0=jnp.ones(3))
    with pytest.raises(ValueError, match=r"`omega\(t\)` must return shape \(\.\.\., 3\)"):
        call(omega=lambda t: jnp.ones(4))
    dtypes = r"`omega\(t\)` has dtype float32 but `q0` has dtype float64"
    with pytest.raises(ValueError, match=dtypes):
        call(omega=lambda t: jnp.ones(3, jnp.float32))
    with pytest.raises(ValueError, match=r"do not broadcast: `q0` batch shape \(2,\)"):
        call(q0=jnp.ones((2, 4)), omega=lambda t: jnp.ones((3, 3)))
    # values: non-finite times, a NaN or zero start (eagerly and under `jit`)
    with pytest.raises(eqx.EquinoxRuntimeError, match="`times` must be finite"):
        call(times=jnp.array([0.0, jnp.nan, 1.0]))
    for start in (jnp.array([1.0, jnp.nan, 0, 0]), jnp.zeros(4)):
        with pytest.raises(eqx.EquinoxRuntimeError, match="`q0` must be finite and non-zero"):
            call(q0=start)
        with pytest.raises(eqx.EquinoxRuntimeError, match="`q0` must be finite and non-zero"):
            jax.block_until_ready(eqx.filter_jit(lambda q: call(q0=q))(start))
    # one start time only: the start itself
    np.testing.assert_array_equal(call(times=jnp.zeros(1)), q0[None])


def test_eager_calls_with_the_same_rates_compile_once():
    """A second eager call with the same `omega` (or another curve's bound
    `angular_velocity` of equal shapes) reuses the compiled loop."""
    curves = [qs.piecewise_slerp(*map(jnp.asarray, walk(5, 40, seed=s))) for s in (1, 2)]
    w = jnp.array([0.2, -0.1, 0.4])

    def rates(t):
        return w * jnp.cos(t)

    calls = [(rates, jnp.linspace(0.0, 1.0, 5), jnp.array([1.0, 0, 0, 0]))]
    calls += [(c.angular_velocity, c.times, c.keys[0]) for c in curves]
    first = [qj.integrate_angular_velocity(*calls[0]), qj.integrate_angular_velocity(*calls[1])]
    events = []

    def listen(event, duration, **kwargs):
        events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        again = [qj.integrate_angular_velocity(*call) for call in calls]
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    # (tracing `omega` once for its output shape is all: no compilation)
    assert not [e for e in events if "backend_compile" in e], events
    np.testing.assert_array_equal(again[0], first[0])
    np.testing.assert_array_equal(again[1], first[1])
    assert_rot_close(again[2], curves[1](curves[1].times), 1e-10)  # constant rates: exact
