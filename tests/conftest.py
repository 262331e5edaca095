import os
import shutil
import tempfile

import jax

# Tests run in float64 with strict dtype promotion (as equinox/optimistix do), so a
# silent upcast or downcast inside quatjax is an error; float32 paths are exercised
# explicitly with float32 inputs.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


def pytest_configure(config):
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
