"""Bad static input raises ValueError at trace time, naming the argument and shape."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quatjax as qj


@pytest.mark.parametrize(
    "call, match",
    [
        (
            lambda: qj.multiply(np.ones(3), np.ones(4)),
            r"`p` must have shape \(\.\.\., 4\), got shape \(3,\)",
        ),
        (
            lambda: qj.multiply(np.ones(4), np.ones((2, 5))),
            r"`q` must have shape \(\.\.\., 4\), got shape \(2, 5\)",
        ),
        (lambda: qj.conjugate(np.ones(())), r"`q` must have shape \(\.\.\., 4\), got shape \(\)"),
        (lambda: qj.rotate(np.ones(4), np.ones(4)), r"`v` must have shape \(\.\.\., 3\)"),
        (lambda: qj.from_rotvec(np.ones(4)), r"`r` must have shape \(\.\.\., 3\)"),
        (
            lambda: qj.from_matrix(np.ones((3, 4))),
            r"`m` must have shape \(\.\.\., 3, 3\), got shape \(3, 4\)",
        ),
        (lambda: qj.from_euler(np.ones(2), "xyz"), r"`angles` must have shape \(\.\.\., 3\)"),
        (
            lambda: qj.multiply(np.ones((2, 4)), np.ones((3, 4))),
            r"do not broadcast: `p` batch shape \(2,\), `q` batch shape \(3,\)",
        ),
        (
            lambda: qj.rotate(np.ones((2, 4)), np.ones((3, 3))),
            r"`q` batch shape \(2,\), `v` batch shape \(3,\)",
        ),
        (lambda: qj.slerp(np.ones((2, 4)), np.ones((2, 4)), np.ones(3)), r"`t` batch shape \(3,\)"),
        (lambda: qj.to_euler(np.ones(4), "xyw"), r"`seq` must be three axes"),
        (lambda: qj.to_euler(np.ones(4), "xYz"), r"not mixed, got 'xYz'"),
        (
            lambda: qj.from_euler(np.ones(3), "xxy"),
            r"must not repeat an axis consecutively, got 'xxy'",
        ),
        (lambda: qj.from_euler(np.ones(3), "xy"), r"`seq` must be three axes"),
        (lambda: qj.mean(np.ones((3, 4)), axis=1), r"`axis` 1 is out of range"),
        (
            lambda: qj.mean(np.ones((3, 4)), weights=np.ones(2)),
            r"`weights` of shape \(2,\) does not broadcast",
        ),
        (
            lambda: qj.align_vectors(np.ones((3, 3)), np.ones((2, 3))),
            r"same N, got shapes \(3, 3\) and \(2, 3\)",
        ),
        (
            lambda: qj.multiply(jnp.ones(4, jnp.float32), jnp.ones(4, jnp.float64)),
            r"`p` has dtype float32 but `q` has dtype float64",
        ),
        (lambda: qj.multiply("abc", np.ones(4)), r"`p` must"),
    ],
)
def test_static_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_errors_raise_at_trace_time_under_jit():
    with pytest.raises(ValueError, match=r"`q` must have shape \(\.\.\., 4\), got shape \(5, 3\)"):
        jax.jit(qj.normalize)(jnp.ones((5, 3)))
    with pytest.raises(ValueError, match="`seq`"):
        jax.jit(lambda q: qj.to_euler(q, "abc"))(jnp.ones(4))
