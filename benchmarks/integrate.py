"""Orientation from angular velocity against numpy-quaternion's `integrate_angular_velocity`.

The rotation `Exp(r(t))`, `r(t) = a + b t + c t^2` over `t` in [0, 2] (turning at up
to ~3 rad/s), whose orientation is known exactly at every time; its world-frame rate
`J_l(r) r'` is given to both libraries, to numpy-quaternion as a NumPy function (its
adaptive ODE solver, `tolerance` 1e-12 and 1e-8) and to quatjax as a JAX one
(`integrate_angular_velocity`, fixed fourth-order Magnus steps, jitted). Reported: the
angle between each result and the exact final orientation, and the median time of a
call, for one rotation and for a batch of 100 different ones (a Python loop for
numpy-quaternion, one vmapped call for quatjax), in alternating rounds in one process.
Writes `benchmarks/results/integrate.json`, prints Markdown.

    python benchmarks/integrate.py [--repeat 7]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import quaternion  # noqa: E402

import quatjax as qj  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
T1 = 2.0
BATCH = 100


def coefficients(seed: int) -> np.ndarray:
    """`(3, 3)`: the rows `a, b, c` of one path `r(t) = a + b t + c t^2`."""
    rng = np.random.default_rng(seed)
    return rng.normal(size=(3, 3)) * np.array([[0.5], [0.8], [0.5]])


def numpy_rate(abc: np.ndarray):
    """The world-frame angular velocity `J_l(r) r'` in NumPy (no quatjax inside)."""
    a, b, c = abc

    def omega(t):
        r, dr = a + b * t + c * t * t, b + 2.0 * c * t
        th = np.sqrt(r @ r)
        if th < 1e-8:
            return dr + 0.5 * np.cross(r, dr)
        rx = np.cross(r, dr)
        return dr + (1 - np.cos(th)) / th**2 * rx + (th - np.sin(th)) / th**3 * np.cross(r, rx)

    return omega


def jax_rate(abc):
    a, b, c = abc[0], abc[1], abc[2]
    return lambda t: qj.left_jacobian(a + b * t + c * t * t) @ (b + 2.0 * c * t)


def exact_end(abc: np.ndarray) -> np.ndarray:
    a, b, c = abc
    return np.asarray(qj.from_rotvec(jnp.asarray(a + b * T1 + c * T1 * T1)))


def numpy_quaternion_end(abc: np.ndarray, tolerance: float) -> np.ndarray:
    start = quaternion.from_rotation_vector(abc[0])
    _, path = quaternion.integrate_angular_velocity(numpy_rate(abc), 0.0, T1, start, tolerance)
    return quaternion.as_float_array(path[-1])


def quatjax_program(substeps: int):
    def end(abc):
        start = qj.from_rotvec(abc[0])
        times = jnp.array([0.0, T1])
        return qj.integrate_angular_velocity(jax_rate(abc), times, start, substeps=substeps)[-1]

    return jax.jit(end), jax.jit(jax.vmap(end))


def angle_to(exact, got) -> float:
    return float(jnp.max(qj.distance(jnp.asarray(exact), jnp.asarray(got))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    paths = np.stack([coefficients(seed) for seed in range(BATCH)])
    exact = np.stack([exact_end(p) for p in paths])
    rows = []

    def timed(fn):
        t0 = time.perf_counter()
        out = fn()
        return time.perf_counter() - t0, out

    variants = {}
    for tolerance in (1e-12, 1e-8):
        variants[f"numpy-quaternion, tolerance {tolerance:g}"] = (
            lambda p, tol=tolerance: numpy_quaternion_end(p, tol),
            lambda tol=tolerance: np.stack([numpy_quaternion_end(p, tol) for p in paths]),
        )
    for substeps in (64, 256, 1024, 4096):
        one, many = quatjax_program(substeps)
        jp = jnp.asarray(paths)
        jax.block_until_ready(one(jp[0]))
        jax.block_until_ready(many(jp))
        variants[f"quatjax, {substeps} steps"] = (
            lambda p, one=one: jax.block_until_ready(one(jnp.asarray(p))),
            lambda many=many, jp=jp: jax.block_until_ready(many(jp)),
        )
    times = {name: ([], []) for name in variants}
    outs = {}
    for _ in range(args.repeat):  # alternating rounds: every variant once per round
        for name, (one, _) in variants.items():
            t_one, out_one = timed(lambda one=one: one(paths[0]))
            times[name][0].append(t_one)
            outs[name] = out_one
    for name, (_, many) in variants.items():  # the batch: fewer rounds (the loop is slow)
        for _ in range(3):
            t_many, out_many = timed(many)
            times[name][1].append(t_many)
        rows.append(
            {
                "method": name,
                "one_ms": statistics.median(times[name][0]) * 1e3,
                "one_error": angle_to(exact[0], outs[name]),
                "batch_s": statistics.median(times[name][1]),
                "batch_error": angle_to(exact, out_many),
            }
        )
    results = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{jax.devices()[0].platform}",
        "batch": BATCH,
        "rows": rows,
    }
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    path = os.path.join(HERE, "results", "integrate.json")
    with open(path + ".tmp", "w") as f:
        json.dump(results, f, indent=1)
    os.replace(path + ".tmp", path)
    print(markdown(results))


def markdown(results) -> str:
    lines = [
        f"| method | one rotation (ms) | its error (rad) | {results['batch']} rotations (s) "
        "| largest error (rad) |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for r in results["rows"]:
        lines.append(
            f"| {r['method']} | {r['one_ms']:.2f} | {r['one_error']:.1e} | "
            f"{r['batch_s']:.3f} | {r['batch_error']:.1e} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
