"""`quatjax fit`: the bundled example, CSV and BVH input as subprocesses (`python -m
quatjax`), and its errors in this process (`_cli.main`; each subprocess pays ~2-3 s to
start Python and import JAX) but for one, which checks the process's exit status."""

import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from quatjax import io
from quatjax._cli import main

from .helpers import xla_flags_as_shipped


def run(args, cwd, own_cache=False, as_shipped=False):
    """`python -m quatjax ARGS` in `cwd`; `own_cache`: without the suite's JAX cache;
    `as_shipped`: without the test run's XLA flags (`conftest.py`), so that the fit
    compiles with its own options, as for a user."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    if own_cache:
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
    if as_shipped:
        env["XLA_FLAGS"] = xla_flags_as_shipped(env)
    return subprocess.run(
        [sys.executable, "-m", "quatjax", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )


def run_here(args, cwd, monkeypatch, capsys):
    """`main(args)` in `cwd`: `(exit status, stdout, stderr)`; argparse's errors exit."""
    monkeypatch.chdir(cwd)
    try:
        code = main(args)
    except SystemExit as stop:
        code = stop.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def read_samples(path):
    with open(path) as f:
        header = f.readline().strip().split(",")
    return header, np.loadtxt(
        path, delimiter=",", skiprows=1, usecols=range(1, 9) if header[0] == "joint" else None
    )


def test_default_run_fits_the_bundled_example(tmp_path):
    args = ["fit", "--cache-dir", str(tmp_path / "cache")]
    p = run(args, tmp_path, own_cache=True, as_shipped=True)
    assert p.returncode == 0, p.stderr
    # the fit's program (~3 s to compile; JAX keeps those of 1 s or more) for the next run
    kept = os.listdir(tmp_path / "cache")
    assert any("_deferred_fit" in f for f in kept), kept
    for word in ("8 keys", "energy J =", "max angular speed", "time taken"):
        assert word in p.stdout
    header, s = read_samples(tmp_path / "example_fit.csv")
    assert header == ["t", "w", "x", "y", "z", "wx", "wy", "wz"]
    assert s.shape == (501, 8)  # 5 s at 100 Hz
    png = (tmp_path / "example_fit.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    # the samples pass through the keys
    keys = io.read_csv(io.example_path())
    rows = np.searchsorted(s[:, 0], keys.times - 1e-9)
    dots = np.abs(np.sum(s[rows, 1:5] * keys.keys, axis=-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)
    # the printed energy is the curve's
    j = float(p.stdout.split("energy J =")[1].split()[0])
    assert 1.0 < j < 1e3
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".quatjax-")]


def test_csv_xyzw_and_options(tmp_path):
    rng = np.random.default_rng(1)
    q = R.random(6, random_state=rng).as_quat()  # x, y, z, w
    lines = ["t,x,y,z,w"] + [f"{0.4 * i},{a},{b},{c},{d}" for i, (a, b, c, d) in enumerate(q)]
    (tmp_path / "k.csv").write_text("\n".join(lines) + "\n")
    args = ["fit", "k.csv", "--method", "squad", "--rate", "50", "--out", "o.csv", "--no-plot"]
    p = run([*args, "--no-cache", "--cache-dir", "unused"], tmp_path, own_cache=True)
    assert p.returncode == 0, p.stderr
    assert not (tmp_path / "unused").exists()
    _, s = read_samples(tmp_path / "o.csv")
    assert s.shape == (101, 8)  # 2 s at 50 Hz
    key = np.roll(q, 1, axis=-1)  # w, x, y, z
    rows = np.round(np.arange(6) * 0.4 * 50).astype(int)
    np.testing.assert_allclose(np.abs(np.sum(s[rows, 1:5] * key, -1)), 1.0, atol=1e-9)
    assert not (tmp_path / "k_fit.png").exists()


def test_bvh_one_joint_and_every_joint(tmp_path):
    bvh = io.example_path("mocap/mixamo_clip.bvh")
    clip = io.read_bvh(bvh)
    p = run(
        ["fit", bvh, "--joint", clip.joints[1], "--out", "one.csv", "--plot", "one.png"], tmp_path
    )
    assert p.returncode == 0, p.stderr
    _, s = read_samples(tmp_path / "one.csv")
    np.testing.assert_allclose(
        np.abs(np.sum(s[0, 1:5] * clip.quaternions[0, 1], -1)), 1.0, atol=1e-9
    )
    # a cache folder that cannot be created (under a file) only turns the cache off
    (tmp_path / "afile").write_text("")
    args = ["fit", bvh, "--method", "slerp", "--out", "all.csv", "--no-plot"]
    p = run([*args, "--cache-dir", str(tmp_path / "afile" / "cache")], tmp_path, own_cache=True)
    assert p.returncode == 0, p.stderr
    assert "no compilation cache" in p.stderr
    assert f"{len(clip.joints)} curve(s)" in p.stdout
    assert f"{len(clip.joints)}/{len(clip.joints)}" in p.stderr  # the progress bar finished
    header, s = read_samples(tmp_path / "all.csv")
    assert header[0] == "joint" and s.shape[0] % len(clip.joints) == 0


CSV_ERRORS = {
    "t,w,x,y,z\n0,1,0,0,0\n1,0.5,a,0,0\n": ("k.csv:3", "'a' is not a number"),
    "t,w,x,y,z\n0,1,0,0,0\n1,0.5,0,0\n": ("k.csv:3", "expected 5 columns"),
    "t,w,x,y,z\n0,1,0,0,0\n1,1,0,0,0\n1,1,0,0,0\n": ("k.csv:4", "repeated"),
    "t,w,x,y,z\n0,1,0,0,0\n-1,1,0,0,0\n": ("k.csv:3", "decreasing"),
    "t,w,x,y,z\n0,1,0,0,0\n1,0,0,0,0\n": ("k.csv:3", "zero quaternion"),
    "time,w,x,y,z\n0,1,0,0,0\n1,1,0,0,0\n": ("k.csv:1", "expected t,w,x,y,z"),
}


@pytest.mark.parametrize("text", list(CSV_ERRORS))
def test_bad_csv_exits_2_and_writes_nothing(tmp_path, text, monkeypatch, capsys):
    (tmp_path / "k.csv").write_text(text)
    (tmp_path / "old.csv").write_text("keep me")
    code, _, err = run_here(["fit", "k.csv", "--out", "old.csv"], tmp_path, monkeypatch, capsys)
    assert code == 2
    for part in CSV_ERRORS[text]:
        assert part in err, err
    assert (tmp_path / "old.csv").read_text() == "keep me"
    assert sorted(os.listdir(tmp_path)) == ["k.csv", "old.csv"]


def test_other_errors_exit_2(tmp_path, monkeypatch, capsys):
    bvh = io.example_path("mocap/mocapbank_clip.bvh")
    cases = [
        (["fit", bvh, "--joint", "Tail"], "unknown joint 'Tail'"),
        (["fit", "missing.csv"], "missing.csv: no such file"),
        (["fit", "--rate", "-5"], "--rate must be a positive"),
        (["fit", "--out", "no/such/folder/x.csv"], "does not exist"),
        (["fit", "--method", "cubic"], "invalid choice"),
        (["fit", "--pieces", "0"], "--pieces must be a positive integer, got 0"),
        (["fit", "--pieces", "2.5"], "invalid int value"),
        (["fit", "--method", "squad", "--pieces", "4"], "--pieces applies to --method minimal"),
    ]
    for args, message in cases:
        code, _, err = run_here(args, tmp_path, monkeypatch, capsys)
        assert code == 2, (args, err)
        assert message in err, (args, err)
    # and as the process's exit status
    p = run(["fit", "missing.csv"], tmp_path)
    assert p.returncode == 2, p.stderr
    assert "missing.csv: no such file" in p.stderr, p.stderr
    assert os.listdir(tmp_path) == []


def test_pieces(tmp_path, monkeypatch, capsys):
    """`--pieces 4`: the fit with free knots, its energy the library's, through the keys.

    The keys of `tests/test_pieces.py` (150-degree steps beside a long interval, where
    the fit in pieces moves on from one chart's curve), in its shapes: the fit's program,
    without host callbacks, then comes from the run's persistent compilation cache
    wherever that file compiled it first (~35-50 s to compile)."""
    from quatjax import splines as qs

    from .test_splines import walk

    times, q = walk(6, 150, seed=3)
    rows = [f"{t},{a},{b},{c},{d}" for t, (a, b, c, d) in zip(times, q, strict=True)]
    lines = ["t,w,x,y,z", *rows]
    (tmp_path / "k.csv").write_text("\n".join(lines) + "\n")
    args = ["fit", "k.csv", "--pieces", "4", "--rate", "10", "--no-plot", "--no-cache"]
    code, out, err = run_here(args, tmp_path, monkeypatch, capsys)
    assert code == 0, err
    assert "method: minimal, 4 pieces per interval" in out
    printed = float(out.split("energy J = ")[1].split()[0])
    curve = qs.fit_minimal_acceleration(times, q, pieces=4)
    assert abs(printed - float(qs.energy(curve))) < 1e-5 * printed, (printed, out)
    # the samples are the library curve's (which passes through the keys: test_pieces.py)
    _, s = read_samples(tmp_path / "k_fit.csv")
    np.testing.assert_allclose(s[0, 0], times[0])
    np.testing.assert_allclose(np.diff(s[:, 0]), 0.1, atol=1e-9)
    ref = np.asarray(curve(s[:, 0]))
    np.testing.assert_allclose(np.abs(np.sum(s[:, 1:5] * ref, -1)), 1.0, atol=1e-9)
    # in one chart per interval the curve spins around on the long one: the library's
    # warning, as one line in the command's terms (none with --quiet)
    for quiet in ([], ["--quiet"]):
        args = ["fit", "k.csv", "--rate", "10", "--no-plot", "--no-cache", *quiet]
        code, out, err = run_here(args, tmp_path, monkeypatch, capsys)
        assert code == 0, err
        if quiet:
            assert not out and not err, (out, err)
            continue
        (line,) = err.splitlines()
        assert line.startswith("quatjax fit: warning: The fitted curve turns 4 rad"), line
        assert line.endswith("`--pieces 4` follows such curves."), line


def test_search_turns(tmp_path, monkeypatch, capsys):
    """`--search-turns`: each curve on the winding that `search_turns` finds, reported
    with `J` the shorter way round. The keys of `tests/test_turns.py` (interval 2 turned
    the other way round: `J` 183.99 -> 72.19), in its shapes (its compiled programs)."""
    import quatjax as qj
    from quatjax import splines as qs
    from quatjax._cli import _search_all, _turns_report

    from .test_turns import KEYS, TIMES, _turns

    rows = [f"{t},{a},{b},{c},{d}" for t, (a, b, c, d) in zip(TIMES, KEYS, strict=True)]
    (tmp_path / "k.csv").write_text("\n".join(["t,w,x,y,z", *rows]) + "\n")
    args = ["fit", "k.csv", "--search-turns", "--rate", "10", "--no-plot", "--no-cache"]
    code, out, err = run_here(args, tmp_path, monkeypatch, capsys)
    assert code == 0, err
    assert "ways round: interval 2 the other way round (J 183.986 with every" in out, out
    printed = float(out.split("energy J = ")[1].split()[0])
    found, curve = qs.search_turns(TIMES, KEYS)
    np.testing.assert_array_equal(found, _turns(-1))
    assert abs(printed - float(qs.energy(curve))) < 1e-5 * printed, (printed, out)
    _, s = read_samples(tmp_path / "k_fit.csv")  # the turned curve's samples
    ref = np.asarray(curve(s[:, 0]))
    np.testing.assert_allclose(np.abs(np.sum(s[:, 1:5] * ref, -1)), 1.0, atol=1e-9)
    # several curves, each searched alone: one turned, one kept the shorter way (small
    # steps about one axis), and the report's sums
    slow = np.cumsum(np.full((6, 1), 0.3), axis=0) * np.array([[0.0, 0.0, 1.0]])
    keys = np.stack([KEYS, np.asarray(qj.from_rotvec(slow))])
    curves, turns, shorter = _search_all(TIMES, keys, progress=False)
    np.testing.assert_array_equal(turns, np.stack([_turns(-1), np.zeros(5)]))
    np.testing.assert_allclose(curves.coefficients[0], curve.coefficients, atol=1e-12)
    energies = np.asarray(
        [float(qs.energy(c)) for c in (curve, qs.fit_minimal_acceleration(TIMES, keys[1]))]
    )
    report = _turns_report(turns, shorter, energies, ["a", "b"])
    assert report.startswith("ways round: 1 interval(s) turned in 1 of 2 curves"), report
    assert _turns_report(turns[1:], shorter[1:], energies[1:], ["b"]).endswith("no turn lowers J)")
    # for the minimal fit only
    args = ["fit", "k.csv", "--search-turns", "--method", "squad", "--no-plot"]
    code, _, err = run_here(args, tmp_path, monkeypatch, capsys)
    assert code == 2 and "--search-turns applies to --method minimal" in err, err
