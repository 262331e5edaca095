"""`python -m quatjax`: fit curves through a built-in set of keyframes and compare them.

Prints, for each curve through the same keys, the energy `J = integral
|angular acceleration|^2 dt`, the peak angular speed and the time taken.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np


def main() -> None:
    jax.config.update("jax_enable_x64", True)
    import quatjax as qj
    from quatjax import splines as qs

    # Eight keys of a tumbling body: steps of 40 to 150 degrees, uneven times.
    euler = np.radians(
        [[0, 0, 0], [40, 10, 0], [90, 60, 20], [150, 30, 80], [200, -20, 120],
         [260, -60, 90], [300, -10, 30], [360, 0, 0]]
    )  # fmt: skip
    times = jnp.asarray([0.0, 0.6, 1.5, 2.1, 3.0, 3.8, 4.4, 5.0])
    keys = qj.from_euler(jnp.asarray(euler), "ZYX")
    print(f"{len(times)} keys over {float(times[-1] - times[0]):.1f} s")
    print(f"{'curve':<24}{'J (rad^2/s^3)':>16}{'max |w| (rad/s)':>18}{'time (s)':>10}")
    t = jnp.linspace(times[0], times[-1], 2001)
    for name, build in [
        ("piecewise_slerp", qs.piecewise_slerp),
        ("squad", qs.squad),
        ("catmull_rom", qs.catmull_rom),
        ("fit_minimal_acceleration", qs.fit_minimal_acceleration),
    ]:
        t0 = time.perf_counter()
        curve = build(times, keys)
        jax.block_until_ready(curve(t))
        dt = time.perf_counter() - t0
        j = float(qs.energy(curve))
        w = float(jnp.max(jnp.linalg.norm(curve.angular_velocity(t), axis=-1)))
        print(f"{name:<24}{j:>16.3f}{w:>18.3f}{dt:>10.2f}")
    print("(piecewise slerp has J = 0 inside segments: its accelerations are impulses at the keys)")


if __name__ == "__main__":
    main()
