"""`turns`: the way the minimal-acceleration curve goes round on each key interval.

The energy is not convex in the winding: on the long-interval walk (seed 3, intervals
0.75, 0.40, 1.57, 0.76, 0.78 s) at 120 degrees the shorter way on the long interval
gives `J` 183.99, the other way round (`turns = -1`) 72.19 and once around S^3 the
other way (`turns = -2`) 109.91. The default takes the shorter step on every interval
and finds the optimum of that winding; these tests check that a given winding is
fitted as asked and to its own optimum, and that `search_turns` stops where no single
interval's turn lowers `J` (at the least `J` of every winding, on a walk where the
descent from the shorter way alone stops above it). (Gradients through turned fits:
`test_minimal_solvers.py`; `pieces=4` started turned: `test_pieces.py`; turns in the
eager fit's windows: `test_newton.py`.)
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import quatjax as qj
from quatjax import splines as qs
from quatjax.splines import _minimal as m
from quatjax.splines import _turns as search_module
from quatjax.splines._curve import unflip

from .test_riemannian_cubic import _start, riemannian_cubic
from .test_splines import walk

TIMES, KEYS = walk(6, 120, seed=3)  # the long interval is interval 2
LONG = 2


def _turns(k, size=5, at=LONG):
    turns = np.zeros(size)
    turns[at] = k
    return turns


def _path(curve, i, samples=4001):
    """The curve's quaternions on interval `i`, made sign-continuous, and their arc on S^3."""
    t = np.linspace(curve.times[i], curve.times[i + 1], samples)
    q = np.asarray(curve(t))
    for j in range(1, samples):  # sign-continuous from the interval's first sample
        if q[j] @ q[j - 1] < 0:
            q[j] = -q[j]
    arc = np.sum(np.arccos(np.clip(np.sum(q[1:] * q[:-1], -1), -1.0, 1.0)))
    return q, arc


@pytest.mark.parametrize("k", [-2, -1])
def test_turns_take_the_way_round_asked(k):
    curve = qs.fit_minimal_acceleration(TIMES, KEYS, turns=_turns(k))
    assert curve.result == optx.RESULTS.successful
    # the keys are interpolated, the curve C2 at every key, natural at its ends
    np.testing.assert_allclose(qj.distance(curve(TIMES), KEYS), 0.0, atol=1e-12)
    t = np.linspace(TIMES[0], TIMES[-1], 4001)
    amax = np.abs(np.asarray(curve.angular_acceleration(t))).max()
    inner = TIMES[1:-1]
    for f in (curve.angular_velocity, curve.angular_acceleration):
        jump = np.abs(np.asarray(f(inner + 1e-9)) - np.asarray(f(inner - 1e-9))).max()
        assert jump < 1e-6 * amax, (f.__name__, jump, amax)
    np.testing.assert_allclose(curve.angular_acceleration(TIMES[[0, -1]]), 0.0, atol=1e-8 * amax)
    # the chart's step on the interval is the shorter one turned by 2 pi k along it
    d = np.asarray(m._key_deltas(unflip(jnp.asarray(KEYS))))[LONG]
    theta = np.linalg.norm(d)
    c = np.asarray(curve.coefficients[LONG])  # r(u) in the power basis
    np.testing.assert_allclose(c.sum(0) - c[0], d * (1 + 2 * np.pi * k / theta), atol=1e-12)
    # the path: an odd turn ends on the other sign of the key (the same rotation); on
    # S^3 it is at least as long as its step, |theta + 2 pi k| / 2
    q, arc = _path(curve, LONG)
    ends = np.sign(q[-1] @ np.asarray(curve.keys[LONG + 1]))
    np.testing.assert_allclose(qj.distance(q[-1], KEYS[LONG + 1]), 0.0, atol=1e-12)
    assert ends == 1.0  # the curve's own keys carry the turned signs
    key_signs = np.sign(np.sum(np.asarray(curve.keys) * np.asarray(unflip(jnp.asarray(KEYS))), -1))
    assert key_signs[LONG + 1] * key_signs[LONG] == (-1.0) ** k
    assert arc > 0.999 * abs(theta + 2 * np.pi * k) / 2, (arc, theta)
    # the other intervals the shorter way
    for i in (0, 1, 3, 4):
        assert _path(curve, i)[1] < np.pi / 2


def test_turning_the_other_way_reaches_its_optimum():
    """On the long interval the other way round (`turns = -1`) lowers `J` from 183.99 to
    72.19 at 120-degree steps, one chart within its bound of that winding's optimum (the
    Riemannian cubic by shooting, started from the fit; its chart's rotation vector
    stays below `pi - theta / 2` there). Measured: 1.0e-6 above it."""
    plain = qs.fit_minimal_acceleration(TIMES, KEYS)
    curve = qs.fit_minimal_acceleration(TIMES, KEYS, turns=_turns(-1))
    _, left, j_true = riemannian_cubic(TIMES, curve.keys, _start(curve, TIMES))
    assert left < 1e-12, left
    j_fit = float(qs.energy(curve, order=32))
    assert -1e-12 < (j_fit - j_true) / j_true < 5e-6, (j_fit, j_true)
    assert j_fit < 0.4 * float(qs.energy(plain, order=32))


def test_turns_are_data_under_vmap_and_jit():
    rng = np.random.default_rng(4)
    keys = np.asarray(qj.multiply(KEYS, qj.from_rotvec(0.05 * rng.normal(size=(2, 6, 3)))))
    turns = np.stack([_turns(-1), _turns(-2, at=3)])
    eager = [
        qs.fit_minimal_acceleration(TIMES, k, turns=t) for k, t in zip(keys, turns, strict=True)
    ]
    fit = lambda k, t: qs.fit_minimal_acceleration(TIMES, k, turns=t)  # noqa: E731
    batched = eqx.filter_vmap(fit)(keys, turns)
    # Members share their Hessian evaluations (`_newton._any_member`), so their iterates
    # differ from the single fits' and they agree to the solver's tolerance (1e-8), not
    # to rounding: measured 1.9e-9 of the largest coefficient with the default's chord
    # steps kept while the gradient halves (`reuse=0.5`; within 1e-9 absolute with 0.1).
    for i, c in enumerate(eager):
        scale = float(np.abs(c.coefficients).max())
        np.testing.assert_allclose(
            batched.coefficients[i], c.coefficients, rtol=0, atol=1e-8 * scale
        )
    jitted = eqx.filter_jit(fit)(keys[0], turns[0])
    np.testing.assert_allclose(jitted.coefficients, eager[0].coefficients, rtol=0, atol=1e-9)
    # no turns and zero turns: one curve
    zero = qs.fit_minimal_acceleration(TIMES, KEYS, turns=np.zeros(5))
    np.testing.assert_array_equal(
        zero.coefficients, qs.fit_minimal_acceleration(TIMES, KEYS).coefficients
    )


def test_turns_in_float32():
    c64 = qs.fit_minimal_acceleration(TIMES, KEYS, turns=_turns(-1))
    t32, k32 = TIMES.astype(np.float32), KEYS.astype(np.float32)
    c32 = qs.fit_minimal_acceleration(t32, k32, turns=_turns(-1).astype(np.int32))
    assert c32.coefficients.dtype == jnp.float32
    np.testing.assert_allclose(qj.distance(c32(t32), k32), 0.0, atol=1e-5)
    j64, j32 = float(qs.energy(c64)), float(qs.energy(c32))
    assert abs(j32 - j64) < 1e-4 * j64, (j32, j64)


def test_bad_turns():
    with pytest.raises(ValueError, match=r"`turns` must have shape \(5,\), one entry per key"):
        qs.fit_minimal_acceleration(TIMES, KEYS, turns=np.zeros(6))
    with pytest.raises(ValueError, match="`turns` must be an array of numbers"):
        qs.fit_minimal_acceleration(TIMES, KEYS, turns="around")
    for value, shown in [(1, "1.0"), (0.5, "0.5"), (np.nan, "nan")]:
        with pytest.raises(Exception, match=rf"`turns` must hold .*turns\[2\] = {shown} on"):
            qs.fit_minimal_acceleration(TIMES, KEYS, turns=_turns(value))
    # a turn needs a key step whose axis it takes
    keys = KEYS.copy()
    keys[3] = keys[2]
    with pytest.raises(Exception, match=r"turns\[2\] = -1.0 on the step of \S+ rad from key 2"):
        qs.fit_minimal_acceleration(TIMES, keys, turns=_turns(-1))
    qs.fit_minimal_acceleration(TIMES, keys)  # unturned, a repeated key is fine
    # inside a jit: equinox's error, with the plain message
    fit = eqx.filter_jit(lambda t: qs.fit_minimal_acceleration(TIMES, KEYS, turns=t))
    with pytest.raises(Exception, match=r"`turns` must hold integers in \{-2, -1, 0\}"):
        fit(_turns(3.0))


def test_search_turns_finds_a_winding_no_single_turn_improves():
    turns, curve = qs.search_turns(TIMES, KEYS)
    np.testing.assert_array_equal(turns, _turns(-1))  # measured: J 183.99 -> 72.19
    assert curve.result == optx.RESULTS.successful
    alone = qs.fit_minimal_acceleration(TIMES, KEYS, turns=turns)
    np.testing.assert_allclose(curve.coefficients, alone.coefficients, rtol=0, atol=1e-12)
    j = float(qs.energy(curve))
    assert j < 0.4 * float(qs.energy(qs.fit_minimal_acceleration(TIMES, KEYS)))
    # where it stopped, no interval turned alone lowers J (checked fit by fit)
    for i in range(5):
        for w in (-2, -1, 0):
            if w != turns[i]:
                other = np.asarray(turns).copy()
                other[i] = w
                c = qs.fit_minimal_acceleration(TIMES, KEYS, turns=other, throw=False)
                if c.result == optx.RESULTS.successful:
                    assert float(qs.energy(c)) > j * (1 - 1e-6), (i, w)
    # around S^3 only: the keys' signs kept
    turns, curve = qs.search_turns(TIMES, KEYS, ways=(-2,))
    assert set(np.asarray(turns).tolist()) <= {0.0, -2.0}
    np.testing.assert_array_equal(curve.keys, unflip(jnp.asarray(KEYS)))


def test_search_turns_warns_once_of_the_curve_it_returns():
    """On the 150-degree long-interval walk the shorter way's fit spins around in one
    chart (it warns alone: `test_pieces.py`), and the search's fits do not warn; the
    winding it finds (the long interval once around S^3, measured J 124.50) spins
    around too, chart angle ~5 rad, so it warns of that curve, once, at its caller."""
    times, keys = walk(6, 150, seed=3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        turns, curve = qs.search_turns(times, keys)
    np.testing.assert_array_equal(turns, _turns(-2))
    angles = np.asarray(curve.chart_angles())
    assert angles.argmax() == LONG and angles[LONG] > 4.5, angles
    assert len(caught) == 1 and caught[0].filename == __file__, caught
    assert f"turns {angles[LONG]:.3g} rad" in str(caught[0].message)


def test_search_turns_from_both_starts_reaches_the_least_j_of_every_winding():
    """On the 150-degree walk of 6 keys (seed 0) the descent from the shorter way stops at
    one interval turned (J 199.59, measured), where four intervals turned the other way
    round together give the least J of all 3^5 windings (82.33); the descent from every
    interval turned reaches it (`_turns` module docstring: 16 of 16 such walks), and so
    does `method="exhaustive"`, against the windings enumerated and fitted here."""
    times, keys = walk(6, 150, seed=0)
    turns, curve = qs.search_turns(times, keys)
    j = float(qs.energy(curve))
    shorter, alone = qs.search_turns(times, keys, starts=("shorter",))
    assert float(qs.energy(alone)) > 2.0 * j
    np.testing.assert_array_equal(np.asarray(shorter) != 0, [False, True, False, False, False])
    other, _ = qs.search_turns(times, keys, starts=("other",))  # that descent is the one
    np.testing.assert_array_equal(other, turns)
    # every winding, fitted as the search's trials are (10 key sets, 32 steps: its program)
    windings = np.array(np.meshgrid(*[[0.0, -1.0, -2.0]] * 5, indexing="ij")).reshape(5, -1).T
    trial = eqx.filter_vmap(
        lambda k: qs.fit_minimal_acceleration(times, keys, turns=k, throw=False, max_steps=32)
    )
    energies = []
    for lo in range(0, len(windings), 10):
        batch = windings[lo : lo + 10]
        batch = np.concatenate([batch, np.repeat(batch[-1:], 10 - len(batch), axis=0)])
        curves = trial(jnp.asarray(batch))
        e = np.asarray(eqx.filter_vmap(qs.energy)(curves))
        energies.append(np.where(curves.result == optx.RESULTS.successful, e, np.inf))
    energies = np.concatenate(energies)[: len(windings)]
    assert j <= energies.min() * (1 + 1e-12), (j, energies.min())
    np.testing.assert_array_equal(turns, windings[np.argmin(energies)])
    # the exhaustive search fits the same windings (in its own batches): the same least J
    found, best = qs.search_turns(times, keys, method="exhaustive")
    np.testing.assert_array_equal(found, windings[np.argmin(energies)])
    assert best.result == optx.RESULTS.successful
    np.testing.assert_allclose(float(qs.energy(best)), energies.min(), rtol=1e-10)
    # ... with its own count of windings: at most `max_windings` of them
    with pytest.raises(ValueError, match=r"would fit 243 windings \(3 ways on each of 5"):
        qs.search_turns(times, keys, method="exhaustive", max_windings=242)


def test_search_turns_keeps_the_shorter_way_where_it_is_least():
    """A walk on which no single interval turned lowers J (60 degrees, seed 1), and two
    keys, where J is zero every way round: the default fit, as with `max_rounds=0`
    anywhere."""
    times, keys = walk(6, 60, seed=1)
    turns, curve = qs.search_turns(times, keys)
    np.testing.assert_array_equal(turns, np.zeros(5))
    plain = qs.fit_minimal_acceleration(times, keys)
    np.testing.assert_array_equal(curve.coefficients, plain.coefficients)
    # two keys: J is zero (to rounding, 1.8e-28 and 8.6e-29 measured) every way round,
    # and a change must lower it by more than its rounding: the shorter way stays
    times, keys = walk(2, 150, seed=0)
    for kwargs in ({}, {"method": "exhaustive", "ways": (-1,)}):
        turns, curve = qs.search_turns(times, keys, **kwargs)
        np.testing.assert_array_equal(turns, np.zeros(1))
        np.testing.assert_array_equal(
            curve.coefficients, qs.fit_minimal_acceleration(times, keys).coefficients
        )
    turns, curve = qs.search_turns(TIMES, KEYS, max_rounds=0)
    np.testing.assert_array_equal(turns, np.zeros(5))
    np.testing.assert_array_equal(
        curve.coefficients, qs.fit_minimal_acceleration(TIMES, KEYS).coefficients
    )


def test_bad_search(monkeypatch):
    with pytest.raises(ValueError, match=r"`ways` must be distinct turns from \{-2, -1\}"):
        qs.search_turns(TIMES, KEYS, ways=(1,))
    for ways in ((), (-1, -1), (0,)):
        with pytest.raises(ValueError, match="`ways` must be"):
            qs.search_turns(TIMES, KEYS, ways=ways)
    with pytest.raises(ValueError, match="chooses `turns`"):
        qs.search_turns(TIMES, KEYS, turns=np.zeros(5))
    with pytest.raises(ValueError, match="chooses `turns`"):
        qs.search_turns(TIMES, KEYS, throw=False)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="`max_rounds` must be"):
            qs.search_turns(TIMES, KEYS, max_rounds=bad)
        with pytest.raises(ValueError, match="`trial_steps` must be"):
            qs.search_turns(TIMES, KEYS, trial_steps=bad if bad != 1.5 else 0)
    for starts in ((), ("longer",), "shortest"):
        with pytest.raises(ValueError, match="`starts` must be a non-empty subset"):
            qs.search_turns(TIMES, KEYS, starts=starts)
    with pytest.raises(ValueError, match="`ways` needs -1"):
        qs.search_turns(TIMES, KEYS, starts=("other",), ways=(-2,))
    with pytest.raises(ValueError, match=r"`rtol` must be a number in \[0, 1\)"):
        qs.search_turns(TIMES, KEYS, rtol=1.0)
    with pytest.raises(ValueError, match='`method` must be "descent" or "exhaustive"'):
        qs.search_turns(TIMES, KEYS, method="greedy")
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="`max_windings` must be a positive integer"):
            qs.search_turns(TIMES, KEYS, method="exhaustive", max_windings=bad)
    with pytest.raises(ValueError, match="runs eagerly"):
        jax.jit(lambda k: qs.search_turns(TIMES, k)[0])(KEYS)

    # too many windings: raised before any fit, but where the fit refuses the keys (its
    # error first)
    def no_fit(*args, **kwargs):
        raise AssertionError("a fit ran")

    with monkeypatch.context() as patch:
        patch.setattr(search_module, "fit_minimal_acceleration", no_fit)
        with pytest.raises(ValueError, match=r"would fit 243 windings \(3 ways on each of 5"):
            qs.search_turns(TIMES, KEYS, method="exhaustive", max_windings=242)
    nan_keys = np.array(KEYS)
    nan_keys[2, 1] = np.nan
    with pytest.raises(Exception, match=r"`keys` must be finite \(no NaN\)"):
        qs.search_turns(TIMES, nan_keys, method="exhaustive", max_windings=1)
    with pytest.raises(ValueError, match="same length"):  # the fit's own checks
        qs.search_turns(TIMES[:3], KEYS)
