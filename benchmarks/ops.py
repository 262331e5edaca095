"""Batched quaternion ops against the floor and the peers, over sizes and dtypes.

For each N and dtype, every op runs jitted in quatjax and, in the same process on
the same data, in numpy-quaternion, SciPy (`Rotation`), jaxlie and fastquat where
they have it; the floor is a jitted `a + b` over the same bytes (two `(N, 4)`
arrays in, one out). Times are medians; ratios are to the floor. Also: the
dispatch cost of one single-quaternion op (jitted and eager) against SciPy's per-call cost
(`--dispatch` reruns only that and keeps the rest of `ops.json`),
and compile times. Curves and fits are `benchmarks/splines.py`'s. Prints Markdown,
writes `benchmarks/results/ops.json`; `--markdown` prints the saved run's tables again,
of the `--sizes` and `--dtypes` given (the README's: `--markdown --sizes 1000000`).

    python benchmarks/ops.py [--sizes 1000 100000 1000000 10000000] [--dtypes float32 float64]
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

import quatjax as qj  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
OPS = (
    "multiply",
    "conjugate",
    "normalize",
    "rotate",
    "to_matrix",
    "from_matrix",
    "to_euler",
    "from_euler",
    "log",
    "exp",
    "to_rotvec",
    "from_rotvec",
    "slerp",
)


def median_time(fn, repeat: int, budget_s: float = 2.0, min_repeat: int = 3) -> float:
    """Median of up to `repeat` runs after a warm-up, stopping after `budget_s`."""
    t0 = time.perf_counter()
    fn()  # warm up (compile, caches)
    if time.perf_counter() - t0 > 4 * budget_s:  # seconds per call (10^7 in SciPy): once more
        min_repeat = 1
    out = []
    start = time.perf_counter()
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
        if time.perf_counter() - start > budget_s and len(out) >= min_repeat:
            break
    return statistics.median(out)


def paired_ratio(fn, floor, repeat: int, budget_s: float = 2.0) -> tuple[float, float]:
    """Median time of `fn` and median of its per-run ratios to `floor`, run alternately.

    On a shared machine the load drifts within a run; timing the floor next to every
    run of `fn` cancels the drift that a single floor measurement would fold into
    every ratio (in one such run, f64 `multiply` read 0.9x and 2.9x the floor).
    """
    t0 = time.perf_counter()
    fn()
    t1 = time.perf_counter()
    floor()
    t2 = time.perf_counter()
    if t1 - t0 > 4 * budget_s:  # seconds per call (peers at 10^7): the warm-up run counts
        return t1 - t0, (t1 - t0) / (t2 - t1)
    times, ratios = [], []
    start = time.perf_counter()
    for _ in range(repeat):
        t0 = time.perf_counter()
        floor()
        t1 = time.perf_counter()
        fn()
        t2 = time.perf_counter()
        times.append(t2 - t1)
        ratios.append((t2 - t1) / (t1 - t0))
        if time.perf_counter() - start > budget_s and len(times) >= 3:
            break
    return statistics.median(times), statistics.median(ratios)


def block(f):
    return lambda: jax.block_until_ready(f())


def data(n: int, dtype: str):
    rng = np.random.default_rng(0)
    p = rng.normal(size=(n, 4))
    p /= np.linalg.norm(p, axis=-1, keepdims=True)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    v = rng.normal(size=(n, 3))
    t = rng.uniform(size=n)
    return {k: x.astype(dtype) for k, x in dict(p=p, q=q, v=v, t=t).items()}


def quatjax_ops(d):
    p, q, v, t = (jnp.asarray(d[k]) for k in "pqvt")
    m = jax.jit(qj.to_matrix)(p)
    e = jax.jit(lambda x: qj.to_euler(x, "ZYX"))(p)
    rv = jax.jit(qj.to_rotvec)(p)
    lg = jax.jit(qj.log)(p)
    calls = {
        "multiply": (qj.multiply, (p, q)),
        "conjugate": (qj.conjugate, (p,)),
        "normalize": (qj.normalize, (p,)),
        "rotate": (qj.rotate, (p, v)),
        "to_matrix": (qj.to_matrix, (p,)),
        "from_matrix": (qj.from_matrix, (m,)),
        "to_euler": (lambda x: qj.to_euler(x, "ZYX"), (p,)),
        "from_euler": (lambda x: qj.from_euler(x, "ZYX"), (e,)),
        "log": (qj.log, (p,)),
        "exp": (qj.exp, (lg,)),
        "to_rotvec": (qj.to_rotvec, (p,)),
        "from_rotvec": (qj.from_rotvec, (rv,)),
        "slerp": (qj.slerp, (p, q, t)),
    }
    return {k: (jax.jit(f), args) for k, (f, args) in calls.items()}


def peer_ops(d, dtype: str):
    """`{op: {peer: thunk}}` for the peers that have the op (at this dtype)."""
    out: dict[str, dict[str, object]] = {k: {} for k in OPS}
    p, q, v, t = (d[k] for k in "pqvt")
    try:
        import quaternion as npq  # float64 only

        if dtype == "float64":
            a, b = npq.as_quat_array(p), npq.as_quat_array(q)
            vq = npq.as_quat_array(np.concatenate([np.zeros((len(v), 1)), v], axis=1))
            mats = npq.as_rotation_matrix(a)
            rvs = npq.as_rotation_vector(a)
            out["multiply"]["numpy-quaternion"] = lambda: a * b
            out["conjugate"]["numpy-quaternion"] = lambda: a.conjugate()
            out["normalize"]["numpy-quaternion"] = lambda: a.normalized()
            out["rotate"]["numpy-quaternion"] = lambda: a * vq * a.conjugate()
            out["to_matrix"]["numpy-quaternion"] = lambda: npq.as_rotation_matrix(a)
            out["from_matrix"]["numpy-quaternion"] = lambda: npq.from_rotation_matrix(mats)
            out["log"]["numpy-quaternion"] = lambda: np.log(a)
            out["exp"]["numpy-quaternion"] = lambda: np.exp(a)
            out["to_rotvec"]["numpy-quaternion"] = lambda: npq.as_rotation_vector(a)
            out["from_rotvec"]["numpy-quaternion"] = lambda: npq.from_rotation_vector(rvs)
            out["slerp"]["numpy-quaternion"] = lambda: npq.slerp_evaluate(a, b, t)
    except ImportError:
        pass
    try:
        from scipy.spatial.transform import Rotation as R  # float64 internally

        rp, rq = R.from_quat(p, scalar_first=True), R.from_quat(q, scalar_first=True)
        mats, eul, rvs = rp.as_matrix(), rp.as_euler("ZYX"), rp.as_rotvec()
        out["multiply"]["SciPy"] = lambda: rp * rq
        out["conjugate"]["SciPy"] = lambda: rp.inv()
        out["rotate"]["SciPy"] = lambda: rp.apply(v)
        out["to_matrix"]["SciPy"] = lambda: rp.as_matrix()
        out["from_matrix"]["SciPy"] = lambda: R.from_matrix(mats)
        out["to_euler"]["SciPy"] = lambda: rp.as_euler("ZYX")
        out["from_euler"]["SciPy"] = lambda: R.from_euler("ZYX", eul)
        out["to_rotvec"]["SciPy"] = lambda: rp.as_rotvec()
        out["from_rotvec"]["SciPy"] = lambda: R.from_rotvec(rvs)
    except ImportError:
        pass
    try:
        import jaxlie

        jp, jq, jv = jnp.asarray(p), jnp.asarray(q), jnp.asarray(v)
        so3 = jax.vmap(jaxlie.SO3)
        comp = jax.jit(jax.vmap(lambda a, b: (jaxlie.SO3(a) @ jaxlie.SO3(b)).wxyz))
        inv = jax.jit(jax.vmap(lambda a: jaxlie.SO3(a).inverse().wxyz))
        app = jax.jit(jax.vmap(lambda a, x: jaxlie.SO3(a).apply(x)))
        mat = jax.jit(jax.vmap(lambda a: jaxlie.SO3(a).as_matrix()))
        mats = mat(jp)
        frm = jax.jit(jax.vmap(lambda m: jaxlie.SO3.from_matrix(m).wxyz))
        lg = jax.jit(jax.vmap(lambda a: jaxlie.SO3(a).log()))
        tangents = lg(jp)
        ex = jax.jit(jax.vmap(lambda w: jaxlie.SO3.exp(w).wxyz))
        del so3
        out["multiply"]["jaxlie"] = block(lambda: comp(jp, jq))
        out["conjugate"]["jaxlie"] = block(lambda: inv(jp))
        out["rotate"]["jaxlie"] = block(lambda: app(jp, jv))
        out["to_matrix"]["jaxlie"] = block(lambda: mat(jp))
        out["from_matrix"]["jaxlie"] = block(lambda: frm(mats))
        out["to_rotvec"]["jaxlie"] = block(lambda: lg(jp))
        out["from_rotvec"]["jaxlie"] = block(lambda: ex(tangents))
    except ImportError:
        pass
    try:
        import fastquat

        Q = fastquat.Quaternion
        fa, fb = Q.from_array(jnp.asarray(p)), Q.from_array(jnp.asarray(q))
        fv, ft = jnp.asarray(v), jnp.asarray(t)
        fmats = jnp.asarray(R.from_quat(p, scalar_first=True).as_matrix().astype(dtype))
        flog = jax.jit(lambda x: x.log())(fa)
        unary = {
            "conjugate": lambda x: x.conj(),
            "normalize": lambda x: x.normalize(),
            "to_matrix": lambda x: x.to_rotation_matrix(),
            "log": lambda x: x.log(),
        }
        for op, f in unary.items():
            fj = jax.jit(f)
            out[op]["fastquat"] = block(lambda fj=fj: fj(fa))
        fm = jax.jit(lambda x, y: x * y)
        out["multiply"]["fastquat"] = block(lambda: fm(fa, fb))
        fr = jax.jit(lambda x, y: x.rotate_vector(y))
        out["rotate"]["fastquat"] = block(lambda: fr(fa, fv))
        ff = jax.jit(Q.from_rotation_matrix)
        out["from_matrix"]["fastquat"] = block(lambda: ff(fmats))
        fe = jax.jit(lambda x: x.exp())
        out["exp"]["fastquat"] = block(lambda: fe(flog))
        fs = jax.jit(lambda x, y, s: x.slerp(y, s))
        out["slerp"]["fastquat"] = block(lambda: fs(fa, fb, ft))
    except Exception as err:  # its API differs across versions
        print(f"(fastquat skipped: {type(err).__name__}: {err})")
    return out


def dispatch_overhead(repeat: int = 2000):
    """One quaternion: jitted quatjax call vs SciPy's per-call cost, in microseconds."""
    from scipy.spatial.transform import Rotation as R

    p, q = qj.random(jax.random.PRNGKey(0), (2,), jnp.float64)
    mul = jax.jit(qj.multiply)
    jax.block_until_ready(mul(p, q))
    rp, rq = (
        R.from_quat(np.asarray(p), scalar_first=True),
        R.from_quat(np.asarray(q), scalar_first=True),
    )

    def per_call(fn):
        fn()
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn()
        return (time.perf_counter() - t0) / repeat * 1e6

    return {
        "quatjax_jit_multiply_us": per_call(lambda: jax.block_until_ready(mul(p, q))),
        # an eager call: the op's own compiled program (`_base.compiled`)
        "quatjax_eager_multiply_us": per_call(lambda: jax.block_until_ready(qj.multiply(p, q))),
        "scipy_compose_us": per_call(lambda: rp * rq),
        "scipy_from_quat_compose_as_quat_us": per_call(
            lambda: (R.from_quat(np.asarray(p), scalar_first=True) * rq).as_quat()
        ),
    }


def compile_times():
    out = {}
    x = jnp.ones((1000, 4)) / 2.0
    for name in ("multiply", "slerp", "from_matrix", "to_euler"):
        f = {
            "multiply": lambda a: qj.multiply(a, a),
            "slerp": lambda a: qj.slerp(a, a[::-1], 0.3),
            "from_matrix": lambda a: qj.from_matrix(qj.to_matrix(a)),
            "to_euler": lambda a: qj.to_euler(a, "ZYX"),
        }[name]
        t0 = time.perf_counter()
        jax.jit(f).lower(x).compile()
        out[name] = time.perf_counter() - t0
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--sizes", type=int, nargs="+", default=[1000, 100_000, 1_000_000, 10_000_000]
    )
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--markdown", action="store_true", help="print the tables of the last run")
    parser.add_argument(
        "--dispatch", action="store_true", help="rerun the one-quaternion timings only"
    )
    parser.add_argument("--ops", nargs="+", choices=OPS, default=list(OPS), help="ops to time")
    parser.add_argument(
        "--merge", nargs="+", metavar="JSON", help="merge the rows of earlier runs into ops.json"
    )
    args = parser.parse_args()
    if args.dispatch:
        with open(os.path.join(HERE, "results", "ops.json")) as f:
            results = json.load(f)
        results["dispatch"] = dispatch_overhead()
        save(results)
        args.markdown = True
    if args.merge:
        runs = []
        for path in args.merge:
            with open(path) as f:
                runs.append(json.load(f))
        # a later run's row for the same (dtype, n, op) replaces an earlier one
        rows = {(r["dtype"], r["n"], r["op"]): r for run in runs for r in run["rows"]}
        merged = {**runs[0], "rows": sorted(rows.values(), key=lambda r: OPS.index(r["op"]))}
        for run in runs[1:]:
            merged.update({k: v for k, v in run.items() if k != "rows"})
        save(merged)
        args.markdown = True
    if args.markdown:
        with open(os.path.join(HERE, "results", "ops.json")) as f:
            print(markdown(json.load(f), args.sizes, args.dtypes))
        return
    results = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{jax.devices()[0].platform}",
        "rows": [],
    }
    for dtype in args.dtypes:
        for n in args.sizes:
            d = data(n, dtype)
            a, b = jnp.asarray(d["p"]), jnp.asarray(d["q"])
            add = jax.jit(lambda x, y: x + y)
            floor_fn = block(lambda a=a, b=b: add(a, b))
            floor = median_time(floor_fn, args.repeat)
            ours = quatjax_ops(d)
            peers = peer_ops(d, dtype)
            for op in args.ops:
                f, fargs = ours[op]
                fn = block(lambda f=f, fargs=fargs: f(*fargs))
                t_q, r_q = paired_ratio(fn, floor_fn, args.repeat)
                row = {"dtype": dtype, "n": n, "op": op, "floor_s": floor, "quatjax_s": t_q}
                row["quatjax_ratio"] = r_q
                for peer, fn in peers[op].items():
                    try:
                        row[f"{peer}_s"], row[f"{peer}_ratio"] = paired_ratio(
                            fn, floor_fn, args.repeat
                        )
                    except Exception as err:  # a peer's own bug: record it, keep going
                        row[f"{peer}_error"] = f"{type(err).__name__}: {str(err)[:120]}"
                        results.setdefault("peer_errors", {})[f"{peer} {op}"] = row[f"{peer}_error"]
                results["rows"].append(row)
            print(f"done {dtype} N={n}", flush=True)
            save(results)  # a long run that is cut short keeps what it measured
    results["dispatch"] = dispatch_overhead()
    results["compile_s"] = compile_times()
    save(results)
    print(markdown(results))


def save(results) -> None:
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    path = os.path.join(HERE, "results", "ops.json")
    with open(path + ".tmp", "w") as f:
        json.dump(results, f, indent=1)
    os.replace(path + ".tmp", path)


def markdown(results, sizes=None, dtypes=None) -> str:
    """The tables of `results`, of the given `sizes` and `dtypes` (all by default)."""
    peers = ["numpy-quaternion", "SciPy", "jaxlie", "fastquat"]
    shown = [
        r
        for r in results["rows"]
        if (sizes is None or r["n"] in sizes) and (dtypes is None or r["dtype"] in dtypes)
    ]
    lines = [
        f"Machine: {results['machine']}. Ratios to the floor (jitted `a + b`, timed next to "
        "every run; medians); lower is better.\n"
    ]
    for dtype in sorted({r["dtype"] for r in shown}):
        for n in sorted({r["n"] for r in shown if r["dtype"] == dtype}):
            rows = [r for r in shown if r["dtype"] == dtype and r["n"] == n]
            lines.append(f"\n**{dtype}, N = {n:.0e}** (floor {rows[0]['floor_s'] * 1e3:.3f} ms)\n")
            lines.append("| op | quatjax | " + " | ".join(peers) + " |")
            lines.append("| --- | ---: |" + " ---: |" * len(peers))
            for r in rows:
                cells = []
                for who in ["quatjax", *peers]:
                    t = r.get(f"{who}_s")
                    ratio = r.get(f"{who}_ratio", None if t is None else t / r["floor_s"])
                    cells.append("" if ratio is None else f"{ratio:.2f}")
                lines.append(f"| {r['op']} | " + " | ".join(cells) + " |")
    for what, err in results.get("peer_errors", {}).items():
        lines.append(f"\n(failed in the peer, left blank: {what}: {err})")
    if "dispatch" not in results:
        return "\n".join(lines)
    d = results["dispatch"]
    eager = d.get("quatjax_eager_multiply_us")
    eager_text = "" if eager is None else f" (an eager call {eager:.1f} us)"
    lines.append(
        f"\nOne quaternion: jitted `multiply` {d['quatjax_jit_multiply_us']:.1f} us per call"
        f"{eager_text}; SciPy `Rotation.__mul__` {d['scipy_compose_us']:.1f} us, with "
        f"`from_quat`/`as_quat` {d['scipy_from_quat_compose_as_quat_us']:.1f} us."
    )
    c = results["compile_s"]
    lines.append(
        "Compile times (s, N = 1000): " + ", ".join(f"{k} {v:.2f}" for k, v in c.items()) + "."
    )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
