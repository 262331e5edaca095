"""Closed-form curves: interpolation, measured continuity, exact derivatives, robustness."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import quaternion as npq

import quatjax as qj
from quatjax import splines as qs

from .helpers import assert_batch_is_its_members, assert_rot_close

CURVES = {
    "slerp": qs.piecewise_slerp,
    "squad": qs.squad,
    "catmull_rom": qs.catmull_rom,
    "bspline": qs.bspline,
}
INTERPOLATING = ["slerp", "squad", "catmull_rom"]


def _hamilton(p, q):
    """NumPy Hamilton product of two quaternions (the walk's sequential chain)."""
    pw, pv, qw, qv = p[0], p[1:], q[0], q[1:]
    return np.concatenate([[pw * qw - pv @ qv], pw * qv + qw * pv + np.cross(pv, qv)])


def walk(n, step_deg, seed=0, uniform=False):
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    steps = np.asarray(qj.from_rotvec(np.radians(step_deg) * axes[1:]))
    keys = np.zeros((n, 4))
    keys[0] = np.asarray(qj.random(jax.random.key(seed), (), jnp.float64))
    for i in range(1, n):  # NumPy: eager quatjax calls cost ~5 ms each (47 s at 10^4 keys)
        keys[i] = _hamilton(keys[i - 1], steps[i - 1])
    times = np.arange(n, dtype=float) if uniform else np.cumsum(rng.uniform(0.4, 1.6, n))
    return times, keys


@pytest.mark.parametrize("name", INTERPOLATING)
def test_keys_are_interpolated(name):
    times, keys = walk(8, 60)
    flips = np.where(np.arange(8) % 2 == 0, 1.0, -1.0)[:, None]  # sign flips in the input
    c = CURVES[name](times, keys * flips)
    np.testing.assert_allclose(qj.distance(c(times), keys), 0.0, atol=1e-10)


def jumps(c, times, eps=1e-6):
    knots = times[1:-1]
    out = {}
    for what, f in [
        ("value", lambda t: c(t)),
        ("velocity", lambda t: c.angular_velocity(t)),
        ("acceleration", lambda t: c.angular_acceleration(t)),
    ]:
        out[what] = float(np.abs(np.asarray(f(knots + eps)) - np.asarray(f(knots - eps))).max())
    return out


def test_continuity_classes_are_measured():
    times, keys = walk(7, 70)
    j = {name: jumps(f(times, keys), times) for name, f in CURVES.items()}
    # every curve is continuous in value (the jump over 2e-6 s is at most speed * 2e-6)
    for name in CURVES:
        assert j[name]["value"] < 1e-4, name
    # slerp's velocity jumps: the measurement can fail
    assert j["slerp"]["velocity"] > 0.1
    # C1 curves: velocity continuous, acceleration not
    for name in ["squad", "catmull_rom"]:
        assert j[name]["velocity"] < 1e-4, (name, j[name])
        assert j[name]["acceleration"] > 1e-2, (name, j[name])
    # the B-spline is C2
    assert j["bspline"]["velocity"] < 1e-4
    assert j["bspline"]["acceleration"] < 1e-4


@pytest.mark.parametrize("name", sorted(CURVES))
@pytest.mark.parametrize("frame", ["world", "body"])
def test_derivatives_equal_central_differences(name, frame):
    times, keys = walk(6, 80)
    c = CURVES[name](times, keys)
    rng = np.random.default_rng(1)
    t = rng.uniform(times[0] + 0.01, times[-1] - 0.01, 20)
    t = t[np.min(np.abs(t[:, None] - times[None, :]), axis=1) > 1e-3]  # not across a knot
    h = 1e-5
    q = np.asarray(c(t))
    dq = (np.asarray(c(t + h)) - np.asarray(c(t - h))) / (2 * h)
    if frame == "world":
        w_fd = 2 * np.asarray(qj.multiply(dq, qj.conjugate(q)))[:, 1:]
    else:
        w_fd = 2 * np.asarray(qj.multiply(qj.conjugate(q), dq))[:, 1:]
    np.testing.assert_allclose(c.angular_velocity(t, frame), w_fd, atol=1e-7)
    a_fd = (
        np.asarray(c.angular_velocity(t + h, frame)) - np.asarray(c.angular_velocity(t - h, frame))
    ) / (2 * h)
    np.testing.assert_allclose(c.angular_acceleration(t, frame), a_fd, atol=1e-5)


def test_squad_matches_numpy_quaternion_on_gentle_keys():
    times, keys = walk(8, 20, uniform=True)
    c = qs.squad(times, keys)
    t = np.linspace(1.0, 6.0, 200)  # interior segments (ends differ by convention)
    ref = npq.as_float_array(npq.squad(npq.as_quat_array(keys), times, t))
    assert_rot_close(c(t), ref, 1e-10)


def de_casteljau(p, u):
    """Independent De Casteljau with numpy-quaternion's slerp_evaluate."""
    pts = [npq.as_quat_array(x) for x in p]
    while len(pts) > 1:
        pts = [npq.slerp_evaluate(a, b, u) for a, b in zip(pts[:-1], pts[1:], strict=True)]
    return npq.as_float_array(pts[0])


def test_catmull_rom_matches_independent_de_casteljau():
    times, keys = walk(6, 50)
    c = qs.catmull_rom(times, keys)
    for i in range(5):
        p = [c.keys[i], c.control[i, 0], c.control[i, 1], c.keys[i + 1]]
        p = [np.asarray(x) for x in p]
        for u in [0.1, 0.5, 0.77]:
            t = times[i] + u * (times[i + 1] - times[i])
            assert_rot_close(c(t), de_casteljau(p, u), 1e-12)


def test_bspline_hits_analytic_values():
    times, ctrl = walk(7, 40, uniform=True)
    c = qs.bspline(times, ctrl)
    p = np.asarray(c.keys)
    for i in range(1, 6):
        w_i = np.asarray(qj.log(qj.multiply(qj.conjugate(p[i - 1]), p[i])))
        w_n = np.asarray(qj.log(qj.multiply(qj.conjugate(p[i]), p[i + 1])))
        expected = qj.multiply(qj.multiply(p[i - 1], qj.exp(5 / 6 * w_i)), qj.exp(w_n / 6))
        assert_rot_close(c(times[i]), expected, 1e-12)


@pytest.mark.parametrize("name", sorted(CURVES))
def test_left_multiplication_rotates_the_curve(name):
    times, keys = walk(6, 70)
    g = np.asarray(qj.random(jax.random.key(9), (), jnp.float64))
    t = np.linspace(times[0], times[-1], 101)
    a = CURVES[name](times, keys)
    b = CURVES[name](times, np.asarray(qj.multiply(g, keys)))
    assert_rot_close(b(t), qj.multiply(g, a(t)), 1e-10)


@pytest.mark.parametrize("name", sorted(CURVES))
@pytest.mark.parametrize("step", [100, 140, 170, 179])
def test_large_steps_and_sign_flips_stay_continuous(name, step):
    times, keys = walk(6, step)
    flips = np.where(np.random.default_rng(2).uniform(size=(6, 1)) < 0.5, -1.0, 1.0)
    c = CURVES[name](times, keys * flips)
    t = np.linspace(times[0], times[-1], 20001)
    q = np.asarray(c(t))
    # continuity on S^3 (not only up to sign): the largest step between samples is small
    dt = t[1] - t[0]
    speed = np.abs(np.asarray(c.angular_velocity(t))).max()
    step_s3 = np.linalg.norm(np.diff(q, axis=0), axis=-1).max()
    assert step_s3 < 2 * speed * dt + 1e-9, (step_s3, speed * dt)


def test_numpy_quaternion_squad_jumps_where_ours_does_not():
    times, keys = walk(6, 150, uniform=True)
    t = np.linspace(1.0, 4.0, 3001)
    ref = npq.as_float_array(npq.squad(npq.as_quat_array(keys), times, t))
    ours = np.asarray(qs.squad(times, keys)(t))
    ref_jump = np.asarray(qj.distance(ref[1:], ref[:-1])).max()
    our_jump = np.asarray(qj.distance(ours[1:], ours[:-1])).max()
    assert our_jump < 0.05
    assert ref_jump > 1.0  # the peer's outer shortest-arc slerp flips mid-segment


def test_clamped_outside_the_range():
    times, keys = walk(5, 60)
    for f in CURVES.values():
        c = f(times, keys)
        np.testing.assert_allclose(c(times[0] - 3.0), c(times[0]), atol=0)
        np.testing.assert_allclose(c(times[-1] + 3.0), c(times[-1]), atol=0)
        np.testing.assert_allclose(c.angular_velocity(times[-1] + 1.0), 0.0, atol=0)
        # at exactly the end, the derivative comes from inside (not halved)
        v_end = np.asarray(c.angular_velocity(times[-1]))
        v_in = np.asarray(c.angular_velocity(times[-1] - 1e-7))
        np.testing.assert_allclose(v_end, v_in, atol=1e-5)


@pytest.mark.parametrize("name", sorted(CURVES))
def test_vmap_over_curves_and_grads(name):
    batch = [walk(5, 60, seed=s) for s in range(5)]
    times = np.stack([b[0] for b in batch])
    keys = np.stack([b[1] for b in batch])
    f = CURVES[name]
    t = np.linspace(0.5, 3.0, 7)
    out = jax.vmap(lambda tt, kk: f(tt, kk)(t))(times, keys)
    for i in range(5):
        np.testing.assert_allclose(out[i], f(times[i], keys[i])(t), atol=1e-13)
    # the batch of curves itself, evaluated member by member (its rates and energy for
    # one type: the others share `AbstractCurve`'s methods)
    curves = jax.vmap(f)(times, keys)
    if name == "slerp":
        assert_batch_is_its_members(curves, t, out)
    else:
        np.testing.assert_allclose(curves(t), out, rtol=0, atol=1e-13)

    def sample(k, tm):
        return jnp.sum(f(tm, k)(jnp.asarray([1.3, 2.1])) * jnp.asarray([0.3, -0.2, 0.5, 0.1]))

    gk, gt = jax.grad(sample, argnums=(0, 1))(jnp.asarray(keys[0]), jnp.asarray(times[0]))
    assert np.all(np.isfinite(gk)) and np.all(np.isfinite(gt))
    h = 1e-6
    for idx in [(1, 2), (2, 0)]:
        e = np.zeros_like(keys[0])
        e[idx] = h
        fd = (sample(keys[0] + e, times[0]) - sample(keys[0] - e, times[0])) / (2 * h)
        np.testing.assert_allclose(gk[idx], fd, atol=1e-6)
    e = np.zeros_like(times[0])
    e[1] = h
    fd = (sample(keys[0], times[0] + e) - sample(keys[0], times[0] - e)) / (2 * h)
    np.testing.assert_allclose(gt[1], fd, atol=1e-6)


BOTH = (np.float32, np.float64)
# (times, (row, value) set in the keys, the message's regex, dtypes where it fails), `{t}` /
# `{k}` the names
BAD_VALUES = {
    "repeated time": (
        [0.0, 1.0, 1.0, 2.0],
        None,
        r"`{t}` must be finite and strictly increasing: {t}\[2\] = 1\.0 does not exceed "
        r"{t}\[1\] = 1\.0\.\n",
        BOTH,
    ),
    "first of two bad times": (
        [0.0, 2.0, 1.0, np.nan],
        None,
        r"increasing: {t}\[2\] = 1\.0 does not exceed {t}\[1\] = 2\.0\.\n",
        BOTH,
    ),
    "infinite time": ([0.0, 1.0, np.inf, 3.0], None, r"increasing: {t}\[2\] is inf\.\n", BOTH),
    "NaN key": (
        None,
        (1, np.nan),
        r"`{k}` must be finite \(no NaN\): {k}\[1\] = \[1\.0, nan, 0\.0, 0\.0\]\.\n",
        BOTH,
    ),
    "zero key": (
        None,
        (3, 0.0),
        r"`{k}` must be non-zero quaternions: {k}\[3\] = \[0\.0, 0\.0, 0\.0, 0\.0\] has "
        r"zero norm\.\n",
        BOTH,
    ),
    "key too small to square": (
        None,
        (2, 1e-30),
        r"non-zero quaternions: {k}\[2\] = \[1e-30, 0\.0, 0\.0, 0\.0\] has zero norm\.\n",
        (np.float32,),  # its square underflows in float32 only
    ),
    "times equal in the keys' dtype": (
        [0.0, 1.0, 1.0 + 1e-9, 2.0],
        None,
        r"increasing: {t}\[2\] = 1\.0 does not exceed {t}\[1\] = 1\.0\.\n",
        (np.float32,),  # float64 times, cast to the float32 keys' dtype
    ),
}


@pytest.mark.parametrize(
    "name, dtype, bad",
    # the fit in float64 only: its two programs (eager, jitted) are most of this test's time
    [
        (c, d, bad)
        for c in [*sorted(CURVES), "minimal"]
        for d in ((np.float64,) if c == "minimal" else BOTH)
        for bad in sorted(BAD_VALUES)
        if d in BAD_VALUES[bad][3]
    ],
)
def test_bad_values_name_the_first_bad_entry(name, dtype, bad):
    times, key, match, _ = BAD_VALUES[bad]
    f = CURVES.get(name, qs.fit_minimal_acceleration)
    t, k = ("knots", "control") if name == "bspline" else ("times", "keys")
    keys = np.tile(np.array([1.0, 0.0, 0.0, 0.0], dtype), (4, 1))
    if key is not None:
        row, value = key
        keys[row] = [value, 0.0, 0.0, 0.0] if value < 1e-20 else [1.0, value, 0.0, 0.0]
    times = np.asarray(times if times is not None else np.arange(4.0))
    match = match.format(t=t, k=k)
    with pytest.raises(eqx.EquinoxRuntimeError, match=match):
        f(times, keys)
    # inside a caller's `jit`, the plain message: the program cannot format values into it
    plain = match.split(":")[0] + r"\.\n"
    with pytest.raises(Exception, match=plain):
        jax.jit(f)(times, keys)
    if bad == "repeated time":  # under an eager `vmap`, a bad member among good ones
        good = np.arange(4.0, dtype=dtype)
        member = rf"increasing: in member 1 of the vmapped batch, {t}\[2\] = 1\.0 does not"
        with pytest.raises(eqx.EquinoxRuntimeError, match=member):
            jax.vmap(f)(np.stack([good, times]), np.stack([keys, keys]))


def test_energy_of_slerp_is_zero_and_of_others_positive():
    times, keys = walk(6, 60)
    assert float(qs.energy(qs.piecewise_slerp(times, keys))) < 1e-20
    for name in ["squad", "catmull_rom", "bspline"]:
        assert float(qs.energy(CURVES[name](times, keys))) > 0.1


@pytest.mark.parametrize("name", sorted(CURVES))
def test_bad_input(name):
    f = CURVES[name]
    with pytest.raises(ValueError, match="at least 2 keys"):
        f(np.zeros(1), np.ones((1, 4)))
    with pytest.raises(ValueError, match="same length, got 3 and 4"):
        f(np.arange(3.0), np.ones((4, 4)))
    with pytest.raises(ValueError, match=r"shape \(n, 4\), got shape \(3, 3\)"):
        f(np.arange(3.0), np.ones((3, 3)))
    with pytest.raises(Exception, match="strictly increasing"):
        f(np.array([0.0, 2.0, 1.0]), np.ones((3, 4)))
    with pytest.raises(Exception, match="strictly increasing"):
        jax.jit(f)(jnp.array([0.0, 1.0, 1.0]), jnp.ones((3, 4)))
    with pytest.raises(ValueError, match="`frame` must be"):
        f(np.arange(3.0), np.ones((3, 4))).angular_velocity(0.5, frame="space")
