"""Streaming quaternion ops at N elements on the CPU, as ratios to the floor.

The floor is a jitted `a + b` over the same arrays (memory bandwidth). Each time
is the median of repeated runs; peers run in the same process on the same data.

    python benchmarks/ops.py [--n 1000000] [--dtype float64] [--repeat 20]
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np


def median_time(fn, repeat: int) -> float:
    fn()  # warm up (compile)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def block(f):
    return lambda: jax.block_until_ready(f())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args()
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import quatjax as qj

    rng = np.random.default_rng(0)
    p = rng.normal(size=(args.n, 4)).astype(args.dtype)
    p /= np.linalg.norm(p, axis=-1, keepdims=True)
    q = rng.normal(size=(args.n, 4)).astype(args.dtype)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    v = rng.normal(size=(args.n, 3)).astype(args.dtype)
    jp, jq, jv = jnp.asarray(p), jnp.asarray(q), jnp.asarray(v)

    add = jax.jit(lambda a, b: a + b)
    floor = median_time(block(lambda: add(jp, jq)), args.repeat)
    rows = []

    def row(name, fn):
        t = median_time(fn, args.repeat)
        rows.append((name, t, t / floor))

    mul = jax.jit(qj.multiply)
    rot = jax.jit(qj.rotate)
    row("quatjax multiply", block(lambda: mul(jp, jq)))
    row("quatjax conjugate", block(lambda: jax.jit(qj.conjugate)(jp)))
    row("quatjax normalize", block(lambda: jax.jit(qj.normalize)(jp)))
    row("quatjax rotate", block(lambda: rot(jp, jv)))
    try:
        import quaternion as npq

        a, b = npq.as_quat_array(p.astype(np.float64)), npq.as_quat_array(q.astype(np.float64))
        row("numpy-quaternion multiply (float64)", lambda: a * b)
        row("numpy-quaternion rotate_vectors", lambda: npq.rotate_vectors(a[:1], v)[0])
    except ImportError:
        pass
    try:
        from scipy.spatial.transform import Rotation as R

        rp = R.from_quat(p, scalar_first=True)
        rq = R.from_quat(q, scalar_first=True)
        row("scipy Rotation compose (float64)", lambda: rp * rq)
        row("scipy Rotation apply (float64)", lambda: rp.apply(v))
    except ImportError:
        pass
    try:
        import jaxlie

        comp = jax.jit(jax.vmap(lambda a, b: (jaxlie.SO3(a) @ jaxlie.SO3(b)).wxyz))
        row("jaxlie SO3 compose", block(lambda: comp(jp, jq)))
        app = jax.jit(jax.vmap(lambda a, x: jaxlie.SO3(a).apply(x)))
        row("jaxlie SO3 apply", block(lambda: app(jp, jv)))
    except ImportError:
        pass
    try:
        import fastquat

        fa = (
            fastquat.Quaternion.from_array(jp)
            if hasattr(fastquat.Quaternion, "from_array")
            else None
        )
        if fa is not None:
            fb = fastquat.Quaternion.from_array(jq)
            fm = jax.jit(lambda x, y: x * y)
            row("fastquat multiply", block(lambda: fm(fa, fb)))
    except Exception as err:  # fastquat's API differs across versions
        print(f"(fastquat skipped: {err})")

    print(
        f"N = {args.n}, {args.dtype}, CPU ({jax.devices()[0].device_kind}), median of {args.repeat}"
    )
    print(f"floor (jitted a + b): {floor * 1e3:.3f} ms")
    print("| op | time (ms) | ratio to floor |")
    print("| --- | ---: | ---: |")
    for name, t, r in rows:
        print(f"| {name} | {t * 1e3:.3f} | {r:.2f} |")


if __name__ == "__main__":
    main()
