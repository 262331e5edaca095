"""quatjax under `jax.sharding`: a 4-device CPU mesh in a subprocess.

XLA's device count is fixed when JAX starts, so the check runs in a fresh
interpreter with `--xla_force_host_platform_device_count=4`. It compares sharded
results with the single-device ones and checks that outputs keep the sharding. It runs
at XLA's default code generation (the rest of the test run compiles faster, at LLVM -O0:
`conftest.py`), so it also checks ops against SciPy and fits through their keys there.
"""

import os
import subprocess
import sys
import textwrap

from .helpers import xla_flags_as_shipped

SCRIPT = textwrap.dedent(
    """
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    import quatjax as qj
    from quatjax import splines as qs
    from scipy.spatial.transform import Rotation

    devices = jax.devices()
    assert len(devices) == 4, devices
    mesh = Mesh(np.array(devices), ("batch",))
    shard = NamedSharding(mesh, P("batch"))

    def check(name, sharded, single):
        assert isinstance(sharded.sharding, NamedSharding), (name, sharded.sharding)
        assert sharded.sharding.spec == P("batch"), (name, sharded.sharding.spec)
        assert len(sharded.addressable_shards) == 4, name
        err = float(jnp.max(jnp.abs(sharded - single)))
        assert err < 1e-12, (name, err)
        print("ok", name, err)

    key = jax.random.PRNGKey(0)
    p, q = qj.random(key, (2, 4096), jnp.float64)
    v = jax.random.normal(key, (4096, 3), jnp.float64)
    t = jnp.linspace(0.0, 1.0, 4096)
    ps, qs_, vs, ts = (jax.device_put(x, shard) for x in (p, q, v, t))
    for name, f, args, args_s in [
        ("multiply", qj.multiply, (p, q), (ps, qs_)),
        ("rotate", qj.rotate, (p, v), (ps, vs)),
        ("slerp", qj.slerp, (p, q, t), (ps, qs_, ts)),
        ("to_rotvec", qj.to_rotvec, (p,), (ps,)),
        ("from_matrix", lambda m: qj.canonicalize(qj.from_matrix(m)), (qj.to_matrix(p),),
         (jax.device_put(qj.to_matrix(p), shard),)),
    ]:
        fj = jax.jit(f)
        check(name, fj(*args_s), fj(*args))
    # at XLA's default code generation (the test run's faster flags are not passed
    # here): the ops against SciPy as well
    rp, rq = (Rotation.from_quat(np.array(qj.to_xyzw(x))) for x in (p, q))
    err = np.abs(np.asarray(qj.to_matrix(qj.multiply(ps, qs_))) - (rp * rq).as_matrix()).max()
    assert err < 1e-12, ("multiply against scipy", err)
    err = np.abs(np.asarray(qj.rotate(ps, vs)) - rp.apply(np.array(v))).max()
    assert err < 1e-12, ("rotate against scipy", err)
    print("ok scipy", err)

    # a vmapped batch of minimal-acceleration fits, batch axis over the mesh
    steps = qj.from_rotvec(0.9 * jax.random.normal(key, (8, 5, 3), jnp.float64))
    keys = jax.lax.associative_scan(qj.multiply, steps, axis=1)
    times = jnp.broadcast_to(jnp.arange(5.0), (8, 5))
    ts_ = jnp.linspace(0.0, 4.0, 33)
    single = jnp.stack([qs.fit_minimal_acceleration(times[i], keys[i])(ts_) for i in range(8)])
    at_keys = np.asarray(single[:, ::8])  # ts_ holds the key times at every 8th sample
    err = np.minimum(np.abs(at_keys - keys), np.abs(at_keys + keys)).max()
    assert err < 1e-12, ("fits through their keys", err)
    # one vmapped solve (32 segments), and the solves in strided chunks (at most two
    # members each, `_minimal._solve_members`, as for batches above ~1024 segments),
    # which `_chunks` makes two of four, one per device each, so that XLA does not
    # gather the batch; the caches cleared, or the first program's batching would serve
    # again
    chunks = []
    map_in_chunks = qs._minimal._map_in_chunks

    def spy(fn, xs, most, strided=False):
        chunks.append((jax.tree_util.tree_leaves(xs)[0].shape[0], most, strided))
        return map_in_chunks(fn, xs, most, strided)

    qs._minimal._map_in_chunks = spy
    for name, chunk, members in (("fit", 1024, 256), ("fit in chunks", 8, 2)):
        qs._minimal.CHUNK = chunk
        jax.clear_caches()
        fit = jax.jit(
            jax.vmap(lambda tt, kk: qs.fit_minimal_acceleration(tt, kk)(ts_)),
            compiler_options=qs.compiler_options(),
        )
        args = (jax.device_put(times, shard), jax.device_put(keys, shard))
        compiled = fit.lower(*args).compile()  # once: `fit(*args)` would compile again
        sharded = compiled(*args)
        # each device solves its own members: no gathering of the batch
        gathers = compiled.as_text().count(" all-gather(")
        assert gathers == 0, (name, gathers)
        spec = sharded.sharding.spec
        assert isinstance(sharded.sharding, NamedSharding) and spec == P("batch"), (name, spec)
        err = float(jnp.max(jnp.abs(sharded - single)))
        # a vmapped solve iterates until every member converges: equal to the tolerance
        assert err < 1e-7, (name, err)
        assert (8, members, True) in chunks, (name, chunks)
        chunks.clear()
        print("ok", name, err)

    # an eager vmap of sharded key sets: one sharded program, not parts on threads
    # (`_minimal._on_cores`, which would replicate the outputs), even where the threads'
    # rule would take it (CHUNK = 8: 32 segments, two cores)
    qs._minimal._cores = lambda: 2
    eager = jax.vmap(lambda tt, kk: qs.fit_minimal_acceleration(tt, kk)(ts_))
    sharded = eager(jax.device_put(times, shard), jax.device_put(keys, shard))
    spec = sharded.sharding.spec
    assert isinstance(sharded.sharding, NamedSharding) and spec == P("batch"), ("eager", spec)
    err = float(jnp.max(jnp.abs(sharded - single)))
    assert err < 1e-7, ("eager", err)
    print("ok eager vmap", err)
    """
)


def test_sharded_ops_and_fits_equal_single_device():
    env = dict(os.environ)
    # at XLA's default code generation, not the test run's faster flags (`conftest.py`)
    env["XLA_FLAGS"] = xla_flags_as_shipped(env) + " --xla_force_host_platform_device_count=4"
    env["JAX_PLATFORMS"] = "cpu"
    p = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=900
    )
    assert p.returncode == 0, p.stdout + p.stderr
    names = ("multiply", "rotate", "slerp", "to_rotvec", "from_matrix", "scipy", "fit")
    for name in names + ("fit in chunks", "eager vmap"):
        assert f"ok {name}" in p.stdout, p.stdout
