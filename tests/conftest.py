import gc
import os
import shutil
import tempfile

import jax

# Tests run in float64 with strict dtype promotion (as equinox/optimistix do), so a
# silent upcast or downcast inside quatjax is an error; float32 paths are exercised
# explicitly with float32 inputs.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

# XLA compiles the test run's programs on CPU at LLVM -O0 without its fusion emitters:
# compiling is most of the run's time (the backend compile was 248 of 378 CPU-seconds
# of test_splines.py and test_gradients.py), and these flags cut it to 86 s (the two
# files 238 -> 117 s wall; -O1 without fusion emitters 140 s, fusion emitters off alone
# 200 s; the whole suite 982 -> 597 s wall, 29 -> 18 CPU-minutes, 2-core machine). They
# compute the same values to rounding (no fast math either way, and the suite's
# tolerances are far above rounding). They set the two options of the fit's own
# `quatjax.splines.compiler_options()`, which then leaves them to `XLA_FLAGS`: eager
# fits compile at -O0 too. `QUATJAX_TEST_XLA_DEFAULTS=1` runs everything at XLA's
# defaults (and eager fits with their shipped options); tests/test_sharding.py and the
# CLI's main-job test run their subprocesses there (`helpers.xla_flags_as_shipped`),
# and notebooks/conftest.py the Julia-set tutorial. Set here, at import, so that every
# process of the run (workers, notebook kernels, the CLI's subprocesses) has them
# before its XLA backend starts. The third flag compiles each program's LLVM module in
# one piece: both cores already run a worker each, and splitting the module for
# parallel code generation (`llvm::SplitModule`: 18% of the samples of compiling a
# gradient through the fit) then costs more than it saves (the process time of
# compiling one fit 8% less, of its gradient 6% less, in alternating compiles of the
# same lowered programs in one process). The fourth is XLA's CPU preset for fast
# compiles: on top of the three, a fit in 4 pieces of 6 keys compiled in 11.1-13.1 s
# against 18.8-19.8 s (its coefficients' sum the same to 16 digits), and the suite ran
# in 696 s against 839 s wall (1340 against 1625 worker-seconds; test_pieces.py 178
# against 338 s, test_newton.py 241 against 380 s), every test passing either way. (It
# does not serve the shipped options: `quatjax.splines._compile`.)
TEST_XLA_FLAGS = (
    "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
    " --xla_cpu_parallel_codegen_split_count=1"
    " --xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_COMPILE"
)
if os.environ.get("QUATJAX_TEST_XLA_DEFAULTS") != "1":
    _flags = os.environ.get("XLA_FLAGS", "")
    if TEST_XLA_FLAGS not in _flags:
        os.environ["XLA_FLAGS"] = f"{_flags} {TEST_XLA_FLAGS}".strip()
    os.environ["QUATJAX_TEST_XLA_FLAGS"] = TEST_XLA_FLAGS


def pytest_configure(config):
    _fewer_garbage_collections()
    _one_cache_for_the_run(config)


def _fewer_garbage_collections():
    """Tracing makes many short-lived objects, and Python's collector kept scanning the
    long-lived ones (imports, JAX's caches): 8% of the samples of a process that traced
    and compiled a gradient through the fit. Everything alive now is left out of
    collections for good (`gc.freeze`), and the youngest generation is collected every
    50000 allocations instead of 700 (test_gradients.py and test_elementary.py in 52
    and 63 s against 62 and 66 s, alternating runs). Only the run's pytest processes
    (not the notebooks' kernels or the CLI's subprocesses); quatjax itself leaves the
    collector alone: with it paused, a first eager fit took 0.2 s less of 6.5 (all in
    tracing; XLA's compile was 5.6 s of it)."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 20, 100)


def _one_cache_for_the_run(config):
    """One persistent compilation cache for the whole run, empty at its start.

    Set in the controlling process before the test workers start, so that the workers,
    the notebooks' kernels and the CLI's subprocesses (which all inherit the
    environment) reuse each other's compiled programs of equal shapes: eager ops and
    curve evaluations, the primitives of eager derivative towers (the tutorials ran
    in 240 s of worker time instead of 418 s in one pair of runs), eager fits. Programs
    with host callbacks (a fit's `equinox.error_if` checks inside a `jit`) are never
    cached. A user's own `JAX_COMPILATION_CACHE_DIR` is left alone.
    """
    if hasattr(config, "workerinput") or "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return
    path = tempfile.mkdtemp(prefix="quatjax-tests-jax-cache-")
    config._quatjax_cache = path
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_unconfigure(config):
    path = getattr(config, "_quatjax_cache", None)
    if path:
        shutil.rmtree(path, ignore_errors=True)


# The order in which the two workers take the files (`--dist loadfile
# --no-loadscope-reorder`): the longest first, so that no long file starts last while
# the other worker idles (in xdist's own order, by number of tests, the fit files and
# the tutorials ran last: the tests alone took 705 s for 1260 worker-seconds, where
# 630 s would have been balanced). Worker-seconds of one run (2-core machine, 2280 in
# all for 1176 s of wall time): test_newton ~470, test_pieces ~430 (its fits in pieces
# compile in 35-50 s each, a gradient ~100 s), test_splines and the fit files 130-170
# each, test_cli ~80, test_sharding ~80, test_turns ~60, the tutorials 17-90, the other
# tests 0-45; a file not named here runs after these.
LONGEST_FIRST = (
    "tests/test_newton.py",
    "tests/test_pieces.py",
    "tests/test_splines.py",
    "tests/test_minimal.py",
    "tests/test_minimal_solvers.py",
    "tests/test_turns.py",
    "tests/test_sharding.py",
    "notebooks/07_differentiable_pipelines.ipynb",
    "tests/test_gradients.py",
    "notebooks/05_curves_through_keyframes.ipynb",
    "tests/test_cli.py",
    "tests/test_shapes.py",
    "tests/test_oracles.py",
    "notebooks/06_motion_capture.ipynb",
    "tests/test_riemannian_cubic.py",
    "notebooks/08_quaternion_julia_sets.ipynb",
    "tests/test_elementary.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}

    def file_rank(item):
        path = item.path.relative_to(config.rootpath).as_posix()
        return rank.get(path, len(rank))

    items.sort(key=file_rank)  # stable: a file's tests keep their order


# A test worker keeps every program it compiled (JAX's caches hold them), and each
# compiled CPU program holds a few memory maps of its own (3 for a trivial one; the
# search tests of test_turns.py add ~7000, the whole file ~8000 in one process). Linux
# caps a process at `vm.max_map_count` maps (65530 by default); at the cap LLVM's
# code memory cannot be mapped, XLA logs "LLVM compilation error: Cannot allocate
# memory" and the process dies of a segmentation fault (a process that filled its maps
# to 65300 and then compiled small programs crashed after ~50 of them). A worker that
# runs half the suite came there: three runs crashed, in compiling or loading a
# program of test_integrate.py, once the exhaustive search's tests were added. So a
# worker past half the cap drops its compiled programs (`jax.clear_caches()`, which
# took a process of 600 small programs from 2306 maps back to 530), between tests. In
# a clean-clone run with it, one worker dropped them at 13 and at 25 minutes (~32000
# maps each time, ~69000 in all without the drops), the other once; the run passed.
_MAPS = "/proc/self/maps"


def _map_limit() -> int | None:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):  # not Linux
        return None


_MAP_LIMIT = _map_limit()


def _map_count() -> int:
    with open(_MAPS, "rb") as f:
        return sum(1 for _ in f)


def pytest_runtest_teardown(item, nextitem):
    if _MAP_LIMIT is not None and _map_count() > _MAP_LIMIT // 2:
        jax.clear_caches()
        gc.collect()
