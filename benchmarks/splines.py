"""Curves against SciPy's `RotationSpline`: sampling, fitting, batches, gradients, energy,
motion capture.

Everything runs in one process on the same keys, but for the parts that measure a new
process (first fits, sharded batches, gradients); times are medians of repeated runs,
compile times are reported apart. Writes the tables (Markdown) to stdout, JSON to
`benchmarks/results/splines.json` and the README figure
`docs/figures/acceleration.png`.

    python benchmarks/splines.py [--quick]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402
import scipy  # noqa: E402
from scipy.spatial.transform import Rotation, RotationSpline  # noqa: E402

import quatjax as qj  # noqa: E402
from quatjax import io  # noqa: E402
from quatjax import splines as qs  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CURVES = {
    "piecewise slerp": qs.piecewise_slerp,
    "squad": qs.squad,
    "Catmull-Rom": qs.catmull_rom,
    "minimal acceleration": qs.fit_minimal_acceleration,
}


def walk(n: int, step_deg: float, seed: int):
    """`n` keys, each a random rotation of `step_deg` from the last, at uneven times."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n - 1, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    steps = Rotation.from_rotvec(axes * np.radians(step_deg))
    rots = [Rotation.identity()]
    for s in steps:
        rots.append(rots[-1] * s)
    keys = Rotation.concatenate(rots).as_quat(scalar_first=True)
    times = np.concatenate([[0.0], np.cumsum(rng.uniform(0.5, 1.5, n - 1))])
    return times, keys


def median_time(fn, repeat: int) -> float:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def scipy_energy(spline, times, samples=100001) -> float:
    t = np.linspace(times[0], times[-1], samples)
    a = spline(t, 2)
    return float(np.trapezoid(np.sum(a * a, axis=-1), t))


def bench_sampling(repeat: int):
    """Each curve and SciPy's `RotationSpline.__call__`, timed in alternating blocks of
    five calls, so that load drifting during the run hits both.

    Two regimes are reported for both libraries: "steady", the median of the last three
    calls of each block (repeated sampling, as `timeit` measures it), and "cold", the
    first call of each block, straight after the other library's block (whose
    temporaries evicted the caches; a quatjax call then measured 1.5-2x its steady
    time, and the second call still ~1.3x)."""
    times, keys = walk(100, 60, seed=0)
    t = np.sort(np.random.default_rng(1).uniform(times[0], times[-1], 100_000))
    sp = RotationSpline(times, Rotation.from_quat(keys, scalar_first=True))
    tj = jnp.asarray(t)

    def block(fn, steady, cold):
        for k in range(5):
            t0 = time.perf_counter()
            fn()
            dt = time.perf_counter() - t0
            if k == 0:
                cold.append(dt)
            elif k >= 2:
                steady.append(dt)

    rows = []
    for name, build in {**CURVES, "B-spline": qs.bspline}.items():
        curve = build(jnp.asarray(times), jnp.asarray(keys))
        sample = eqx.filter_jit(lambda c, t: c(t))
        jax.block_until_ready(sample(curve, tj))  # compile outside the timed blocks
        ours, theirs, ours_cold, theirs_cold = [], [], [], []
        for _ in range(max(repeat // 2, 3)):
            block(lambda: sp(t), theirs, theirs_cold)
            block(lambda c=curve: jax.block_until_ready(sample(c, tj)), ours, ours_cold)
        med = statistics.median
        rows.append(
            {
                "curve": name,
                "ms": med(ours) * 1e3,
                "scipy_ms": med(theirs) * 1e3,
                "speedup": med(theirs) / med(ours),
                "cold_ms": med(ours_cold) * 1e3,
                "scipy_cold_ms": med(theirs_cold) * 1e3,
                "cold_speedup": med(theirs_cold) / med(ours_cold),
            }
        )
    return rows


def interleaved_times(fns: dict, repeat: int, block: int = 3) -> tuple[dict, dict]:
    """Median seconds of each callable over `repeat` rounds, and the per-round times.

    Each round calls every callable `block` times in turn and keeps the last call
    (steady state, as `timeit` sees it: the first call after the other library's
    finds its temporaries evicted from the caches); the rounds alternate, so that the
    slow phases of a shared machine do not favour either library.
    """
    out = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            for _ in range(block):
                t0 = time.perf_counter()
                fn()
                elapsed = time.perf_counter() - t0
            out[k].append(elapsed)
    return {k: statistics.median(v) for k, v in out.items()}, out


def bench_fit(sizes, repeat: int):
    rows = []
    for n in sizes:
        times, keys = walk(n, 60, seed=n)
        rot = Rotation.from_quat(keys, scalar_first=True)

        def fit_stats(t, k):
            c = qs.fit_minimal_acceleration(t, k)
            return c.coefficients, c.stats["num_steps"], c.stats["num_hessians"]

        # With the options an eager call compiles with (`qs.compiler_options()`); then
        # with XLA's defaults, for comparison (that one reuses the trace of the fit:
        # ~1 s that only the first pays, so the comparison favours the defaults).
        tj, kj = jnp.asarray(times), jnp.asarray(keys)
        t0 = time.perf_counter()
        lowered = jax.jit(fit_stats, compiler_options=qs.compiler_options()).lower(tj, kj)
        compiled = lowered.compile()
        t_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.jit(fit_stats).lower(tj, kj).compile()
        t_compile_default = time.perf_counter() - t0

        # and the eager call, which from 513 keys runs in overlapping windows of the keys,
        # one thread per core (its first call, compiling the windows' program, untimed)
        def eager():
            return jax.block_until_ready(qs.fit_minimal_acceleration(tj, kj).coefficients)

        eager()
        medians, rounds = interleaved_times(
            {
                "quatjax": lambda: jax.block_until_ready(compiled(tj, kj)),
                "eager": eager,
                "scipy": lambda: RotationSpline(times, rot),
            },
            repeat if n <= 1000 else 3,
        )
        t_fit, t_scipy = medians["quatjax"], medians["scipy"]
        ratios = [a / b for a, b in zip(rounds["quatjax"], rounds["scipy"], strict=True)]
        eager_ratios = [a / b for a, b in zip(rounds["eager"], rounds["scipy"], strict=True)]
        _, steps, hessians = compiled(tj, kj)
        rows.append(
            {
                "n": n,
                "quatjax_ms": t_fit * 1e3,
                "compile_s": t_compile,
                "compile_default_s": t_compile_default,
                "scipy_ms": t_scipy * 1e3,
                "ratio": statistics.median(ratios),  # of the rounds' ratios
                "eager_ms": medians["eager"] * 1e3,
                "eager_ratio": statistics.median(eager_ratios),
                "cores": cpu_cores(),
                "steps": int(steps),
                "hessians": int(hessians),
            }
        )
    return rows


CHUNK = 50  # key sets per vmap in the chunked batch
BATCH_ROUNDS = 3  # alternating rounds of the batch part, each variant and SciPy's loop


def batch_data(batch: int, n: int):
    data = [walk(n, 60, seed=1000 + i) for i in range(batch)]
    return np.stack([d[0] for d in data]), np.stack([d[1] for d in data])


def random_batch_data(batch: int, n: int):
    """Key sets of uniformly random rotations at unit intervals: steps of 73, 132 and 171
    degrees at their 10th, 50th and 90th percentiles (`median_step_degrees`), where the
    minimal-acceleration fit needs more Hessians than on the 60-degree walks."""
    q = np.random.default_rng(7).normal(size=(batch, n, 4))
    return np.broadcast_to(np.arange(float(n)), (batch, n)).copy(), q / np.linalg.norm(
        q, axis=-1, keepdims=True
    )


def median_step_degrees(keys) -> float:
    """The median angle between consecutive keys `(..., n, 4)`, in degrees."""
    dots = np.abs(np.sum(keys[..., 1:, :] * keys[..., :-1, :], axis=-1))
    return float(np.degrees(2.0 * np.arccos(np.minimum(np.median(dots), 1.0))))


def scipy_loop(times, keys):
    for i in range(times.shape[0]):
        RotationSpline(times[i], Rotation.from_quat(keys[i], scalar_first=True))


def batch_rounds(fns: dict, rounds: int) -> dict:
    """`{name}_s` (median seconds) and `{name}_speedup` (median of the rounds' ratios of
    SciPy's loop to it) for each callable of `fns` but `"scipy"`, over alternating rounds
    of all of them: SciPy's first loop in a process takes ~1.2x its later ones, and
    this machine drifts between runs, so a loop timed once beside medians of the
    others made the ratios up to ~1.4x too high."""
    medians, per_round = interleaved_times(fns, rounds, block=2)
    out = {"scipy_loop_s": medians["scipy"]}
    for name in fns:
        if name != "scipy":
            ratios = [a / b for a, b in zip(per_round["scipy"], per_round[name], strict=True)]
            out[f"{name}_s"], out[f"{name}_speedup"] = medians[name], statistics.median(ratios)
    return out


def bench_batch(batch: int, n: int):
    times, keys = batch_data(batch, n)

    def one(tk):
        return qs.fit_minimal_acceleration(tk[0], tk[1]).coefficients

    tj, kj = jnp.asarray(times), jnp.asarray(keys)
    out = {"batch": batch, "n": n}
    # one vmap over the whole batch (whose solves quatjax's batching rule runs in chunks
    # of ~1024 segments on CPU), and `lax.map` over vmaps of `CHUNK` members
    variants = {
        "vmap": jax.vmap(lambda t, k: one((t, k))),
        "chunked": lambda t, k: jax.lax.map(one, (t, k), batch_size=CHUNK),
    }
    # and the one vmap in float32, JAX's default dtype (SciPy computes in float64)
    variants["vmap_float32"] = variants["vmap"]
    fns = {"scipy": lambda: scipy_loop(times, keys)}
    programs = {}  # each variant's compiled program
    for name, fn in variants.items():
        fit = jax.jit(fn, compiler_options=qs.compiler_options())
        dtype = jnp.float32 if name.endswith("float32") else tj.dtype
        tn, kn = tj.astype(dtype), kj.astype(dtype)
        t0 = time.perf_counter()
        programs[name] = fit.lower(tn, kn).compile()
        out[f"{name}_compile_s"] = time.perf_counter() - t0
        fns[name] = functools.partial(
            lambda c, t, k: jax.block_until_ready(c(t, k)), programs[name], tn, kn
        )
    # one eager vmap, whose fits quatjax runs in parts on one thread per core (CPU)
    eager = jax.vmap(lambda t, k: one((t, k)))
    t0 = time.perf_counter()
    jax.block_until_ready(eager(tj, kj))
    out["eager_first_s"] = time.perf_counter() - t0
    fns["eager"] = lambda: jax.block_until_ready(eager(tj, kj))
    out.update(batch_rounds(fns, BATCH_ROUNDS))
    # the same on uniformly random rotations (large steps), in rounds of their own: the
    # one jitted vmap (the walks' program: the same shapes), in float64 and float32, and
    # the eager call against SciPy's loop on those keys
    rt, rk = random_batch_data(batch, n)
    rtj, rkj = jnp.asarray(rt), jnp.asarray(rk)
    r32 = (rtj.astype(jnp.float32), rkj.astype(jnp.float32))
    compiled, compiled32 = programs["vmap"], programs["vmap_float32"]
    jax.block_until_ready(eager(rtj, rkj))  # its first call on these values
    large = {
        "scipy": lambda: scipy_loop(rt, rk),
        "vmap": lambda: jax.block_until_ready(compiled(rtj, rkj)),
        "vmap_float32": lambda: jax.block_until_ready(compiled32(*r32)),
        "eager": lambda: jax.block_until_ready(eager(rtj, rkj)),
    }
    # the solver's steps on both batches; and on the random rotations how far float32's J
    # is from float64's, relative, and how many of its fits converged (its own fits:
    # `throw=False`)
    fits = {
        name: jax.vmap(qs.fit_minimal_acceleration)(*a)
        for name, a in (("walk", (tj, kj)), ("random", (rtj, rkj)))
    }
    for name, c in fits.items():
        out[f"{name}_steps_median"] = float(np.median(np.asarray(c.stats["num_steps"])))
        out[f"{name}_hessians_median"] = float(np.median(np.asarray(c.stats["num_hessians"])))
    fit32 = jax.vmap(functools.partial(qs.fit_minimal_acceleration, throw=False))(*r32)
    j64, j32 = (np.asarray(qs.energy(c), np.float64) for c in (fits["random"], fit32))
    out["random_float32_j_rel_max"] = float(np.max(np.abs(j32 - j64) / j64))
    solved = fit32.result == optx.RESULTS.successful
    out["random_float32_solved"] = int(np.sum(np.asarray(solved)))
    out.update({f"random_{k}": v for k, v in batch_rounds(large, BATCH_ROUNDS).items()})
    if jax.default_backend() == "cpu":
        devices = max(d for d in range(1, cpu_cores() + 1) if batch % d == 0)
        if devices > 1:
            out["sharded_devices"] = devices
            out.update(sharded_batch_in_new_process(batch, n, devices))
    return out


def cpu_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


# The vmapped batch with its batch axis sharded over one CPU device per core (XLA fixes
# the device count when JAX starts, hence a new process); the same keys as `bench_batch`.
_SHARDED_BATCH = """
import json, sys, time
sys.path.insert(0, {here!r})
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from splines import BATCH_ROUNDS, batch_data, batch_rounds, qs, scipy_loop
times, keys = batch_data({batch}, {n})
shard = NamedSharding(Mesh(np.array(jax.devices()), ("batch",)), P("batch"))
tj = jax.device_put(jnp.asarray(times), shard)
kj = jax.device_put(jnp.asarray(keys), shard)
fit = jax.jit(
    jax.vmap(lambda t, k: qs.fit_minimal_acceleration(t, k).coefficients),
    compiler_options=qs.compiler_options(),
)
t0 = time.perf_counter()
compiled = fit.lower(tj, kj).compile()
compile_s = time.perf_counter() - t0
fns = {{"scipy": lambda: scipy_loop(times, keys),
        "sharded": lambda: jax.block_until_ready(compiled(tj, kj))}}
out = batch_rounds(fns, BATCH_ROUNDS)
assert len(jax.devices()) == {devices}
out["sharded_scipy_loop_s"] = out.pop("scipy_loop_s")
print(json.dumps({{**out, "sharded_compile_s": compile_s}}))
"""


def sharded_batch_in_new_process(batch: int, n: int, devices: int) -> dict:
    env = dict(os.environ)
    flag = f"--xla_force_host_platform_device_count={devices}"
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flag).strip()
    env["JAX_PLATFORMS"] = "cpu"
    script = _SHARDED_BATCH.format(here=HERE, n=n, batch=batch, devices=devices)
    out = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


# A new process's first eager fit (10 keys, 60-degree steps): import first, then the fit
# timed from its call to its result (trace, lowering, compilation or loading, solve).
_FIRST_FIT = """
import sys, time
sys.path.insert(0, {here!r})
import jax
from splines import qs, walk  # this module: x64, and the keys of the fit table
times, keys = walk(10, 60, seed=10)
t0 = time.perf_counter()
jax.block_until_ready(qs.fit_minimal_acceleration(times, keys).coefficients)
print(time.perf_counter() - t0)
"""


def first_fit_in_new_process(cache: str | None) -> float:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["JAX_PLATFORMS"] = jax.default_backend()
    if cache:
        env["JAX_COMPILATION_CACHE_DIR"] = cache
    out = subprocess.run(
        [sys.executable, "-c", _FIRST_FIT.format(here=HERE)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return float(out.stdout.split()[-1])


def bench_process(rounds: int = 3):
    """First eager fit in a new process: compiling, and from JAX's persistent cache."""
    runs = {"compiling_s": [], "cache_filled_s": [], "from_cache_s": []}
    for _ in range(rounds):  # alternating, each round with an empty cache
        with tempfile.TemporaryDirectory() as cache:
            runs["cache_filled_s"].append(first_fit_in_new_process(cache))
            runs["from_cache_s"].append(first_fit_in_new_process(cache))
        runs["compiling_s"].append(first_fit_in_new_process(None))
    out = {name: statistics.median(v) for name, v in runs.items()}
    out.update({f"{name}_all": v for name, v in runs.items()})
    return out


# A new process's jitted gradient through the fit, or the fit alone: a sample and `energy`
# of a fit with a clamped start, w.r.t. keys, times and the start velocity (as tutorial 07
# and the implicit-derivative test take it), with `compiler_options()`; trace, lowering
# and compilation timed apart from the runs.
_GRADIENT = """
import json, sys, time
sys.path.insert(0, {here!r})
import jax, jax.numpy as jnp
from splines import median_time, qs, walk
times, keys = (jnp.asarray(a) for a in walk({n}, 60, seed={n}))
v0 = jnp.asarray([0.1, 0.2, -0.3])
w = jnp.asarray([0.3, -0.2, 0.5, 0.1])
at = jnp.linspace(times[0], times[-1], 5)


def fitted(k, t, v):
    c = qs.fit_minimal_acceleration(t, k, start_velocity=v)
    return jnp.sum(c(at) @ w) + 1e-3 * qs.energy(c)


f = jax.grad(fitted, argnums=(0, 1, 2)) if {gradient} else fitted
args = (keys, times, v0)
t0 = time.perf_counter()
compiled = jax.jit(f, compiler_options=qs.compiler_options()).lower(*args).compile()
compile_s = time.perf_counter() - t0
run_ms = 1e3 * median_time(lambda: jax.block_until_ready(compiled(*args)), {repeat})
print(json.dumps({{"compile_s": compile_s, "run_ms": run_ms}}))
"""


def bench_gradient(sizes=(8, 100), repeat: int = 15):
    """A jitted gradient through the fit against the fit alone, each in a new process."""
    rows = []
    for n in sizes:
        row = {"n": n}
        for name, gradient in (("gradient", True), ("fit", False)):
            script = _GRADIENT.format(here=HERE, n=n, gradient=gradient, repeat=repeat)
            out = subprocess.run(
                [sys.executable, "-c", script], capture_output=True, text=True, check=True
            )
            timed = json.loads(out.stdout.strip().splitlines()[-1])
            row.update({f"{name}_{key}": value for key, value in timed.items()})
        rows.append(row)
    return rows


# Intervals of the long-interval walks (`bench_pieces`): one long interval beside short
# ones, as the walk in `tests/test_pieces.py` has.
LONG_INTERVAL = (0.75, 0.40, 1.57, 0.76, 0.78)


def bench_pieces(rounds: int = 5):
    """One chart per interval (the default) against `pieces=4` (free knots) on 6 keys,
    and on 100 and 1000 at 90 degrees: `J` of each, and the times of both in alternating
    rounds (medians)."""
    rows = []
    cases = [(6, 60, False), (6, 150, False), (6, 175, False), (6, 150, True), (6, 175, True)]
    cases += [(100, 90, False), (1000, 90, False)]
    for n, step, long_interval in cases:
        times, keys = walk(n, step, seed=step)
        if long_interval:
            times = np.concatenate([[0.0], np.cumsum(LONG_INTERVAL)])
        t, k = jnp.asarray(times), jnp.asarray(keys)
        start = time.perf_counter()  # the first case's: trace, compile and run
        jax.block_until_ready(qs.fit_minimal_acceleration(t, k, pieces=4).coefficients)
        first = time.perf_counter() - start
        fits = {
            "one": lambda t=t, k=k: qs.fit_minimal_acceleration(t, k),
            "four": lambda t=t, k=k: qs.fit_minimal_acceleration(t, k, pieces=4),
        }
        timed = {
            name: lambda fn=fn: jax.block_until_ready(fn().coefficients)
            for name, fn in fits.items()
        }
        medians, _ = interleaved_times(timed, rounds, block=2)
        one, four = fits["one"](), fits["four"]()
        j1, j4 = float(qs.energy(one, order=32)), float(qs.energy(four, order=32))
        rows.append(
            {
                "n": n,
                "step_deg": step,
                "long_interval": long_interval,
                "J_one": j1,
                "J_four": j4,
                "excess": (j1 - j4) / j4,
                "one_ms": 1e3 * medians["one"],
                "four_ms": 1e3 * medians["four"],
                "newton_steps": int(four.stats["num_steps"]),
                **({} if rows else {"first_call_s": first}),
            }
        )
    return rows


def bench_energy():
    rows = []
    for step in (10, 30, 60, 90, 150, 175):
        times, keys = walk(20, step, seed=step)
        row = {"step_deg": step}
        for name in ("squad", "Catmull-Rom", "minimal acceleration"):
            row[name] = float(qs.energy(CURVES[name](jnp.asarray(times), jnp.asarray(keys))))
        sp = RotationSpline(times, Rotation.from_quat(keys, scalar_first=True))
        row["SciPy RotationSpline"] = scipy_energy(sp, times)
        rows.append(row)
    return rows


def bench_mocap():
    rows = []
    for clip_name in ("mocapbank_clip.bvh", "mixamo_clip.bvh"):
        clip = io.read_bvh(io.example_path(f"mocap/{clip_name}"))
        q = np.moveaxis(clip.quaternions, 1, 0)
        t = clip.times
        keep = np.arange(0, len(t), 4)
        if keep[-1] != len(t) - 1:
            keep = np.append(keep, len(t) - 1)
        drop = np.setdiff1d(np.arange(len(t)), keep)
        tk, kk, td = jnp.asarray(t[keep]), jnp.asarray(q[:, keep]), jnp.asarray(t[drop])
        truth = jnp.asarray(q[:, drop])
        errors = {}
        for name, build in CURVES.items():
            curves = jax.vmap(lambda k, b=build: b(tk, k))(kk)
            est = jax.vmap(lambda c: c(td))(curves)
            errors[name] = np.degrees(np.asarray(qj.distance(est, truth)))
        errors["SciPy RotationSpline"] = np.stack(
            [
                np.degrees(
                    (
                        RotationSpline(t[keep], Rotation.from_quat(q[j, keep], scalar_first=True))(
                            t[drop]
                        )
                        * Rotation.from_quat(q[j, drop], scalar_first=True).inv()
                    ).magnitude()
                )
                for j in range(q.shape[0])
            ]
        )
        for name, e in errors.items():
            rows.append(
                {
                    "clip": clip_name,
                    "joints": q.shape[0],
                    "keys": len(keep),
                    "curve": name,
                    "median_deg": float(np.median(e)),
                    "p95_deg": float(np.percentile(e, 95)),
                    "max_deg": float(e.max()),
                    "rms_deg": float(np.sqrt(np.mean(e**2))),
                }
            )
    return rows


def figure(path: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = io.read_csv(io.example_path())
    times, keys = jnp.asarray(k.times), jnp.asarray(k.keys)
    t = np.linspace(k.times[0], k.times[-1], 3001)
    sp = RotationSpline(k.times, Rotation.from_quat(k.keys, scalar_first=True))
    fig, ax = plt.subplots(figsize=(9, 3.6), constrained_layout=True)
    tj = jnp.asarray(t)
    minimal = qs.fit_minimal_acceleration(times, keys)
    for name, acc in [
        ("squad", qs.squad(times, keys).angular_acceleration(tj)),
        ("SciPy RotationSpline", sp(t, 2)),
        ("quatjax minimal acceleration", minimal.angular_acceleration(tj)),
    ]:
        j = np.trapezoid(np.sum(np.asarray(acc) ** 2, -1), t)
        ax.plot(t, np.linalg.norm(np.asarray(acc), axis=-1), label=f"{name} (J = {j:.1f})")
    for tk in k.times:
        ax.axvline(tk, color="0.85", lw=0.8, zorder=0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|angular acceleration| (rad/s$^2$)")
    ax.set_title("Eight keyframes (quatjax/data/example.csv): angular acceleration of three curves")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sampling_table(rows) -> str:
    """Markdown table of `bench_sampling` rows: steady and cold regimes."""
    lines = [
        "| curve | quatjax (ms) | SciPy (ms) | speed-up | cold: quatjax (ms) | SciPy (ms) "
        "| speed-up |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        cold = (
            f" {r['cold_ms']:.2f} | {r['scipy_cold_ms']:.2f} | {r['cold_speedup']:.1f}x |"
            if "cold_ms" in r
            else " | | |"
        )
        lines.append(
            f"| {r['curve']} | {r['ms']:.2f} | {r['scipy_ms']:.2f} | {r['speedup']:.1f}x |" + cold
        )
    return "\n".join(lines)


def versions_line(results) -> str:
    """The versions the saved parts ran with, one clause per distinct set."""
    groups: dict[str, list[str]] = {}
    for part, v in results.get("versions", {}).items():
        label = ", ".join(f"{k} {v[k]}" for k in ("quatjax", "jax", "scipy", "numpy"))
        groups.setdefault(label, []).append(part)
    if not groups:
        return ""
    clauses = [f"{', '.join(parts)}: {label}" for label, parts in groups.items()]
    return "Versions (per part): " + "; ".join(clauses) + ".\n"


def markdown(results) -> str:
    out = []
    if versions := versions_line(results):
        out.append(versions)
    out.append(
        "Sampling 10^5 times on a 100-key curve (jitted; SciPy `RotationSpline.__call__`):\n"
    )
    out.append(sampling_table(results["sampling"]))
    out.append(
        "\nFitting (60-degree steps; SciPy: `RotationSpline(times, rotations)`; in "
        "alternating rounds of three calls per library, the last one timed: medians of 9 "
        "rounds, 3 at 10^4 keys, and the median of the rounds' ratios; compile: trace, "
        "lowering and XLA's compilation, with `quatjax.splines.compiler_options()` as an "
        'eager call has them, and with XLA\'s defaults; "quatjax fit" is the jitted fit, '
        "one program on one core; the eager call, in the same rounds, runs fits of at "
        f"least 513 keys in overlapping windows, one thread per core, here "
        f"{results['fit'][-1].get('cores', '?')}):\n"
    )
    out.append(
        "| keys | quatjax fit (ms) | solver steps (Hessians) | compile (s) "
        "| compile, XLA defaults (s) | SciPy (ms) | quatjax / SciPy "
        "| eager call (ms) | eager / SciPy |\n"
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
    )
    for r in results["fit"]:
        default = r.get("compile_default_s")
        eager = f"{r['eager_ms']:.1f} | {r['eager_ratio']:.1f}x" if "eager_ms" in r else "- | -"
        out.append(
            f"| {r['n']} | {r['quatjax_ms']:.1f} | {r['steps']} ({r['hessians']}) | "
            f"{r['compile_s']:.1f} | {'-' if default is None else f'{default:.1f}'} | "
            f"{r['scipy_ms']:.2f} | {r['ratio']:.1f}x | {eager} |"
        )
    b = results["batch"]
    out.append(
        f"\nBatch: {b['batch']} curves x {b['n']} keys (60-degree walks) against a Python "
        "loop of SciPy "
        f"({b['scipy_loop_s']:.2f} s; medians of {BATCH_ROUNDS} alternating rounds, the "
        "ratios the medians of the rounds' ratios): one vmapped fit (its solves in chunks of ~1024 "
        f"segments) {b['vmap_s']:.2f} s "
        f"(compile, with `compiler_options()`, {b['vmap_compile_s']:.1f} s, "
        f"{b['vmap_speedup']:.2f}x); vmaps of {CHUNK} "
        f"through `jax.lax.map(..., batch_size={CHUNK})` {b['chunked_s']:.2f} s "
        f"(compile {b['chunked_compile_s']:.1f} s, {b['chunked_speedup']:.2f}x)"
        + (
            f"; the one vmapped fit in float32 (JAX's default dtype; SciPy's in float64) "
            f"{b['vmap_float32_s']:.2f} s ({b['vmap_float32_speedup']:.2f}x)"
            if "vmap_float32_s" in b
            else ""
        )
        + (
            f"; one eager vmapped call (in parts, one thread per core) {b['eager_s']:.2f} s "
            f"(its first call {b['eager_first_s']:.1f} s, {b['eager_speedup']:.2f}x)"
            if "eager_s" in b
            else ""
        )
        + (
            f"; the one vmapped fit with its batch axis sharded over {b['sharded_devices']} "
            "CPU devices, one per core (`--xla_force_host_platform_device_count="
            f"{b['sharded_devices']}`, a new process, against SciPy's loop there, "
            f"{b['sharded_scipy_loop_s']:.2f} s), {b['sharded_s']:.2f} s (compile "
            f"{b['sharded_compile_s']:.1f} s, {b['sharded_speedup']:.2f}x)"
            if "sharded_s" in b
            else ""
        )
        + (
            ". On uniformly random rotations (steps of "
            f"{median_step_degrees(random_batch_data(b['batch'], b['n'])[1]):.0f} degrees at "
            "the median; "
            f"{b['random_steps_median']:.0f} Newton steps and "
            f"{b['random_hessians_median']:.0f} Hessians at the median, against "
            f"{b['walk_steps_median']:.0f} and {b['walk_hessians_median']:.0f} on the walks), "
            f"in rounds of their own: SciPy's loop {b['random_scipy_loop_s']:.2f} "
            f"s, the one vmapped fit {b['random_vmap_s']:.2f} s "
            f"({b['random_vmap_speedup']:.2f}x), the eager call {b['random_eager_s']:.2f} s "
            f"({b['random_eager_speedup']:.2f}x)"
            if "random_vmap_s" in b
            else ""
        )
        + (
            f", the one vmapped fit in float32 {b['random_vmap_float32_s']:.2f} s "
            f"({b['random_vmap_float32_speedup']:.2f}x; {b['random_float32_solved']} of "
            f"{b['batch']} solved, J within {b['random_float32_j_rel_max']:.1e} of float64's, "
            "relative)"
            if "random_vmap_float32_s" in b
            else ""
        )
        + ".\n"
    )
    p = results.get("process")
    if p:
        out.append(
            "New process, first eager fit of 10 keys (import excluded; median of "
            f"{len(p['compiling_s_all'])} alternating rounds): {p['compiling_s']:.1f} s "
            f"compiling, {p['from_cache_s']:.1f} s from JAX's persistent compilation cache "
            f"filled by an earlier process (the process filling it: {p['cache_filled_s']:.1f} s)."
            "\n"
        )
    g = results.get("gradient")
    if g:
        out.append(
            "Gradient through the fit (jitted, with `compiler_options()`; of a sample and "
            "`energy` of a fit with a clamped start, w.r.t. keys, times and the start "
            "velocity; each compiled in a new process): "
            + "; ".join(
                f"{r['n']} keys, trace and compile {r['gradient_compile_s']:.1f} s against "
                f"{r['fit_compile_s']:.1f} s for the fit alone, run {r['gradient_run_ms']:.1f} "
                f"against {r['fit_run_ms']:.1f} ms"
                for r in g
            )
            + ".\n"
        )
    pc = results.get("pieces")
    if pc:
        out.append(
            "One chart per interval (the default) against `pieces=4` (free knots) at uneven "
            "times (long interval: intervals "
            + ", ".join(f"{h:g}" for h in LONG_INTERVAL)
            + f" s), natural ends; times: medians of alternating rounds; the first call of "
            f"`pieces=4` (trace, compile, run) {pc[0]['first_call_s']:.0f} s:\n"
        )
        out.append(
            "| keys | step | times | J, one chart | J, 4 pieces | one chart above by "
            "| one chart (ms) | 4 pieces (ms) | Newton steps |\n"
            "| ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |"
        )
        for r in pc:
            out.append(
                f"| {r['n']} | {r['step_deg']} deg | "
                f"{'long interval' if r['long_interval'] else 'uneven'} | "
                f"{r['J_one']:.6f} | {r['J_four']:.6f} | {r['excess']:.1e} | "
                f"{r['one_ms']:.1f} | {r['four_ms']:.0f} | {r['newton_steps']} |"
            )
        out.append("")
    out.append("Energy J (rad^2/s^3), 20 keys at uneven times, natural ends for quatjax:\n")
    names = ["squad", "Catmull-Rom", "SciPy RotationSpline", "minimal acceleration"]
    out.append("| step | " + " | ".join(names) + " |\n| ---: |" + " ---: |" * len(names))
    for r in results["energy"]:
        out.append(f"| {r['step_deg']} deg | " + " | ".join(f"{r[n]:.2f}" for n in names) + " |")
    out.append(
        "\nMotion capture: every 4th frame kept as keys, error at the dropped frames (degrees):\n"
    )
    out.append(
        "| clip | curve | median | 95th pct | max | RMS |\n"
        "| --- | --- | ---: | ---: | ---: | ---: |"
    )
    for r in results["mocap"]:
        out.append(
            f"| {r['clip']} ({r['joints']} joints, {r['keys']} keys) | {r['curve']} | "
            f"{r['median_deg']:.4f} | {r['p95_deg']:.3f} | {r['max_deg']:.2f} | "
            f"{r['rms_deg']:.3f} |"
        )
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="skip 10^4 keys, batch of 100")
    parts = ["sampling", "fit", "batch", "process", "gradient", "pieces", "energy", "mocap"]
    parser.add_argument(
        "--only",
        choices=parts,
        action="append",
        help="rerun this part only (repeatable), keeping the others from the saved results",
    )
    args = parser.parse_args()
    sizes = [10, 100, 1000] if args.quick else [10, 100, 1000, 10000]
    benches = {
        "sampling": lambda: bench_sampling(repeat=15),
        "fit": lambda: bench_fit(sizes, repeat=9),
        "batch": lambda: bench_batch(100 if args.quick else 1000, 20),
        "process": bench_process,
        "gradient": bench_gradient,
        "pieces": bench_pieces,
        "energy": bench_energy,
        "mocap": bench_mocap,
    }
    path = os.path.join(HERE, "results", "splines.json")
    results = {}
    if args.only:
        with open(path) as f:
            results = json.load(f)
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
    results["machine"] = machine + jax.devices()[0].platform
    # the libraries' versions each part ran with (the ratios move with SciPy's speed)
    versions = {
        "quatjax": qj.__version__,
        "jax": jax.__version__,
        "scipy": scipy.__version__,
        "numpy": np.__version__,
    }
    for name in args.only or parts:
        results[name] = benches[name]()
        results.setdefault("versions", {})[name] = versions
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(results, f, indent=1)
    os.replace(path + ".tmp", path)  # never a half-written results file
    if not args.only:
        os.makedirs(os.path.join(ROOT, "docs", "figures"), exist_ok=True)
        figure(os.path.join(ROOT, "docs", "figures", "acceleration.png"))
    print(f"Machine: {results['machine']}\n")
    print(markdown(results))


if __name__ == "__main__":
    main()
