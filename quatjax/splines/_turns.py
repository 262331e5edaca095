"""A search over the ways round of the minimal-acceleration fit (`search_turns`).

`J` is not convex in the way the curve goes round between keys, and
`fit_minimal_acceleration` finds the optimum of the winding it starts from
(`turns`). This module looks for a winding of lower `J`, one interval at a time:

    repeat: fit every winding that differs from the current one on one interval
            (all of them at once, one vmapped fit), and keep the least J,
    until no such change lowers J.

A greedy descent over a discrete choice: its result is a winding that no single
interval's turn improves, not the least `J` over all windings (turns that pay only
together are missed). Each round is one vmapped fit of `(n - 1) len(ways)` key sets of
`n` keys (the turns are data: one compiled program for every round), so a round costs
`O(n^2)` segments: meant for tens to a few hundred keys.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from ._curve import energy
from ._minimal import TURNS, MinimalAcceleration, _turns_valid, fit_minimal_acceleration


def search_turns(
    times: ArrayLike,
    keys: ArrayLike,
    *,
    ways: tuple[int, ...] = (-1, -2),
    max_rounds: int | None = None,
    rtol: float = 1e-6,
    trial_steps: int = 32,
    **fit_kwargs: Any,
) -> tuple[Float[Array, " n-1"], MinimalAcceleration]:
    """Search the ways round (`fit_minimal_acceleration`'s `turns`) for lower `J`.

    Greedy descent from every interval the shorter way (the default fit): each round
    fits, in one vmapped call, every winding that differs from the current one on one
    interval by one of `ways`, and keeps the one of least `J` (`energy` of the fit)
    where it is lower by more than `rtol` relative; it stops when none is. Intervals
    whose key step is below 0.1 rad stay the shorter way.

    The result no single interval's turn improves; it is not the least `J` over all
    windings, which are `3^(n-1)`. A round fits `(n - 1) len(ways)` key sets of `n`
    keys: meant for tens to a few hundred keys. It runs eagerly (its rounds are a
    Python loop on the fits' energies).

    **Arguments:**

    - `times`, `keys`: as for `fit_minimal_acceleration`.
    - `ways`: the turns to try, a non-empty subset of `{-2, -1}` (`-1` the other way
      round, `-2` once around S^3; `(-2,)` keeps the keys' signs).
    - `max_rounds`: at most this many changes (`None`: until none lowers `J`).
    - `rtol`: the least relative decrease of `J` that a change must bring.
    - `trial_steps`: the solver's step limit in the trials (a vmapped fit runs as many
      steps as its slowest member; a trial that has not converged is not kept).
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
    if any(isinstance(x, jax.core.Tracer) for x in (times, keys, *fit_kwargs.values())):
        raise ValueError("`search_turns` runs eagerly: call it outside `jit` and `vmap`.")

    def fit(turns, throw=True, **limit):
        kwargs = {**fit_kwargs, **limit}
        return fit_minimal_acceleration(times, keys, turns=turns, throw=throw, **kwargs)

    curve = fit(None, throw=False)  # the shorter way: raises on bad input, as the fit does
    dtype = curve.keys.dtype
    n = np.shape(times)[0]
    turns = np.zeros((n - 1,), dtype)
    solved = bool(curve.result == optx.RESULTS.successful)
    best = float(energy(curve)) if solved else np.inf
    # the fit's own rule for which intervals a turn may wind (a key step of `TURN_STEP`)
    turnable = np.asarray(_turns_valid(jnp.asarray(keys, dtype), jnp.full((n - 1,), -1, dtype)))

    def trial_fits(t):
        limit = {"max_steps": trial_steps}
        return eqx.filter_vmap(lambda k: fit(k, throw=False, **limit))(t)

    rounds = 0
    while max_rounds is None or rounds < max_rounds:
        # every winding one interval away; an interval that cannot turn keeps its way
        trials = np.repeat(turns[None], len(ways) * (n - 1), axis=0)
        for j, w in enumerate(ways):
            rows = np.arange(n - 1) + j * (n - 1)
            trials[rows, np.arange(n - 1)] = np.where(turnable, w, turns)
        curves = trial_fits(jnp.asarray(trials))
        j_trials = np.asarray(eqx.filter_vmap(energy)(curves))
        ok = np.asarray(curves.result == optx.RESULTS.successful) & np.isfinite(j_trials)
        ok &= np.any(trials != turns[None], axis=1)
        j_trials = np.where(ok, j_trials, np.inf)
        pick = int(np.argmin(j_trials))
        if not j_trials[pick] < best * (1.0 - rtol):
            break
        turns, best = trials[pick], float(j_trials[pick])
        rounds += 1
    if rounds:
        curve = fit(turns, throw=False)
    return jnp.asarray(turns), curve
