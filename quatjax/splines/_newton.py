"""A damped Newton minimiser for objectives with block-tridiagonal Hessians.

`BlockNewton` is an `optimistix.AbstractMinimiser`: Levenberg-Marquardt's trust
region (Moré 1978; the acceptance rule and constants of
`optimistix.ClassicalTrustRegion`, Gould et al. 2005) around the *exact* Newton
step `(H + lambda I) d = -g`, solved by block Thomas elimination in O(n b^3).

The objective supplies its own derivatives: `fn(y, args)` returns
`(f, (grad, (diag, lower, upper)))` with `y` and `grad` of shape `(n, b)` and
the Hessian's blocks `(n, b, b)` (`lower[0]` and `upper[-1]` zero), so each
step costs one evaluation of the objective with its derivatives and one banded
solve, and no Hessian-vector probing. Use it through `optimistix.minimise(fn,
BlockNewton(...), y0, args, has_aux=True)`.

Or `fn(y, args)` returns `(f, grad)` and the field `hessian(y, args)` the blocks:
then a step may keep the last Hessian and its factorisation (a chord step,
Kantorovich's simplified Newton method) while the gradient contracts fast, and
evaluates `hessian` only when it does not.
"""

from __future__ import annotations

import functools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ._banded import CondensedFactors, ThomasFactors, block_factor, block_solve, block_thomas


@jax.custom_batching.custom_vmap
def _any_member(flag: Bool[Array, ""]) -> Bool[Array, ""]:
    """`flag`; under `jax.vmap` with `flag` batched, one unbatched `any(flag)`."""
    return flag


@_any_member.def_vmap
def _any_member_rule(axis_size, in_batched, flag):
    # Under `jax.vmap` a `lax.cond` whose predicate differs between members runs both
    # branches for all of them: per-member chord steps saved nothing and only added
    # steps (1000 vmapped fits of 20 keys: 6.2-6.4 s, against 3.0 s with a Hessian at
    # every step). With one decision for the batch, the cond stays a real branch: a
    # Hessian when any member needs one, for all (6 steps with 2 Hessians, 2.3-2.6 s).
    del axis_size
    if in_batched[0]:
        return jnp.any(flag), False
    return flag, False


def block_matvec(blocks: tuple[Array, Array, Array], v: Array) -> Array:
    """`H v` for the block-tridiagonal `H` given by `(diag, lower, upper)`; `v` is `(n, b)`."""
    diag, lower, upper = blocks
    out = jnp.einsum("nij,nj->ni", diag, v)
    out = out.at[1:].add(jnp.einsum("nij,nj->ni", lower[1:], v[:-1]))
    return out.at[:-1].add(jnp.einsum("nij,nj->ni", upper[:-1], v[1:]))


def _step_model_change(grad: Array, step: Array, damping: Array, rhs=None) -> Array:
    """The quadratic model's change of `f`, `grad . step + step . H step / 2`, along a
    step solved from `(H + damping I) step = -grad`.

    Then `step . H step = -grad . step - damping |step|^2`, so the change is
    `(grad . step - damping |step|^2) / 2` without reading `H`: two products with
    the Hessian per step (memory-bound, ~3 ms each at 10^4 keys x 12 unknowns)
    saved. Exact up to the solve's rounding, for the kept factorisation of a chord
    step too (`H` the kept Hessian, `damping` the one it was factored with).
    """
    if rhs is None:  # the step solved for `rhs = grad`
        return 0.5 * (jnp.sum(grad * step) - damping * jnp.sum(step * step))
    # `step . H step = -step . rhs - damping |step|^2` for `(H + damping I) step = -rhs`
    return jnp.sum(grad * step) - 0.5 * (jnp.sum(step * rhs) + damping * jnp.sum(step * step))


def _relaxed(raw: Array, grad: Array, diff: Array, state, chord) -> tuple[Array, Array]:
    """Anderson's acceleration (depth 1) of a chord step: `(step, rhs)` with
    `(H + lambda I) step = -rhs` for the kept factorisation.

    With `f_k = raw` the chord step from the new point and `f_k-1 = state.raw` the one
    from the last, `dy = diff` the step taken between them and `df = f_k - f_k-1`, the
    step is `f_k - gamma (dy + df)`, `gamma = df . f_k / |df|^2` (Walker & Ni 2011,
    "Anderson acceleration for fixed-point iterations", SIAM J. Numer. Anal. 49), its
    right-hand side `grad - gamma (state.rhs + grad - state.grad)`. Only where `chord`
    (an accepted point, the factorisation kept) and after the first step; `|gamma|` at
    most 1/2, 0 where `df` is zero.
    """
    df = raw - state.raw
    dd = jnp.sum(df * df)
    gamma = jnp.where(dd > 0, jnp.sum(df * raw) / jnp.where(dd > 0, dd, 1.0), 0.0)
    gamma = jnp.where(chord & ~state.first_step, jnp.clip(gamma, -0.5, 0.5), 0.0)
    step = raw - gamma * (diff + df)
    return step, grad - gamma * (state.rhs + grad - state.grad)


class _State(eqx.Module):
    first_step: Bool[Array, ""]
    y_eval: Array
    f: Float[Array, ""]
    grad: Array
    hessian: tuple[Array, Array, Array]
    # block_factor of hessian + factor_damping I (chord steps); () without `hessian`
    factors: ThomasFactors | CondensedFactors | tuple[()]
    factor_damping: Float[Array, ""]
    damping: Float[Array, ""]
    predicted: Float[Array, ""]  # the model's change of f along y_eval - y
    terminate: Bool[Array, ""]
    result: optx.RESULTS
    num_accepted_steps: Int[Array, ""]
    fresh: Bool[Array, ""]  # evaluate the Hessian at the next point
    num_hessians: Int[Array, ""]
    at_floor: Bool[Array, ""]  # the last step's Newton decrease was within f's rounding
    # a step was rejected, or accepted though poorly predicted, since the damping was
    # last undamped
    cautious: Bool[Array, ""]
    careful: Bool[Array, ""]  # a step of this solve was rejected or poorly predicted
    # (`relax`) the last solve with the kept factorisation, `-(H + lambda I)^-1 grad`,
    # and the right-hand side `r` of the step taken, `(H + lambda I) step = -r`
    raw: Array
    rhs: Array


class BlockNewton(optx.AbstractMinimiser):
    """Damped Newton with a trust region, for block-tridiagonal Hessians.

    **Arguments:**

    - `rtol`, `atol`: stop when an accepted step and the change of `f` are both
      below `atol + rtol * |.|` (optimistix's Cauchy criterion, max norm), or when
      the next Newton step and the change it predicts are (the Newton decrement
      test, while the damping is at most `initial_damping`), which saves the
      evaluation that would confirm it: 4 evaluations instead of 5 on the spline
      energy at 10-60 degree steps. The solution returned then includes that last
      step. (Tried and rejected: stopping chord steps on the a-posteriori bound
      `theta / (1 - theta) |step|` of a contraction, `theta` the ratio of successive
      chord steps (Hairer & Wanner, Solving ODEs II, IV.8): 106 instead of 116 steps
      over the 12 walks of the fit's default solver and within the tolerance, but
      with the unknowns 3.6e-9 instead of 5e-10 from a 1e-13 solve (the solver's
      units) and a clamped 100-degree walk's coefficients 7e-8 instead of 4e-10, for
      one evaluation in seven at 60 degrees; with the gradient's contraction as
      `theta`, fits stopped up to 4e-7 from the limit.) Third, a solve whose `f`
      has reached its rounding stops: when two accepted Newton steps in a row, each
      undamped and on a Hessian evaluated at its point, predict a decrease below
      `eps |f|`. That is where ill-conditioned problems stall, the step along a
      nearly flat direction above the tolerance while `f` no longer changes; their
      unknowns are then determined only as well as that direction allows. Measured
      on the spline energy: of 30 key sets with large steps beside intervals up to
      30x longer, the 2 that had run all 256 steps stopped after 247 and 63 (J of two
      other such sets within 1e-11 of 1000-step solves); the fit's 12 walks took the
      same 113 steps; walks of 10 and 100 keys ended within 2.3e-10 of a 1e-13
      Newton solve (4e-11 without the test), uneven ones within 7e-9 (5e-9). With
      the bound at `100 eps |f|` they ended up to 3e-10 (3e-7) from it, and with
      that bound after one such step instead of two, 2.7e-8 (1.3e-6).
    - `initial_damping`: `lambda` of the first step.
    - `decrease`, `increase`: `lambda` is divided by `decrease` after a step that
      the quadratic model predicted well (actual over predicted change > 0.99)
      and multiplied by `increase` after a rejected one (ratio < 0.01); kept
      otherwise. The defaults (1e-4, 100, 10) took 134 steps over 15 walks of
      10-300 keys with 10-175 degree steps; (1e-3, 3.5, 4), the constants of
      `optimistix.ClassicalTrustRegion`, 176: with the exact Hessian a well
      predicted step means the damping only slows convergence. After a rejected
      step, and until an accepted one brings `lambda` back to `initial_damping`,
      the damping follows Nielsen's rule instead, `lambda max(1/3, 1 - (2 rho -
      1)^3)` with `rho` the ratio of actual to predicted change (Nielsen 1999,
      "Damping parameter in Marquardt's method", IMM-REP-1999-05; Madsen, Nielsen
      & Tingleff 2004, "Methods for non-linear least squares problems", eq. 3.13):
      where the model fails along a nearly flat direction, dividing by `decrease`
      after each good step had sent the next step far out, to be rejected, over and
      over. Measured on the spline energy with intervals `10^U(-s, 0)` (against the
      rule without it; steps in all, 256 at most): 1000 keys at 150 degrees, `s =
      1.5`, 3 of 3 sets converged in 453-941 steps against 0 of 3 in 1000; 100 keys
      (6 sets) at 120 degrees, `s = 1.5`, 402 steps against 782 (0 against 1 out of
      steps), at 60 degrees, `s = 2`, 2 against 5 out of steps; 20 keys (20 sets) at
      175 degrees, `s = 1`, 634 against 896 steps, at 150 and 90 degrees, `s = 1`
      and `1.5`, 512 and 520 against 575 and 589, and out of steps at `s = 2`, 90
      degrees, 3 against 15, at 150 degrees 18 against 20, at 60 degrees, `s = 2.5`,
      15 against 19; at 30 degrees, `s = 2`, 477 against 415 (the one case that took
      more); walks of 10-1000 keys at 10-175 degrees (even intervals) 166 against
      188 steps, the same at 10-60 degrees, where no step is rejected, and 20 keys
      at 120 degrees the same 125. Such large steps beside intervals 100x longer
      remain out of reach (see the README's Status). An accepted step that the model
      predicted poorly (`rho < 1/4`, a tie aside) starts that mode too: with the
      damping kept for `0.01 < rho < 0.99`, a solve crept along a nearly flat valley,
      each step predicted ~30x too well. Measured on random rotations (steps up to 180
      degrees) at intervals `exp(U(0, ln s))`: 5, 20 and 100 keys at `s` = 1, 3, 10
      and 30 (10 sets each), 2284 steps against 2498, the one set out of its 256 steps
      (20 keys, `s = 30`; 978 to converge) converged in 48, one set took one more;
      12 keys at `s` = 30 and 100 (40 sets each), 8338 against 8436, three sets
      faster (104, 73, 102 steps down to 43, 60, 78) and none slower; the 12 walks and
      the 1000 x 20 batch step for step the same (no such step).
    - `rounding`: a step whose predicted and actual changes of `f` are both
      within `rounding * eps * |f|` is accepted. Near the optimum the actual
      change is rounding noise, as often up as down; the classical rule rejects
      the ups and grows the damping, so a solve spent its last steps rejecting
      (measured with optimistix's Levenberg-Marquardt on the spline energy: 5 of
      11 steps at 30-degree steps; at 175 degrees and 1000 keys it never met the
      tolerance in 256 steps).
    - `hessian`: optionally a function `(y, args) -> (diag, lower, upper)`; then
      `fn` returns `(f, grad)` only. A step then keeps the last Hessian and its
      factorisation (a chord step: one gradient and two block sweeps) after the
      first step and while each accepted step shrinks the gradient's norm by at
      least `reuse`; otherwise, and after a rejected step, `hessian` is evaluated
      anew. Under `jax.vmap`, where a branch taken by some members costs every
      member, the members decide together: all evaluate it when any needs it.
      `stats["num_hessians"]` counts the evaluations.
    - `reuse`: the contraction that keeps the Hessian (0: never keep it). On the
      spline energy at 1000 keys a Hessian costs ~5x a gradient; 0.1 took 116
      steps with 58 Hessians over the 12 walks of the fit's default solver
      (0.05: 113 / 62, 0.2: 135 / 64, Newton throughout: 91 / 91), 46 Hessians
      once rejected steps stopped evaluating one. Those were plain chord steps; with
      `careful` and `relax` (the fit's default solver), whose later Hessians cost ~2x
      the first and whose chord steps converge faster, the fit takes 0.5. Measured
      against 0.1 (walks of 100-10^4 keys at unit intervals, jitted fits, medians of 7
      alternating rounds in one process): 150 and 175 degrees at 100 keys 0.67x and
      0.74x the time (7 steps with 2 Hessians against 12 with 1; 20 / 10 against 20 /
      7), at 1000 keys 0.70x and 0.65x (7 / 3 against 15 / 1; 21 / 11 against 30 / 6),
      10^4 keys at 150 degrees 0.81x; 90 degrees the same steps. A vmapped batch of
      1000 sets of 20 uniformly random rotations 0.77x (5.5 steps with 3.1 Hessians
      per member against 7.8 with 1.8; 9 rounds), the 60-degree walks' batch the same
      5 steps with 1 Hessian. Over the regimes (0.3 in brackets): the 12 walks of
      10-1000 keys at 10-175 degrees 99 steps with 36 Hessians against 123 / 23 (106 /
      27); 30 walks of 6 and 20 keys at 5-150 degrees at intervals `10^U(-2, 0)`, all
      converged, 637 / 387 against 774 / 352 (689 / 361), one at another stationary
      point (J 0.03% lower); 12 sets of 12 random rotations at intervals `exp(U(0, ln
      100))` and 20 20-key walks of 150 degrees at `10^U(-2, 0)`, 2098 / 1429 against
      2361 / 1294 (2474 / 1529), one of the 32 out of steps in both (a different one),
      7 at other stationary points (J lower in 5, up to 47%, higher in 2, up to 0.34%).
      On 11 sets of 20-1000 keys the rates end within 2.2e-10 of a 1e-13 Newton solve's,
      relative to the largest (0.1: 2.7e-11): chord steps converge linearly, and their
      last step leaves more of the tolerance.

    - `careful`: with `hessian` given, call it as `hessian(y, args, careful=flag)`,
      `flag` (traced) false for a solve's first Hessian and true from its second on, or
      from its first rejected or poorly predicted step, for a more accurate Hessian from
      there (under `jax.vmap` all members take it once one does). A solve that needs a
      second Hessian is a hard one: ordinary solves take one and then chord steps to
      the end. The minimal-acceleration fit's default solver has it on
      (`default_solver`); its first Hessian then takes 7 nodes, later ones the energy's
      12, in two groups of 7 (one compiled Hessian serves both), where `careful=False`
      takes 8 throughout. Measured against the 8-node Hessian throughout, on random
      rotations at intervals `exp(U(0, ln s))`: 12 keys at `s = 100`, 11 of 12 sets
      converge against 6 of 12 (some at other stationary points: the energy is not
      convex there); 20 keys at `s = 100`, 10 of 10 (577 steps) against 3 of 10; 100
      keys at `s = 30`, 307 steps against 752; 20-key walks of 150-degree steps at
      intervals `10^U(-2, 0)`, 19 of 20 against 2 of 20; 30 walks of 6 and 20 keys at
      5-150 degrees and intervals `10^U(-2, 0)`, all converge in 677 steps against 2756
      with 8 out of steps (with the 8-node first Hessian and the 12-node ones only after
      a failed step, as the option was first made; the fit's start was changed since).
      Then (with two bubbles per segment) the 6-node first Hessian and the 12-node ones
      from the second on, against
      that (the fit's default solver, from the start of `_minimal._warm_start`):
      ordinary fits, which take one Hessian, in 0.79x the time (a vmapped chunk of 53
      fits of 20 keys), 0.92x (1000 keys) and 0.95x (10^4 keys; median ratios of
      alternating runs in one process), the same steps at 10-60 degrees; 12 sets of 12
      random rotations at `s = 100` and 20 walks of 20 keys at 150 degrees and
      `10^U(-2, 0)`, all converge in both, 2355 steps against 2386, in 0.84-0.89x the
      time; walks of 6 and 20 keys at 5-150 degrees and `10^U(-2, 0)` plus the walks
      of 10-1000 keys at 10-175 degrees (42 sets), 692 steps against 655 (with 387
      Hessians against 361, each of 6 or 12 nodes against 8 or 16); with 6 nodes
      throughout, they took 725 (and one of the 32 sets ran out of steps). Off by
      default here, since a `hessian` of one's own must then accept the keyword.
    - `relax`: with `hessian` given, accelerate the chord steps by Anderson's method of
      depth 1 (`_relaxed`): a chord step from the new point minus `gamma` times the
      last step taken plus the change of the chord step, `gamma` fitted to the last two
      chord steps, and the quadratic model's change of that step from the
      right-hand side it solves (`_step_model_change`). The chord iteration converges
      linearly, at ~1e-2 per step at 60 degrees, and the acceleration takes out its
      slowest direction. Measured on the minimal-acceleration fit (the default solver
      has it on; against it off, everything else the same): the 1000 x 20 batch of
      20-key walks at 60 degrees took 5.01 evaluations per member against 5.12 (992
      against 879 members in 5, the rest 6; so most chunks of 53 members end a step
      earlier), 0.95-1.00x the time (median 0.96x over three sets of alternating
      runs), and ended 3.5e-9 against 4.8e-9 from a 1e-13 solve
      (the solver's units); 12 walks of 10-1000 keys at 10-175 degrees, 97 steps against
      99 (38 Hessians in both); 30 walks of 6 and 20 keys at 5-150 degrees at intervals
      `10^U(-2, 0)`, 575 against 593 (347 against 349 Hessians); 12 sets of 12 random
      rotations at intervals up to 100x apart and 20 20-key walks of 150 degrees at
      `10^U(-2, 0)`, 2287 against 2367 steps, all 32 converged against 31 (the energy
      is not convex there: 4 of the 32 ended at other stationary points, J 1.6-49%
      apart; the 27 that converged in both and there, within 2.4e-12). Per step it
      costs 3-5% at 10-100 keys (a 10-key fit 1.39 against 1.35 ms in the same 5
      steps, alternating runs). Depths 2 and 3 gained nothing more at 60 degrees in a
      scratch test. At large steps deeper histories (Anderson type II, least squares on
      the last `m` chord-step differences, reset with each factorisation) were measured
      and not kept: 8 fits of 20 uniformly random rotations (the benchmarks'
      `random_batch_data`, members 0-7) took 79 steps in all at depth 1, 71 at 2, 69 at
      3 and 68 at 5, one Hessian each, the gradient still contracting only ~10x a
      step at depth 5; in the vmapped 1000 x 20 batch, depth 3 took 197 chunk steps with
      29 chunk Hessians against 187 with 37 (members decide Hessians together), and
      ran in 0.93x the time (median of 11 alternating rounds' ratios, jitted, whichever
      ran second in a round the slower by ~5%), the 60-degree walks' batch the same 95
      chunk steps and 19 Hessians. Not adopted: a gain near this machine's noise, for
      three more history arrays per member, and the harder regimes above not re-measured.
      `relax` is off by default here, where the step counts quoted are without it.
    - `local`: the number of trailing unknowns of each block that are coupled only to
      their own block and to the next block's leading unknowns (the bubbles of the
      minimal-acceleration fit, which `fit_minimal_acceleration` sets); they are then
      condensed out of every factorisation (`_banded._condensed_factor`), and the
      sequential sweep runs on blocks of `b - local`. With the fit's three bubbles
      (blocks of 15, 9 of them local), alternating runs in one process, with the local
      blocks inverted by LAPACK: a vmapped chunk of 53 fits of 20 keys 0.90x the time
      (62.0 against 68.9 ms), 10^4 keys 0.95x; its factorisation alone 6.2 against 8.4
      ms, a solve 1.1 against 1.9 ms. (With two bubbles, 12 of 6, it was 1.04x, 1.07x
      and 0.98x at 53 x 20, 1000 and 10^4 keys: no gain, since LAPACK's inverse costs
      about the same per pivot of 6 as of 12.) The local blocks are now inverted by
      batched Gauss-Jordan (`_banded._gauss_jordan_inverse`): the fit with three
      bubbles then took 1.31x, 1.10x and 1.08x the time of two bubbles without
      condensation, where without it three took 1.36-1.62x, 1.17x and 1.20x.

    `fn(y, args)` must return `(f, (grad, (diag, lower, upper)))`, or `(f, grad)`
    with `hessian` given (module docstring). Indefinite Hessians are allowed: a
    step the model does not predict to descend is rejected and the damping grows
    until it does.
    """

    rtol: float
    atol: float
    norm: Any = optx.max_norm
    initial_damping: float = 1e-4
    rounding: float = 100.0
    decrease: float = 100.0
    increase: float = 10.0
    hessian: Any = None
    reuse: float = 0.1
    careful: bool = False
    relax: bool = False
    local: int = 0

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> _State:
        del fn, options, f_struct, tags
        if self.hessian is None:
            struct = aux_struct
        else:
            # the blocks' shapes are the contract's, `(n, b, b)`: no `jax.eval_shape`
            # of `hessian` (a trace of its own, ~0.2 s of the fit's first call)
            blocks = jax.ShapeDtypeStruct(y.shape + y.shape[-1:], y.dtype)
            struct = (aux_struct, (blocks, blocks, blocks))
        grad, hessian = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), struct)
        factors = ()
        if self.hessian is not None:  # (an abstract trace of the factorisation, for shapes)
            shapes = jax.eval_shape(functools.partial(block_factor, local=self.local), *hessian)
            factors = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        return _State(
            first_step=jnp.array(True),
            y_eval=y,
            f=jnp.zeros((), y.dtype),
            grad=grad,
            hessian=hessian,
            factors=factors,
            factor_damping=jnp.asarray(self.initial_damping, y.dtype),
            damping=jnp.asarray(self.initial_damping, y.dtype),
            predicted=jnp.zeros((), y.dtype),
            terminate=jnp.array(False),
            result=optx.RESULTS.successful,
            num_accepted_steps=jnp.array(0),
            fresh=jnp.array(True),
            num_hessians=jnp.array(0),
            at_floor=jnp.array(False),
            cautious=jnp.array(False),
            careful=jnp.array(False),
            raw=jnp.zeros_like(y),
            rhs=jnp.zeros_like(y),
        )

    def step(self, fn, y, args, options, state: _State, tags):
        del options, tags

        if self.hessian is None:
            f_eval, (grad_eval, hessian_eval) = fn(state.y_eval, args)
        else:
            f_eval, grad_eval = fn(state.y_eval, args)
        diff = state.y_eval - y
        predicted = state.predicted  # the model's change along `diff`, from the last step
        actual = f_eval - state.f
        noise = self.rounding * jnp.finfo(y.dtype).eps * jnp.abs(state.f)
        descends = predicted < 0
        tie = (actual <= noise) & (-predicted <= noise)
        accept = ((actual <= 0.01 * predicted) & descends) | tie | state.first_step
        accept = accept & jnp.isfinite(f_eval)
        good = (actual < 0.99 * predicted) & descends & ~state.first_step
        damping = jnp.where(good, state.damping / self.decrease, state.damping)
        # after a rejection: Nielsen's update (class docstring), for every accepted step
        # (a tie that the model did not predict to descend counts as rho = 0, doubling
        # the damping: keeping it there left 12 instead of 3 of 20 hard sets unsolved)
        rho = jnp.where(descends, actual / jnp.where(descends, predicted, -1.0), 0.0)
        nielsen = state.damping * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        damping = jnp.where(state.cautious, nielsen, damping)
        damping = jnp.where(accept, damping, self.increase * state.damping)
        # Cautious from a rejected step, or from an accepted one that the model predicted
        # poorly (rho < 1/4, where a trust region shrinks; not a tie, which is rounding):
        # with the damping kept there (0.01 < rho < 0.99), a solve crept along a nearly
        # flat valley at rho ~ 0.03 for 900 steps (class docstring).
        poor = accept & ~state.first_step & ~tie & (rho < 0.25)
        cautious = ~accept | poor | (state.cautious & (damping > self.initial_damping))
        # and from the second Hessian on (a solve that needs more than one is a hard one)
        careful = state.careful | cautious | (state.num_hessians > 0)

        def pick(new, old):
            return jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), new, old)

        y_new = pick(state.y_eval, y)
        f_new = pick(f_eval, state.f)
        grad_new = pick(grad_eval, state.grad)
        if self.hessian is None:
            hessian_new = pick(hessian_eval, state.hessian)
            refresh = jnp.array(True)
        else:
            # The Hessian at the new point, where one is due (`state.fresh`) and the
            # point accepted: a rejected step needs none. Under vmap (`_any_member`)
            # all members evaluate it when one needs it (a finished member never does),
            # and `pick` keeps the old one where the step was rejected.
            refresh = _any_member(state.fresh & accept & ~state.terminate)
            if self.careful:  # (under vmap, all members take the careful one together)
                evaluate = functools.partial(self.hessian, careful=_any_member(careful))
            else:
                evaluate = self.hessian
            hessian_new = jax.lax.cond(
                refresh,
                lambda: pick(evaluate(state.y_eval, args), state.hessian),
                lambda: state.hessian,  # a chord step, or a rejected one
            )

        def small(dy, fy):
            size = self.norm(jnp.abs(dy) / (self.atol + self.rtol * jnp.abs(y_new))) < 1
            return size & (jnp.abs(fy) < self.atol + self.rtol * jnp.abs(f_new))

        diag, lower, upper = hessian_new
        eye = jnp.eye(diag.shape[-1], dtype=diag.dtype)
        if self.hessian is None:
            factors, factor_damping = (), damping
            step = -block_thomas(diag + damping * eye, lower, upper, grad_new, self.local)
        else:
            # After an accepted chord step the kept factorisation serves (its damping
            # may be larger than the current one: a slightly shorter step); a new
            # Hessian or a grown damping (a rejected step) is factored anew.
            refactor = _any_member((state.fresh | ~accept) & ~state.terminate)
            factors = jax.lax.cond(
                refactor,
                lambda: block_factor(diag + damping * eye, lower, upper, self.local),
                lambda: state.factors,
            )
            factor_damping = jnp.where(refactor, damping, state.factor_damping)
            raw = -block_solve(factors, lower, grad_new)
            step, rhs = raw, grad_new
            if self.relax:
                step, rhs = _relaxed(raw, grad_new, diff, state, accept & ~refactor)
        # Converged when the step just taken was small, or when the Newton step from
        # here is (the Newton decrement test, Boyd & Vandenberghe 9.5.1): undamped
        # enough to be Newton's, and its predicted change below tolerance. The second
        # test ends the solve one evaluation earlier; `postprocess` then returns
        # `y + step`, which is closer still (Newton converges quadratically).
        if self.hessian is not None and self.relax:  # (a relaxed step's own right-hand side)
            predicted_next = _step_model_change(grad_new, step, factor_damping, rhs)
        else:
            predicted_next = _step_model_change(grad_new, step, factor_damping)
        # (the damping the step was solved with: a kept factorisation's may be larger)
        undamped = jnp.maximum(damping, factor_damping) <= self.initial_damping
        newton = accept & undamped & jnp.all(jnp.isfinite(step))
        terminate = accept & ~state.first_step & small(diff, actual)
        terminate = terminate | (newton & small(step, predicted_next))
        # Or when two accepted Newton steps in a row, each on a Hessian evaluated at its
        # point, predict a decrease within the rounding of `f` (`eps |f|`): `f` is
        # then at its floor, and more steps do not change it (class docstring).
        floor = jnp.finfo(y.dtype).eps * jnp.abs(f_new)
        floor_now = refresh & newton & (predicted_next <= 0) & (-predicted_next <= floor)
        terminate = terminate | (floor_now & state.at_floor)
        # Keep the Hessian for the next evaluation while the gradient contracts
        # by `reuse` per accepted step (and after the first, a full Newton step).
        contracted = self.norm(grad_new) <= self.reuse * self.norm(state.grad)
        fresh = ~(accept & (state.first_step | contracted) & (self.reuse > 0))
        new_state = _State(
            first_step=jnp.array(False),
            y_eval=y_new + step,
            f=f_new,
            grad=grad_new,
            hessian=hessian_new,
            factors=factors,
            factor_damping=factor_damping,
            damping=damping,
            predicted=predicted_next,
            terminate=terminate,
            result=optx.RESULTS.successful,
            num_accepted_steps=state.num_accepted_steps + accept.astype(int),
            fresh=fresh,
            num_hessians=state.num_hessians + refresh.astype(int),
            at_floor=floor_now,
            cautious=cautious,
            careful=careful,
            # (carried only where `relax` reads them)
            raw=raw if self.relax and self.hessian is not None else state.raw,
            rhs=rhs if self.relax and self.hessian is not None else state.rhs,
        )
        aux = (grad_new, hessian_new) if self.hessian is None else grad_new  # as `fn`'s
        return y_new, new_state, aux

    def terminate(self, fn, y, args, options, state: _State, tags):
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state: _State, tags, result):
        # After convergence `y_eval = y + step`, the (tiny) Newton step from the last
        # accepted point; otherwise the last accepted point.
        y = jnp.where(state.terminate & jnp.all(jnp.isfinite(state.y_eval)), state.y_eval, y)
        stats = {"num_accepted_steps": state.num_accepted_steps}
        if self.hessian is not None:
            stats["num_hessians"] = state.num_hessians
        return y, aux, stats


def minimise_members(fn, solver: BlockNewton, y0: Array, args: Any, max_steps: int | None):
    """`jax.vmap` of `optimistix.minimise(fn, solver, y0, args, has_aux=True,
    max_steps=max_steps, throw=False)` over the leading (members') axis of `y0` and of
    every leaf of `args`: the same iterates, `(value, result, stats)` with the same
    values (`stats`: `num_steps`, `max_steps` and `postprocess`'s).

    Under `jax.vmap`, optimistix's `while_loop` has a predicate per member, so every
    step ends by selecting each member's whole state, old or new (a finished member
    keeps its own), the Hessian's blocks and their factorisation among it: five
    `(members, n, b, b)` arrays read and written per step. Here the loop runs while
    any member runs, and a finished member's state is kept for all but those blocks,
    which no later step of that member reads (it takes none) and which are not
    returned. Under `jax.vmap` of the fit (`_minimal._solve_members`), a chunk of 53
    fits of 20 keys solved in 0.88-0.90x the time (36.6 against 42.4 ms and 34.7
    against 37.8 ms in two sets of alternating runs) and the 1000 x 20 batch in 0.94x
    (0.87 against 0.94 s), equal to the bit.
    """
    members = y0.shape[0]
    if solver.hessian is None:  # `fn` returns `(f, (grad, blocks))`
        member = jax.tree_util.tree_map(lambda a: a[0], (y0, args))
        aux_struct = jax.eval_shape(fn, *member)[1]
    else:  # `(f, grad)`, `grad` shaped as `y`
        aux_struct = jax.ShapeDtypeStruct(y0.shape[1:], y0.dtype)
    tags = frozenset()

    def init(y, a):
        return solver.init(fn, y, a, {}, None, aux_struct, tags)

    def step(y, state, a):
        return solver.step(fn, y, a, {}, state, tags)[:2]

    def finite(y):  # per member, as optimistix checks each iterate
        return jnp.all(jnp.isfinite(y), axis=tuple(range(1, y.ndim)))

    dynamic, static = eqx.partition(jax.vmap(init)(y0, args), eqx.is_array)
    blocks = lambda s: (s.hessian, s.factors)  # noqa: E731

    def keep(done, new, old):
        return jnp.where(done.reshape(done.shape + (1,) * (new.ndim - 1)), old, new)

    def cond(carry):
        count, done = carry[0], carry[3]
        running = jnp.any(~done)
        return running if max_steps is None else running & (count < max_steps)

    def body(carry):
        count, y, dynamic, done, nonfinite, num_steps = carry
        new_y, new_state = jax.vmap(step)(y, eqx.combine(static, dynamic), args)
        new_dynamic = eqx.partition(new_state, eqx.is_array)[0]
        kept = jax.tree_util.tree_map(functools.partial(keep, done), new_dynamic, dynamic)
        kept = eqx.tree_at(blocks, kept, blocks(new_dynamic))
        # as optimistix: a member stops once its solver terminates, or once the iterate
        # its step started from is not finite (checked after the step, on that iterate)
        nonfinite = nonfinite | (~done & ~finite(y))
        stopped = done | kept.terminate | nonfinite
        running = (~done).astype(num_steps.dtype)
        return count + 1, keep(done, new_y, y), kept, stopped, nonfinite, num_steps + running

    nonfinite = ~finite(y0)
    carry = (jnp.array(0), y0, dynamic, nonfinite, nonfinite, jnp.zeros(members, int))
    _, y, dynamic, _, nonfinite, num_steps = jax.lax.while_loop(cond, body, carry)
    state = eqx.combine(static, dynamic)

    def result(nonfinite, terminate):  # (`RESULTS.where` takes one member's flag)
        done = optx.RESULTS.where(
            terminate, optx.RESULTS.successful, optx.RESULTS.nonlinear_max_steps_reached
        )
        return optx.RESULTS.where(nonfinite, optx.RESULTS.nonfinite, done)

    results = jax.vmap(result)(nonfinite, state.terminate)

    def postprocess(y, state, result):
        return solver.postprocess(fn, y, None, None, {}, state, tags, result)

    value, _, stats = jax.vmap(postprocess)(y, state, results)
    return value, results, {"num_steps": num_steps, "max_steps": max_steps, **stats}
