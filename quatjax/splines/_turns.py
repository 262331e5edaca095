"""A search over the ways round of the minimal-acceleration fit (`search_turns`).

`J` is not convex in the way the curve goes round between keys, and
`fit_minimal_acceleration` finds the optimum of the winding it starts from
(`turns`). This module looks for a winding of lower `J`, one interval at a time:

    from every interval the shorter way, and again from every interval the other way
    round:
        repeat: fit every winding that differs from the current one on one interval
                (all of them at once, one vmapped fit), and keep the least J,
        until no such change lowers J;
    keep the least J of the two descents.

A greedy descent over a discrete choice: its result is a winding that no single
interval's turn improves, not the least `J` over all windings (turns that pay only
together can be missed). Each round is one vmapped fit of `(n - 1) len(ways)` key sets
of `n` keys (the turns are data: one compiled program for every round), so a round
costs `O(n^2)` segments: meant for tens to a few hundred keys. For few keys,
`method="exhaustive"` fits every winding instead (`3^(n-1)` with both ways, in vmapped
batches) and returns the least `J` over all of them.

The second start. At large steps the other way round is about as long as the shorter
one (`2 pi - |d|` against `|d|`) but spins the other way, so that which intervals to
turn is much like choosing a sign per interval so that the rates vary least; from the
shorter way, a descent stops where several intervals would pay only when turned
together. Measured against every one of the `3^(n-1)` windings (one chart each, the
fits converged in 64 steps), on random walks (`tests/test_splines.walk`, seeds 0-3) at
90, 120, 150 and 175 degrees: of 6 keys, the descent from the shorter way alone reached
the least `J` on 13 of the 16 (the others 1.25x, 1.28x and 2.42x of it), from both
starts on all 16; of 8 keys, on 9 and 13 of 16 (the three left 1.11-1.13x of it). The
second descent takes as long again or longer (it has more intervals to turn back):
searches after the first (compiling) one took 0.2-1.2 s against 0.1-0.6 s on those 6
and 8 keys, and 4.9 against 1.5 s on 20 keys at 90 degrees (seed 1), where it found a
winding of ten turns and `J` 218.23 against three turns and 230.49. Tried and not
kept: moves that also toggle runs of two and three intervals between the shorter way
and the other way round (~2x the trials a round): on the 8-key walks the least `J` on 14
of the 16 against 13 (three more found, two lost on other descents).
"""

from __future__ import annotations

import warnings
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from ._curve import check_times_keys, energy
from ._minimal import (
    _SPINS,
    TURNS,
    MinimalAcceleration,
    _turns_valid,
    _warn_if_spinning,
    fit_minimal_acceleration,
)

# windings per vmapped fit of `search_turns(method="exhaustive")`
_EXHAUSTIVE_BATCH = 729


def search_turns(
    times: ArrayLike,
    keys: ArrayLike,
    *,
    ways: tuple[int, ...] = (-1, -2),
    starts: tuple[str, ...] = ("shorter", "other"),
    max_rounds: int | None = None,
    rtol: float = 1e-6,
    trial_steps: int = 32,
    method: str = "descent",
    max_windings: int = 3**8,
    **fit_kwargs: Any,
) -> tuple[Float[Array, " n-1"], MinimalAcceleration]:
    """Search the ways round (`fit_minimal_acceleration`'s `turns`) for lower `J`.

    By default (`method="descent"`), greedy descents (module docstring), from every
    interval the shorter way (the default fit) and from every interval turned the other
    way round (`turns = -1`): each round fits, in one vmapped call, every winding that
    differs from the current one on one interval (its other ways of the shorter one and
    `ways`), and keeps the one of least `J` (`energy` of the fit) where it is lower by
    more than `rtol` relative; a descent stops when none is, and the least `J` of the
    descents is returned.
    Intervals whose key step is below 0.1 rad stay the shorter way.

    The result no single interval's turn improves; it is not always the least `J` over
    all windings, which are `3^(n-1)`. A round fits `(n - 1) len(ways)` key sets of `n`
    keys: meant for tens to a few hundred keys. It runs eagerly (its rounds are a
    Python loop on the fits' energies).

    With `method="exhaustive"`, every winding is fitted (each turnable interval the
    shorter way or one of `ways`: `(1 + len(ways))^m` windings for `m` turnable
    intervals, in vmapped fits of at most 729 windings, one compiled program), and the
    least `J` of the converged fits is returned: the least `J` over all windings, for
    few keys (`max_windings` bounds the count). A winding whose trial does not converge
    in `trial_steps` is not a candidate, and a vmapped chunk of trials runs as many
    steps as its slowest member, so the hard windings set the cost: on a 2-core CPU,
    the 243 windings of 6 keys took 1.8-2.6 s after a first call that compiles (33 s),
    the 2187 of 8 keys 18-23 s (16 random walks at 90-175 degrees, where the descent
    took 0.9-3.0 s and missed the least `J` on three, by 1.11-1.13x).

    **Arguments:**

    - `times`, `keys`: as for `fit_minimal_acceleration`.
    - `ways`: the turns to try, a non-empty subset of `{-2, -1}` (`-1` the other way
      round, `-2` once around S^3; `(-2,)` keeps the keys' signs, and so searches from
      the shorter way alone).
    - `starts`: the windings to descend from, a non-empty subset of `("shorter",
      "other")` (every interval the shorter way, every interval turned the other way
      round; with -1 in `ways` only); `("shorter",)` takes a third to a half of the time.
    - `max_rounds`: at most this many changes in each descent (`None`: until none lowers
      `J`; `0`: the default fit).
    - `rtol`: the least relative decrease of `J` that a change must bring (with
      `method="exhaustive"`, that a winding must bring against the shorter way), and
      more than `J`'s rounding (where `J` is near zero, as for two keys).
    - `trial_steps`: the solver's step limit in the trials (a vmapped fit runs as many
      steps as its slowest member; a trial that has not converged is not kept).
    - `method`: `"descent"` (the greedy descents) or `"exhaustive"` (every winding;
      `starts` and `max_rounds` serve the descent only).
    - `max_windings`: the most windings `method="exhaustive"` fits; more raise a
      `ValueError` before any fit (the default, `3^8`, is every winding of 9 keys with
      both `ways`).
    - `**fit_kwargs`: passed to every fit (`start_velocity`, `end_velocity`, `solver`,
      `max_steps`, `pieces`); the search fits with `throw=False` (bad input still
      raises) and keeps converged fits only (an unsolved default fit is no bound).

    **Returns:** `(turns, curve)`: the winding found `(n - 1,)` and its fit.
    """
    if "turns" in fit_kwargs or "throw" in fit_kwargs:
        raise ValueError("`search_turns` chooses `turns` and fits with `throw=False` itself.")
    ways = tuple(ways)
    if not ways or any(w not in TURNS or w == 0 for w in ways) or len(set(ways)) != len(ways):
        raise ValueError(f"`ways` must be distinct turns from {{-2, -1}}, got {ways}.")
    starts = tuple(starts) if isinstance(starts, (tuple, list)) else (starts,)
    if not starts or any(x not in ("shorter", "other") for x in starts):
        raise ValueError(
            f'`starts` must be a non-empty subset of ("shorter", "other"), got {starts!r}.'
        )
    if starts == ("other",) and -1 not in ways:
        raise ValueError("`starts=('other',)` turns every interval the other way: `ways` needs -1.")
    if max_rounds is not None and (
        isinstance(max_rounds, bool) or not isinstance(max_rounds, int) or max_rounds < 0
    ):
        raise ValueError(
            f"`max_rounds` must be a non-negative integer or `None`, got {max_rounds!r}."
        )
    if isinstance(trial_steps, bool) or not isinstance(trial_steps, int) or trial_steps < 1:
        raise ValueError(f"`trial_steps` must be a positive integer, got {trial_steps!r}.")
    if not (isinstance(rtol, (int, float)) and 0.0 <= rtol < 1.0):
        raise ValueError(f"`rtol` must be a number in [0, 1), got {rtol!r}.")
    if method not in ("descent", "exhaustive"):
        raise ValueError(f'`method` must be "descent" or "exhaustive", got {method!r}.')
    if isinstance(max_windings, bool) or not isinstance(max_windings, int) or max_windings < 1:
        raise ValueError(f"`max_windings` must be a positive integer, got {max_windings!r}.")
    if any(isinstance(x, jax.core.Tracer) for x in (times, keys, *fit_kwargs.values())):
        raise ValueError("`search_turns` runs eagerly: call it outside `jit` and `vmap`.")

    def fit(turns, throw=True, **limit):
        kwargs = {**fit_kwargs, **limit}
        # the search's own fits do not warn of a curve that spins around
        # (`chart_angles`): the curve it returns does, once, below
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", _SPINS, RuntimeWarning)
            return fit_minimal_acceleration(times, keys, turns=turns, throw=throw, **kwargs)

    # the fit's own shape checks (its `ValueError`s), and its run-time checks' verdicts
    verdicts = []
    _, keys_in = check_times_keys(
        times, keys, check=lambda x, bad, message: verdicts.append(bool(bad)) or x
    )
    dtype = keys_in.dtype
    n = keys_in.shape[0]
    # the fit's own rule for which intervals a turn may wind (a key step of `TURN_STEP`)
    turnable = np.asarray(_turns_valid(keys_in, jnp.full((n - 1,), -1, dtype)))
    values = (0, *ways)  # an interval's ways: the shorter one and `ways`
    free = np.flatnonzero(turnable)
    count = len(values) ** len(free)
    # (before any fit; on keys or times the fit refuses, its error comes first)
    if method == "exhaustive" and count > max_windings and not any(verdicts):
        raise ValueError(
            f"`method='exhaustive'` would fit {count} windings ({len(values)} ways on "
            f"each of {len(free)} turnable intervals), more than `max_windings` = "
            f"{max_windings}: raise it, or use `method='descent'`."
        )
    curve = fit(None, throw=False)  # the shorter way: raises on bad input, as the fit does
    # Where J is at its rounding (two keys with natural ends, J = 0 every way round), a
    # change must lower it by more than that as well: ~eps sum_i (2 pi / h_i)^2 / h_i,
    # the rounding of the energy of rates up to 2 pi / h_i on each interval. (Without it
    # two keys at 150 degrees were turned the other way round for J 8.6e-29 against
    # 1.8e-28.) Far below `rtol` J wherever J is not near zero.
    h = np.diff(np.asarray(times, np.float64))  # (the keys' intervals, not pieces' knots)
    floor = 10.0 * np.finfo(dtype).eps * float(np.sum((2.0 * np.pi / h) ** 2 / h))

    def trial_fits(t):
        limit = {"max_steps": trial_steps}
        curves = eqx.filter_vmap(lambda k: fit(k, throw=False, **limit))(jnp.asarray(t))
        j = np.asarray(eqx.filter_vmap(energy)(curves))
        ok = np.asarray(curves.result == optx.RESULTS.successful) & np.isfinite(j)
        return np.where(ok, j, np.inf)

    def solved_energy(c):  # (an unsolved fit is no bound)
        return float(energy(c)) if bool(c.result == optx.RESULTS.successful) else np.inf

    def lowers(j, best):  # by more than `rtol` and J's rounding (an unsolved best gives way)
        return j < best * (1.0 - rtol) - floor

    def descend(turns, best):
        rounds = 0
        while max_rounds is None or rounds < max_rounds:
            # every winding one interval away (each interval's other ways: of the shorter
            # way and `ways`); an interval that cannot turn keeps its way
            trials = np.repeat(turns[None], len(ways) * (n - 1), axis=0)
            for i in range(n - 1):
                others = [w for w in values if w != turns[i]][: len(ways)]
                for j, w in enumerate(others):
                    trials[i + j * (n - 1), i] = w if turnable[i] else turns[i]
            j_trials = trial_fits(trials)
            j_trials = np.where(np.any(trials != turns[None], axis=1), j_trials, np.inf)
            pick = int(np.argmin(j_trials))
            if not lowers(j_trials[pick], best):
                break
            turns, best = trials[pick], float(j_trials[pick])
            rounds += 1
        return turns, best

    zero = np.zeros((n - 1,), dtype)
    found = []
    if method == "exhaustive":
        windings = np.zeros((count, n - 1), dtype)
        if len(free):  # every combination, the shorter way (all zeros) first
            grid = np.meshgrid(*[np.asarray(values, dtype)] * len(free), indexing="ij")
            windings[:, free] = np.stack(grid, axis=-1).reshape(count, len(free))
        size = min(count, _EXHAUSTIVE_BATCH)  # (one program: the last batch padded)
        energies = []
        for lo in range(0, count, size):
            part = windings[lo : lo + size]
            part = np.concatenate([part, np.repeat(part[-1:], size - len(part), axis=0)])
            energies.append(trial_fits(part)[: min(size, count - lo)])
        energies = np.concatenate(energies)
        energies[0] = min(energies[0], solved_energy(curve))  # the default fit's own
        pick = int(np.argmin(energies))  # (a tie: the first, the shorter way's)
        found = [(windings[0], energies[0]), (windings[pick], energies[pick])]
    else:
        if "shorter" in starts or max_rounds == 0:
            found.append(descend(zero, solved_energy(curve)))
        if "other" in starts and -1 in ways and max_rounds != 0 and np.any(turnable):
            other = np.where(turnable, -1.0, 0.0).astype(dtype)
            # (the default fit's program: the turns are data)
            found.append(descend(other, solved_energy(fit(other, throw=False))))
        if not found:  # only ("other",), where no interval can turn: the default fit
            found.append((zero, np.inf))
    # the first found (the shorter way's, where it was searched) unless another is lower
    # by the same margin as a change
    turns, best = found[0]
    for other_turns, j in found[1:]:
        if lowers(j, best):
            turns, best = other_turns, j
    if np.any(turns != 0):
        curve = fit(turns, throw=False)
    if fit_kwargs.get("pieces", 1) == 1:
        _warn_if_spinning(curve)
    return jnp.asarray(turns), curve
