import jax

# Tests run in float64 with strict dtype promotion (as equinox/optimistix do), so a
# silent upcast or downcast inside quatjax is an error; float32 paths are exercised
# explicitly with float32 inputs.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
