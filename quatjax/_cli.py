"""The `quatjax` command line.

    quatjax fit [KEYFRAMES] [--method ...] [--pieces M] [--search-turns] [--rate HZ]
                [--out FILE] [--plot FILE] ...

Input is read and checked (NumPy only) before JAX starts, so a bad file is
reported at once with exit status 2 and nothing is written. Outputs are written
to a temporary file in the target folder and renamed into place, so an
interrupted run never leaves a half-written file.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings

import numpy as np

from .io import KeyframeError, example_path, read_keyframes

METHODS = ("minimal", "squad", "catmull-rom", "slerp")
_EXIT_BAD_INPUT = 2


class _Progress:
    """A progress bar on stderr: redrawn in place on a terminal, one line per update in a log."""

    def __init__(self, total: int, label: str, enabled: bool):
        self.total, self.label, self.enabled, self.done = total, label, enabled, 0
        self.start = time.perf_counter()
        self._draw()

    def _draw(self):
        if not self.enabled:
            return
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        elapsed = time.perf_counter() - self.start
        bar = "#" * filled + "-" * (width - filled)
        text = f"{self.label} [{bar}] {self.done}/{self.total} {elapsed:5.1f}s"
        if sys.stderr.isatty():  # redraw in place
            end = "\n" if self.done >= self.total else ""
            sys.stderr.write(f"\r{text}{end}")
        else:  # a log file: one line per update
            sys.stderr.write(text + "\n")
        sys.stderr.flush()

    def update(self, n: int = 1):
        self.done = min(self.done + n, self.total)
        self._draw()


def _atomic_write(path: str, write) -> None:
    """Call `write(tmp_path)`, then rename the temporary file onto `path`."""
    folder = os.path.dirname(os.path.abspath(path))
    suffix = os.path.splitext(path)[1]
    fd, tmp = tempfile.mkstemp(prefix=".quatjax-", suffix=suffix, dir=folder)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would differ from a plain open()
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _fail(message: str) -> int:
    print(f"quatjax fit: error: {message}", file=sys.stderr)
    return _EXIT_BAD_INPUT


def _check_output(path: str | None, what: str) -> str | None:
    if path is None:
        return None
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        return f"{what} {path}: folder {folder} does not exist"
    if os.path.isdir(path):
        return f"{what} {path}: is a directory"
    return None


def _default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.environ.get("QUATJAX_CACHE_DIR") or os.path.join(base, "quatjax")


def _use_cache(folder: str) -> None:
    """Keep compiled programs in JAX's persistent compilation cache under `folder`.

    A run compiles the fit and its sampling (~5 s of a ~7-9 s run of the bundled
    example on a 2-core CPU); a later run with equal shapes loads them. Left alone
    where JAX already has a cache (`JAX_COMPILATION_CACHE_DIR`); a folder that cannot
    be created only turns the cache off. JAX keeps programs that took at least a
    second to compile; with `filelock` installed (the `cli` extra), the least recently
    used ones go beyond 512 MiB.
    """
    import jax

    if jax.config.jax_compilation_cache_dir:
        return
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as err:
        print(f"(no compilation cache: {err})", file=sys.stderr)
        return
    jax.config.update("jax_compilation_cache_dir", folder)
    try:  # JAX needs filelock to enforce a size
        import filelock  # noqa: F401
    except ImportError:
        return
    jax.config.update("jax_compilation_cache_max_size", 512 * 2**20)


def _search_all(times, keys, progress: bool, pieces: int = 1):
    """The minimal-acceleration fit of every row of `keys` `(joints, n, 4)` on the
    winding that `search_turns` finds for it, one row at a time (each search runs its
    own vmapped fits): `(curves, turns (joints, n-1), J of the shorter way (joints,))`."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    from . import splines as qs

    t = jnp.asarray(times)
    bar = _Progress(keys.shape[0], "searching the ways round", progress and keys.shape[0] > 1)
    curves, turns, shorter = [], [], []
    for k in keys:
        k = jnp.asarray(k)
        found, curve = qs.search_turns(t, k, pieces=pieces)
        if curve.result != optx.RESULTS.successful:
            # not converged on the winding found: the fit's own error (`throw=True`)
            qs.fit_minimal_acceleration(t, k, turns=found, pieces=pieces)
        # the shorter way's `J`: the search's curve where it turned nothing, else a fit
        # (whose compiled program the search ran first)
        default = curve
        if np.any(np.asarray(found) != 0):
            default = qs.fit_minimal_acceleration(t, k, pieces=pieces, throw=False)
        curves.append(eqx.tree_at(lambda c: c.stats, curve, {}))  # as `_fit_all`'s
        turns.append(np.asarray(found))
        shorter.append(float(qs.energy(default)))
        bar.update()
    stacked = jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *curves)
    return stacked, np.stack(turns), np.asarray(shorter)


def _fit_all(times, keys, method: str, progress: bool, pieces: int = 1):
    """Curves for every row of `keys` `(joints, n, 4)`: batches of equal-length fits, vmapped
    (`pieces`: the minimal-acceleration fit's, `fit_minimal_acceleration(pieces=...)`)."""
    import functools

    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from . import splines as qs

    build = {
        "minimal": functools.partial(qs.fit_minimal_acceleration, pieces=pieces),
        "squad": qs.squad,
        "catmull-rom": qs.catmull_rom,
        "slerp": qs.piecewise_slerp,
    }[method]

    def fit_one(t, k):
        c = build(t, k)
        # solver statistics hold Python ints, which a batch of curves cannot stack
        return eqx.tree_at(lambda c: c.stats, c, {}) if hasattr(c, "stats") else c

    n_curves = keys.shape[0]

    def compiled(f):
        # The minimal-acceleration fit, called eagerly (or under an eager vmap), compiles
        # its own program, with `compiler_options()` and without host callbacks, which
        # the persistent cache (`_use_cache`) keeps for the next run; the other curves
        # are compiled here, with those options.
        if method == "minimal":
            return f
        return eqx.filter_jit(f, compiler_options=qs.compiler_options())

    if n_curves == 1:  # no vmap: a smaller program to compile
        c = compiled(fit_one)(jnp.asarray(times), jnp.asarray(keys[0]))
        return jax.tree_util.tree_map(lambda leaf: leaf[None], c)
    batch = min(n_curves, 8)
    fit = compiled(jax.vmap(fit_one, in_axes=(None, 0)))
    bar = _Progress(n_curves, f"fitting {n_curves} curve(s)", progress and n_curves > 1)
    t = jnp.asarray(times)
    curves = []
    for start in range(0, n_curves, batch):
        chunk = keys[start : start + batch]
        real = chunk.shape[0]
        if real < batch:  # pad with copies so every batch has one compiled shape
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], batch - real, 0)])
        c = fit(t, jnp.asarray(chunk))
        jax.block_until_ready(c.keys)
        curves.append(jax.tree_util.tree_map(lambda leaf, r=real: leaf[:r], c))
        bar.update(real)
    if len(curves) == 1:
        return curves[0]
    return jax.tree_util.tree_map(lambda *leaves: jnp.concatenate(leaves), *curves)


def _sample_all(curves, t):
    """Orientations `(curves, samples, 4)`, world angular velocities and energies."""
    import equinox as eqx
    import jax

    from . import splines as qs

    # One compiled program, run once: on CPU at LLVM -O0, which compiles faster and runs
    # slower, by milliseconds here. The bundled example's run (`time taken`, no cache,
    # two runs each, -O1 against -O0): catmull-rom 7.7-8.9 s against 6.4-6.8 s, squad
    # 4.9-5.1 against 3.6-3.7, minimal 6.4-7.2 against 6.1-6.8, slerp 2.2 against
    # 1.9-2.0; every joint of the bundled clips (one run each): 19.4 against 15.7 s (19
    # joints x 455 samples), 13.7 against 11.6 s (55 x 227).
    options = qs.compiler_options()
    if "xla_backend_optimization_level" in options:
        options["xla_backend_optimization_level"] = 0

    @eqx.filter_jit(compiler_options=options)
    def sample(curves, t):
        q = jax.vmap(lambda c: c(t))(curves)
        w = jax.vmap(lambda c: c.angular_velocity(t))(curves)
        return q, w, jax.vmap(qs.energy)(curves)

    return sample(curves, t)


def _plot(path: str, t, q, w, times, keys, names, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, constrained_layout=True)
    for k, (label, color) in enumerate(zip("wxyz", ("k", "C3", "C2", "C0"), strict=True)):
        ax0.plot(t, q[0, :, k], color=color, label=label)
        ax0.plot(times, keys[0, :, k], "o", color=color, ms=3)
    ax0.set_ylabel("quaternion")
    ax0.set_title(title if len(names) == 1 else f"{title}: orientation of {names[0]}")
    ax0.legend(loc="upper right", ncol=4, fontsize=8)
    speed = np.linalg.norm(w, axis=-1)
    if len(names) == 1:
        for k, (label, color) in enumerate(
            zip(("wx", "wy", "wz"), ("C3", "C2", "C0"), strict=True)
        ):
            ax1.plot(t, w[0, :, k], color=color, label=label)
        ax1.plot(t, speed[0], color="k", label="|w|")
        ax1.legend(loc="upper right", ncol=4, fontsize=8)
        ax1.set_ylabel("angular velocity (rad/s)")
    else:
        for j in range(len(names)):
            ax1.plot(t, speed[j], lw=0.8)
        ax1.set_ylabel(f"|angular velocity| of {len(names)} joints (rad/s)")
    ax1.set_xlabel("t (s)")
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)


def _write_csv(path: str, t, q, w, names):
    multi = len(names) > 1
    header = ("joint," if multi else "") + "t,w,x,y,z,wx,wy,wz"
    with open(path, "w", encoding="utf-8") as f:
        f.write(header + "\n")
        for j, name in enumerate(names):
            block = np.concatenate([t[:, None], q[j], w[j]], axis=1)
            prefix = f"{name}," if multi else ""
            for row in block:
                f.write(prefix + ",".join(f"{v:.12g}" for v in row) + "\n")


def fit_command(args: argparse.Namespace) -> int:
    source = args.keyframes or example_path("example.csv")
    if args.rate is not None and not (np.isfinite(args.rate) and args.rate > 0):
        return _fail(f"--rate must be a positive number of samples per second, got {args.rate}")
    if args.pieces < 1:
        return _fail(f"--pieces must be a positive integer, got {args.pieces}")
    if args.pieces > 1 and args.method != "minimal":
        return _fail(f"--pieces applies to --method minimal, not {args.method}")
    if args.search_turns and args.method != "minimal":
        return _fail(f"--search-turns applies to --method minimal, not {args.method}")
    try:
        times, keys, names = read_keyframes(source, args.joint)
    except KeyframeError as err:
        return _fail(str(err))
    stem = os.path.splitext(os.path.basename(source))[0]
    out = args.out if args.out is not None else f"{stem}_fit.csv"
    plot = args.plot if args.plot is not None else f"{stem}_fit.png"
    if args.no_plot:
        plot = None
    for path, what in ((out, "--out"), (plot, "--plot")):
        problem = _check_output(path, what)
        if problem:
            return _fail(problem)
    if plot is not None:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            if args.plot is not None:
                return _fail("--plot needs matplotlib: pip install 'quatjax[cli]'")
            print("(matplotlib is not installed: no plot; pip install 'quatjax[cli]')")
            plot = None

    import jax

    jax.config.update("jax_enable_x64", True)
    if not args.no_cache:
        _use_cache(args.cache_dir or _default_cache_dir())
    import jax.numpy as jnp

    t0 = time.perf_counter()
    if args.search_turns:
        curves, turns, shorter = _search_all(times, keys, not args.quiet, args.pieces)
    else:
        curves = _fit_all(times, keys, args.method, not args.quiet, args.pieces)
    rate = args.rate if args.rate is not None else (100.0 if len(times) < 100 else None)
    if rate is None:  # dense key sets (motion capture): sample at the key rate
        rate = (len(times) - 1) / (times[-1] - times[0])
    count = int(np.floor((times[-1] - times[0]) * rate + 1e-9)) + 1
    t = times[0] + np.arange(count) / rate
    q, w, energy = (np.asarray(a) for a in _sample_all(curves, jnp.asarray(t)))
    elapsed = time.perf_counter() - t0

    _atomic_write(out, lambda p: _write_csv(p, t, q, w, names))
    if plot is not None:
        title = f"{args.method} through {len(times)} keys of {os.path.basename(source)}"
        _atomic_write(plot, lambda p: _plot(p, t, q, w, times, keys, names, title))

    if not args.quiet:
        speed = np.linalg.norm(w, axis=-1).max(axis=-1)
        print(f"{os.path.basename(source)}: {len(names)} curve(s), {len(times)} keys each, "
              f"{float(times[-1] - times[0]):.3g} s")  # fmt: skip
        pieces = f", {args.pieces} pieces per interval" if args.pieces > 1 else ""
        print(f"method: {args.method}{pieces}")
        if args.search_turns:
            print(_turns_report(turns, shorter, energy, names))
        if len(names) == 1:
            print(f"energy J = {float(energy[0]):.6g} rad^2/s^3")
            print(f"max angular speed = {float(speed[0]):.4g} rad/s")
        else:
            worst = int(np.argmax(energy))
            print(f"energy J: total {float(energy.sum()):.6g}, largest {names[worst]} "
                  f"{float(energy[worst]):.6g} rad^2/s^3")  # fmt: skip
            fastest = names[int(np.argmax(speed))]
            print(f"max angular speed = {float(speed.max()):.4g} rad/s ({fastest})")
        print(f"time taken = {elapsed:.2f} s (including compilation)")
        print(f"wrote {count} samples per curve at {rate:.4g} Hz to {out}")
        if plot is not None:
            print(f"wrote plot to {plot}")
    return 0


def _turns_report(turns, shorter, energy, names) -> str:
    """What `--search-turns` changed: the turned intervals, and `J` before and after."""
    ways = {-1: "the other way round", -2: "once around S^3"}
    if len(names) == 1:
        turned = [f"interval {i} {ways[int(w)]}" for i, w in enumerate(turns[0]) if w != 0]
        if not turned:
            return "ways round: every interval the shorter way (no turn lowers J)"
        return (
            f"ways round: {', '.join(turned)} (J {shorter[0]:.6g} with every interval "
            f"the shorter way)"
        )
    moved = np.any(turns != 0, axis=1)
    return (
        f"ways round: {int(np.sum(turns != 0))} interval(s) turned in {int(moved.sum())} "
        f"of {len(names)} curves (J in all {float(shorter.sum()):.6g} with every interval "
        f"the shorter way, {float(energy.sum()):.6g} turned)"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="quatjax", description="Differentiable rotations and rotation curves in JAX."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    fit = sub.add_parser(
        "fit",
        help="fit a curve through keyframes, write samples and a plot",
        description=(
            "Fit a rotation curve through keyframes and write its samples "
            "(CSV t,w,x,y,z,wx,wy,wz; angular velocity in the world frame, rad/s) "
            "and a PNG plot. With no KEYFRAMES, fits an example bundled with quatjax."
        ),
    )
    fit.add_argument(
        "keyframes",
        nargs="?",
        metavar="KEYFRAMES",
        help="CSV with header t,w,x,y,z (or t,x,y,z,w), or a BVH motion-capture file",
    )
    fit.add_argument("--method", choices=METHODS, default="minimal", help="default: minimal")
    fit.add_argument(
        "--rate",
        type=float,
        metavar="HZ",
        help="samples per second (default 100, or the key rate for 100 keys or more)",
    )
    fit.add_argument(
        "--pieces",
        type=int,
        default=1,
        metavar="M",
        help="minimal only: M pieces per key interval at free knots, for keys the curve "
        "spins around between (4 reaches the optimum there; ~5-30x the time; default 1)",
    )
    fit.add_argument(
        "--search-turns",
        action="store_true",
        help="minimal only: search the ways round between the keys (the other way, once "
        "around S^3) for lower J (search_turns; for tens to a few hundred keys)",
    )
    fit.add_argument("--out", metavar="FILE", help="samples CSV (default: <input>_fit.csv)")
    fit.add_argument("--plot", metavar="FILE", help="PNG plot (default: <input>_fit.png)")
    fit.add_argument("--no-plot", action="store_true", help="do not draw the plot")
    fit.add_argument(
        "--joint", metavar="NAME", help="BVH only: fit this joint (default: every joint)"
    )
    fit.add_argument(
        "--cache-dir",
        metavar="DIR",
        help="keep compiled programs here for later runs (default: $QUATJAX_CACHE_DIR, "
        "else $XDG_CACHE_HOME/quatjax or ~/.cache/quatjax; JAX_COMPILATION_CACHE_DIR wins)",
    )
    fit.add_argument("--no-cache", action="store_true", help="keep no compiled programs")
    fit.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning as one line of the command's own (`warnings.showwarning`), the
    library's advice in the command's terms (`pieces=4`: `--pieces 4`)."""
    text = str(message).replace("`pieces=4`", "`--pieces 4`")
    text = text.replace("; `curve.chart_angles()` gives every interval's angle", "")
    print(f"quatjax fit: warning: {text}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return _EXIT_BAD_INPUT
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        if args.quiet:
            warnings.simplefilter("ignore")
        return fit_command(args)


def entry() -> None:
    sys.exit(main())
